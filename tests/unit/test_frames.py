"""Frames and sign conventions, written down in spm_model.params, checked here once."""

import numpy as np

from spm_model import default_params
from spm_model import kinematics as kin
from spm_model.reference import rotation_matrix


def test_euler_convention_is_rz_ry_rx():
    a, b, g = 0.1, -0.2, 0.3
    R = np.empty((3, 3))
    kin.rotation_matrix(a, b, g, R)
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = np.array([[np.cos(g), -np.sin(g), 0], [np.sin(g), np.cos(g), 0], [0, 0, 1]])
    assert np.allclose(R, rz @ ry @ rx)
    # a positive alpha turns +y towards +z (right-handed about x)
    kin.rotation_matrix(0.1, 0.0, 0.0, R)
    assert (R @ [0, 1, 0])[2] > 0


def test_euler_rate_matrix_gives_angular_velocity_in_base_frame():
    pose = np.array([0, 0, 0.8, 0.1, -0.2, 0.3])
    rates = np.array([0.0, 0.0, 0.0, 0.4, -0.3, 0.2])
    E = np.empty((3, 3))
    kin.euler_rate_matrix(*pose[3:], E)
    h = 1e-6
    R0 = rotation_matrix(*pose[3:])
    R1 = rotation_matrix(*(pose[3:] + h * rates[3:]))
    W = (R1 - R0) / h @ R0.T  # skew(omega) in the base frame
    omega = np.array([W[2, 1], W[0, 2], W[1, 0]])
    assert np.allclose(E @ rates[3:], omega, atol=1e-5)
    tw, back = np.empty(6), np.empty(6)
    kin.pose_rate_to_twist(pose, rates, tw)
    kin.twist_to_pose_rate(pose, tw, back)
    assert np.allclose(back, rates)


def test_joint_layout_is_mirror_symmetric_about_xz_and_numbered_ccw():
    g = default_params().geometry
    B, P = g.base_joints_m(), g.platform_joints_m()
    for J in (B, P):
        mirrored = J * [1, -1, 1]
        # each mirrored joint coincides with some joint
        d = np.linalg.norm(mirrored[:, None, :] - J[None, :, :], axis=2).min(axis=1)
        assert d.max() < 1e-12
    ang = np.degrees(np.arctan2(B[:, 1], B[:, 0])) % 360
    assert np.all(np.diff(ang) > 0) and 0 < ang[0] < 20  # leg 1 just above +x, counter-clockwise
    assert np.isclose(ang[0], 360 - ang[5])  # x bisects legs 1 and 6
    assert np.allclose(B[:, 2], 0) and np.allclose(P[:, 2], 0)


def test_leg_force_sign_positive_pushes_the_joints_apart(model):
    # gravity pulls the platform down: the legs must push (positive force) to hold it
    assert np.all(model.static_forces(model.home) > 0)
    # pushing all legs harder than static accelerates the platform upwards
    acc = model.forward_dynamics(model.home, np.zeros(6), model.static_forces(model.home) + 50.0)
    assert acc[2] > 0


def test_twist_is_centroid_velocity_in_base_frame(model):
    # a pure +x velocity lengthens the legs whose unit vector points along +x
    r = model.ik(model.home)
    ld, _ = model.leg_rates(model.home, np.array([0.1, 0, 0, 0, 0, 0]))
    assert np.allclose(ld, 0.1 * r.units[:, 0])
