"""Joint-space controllers of the servo: conventional SMC, enhanced SMC (perturbation estimation), PID.

The paper's section 2, in its notation (``docs/reproduction.md`` sets our readings beside the paper's claims):

* sliding function with reaching-phase alleviation, eq. (4)-(5):
  ``s = edot + lambda e - g(t)``, ``g(t) = (edot(0) + lambda e(0)) exp(-phi t)`` so ``s(0) = 0``;
  ``e = l - l_d`` (m), ``s`` in m/s;
* conventional SMC, eq. (6):
  ``u = M (ldd_d - lambda edot + gdot) - k sat(s / s0) + V + G``;
* enhanced SMC, eq. (9) with the perturbation estimate eq. (19), per leg:
  ``u = M (ldd_d - lambda edot + gdot - Phi_hat) - k_r sat(s / s0) + V + G``,
  ``Phi_hat = k_p (s + h int_0^t s dt)``, ``k_p = omega_n``;
* the baseline the paper's introduction names: independent-joint PID with gravity
  feed-forward, ``u = G - K_p e - K_i int e dt - K_d edot`` (integral clamped against wind-up).

Beyond the paper, re-entry after a stall: when a tick comes more than ``reentry_after_ms``
after the previous one (the machine stalled, the drive held its force, the platform drifted),
the reaching-phase alleviation is re-armed at that tick, ``g(t) = (edot + lambda e) at t_r
exp(-phi (t - t_r))``, so ``s(t_r) = 0`` again and the error is brought back along the same
smooth path the paper uses for the initial error, with the leg rate continuous, instead of a
reaching phase from far outside the boundary layer. The estimator's integral is kept. Measured
in simulation (90 ms stall at t = 6.1 s of the paper's run): without it the catch-up reaches
0.53 m/s and overshoots into the soft limit; see ``tests/unit/test_faults.py``. ``inf`` turns it off.

``M``, ``V``, ``G`` come from the latest dynamics snapshot, however old. The integrals use the
measured elapsed time ``dt_s`` of each tick. Everything is one numba kernel over preallocated
gains and state arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from spm_model import OptionError, ParameterError
from spm_model.layout import work_offsets

CONVENTIONAL, ENHANCED, PID = 0, 1, 2
KINDS = {"conventional": CONVENTIONAL, "enhanced": ENHANCED, "pid": PID}

# rows of the gains matrix (N_GAINS, 6) = (10, 6)
G_LAMBDA, G_S0, G_K, G_KP, G_H, G_PHI, G_PID_P, G_PID_I, G_PID_D, G_REENTRY = range(10)
N_GAINS = 10
# state vector layout: init flag, sigma (6), g0 (6), PID integral (6), t0 of g (s), re-entries
S_INIT, S_SIGMA, S_G0, S_EINT, S_T0, S_REENTRIES = 0, 1, 7, 13, 19, 20
STATE_SIZE = 21


@dataclass(frozen=True)
class SmcGains:
    """The paper's section 4 values (the same for every leg)."""

    lambda_rad_s: float = 14.0 * math.pi  # desired control bandwidth
    s0_mps: float = 0.06  # boundary layer thickness
    k_n: float = 160.0  # switching gain k_j = k_r,j
    omega_n_rad_s: float = 3.0 * math.pi  # perturbation estimator bandwidth, k_p = omega_n
    h_rad_s: float = 14.0 * math.pi  # integral weight of the estimator, h = lambda
    phi_rad_s: float = 14.0 * math.pi  # decay of the reaching-phase alleviation, phi = lambda
    # re-arm the alleviation after a stall longer than this (beyond the paper). Not shorter: in
    # simulation with 30 stalls of 8-40 ms, re-arming at 10 ms raised the RMS errors 10-25% (the
    # smooth return is slower than the reaching law's); from ~60 ms on the reaching law's catch-up
    # breaks the supervisor's limits (leg speed, soft limits), the smooth return does not.
    reentry_after_ms: float = 50.0

    def __post_init__(self):
        for f in ("lambda_rad_s", "s0_mps", "omega_n_rad_s", "h_rad_s", "phi_rad_s"):
            v = getattr(self, f)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ParameterError(f"smc.{f}", v, "must be a finite number > 0")
        r = self.reentry_after_ms
        if isinstance(r, bool) or not isinstance(r, (int, float)) or math.isnan(r) or r <= 1.0:
            raise ParameterError("smc.reentry_after_ms", r, "must be a number of ms > 1 (one period), or inf")
        if not (math.isfinite(self.k_n) and self.k_n >= 0):
            raise ParameterError("smc.k_n", self.k_n, "must be a finite number >= 0")


