"""``spm launch``'s exit codes and its ``ended_early`` verdict, from the summaries the processes leave.

The table (``experiments.launch.EXIT_*``, docs/experiments.md): 0 the run ended at its end; 1 a
process failed or was left running; 2 bad input; 3 a supervisor stop; 4 a process ended the run
early (a signal to it, a run-control message the launcher did not send, a server that left
first); 130 the user's Ctrl-C. The real-process cases (a SIGTERM to the servo alone, a server
leaving on a leaked launcher's shutdown) are in tests/system/test_attacks.py.
"""

from __future__ import annotations

import pytest

from experiments.launch import (EXIT_ENDED_EARLY, EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, EXIT_SUPERVISOR_STOP,
                                ended_early, exit_code)

CLEAN = {"servo": 0, "dynamics_server": 0}


def _summary(why="end of run", codes=CLEAN, stop_s=None, server_why="run control shutdown: run over", **kw):
    return {"exit_codes": dict(codes), "servo_exit_reason": why, "dynamics_server_exit_reason": server_why,
            "supervisor_stop_s": stop_s, "left_running": [], **kw}


def _verdict(s, interrupted=False, server_left_first=False, node_left_first=False):
    s["ended_early"] = ended_early(s, interrupted, server_left_first, node_left_first)
    return s["ended_early"], exit_code(s)


def test_a_run_that_ended_at_its_end_exits_0():
    assert _verdict(_summary()) == (None, EXIT_OK)


def test_a_supervisor_stop_exits_3_and_is_not_an_early_end():
    assert _verdict(_summary("supervisor: force saturation", stop_s=2.5)) == (None, EXIT_SUPERVISOR_STOP)


@pytest.mark.parametrize("why", ["SIGTERM", "run control stop: attacker", "run control shutdown: not the launcher"])
def test_a_servo_that_ended_the_run_for_another_reason_exits_4_naming_it(why):
    early, rc = _verdict(_summary(why))
    assert rc == EXIT_ENDED_EARLY and early == {"process": "servo", "why": why, "processes": {"servo": why}}


def test_a_server_that_left_before_the_launchers_shutdown_exits_4_naming_both():
    s = _summary("run control shutdown: leaked key", server_why="run control shutdown: leaked key")
    early, rc = _verdict(s, server_left_first=True)
    assert rc == EXIT_ENDED_EARLY and early["process"] == "servo"
    assert early["processes"] == {"servo": "run control shutdown: leaked key",
                                  "dynamics_server": "run control shutdown: leaked key"}
    # the servo ran on (fallback dynamics) to the end of its run: the server alone is named
    early, rc = _verdict(_summary(server_why="SIGTERM"), server_left_first=True)
    assert rc == EXIT_ENDED_EARLY and early == {"process": "dynamics_server", "why": "SIGTERM",
                                                "processes": {"dynamics_server": "SIGTERM"}}


def test_a_drive_node_that_left_before_the_servo_ended_exits_4_naming_it():
    # --drive canopen: the node killed mid-run; the servo's supervisor stopped on the lost heartbeat
    s = _summary("supervisor: drive fault", codes={**CLEAN, "drive_node": -9}, stop_s=1.2)
    early, rc = _verdict(s, node_left_first=True)
    assert rc == EXIT_ENDED_EARLY and early == {"process": "drive_node",
                                                "why": "exit code -9 before the servo ended",
                                                "processes": {"drive_node": "exit code -9 before the servo ended"}}


def test_a_drive_node_that_failed_at_its_stop_is_a_failure():
    s = _summary(codes={**CLEAN, "drive_node": 1})
    assert _verdict(s) == (None, EXIT_FAILED)
    assert _verdict(_summary(codes={**CLEAN, "drive_node": 0})) == (None, EXIT_OK)


def test_the_users_ctrl_c_is_130_and_not_an_early_end():
    s = _summary("run control stop: launcher got SIGINT", interrupted_by="SIGINT")
    assert _verdict(s, interrupted=True) == (None, EXIT_INTERRUPTED)


def test_a_failed_or_leftover_process_exits_1():
    assert _verdict(_summary(codes={"servo": 0, "dynamics_server": -9}))[1] == EXIT_FAILED
    assert _verdict(_summary(left_running=["servo"]))[1] == EXIT_FAILED
    early, rc = _verdict(_summary(None, codes={"servo": -9, "dynamics_server": 0}))
    assert rc == EXIT_ENDED_EARLY and early["why"] == "exit code -9 without a summary"
    assert _verdict(_summary("SIGTERM", interrupted_by="SIGINT", codes={"servo": 1, "dynamics_server": 0}),
                    interrupted=True)[1] == EXIT_FAILED
