"""Injected faults, each provoked in deterministic simulation; the supervisor's reaction asserted."""


import numpy as np
import pytest

from experiments.simulate import RunOptions, SimulationSetup
from hil.disturbance import Disturbance
from servo_loop.clock import VirtualClock
from servo_loop.drive import DriveState, FaultCode
from servo_loop.supervisor import REASONS
from spm_model import OptionError


def _run(at_s=None, action=None, duration=2.0, clock=None, setup=None, **opts):
    setup = setup or SimulationSetup(RunOptions(duration_s=duration, **opts))
    loop, plant = setup.build(clock=clock)
    if action is not None:
        at = int(round(at_s * 1e3))
        loop.before_tick = lambda lp, k, wake: action(lp, wake) if k == at else None
    stats = loop.run()
    c = loop.record.columns()
    g = plant.params.geometry
    legs = np.column_stack([c[f"l_true{j + 1}"] for j in range(6)])
    hard = (g.stroke_min_m - g.end_stop_travel_m, g.stroke_max_m + g.end_stop_travel_m)
    return loop, stats, c, legs, hard


def _assert_quick_stopped(loop, stats, c, legs, hard, reason, after_s):
    sup = loop.supervisor.verdict.describe()
    assert sup["reason"] == reason, sup
    assert sup["t_s"] >= after_s - 1e-9
    assert stats.stopped_reason.startswith("supervisor: quick stop: " + reason)
    assert loop.drive.state in (DriveState.SWITCH_ON_DISABLED, DriveState.FAULT)  # disabled, brakes on
    assert c["t_s"][-1] < 1.9  # the run ended after the stop, not at its planned end
    assert legs.min() > hard[0] and legs.max() < hard[1]  # never past the hard stops
    code = [k for k, v in REASONS.items() if v == reason][0]
    assert np.any(c["supervisor"] == code)  # recorded in the per-tick record


def test_encoder_jump_is_caught_and_the_platform_stopped():
    def jump(lp, wake):
        lp.drive.encoder_offset_counts[1] += 5000  # 10.4 mm in one tick

    r = _run(1.0, jump)
    _assert_quick_stopped(*r, "encoder jump", 1.0)
    assert r[0].supervisor.verdict.describe()["leg"] == 2


def test_frozen_encoder_is_caught_within_its_limit():
    def freeze(lp, wake):
        lp.drive.encoder_frozen[2] = True

    loop, *rest = r = _run(1.0, freeze)
    _assert_quick_stopped(*r, "frozen encoder", 1.0)
    assert loop.supervisor.verdict.describe()["leg"] == 3
    assert loop.supervisor.verdict.describe()["t_s"] < 1.0 + 0.5  # 50 ms of no counts while the command moved


def test_drive_fault_is_reported_and_ends_the_run():
    r = _run(1.0, lambda lp, wake: lp.drive.inject_fault(wake))
    _assert_quick_stopped(*r, "drive fault", 1.0)
    assert r[0].drive.state == DriveState.FAULT and r[0].drive.fault_code == FaultCode.INJECTED


def test_sustained_force_saturation_is_caught():
    # a constant 2.5 kN at the centroid from t = 1 s: the legs cannot hold it within 720 N
    setup = SimulationSetup(RunOptions(duration_s=2.0, disturbance="none"))
    setup.disturbance = Disturbance("push", table_t=[0, 0.999, 1.0, 10], table_v=[[0] * 9, [0] * 9, [2500] + [0] * 8,
                                                                                 [2500] + [0] * 8])
    r = _run(setup=setup)
    loop = r[0]
    assert loop.supervisor.verdict.describe()["reason"] in ("force saturation", "tracking error", "leg soft limit")
    _assert_quick_stopped(*r, loop.supervisor.verdict.describe()["reason"], 1.0)
    # the stop names the dynamics whose forces were commanded: the snapshot, its server and its age
    snap = loop.stop_snapshot
    assert snap["status"] == "fresh" and 0 <= snap["seq"] <= loop.active.seq and snap["server_id"] == "sim"
    assert 0.0 <= snap["age_ms"] <= 10.0


