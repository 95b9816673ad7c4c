"""Tracking away from stalls: the figure that separates the controller from this machine's stalls."""

import numpy as np
import pytest

from experiments import metrics
from servo_loop import record as R


def _cols(n=1000, stall_at=400, late_ms=30.0, err_m=1e-3):
    c = {k: np.zeros(n) for k in R.COLUMNS}
    c["t_s"] = np.arange(n) * 1e-3
    c["tick"] = np.arange(n, dtype=float)
    c["wake_late_us"][stall_at] = late_ms * 1e3
    after = (c["t_s"] >= c["t_s"][stall_at]) & (c["t_s"] < c["t_s"][stall_at] + 0.1)
    c["pose_true_z"][after] = err_m  # an error only in the stall's aftermath
    c["pose_true_x"][:] = 2e-4  # and a steady one everywhere
    return c, after


def test_the_error_of_a_stalls_aftermath_is_left_out():
    c, after = _cols()
    a = metrics.rms_away_from_stalls(c)
    assert a["z_mm"] == 0.0
    assert a["x_mm"] == pytest.approx(0.2)
    assert a["fraction_of_ticks"] == pytest.approx(1 - (after.sum() + 2) / after.size)
    whole = np.sqrt(np.mean((c["pose_true_z"] * 1e3) ** 2))
    assert whole > 0.3  # while the whole-run figure carries it


def test_short_late_wakeups_are_not_stalls():
    c, _ = _cols(late_ms=4.0)
    a = metrics.rms_away_from_stalls(c)
    assert a["fraction_of_ticks"] == 1.0
    assert a["z_mm"] == pytest.approx(np.sqrt(100 / 1000))


def test_another_runs_stalls_can_be_applied():
    c, _ = _cols(late_ms=0.0)
    keep = metrics.away_from_stalls(c, stall_t_s=np.array([0.4]))
    assert not keep[400:500].any() and keep[:398].all() and keep[500:].all()


def test_a_stop_soon_after_a_long_enough_stall_is_put_down_to_it():
    stalls = [[1.0, 8.0], [2.0, 45.0], [2.3, 21.0], [6.0, 70.0]]
    soft = {"reason": "leg soft limit", "t_s": 2.4, "leg": 4, "value": 0.80003}
    # the longest stall of 20 ms or more that the stop came within 0.5 s after, and the burst
    st = metrics.stall_before_stop(soft, stalls)
    assert {k: st[k] for k in ("t_s", "ms", "stop_after_ms", "stalled_ms", "stalls")} == pytest.approx(
        {"t_s": 2.0, "ms": 45.0, "stop_after_ms": 400.0, "stalled_ms": 66.0, "stalls": 2})
    assert metrics.stall_before_stop({**soft, "t_s": 2.6}, stalls)["ms"] == 21.0  # the 45 ms one is 0.6 s back
    assert st["why"] == "a stall holds the last force for its whole length"
    # a short stall alone does not count, nor one more than 0.5 s before, nor one after the stop
    assert metrics.stall_before_stop({**soft, "t_s": 1.1}, stalls) is None
    assert metrics.stall_before_stop({**soft, "t_s": 2.9}, stalls) is None
    assert metrics.stall_before_stop({**soft, "t_s": 5.99}, stalls) is None
    # only the stops a stall can cause by itself; no stop, no stall
    for reason in ("ok", "drive fault", "consecutive deadline misses", "snapshot age", "encoder jump"):
        assert metrics.stall_before_stop({**soft, "reason": reason}, stalls) is None
    for reason in metrics.STALL_CAUSED_STOPS:
        assert metrics.stall_before_stop({**soft, "reason": reason}, stalls) is not None
    assert metrics.stall_before_stop(None, stalls) is None
    assert metrics.stall_before_stop(soft, []) is None and metrics.stall_before_stop(soft, None) is None


def test_the_human_summary_says_which_stall_preceded_a_stop():
    from spm_cli.commands.sim_cmd import summary_table

    c, _ = _cols()
    s = metrics.summarize(c, "enhanced", 0.06, 1e-3, None)
    s["staleness_ms"] = {"p50": 4.0, "p99": 6.0, "max": 6.0}
    s["supervisor_stop_s"] = 0.45
    s["supervisor"] = {"reason": "leg soft limit", "t_s": 0.45, "leg": 4, "value": 0.80003}
    s["supervisor_stop_after_stall"] = metrics.stall_before_stop(s["supervisor"], [[0.4, 30.0]])
    text = summary_table(s)
    assert "STOPPED by the supervisor at t = 0.450 s: leg soft limit (leg 4, length 0.80003 m)" in text
    assert "50 ms after a 30 ms stall of this machine (it ended at t = 0.400 s): a stall holds" in text
    s["supervisor_stop_after_stall"] = metrics.stall_before_stop(s["supervisor"], [[0.1, 6.0], [0.4, 30.0]])
    assert ("50 ms after a 30 ms stall of this machine (it ended at t = 0.400 s; 36 ms of stalls in the 500 ms "
            "before the stop)") in summary_table(s)
    s["supervisor_stop_after_stall"] = None
    assert "stall of this machine" not in summary_table(s)
    s["supervisor"]["snapshot"] = {"seq": 1566, "server_id": "dynamics-server/0a1b2c3d", "status": "fresh",
                                   "age_ms": 2.5}
    assert "  dynamics in use: snapshot seq 1566 of server dynamics-server/0a1b2c3d, 2.50 ms old (fresh)" in \
        summary_table(s)
    s["supervisor"]["snapshot"] = {"seq": None, "server_id": None, "status": "fallback", "age_ms": 300.0}
    assert "  dynamics in use: fallback dynamics (no server snapshot)" in summary_table(s)


def test_boundary_exits_in_a_run_without_any_stall_are_all_away_from_one():
    # a launch with no stall at all but some ticks outside the boundary layer crashed the summary
    c, _ = _cols(late_ms=0.0)
    c["s1"][100:110] = 1.0
    b = metrics.boundary_exits_vs_stalls(c, s0_mps=0.01)
    assert b == {"ticks_outside": 10, "not_near_stall": 10, "stalls": 0, "window_ms": 50.0}
