"""Nobody else on the machine can steer the platform (issue 12): real launches against an attacker process.

Each run is a real ``spm launch`` (fresh per-run credentials, the default) of ``RUN_S`` seconds
of the paper's trajectory. The attacker (``tests.support.attacker``) is a separate local
process with zenoh peers of its own, linked to the endpoints in the run's ``launch.json``; it
reads the run's credentials file (it runs as the test's user: a leak) and attacks with five
sessions, each of which would leave a trace in a counter if what it sent ever arrived:

* no credentials: never gets a peer;
* the monitor's credentials (the wrong role for every key): its snapshots, servo states,
  run control and liveliness tokens, all for a foreign run id, are denied by zenoh's access
  control: the servo counts no foreign-run snapshot and no liveliness event but the server's,
  the server no foreign-run state, and each side exactly the foreign-run ``shutdown``\\ s that
  the leaked launcher identity sent (none of the wrong role's, none of the servo role's);
* leaked dynamics credentials: a genuine snapshot re-sent with its seq raised by 10**9, copies
  with M × 30: rejected by the gate (``seq_jump``; ``implausible_inertia``, or ``replayed``
  when the genuine one got there first), and the real server is never locked out;
* leaked servo credentials: genuine states re-sent with the legs 2 mm off: the server computes
  from some of them, and the servo rejects those snapshots (``pose_mismatch``: the pose does
  not match the legs the servo itself measured for that state);
* leaked launcher credentials: ``shutdown`` for another run id: refused and counted on both
  sides.

Compared with a clean run of the same options, in the same test: tracking within 20% away
from this VM's stalls, no supervisor stop, exit code 0, and no lock-out of the real server
(``USED_SLACK``). Two
more launches show that the exit code tells the truth: a SIGTERM to the servo alone, and the
server obeying a ``shutdown`` for its own run from the leaked launcher identity, both exit 4
with the process and its reason in the summary.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from pathlib import Path

import pytest

from experiments.launch import EXIT_ENDED_EARLY, EXIT_OK
from protocol.gate import REJECTION_REASONS
from tests.support import attacker as atk
from tests.support.processes import retry_spoiled_in
from tests.support.security import PY, Procs, env_with

pytestmark = pytest.mark.slow

RUN_S = 4.0
TRACKING_SLACK = 1.20  # the "within 20% of a clean run"
#: Snapshots used per tick, attacked against clean. The server computes some snapshots from the forged
#: states (the newest state it has when a cycle starts), and the servo refuses those: 3-13% fewer were
#: used in the runs measured on 2026-12-16. A lock-out would cost far more (the issue saw ~75% of the
#: ticks on fallback dynamics after one forged seq).
USED_SLACK = 0.60


def _wait_launch_json(launch, run: Path, timeout_s: float = 120.0) -> dict:
    """launch.json once it names both processes' endpoints (both ready, the run about to start)."""
    deadline = time.monotonic() + timeout_s
    while True:
        assert time.monotonic() < deadline and launch.p.poll() is None, f"launch did not start: {launch.stderr()}"
        try:
            info = json.loads((run / "launch.json").read_text())
            if info.get("endpoints"):
                return info
        except (OSError, ValueError):
            pass
        time.sleep(0.02)


def _launch(d: Path, attack: str | None = None, duration_s: float = RUN_S, action=None) -> dict:
    """One ``spm launch`` in ``d/run``; ``attack``: None, "forge" or "own-shutdown"; ``action(info)`` once ready."""
    run = d / "run"
    d.mkdir(parents=True, exist_ok=True)
    with Procs(d) as procs:
        launch = procs.start([PY, "-m", "spm_cli.main", "launch", "--duration", str(duration_s), "--no-plots",
                              "--json", "--out", str(run)], "launch", env_with(), death_signal=signal.SIGTERM)
        attacker = None
        if attack is not None:  # it imports while the processes start, then waits for launch.json
            argv = [PY, "-m", "tests.support.attacker", str(run), str(duration_s + 30.0)]
            attacker = procs.start(argv + (["--shutdown-own-run"] if attack == "own-shutdown" else []), "attacker",
                                   env_with())
        info = _wait_launch_json(launch, run)
        if action is not None:
            action(info)
        rc = launch.wait(duration_s + 120)
        launch._t.join(10)  # its stdout read to the end: the summary is the last line
        res = {"rc": rc, "summary": launch.lines[-1] if launch.lines else None, "stderr": launch.stderr(),
               "info": info}
        if attacker is not None:
            assert attacker.wait(60) == 0, attacker.stderr()
            res["attacker"] = attacker.wait_event("done", 10)
    assert res["summary"] is not None, res["stderr"]
    res["servo"] = json.loads((run / "servo.json").read_text())
    res["server"] = json.loads((run / "dynamics_server.json").read_text())
    return res


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("attacks")

    def once(attack):
        def run_in(d):
            r = _launch(d, attack)
            return r, r["servo"]
        return run_in

    return {"clean": retry_spoiled_in(base / "clean", once(None)),
            "attacked": retry_spoiled_in(base / "attacked", once("forge"))}


def test_an_unauthenticated_peer_cannot_connect(runs):
    a = runs["attacked"]["attacker"]
    assert a["max_peers"]["nocreds"] == 0
    assert min(a["sent"]["nocreds"].values()) >= 10  # it published all along, to nobody
    assert all(a["max_peers"][who] == 2 for who in ("wrong_role", "dynamics", "servo", "launcher")), a["max_peers"]


