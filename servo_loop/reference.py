"""Plain-numpy references of the servo's numba kernels (controllers, velocity filter), for tests.

Written straight from the paper's equations in vector form, not by translating the kernels.
"""

from __future__ import annotations

import numpy as np


class SmcReference:
    """Eq. (4)-(7) and (9), (19) with per-leg gains as arrays; ``enhanced`` selects (9)+(19)."""

    def __init__(self, lam, s0, k, kp, h, phi, enhanced: bool, reentry_after_s: float = np.inf):
        self.lam, self.s0, self.k, self.kp, self.h, self.phi = map(np.asarray, (lam, s0, k, kp, h, phi))
        self.enhanced = enhanced
        self.reentry_after_s = reentry_after_s
        self.g0 = None
        self.t0 = 0.0
        self.sigma = np.zeros(6)

    def update(self, t, dt, l, ld, l_d, ld_d, ldd_d, M, V, G):
        e, ed = l - l_d, ld - ld_d
        first = self.g0 is None
        if first or dt > self.reentry_after_s:  # a stall: re-arm the alleviation at this tick
            self.g0 = ed + self.lam * e  # g(t0) makes s(t0) = 0
            self.t0 = t
        g = self.g0 * np.exp(-self.phi * (t - self.t0))
        gdot = -self.phi * g
        s = ed + self.lam * e - g
        if not first:
            self.sigma = self.sigma + s * dt
        phi_hat = self.kp * (s + self.h * self.sigma) if self.enhanced else np.zeros(6)
        u = M @ (ldd_d - self.lam * ed + gdot - phi_hat) - self.k * np.clip(s / self.s0, -1, 1) + V + G
        return u, s, phi_hat


def pid_reference(e_int, l, ld, l_d, ld_d, G, kp, ki, kd, dt, limit_n):
    """Independent-joint PID with gravity feed-forward; returns ``(u, e_int)``."""
    e = l - l_d
    e_int = np.clip(e_int + e * dt, -limit_n / ki, limit_n / ki)
    return G - kp * e - ki * e_int - kd * (ld - ld_d), e_int


def velocity_reference(counts, q, dt, tau):
    """Backward difference of a count sequence (n, 6) plus the first-order low-pass; rates (n, 6)."""
    counts = np.asarray(counts, dtype=float)
    v = np.zeros_like(counts)
    a = 1.0 - np.exp(-dt / tau)
    for i in range(1, counts.shape[0]):
        raw = (counts[i] - counts[i - 1]) * q / dt
        v[i] = v[i - 1] + a * (raw - v[i - 1])
    return v


def compensation_reference(mode, model, pose_s, J_s, M_s, V_s, G_s, l_now, ld_now, gvec):
    """Numpy reference of ``servo_loop.compensation.compensate``: ``(M, V, G)``."""
    from spm_model import reference as ref

    if mode == "none":
        return M_s, V_s, G_s
    pc = np.asarray(pose_s, float)
    J = J_s
    if mode == "pose":
        ls = ref.leg_geometry(model, pose_s)[3]
        dtw = np.linalg.solve(J_s, l_now - ls)
        pc = pose_s + ref.twist_to_pose_rate(pose_s, dtw)
        _, arms, units, _, _ = ref.leg_geometry(model, pc)
        J = ref.leg_jacobian(units, arms)
    tw = np.linalg.solve(J, ld_now)
    M, V, G, _ = ref.joint_space_dynamics(model, pc, tw, gvec)
    if mode == "velocity":
        return M_s, V, G_s
    return M, V, G
