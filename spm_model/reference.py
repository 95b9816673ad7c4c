"""Plain-numpy reference implementations of every numba kernel, written for clarity, not speed.

Each function computes what its kernel computes, in matrix form (explicit body Jacobians,
``np.linalg``), so that a coding slip in the hand-expanded kernels shows up as a mismatch in
``tests/unit/test_kernels_vs_reference.py``. ``spm bench`` times both.
"""

from __future__ import annotations

import numpy as np

from . import layout as L


def skew(v: np.ndarray) -> np.ndarray:
    """``[v]x`` (3, 3): ``skew(v) @ w == cross(v, w)``."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def rotation_matrix(alpha: float, beta: float, gamma: float) -> np.ndarray:
    ca, sa, cb, sb, cg, sg = np.cos(alpha), np.sin(alpha), np.cos(beta), np.sin(beta), np.cos(gamma), np.sin(gamma)
    rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    rz = np.array([[cg, -sg, 0], [sg, cg, 0], [0, 0, 1]])
    return rz @ ry @ rx


def euler_rate_matrix(alpha: float, beta: float, gamma: float) -> np.ndarray:
    rz = rotation_matrix(0.0, 0.0, gamma)
    rzy = rz @ rotation_matrix(0.0, beta, 0.0)
    return np.column_stack([rzy[:, 0], rz[:, 1], [0.0, 0.0, 1.0]])


def joints(model: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return model[L.BASE:L.BASE + 18].reshape(6, 3), model[L.PLAT:L.PLAT + 18].reshape(6, 3)


def leg_geometry(model, pose):
    """``(R, arms, units, lengths, violations)`` of one pose."""
    B, P = joints(model)
    R = rotation_matrix(*pose[3:6])
    arms = P @ R.T
    legs = pose[:3] + arms - B
    lengths = np.linalg.norm(legs, axis=1)
    units = legs / lengths[:, None]
    bad = (lengths < model[L.L_MIN]) | (lengths > model[L.L_MAX]) | ~np.isfinite(lengths)
    return R, arms, units, lengths, int(np.sum(bad * (1 << np.arange(6))))


def leg_jacobian(units, arms):
    return np.hstack([units, np.cross(arms, units)])


def leg_velocity_terms(units, arms, lengths, twist):
    v, w = twist[:3], twist[3:]
    adot = v + np.cross(w, arms)
    ldot = np.einsum("ij,ij->i", units, adot)
    centripetal = np.cross(w, np.cross(w, arms))
    jdn = (np.einsum("ij,ij->i", adot, adot) - ldot ** 2) / lengths + np.einsum("ij,ij->i", units, centripetal)
    return ldot, jdn


def twist_to_pose_rate(pose, twist):
    return np.concatenate([twist[:3], np.linalg.solve(euler_rate_matrix(*pose[3:6]), twist[3:])])


def forward_kinematics(model, lengths, guess, tol_m=1e-10, max_iter=30):
    """Newton-Raphson with halving line search; ``(pose, iterations, residual_m, converged)``."""
    pose = np.array(guess, dtype=float)

    def resid(p):
        return leg_geometry(model, p)[3] - lengths

    r = resid(pose)
    err = np.max(np.abs(r))
    it = 0
    while err >= tol_m and it < max_iter:
        _, arms, units, _, _ = leg_geometry(model, pose)
        A = leg_jacobian(units, arms) @ np.block([[np.eye(3), np.zeros((3, 3))],
                                                  [np.zeros((3, 3)), euler_rate_matrix(*pose[3:6])]])
        try:
            dx = np.linalg.solve(A, -r)
        except np.linalg.LinAlgError:
            break
        step, improved = 1.0, False
        for _ in range(9):
            trial = pose + step * dx
            r2 = resid(trial)
            e2 = np.max(np.abs(r2))
            if e2 < err:
                improved = True
                break
            step *= 0.5
        it += 1
        if not improved:
            break
        pose, r, err = trial, r2, e2
    ok = bool(err < tol_m and pose[2] > 0 and abs(pose[3]) < np.pi / 2 and abs(pose[4]) < np.pi / 2)
    return pose, it, float(err), ok


def _body_jacobians(model, pose):
    """Per body: (mass, Jc (3, 6), Jw (3, 6), world inertia (3, 3), com (3,)) at ``pose``."""
    R, arms, units, lengths, _ = leg_geometry(model, pose)
    B, _ = joints(model)
    bodies = []
    rc = R @ model[L.C_P:L.C_P + 3]
    Ip = model[L.I_P:L.I_P + 9].reshape(3, 3)
    bodies.append((model[L.M_P], np.hstack([np.eye(3), -skew(rc)]), np.hstack([np.zeros((3, 3)), np.eye(3)]),
                   R @ Ip @ R.T, pose[:3] + rc))
    for i in range(6):
        u, l, r = units[i], lengths[i], arms[i]
        P = np.eye(3) - np.outer(u, u)
        A = np.hstack([np.eye(3), -skew(r)])
        Jw = skew(u) @ A / l
        bodies.append((model[L.M_1], model[L.E_1] / l * P @ A, Jw, model[L.I_1] * P, B[i] + model[L.E_1] * u))
        bodies.append((model[L.M_2], (np.eye(3) - model[L.E_2] / l * P) @ A, Jw, model[L.I_2] * P,
                       pose[:3] + r - model[L.E_2] * u))
    return bodies


def task_mass_matrix(model, pose):
    """``Mx = sum Jc^T m Jc + Jw^T I Jw`` (6, 6), actuator rotors excluded."""
    Mx = np.zeros((6, 6))
    for m, Jc, Jw, Iw, _ in _body_jacobians(model, pose):
        Mx += m * Jc.T @ Jc + Jw.T @ Iw @ Jw
    return Mx


def _body_accelerations(model, pose, twist, twist_rate):
    """Per body: (Jc, Jw, m, Iw, com acceleration, angular velocity, angular acceleration)."""
    R, arms, units, lengths, _ = leg_geometry(model, pose)
    v, w = twist[:3], twist[3:]
    vd, wd = twist_rate[:3], twist_rate[3:]
    out = []
    rc = R @ model[L.C_P:L.C_P + 3]
    Ip = model[L.I_P:L.I_P + 9].reshape(3, 3)
    out.append((np.hstack([np.eye(3), -skew(rc)]), np.hstack([np.zeros((3, 3)), np.eye(3)]), model[L.M_P],
                R @ Ip @ R.T, vd + np.cross(wd, rc) + np.cross(w, np.cross(w, rc)), w, wd))
    e1, e2 = model[L.E_1], model[L.E_2]
    for i in range(6):
        u, l, r = units[i], lengths[i], arms[i]
        adot = v + np.cross(w, r)
        addot = vd + np.cross(wd, r) + np.cross(w, np.cross(w, r))
        ld = u @ adot
        udot = (adot - ld * u) / l
        ldd = udot @ adot + u @ addot
        uddot = (addot - ldd * u - 2 * ld * udot) / l
        wl = np.cross(u, adot) / l
        wld = np.cross(u, addot) / l - 2 * ld * wl / l
        P = np.eye(3) - np.outer(u, u)
        A = np.hstack([np.eye(3), -skew(r)])
        Jw = skew(u) @ A / l
        out.append((e1 / l * P @ A, Jw, model[L.M_1], model[L.I_1] * P, e1 * uddot, wl, wld))
        out.append(((np.eye(3) - e2 / l * P) @ A, Jw, model[L.M_2], model[L.I_2] * P, addot - e2 * uddot, wl, wld))
    return out


def generalized_force(model, pose, twist, twist_rate, gvec):
    """``Q = sum Jc^T m (a_c - g) + Jw^T (I wdot + w x I w)`` (6,)."""
    Q = np.zeros(6)
    for Jc, Jw, m, Iw, ac, wb, wdb in _body_accelerations(model, pose, twist, twist_rate):
        Q += Jc.T @ (m * (ac - gvec)) + Jw.T @ (Iw @ wdb + np.cross(wb, Iw @ wb))
    return Q


def passive_leg_force(model, lengths, ldot):
    f = model[L.B_V] * ldot + model[L.F_C] * np.tanh(ldot / model[L.V_C])
    over = lengths - model[L.L_MAX]
    under = model[L.L_MIN] - lengths
    bump_hi = np.where(over > 0, np.minimum(-model[L.K_ES] * over - model[L.C_ES] * ldot, 0.0), 0.0)
    bump_lo = np.where(under > 0, np.maximum(model[L.K_ES] * under - model[L.C_ES] * ldot, 0.0), 0.0)
    return f - bump_hi - bump_lo


def joint_space_dynamics(model, pose, twist, gvec):
    """``(M, V, G, J)`` of eq. (1) via ``np.linalg.inv``."""
    _, arms, units, lengths, _ = leg_geometry(model, pose)
    J = leg_jacobian(units, arms)
    Jinv = np.linalg.inv(J)
    ldot, jdn = leg_velocity_terms(units, arms, lengths, twist)
    Mx = task_mass_matrix(model, pose)
    C = generalized_force(model, pose, twist, np.zeros(6), np.zeros(3))
    Gx = generalized_force(model, pose, np.zeros(6), np.zeros(6), gvec)
    M = Jinv.T @ Mx @ Jinv + model[L.M_A] * np.eye(6)
    V = Jinv.T @ (C - Mx @ Jinv @ jdn) + model[L.B_V] * ldot
    G = Jinv.T @ Gx
    return 0.5 * (M + M.T), V, G, J


def inverse_dynamics(model, pose, twist, twist_rate, wrench, gvec):
    _, arms, units, lengths, _ = leg_geometry(model, pose)
    J = leg_jacobian(units, arms)
    f = np.linalg.solve(J.T, generalized_force(model, pose, twist, twist_rate, gvec) - wrench)
    ldot, jdn = leg_velocity_terms(units, arms, lengths, twist)
    return f + model[L.M_A] * (J @ twist_rate + jdn) + passive_leg_force(model, lengths, ldot)


def forward_dynamics(model, pose, twist, u, wrench, gvec):
    _, arms, units, lengths, _ = leg_geometry(model, pose)
    J = leg_jacobian(units, arms)
    ldot, jdn = leg_velocity_terms(units, arms, lengths, twist)
    H = task_mass_matrix(model, pose) + model[L.M_A] * J.T @ J
    rhs = J.T @ (u - passive_leg_force(model, lengths, ldot) - model[L.M_A] * jdn) + wrench \
        - generalized_force(model, pose, twist, np.zeros(6), gvec)
    return np.linalg.solve(H, rhs)


def mechanical_energy(model, pose, twist, gvec):
    """``(kinetic, potential)`` in J, body by body from each body's own velocity (not from Mx)."""
    R, arms, units, lengths, _ = leg_geometry(model, pose)
    t = 0.0
    u_pot = 0.0
    for m, Jc, Jw, Iw, com in _body_jacobians(model, pose):
        vc, wb = Jc @ twist, Jw @ twist
        t += 0.5 * m * vc @ vc + 0.5 * wb @ Iw @ wb
        u_pot -= m * gvec @ com
    ldot, _ = leg_velocity_terms(units, arms, lengths, twist)
    t += 0.5 * model[L.M_A] * ldot @ ldot
    return t, u_pot