def test_the_wrong_roles_puts_are_denied_by_access_control(runs):
    r = runs["attacked"]
    sent, link, server = r["attacker"]["sent"], r["servo"]["link"], r["server"]
    assert sent["wrong_role"]["snapshot"] >= 10 and sent["wrong_role"]["token"] >= 10
    assert sent["servo"]["snapshot_other_role"] >= 10 and sent["dynamics"]["state_other_role"] >= 10
    # had any of them arrived, the receiver would have counted it: none did
    assert link["foreign_run"] == 0, link
    assert server["foreign_states"] == 0, server
    assert link["liveliness_events"] == 1 and link["server_losses"] == 0, link  # the server's token alone
    # run control: exactly the leaked launcher's foreign-run shutdowns arrived, on both sides (the channel
    # works), not one of the wrong role's or the servo role's
    n = sent["launcher"]["shutdown_foreign_run"]
    assert n == atk.CONTROL_COUNT and sent["wrong_role"]["control"] >= 10 and sent["servo"]["control_other_role"] >= 10
    assert r["servo"]["run_control"]["foreign_run"] == n and r["servo"]["run_control"]["undecodable"] == 0
    assert server["control_rejected"] == {"undecodable": 0, "foreign_run": n}
    assert r["summary"]["run_control_rejected"] == {"servo": {"undecodable": 0, "foreign_run": n},
                                                    "dynamics_server": {"undecodable": 0, "foreign_run": n}}


def test_forgeries_with_leaked_credentials_are_rejected_and_counted(runs):
    r = runs["attacked"]
    sent, link = r["attacker"]["sent"], r["servo"]["link"]
    # every payload offered to the gate is accepted or counted under one reason, and nothing else went wrong
    assert link["accepted"] + sum(link[k] for k in REJECTION_REASONS) == link["offered"]
    assert link["internal"] == 0 and link["foreign_run"] == 0
    # the 10**9 jumps (a few may go out before the servo's loop runs or after it ends)
    assert sent["dynamics"].get("seq_jump", 0) >= 8 and link["seq_jump"] >= sent["dynamics"]["seq_jump"] // 2, (sent, link)
    # M x 30 with seq + 1: implausible, or a replay when the genuine seq + 1 got there first
    assert link["implausible_inertia"] >= 1
    assert link["implausible_inertia"] + link["replayed"] >= sent["dynamics"]["inertia_x30"] // 2, (sent, link)
    # legs + 2 mm: the server computed from some; the servo refused every such snapshot
    assert sent["servo"]["forged_state"] >= 100 and link["pose_mismatch"] >= 1, (sent, link)
    rejected = r["summary"]["snapshots"]["rejected"]
    assert {"seq_jump", "implausible_inertia", "pose_mismatch"} <= set(rejected) <= set(REJECTION_REASONS)
    assert set(rejected) <= {"seq_jump", "implausible_inertia", "pose_mismatch", "replayed"}, rejected


def test_the_attacked_run_tracks_like_a_clean_one(runs):
    clean, att = runs["clean"]["summary"], runs["attacked"]["summary"]
    for s in (clean, att):
        assert s["exit_code"] == EXIT_OK and s["ended_early"] is None, s.get("ended_early")
        assert s["supervisor"]["code"] == 0 and s["supervisor_stop_s"] is None, s["supervisor"]
    for axis in ("x_mm", "y_mm", "z_mm"):
        c, a = clean["rms_error_away_from_stalls"][axis], att["rms_error_away_from_stalls"][axis]
        assert a <= TRACKING_SLACK * c, (axis, a, c)
    # no lock-out: the real server's snapshots kept being used
    per_tick = {k: s["snapshots"]["used"] / s["loop"]["ticks"] for k, s in (("clean", clean), ("attacked", att))}
    assert per_tick["attacked"] >= USED_SLACK * per_tick["clean"], per_tick
    assert att["snapshots"]["used"] > 0.25 * att["loop"]["ticks"]  # a snapshot every 2-3 ms


def _until_not_stopped(tmp: Path, make, attempts: int = 3) -> dict:
    """``make(d)`` again (fresh directory) while this VM's stalls made the supervisor stop the run first."""
    seen = []
    for i in range(attempts):
        r = make(tmp / f"attempt{i + 1}")
        if r["summary"].get("supervisor_stop_s") is None:
            return r
        seen.append(r["summary"]["supervisor"])
    pytest.fail(f"{attempts} runs in a row were stopped by the supervisor first: {seen}")


def test_a_sigterm_to_the_servo_alone_ends_the_launch_with_exit_4(tmp_path):
    def term_the_servo(info):
        time.sleep(1.0)
        os.kill(info["pids"]["servo"], signal.SIGTERM)

    r = _until_not_stopped(tmp_path, lambda d: _launch(d, duration_s=6.0, action=term_the_servo))
    s = r["summary"]
    assert r["rc"] == EXIT_ENDED_EARLY == s["exit_code"], r["stderr"]
    assert s["ended_early"]["process"] == "servo" and "SIGTERM" in s["ended_early"]["why"], s["ended_early"]
    assert s["exit_codes"] == {"servo": 0, "dynamics_server": 0} and s["loop"]["ticks"] < 5500


def test_a_server_obeying_a_leaked_launchers_shutdown_ends_the_launch_with_exit_4(tmp_path):
    r = _until_not_stopped(tmp_path, lambda d: _launch(d, "own-shutdown", duration_s=6.0))
    s = r["summary"]
    assert r["attacker"]["sent"]["launcher"]["shutdown_own_run"] == 1
    assert r["rc"] == EXIT_ENDED_EARLY == s["exit_code"], r["stderr"]
    why = "run control shutdown: attacker with the launcher's key"
    assert s["ended_early"]["processes"].get("dynamics_server", why) == why
    assert why in s["ended_early"]["processes"].values(), s["ended_early"]
    assert s["dynamics_server_exit_reason"] == why
