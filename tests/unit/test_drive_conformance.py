"""Drive conformance: the generic suite over every registered drive factory, then the simulated drive's own checks.

Sections:

1. ``TestDriveConformance`` -- the reusable suite (``hil/conformance.py``), public
   contract only, run for the built-in simulated drive and for every factory named by
   ``SPM_DRIVE_FACTORY=module:callable[,...]``::

       SPM_DRIVE_FACTORY=mydrive:make pytest tests/unit/test_drive_conformance.py -k mydrive

   Known deviations of a factory run as ``xfail(strict=True)`` for that factory only.
2. The registry itself (environment variable parsing, factory return forms, an end-to-end run
   of the suite against a factory named only by the environment variable).
3. SIMULATED-DRIVE-SPECIFIC checks (``hil.sim_drive``): encoder quantisation against the
   plant's true lengths, the DAC, the holding brakes, over-travel.
4. The contract module itself (``servo_loop.drive``): the pure CiA 402 state machine, and the
   gaps found in it (all since fixed).
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from hil.conformance import (ENV_VAR, EXPECTED_TRANSITIONS, ConformanceConfigError, DriveConformance,
                               DriveUnderTest, Harness, all_factories, as_drive_under_test, call_factory, conformance_fixtures,
                               factories_from_env, simulated_drive)
from servo_loop.drive import Cia402StateMachine, DriveCommand, DriveState, FaultCode, N_AXES, Status

S, C = DriveState, DriveCommand

# ====================================================================== 1. the generic suite
# The one place where factories come from: the built-in registry plus SPM_DRIVE_FACTORY.
_SPECS = all_factories()


# the same fixtures as `spm drive-check`'s (one definition, hil.conformance.conformance_fixtures)
dut_spec, make_dut, dut = conformance_fixtures(_SPECS)


class TestDriveConformance(DriveConformance):
    """Every test of :class:`drive_conformance.DriveConformance`, once per registered factory."""


# ====================================================================== 2. the registry
def test_env_var_names_factories_comma_separated():
    specs = factories_from_env({ENV_VAR: " hil.conformance:simulated_drive , servo_loop.clock:VirtualClock,"})
    assert [s.name for s in specs] == ["hil.conformance:simulated_drive", "servo_loop.clock:VirtualClock"]
    assert specs[0].make is simulated_drive
    assert factories_from_env({}) == [] and factories_from_env({ENV_VAR: ""}) == []


@pytest.mark.parametrize("entry", ["no_colon", ":make", "hil.conformance:", "no_such_module_xyz:make",
                                   "hil.conformance:no_such_factory", "hil.conformance:ENV_VAR"])
def test_env_var_errors_are_reported(entry):
    with pytest.raises(ConformanceConfigError, match=ENV_VAR):
        factories_from_env({ENV_VAR: entry})


def test_factory_names_must_be_unique():
    with pytest.raises(ConformanceConfigError, match="unique"):
        all_factories({ENV_VAR: "hil.conformance:simulated_drive,hil.conformance:simulated_drive"})


def test_a_factory_may_return_a_plain_tuple():
    from hil.plant import Plant
    from hil.sim_drive import SimulatedDrive
    from servo_loop.clock import VirtualClock

    drive = SimulatedDrive(Plant())
    dut = as_drive_under_test((drive, VirtualClock()))
    assert isinstance(dut, DriveUnderTest) and dut.inject_fault == drive.inject_fault  # found on the drive
    dut = as_drive_under_test((SimulatedDrive(Plant()), time.monotonic_ns))  # a bare now_ns callable
    t0 = dut.clock.now_ns()
    assert dut.clock.sleep_until(t0 + 200_000) >= t0 + 200_000
    from servo_loop.clock import RealClock

    dut = as_drive_under_test(SimulatedDrive(Plant()))  # a bare drive: the real clock
    assert isinstance(dut.clock, RealClock) and dut.inject_fault is not None
    # the servo's factory convention, make_drive(params, ...), gets the default parameters
    made = call_factory(lambda params, disturbance="none": SimulatedDrive(Plant(params)))
    assert isinstance(made, SimulatedDrive)
    with pytest.raises(ConformanceConfigError):
        as_drive_under_test("not a drive")
    with pytest.raises(ConformanceConfigError):
        as_drive_under_test((object(), VirtualClock()))


@pytest.mark.skipif(bool(os.environ.get(ENV_VAR)), reason="already running under SPM_DRIVE_FACTORY")
def test_suite_runs_against_a_factory_named_only_by_the_env_var(tmp_path):
    # a "real drive" module outside the project, found through the working directory
    (tmp_path / "mydrive.py").write_text(textwrap.dedent("""
        from hil.plant import Plant
        from hil.sim_drive import SimulatedDrive
        from servo_loop.clock import VirtualClock

        def make():
            return SimulatedDrive(Plant()), VirtualClock(start_ns=123_000_000)
    """))
    here = Path(__file__).resolve()
    env = {**os.environ, ENV_VAR: "mydrive:make"}
    env.pop("PYTHONPATH", None)
    r = subprocess.run([sys.executable, "-m", "pytest", str(here), "-q", "-p", "no:cacheprovider", "-k",
                        "mydrive and (test_open_ends_in_switch_on_disabled and fresh or test_transition_matrix)"],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "36 passed" in r.stdout, r.stdout[-2000:]  # 1 open + 35 (state, command) pairs


# ====================================================================== 3. SIMULATED-DRIVE-SPECIFIC
# Not part of the contract: these use hil.sim_drive's truth (drive.plant, true_lengths,
# brakes_engaged, dac_step_n) and would not apply to a real drive.
@pytest.fixture
def sim():
    h = Harness(simulated_drive())
    yield h
    h.close()


def test_sim_metres_per_count_and_peak_force_are_the_papers(sim):
    assert sim.drive.metres_per_count == 0.025 / 12000
    assert sim.drive.peak_force_n == 720.0


def test_sim_encoder_counts_are_the_floor_of_the_true_length(sim):
    q = sim.mpc
    sim.open()
    sim.enable()

    def check():
        true = sim.drive.true_lengths
        np.testing.assert_array_equal(sim.sample.counts, np.floor(true / q).astype(np.int64))
        np.testing.assert_array_equal(sim.sample.position_m, (sim.sample.counts + 0.5) * q)
        assert np.all(np.abs(sim.sample.position_m - true) <= 0.5 * q + 1e-15)

    check()
    for force in (sim.hold + 90.0, sim.hold - 90.0, sim.hold + np.array([60, -60, 30, -30, 0, 10.0])):
        for _ in range(25):
            sim.tick(force)
            check()


def test_sim_dac_quantises_the_force_to_its_step(sim):
    d = sim.drive
    step = d.dac_step_n
    assert step == pytest.approx(2 * 720.0 / 2 ** 12)  # 12-bit DAC over +-peak: 0.3516 N
    sim.open()
    sim.enable()
    f = sim.hold + np.array([0.1, 0.2, 0.17, -0.17, 0.5, -0.51])
    assert sim.write(f) == 0
    sim.tick(None)  # the plant integrates the held command
    np.testing.assert_allclose(d.plant.u_app, np.round(f / step) * step, rtol=0, atol=1e-9)
    assert np.all(np.abs(d.plant.u_app - f) <= step / 2 + 1e-9)
    sim.write(np.array([720.0, -720.0, 719.9, -719.9, 0.0, 1e9]))
    sim.tick(None)
    np.testing.assert_allclose(d.plant.u_app, [720.0, -720.0, 720.0, -720.0, 0.0, 720.0], atol=1e-9)


def test_sim_brakes_release_on_the_first_valid_write_after_enable(sim):
    d = sim.drive
    sim.open()
    assert d.brakes_engaged
    assert not d.enable(sim.now) & Status.REFUSED
    assert d.brakes_engaged, "enabling alone must not release the brakes"
    pose0 = d.plant.pose.copy()
    sim.step(20)
    sim.read()
    np.testing.assert_array_equal(d.plant.pose, pose0)  # enabled but nothing written: held
    assert sim.write(np.full(N_AXES, np.nan)) & Status.NON_FINITE
    assert d.brakes_engaged, "a refused (non-finite) command must not release the brakes"
    sim.step(20)
    sim.read()
    np.testing.assert_array_equal(d.plant.pose, pose0)
    assert sim.write(sim.hold) == 0
    assert not d.brakes_engaged
    sim.run(sim.hold + 50.0, 10)
    assert not d.brakes_engaged
    d.disable(sim.now)
    assert d.brakes_engaged and np.all(d.plant.twist == 0.0)


def test_sim_static_load_holds_the_platform_still(sim):
    sim.open()
    sim.enable()
    c0 = sim.counts()
    sim.run(sim.hold, 300)
    np.testing.assert_array_equal(sim.counts(), c0)  # DAC error 0.18 N < 10 N Coulomb friction


def test_sim_over_travel_faults_brakes_and_recovers_after_reset(sim):
    d = sim.drive
    sim.open()
    sim.enable()
    out = sim.run(np.full(N_AXES, -d.peak_force_n), 200, until=lambda h: h.drive.state != S.OPERATION_ENABLED)
    assert d.state == S.FAULT and d.fault_code == FaultCode.OVER_TRAVEL, (d.state, d.fault_code)
    assert len(out) < 100 and d.over_travel_events == 1
    assert d.brakes_engaged
    legs = d.true_lengths
    assert legs.min() >= d.plant.hard_min - 1e-6  # the hard stop is never passed
    assert not sim.drive.fault_reset(sim.now) & Status.REFUSED
    for rs, _ in sim.run(sim.hold, 50):  # braked at the stop: no new fault
        assert not rs & Status.FAULT
    sim.enable()
    c0 = sim.counts()
    sim.run(sim.hold + 100.0, 30)  # and it drives out of the stop
    assert d.state == S.OPERATION_ENABLED and np.all(sim.counts() > c0)


def test_sim_quick_stop_follows_the_drive_ramp(sim):
    d = sim.drive
    sim.open()
    sim.enable()
    sim.run(sim.hold + 120.0, 60)
    sim.tick(sim.hold)
    rates = np.empty(6)
    v0 = np.abs(d.plant.leg_rates(rates)).max()
    assert v0 > 0.1
    d.quick_stop(sim.now)
    out = sim.run(sim.hold, 2000, until=lambda h: h.drive.state != S.QUICK_STOP_ACTIVE)
    assert d.state == S.SWITCH_ON_DISABLED and d.brakes_engaged
    ramp_s = v0 / d.plant.config.quick_stop_decel_mps2
    assert ramp_s * 0.8 <= len(out) * 1e-3 <= ramp_s + 0.3


def test_sim_enable_when_already_enabled_keeps_the_brakes_released(sim):
    sim.open()
    sim.enable()
    assert not sim.drive.brakes_engaged
    sim.drive.enable(sim.now)
    assert sim.drive.state == S.OPERATION_ENABLED
    assert not sim.drive.brakes_engaged


# ====================================================================== 4. the contract module (servo_loop/drive.py)
_FAULTY = (S.FAULT, S.FAULT_REACTION_ACTIVE)


@pytest.mark.parametrize("state", list(DriveState), ids=lambda s: s.name)
def test_state_machine_table_is_the_contract(state):
    for cmd in DriveCommand:
        sm = Cia402StateMachine()
        sm.state = state
        st = sm.apply(cmd)
        if state == S.FAULT and cmd == C.FAULT_RESET:
            expected = S.SWITCH_ON_DISABLED
        elif state in _FAULTY or state == S.NOT_READY_TO_SWITCH_ON:
            expected = None
        else:
            expected = EXPECTED_TRANSITIONS.get((state, cmd))
        if expected is None:
            assert st & Status.REFUSED and sm.state == state, (state.name, cmd.name, st)
            assert bool(st & Status.FAULT) == (state in _FAULTY)
        else:
            assert st == Status.OK and sm.state == expected, (state.name, cmd.name, st)


@pytest.mark.parametrize("state", [s for s in DriveState if s not in _FAULTY], ids=lambda s: s.name)
def test_state_machine_faults_latch(state):
    sm = Cia402StateMachine()
    sm.state = state
    sm.fault(FaultCode.ENCODER)
    assert sm.state == S.FAULT_REACTION_ACTIVE and sm.fault_code == FaultCode.ENCODER
    assert sm.apply(C.FAULT_RESET) & Status.REFUSED  # not while the reaction runs
    sm.fault(FaultCode.OVER_CURRENT)
    assert sm.fault_code == FaultCode.ENCODER  # the first cause is kept
    sm.fault_reaction_done()
    assert sm.state == S.FAULT and sm.status_bits() == int(Status.FAULT)
    sm.quick_stop_done()
    assert sm.state == S.FAULT
    assert sm.apply(C.FAULT_RESET, fault_condition_cleared=False) & Status.REFUSED and sm.state == S.FAULT
    assert sm.apply(C.FAULT_RESET) == Status.OK and sm.state == S.SWITCH_ON_DISABLED
    assert sm.fault_code == FaultCode.NONE


def test_state_machine_power_up_and_status_bits():
    sm = Cia402StateMachine()
    assert sm.state == S.NOT_READY_TO_SWITCH_ON
    sm.power_up_done()
    assert sm.state == S.SWITCH_ON_DISABLED and not sm.enabled
    for state in DriveState:
        sm.state = state
        bits = sm.status_bits()
        assert type(bits) is int
        assert bits == {S.FAULT: 2, S.FAULT_REACTION_ACTIVE: 2, S.QUICK_STOP_ACTIVE: 32}.get(state, 0)
    sm.state = S.QUICK_STOP_ACTIVE
    sm.quick_stop_done()
    assert sm.state == S.SWITCH_ON_DISABLED


def test_disable_in_fault_reports_refused(sim):
    sim.open()
    sim.drive.inject_fault(sim.now)
    assert sim.drive.state == S.FAULT
    assert sim.drive.disable(sim.now) & Status.REFUSED


def test_unknown_command_value_is_refused_not_raised(sim):
    sim.open()
    try:
        st = sim.drive.command(99, sim.now)
    except ValueError as e:
        raise AssertionError(f"command(99) raised {e!r}") from e
    assert st & Status.REFUSED and sim.drive.state == S.SWITCH_ON_DISABLED


# ---- Drive.prepare: the plant integrated ahead to the next deadline, while the loop waits
def _twin_sims():
    a, b = Harness(simulated_drive()), Harness(simulated_drive())
    for h in (a, b):
        h.open()
        h.enable()
    return a, b


def _force(h, i):
    return h.hold + 60.0 * np.sin(np.arange(N_AXES) + 0.05 * i)


def test_sim_prepare_then_read_on_time_is_the_read_alone_bit_for_bit():
    # the command latched by the last write holds until the next one: integrating to the deadline
    # while waiting is the very integration the read would do then
    a, b = _twin_sims()
    try:
        for i in range(200):
            b.drive.prepare(b.now + b.period)
            for h in (a, b):
                h.tick(_force(h, i))
            np.testing.assert_array_equal(b.drive.plant.state, a.drive.plant.state)
            np.testing.assert_array_equal(b.sample.counts, a.sample.counts)
        assert np.abs(a.drive.plant.pose - a.model.home).max() > 1e-4  # it moved
    finally:
        a.close()
        b.close()


def test_sim_prepare_then_a_late_read_integrates_only_the_lateness():
    # woken 0.2 ms after the prepared deadline every tick: the read adds the lateness, a short
    # step, and the motion is the plant's to its own accuracy (tests/unit/test_plant.py: one encoder
    # count, 1e-5 rad) against a 10 us-substep reference, as the unprepared read's is
    from hil.plant import Plant, PlantConfig
    from hil.sim_drive import SimulatedDrive
    from servo_loop.clock import VirtualClock

    a, b = _twin_sims()
    d = SimulatedDrive(Plant(config=PlantConfig(max_substep_s=1e-5)))
    ref = Harness(DriveUnderTest(drive=d, clock=VirtualClock(start_ns=5_000_000_000)))
    ref.open()
    ref.enable()
    try:
        for i in range(100):
            b.drive.prepare(b.now + b.period)
            for h in (a, b, ref):
                h.now += h.period + 200_000
                h.clock.sleep_until(h.now)
                h.read()
                h.write(_force(h, i))
            assert b.sample.sample_time_ns == a.sample.sample_time_ns == a.now
        truth = ref.drive.plant.pose
        assert np.abs(truth - a.model.home).max() > 1e-4  # it moved
        for h in (a, b):
            err = h.drive.plant.pose - truth
            assert np.abs(err[:3]).max() < 2e-6 and np.abs(err[3:]).max() < 1e-5, err
        np.testing.assert_array_equal(b.drive.true_lengths, b.drive.plant.legs(np.zeros(6)))
    finally:
        for h in (a, b, ref):
            h.close()


def test_sim_prepare_does_not_pass_a_latched_write_or_go_back(sim):
    h = sim
    h.open()
    h.enable()
    h.step()
    h.read()
    t_plant = h.drive.plant.t_s
    h.now += 600_000  # a replayed tick that wrote 0.6 ms after its read ...
    h.write(h.hold + 50.0)
    h.drive.prepare(h.now - 300_000)  # ... named a deadline before that write: nothing is done
    assert h.drive.plant.t_s == t_plant
    h.drive.prepare(h.now - 2 * h.period)  # an instant in the past: nothing either
    assert h.drive.plant.t_s == t_plant
    h.drive.prepare(h.now + 400_000)  # the next deadline: integrated to it, the write taking effect
    assert h.drive.plant.t_s == pytest.approx(t_plant + 1e-3, abs=1e-12)
    step = h.drive.dac_step_n
    np.testing.assert_allclose(h.drive.plant.u_app, np.round((h.hold + 50.0) / step) * step, atol=1e-9)


def test_sim_a_command_after_prepare_acts_from_the_prepared_instant(sim):
    # documented: as a distributed-clock drive applies its controlword at the next sync instant
    h = sim
    h.open()
    h.enable()
    h.run(h.hold + 80.0, 20)  # moving
    h.drive.prepare(h.now + h.period)
    t_plant = h.drive.plant.t_s
    assert not h.drive.disable(h.now + 100_000) & Status.REFUSED
    assert h.drive.brakes_engaged and np.all(h.drive.plant.twist == 0.0)
    assert h.drive.plant.t_s == t_plant  # not rolled back, not integrated further
    h.step()
    assert not h.read() & Status.STALE_SAMPLE
