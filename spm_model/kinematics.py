"""Kinematics of the 6-6 platform: inverse kinematics, leg Jacobian, J-dot-nu, Newton-Raphson FK.

All kernels are numba-compiled, take the flat model vector (``spm_model.layout``) and write
into caller-provided arrays; none allocates. Conventions are those of ``spm_model.params``:
pose ``[x, y, z, alpha, beta, gamma]`` (m, rad; ``R = Rz(gamma) Ry(beta) Rx(alpha)``), twist
``[v, omega]`` in the base frame.

The leg Jacobian ``J`` (6, 6) maps the twist to leg rates, ``ldot = J @ nu``; its row ``i`` is
``[u_i, r_i x u_i]`` with ``u_i`` the unit leg vector and ``r_i = R p_i`` the platform joint's
arm from the centroid, both in the base frame. Leg accelerations are
``lddot = J @ nudot + jdot_nu`` with ``jdot_nu_i = (|adot_i|^2 - ldot_i^2) / l_i +
u_i . (omega x (omega x r_i))`` and ``adot_i = v + omega x r_i`` the joint's velocity.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import layout as L
from .linalg import lu_factor, lu_solve

# Flat float work area of forward_kinematics (``KinematicsWork.fk``)
_FK, FK_WORK_SIZE = L.work_offsets(("R", 9), ("arms", 18), ("units", 18), ("len", 6), ("A", 36), ("res", 6),
                                   ("dx", 6), ("trial", 6), ("E", 9))
_FK_R, _FK_ARMS, _FK_UNITS, _FK_LEN, _FK_A = _FK["R"], _FK["arms"], _FK["units"], _FK["len"], _FK["A"]
_FK_RES, _FK_DX, _FK_TRIAL, _FK_E = _FK["res"], _FK["dx"], _FK["trial"], _FK["E"]
# Flat float work area of legs_from_pose_derivatives (``KinematicsWork.traj``)
_TR, TRAJ_WORK_SIZE = L.work_offsets(("R", 9), ("arms", 18), ("units", 18), ("E", 9), ("Ed", 9), ("tw", 6),
                                     ("twd", 6), ("J", 36), ("jdn", 6))
_TR_R, _TR_ARMS, _TR_UNITS, _TR_E, _TR_ED = _TR["R"], _TR["arms"], _TR["units"], _TR["E"], _TR["Ed"]
_TR_TW, _TR_TWD, _TR_J, _TR_JDN = _TR["tw"], _TR["twd"], _TR["J"], _TR["jdn"]


@njit(cache=True, nogil=True)
def rotation_matrix(alpha, beta, gamma, R):
    """``R = Rz(gamma) @ Ry(beta) @ Rx(alpha)`` (rad) into ``R`` (3, 3)."""
    ca, sa = math.cos(alpha), math.sin(alpha)
    cb, sb = math.cos(beta), math.sin(beta)
    cg, sg = math.cos(gamma), math.sin(gamma)
    R[0, 0] = cg * cb
    R[0, 1] = cg * sb * sa - sg * ca
    R[0, 2] = cg * sb * ca + sg * sa
    R[1, 0] = sg * cb
    R[1, 1] = sg * sb * sa + cg * ca
    R[1, 2] = sg * sb * ca - cg * sa
    R[2, 0] = -sb
    R[2, 1] = cb * sa
    R[2, 2] = cb * ca


@njit(cache=True, nogil=True)
def euler_rate_matrix(alpha, beta, gamma, E):
    """``E`` (3, 3) with ``omega = E @ [alpha_dot, beta_dot, gamma_dot]`` (base frame, rad/s).

    Columns: ``Rz(gamma) Ry(beta) e_x``, ``Rz(gamma) e_y``, ``e_z``. Singular at ``beta = +-90 deg``,
    far outside the workspace.
    """
    cb, sb = math.cos(beta), math.sin(beta)
    cg, sg = math.cos(gamma), math.sin(gamma)
    E[0, 0] = cg * cb
    E[1, 0] = sg * cb
    E[2, 0] = -sb
    E[0, 1] = -sg
    E[1, 1] = cg
    E[2, 1] = 0.0
    E[0, 2] = 0.0
    E[1, 2] = 0.0
    E[2, 2] = 1.0


@njit(cache=True, nogil=True)
def euler_rate_matrix_dot(beta, gamma, beta_dot, gamma_dot, Ed):
    """Time derivative of ``euler_rate_matrix`` (3, 3), given the angles and their rates."""
    cb, sb = math.cos(beta), math.sin(beta)
    cg, sg = math.cos(gamma), math.sin(gamma)
    Ed[0, 0] = -sg * gamma_dot * cb - cg * sb * beta_dot
    Ed[1, 0] = cg * gamma_dot * cb - sg * sb * beta_dot
    Ed[2, 0] = -cb * beta_dot
    Ed[0, 1] = -cg * gamma_dot
    Ed[1, 1] = -sg * gamma_dot
    Ed[2, 1] = 0.0
    Ed[0, 2] = 0.0
    Ed[1, 2] = 0.0
    Ed[2, 2] = 0.0


@njit(cache=True, nogil=True)
def twist_to_pose_rate(pose, twist, pose_rate):
    """Pose rate ``[xdot, ydot, zdot, alpha_dot, beta_dot, gamma_dot]`` from the twist (inverse of E)."""
    cb, sb = math.cos(pose[4]), math.sin(pose[4])
    cg, sg = math.cos(pose[5]), math.sin(pose[5])
    pose_rate[0] = twist[0]
    pose_rate[1] = twist[1]
    pose_rate[2] = twist[2]
    wx, wy, wz = twist[3], twist[4], twist[5]
    ad = (cg * wx + sg * wy) / cb
    pose_rate[3] = ad
    pose_rate[4] = -sg * wx + cg * wy
    pose_rate[5] = wz + sb * ad


@njit(cache=True, nogil=True)
def pose_rate_to_twist(pose, pose_rate, twist):
    """Twist ``[v, omega]`` (base frame) from the pose rate."""
    cb, sb = math.cos(pose[4]), math.sin(pose[4])
    cg, sg = math.cos(pose[5]), math.sin(pose[5])
    twist[0] = pose_rate[0]
    twist[1] = pose_rate[1]
    twist[2] = pose_rate[2]
    ad, bd, gd = pose_rate[3], pose_rate[4], pose_rate[5]
    twist[3] = cg * cb * ad - sg * bd
    twist[4] = sg * cb * ad + cg * bd
    twist[5] = -sb * ad + gd


@njit(cache=True, nogil=True)
def leg_geometry(model, pose, R, arms, units, lengths):
    """Inverse kinematics of one pose.

    Parameters
    ----------
    model : (SIZE,) model vector.
    pose : (6,) ``[x, y, z, alpha, beta, gamma]``, m and rad.
    R : (3, 3) out, platform orientation.
    arms : (6, 3) out, ``r_i = R p_i``, platform joint offsets from the centroid in {B}, m.
    units : (6, 3) out, unit leg vectors from base joint to platform joint.
    lengths : (6,) out, leg lengths, m.

    Returns
    -------
    violations : int
        Bit ``i`` set when leg ``i`` lies outside the stroke ``[L_MIN, L_MAX]``.
    """
    rotation_matrix(pose[3], pose[4], pose[5], R)
    lmin = model[L.L_MIN]
    lmax = model[L.L_MAX]
    bad = 0
    for i in range(6):
        p0 = model[L.PLAT + 3 * i]
        p1 = model[L.PLAT + 3 * i + 1]
        p2 = model[L.PLAT + 3 * i + 2]
        s = 0.0
        for k in range(3):
            r = R[k, 0] * p0 + R[k, 1] * p1 + R[k, 2] * p2
            arms[i, k] = r
            d = pose[k] + r - model[L.BASE + 3 * i + k]
            units[i, k] = d
            s += d * d
        li = math.sqrt(s)
        lengths[i] = li
        for k in range(3):
            units[i, k] /= li
        if li < lmin or li > lmax or not (li == li):
            bad |= 1 << i
    return bad


@njit(cache=True, nogil=True)
def leg_jacobian(units, arms, J):
    """Leg Jacobian (6, 6): row ``i`` is ``[u_i, r_i x u_i]``, so that ``ldot = J @ twist``."""
    for i in range(6):
        u0, u1, u2 = units[i, 0], units[i, 1], units[i, 2]
        r0, r1, r2 = arms[i, 0], arms[i, 1], arms[i, 2]
        J[i, 0] = u0
        J[i, 1] = u1
        J[i, 2] = u2
        J[i, 3] = r1 * u2 - r2 * u1
        J[i, 4] = r2 * u0 - r0 * u2
        J[i, 5] = r0 * u1 - r1 * u0


@njit(cache=True, nogil=True)
def leg_velocity_terms(units, arms, lengths, twist, ldot, jdot_nu):
    """Leg rates ``J @ twist`` (m/s) and the velocity-product term ``Jdot @ twist`` (m/s^2), each (6,)."""
    v0, v1, v2 = twist[0], twist[1], twist[2]
    w0, w1, w2 = twist[3], twist[4], twist[5]
    for i in range(6):
        r0, r1, r2 = arms[i, 0], arms[i, 1], arms[i, 2]
        # joint velocity adot = v + omega x r
        c0 = w1 * r2 - w2 * r1
        c1 = w2 * r0 - w0 * r2
        c2 = w0 * r1 - w1 * r0
        a0, a1, a2 = v0 + c0, v1 + c1, v2 + c2
        u0, u1, u2 = units[i, 0], units[i, 1], units[i, 2]
        ld = u0 * a0 + u1 * a1 + u2 * a2
        ldot[i] = ld
        # centripetal acceleration omega x (omega x r)
        q0 = w1 * c2 - w2 * c1
        q1 = w2 * c0 - w0 * c2
        q2 = w0 * c1 - w1 * c0
        jdot_nu[i] = (a0 * a0 + a1 * a1 + a2 * a2 - ld * ld) / lengths[i] + u0 * q0 + u1 * q1 + u2 * q2


@njit(cache=True, nogil=True)
def _fk_residual(model, pose, target, R, arms, units, lengths, res):
    leg_geometry(model, pose, R, arms, units, lengths)
    m = 0.0
    for i in range(6):
        d = lengths[i] - target[i]
        res[i] = d
        if not (abs(d) <= m):  # also catches NaN
            m = abs(d) if d == d else np.inf
    return m


@njit(cache=True, nogil=True)
def forward_kinematics(model, lengths, guess, pose, work, piv, tol_m, max_iter):
    """Newton-Raphson forward kinematics, warm-started from ``guess``.

    Newton steps on the pose coordinates with the Jacobian ``dl/dX = J @ blockdiag(I, E)``,
    each step halved (up to 8 times) until the residual decreases.

    Parameters
    ----------
    model : (SIZE,) model vector.
    lengths : (6,) measured leg lengths, m.
    guess : (6,) starting pose (the previous solution), m and rad.
    pose : (6,) out, the solution.
    work : (FK_WORK_SIZE,) float64 scratch.
    piv : (6,) int64 scratch.
    tol_m : float, residual tolerance (max abs leg length error), m.
    max_iter : int, Newton step limit.

    Returns
    -------
    iterations : int
        Newton steps taken (0 when the guess already solves it).
    residual_m : float
        Largest absolute leg length error at ``pose``, m.
    converged : bool
        ``residual_m < tol_m`` and the pose is in the assembly mode of the workspace (centroid
        above the base, ``|alpha|, |beta| < 90 deg``). Unreachable lengths never converge.
    """
    R = work[_FK_R:_FK_R + 9].reshape(3, 3)
    arms = work[_FK_ARMS:_FK_ARMS + 18].reshape(6, 3)
    units = work[_FK_UNITS:_FK_UNITS + 18].reshape(6, 3)
    lcur = work[_FK_LEN:_FK_LEN + 6]
    A = work[_FK_A:_FK_A + 36].reshape(6, 6)
    res = work[_FK_RES:_FK_RES + 6]
    dx = work[_FK_DX:_FK_DX + 6]
    trial = work[_FK_TRIAL:_FK_TRIAL + 6]
    E = work[_FK_E:_FK_E + 9].reshape(3, 3)
    for k in range(6):
        pose[k] = guess[k]
    err = _fk_residual(model, pose, lengths, R, arms, units, lcur, res)
    it = 0
    while err >= tol_m and it < max_iter:
        euler_rate_matrix(pose[3], pose[4], pose[5], E)
        for i in range(6):
            u0, u1, u2 = units[i, 0], units[i, 1], units[i, 2]
            r0, r1, r2 = arms[i, 0], arms[i, 1], arms[i, 2]
            j3 = r1 * u2 - r2 * u1
            j4 = r2 * u0 - r0 * u2
            j5 = r0 * u1 - r1 * u0
            A[i, 0] = u0
            A[i, 1] = u1
            A[i, 2] = u2
            for c in range(3):
                A[i, 3 + c] = j3 * E[0, c] + j4 * E[1, c] + j5 * E[2, c]
            res[i] = -res[i]
        if lu_factor(A, piv) < 1e-12:
            break  # singular configuration: give up rather than jump
        lu_solve(A, piv, res, dx)
        step = 1.0
        improved = False
        for _ in range(9):
            for k in range(6):
                trial[k] = pose[k] + step * dx[k]
            e2 = _fk_residual(model, trial, lengths, R, arms, units, lcur, res)
            if e2 < err:
                improved = True
                break
            step *= 0.5
        it += 1
        if not improved:
            # restore the residual and arrays at the current pose and stop
            err = _fk_residual(model, pose, lengths, R, arms, units, lcur, res)
            break
        for k in range(6):
            pose[k] = trial[k]
        err = e2
    ok = (err < tol_m) and pose[2] > 0.0 and abs(pose[3]) < 0.5 * math.pi and abs(pose[4]) < 0.5 * math.pi
    return it, err, ok


@njit(cache=True, nogil=True)
def legs_from_pose_derivatives(model, pose, pose_rate, pose_acc, l, ld, ldd, work):
    """Leg lengths, rates and accelerations of a pose trajectory point, from analytic derivatives.

    Parameters
    ----------
    pose, pose_rate, pose_acc : (6,) pose and its first and second time derivatives
        (m, rad; m/s, rad/s; m/s^2, rad/s^2), Euler angle rates (not angular velocity).
    l, ld, ldd : (6,) out, m, m/s, m/s^2.
    work : (TRAJ_WORK_SIZE,) float64 scratch.

    Returns
    -------
    violations : int, stroke violation bitmask as ``leg_geometry``.
    """
    R = work[_TR_R:_TR_R + 9].reshape(3, 3)
    arms = work[_TR_ARMS:_TR_ARMS + 18].reshape(6, 3)
    units = work[_TR_UNITS:_TR_UNITS + 18].reshape(6, 3)
    E = work[_TR_E:_TR_E + 9].reshape(3, 3)
    Ed = work[_TR_ED:_TR_ED + 9].reshape(3, 3)
    tw = work[_TR_TW:_TR_TW + 6]
    twd = work[_TR_TWD:_TR_TWD + 6]
    J = work[_TR_J:_TR_J + 36].reshape(6, 6)
    jdn = work[_TR_JDN:_TR_JDN + 6]
    bad = leg_geometry(model, pose, R, arms, units, l)
    euler_rate_matrix(pose[3], pose[4], pose[5], E)
    euler_rate_matrix_dot(pose[4], pose[5], pose_rate[4], pose_rate[5], Ed)
    for k in range(3):
        tw[k] = pose_rate[k]
        twd[k] = pose_acc[k]
        s = 0.0
        sd = 0.0
        for c in range(3):
            s += E[k, c] * pose_rate[3 + c]
            sd += E[k, c] * pose_acc[3 + c] + Ed[k, c] * pose_rate[3 + c]
        tw[3 + k] = s
        twd[3 + k] = sd
    leg_jacobian(units, arms, J)
    leg_velocity_terms(units, arms, l, tw, ld, jdn)
    for i in range(6):
        s = jdn[i]
        for k in range(6):
            s += J[i, k] * twd[k]
        ldd[i] = s
    return bad


class KinematicsWork:
    """Work area of the kinematics kernels, allocated once (the 'Data' beside the constant model)."""

    def __init__(self):
        self.R = np.zeros((3, 3))
        self.arms = np.zeros((6, 3))
        self.units = np.zeros((6, 3))
        self.lengths = np.zeros(6)
        self.J = np.zeros((6, 6))
        self.ldot = np.zeros(6)
        self.jdot_nu = np.zeros(6)
        self.fk = np.zeros(FK_WORK_SIZE)
        self.piv = np.zeros(6, dtype=np.int64)
        self.traj = np.zeros(TRAJ_WORK_SIZE)
