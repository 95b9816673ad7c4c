"""The simulated plant: integration, disturbances and their signs, end stops, brakes."""

import math

import numpy as np
import pytest

from hil.disturbance import csv_disturbance, paper_base_motion, paper_forces
from hil.plant import BRAKED, TORQUE, Plant
from hil.sim_drive import SimulatedDrive
from servo_loop.drive import DriveState, EncoderSample, Status
from spm_model import OptionError, PlatformModel


def _run(plant, u_fn, seconds, dt=1e-3, mode=TORQUE):
    for i in range(int(round(seconds / dt))):
        plant.advance(dt, mode, u_fn(plant, i * dt))


def test_one_ms_substeps_match_fine_substeps():
    # the default 1 ms RK4 substep against 0.1 ms, closed loop on the paper's experiment
    import dataclasses

    from experiments.simulate import RunOptions, SimulationSetup, simulate

    out = []
    for sub in (1e-3, 1e-4):
        opts = RunOptions(duration_s=2.0)
        setup = SimulationSetup(opts)
        setup.plant_cfg = dataclasses.replace(setup.plant_cfg, max_substep_s=sub)
        _, c = simulate(opts, setup, warm=sub == 1e-3)
        out.append(np.column_stack([c[f"pose_true_{k}"] for k in ("x", "y", "z", "alpha", "beta", "gamma")]))
    assert np.abs(out[0][:, :3] - out[1][:, :3]).max() < 2e-6  # m (one encoder count)
    assert np.abs(out[0][:, 3:] - out[1][:, 3:]).max() < 1e-5  # rad


def test_static_forces_hold_the_platform_still():
    p = Plant()
    m = PlatformModel()
    hold = m.static_forces(m.home)
    _run(p, lambda pl, t: hold, 0.5)
    assert np.abs(p.pose - m.home).max() < 1e-9


def test_a_positive_x_force_at_the_centroid_pushes_the_platform_to_plus_x():
    d = paper_forces()
    assert d.evaluate([0.5])[0, 0] == pytest.approx(180 * math.sin(0.43 * math.pi) + 120 * math.sin(0.63 * math.pi))
    p = Plant(disturbance=d)
    m = PlatformModel()
    hold = m.static_forces(m.home)
    _run(p, lambda pl, t: hold, 0.3)  # d_x > 0 for t in (0, 0.3 s]
    assert p.pose[0] > 1e-3


def test_base_motion_acts_as_the_dalembert_force_with_the_corrected_amplitude():
    d = paper_base_motion()
    t = np.linspace(0.1, 10, 50)
    a = d.evaluate(t)
    # x_b = -0.385 sin(0.86 pi t) - 0.12 sin(1.26 pi t): xddot_b = +0.385 w^2 sin + ...
    w1, w2, w3, w4 = 0.86 * np.pi, 1.26 * np.pi, 1.06 * np.pi, 1.74 * np.pi
    assert np.allclose(a[:, 6], 0.385 * w1 ** 2 * np.sin(w1 * t) + 0.12 * w2 ** 2 * np.sin(w2 * t))
    assert np.allclose(a[:, 7], 0.211 * w3 ** 2 * np.sin(w3 * t) + 0.048 * w4 ** 2 * np.sin(w4 * t))
    # on the 64 kg payload that is -(22.a) to within the paper's rounding (and 92 N vs 80 N)
    f = -64.0 * a[:, 6]
    assert np.allclose(f, -paper_forces().evaluate(t)[:, 0], atol=1.0)
    # and it moves the platform opposite to the base's acceleration
    p = Plant(disturbance=d)
    m = PlatformModel()
    hold = m.static_forces(m.home)
    _run(p, lambda pl, t: hold, 0.3)
    assert p.pose[0] < -1e-3


def test_csv_disturbance_is_interpolated_and_validated(tmp_path):
    f = tmp_path / "d.csv"
    f.write_text("t,fx,fy,fz,mx,my,mz,abx,aby,abz\n0,0,0,0,0,0,0,0,0,0\n1,100,0,0,0,0,0,0,0,2\n")
    d = csv_disturbance(f)
    v = d.evaluate([0.25, 2.0])
    assert v[0, 0] == pytest.approx(25.0) and v[0, 8] == pytest.approx(0.5) and np.all(v[1] == 0)
    bad = tmp_path / "bad.csv"
    bad.write_text("t,fx\n0,1\n")
    with pytest.raises(OptionError, match="--disturbance"):
        csv_disturbance(bad)


def test_brakes_hold_the_platform():
    p = Plant()
    _run(p, lambda pl, t: np.full(6, 700.0), 0.2, mode=BRAKED)
    assert np.abs(p.pose - PlatformModel().home).max() == 0.0


@pytest.mark.parametrize("force", [250.0, 720.0, -720.0])
def test_end_stop_is_modelled_and_the_hard_stop_never_passed(force):
    # a constant force on every leg drives the platform into its end stops at up to ~2 m/s
    from hil.plant import FLAG_OVER_TRAVEL

    p = Plant()
    g = p.params.geometry
    legs = np.empty(6)
    hi, lo, flags = 0.0, 1.0, 0
    for i in range(1500):
        flags |= p.advance(1e-3, TORQUE, np.full(6, force))
        p.legs(legs)
        hi, lo = max(hi, legs.max()), min(lo, legs.min())
    assert hi < g.stroke_max_m + g.end_stop_travel_m + 1e-7 and lo > g.stroke_min_m - g.end_stop_travel_m - 1e-7
    if force > 0:
        assert hi > g.stroke_max_m  # it did reach the bumper
    else:
        assert lo < g.stroke_min_m
    if force == 250.0:
        assert not flags & FLAG_OVER_TRAVEL  # the bumper alone stopped a slow approach
    else:
        assert flags & FLAG_OVER_TRAVEL  # a fast one met the hard stop (the drive faults on it)
    assert np.abs(p.twist).max() < 2e-2  # at rest against the stops


def test_quick_stop_decelerates_then_holds():
    m = PlatformModel()
    plant = Plant()
    drive = SimulatedDrive(plant)
    s = EncoderSample()
    t = 0
    drive.open(t)
    drive.enable(t)
    hold = m.static_forces(m.home)
    for i in range(200):  # get the platform moving upward
        t += 1_000_000
        drive.read(t, s)
        drive.write(hold + 60.0, t)
    ld = np.empty(6)
    v0 = np.abs(plant.leg_rates(ld)).max()
    assert v0 > 0.05
    assert not drive.quick_stop(t) & Status.REFUSED and drive.state == DriveState.QUICK_STOP_ACTIVE
    speeds = []
    for i in range(1500):
        t += 1_000_000
        drive.read(t, s)
        assert drive.write(hold, t) & Status.NOT_ENABLED
        speeds.append(np.abs(plant.leg_rates(ld)).max())
        if drive.state == DriveState.SWITCH_ON_DISABLED:
            break
    assert drive.state == DriveState.SWITCH_ON_DISABLED and drive.brakes_engaged
    assert speeds[-1] < 0.003
    assert i * 1e-3 < v0 / plant.config.quick_stop_decel_mps2 + 0.5  # within the ramp time plus settling
