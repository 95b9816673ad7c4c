"""Staleness compensation: kernel against its numpy reference, and what each mode corrects."""

import numpy as np
import pytest
from hypothesis import given

from tests.support.strategies import poses, twists
from servo_loop.compensation import Compensator
from servo_loop.reference import compensation_reference
from spm_model import kinematics as kin


def _snapshot(model, pose, twist):
    """The terms at ``pose`` and ``twist``, as a snapshot in use carries them (a ``DynamicsData``)."""
    return model.joint_dynamics(pose, twist)


def _later(pose, twist, dt):
    rate = np.empty(6)
    kin.twist_to_pose_rate(pose, twist, rate)
    return pose + dt * rate


@pytest.mark.parametrize("mode", ["velocity", "pose"])
@given(poses(), twists(), twists())
def test_kernel_matches_reference(model, mode, pose, twist, twist_now):
    snap = _snapshot(model, pose, twist)
    now = _later(pose, twist, 0.02)
    if model.ik(now).violations:
        return
    l_now = model.ik(now).lengths_m
    ld_now, _ = model.leg_rates(now, twist_now)
    c = Compensator(mode, model.vector, model.gravity)
    out = c.apply(snap, l_now, ld_now)
    M, V, G = out.M, out.V, out.G
    Mr, Vr, Gr = compensation_reference(mode, model.vector, snap.pose, snap.J, snap.M, snap.V, snap.G, l_now, ld_now,
                                        model.gravity)
    assert np.allclose(M, Mr, atol=1e-9) and np.allclose(V, Vr, atol=1e-9) and np.allclose(G, Gr, atol=1e-9)


@given(poses(), twists())
def test_pose_mode_recovers_the_dynamics_of_the_current_state(model, pose, twist):
    # a snapshot 20 ms old; the Newton step and the current rates bring M, V, G close to the truth now
    now = _later(pose, twist, 0.02)
    if model.ik(now).violations:
        return
    snap = _snapshot(model, pose, twist)
    ld_now, _ = model.leg_rates(now, twist)
    truth = model.joint_dynamics(now, twist)
    out = Compensator("pose", model.vector, model.gravity).apply(snap, model.ik(now).lengths_m, ld_now)
    M, V, G = out.M, out.V, out.G
    stale_err = np.abs(snap.G - truth.G).max()
    comp_err = np.abs(G - truth.G).max()
    assert comp_err <= 0.1 * stale_err + 1e-6  # one Newton step: second-order small
    assert np.abs(M - truth.M).max() <= 0.1 * np.abs(snap.M - truth.M).max() + 1e-6


def test_velocity_mode_only_replaces_v(model):
    pose = model.home + np.array([0.01, 0, 0, 0, 0.02, 0])
    snap = _snapshot(model, pose, np.zeros(6))
    ld_now, _ = model.leg_rates(pose, np.array([0.2, 0, 0, 0, 0, 0.5]))
    out = Compensator("velocity", model.vector, model.gravity).apply(snap, model.ik(pose).lengths_m, ld_now)
    M, V, G = out.M, out.V, out.G
    assert np.array_equal(M, snap.M) and np.array_equal(G, snap.G)
    truth = model.joint_dynamics(pose, np.array([0.2, 0, 0, 0, 0, 0.5]))
    assert np.allclose(V, truth.V, atol=1e-9)
