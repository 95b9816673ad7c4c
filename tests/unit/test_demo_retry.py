"""``spm demo`` repeats a run that a stall of this machine made the supervisor stop, and says so."""

import argparse

import pytest

from experiments import metrics
from experiments.launch import EXIT_SUPERVISOR_STOP
from spm_cli.commands import system_cmds
from spm_cli.commands.demo import Demo, spoiled_by_a_stall

CLEAN = {"servo": 0, "dynamics_server": 0}


def _summary(n, stop_s=None, reason="leg soft limit", stalls=(), exit_codes=CLEAN):
    sup = {"reason": "ok" if stop_s is None else reason, "t_s": stop_s, "leg": 4, "value": 0.80003}
    return {"run_dir": f"runs/launch-{n}", "exit_codes": dict(exit_codes), "left_running": [],
            "supervisor_stop_s": stop_s, "supervisor": sup,
            "supervisor_stop_after_stall": metrics.stall_before_stop(sup, list(stalls))}


def _demo(summaries, attempts=3, monkeypatch=None):
    calls = []

    def launch(opts, on_summary=None, progress=None):  # experiments.launch.launch's contract
        calls.append(opts)
        s = summaries[len(calls) - 1]
        if on_summary is not None:
            on_summary(s)
        return s

    monkeypatch.setattr(system_cmds, "launch_table", lambda s: f"TABLE {s['run_dir']}")
    rc = Demo().run(argparse.Namespace(duration=10.0, attempts=attempts, drive="simulated", drive_option=[]),
                    launch=launch)
    return rc, len(calls)


def test_a_run_stopped_right_after_a_stall_is_repeated_and_reported(monkeypatch, capsys):
    spoiled = _summary(1, stop_s=3.936127, stalls=[[3.936126, 72.1]])
    rc, n = _demo([spoiled, _summary(2)], monkeypatch=monkeypatch)
    out = capsys.readouterr().out
    assert rc == 0 and n == 2
    assert ("run 1 of at most 3: the supervisor stopped the platform at t = 3.936 s (leg soft limit), 0 ms after a "
            "72 ms stall of this machine: a stall holds the last force for its whole length. Its run directory is "
            "kept (runs/launch-1)") in out
    assert out.rstrip().endswith("TABLE runs/launch-2") and "(run 2: the runs before it" in out


def test_a_burst_of_stalls_is_named_by_its_longest_and_its_sum(monkeypatch, capsys):
    spoiled = _summary(1, stop_s=7.774, reason="tracking error",
                       stalls=[[7.377439, 9.4], [7.606675, 39.7], [7.747766, 78.8], [7.773223, 25.2]])
    _demo([spoiled, _summary(2)], monkeypatch=monkeypatch)
    assert ("(tracking error), 26 ms after a 79 ms stall of this machine (153 ms of stalls in the 0.5 s before): "
            "a stall holds") in capsys.readouterr().out


def test_a_stop_of_the_controllers_own_is_not_repeated(monkeypatch, capsys):
    # no stall before it: the supervisor stopped a run the machine did not spoil; that is the result
    rc, n = _demo([_summary(1, stop_s=3.9, stalls=[[1.0, 80.0], [3.7, 6.0]]), _summary(2)], monkeypatch=monkeypatch)
    # the result is shown, and the exit code says the platform was stopped (experiments.launch.EXIT_SUPERVISOR_STOP)
    assert (rc, n) == (EXIT_SUPERVISOR_STOP, 1) and "TABLE runs/launch-1" in capsys.readouterr().out


def test_attempts_bound_the_repeats_and_one_means_none(monkeypatch, capsys):
    spoiled = [_summary(i, stop_s=2.0, reason="leg speed", stalls=[[1.99, 40.0]]) for i in range(1, 4)]
    rc, n = _demo(spoiled, attempts=3, monkeypatch=monkeypatch)
    out = capsys.readouterr().out
    assert (rc, n) == (EXIT_SUPERVISOR_STOP, 3) and out.count("running the experiment again") == 2
    assert out.rstrip().endswith("TABLE runs/launch-3")  # the last one is shown, stopped as it was
    rc, n = _demo(spoiled, attempts=1, monkeypatch=monkeypatch)
    assert (rc, n) == (EXIT_SUPERVISOR_STOP, 1) and "again" not in capsys.readouterr().out


def test_a_failed_launch_is_not_repeated_and_fails(monkeypatch, capsys):
    bad = _summary(1, stop_s=2.0, stalls=[[1.99, 40.0]], exit_codes={"servo": 1, "dynamics_server": 0})
    assert _demo([bad, _summary(2)], monkeypatch=monkeypatch) == (1, 1)


def test_the_drive_watchdog_and_missed_ticks_count_only_after_stalls_long_enough():
    wd = {"reason": "drive fault", "t_s": 1.21867798, "value": 5.0}  # FaultCode.COMMUNICATION
    # the stall list rounds times to the microsecond: this stop is at the stall's own wake-up
    st = metrics.stall_before_stop(wd, [[1.218678, 290.7]])
    assert st is not None and st["stop_after_ms"] == 0.0 and "watchdog" in st["why"]
    assert metrics.stall_before_stop(wd, [[1.218678, 120.0]]) is None  # shorter than the 250 ms watchdog
    assert metrics.stall_before_stop({**wd, "value": 1.0}, [[1.218678, 290.7]]) is None  # over-travel: not the stall
    miss = {"reason": "consecutive deadline misses", "t_s": 5.0}
    assert metrics.stall_before_stop(miss, [[5.0, 160.0]])["ms"] == 160.0
    assert metrics.stall_before_stop(miss, [[5.0, 100.0]]) is None
    assert spoiled_by_a_stall({"supervisor_stop_s": None, "supervisor_stop_after_stall": {"ms": 1}}) is None


@pytest.mark.parametrize("bad", ["0", "11", "1.5", "x"])
def test_attempts_is_validated(bad):
    from spm_cli.main import build_parser

    with pytest.raises(SystemExit):
        build_parser().parse_args(["demo", "--attempts", bad])