def test_saturation_across_a_stall_is_counted_in_ticks_not_wall_time():
    # a 1.5 kN push for 30 ms saturates the legs; a 30 ms stall of the machine falls at its end,
    # and the catch-up after it saturates again. In wall time the clipped commands span more than
    # the 50 ms limit; as control effort they are fewer than 50 ticks, and the run goes on.
    clk = VirtualClock()
    clk.add_stall(990_000_000, 30_000_000)
    setup = SimulationSetup(RunOptions(duration_s=2.0, disturbance="none"))
    z, p = [0] * 9, [1500] + [0] * 8
    setup.disturbance = Disturbance("push", table_t=[0, 0.96, 0.9601, 0.99, 0.9901, 10], table_v=[z, z, p, p, z, z])
    loop, stats, c, legs, hard = _run(clock=clk, setup=setup)
    clipped = (c["write_status"].astype(int) & 4) > 0
    ticks = np.flatnonzero(clipped)
    run = ticks[ticks >= ticks[np.searchsorted(c["t_s"][ticks], 0.95)]]  # the clipped commands around the stall
    assert np.all(np.diff(run) == 1)  # consecutive ticks
    span_s = c["t_s"][run[-1]] - c["t_s"][run[0]]
    assert span_s > loop.supervisor.lim.saturation_s  # a wall-time rule would have stopped the platform
    assert run.size < loop.supervisor.lim.saturation_s / 1e-3
    assert loop.supervisor.verdict.describe()["reason"] == "ok" and stats.deadline_misses == 30
    assert c["t_s"][-1] == pytest.approx(2.0)


def test_a_50_ms_servo_stall_is_survived_counted_and_recovered_from():
    clk = VirtualClock()
    clk.add_stall(1_000_000_000, 50_000_000)
    loop, stats, c, legs, hard = _run(clock=clk)
    assert loop.supervisor.verdict.describe()["reason"] == "ok"
    assert stats.deadline_misses == 50 and stats.stalls == 1
    assert loop.drive.watchdog_trips == 0
    e = np.abs(c["pose_true_x"] - c["pose_des_x"])
    assert e[c["t_s"] > 1.3].max() < 1.5e-3  # back to normal tracking within 0.25 s
    assert c["t_s"][-1] == pytest.approx(2.0)


def test_after_a_90_ms_stall_the_smooth_reentry_keeps_the_platform_within_its_limits():
    # at t = 6.1 s of the paper's run a 90 ms stall leaves the legs ~14 mm off. The reaching law
    # alone catches up at 0.5 m/s and overshoots into a soft limit; re-armed, the alleviation
    # brings the legs back with their rate continuous and the run goes on.
    from servo_loop.controllers import ControllerConfig, SmcGains

    out = {}
    for reentry in (50.0, np.inf):
        clk = VirtualClock()
        clk.add_stall(6_100_000_000, 90_000_000)
        setup = SimulationSetup(RunOptions(duration_s=7.0))
        setup.controller_cfg = ControllerConfig(kind="enhanced", smc=SmcGains(reentry_after_ms=reentry))
        loop, stats, c, legs, hard = _run(clock=clk, setup=setup)
        out[reentry] = (loop.supervisor.verdict.describe()["reason"], loop.controller.reentries, np.abs(c["ld_meas1"]).max())
        assert legs.min() > hard[0] and legs.max() < hard[1]
    assert out[50.0][0] == "ok" and out[50.0][1] == 1
    assert out[np.inf][0] != "ok" and out[np.inf][1] == 0