@dataclass(frozen=True)
class PidGains:
    """Independent-joint PID, tuned for about 60 rad/s bandwidth on a 25 kg leg-space mass."""

    kp_npm: float = 9.0e4  # 25 kg x (60 rad/s)^2
    ki_npms: float = 5.4e5  # kp x 6 rad/s: integral action below a tenth of the bandwidth
    kd_nspm: float = 2.1e3  # 2 x 0.7 x 25 kg x 60 rad/s
    integral_limit_n: float = 300.0  # |K_i int e| clamp (anti-wind-up), N

    def __post_init__(self):
        for f in ("kp_npm", "ki_npms", "kd_nspm", "integral_limit_n"):
            v = getattr(self, f)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ParameterError(f"pid.{f}", v, "must be a finite number >= 0")


@dataclass(frozen=True)
class ControllerConfig:
    kind: str = "enhanced"
    smc: SmcGains = field(default_factory=SmcGains)
    pid: PidGains = field(default_factory=PidGains)

    def __post_init__(self):
        if self.kind not in KINDS:
            raise OptionError("--controller", self.kind, f"must be one of {', '.join(KINDS)}")

    def gains(self) -> np.ndarray:
        g = np.zeros((N_GAINS, 6))
        s, p = self.smc, self.pid
        g[G_LAMBDA], g[G_S0], g[G_K] = s.lambda_rad_s, s.s0_mps, s.k_n
        g[G_KP], g[G_H], g[G_PHI] = s.omega_n_rad_s, s.h_rad_s, s.phi_rad_s
        g[G_PID_P], g[G_PID_I], g[G_PID_D] = p.kp_npm, p.ki_npms, p.kd_nspm
        g[G_REENTRY] = s.reentry_after_ms * 1e-3  # s
        return g


@njit(cache=True, nogil=True)
def sat(x):
    """``x`` for ``|x| <= 1``, ``sign(x)`` otherwise."""
    if x > 1.0:
        return 1.0
    if x < -1.0:
        return -1.0
    return x


@njit(cache=True, nogil=True)
def controller_update(kind, gains, state, t_s, dt_s, l, ld, l_d, ld_d, ldd_d, M, V, G, pid_int_limit_n,
                      u, s, phi_hat):
    """One controller update.

    Parameters
    ----------
    kind : int, CONVENTIONAL, ENHANCED or PID.
    gains : (N_GAINS, 6) per-leg gains (rows G_*).
    state : (STATE_SIZE,) controller state, zeroed before the first tick.
    t_s : float, time since the start of the run (s); dt_s : measured time since the last tick (s).
    l, ld : (6,) measured leg lengths (m) and rates (m/s).
    l_d, ld_d, ldd_d : (6,) desired leg lengths, rates, accelerations.
    M, V, G : the dynamics snapshot in use: (6, 6) kg, (6,) N, (6,) N.
    pid_int_limit_n : PID integral clamp, N.
    u : (6,) out, commanded forces (N, before the drive's limit).
    s : (6,) out, sliding functions (m/s).
    phi_hat : (6,) out, perturbation estimate (m/s^2; zero unless enhanced).
    """
    first = state[S_INIT] == 0.0
    reentry = (not first) and kind != PID and dt_s > gains[G_REENTRY, 0]
    if first or reentry:
        state[S_T0] = t_s
    if reentry:
        state[S_REENTRIES] += 1.0
    t_g = t_s - state[S_T0]  # time since the alleviation was (re-)armed
    for j in range(6):
        lam = gains[G_LAMBDA, j]
        e = l[j] - l_d[j]
        ed = ld[j] - ld_d[j]
        if first or reentry:
            state[S_G0 + j] = ed + lam * e
        if first:
            state[S_SIGMA + j] = 0.0
            state[S_EINT + j] = 0.0
        gj = state[S_G0 + j] * math.exp(-gains[G_PHI, j] * t_g)
        sj = ed + lam * e - gj
        s[j] = sj
        if not first:
            state[S_SIGMA + j] += sj * dt_s
            state[S_EINT + j] += e * dt_s
        if kind == ENHANCED:
            phi_hat[j] = gains[G_KP, j] * (sj + gains[G_H, j] * state[S_SIGMA + j])
        else:
            phi_hat[j] = 0.0
    state[S_INIT] = 1.0
    if kind == PID:
        for j in range(6):
            e = l[j] - l_d[j]
            ed = ld[j] - ld_d[j]
            ki = gains[G_PID_I, j]
            if ki > 0.0:
                lim = pid_int_limit_n / ki
                if state[S_EINT + j] > lim:
                    state[S_EINT + j] = lim
                elif state[S_EINT + j] < -lim:
                    state[S_EINT + j] = -lim
            u[j] = G[j] - gains[G_PID_P, j] * e - ki * state[S_EINT + j] - gains[G_PID_D, j] * ed
        return
    for j in range(6):
        acc_j = 0.0
        for k in range(6):
            lam = gains[G_LAMBDA, k]
            edk = ld[k] - ld_d[k]
            gk = state[S_G0 + k] * math.exp(-gains[G_PHI, k] * t_g)
            a = ldd_d[k] - lam * edk - gains[G_PHI, k] * gk - phi_hat[k]
            acc_j += M[j, k] * a
        u[j] = acc_j - gains[G_K, j] * sat(s[j] / gains[G_S0, j]) + V[j] + G[j]


