"""The servo loop's timing policy: absolute deadlines, skipped (not bunched) misses, measured dt."""

import numpy as np
import pytest

from experiments.simulate import RunOptions, SimulationSetup
from protocol.codec import ServoStateEncoder, decode_servo_state, encode
from protocol.messages import ServoState
from servo_loop.clock import VirtualClock
from servo_loop.histograms import LatencyHistogram


def _run_with_stall(at_ms, stall_ms, duration=0.3):
    setup = SimulationSetup(RunOptions(duration_s=duration, staleness="pc:2:3"))
    clock = VirtualClock()
    clock.add_stall(at_ms * 1_000_000, stall_ms * 1_000_000)
    loop, _ = setup.build(clock=clock)
    stats = loop.run()
    return loop, stats, loop.record.columns()


def test_a_stall_skips_the_missed_deadlines_and_counts_them():
    loop, stats, c = _run_with_stall(100, 50)
    ticks = c["tick"].astype(int)
    assert np.all(np.diff(ticks) >= 1)
    jumps = np.diff(ticks)[np.diff(ticks) > 1]
    assert len(jumps) == 1 and jumps[0] == 51  # woke 50 ms late at deadline ~101: the next tick is 151
    assert stats.deadline_misses == 50
    assert stats.stalls == 1 and stats.longest_stall_ms == pytest.approx(50.0, abs=1.0)
    # no bunching: after the stall the ticks are back on the 1 ms grid, one per period
    after = c["t_s"][ticks > 151]
    assert np.allclose(np.diff(after), 1e-3)
    # the integrators saw the real elapsed time
    assert c["dt_us"][np.argmax(np.diff(ticks)) + 1] == pytest.approx(51_000, abs=1)


def test_the_plant_runs_through_the_stall_as_real_hardware_would():
    # the force is held for the whole stall; the platform moves meanwhile (nothing is paused)
    loop, stats, c = _run_with_stall(100, 50)
    i = int(np.flatnonzero(np.diff(c["tick"]) > 1)[0])
    moved = abs(c["pose_true_x"][i + 1] - c["pose_true_x"][i])
    assert moved > 1e-4


def test_latency_histogram_percentiles_are_within_a_bin_of_numpy():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.lognormal(3.0, 1.0, 20000), rng.uniform(1000, 50000, 200)])
    h = LatencyHistogram()
    for v in x:
        h.add(float(v))
    for q in (50, 99):
        assert h.percentile(q) == pytest.approx(np.percentile(x, q), rel=0.05)
    assert h.max == x.max() and h.n == x.size


def test_fast_state_encoder_gives_the_bytes_of_the_general_encoder():
    s = ServoState.empty()
    s.run_id, s.seq, s.sample_time_ns, s.drive_state, s.drive_status = 2 ** 63 + 5, 123, 10 ** 15, 4, 7 << 8
    s.legs_m[:] = np.linspace(0.8, 0.9, 6)
    s.leg_rates_mps[:] = np.linspace(-0.1, 0.1, 6)
    enc = ServoStateEncoder()
    assert enc(s) == encode(s)
    assert decode_servo_state(enc(s)).seq == 123
    s.leg_rates_mps[2] = np.nan  # falls back to the general encoder, which refuses it
    with pytest.raises(ValueError):
        enc(s)


def test_a_stall_past_the_end_misses_only_the_runs_own_deadlines():
    # woken 30 ms late 10 ms before the end: 10 deadlines were missed, not 30, and the lateness is kept
    loop, stats, c = _run_with_stall(290, 30)
    assert stats.ticks + stats.deadline_misses == loop.n_ticks
    assert stats.end_late_ns == 30_000_000
    assert c["tick"][-1] < 290
    loop, stats, _ = _run_with_stall(100, 50)
    assert stats.end_late_ns == 0  # ended on a tick


def _prepare_calls(setup_kwargs=None, stall=None, stop_at=None, drive_prepare=True):
    setup = SimulationSetup(RunOptions(duration_s=0.1, staleness="pc:2:3", **(setup_kwargs or {})))
    clock = VirtualClock()
    if stall is not None:
        clock.add_stall(*stall)
    loop, _ = setup.build(clock=clock)
    calls = []
    real = loop.drive.prepare

    def prepare(sample_ns):
        calls.append((loop.stats.ticks, sample_ns))
        if drive_prepare:
            real(sample_ns)

    loop.drive.prepare = prepare
    if stop_at is not None:
        def before_tick(lp, k, wake):
            if k == stop_at:
                lp.request_stop("test")
        loop.before_tick = before_tick
    loop.run()
    return loop, calls, loop.record.columns()


def test_the_loop_names_each_coming_deadline_to_the_drive_once_while_it_waits():
    loop, calls, c = _prepare_calls()
    assert len(calls) == loop.n_ticks == loop.stats.ticks
    # before tick k (k ticks done) the loop names deadline k, the instant it will read at
    assert [n for n, _ in calls] == list(range(loop.n_ticks))
    assert [t for _, t in calls] == [loop.t0_ns + k * loop.period_ns for k in range(loop.n_ticks)]
    assert np.all(np.isfinite(c["prepare_us"])) and np.all(c["prepare_us"] >= 0)


def test_the_simulation_is_the_same_bit_for_bit_with_the_drive_preparing_or_not():
    _, _, with_ = _prepare_calls()
    _, calls, without = _prepare_calls(drive_prepare=False)
    assert calls  # the loop named its deadlines; the drive ignored them
    timing = {"read_us", "poll_us", "update_us", "write_us", "publish_us", "compute_us", "prepare_us"}
    for k in with_:
        if k not in timing:
            np.testing.assert_array_equal(with_[k], without[k], err_msg=k)


def test_no_prepare_inside_the_margin_nor_after_a_stop_request():
    from servo_loop.drive import PREPARE_MARGIN_NS

    # a stall that ends 0.1 ms before a deadline: the next deadline is then too near to prepare
    P = 1_000_000
    loop, calls, c = _prepare_calls(stall=(50 * P, 30 * P + P - PREPARE_MARGIN_NS // 3))
    k_after = int(np.flatnonzero(np.diff(c["tick"]) > 1)[0]) + 1  # the tick that woke from the stall
    assert loop.stats.ticks == len(calls) + 1
    assert np.isnan(c["prepare_us"][k_after + 1]) and np.isfinite(c["prepare_us"][k_after])
    loop, calls, _ = _prepare_calls(stop_at=40)
    assert loop.stats.ticks == 41 and len(calls) == 41  # the 41 ticks' own; none before the stop