def test_a_soak_re_arms_after_a_breach_and_resumes_tracking():
    # a 200 ms stall: the supervisor stops the platform (consecutive misses). With a re-arm policy
    # (soak runs) the loop holds 1 s, enables the drive again, resumes the command from the breach
    # and tracks as before; without one the run ends at the stop.
    from servo_loop.rearm import RearmPolicy

    def run(rearm):
        clk = VirtualClock()
        clk.add_stall(3_000_000_000, 200_000_000)
        setup = SimulationSetup(RunOptions(duration_s=8.0, trajectory="aggressive:0.6", disturbance="none"))
        loop, plant = setup.build(clock=clk, rearm=RearmPolicy() if rearm else None)
        return loop, loop.run(), loop.record.columns()

    loop, stats, c = run(True)
    assert loop.rearm.count == 1 and loop.rearm.history[0]["reason"] == "consecutive deadline misses"
    h = loop.rearm.history[0]
    assert h["resumed_s"] - h["stopped_s"] >= RearmPolicy().hold_s
    assert stats.stopped_reason == "end of run" and c["t_s"][-1] == pytest.approx(8.0)
    t = c["t_s"]
    after = t > h["resumed_s"] + 0.5
    for ax in ("x", "y", "z"):
        e = np.abs(c[f"pose_true_{ax}"] - c[f"pose_des_{ax}"])
        assert e[after].max() < 2 * e[t < 2.9].max() + 1e-4, ax  # tracking as before the stall
    held = (t > h["stopped_s"]) & (t < h["resumed_s"])
    assert np.all(c["drive_state"][held] != int(DriveState.OPERATION_ENABLED))  # disabled while held
    loop, stats, c = run(False)
    assert stats.stopped_reason.startswith("supervisor: quick stop: consecutive deadline misses")
    assert c["t_s"][-1] < 4.0


def test_a_stall_longer_than_the_watchdog_trips_the_drive_and_it_stops_itself():
    clk = VirtualClock()
    clk.add_stall(1_000_000_000, 600_000_000)
    loop, stats, c, legs, hard = _run(clock=clk)
    assert loop.drive.watchdog_trips == 1 and loop.drive.fault_code == FaultCode.COMMUNICATION
    assert loop.supervisor.verdict.describe()["reason"] == "drive fault"
    assert legs.min() > hard[0] and legs.max() < hard[1]
    assert loop.drive.over_travel_events == 0


def test_a_command_into_an_end_stop_is_refused_before_anything_starts(tmp_path):
    f = tmp_path / "deep.csv"
    f.write_text("t,x,y,z,alpha,beta,gamma\n0,0,0,0,0,0,0\n1,0,0,-0.047,0,0,0\n2,0,0,0,0,0,0\n")
    with pytest.raises(OptionError, match="soft margin"):
        SimulationSetup(RunOptions(trajectory=str(f), duration_s=2.0))


def test_a_command_driving_a_leg_into_its_end_stop_at_run_time_is_stopped_at_the_soft_limit():
    # from t = 1 s leg 1's command ramps 20 mm past the stroke (a corrupted command, as a bug or a bad
    # interpolation would produce): the controller drives the leg out; the soft limit must stop it
    def corrupt(lp, wake):
        L = lp.trajectory
        n = L.l.shape[0] - 1000
        L.l[1000:, 0] = L.l[1000, 0] + np.linspace(0, 0.1, n)  # 0.1 m/s outward
        L.ld[1000:, 0] = 0.1

    loop, stats, c, legs, hard = r = _run(1.0, corrupt)
    _assert_quick_stopped(*r, "leg soft limit", 1.0)
    assert loop.supervisor.verdict.describe()["leg"] == 1
    assert loop.drive.over_travel_events == 0


@pytest.mark.parametrize("l_d_m, vel_mps, breach", [(0.8930, 0.0, False), (0.8930, -0.01, False),
                                                     (0.8930, 0.01, True), (0.8940, 0.0, True)])
def test_a_leg_beyond_its_soft_limit_may_be_brought_back_but_not_pushed_on(l_d_m, vel_mps, breach):
    # leg 1 stopped 0.2 mm beyond the upper soft limit (0.8933 m here): with its command back
    # inside and not moving outward it is being brought back (a re-armed soak); otherwise a breach
    from servo_loop.supervisor import leg_checks

    pos, vel, l_d = np.full(6, 0.85), np.zeros(6), np.full(6, 0.85)
    pos[0], vel[0], l_d[0] = 0.8935, vel_mps, l_d_m
    out = np.zeros(3)
    hit = leg_checks(np.zeros(6, dtype=np.int64), np.zeros(6, dtype=np.int64), False, pos, vel, l_d, np.zeros(6),
                     np.zeros(6), 2e-6, 1e-3, 1.0, 0.80, 0.8933, 0.6, 0.025, 0.05, 0.02, np.full(6, np.nan), out)
    assert hit == breach
    if breach:
        assert out[0] == 5.0 and out[1] == 0
