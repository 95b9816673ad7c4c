"""The suite's motion checks (``hil.conformance``) compare runs on their samples' own times, and still catch what they were written for.

On a real clock the ten ticks of one run do not last as long as those of another (a stall, a
late wake-up), so comparing the counts after N ticks across runs compared different
durations: the CANopen drive failed the peak-force and non-finite checks with the same,
correctly clipped force moving the legs 672 counts in one run and 1,020 in another. The
checks now compare each run's acceleration, fitted to its samples on their own times, and the
quick stop's speeds are taken over the samples' times. Here: the simulated drive on a clock
whose ticks last 1.0-1.4 periods passes them (its counts after N ticks do differ by more than
the old 2%), and drives that do not clip, drop a command above the peak, or apply zero on a
NaN still fail them.
"""

from __future__ import annotations

import numpy as np
import pytest

from hil.conformance import DriveConformance, DriveUnderTest, Harness
from hil.plant import Plant
from hil.sim_drive import SimulatedDrive
from servo_loop.clock import VirtualClock
from servo_loop.drive import Status


class UnclippedDrive(SimulatedDrive):
    """Reports LIMITED above the peak, but applies up to twice it (the bug the peak check exists for)."""

    def write(self, force_n, now_ns):
        over = isinstance(force_n, np.ndarray) and force_n.shape == (6,) and bool(np.all(np.isfinite(force_n))) \
            and bool(np.any(np.abs(force_n) > self.peak_force_n))
        p = self.peak_force_n
        self.peak_force_n = 2.0 * p
        try:
            st = super().write(force_n, now_ns)
        finally:
            self.peak_force_n = p
        return st | int(Status.LIMITED) if over else st


class DroppingDrive(SimulatedDrive):
    """A command above the peak is reported LIMITED but not applied: the previous one keeps acting."""

    def __init__(self, plant):
        super().__init__(plant)
        self._kept = None

    def write(self, force_n, now_ns):
        if isinstance(force_n, np.ndarray) and force_n.shape == (6,) and np.any(np.abs(force_n) > self.peak_force_n):
            kept = self._kept if self._kept is not None else np.zeros(6)
            return super().write(kept, now_ns) | int(Status.LIMITED)
        self._kept = np.array(force_n, dtype=float) if isinstance(force_n, np.ndarray) else None
        return super().write(force_n, now_ns)


class ZeroOnNanDrive(SimulatedDrive):
    """A non-finite command is reported NON_FINITE but zero force is applied instead of keeping the previous one."""

    def write(self, force_n, now_ns):
        if isinstance(force_n, np.ndarray) and force_n.shape == (6,) and not np.all(np.isfinite(force_n)):
            return super().write(np.zeros(6), now_ns) | int(Status.NON_FINITE)
        return super().write(force_n, now_ns)


class LateClock(VirtualClock):
    """Virtual time whose wake-ups come 0-40% of a period late, differently in each instance (a real clock's ticks)."""

    runs = 0

    def __init__(self, start_ns: int = 0):
        super().__init__(start_ns)
        LateClock.runs += 1
        self._rng = np.random.default_rng(LateClock.runs)

    def sleep_until(self, deadline_ns: int) -> int:
        return super().sleep_until(deadline_ns + int(self._rng.integers(0, 400_000)))


def _make_dut(drive_cls=SimulatedDrive, clock_cls=VirtualClock):
    made: list[Harness] = []

    def make() -> Harness:
        d = drive_cls(Plant())
        h = Harness(DriveUnderTest(drive=d, clock=clock_cls(start_ns=5_000_000_000), inject_fault=d.inject_fault,
                                   still_tolerance_counts=0))
        made.append(h)
        return h

    return make, made


SUITE = DriveConformance()


@pytest.mark.parametrize("direction", ["extend", "retract"])
def test_the_peak_check_passes_a_clipping_drive_whose_ticks_vary(direction):
    make, made = _make_dut(clock_cls=LateClock)
    SUITE.test_force_above_peak_is_limited_and_accelerates_no_faster(make, direction)


def test_counts_after_ten_ticks_differ_between_runs_on_such_a_clock():
    # what the old check compared: the same clipped force, three runs, ten ticks each
    moves = []
    for _ in range(3):
        make, _ = _make_dut(clock_cls=LateClock)
        h = make()
        h.open()
        h.enable()
        c0 = h.counts()
        h.run(np.full(6, h.peak), 10)
        moves.append((h.counts() - c0).max())
    spread = (max(moves) - min(moves)) / max(moves)
    assert spread > 0.02, f"counts after 10 ticks {moves}: the old 2% comparison would not have failed"


def test_the_peak_check_catches_a_drive_that_does_not_clip():
    make, _ = _make_dut(UnclippedDrive)
    with pytest.raises(AssertionError, match="above: "):
        SUITE.test_force_above_peak_is_limited_and_accelerates_no_faster(make, "extend")


def test_the_peak_check_catches_a_drive_that_drops_the_command():
    make, _ = _make_dut(DroppingDrive)
    with pytest.raises(AssertionError, match="clipped, not dropped"):
        SUITE.test_force_above_peak_is_limited_and_accelerates_no_faster(make, "extend")


def test_the_non_finite_check_passes_a_drive_whose_ticks_vary():
    make, _ = _make_dut(clock_cls=LateClock)
    SUITE.test_non_finite_command_is_refused_and_previous_kept(make, "nan")


@pytest.mark.parametrize("bad", ["nan", "all_nan"])
def test_the_non_finite_check_catches_a_drive_that_applies_zero(bad):
    make, _ = _make_dut(ZeroOnNanDrive)
    with pytest.raises(AssertionError, match=f"with {bad}"):
        SUITE.test_non_finite_command_is_refused_and_previous_kept(make, bad)


@pytest.mark.parametrize("lead_in", ["coasting", "accelerating"])
def test_the_quick_stop_check_passes_a_drive_whose_ticks_vary(lead_in):
    make, _ = _make_dut(clock_cls=LateClock)
    SUITE.test_quick_stop_comes_to_rest_and_disables(make(), lead_in)


def test_speeds_on_sample_times_are_the_nominal_ones_on_a_virtual_clock():
    make, _ = _make_dut()
    h = make()
    hist = [np.full(6, k * k, dtype=np.int64) for k in range(21)]
    times = [5_000_000_000 + k * h.period for k in range(21)]
    assert np.array_equal(h.leg_speeds(hist, 10), h.leg_speeds(hist, 10, times))  # bit for bit
    times[5] = times[4]  # a stale read repeats a sample: its window counts one period
    assert np.all(np.isfinite(h.leg_speeds(hist, 1, times)))
