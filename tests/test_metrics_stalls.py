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
