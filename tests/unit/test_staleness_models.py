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
    assert 3.0 <= np.median(s) <= 5.0 and s.max() <= 7.0  # 2-3 ms compute, 0.3 ms transport, the time in use


def test_pc0_is_the_pc_model_without_transport_and_pc_with_zero_transport_is_pc0():
    s0, c0 = _stale("pc0:2:3", duration=2.0)
    _, cz = _stale("pc:2:3:0", duration=2.0)
    for k in c0:
        if not k.endswith("_us") and k not in ("wake_ns",):
            assert np.array_equal(c0[k], cz[k], equal_nan=True), k
    gaps = np.diff(np.flatnonzero(c0["snap_new"] > 0))
    assert gaps.min() >= 2 and gaps.max() <= 3
    assert np.median(s0) == 4.0 and s0.max() <= 6.0


@pytest.mark.parametrize("up,down", [(0.2, 0.1), (0.6, 0.6), (1.5, 0.3)])
def test_pc_transport_delays_both_messages(up, down):
    """A snapshot is computed from a state at least ``up`` old at its cycle's start, and lands ``down`` after it."""
    _, c = _stale(f"pc:2:3:{up}:{down}", duration=2.0)
    _, c0 = _stale("pc0:2:3", duration=2.0)
    new = c["snap_new"] > 0
    age = c["staleness_ms"][new]  # at arrival: the transport up, the 2-3 ms cycle, the transport down, the tick
    assert age.min() >= 2.0 + up + down - 1e-9 and age.max() <= 3.0 + up + down + 2.0 + 1e-9
    assert np.mean(age) > np.mean(c0["staleness_ms"][c0["snap_new"] > 0]) + 0.5 * (up + down)
    assert np.all(c["snap_transport_us"][new] >= down * 1e3 - 1e-6)  # publish -> use includes the way back


def test_the_default_pc_model_has_the_measured_transport():
    m = StalenessModel.parse("pc:2:3")
    assert (m.up_ms, m.down_ms) == (0.2, 0.1) and m.text() == "pc:2:3"
    assert StalenessModel.parse("pc:2:3:0.5") == StalenessModel("pc", 2.0, 3.0, None, 0.5, 0.5)
    assert StalenessModel.parse(StalenessModel.parse("pc:1:4:0.3:0.7").text()) == StalenessModel("pc", 1, 4, None, 0.3,
                                                                                                 0.7)
    s, _ = _stale("pc:2:3", duration=2.0)
    assert np.median(s) == 5.0  # spm launch here: 5-6 ms (docs/architecture.md); pc0:2:3 gives 4


def test_frozen_never_updates():
    _, c = simulate(RunOptions(staleness="frozen", duration_s=0.3))
    assert np.all(c["snap_new"] == 0)
    assert np.all(np.diff(c["staleness_ms"]) > 0)  # grows with every tick


@pytest.mark.parametrize("bad", ["pc", "pc:3:2", "const:-1", "uniform:1", "period:0:2", "wat:1", "trace:/nonexistent",
                                 "const:nan", "pc:2:3:10.5", "pc:2:3:1:2:3", "pc0:2:3:0", "pc0:2", "pc0:0:0"])
def test_bad_models_are_refused(bad):
    with pytest.raises(OptionError, match="--staleness"):
        StalenessModel.parse(bad)
