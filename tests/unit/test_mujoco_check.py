"""The project's closed-chain dynamics checked against an independent MuJoCo model of the same platform.

MuJoCo builds the open tree (legs on U-joints with slides, platform on a free joint) and gives its
mass matrix, bias and passive forces and site Jacobians; ``tests/support/mujoco_platform.py`` closes the six
S-joint loops exactly with a KKT system. See ``docs/mujoco_check.md`` for the measured figures.
Every case is drawn from a fixed seed.
"""

from __future__ import annotations

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from tests.support.mujoco_platform import (  # noqa: E402  (after the importorskip on purpose)
    MujocoPlatform, check_params, check_states, errors, general_params, relative_error)
from spm_model import PlatformModel  # noqa: E402

N_STATES = 24
SEED = 20240611
TOL = 0.01  # the acceptance criterion: 1 % of the norm of the compared vector
# What this check actually reaches is ~1e-11 (docs/mujoco_check.md); a bound far below 1 % keeps a
# real modelling error from hiding under the acceptance criterion.
TIGHT = 1e-7


@pytest.fixture(scope="module")
def setup():
    p = check_params()
    model = PlatformModel(p)
    return model, MujocoPlatform(p), check_states(model, N_STATES, SEED)


@pytest.fixture(scope="module")
def general():
    p = general_params()
    model = PlatformModel(p)
    return model, MujocoPlatform(p), check_states(model, 12, SEED + 1)


def test_cases_are_inside_the_workspace_and_moving(setup):
    model, _, cases = setup
    assert len(cases) >= 20
    for pose, twist, *_ in cases:
        assert model.ik(pose).violations == 0  # end stops inactive
        assert np.linalg.norm(twist[:3]) > 0.01 and np.linalg.norm(twist[3:]) > 0.05


def test_state_mapping_assembles_the_mechanism_and_reproduces_the_twist(setup):
    model, mjp, cases = setup
    for pose, twist, *_ in cases:
        d = mjp.set_state(pose, twist)
        assert mjp.constraint_residual(d) < 1e-12  # every piston tip on its platform joint
        Jc = mjp._jc(d)
        assert np.abs(Jc @ d.qvel).max() < 1e-12  # leg rates consistent with the platform twist
        ik = model.ik(pose)
        assert np.allclose(d.qpos[mjp.qs], ik.lengths_m, atol=1e-14, rtol=0)
        ld, _ = model.leg_rates(pose, twist)
        assert np.allclose(d.qvel[mjp.slide], ld, atol=1e-13, rtol=0)
        # MuJoCo's own velocity of each platform joint site is v + omega x r from the project's twist
        jp = np.zeros((3, mjp.nv))
        for i in range(6):
            mujoco.mj_jacSite(mjp.m, d, jp, None, mjp.pj[i])
            assert np.allclose(jp @ d.qvel, twist[:3] + np.cross(twist[3:], ik.arms_m[i]), atol=1e-13, rtol=0)
        # and the centroid's twist comes back from the free joint
        assert np.allclose(d.xpos[mjp.body], pose[:3], atol=1e-15)
        assert np.allclose(mjp.to_twist_rate(d.qvel, d), twist, atol=1e-14)  # same map as for qacc


def test_forward_dynamics_matches_mujoco(setup):
    model, mjp, cases = setup
    e = errors(model, mjp, cases)
    for k, (pose, twist, u, w, _) in enumerate(cases):
        a_p = model.forward_dynamics(pose, twist, u, wrench=w)
        a_m = mjp.kkt_twist_rate(pose, twist, u, wrench=w)
        assert relative_error(a_p, a_m) <= TOL, (k, a_p, a_m)
    assert e["fd"].max() <= TIGHT, e["fd"]
    assert e["fd_lin"].max() <= TIGHT and e["fd_ang"].max() <= TIGHT


def test_inverse_dynamics_matches_mujoco(setup):
    model, mjp, cases = setup
    for k, (pose, twist, _, w, rate) in enumerate(cases):
        u_p = model.inverse_dynamics(pose, twist, rate, wrench=w)
        u_m = mjp.kkt_inverse_dynamics(pose, twist, rate, wrench=w)
        assert relative_error(u_p, u_m) <= TOL, (k, u_p, u_m)
        assert relative_error(u_p, u_m) <= TIGHT, (k, u_p, u_m)


