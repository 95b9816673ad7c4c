"""Dynamics proven against independent physics: SPD inertia, ID undoes FD, energy balance."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings

from tests.support.strategies import poses, twists
from spm_model import PlatformModel, default_params, layout as L
from spm_model import dynamics as dyn


@given(poses(), twists())
def test_joint_inertia_is_symmetric_positive_definite(model, pose, twist):
    d = model.joint_dynamics(pose, twist)
    assert d.rcond > 0
    assert np.array_equal(d.M, d.M.T)
    w = np.linalg.eigvalsh(d.M)
    assert w.min() > model.vector[L.M_A]  # at least the rotor inertia on every leg


@given(poses(), twists(), twists(lin=3.0, ang=10.0))
def test_inverse_dynamics_returns_the_forces_forward_dynamics_was_given(model, pose, twist, acc):
    u = model.inverse_dynamics(pose, twist, acc, wrench=np.array([30.0, -20.0, 5.0, 2.0, -1.0, 3.0]))
    back = model.forward_dynamics(pose, twist, u, wrench=np.array([30.0, -20.0, 5.0, 2.0, -1.0, 3.0]))
    assert np.allclose(back, acc, atol=1e-9 * (1 + np.abs(acc).max()))


@given(poses(), twists(), twists(lin=3.0, ang=10.0))
def test_joint_space_form_reproduces_inverse_dynamics(model, pose, twist, acc):
    # eq. (1): u = M lddot + V + G, up to the plant-only Coulomb term
    d = model.joint_dynamics(pose, twist)
    ld, jdn = model.leg_rates(pose, twist)
    lacc = d.J @ acc + jdn
    u = model.inverse_dynamics(pose, twist, acc)
    coulomb = model.vector[L.F_C] * np.tanh(ld / model.vector[L.V_C])
    assert np.allclose(d.M @ lacc + d.V + d.G + coulomb, u, atol=1e-8 * (1 + np.abs(u).max()))


@given(poses())
def test_gravity_term_is_the_static_force(model, pose):
    d = model.joint_dynamics(pose)
    assert np.allclose(d.G, model.static_forces(pose), atol=1e-9)
    assert np.allclose(d.V, 0.0, atol=1e-12)


@given(poses(), twists())
def test_kinetic_energy_from_the_inertia_matches_each_bodys_own_velocity(model, pose, twist):
    from spm_model.reference import mechanical_energy

    t, u = model.energy(pose, twist)
    tr, ur = mechanical_energy(model.vector, pose, twist, model.gravity)
    assert t == pytest.approx(tr, rel=1e-12, abs=1e-12)
    assert u == pytest.approx(ur, rel=1e-12)


def _energy_run(dt_s, duration_s=0.25):
    """RK4 with held forces, friction off; returns (delta E, work) over the run."""
    p = default_params()
    p = p.replace(actuator=dataclasses.replace(p.actuator, viscous_friction_nspm=0.0, coulomb_friction_n=0.0))
    m = PlatformModel(p)
    v = m.vector
    w = dyn.DynamicsWork()
    state = np.concatenate([m.home, [0.05, -0.04, 0.03, 0.2, -0.1, 0.3]])
    base = m.static_forces(m.home)
    wrench = np.array([15.0, -10.0, 0.0, 1.0, 0.5, -2.0])
    g = m.gravity

    def power(s, u):
        ld, _ = m.leg_rates(s[:6], s[6:])
        return u @ ld + wrench @ s[6:]

    def deriv(s, u):
        d = np.empty(12)
        dyn.state_derivative(v, s, u, wrench, g, d, w.dyn, w.piv)
        return np.append(d, power(s, u))

    e0 = sum(m.energy(state[:6], state[6:]))
    work = 0.0
    n = int(round(duration_s / dt_s))
    for k in range(n):
        t = k * dt_s
        u = base + np.array([20, -15, 10, 5, -25, 12.0]) * np.sin(2 * np.pi * 3 * t + np.arange(6))
        y = np.append(state, 0.0)
        k1 = deriv(y[:12], u)
        k2 = deriv(y[:12] + 0.5 * dt_s * k1[:12], u)
        k3 = deriv(y[:12] + 0.5 * dt_s * k2[:12], u)
        k4 = deriv(y[:12] + dt_s * k3[:12], u)
        y = y + dt_s / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        state, work = y[:12], work + y[12]
        assert m.ik(state[:6]).violations == 0, "the test motion must stay inside the workspace"
    e1 = sum(m.energy(state[:6], state[6:]))
    return e1 - e0, work


@settings(max_examples=1)
@given(poses())
def test_energy_balance_with_friction_off(model, _):
    de, work = _energy_run(1e-4)
    assert abs(work) > 1.0  # the forces did real work
    assert abs(de - work) <= 1e-6 * abs(work)


def test_rk4_step_kernel_matches_a_numpy_rk4_of_the_same_derivative(model):
    v = model.vector
    w = dyn.DynamicsWork()
    s = np.concatenate([model.home, [0.05, -0.04, 0.03, 0.2, -0.1, 0.3]])
    u = model.static_forces(model.home) + 10.0
    z = np.zeros(6)
    a = s.copy()
    dyn.rk4_step(v, a, u, z, model.gravity, 1e-3, 2, w.rk, w.piv)
    b = s.copy()
    h = 5e-4
    for _ in range(2):
        def f(y):
            d = np.empty(12)
            dyn.state_derivative(v, y, u, z, model.gravity, d, w.dyn, w.piv)
            return d
        k1 = f(b)
        k2 = f(b + h / 2 * k1)
        k3 = f(b + h / 2 * k2)
        k4 = f(b + h * k3)
        b = b + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert np.allclose(a, b, rtol=0, atol=1e-14)


def test_base_acceleration_acts_as_dalembert_force_on_every_body(model):
    # a base accelerating at a_b is gravity g - a_b: holding the platform still relative to the
    # base under a_b = +x needs the same forces as a tilted gravity
    ab = np.array([2.0, 0.0, 0.0])
    g = dyn.gravity_vector(model.vector, ab)
    assert np.allclose(g, [-2.0, 0.0, -model.vector[L.GRAV]])
    z = np.zeros(6)
    u = model.inverse_dynamics(model.home, z, z, gvec=g)
    # the legs must push the platform along +x to carry it with the base: J^T (u - G) is between
    # the platform's own m a_b and that of every moving body
    d = model.joint_dynamics(model.home)
    fx = (d.J.T @ (u - d.G))[0]
    total = model.vector[L.M_P] + 6 * (model.vector[L.M_1] + model.vector[L.M_2])
    assert model.vector[L.M_P] * 2.0 < fx < total * 2.0


def test_end_stop_pushes_back_only_beyond_the_stroke(model):
    v = model.vector
    out = np.empty(6)
    inside = np.full(6, 0.85)
    dyn.passive_leg_force(v, inside, np.zeros(6), out)
    assert np.allclose(out, 0.0)
    over = inside.copy()
    over[2] = v[L.L_MAX] + 1e-3
    dyn.passive_leg_force(v, over, np.zeros(6), out)
    # the motor needs more force to push into the bumper: passive is positive there
    assert out[2] == pytest.approx(v[L.K_ES] * 1e-3) and np.allclose(np.delete(out, 2), 0)