def legs_from_pose_derivatives(model, pose, pose_rate, pose_acc):
    """``(l, ldot, lddot)`` from a pose and its derivatives (Euler angle rates)."""
    _, arms, units, lengths, bad = leg_geometry(model, pose)
    E = euler_rate_matrix(*pose[3:6])
    # dE/dt by the chain rule on the closed form, written independently of the kernel
    b, g = pose[4], pose[5]
    bd, gd = pose_rate[4], pose_rate[5]
    dE_db = np.array([[-np.cos(g) * np.sin(b), 0, 0], [-np.sin(g) * np.sin(b), 0, 0], [-np.cos(b), 0, 0]])
    dE_dg = np.array([[-np.sin(g) * np.cos(b), -np.cos(g), 0], [np.cos(g) * np.cos(b), -np.sin(g), 0], [0, 0, 0]])
    Ed = dE_db * bd + dE_dg * gd
    twist = np.concatenate([pose_rate[:3], E @ pose_rate[3:]])
    twist_rate = np.concatenate([pose_acc[:3], E @ pose_acc[3:] + Ed @ pose_rate[3:]])
    J = leg_jacobian(units, arms)
    _, jdn = leg_velocity_terms(units, arms, lengths, twist)
    return lengths, J @ twist, J @ twist_rate + jdn, bad