def test_velocity_and_wrench_terms_alone_match(setup):
    # The forced response dominates the totals; compare the parts that depend only on the twist
    # (Coriolis, centripetal, viscous friction) and only on the wrench, each on its own.
    model, mjp, cases = setup
    z = np.zeros(6)
    for pose, twist, u, w, _ in cases:
        dv_p = model.forward_dynamics(pose, twist, u) - model.forward_dynamics(pose, z, u)
        dv_m = mjp.kkt_twist_rate(pose, twist, u) - mjp.kkt_twist_rate(pose, z, u)
        assert relative_error(dv_p, dv_m) <= TIGHT
        dw_p = model.forward_dynamics(pose, z, u, wrench=w) - model.forward_dynamics(pose, z, u)
        dw_m = mjp.kkt_twist_rate(pose, z, u, wrench=w) - mjp.kkt_twist_rate(pose, z, u)
        assert relative_error(dw_p, dw_m) <= TIGHT


def test_joint_space_inertia_matches(setup):
    model, mjp, cases = setup
    for pose, *_ in cases[:6]:
        M = model.joint_dynamics(pose).M  # J^-T Mx J^-1 + m_a I
        assert relative_error(mjp.apparent_slide_inertia(pose, soft=False), M) <= TIGHT
        H, _ = mjp.task_space_terms(pose)  # N^T M_open N, qd = N nu
        J = model.jacobian(pose)
        assert relative_error(H, J.T @ M @ J) <= TIGHT


def test_asymmetric_platform_and_tilted_gravity_match(general):
    # off-centre payload with a full inertia tensor, different legs, more friction, and a gravity
    # vector with horizontal parts (the project's translating-base d'Alembert term)
    model, mjp, cases = general
    g = np.array([0.8, -0.5, -9.6])
    g0 = mjp.m.opt.gravity.copy()
    mjp.m.opt.gravity[:] = g
    try:
        for pose, twist, u, w, rate in cases:
            a_p = model.forward_dynamics(pose, twist, u, wrench=w, gvec=g)
            assert relative_error(a_p, mjp.kkt_twist_rate(pose, twist, u, wrench=w)) <= TIGHT
            u_p = model.inverse_dynamics(pose, twist, rate, wrench=w, gvec=g)
            assert relative_error(u_p, mjp.kkt_inverse_dynamics(pose, twist, rate, wrench=w)) <= TIGHT
    finally:
        mjp.m.opt.gravity[:] = g0


def test_finite_difference_jcdot_agrees_with_mj_jacdot(setup):
    _, mjp, cases = setup
    for pose, twist, *_ in cases:
        d = mjp.set_state(pose, twist)
        fd, jd = mjp.jcdot_qd(d, "fd"), mjp.jcdot_qd(d, "jacdot")
        assert np.abs(fd - jd).max() <= 1e-8 * (1.0 + np.abs(jd).max())


def test_axial_inertia_given_to_mujoco_is_what_limits_the_agreement(setup):
    # The project neglects the legs' axial moment; MuJoCo needs one > 0, and the U-joint does give
    # the legs a spin. Its effect is linear in the moment and vanishes with it.
    model, _, cases = setup
    cases = cases[:8]
    spin = MujocoPlatform(check_params())
    assert max(np.abs(spin.leg_spin(spin.set_state(c[0], c[1]))).max() for c in cases) > 0.05
    big = errors(model, MujocoPlatform(check_params(), axial_inertia=1e-4), cases)["fd"]
    small = errors(model, MujocoPlatform(check_params(), axial_inertia=1e-6), cases)["fd"]
    assert 1e-7 < big.max() < 1e-4
    assert 50.0 < np.median(big / small) < 150.0  # ~100: linear in the axial moment


def test_mujoco_soft_constraints_are_not_exact(setup):
    # Why the loops are closed with the KKT system: plain mj_forward with the connect equalities
    # (default solimp d0 = 0.9) is off by several per cent at every state, and the error is the
    # constraint regularisation (1 - d0) / d0: it falls tenfold with each tenfold smaller 1 - d0.
    model, mjp, cases = setup
    cases = cases[:10]
    ref = [mjp.kkt_twist_rate(c[0], c[1], c[2], c[3]) for c in cases]
    soft = MujocoPlatform(check_params())
    default = np.array([relative_error(soft.soft_twist_rate(c[0], c[1], c[2], c[3]), r) for c, r in zip(cases, ref)])
    assert default.min() > 2 * TOL
    soft.m.eq_solimp[:, 0:2] = 0.999
    stiff = np.array([relative_error(soft.soft_twist_rate(c[0], c[1], c[2], c[3]), r) for c, r in zip(cases, ref)])
    assert 50.0 < np.median(default / stiff) < 200.0  # (0.1/0.9) / (0.001/0.999) = 111
