"""The simulated dynamics link delivers snapshots exactly as each timing model says."""

import numpy as np
import pytest

from experiments.simulate import RunOptions, simulate
from dynamics_server.timing import StalenessModel
from spm_model import OptionError


def _stale(model, duration=0.5, seed=0):
    _, c = simulate(RunOptions(staleness=model, duration_s=duration, seed=seed))
    return c["staleness_ms"][c["t_s"] >= 0.05], c


def test_none_is_zero_staleness():
    s, _ = _stale("none")
    assert np.all(s == 0.0)


@pytest.mark.parametrize("d", [0, 3, 17])
def test_const_is_exactly_d(d):
    s, _ = _stale(f"const:{d}")
    assert np.all(s == float(d))


def test_uniform_stays_within_bounds():
    s, _ = _stale("uniform:2:6")
    assert s.min() >= 2.0 and s.max() <= 6.0 + 1.0  # a tick may keep a snapshot until the next one lands


def test_period_separates_update_period_from_latency():
    s, c = _stale("period:10:4")
    assert s.min() == pytest.approx(4.0) and s.max() == pytest.approx(13.0)
    new = c["snap_new"][c["t_s"] >= 0.05] > 0
    assert np.all(np.diff(np.flatnonzero(new)) == 10)


def test_pc_model_is_the_papers_pc():
    s, c = _stale("pc:2:3", duration=2.0)
    gaps = np.diff(np.flatnonzero(c["snap_new"] > 0))
    assert gaps.min() >= 2 and gaps.max() <= 3  # a cycle takes 2-3 ms
    assert 3.0 <= np.median(s) <= 5.0 and s.max() <= 6.0  # 2-3 ms compute plus the time in use


def test_frozen_never_updates():
    _, c = simulate(RunOptions(staleness="frozen", duration_s=0.3))
    assert np.all(c["snap_new"] == 0)
    assert np.all(np.diff(c["staleness_ms"]) > 0)  # grows with every tick


@pytest.mark.parametrize("bad", ["pc", "pc:3:2", "const:-1", "uniform:1", "period:0:2", "wat:1", "trace:/nonexistent",
                                 "const:nan"])
def test_bad_models_are_refused(bad):
    with pytest.raises(OptionError, match="--staleness"):
        StalenessModel.parse(bad)
