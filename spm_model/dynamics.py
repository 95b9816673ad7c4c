"""Rigid-body dynamics of the platform with its legs and actuators (numba kernels).

Derivation (``docs/dynamics.md``): the principle of virtual work with the twist
``nu = [v, omega]`` of the centroid as generalised velocity. Each body's centre-of-mass
velocity and angular velocity are linear in ``nu``; projecting every body's Newton-Euler
inertial-minus-gravity wrench through its Jacobian gives the generalised force

    Q(nu, nudot) = Mx(X) nudot + C(X, nu) + Gx(X)

with ``Gx = Q(0, 0) = -sum J_c^T m g`` the gravity load (``+783.95 N`` along z at home),
and the platform balances ``J^T f + w = Q`` with ``f`` the leg forces at the joints and ``w``
the external wrench at the centroid (force in N and moment in N m, base frame). Each
actuator adds its reflected rotor inertia and friction on the leg axis:

    u = f + m_a lddot + b_v ldot + f_c tanh(ldot / v_c) - f_stop(l, ldot)

In joint space this is the paper's eq. (1): ``u = M lddot + V + G`` with

    M = J^-T Mx J^-1 + m_a I,   V = J^-T (C - Mx J^-1 Jdot nu) + b_v ldot,   G = J^-T Gx.

Coulomb friction and the end-stop bumpers are plant truth: they enter the inverse and
forward dynamics, never the controller's ``M``, ``V``, ``G`` (the paper models inertia and
viscous friction only).

Gravity enters as a vector ``gvec`` (m/s^2, base frame), ``[0, 0, -g]`` for a fixed base.
A translating base with acceleration ``a_b`` is the same equations with
``gvec = [0, 0, -g] - a_b`` (d'Alembert force on every body; the base does not rotate).

Legs: cylinder on the base U-joint and piston on the platform S-joint, both rotating with
``omega_l = u x adot / l`` (no spin about the axis; axial inertia neglected).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import layout as L
from .kinematics import leg_geometry, leg_jacobian, leg_velocity_terms, twist_to_pose_rate
from .linalg import lu_factor, lu_inverse, lu_solve


_O, DYN_WORK_SIZE = L.work_offsets(
    ("R", 9), ("arms", 18), ("units", 18), ("lengths", 6), ("J", 36), ("A", 36), ("Jinv", 36), ("Mx", 36),
    ("T1", 36), ("Q", 6), ("C", 6), ("Gx", 6), ("ldot", 6), ("jdn", 6), ("t6", 6), ("col", 12), ("z6", 6),
    ("z3", 3), ("pas", 6), ("lacc", 6),
)
_R, _ARMS, _UNITS, _LEN, _J, _A, _JINV, _MX = _O["R"], _O["arms"], _O["units"], _O["lengths"], _O["J"], _O["A"], \
    _O["Jinv"], _O["Mx"]
_T1, _Q, _C, _GX, _LDOT, _JDN, _T6, _COL = _O["T1"], _O["Q"], _O["C"], _O["Gx"], _O["ldot"], _O["jdn"], _O["t6"], \
    _O["col"]
_Z6, _Z3, _PAS, _LACC = _O["z6"], _O["z3"], _O["pas"], _O["lacc"]

_RK, RK_WORK_SIZE = L.work_offsets(("k1", 12), ("k2", 12), ("k3", 12), ("k4", 12), ("y", 12), ("dyn", DYN_WORK_SIZE))
_RK_K1, _RK_K2, _RK_K3, _RK_K4, _RK_Y, _RK_DYN = _RK["k1"], _RK["k2"], _RK["k3"], _RK["k4"], _RK["y"], _RK["dyn"]


@njit(cache=True, nogil=True)
def _generalized_force(model, R, arms, units, lengths, twist, twist_rate, gvec, Q):
    """``Q = sum over bodies of J_body^T (inertial - gravity wrench)`` in twist coordinates (6,)."""
    v0, v1, v2 = twist[0], twist[1], twist[2]
    w0, w1, w2 = twist[3], twist[4], twist[5]
    vd0, vd1, vd2 = twist_rate[0], twist_rate[1], twist_rate[2]
    wd0, wd1, wd2 = twist_rate[3], twist_rate[4], twist_rate[5]
    g0, g1, g2 = gvec[0], gvec[1], gvec[2]
    # --- upper body (plate + payload)
    mp = model[L.M_P]
    cp0, cp1, cp2 = model[L.C_P], model[L.C_P + 1], model[L.C_P + 2]
    rc0 = R[0, 0] * cp0 + R[0, 1] * cp1 + R[0, 2] * cp2
    rc1 = R[1, 0] * cp0 + R[1, 1] * cp1 + R[1, 2] * cp2
    rc2 = R[2, 0] * cp0 + R[2, 1] * cp1 + R[2, 2] * cp2
    # omega x rc, omega x (omega x rc), omegadot x rc
    x0 = w1 * rc2 - w2 * rc1
    x1 = w2 * rc0 - w0 * rc2
    x2 = w0 * rc1 - w1 * rc0
    ac0 = vd0 + (wd1 * rc2 - wd2 * rc1) + (w1 * x2 - w2 * x1)
    ac1 = vd1 + (wd2 * rc0 - wd0 * rc2) + (w2 * x0 - w0 * x2)
    ac2 = vd2 + (wd0 * rc1 - wd1 * rc0) + (w0 * x1 - w1 * x0)
    F0 = mp * (ac0 - g0)
    F1 = mp * (ac1 - g1)
    F2 = mp * (ac2 - g2)
    # world inertia Ic = R Ip R^T applied to omega and omegadot: Ic y = R (Ip (R^T y))
    bw0 = R[0, 0] * w0 + R[1, 0] * w1 + R[2, 0] * w2
    bw1 = R[0, 1] * w0 + R[1, 1] * w1 + R[2, 1] * w2
    bw2 = R[0, 2] * w0 + R[1, 2] * w1 + R[2, 2] * w2
    bd0 = R[0, 0] * wd0 + R[1, 0] * wd1 + R[2, 0] * wd2
    bd1 = R[0, 1] * wd0 + R[1, 1] * wd1 + R[2, 1] * wd2
    bd2 = R[0, 2] * wd0 + R[1, 2] * wd1 + R[2, 2] * wd2
    ip = L.I_P
    hw0 = model[ip] * bw0 + model[ip + 1] * bw1 + model[ip + 2] * bw2
    hw1 = model[ip + 3] * bw0 + model[ip + 4] * bw1 + model[ip + 5] * bw2
    hw2 = model[ip + 6] * bw0 + model[ip + 7] * bw1 + model[ip + 8] * bw2
    hd0 = model[ip] * bd0 + model[ip + 1] * bd1 + model[ip + 2] * bd2
    hd1 = model[ip + 3] * bd0 + model[ip + 4] * bd1 + model[ip + 5] * bd2
    hd2 = model[ip + 6] * bd0 + model[ip + 7] * bd1 + model[ip + 8] * bd2
    Iw0 = R[0, 0] * hw0 + R[0, 1] * hw1 + R[0, 2] * hw2
    Iw1 = R[1, 0] * hw0 + R[1, 1] * hw1 + R[1, 2] * hw2
    Iw2 = R[2, 0] * hw0 + R[2, 1] * hw1 + R[2, 2] * hw2
    Id0 = R[0, 0] * hd0 + R[0, 1] * hd1 + R[0, 2] * hd2
    Id1 = R[1, 0] * hd0 + R[1, 1] * hd1 + R[1, 2] * hd2
    Id2 = R[2, 0] * hd0 + R[2, 1] * hd1 + R[2, 2] * hd2
    t0 = Id0 + (w1 * Iw2 - w2 * Iw1)
    t1 = Id1 + (w2 * Iw0 - w0 * Iw2)
    t2 = Id2 + (w0 * Iw1 - w1 * Iw0)
    Q[0] = F0
    Q[1] = F1
    Q[2] = F2
    Q[3] = (rc1 * F2 - rc2 * F1) + t0
    Q[4] = (rc2 * F0 - rc0 * F2) + t1
    Q[5] = (rc0 * F1 - rc1 * F0) + t2
    # --- legs
    m1, e1 = model[L.M_1], model[L.E_1]
    m2, e2 = model[L.M_2], model[L.E_2]
    it = model[L.I_1] + model[L.I_2]
    for i in range(6):
        r0, r1, r2 = arms[i, 0], arms[i, 1], arms[i, 2]
        u0, u1, u2 = units[i, 0], units[i, 1], units[i, 2]
        l = lengths[i]
        c0 = w1 * r2 - w2 * r1
        c1 = w2 * r0 - w0 * r2
        c2 = w0 * r1 - w1 * r0
        ad0, ad1, ad2 = v0 + c0, v1 + c1, v2 + c2  # joint velocity
        add0 = vd0 + (wd1 * r2 - wd2 * r1) + (w1 * c2 - w2 * c1)  # joint acceleration
        add1 = vd1 + (wd2 * r0 - wd0 * r2) + (w2 * c0 - w0 * c2)
        add2 = vd2 + (wd0 * r1 - wd1 * r0) + (w0 * c1 - w1 * c0)
        ld = u0 * ad0 + u1 * ad1 + u2 * ad2
        ud0 = (ad0 - ld * u0) / l
        ud1 = (ad1 - ld * u1) / l
        ud2 = (ad2 - ld * u2) / l
        ldd = ud0 * ad0 + ud1 * ad1 + ud2 * ad2 + u0 * add0 + u1 * add1 + u2 * add2
        udd0 = (add0 - ldd * u0 - 2.0 * ld * ud0) / l
        udd1 = (add1 - ldd * u1 - 2.0 * ld * ud1) / l
        udd2 = (add2 - ldd * u2 - 2.0 * ld * ud2) / l
        # leg angular velocity and acceleration
        wl0 = (u1 * ad2 - u2 * ad1) / l
        wl1 = (u2 * ad0 - u0 * ad2) / l
        wl2 = (u0 * ad1 - u1 * ad0) / l
        wld0 = (u1 * add2 - u2 * add1) / l - 2.0 * ld * wl0 / l
        wld1 = (u2 * add0 - u0 * add2) / l - 2.0 * ld * wl1 / l
        wld2 = (u0 * add1 - u1 * add0) / l - 2.0 * ld * wl2 / l
        # inertial minus gravity forces of cylinder (1) and piston (2)
        f10 = m1 * (e1 * udd0 - g0)
        f11 = m1 * (e1 * udd1 - g1)
        f12 = m1 * (e1 * udd2 - g2)
        f20 = m2 * (add0 - e2 * udd0 - g0)
        f21 = m2 * (add1 - e2 * udd1 - g1)
        f22 = m2 * (add2 - e2 * udd2 - g2)
        # q = (e1/l) P F1 + (I - (e2/l) P) F2 + (tau x u) / l,  P = I - u u^T, tau = It * wld
        p1 = u0 * f10 + u1 * f11 + u2 * f12
        p2 = u0 * f20 + u1 * f21 + u2 * f22
        a1 = e1 / l
        a2 = e2 / l
        ta0, ta1, ta2 = it * wld0, it * wld1, it * wld2
        q0 = a1 * (f10 - p1 * u0) + f20 - a2 * (f20 - p2 * u0) + (ta1 * u2 - ta2 * u1) / l
        q1 = a1 * (f11 - p1 * u1) + f21 - a2 * (f21 - p2 * u1) + (ta2 * u0 - ta0 * u2) / l
        q2 = a1 * (f12 - p1 * u2) + f22 - a2 * (f22 - p2 * u2) + (ta0 * u1 - ta1 * u0) / l
        Q[0] += q0
        Q[1] += q1
        Q[2] += q2
        Q[3] += r1 * q2 - r2 * q1
        Q[4] += r2 * q0 - r0 * q2
        Q[5] += r0 * q1 - r1 * q0


@njit(cache=True, nogil=True)
def _task_mass_matrix(model, R, arms, units, lengths, Mx, scratch):
    """Task-space inertia ``Mx`` (6, 6) of platform and legs (without the actuators' rotors).

    ``scratch`` is (36,) float64. Upper body: ``[[m I, -m [rc]x], [m [rc]x, Ic + m [rc]x^T [rc]x]]``.
    Each leg: ``A^T K A`` with ``A = [I, -[r]x]`` and ``K = m2 I + k P`` (``P = I - u u^T``),
    ``k = m1 (e1/l)^2 + m2 ((e2/l)^2 - 2 e2/l) + (I1 + I2) / l^2``.
    """
    mp = model[L.M_P]
    cp0, cp1, cp2 = model[L.C_P], model[L.C_P + 1], model[L.C_P + 2]
    r = scratch[0:3]
    for k in range(3):
        r[k] = R[k, 0] * cp0 + R[k, 1] * cp1 + R[k, 2] * cp2
    S = scratch[3:12].reshape(3, 3)
    S[0, 0] = 0.0
    S[0, 1] = -r[2]
    S[0, 2] = r[1]
    S[1, 0] = r[2]
    S[1, 1] = 0.0
    S[1, 2] = -r[0]
    S[2, 0] = -r[1]
    S[2, 1] = r[0]
    S[2, 2] = 0.0
    rr = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]
    Ip = model[L.I_P:L.I_P + 9].reshape(3, 3)
    T = scratch[12:21].reshape(3, 3)  # Ip R^T
    for a in range(3):
        for b in range(3):
            s = 0.0
            for c in range(3):
                s += Ip[a, c] * R[b, c]
            T[a, b] = s
    for a in range(3):
        for b in range(3):
            Mx[a, b] = mp if a == b else 0.0
            Mx[a, 3 + b] = -mp * S[a, b]
            Mx[3 + a, b] = mp * S[a, b]
            s = 0.0
            for c in range(3):
                s += R[a, c] * T[c, b]
            Mx[3 + a, 3 + b] = s + mp * ((rr if a == b else 0.0) - r[a] * r[b])
    m1, e1 = model[L.M_1], model[L.E_1]
    m2, e2 = model[L.M_2], model[L.E_2]
    it = model[L.I_1] + model[L.I_2]
    K = scratch[21:30].reshape(3, 3)
    for i in range(6):
        l = lengths[i]
        kp = m1 * (e1 / l) ** 2 + m2 * ((e2 / l) ** 2 - 2.0 * e2 / l) + it / (l * l)
        for a in range(3):
            for b in range(3):
                K[a, b] = (m2 + kp if a == b else 0.0) - kp * units[i, a] * units[i, b]
        x, y, z = arms[i, 0], arms[i, 1], arms[i, 2]
        S[0, 0] = 0.0
        S[0, 1] = -z
        S[0, 2] = y
        S[1, 0] = z
        S[1, 1] = 0.0
        S[1, 2] = -x
        S[2, 0] = -y
        S[2, 1] = x
        S[2, 2] = 0.0
        # KS = K S ; blocks: [[K, -K S], [S K, -S K S]]  (S K = -(K S)^T since K sym, S skew)
        for a in range(3):
            for b in range(3):
                s = 0.0
                for c in range(3):
                    s += K[a, c] * S[c, b]
                T[a, b] = s
        for a in range(3):
            for b in range(3):
                Mx[a, b] += K[a, b]
                Mx[a, 3 + b] -= T[a, b]
                Mx[3 + a, b] -= T[b, a]
                s = 0.0
                for c in range(3):
                    s += S[a, c] * T[c, b]
                Mx[3 + a, 3 + b] -= s


@njit(cache=True, nogil=True)
def gravity_wrench(model, R, arms, units, lengths, gvec, zero6, out):
    """The task-space gravity load ``Gx = Q(0, 0)`` (6,) at the pose ``leg_geometry`` gave ``R, arms, units, lengths``.

    ``zero6`` is a (6,) scratch the kernel zeroes (the twist and its rate). ``J^T G = Gx``
    holds for the joint-space ``G`` of ``joint_space_dynamics`` at the same pose.
    """
    for k in range(6):
        zero6[k] = 0.0
    _generalized_force(model, R, arms, units, lengths, zero6, zero6, gvec, out)


@njit(cache=True, nogil=True)
def passive_leg_force(model, lengths, ldot, out):
    """Actuator-side passive forces (N, each (6,)): viscous + Coulomb friction minus the end-stop bumper.

    The motor must supply ``u = f + m_a lddot + passive``. The bumper engages beyond the stroke
    ``[L_MIN, L_MAX]``: a spring-damper that only pushes the leg back into the stroke.
    """
    bv = model[L.B_V]
    fc = model[L.F_C]
    vc = model[L.V_C]
    kes = model[L.K_ES]
    ces = model[L.C_ES]
    lmin = model[L.L_MIN]
    lmax = model[L.L_MAX]
    for i in range(6):
        v = ldot[i]
        f = bv * v + fc * math.tanh(v / vc)
        d = lengths[i] - lmax
        if d > 0.0:
            b = -kes * d - ces * v
            if b < 0.0:
                f -= b
        d = lmin - lengths[i]
        if d > 0.0:
            b = kes * d - ces * v
            if b > 0.0:
                f -= b
        out[i] = f


@njit(cache=True, nogil=True)
def joint_space_dynamics(model, pose, twist, gvec, M, V, G, J, work, piv):
    """The paper's joint-space terms, eq. (1): ``u = M lddot + V + G``.

    Parameters
    ----------
    pose : (6,) m, rad.   twist : (6,) ``[v, omega]`` m/s, rad/s (base frame).
    gvec : (3,) gravity vector, m/s^2 (``[0, 0, -g]`` for the fixed base the controller assumes).
    M : (6, 6) out, kg, symmetric positive definite.
    V : (6,) out, N: Coriolis/centrifugal plus viscous friction.
    G : (6,) out, N: gravity.
    J : (6, 6) out, the leg Jacobian at ``pose``.
    work : (DYN_WORK_SIZE,) float64 scratch.  piv : (6,) int64 scratch.

    Returns
    -------
    rcond : float, conditioning estimate of ``J`` (0.0 when singular: outputs are then invalid).
    """
    R = work[_R:_R + 9].reshape(3, 3)
    arms = work[_ARMS:_ARMS + 18].reshape(6, 3)
    units = work[_UNITS:_UNITS + 18].reshape(6, 3)
    lengths = work[_LEN:_LEN + 6]
    A = work[_A:_A + 36].reshape(6, 6)
    Jinv = work[_JINV:_JINV + 36].reshape(6, 6)
    Mx = work[_MX:_MX + 36].reshape(6, 6)
    T1 = work[_T1:_T1 + 36].reshape(6, 6)
    C = work[_C:_C + 6]
    Gx = work[_GX:_GX + 6]
    ldot = work[_LDOT:_LDOT + 6]
    jdn = work[_JDN:_JDN + 6]
    t6 = work[_T6:_T6 + 6]
    col = work[_COL:_COL + 12]
    z6 = work[_Z6:_Z6 + 6]
    z3 = work[_Z3:_Z3 + 3]
    for k in range(6):
        z6[k] = 0.0
    for k in range(3):
        z3[k] = 0.0
    leg_geometry(model, pose, R, arms, units, lengths)
    leg_jacobian(units, arms, J)
    for a in range(6):
        for b in range(6):
            A[a, b] = J[a, b]
    rc = lu_factor(A, piv)
    if rc == 0.0:
        return 0.0
    lu_inverse(A, piv, Jinv, col)
    leg_velocity_terms(units, arms, lengths, twist, ldot, jdn)
    _task_mass_matrix(model, R, arms, units, lengths, Mx, work[_T1:_T1 + 36])
    _generalized_force(model, R, arms, units, lengths, twist, z6, z3, C)
    _generalized_force(model, R, arms, units, lengths, z6, z6, gvec, Gx)
    # T1 = Mx Jinv
    for a in range(6):
        for b in range(6):
            s = 0.0
            for c in range(6):
                s += Mx[a, c] * Jinv[c, b]
            T1[a, b] = s
    ma = model[L.M_A]
    for a in range(6):
        for b in range(a, 6):
            s = 0.0
            for c in range(6):
                s += Jinv[c, a] * T1[c, b]
            if a == b:
                s += ma
            M[a, b] = s
            M[b, a] = s
    # t6 = C - Mx Jinv jdn
    for a in range(6):
        s = C[a]
        for c in range(6):
            s -= T1[a, c] * jdn[c]
        t6[a] = s
    bv = model[L.B_V]
    for a in range(6):
        sv = 0.0
        sg = 0.0
        for c in range(6):
            sv += Jinv[c, a] * t6[c]
            sg += Jinv[c, a] * Gx[c]
        V[a] = sv + bv * ldot[a]
        G[a] = sg
    return rc


@njit(cache=True, nogil=True)
def inverse_dynamics(model, pose, twist, twist_rate, wrench, gvec, u, work, piv):
    """Actuator forces (N, (6,)) that produce ``twist_rate`` at ``(pose, twist)``.

    Computed body by body (Newton-Euler through each body's Jacobian), independently of the
    assembled ``Mx`` used by ``forward_dynamics``. ``wrench`` (6,) is the external force (N) and
    moment (N m) at the centroid, base frame. Includes the actuators' rotor inertia, friction
    and end stops. Returns the conditioning estimate of ``J`` (0.0 when singular).
    """
    R = work[_R:_R + 9].reshape(3, 3)
    arms = work[_ARMS:_ARMS + 18].reshape(6, 3)
    units = work[_UNITS:_UNITS + 18].reshape(6, 3)
    lengths = work[_LEN:_LEN + 6]
    J = work[_J:_J + 36].reshape(6, 6)
    A = work[_A:_A + 36].reshape(6, 6)
    Q = work[_Q:_Q + 6]
    ldot = work[_LDOT:_LDOT + 6]
    jdn = work[_JDN:_JDN + 6]
    f = work[_T6:_T6 + 6]
    pas = work[_PAS:_PAS + 6]
    leg_geometry(model, pose, R, arms, units, lengths)
    leg_jacobian(units, arms, J)
    for a in range(6):
        for b in range(6):
            A[a, b] = J[b, a]
    rc = lu_factor(A, piv)
    if rc == 0.0:
        return 0.0
    _generalized_force(model, R, arms, units, lengths, twist, twist_rate, gvec, Q)
    for a in range(6):
        Q[a] -= wrench[a]
    lu_solve(A, piv, Q, f)
    leg_velocity_terms(units, arms, lengths, twist, ldot, jdn)
    passive_leg_force(model, lengths, ldot, pas)
    ma = model[L.M_A]
    for i in range(6):
        s = jdn[i]
        for k in range(6):
            s += J[i, k] * twist_rate[k]
        u[i] = f[i] + ma * s + pas[i]
    return rc


@njit(cache=True, nogil=True)
def forward_dynamics(model, pose, twist, u, wrench, gvec, twist_rate, work, piv):
    """Twist rate (6,) from actuator forces ``u`` (N) and the external wrench at the centroid.

    Solves ``(Mx + m_a J^T J) nudot = J^T (u - passive - m_a Jdot nu) + w - Q(nu, 0)``.
    Returns the conditioning estimate of ``J`` (0.0 when singular).
    """
    R = work[_R:_R + 9].reshape(3, 3)
    arms = work[_ARMS:_ARMS + 18].reshape(6, 3)
    units = work[_UNITS:_UNITS + 18].reshape(6, 3)
    lengths = work[_LEN:_LEN + 6]
    J = work[_J:_J + 36].reshape(6, 6)
    H = work[_A:_A + 36].reshape(6, 6)
    Q = work[_Q:_Q + 6]
    ldot = work[_LDOT:_LDOT + 6]
    jdn = work[_JDN:_JDN + 6]
    rhs = work[_T6:_T6 + 6]
    pas = work[_PAS:_PAS + 6]
    z6 = work[_Z6:_Z6 + 6]
    fl = work[_LACC:_LACC + 6]
    for k in range(6):
        z6[k] = 0.0
    leg_geometry(model, pose, R, arms, units, lengths)
    leg_jacobian(units, arms, J)
    leg_velocity_terms(units, arms, lengths, twist, ldot, jdn)
    passive_leg_force(model, lengths, ldot, pas)
    _task_mass_matrix(model, R, arms, units, lengths, H, work[_T1:_T1 + 36])
    _generalized_force(model, R, arms, units, lengths, twist, z6, gvec, Q)
    ma = model[L.M_A]
    for i in range(6):
        fl[i] = u[i] - pas[i] - ma * jdn[i]
    for a in range(6):
        s = wrench[a] - Q[a]
        for i in range(6):
            s += J[i, a] * fl[i]
        rhs[a] = s
        for b in range(6):
            t = 0.0
            for i in range(6):
                t += J[i, a] * J[i, b]
            H[a, b] += ma * t
    rc = lu_factor(H, piv)
    if rc == 0.0:
        return 0.0
    lu_solve(H, piv, rhs, twist_rate)
    return rc


@njit(cache=True, nogil=True)
def state_derivative(model, state, u, wrench, gvec, dstate, work, piv):
    """``d/dt [pose, twist]`` (12,) under held forces: pose rate from the twist, twist rate from FD."""
    pose = state[0:6]
    twist = state[6:12]
    twist_to_pose_rate(pose, twist, dstate[0:6])
    return forward_dynamics(model, pose, twist, u, wrench, gvec, dstate[6:12], work, piv)


@njit(cache=True, nogil=True)
def rk4_step(model, state, u, wrench, gvec, dt_s, substeps, work, piv):
    """Advance ``state = [pose, twist]`` (12,) in place by ``dt_s`` with classic RK4 in ``substeps`` steps.

    Forces, wrench and gravity vector are held over the step. ``work`` is (RK_WORK_SIZE,).
    Returns the smallest conditioning estimate seen (0.0 if a singular pose was met).
    """
    k1 = work[_RK_K1:_RK_K1 + 12]
    k2 = work[_RK_K2:_RK_K2 + 12]
    k3 = work[_RK_K3:_RK_K3 + 12]
    k4 = work[_RK_K4:_RK_K4 + 12]
    y = work[_RK_Y:_RK_Y + 12]
    dwork = work[_RK_DYN:]
    h = dt_s / substeps
    rmin = np.inf
    for _ in range(substeps):
        rc = state_derivative(model, state, u, wrench, gvec, k1, dwork, piv)
        rmin = min(rmin, rc)
        for k in range(12):
            y[k] = state[k] + 0.5 * h * k1[k]
        rc = state_derivative(model, y, u, wrench, gvec, k2, dwork, piv)
        rmin = min(rmin, rc)
        for k in range(12):
            y[k] = state[k] + 0.5 * h * k2[k]
        rc = state_derivative(model, y, u, wrench, gvec, k3, dwork, piv)
        rmin = min(rmin, rc)
        for k in range(12):
            y[k] = state[k] + h * k3[k]
        rc = state_derivative(model, y, u, wrench, gvec, k4, dwork, piv)
        rmin = min(rmin, rc)
        for k in range(12):
            state[k] += h / 6.0 * (k1[k] + 2.0 * k2[k] + 2.0 * k3[k] + k4[k])
    return rmin


@njit(cache=True, nogil=True)
def midpoint_step(model, state, u, wrench, gvec, h, work, piv):
    """One explicit midpoint (RK2) step of ``h`` seconds, in place: for segments much shorter than a
    substep (the plant's time between a tick's read and its write). ``work`` as ``rk4_step``'s."""
    k1 = work[_RK_K1:_RK_K1 + 12]
    y = work[_RK_Y:_RK_Y + 12]
    dw = work[_RK_DYN:]
    rc = state_derivative(model, state, u, wrench, gvec, k1, dw, piv)
    for k in range(12):
        y[k] = state[k] + 0.5 * h * k1[k]
    rc2 = state_derivative(model, y, u, wrench, gvec, k1, dw, piv)
    for k in range(12):
        state[k] += h * k1[k]
    return min(rc, rc2)


@njit(cache=True, nogil=True)
def mechanical_energy(model, pose, twist, gvec, work, piv):
    """``(kinetic, potential)`` energy in J: ``T = nu^T (Mx + m_a J^T J) nu / 2``, ``U = -sum m g.c``."""
    R = work[_R:_R + 9].reshape(3, 3)
    arms = work[_ARMS:_ARMS + 18].reshape(6, 3)
    units = work[_UNITS:_UNITS + 18].reshape(6, 3)
    lengths = work[_LEN:_LEN + 6]
    J = work[_J:_J + 36].reshape(6, 6)
    Mx = work[_MX:_MX + 36].reshape(6, 6)
    ldot = work[_LDOT:_LDOT + 6]
    jdn = work[_JDN:_JDN + 6]
    leg_geometry(model, pose, R, arms, units, lengths)
    leg_jacobian(units, arms, J)
    leg_velocity_terms(units, arms, lengths, twist, ldot, jdn)
    _task_mass_matrix(model, R, arms, units, lengths, Mx, work[_T1:_T1 + 36])
    t = 0.0
    for a in range(6):
        for b in range(6):
            t += twist[a] * Mx[a, b] * twist[b]
    ma = model[L.M_A]
    for i in range(6):
        t += ma * ldot[i] * ldot[i]
    t *= 0.5
    # potential: upper body COM, cylinder COM b + e1 u, piston COM a - e2 u
    uu = 0.0
    mp = model[L.M_P]
    for k in range(3):
        c = pose[k] + R[k, 0] * model[L.C_P] + R[k, 1] * model[L.C_P + 1] + R[k, 2] * model[L.C_P + 2]
        uu -= mp * gvec[k] * c
    m1, e1, m2, e2 = model[L.M_1], model[L.E_1], model[L.M_2], model[L.E_2]
    for i in range(6):
        for k in range(3):
            b = model[L.BASE + 3 * i + k]
            a = pose[k] + arms[i, k]
            uu -= m1 * gvec[k] * (b + e1 * units[i, k])
            uu -= m2 * gvec[k] * (a - e2 * units[i, k])
    return t, uu


class DynamicsWork:
    """Work area of the dynamics kernels, allocated once."""

    def __init__(self):
        self.dyn = np.zeros(DYN_WORK_SIZE)
        self.rk = np.zeros(RK_WORK_SIZE)
        self.piv = np.zeros(6, dtype=np.int64)
        self.M = np.zeros((6, 6))
        self.V = np.zeros(6)
        self.G = np.zeros(6)
        self.J = np.zeros((6, 6))
        self.u = np.zeros(6)
        self.twist_rate = np.zeros(6)


def gravity_vector(model, base_acceleration_mps2=None) -> np.ndarray:
    """``[0, 0, -g] - a_base`` (3,), m/s^2: the gravity the bodies feel in the (translating) base frame."""
    g = np.array([0.0, 0.0, -float(model[L.GRAV])])
    if base_acceleration_mps2 is not None:
        g -= np.asarray(base_acceleration_mps2, dtype=float)
    return g
