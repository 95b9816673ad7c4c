"""Kinematics proven against independent computations: FK after IK, finite differences."""

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from tests.support.strategies import poses, twists
from spm_model import kinematics as kin


def _pose_rate(pose, twist):
    r = np.empty(6)
    kin.twist_to_pose_rate(pose, twist, r)
    return r


@given(poses())
def test_fk_of_ik_returns_the_pose_from_home(model, pose):
    f = model.fk(model.ik(pose).lengths_m, model.home)
    assert f.converged
    assert np.abs(f.pose[:3] - pose[:3]).max() < 1e-9
    assert np.abs(f.pose[3:] - pose[3:]).max() < 1e-9


@given(poses(), twists())
def test_fk_warm_start_from_a_1ms_old_state_takes_1_to_3_iterations(model, pose, twist):
    prev = pose - 1e-3 * _pose_rate(pose, twist)
    f = model.fk(model.ik(pose).lengths_m, prev)
    assert f.converged and f.residual_m < 1e-9
    assert f.iterations <= 3  # 0 only when the old pose already solves it (a platform at rest)
    assert np.abs(f.pose - pose).max() < 1e-9


@given(st.integers(0, 5), st.sampled_from([2.6, 3.0, 5.0]))
def test_unreachable_lengths_never_converge(model, leg, length):
    # one leg longer than any neighbour can allow: l_i <= l_j + |b_i - b_j| + |p_i - p_j| < 2.5 m
    lengths = model.ik(model.home).lengths_m.copy()
    lengths[leg] = length
    f = model.fk(lengths, model.home)
    assert not f.converged
    assert f.residual_m > 1e-6


def test_lengths_no_platform_can_assemble_never_converge(model):
    # every platform joint within 0.1 m of its base joint: impossible with radii 0.52 and 0.30 m
    for lengths in (np.full(6, 0.1), np.array([0.85, 0.85, np.nan, 0.85, 0.85, 0.85])):
        f = model.fk(lengths, model.home)
        assert not f.converged


@given(st.integers(0, 5), st.floats(0.3, 1.5))
def test_fk_answer_is_never_silently_wrong(model, leg, length):
    # one leg far outside the stroke: either no pose (not converged) or a pose that truly has these legs
    lengths = model.ik(model.home).lengths_m.copy()
    lengths[leg] = length
    f = model.fk(lengths, model.home)
    if f.converged:
        assert np.abs(model.ik(f.pose).lengths_m - lengths).max() < 1e-9
        assert f.pose[2] > 0
    else:
        assert f.residual_m > 1e-10 or f.pose[2] <= 0


@given(poses())
def test_jacobian_matches_finite_differences_of_ik(model, pose):
    J = model.jacobian(pose)
    h = 1e-6
    E = np.empty((3, 3))
    for k in range(6):
        tw = np.zeros(6)
        tw[k] = 1.0
        rate = _pose_rate(pose, tw)
        lp = model.ik(pose + h * rate).lengths_m
        lm = model.ik(pose - h * rate).lengths_m
        assert np.allclose((lp - lm) / (2 * h), J[:, k], atol=1e-7)
    del E


@given(poses(), twists())
def test_jdot_nu_matches_finite_differences_along_the_motion(model, pose, twist):
    # leg acceleration at zero twist rate: d/dt (J(X(t)) nu) with nu held
    _, jdn = model.leg_rates(pose, twist)
    h = 1e-5

    def ld_at(t):
        # integrate the pose along the held twist with a midpoint step (second-order accurate)
        mid = pose + 0.5 * t * _pose_rate(pose, twist)
        p = pose + t * _pose_rate(mid, twist)
        return model.leg_rates(p, twist)[0]

    fd = (ld_at(h) - ld_at(-h)) / (2 * h)
    assert np.allclose(fd, jdn, atol=1e-5 * (1 + np.abs(jdn).max()))


@given(poses(), twists(), twists(lin=2.0, ang=5.0))
def test_trajectory_leg_derivatives_match_finite_differences(model, pose, twist, acc):
    rate = _pose_rate(pose, twist)
    pacc = acc  # any pose acceleration (Euler angle second derivatives)
    h = 1e-5

    def legs(t):
        p = pose + rate * t + 0.5 * pacc * t * t
        r = rate + pacc * t
        return model.legs_from_pose_derivatives(p, r, pacc)

    l0, ld0, ldd0, _ = legs(0.0)
    lp, ldp, _, _ = legs(h)
    lm, ldm, _, _ = legs(-h)
    assert np.allclose((lp - lm) / (2 * h), ld0, atol=1e-8)
    assert np.allclose((ldp - ldm) / (2 * h), ldd0, atol=1e-5)


def test_stroke_violations_flag_the_right_legs(model):
    pose = model.home.copy()
    pose[2] += 0.07  # above Table 1's z max: every leg too long
    r = model.ik(pose)
    assert r.violating_legs == [1, 2, 3, 4, 5, 6]
    pose = model.home.copy()
    pose[0] += 0.125  # just inside +x limit
    assert model.ik(pose).violations == 0
    pose[0] += 0.01
    assert model.ik(pose).violations != 0