# The controller's own arrays live in one buffer (``Controller._buf``), so that the per-tick call hands the
# kernel one array for five (numba unboxes every argument of every call).
_B, CONTROLLER_BUF = work_offsets(("gains", N_GAINS * 6), ("state", STATE_SIZE), ("u", 6), ("s", 6), ("phi", 6))
_B_GAINS, _B_STATE, _B_U, _B_S, _B_PHI = _B["gains"], _B["state"], _B["u"], _B["s"], _B["phi"]


@njit(cache=True, nogil=True)
def controller_update_packed(kind, buf, t_s, dt_s, l, ld, l_d, ld_d, ldd_d, M, V, G, pid_int_limit_n):
    """``controller_update`` with the gains, the state and the three outputs taken from the controller's one
    buffer (``CONTROLLER_BUF`` float64): the same kernel, so the same numbers."""
    controller_update(kind, buf[_B_GAINS:_B_GAINS + N_GAINS * 6].reshape(N_GAINS, 6), buf[_B_STATE:_B_STATE + STATE_SIZE],
                      t_s, dt_s, l, ld, l_d, ld_d, ldd_d, M, V, G, pid_int_limit_n, buf[_B_U:_B_U + 6],
                      buf[_B_S:_B_S + 6], buf[_B_PHI:_B_PHI + 6])


class Controller:
    """A controller: constant gains plus preallocated state; ``update`` is allocation-free.

    ``gains``, ``state``, ``u``, ``s`` and ``phi_hat`` are views into one buffer (``_buf``): assign
    into them (``c.state[:] = ...``), never rebind them.
    """

    def __init__(self, config: ControllerConfig):
        self.config = config
        self.kind = KINDS[config.kind]
        self._buf = buf = np.zeros(CONTROLLER_BUF)
        self.gains = buf[_B_GAINS:_B_GAINS + N_GAINS * 6].reshape(N_GAINS, 6)
        self.gains[:] = config.gains()
        self.state = buf[_B_STATE:_B_STATE + STATE_SIZE]
        self.pid_int_limit_n = float(config.pid.integral_limit_n)
        self.u = buf[_B_U:_B_U + 6]
        self.s = buf[_B_S:_B_S + 6]
        self.phi_hat = buf[_B_PHI:_B_PHI + 6]

    @property
    def name(self) -> str:
        return self.config.kind

    @property
    def s0_mps(self) -> float:
        return float(self.config.smc.s0_mps)

    def reset(self) -> None:
        self.state[:] = 0.0

    @property
    def reentries(self) -> int:
        """How many times the reaching-phase alleviation was re-armed after a stall."""
        return int(self.state[S_REENTRIES])

    def update(self, t_s, dt_s, l, ld, l_d, ld_d, ldd_d, M, V, G) -> np.ndarray:
        controller_update_packed(self.kind, self._buf, t_s, dt_s, l, ld, l_d, ld_d, ldd_d, M, V, G,
                                 self.pid_int_limit_n)
        return self.u
