"""Each numba kernel against its plain-numpy reference (spm_model.reference)."""

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from tests.support.strategies import poses, twists
from spm_model import dynamics as dyn
from spm_model import kinematics as kin
from spm_model import linalg
from spm_model import reference as ref


@given(st.floats(-1, 1), st.floats(-1, 1), st.floats(-3, 3))
def test_rotation_and_euler_rate_matrix(a, b, g):
    R, E = np.empty((3, 3)), np.empty((3, 3))
    kin.rotation_matrix(a, b, g, R)
    kin.euler_rate_matrix(a, b, g, E)
    assert np.allclose(R, ref.rotation_matrix(a, b, g), atol=1e-15)
    assert np.allclose(E, ref.euler_rate_matrix(a, b, g), atol=1e-15)


@given(poses(), twists())
def test_ik_jacobian_velocity_terms(model, pose, twist):
    w = kin.KinematicsWork()
    bad = kin.leg_geometry(model.vector, pose, w.R, w.arms, w.units, w.lengths)
    R, arms, units, lengths, bad_ref = ref.leg_geometry(model.vector, pose)
    assert bad == bad_ref
    assert np.allclose(w.lengths, lengths, atol=1e-15) and np.allclose(w.units, units, atol=1e-15)
    kin.leg_jacobian(w.units, w.arms, w.J)
    assert np.allclose(w.J, ref.leg_jacobian(units, arms), atol=1e-15)
    kin.leg_velocity_terms(w.units, w.arms, w.lengths, twist, w.ldot, w.jdot_nu)
    ld, jdn = ref.leg_velocity_terms(units, arms, lengths, twist)
    assert np.allclose(w.ldot, ld, atol=1e-14) and np.allclose(w.jdot_nu, jdn, atol=1e-13)


@given(poses(), twists())
def test_forward_kinematics(model, pose, twist):
    rate = ref.twist_to_pose_rate(pose, twist)
    guess = pose - 2e-3 * rate
    lengths = ref.leg_geometry(model.vector, pose)[3]
    f = model.fk(lengths, guess)
    p, it, res, ok = ref.forward_kinematics(model.vector, lengths, guess)
    assert f.converged == ok and f.iterations == it
    assert np.allclose(f.pose, p, atol=1e-12)


@given(poses(), twists(), twists(lin=2.0, ang=5.0))
def test_legs_from_pose_derivatives(model, pose, rate, acc):
    l, ld, ldd, bad = model.legs_from_pose_derivatives(pose, rate, acc)
    rl, rld, rldd, rbad = ref.legs_from_pose_derivatives(model.vector, pose, rate, acc)
    assert bad == rbad
    assert np.allclose(l, rl, atol=1e-15) and np.allclose(ld, rld, atol=1e-13) and np.allclose(ldd, rldd, atol=1e-11)


@given(poses(), twists())
def test_task_mass_matrix(model, pose, twist):
    # the kernel's closed form (m2 I + k P per leg) against explicit body Jacobians
    w = dyn.DynamicsWork()
    R, arms, units, lengths, _ = ref.leg_geometry(model.vector, pose)
    Mx = np.empty((6, 6))
    dyn._task_mass_matrix(model.vector, R, arms, units, lengths, Mx, np.empty(36))
    assert np.allclose(Mx, ref.task_mass_matrix(model.vector, pose), atol=1e-12)
    del w


@given(poses(), twists(), twists(lin=3.0, ang=8.0))
def test_generalized_force_and_joint_space_terms(model, pose, twist, acc):
    v, g = model.vector, model.gravity
    R, arms, units, lengths, _ = ref.leg_geometry(v, pose)
    Q = np.empty(6)
    dyn._generalized_force(v, R, arms, units, lengths, twist, acc, g, Q)
    assert np.allclose(Q, ref.generalized_force(v, pose, twist, acc, g), atol=1e-10)
    d = model.joint_dynamics(pose, twist)
    M, V, G, J = ref.joint_space_dynamics(v, pose, twist, g)
    assert np.allclose(d.M, M, atol=1e-10) and np.allclose(d.V, V, atol=1e-10) and np.allclose(d.G, G, atol=1e-10)


@given(poses(), twists(), twists(lin=3.0, ang=8.0))
def test_inverse_and_forward_dynamics(model, pose, twist, acc):
    v, g = model.vector, model.gravity
    wrench = np.array([10.0, -20.0, 5.0, 1.0, 2.0, -3.0])
    u = model.inverse_dynamics(pose, twist, acc, wrench)
    assert np.allclose(u, ref.inverse_dynamics(v, pose, twist, acc, wrench, g), atol=1e-9)
    a = model.forward_dynamics(pose, twist, u + 7.0, wrench)
    assert np.allclose(a, ref.forward_dynamics(v, pose, twist, u + 7.0, wrench, g), atol=1e-9)


@given(poses(), twists())
def test_mechanical_energy(model, pose, twist):
    t, u = model.energy(pose, twist)
    tr, ur = ref.mechanical_energy(model.vector, pose, twist, model.gravity)
    assert np.isclose(t, tr, rtol=1e-12, atol=1e-14) and np.isclose(u, ur, rtol=1e-12)


@given(st.lists(st.floats(-10, 10), min_size=42, max_size=42))
def test_lu_solve_inverse_and_spd_check(vals):
    a = np.array(vals[:36]).reshape(6, 6) + 8 * np.eye(6)
    b = np.array(vals[36:])
    lu, piv, x = a.copy(), np.empty(6, dtype=np.int64), np.empty(6)
    rc = linalg.lu_factor(lu, piv)
    assert rc > 0
    linalg.lu_solve(lu, piv, b, x)
    assert np.allclose(x, np.linalg.solve(a, b), atol=1e-9)
    inv = np.empty((6, 6))
    linalg.lu_inverse(lu, piv, inv, np.empty(12))
    assert np.allclose(inv, np.linalg.inv(a), atol=1e-9)
    s = a @ a.T
    assert linalg.is_symmetric_positive_definite(s, np.empty((6, 6)), 1e-12) == bool(np.linalg.eigvalsh(s).min() > 0)
    assert not linalg.is_symmetric_positive_definite(s - (np.linalg.eigvalsh(s).min() + 1.0) * np.eye(6),
                                                     np.empty((6, 6)), 1e-12)


def test_lu_reports_singular_matrix():
    a = np.ones((6, 6))
    assert linalg.lu_factor(a, np.empty(6, dtype=np.int64)) < 1e-12
