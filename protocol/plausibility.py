"""Is a snapshot physically possible? The servo's checks of a snapshot against what it knows itself.

Defence in depth behind authentication (``protocol.credentials``): should a credential leak, a
snapshot that decodes and is well-formed must still be the dynamics of *this* platform at a
state *this* servo measured. The servo knows its own recent states (``StateHistory``: every
``ServoState`` it published, by ``seq``) and its own copy of the model, so for a snapshot
computed from state ``k`` it checks, in one numba kernel (``check_terms``), in this order:

1. ``unknown_state``: ``state_seq`` is one of its recent states and ``state_sample_time_ns`` is
   that state's sample time (a snapshot answers a state the servo really sent);
2. ``pose_mismatch``: the leg lengths of the snapshot's pose (inverse kinematics) are the
   state's measured legs, within ``tol_leg_m`` (the server's FK converges to 1e-10 m);
3. ``jacobian_mismatch``: the snapshot's ``J`` is the Jacobian at its pose;
4. ``twist_mismatch``: ``J @ twist`` gives back the state's measured leg rates;
5. ``implausible_inertia``: every eigenvalue of ``M`` lies in ``[lam_lo, lam_hi]`` (two
   Cholesky factorisations of ``M - lam_lo I`` and ``lam_hi I - M``), bounds taken over the
   workspace from the model's mass properties once at start-up (``PlausibilityBounds``);
6. ``implausible_gravity``: ``J^T G`` is the model's gravity load at the snapshot's pose,
   within ``tol_gravity_n``;
7. ``implausible_velocity``: ``|V_i|`` stays below its bound, taken over the workspace at twice
   the supervisor's leg-speed limit.

The tolerances and bounds, and how far genuine snapshots of the paper's run and of the
aggressive trajectory stay from them, are in ``docs/security.md``
(``experiments.plausibility_margins`` measures them).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from spm_model import dynamics as spm_dynamics
from spm_model import kinematics as kin
from spm_model.layout import work_offsets

__all__ = ["CHECK_REASONS", "StateHistory", "PlausibilityBounds", "PlausibilityCheck", "check_terms"]

OK, POSE, JACOBIAN, TWIST, INERTIA, GRAVITY, VELOCITY = 0, 1, 2, 3, 4, 5, 6
#: The rejection reasons of ``check_terms`` by code (``unknown_state`` is the history's own).
CHECK_REASONS = {POSE: "pose_mismatch", JACOBIAN: "jacobian_mismatch", TWIST: "twist_mismatch",
                 INERTIA: "implausible_inertia", GRAVITY: "implausible_gravity", VELOCITY: "implausible_velocity"}

# bounds vector: [lam_lo, lam_hi, tol_leg_m, tol_j, tol_rate_mps, tol_gravity_n, v_max (6)]
_B_LAM_LO, _B_LAM_HI, _B_TOL_LEG, _B_TOL_J, _B_TOL_RATE, _B_TOL_G, _B_VMAX = 0, 1, 2, 3, 4, 5, 6
BOUNDS_SIZE = 12
_W, WORK_SIZE = work_offsets(("R", 9), ("arms", 18), ("units", 18), ("len", 6), ("J", 36), ("gx", 6), ("z6", 6),
                             ("S", 36), ("L", 36))
_W_R, _W_ARMS, _W_UNITS, _W_LEN, _W_J = _W["R"], _W["arms"], _W["units"], _W["len"], _W["J"]
_W_GX, _W_Z6, _W_S, _W_L = _W["gx"], _W["z6"], _W["S"], _W["L"]


@njit(cache=True, nogil=True)
def _cholesky_ok(S, L) -> bool:
    """True when the symmetric ``S`` (6, 6) is positive definite (its Cholesky factor, into ``L``, exists)."""
    for j in range(6):
        s = S[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return False
        d = np.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, 6):
            t = S[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / d
    return True


@njit(cache=True, nogil=True)
def check_terms(model, gvec, pose, twist, M, V, G, J, legs, rates, bounds, work) -> int:
    """Checks 2-7 of the module docstring for one snapshot's terms against the state it answers.

    Parameters
    ----------
    model : the model vector. gvec : (3,) gravity (m/s^2). pose, twist : (6,) the snapshot's.
    M : (6, 6). V, G : (6,). J : (6, 6): the snapshot's terms. legs, rates : (6,) the measured
    leg lengths (m) and rates (m/s) of the state it was computed from. bounds : (BOUNDS_SIZE,).
    work : (WORK_SIZE,) scratch.

    Returns
    -------
    int : 0 when plausible, else a key of ``CHECK_REASONS``. Allocation-free.
    """
    R = work[_W_R:_W_R + 9].reshape(3, 3)
    arms = work[_W_ARMS:_W_ARMS + 18].reshape(6, 3)
    units = work[_W_UNITS:_W_UNITS + 18].reshape(6, 3)
    lengths = work[_W_LEN:_W_LEN + 6]
    Jm = work[_W_J:_W_J + 36].reshape(6, 6)
    gx = work[_W_GX:_W_GX + 6]
    z6 = work[_W_Z6:_W_Z6 + 6]
    S = work[_W_S:_W_S + 36].reshape(6, 6)
    L = work[_W_L:_W_L + 36].reshape(6, 6)
    kin.leg_geometry(model, pose, R, arms, units, lengths)
    tol = bounds[_B_TOL_LEG]
    for i in range(6):
        if not abs(lengths[i] - legs[i]) <= tol:
            return POSE
    kin.leg_jacobian(units, arms, Jm)
    tol = bounds[_B_TOL_J]
    for i in range(6):
        for k in range(6):
            if not abs(Jm[i, k] - J[i, k]) <= tol:
                return JACOBIAN
    tol = bounds[_B_TOL_RATE]
    for i in range(6):
        s = 0.0
        for k in range(6):
            s += Jm[i, k] * twist[k]
        if not abs(s - rates[i]) <= tol:
            return TWIST
    lo, hi = bounds[_B_LAM_LO], bounds[_B_LAM_HI]
    for i in range(6):
        for k in range(6):
            S[i, k] = M[i, k]
        S[i, i] -= lo
    if not _cholesky_ok(S, L):
        return INERTIA
    for i in range(6):
        for k in range(6):
            S[i, k] = -M[i, k]
        S[i, i] += hi
    if not _cholesky_ok(S, L):
        return INERTIA
    spm_dynamics.gravity_wrench(model, R, arms, units, lengths, gvec, z6, gx)
    tol = bounds[_B_TOL_G]
    for a in range(6):
        s = 0.0
        for i in range(6):
            s += Jm[i, a] * G[i]
        if not abs(s - gx[a]) <= tol:
            return GRAVITY
    for i in range(6):
        if not abs(V[i]) <= bounds[_B_VMAX + i]:
            return VELOCITY
    return OK


class StateHistory:
    """The servo's recent states (the last ``depth`` it published), by ``seq``, in preallocated rings."""

    def __init__(self, depth: int = 1024):
        self.depth = int(depth)
        self.seq = np.full(self.depth, -1, dtype=np.int64)
        self.sample_time_ns = np.zeros(self.depth, dtype=np.int64)
        self.legs = np.zeros((self.depth, 6))
        self.rates = np.zeros((self.depth, 6))

    def record(self, state) -> None:
        """Keep ``state`` (a ``ServoState``) as published (no allocation)."""
        i = state.seq % self.depth
        self.seq[i] = state.seq
        self.sample_time_ns[i] = state.sample_time_ns
        self.legs[i] = state.legs_m
        self.rates[i] = state.leg_rates_mps

    def index(self, seq: int, sample_time_ns: int) -> int:
        """The ring index of the state ``seq`` sampled at ``sample_time_ns``; -1 if it is not one of them."""
        i = seq % self.depth
        if self.seq[i] != seq or self.sample_time_ns[i] != sample_time_ns:
            return -1
        return i


@dataclass(frozen=True)
class PlausibilityBounds:
    """The bounds and tolerances of ``check_terms`` (units: kg, m, m/s, N), see ``from_model``."""

    lam_lo_kg: float
    lam_hi_kg: float
    tol_leg_m: float = 1e-6
    tol_jacobian: float = 1e-8
    tol_rate_mps: float = 1e-6
    tol_gravity_n: float = 1e-3
    v_max_n: tuple = (np.inf,) * 6
    samples: int = 0  # workspace poses the bounds were taken over

    def vector(self) -> np.ndarray:
        return np.array([self.lam_lo_kg, self.lam_hi_kg, self.tol_leg_m, self.tol_jacobian, self.tol_rate_mps,
                         self.tol_gravity_n, *self.v_max_n], dtype=float)

    @classmethod
    def from_model(cls, model, n: int = 500, seed: int = 0, max_leg_speed_mps: float = 1.2,
                   margin: float = 2.0) -> "PlausibilityBounds":
        """Bounds over ``n`` random poses of the workspace (inside the stroke) and twists (leg rates up to the speed).

        The eigenvalues of ``M`` may range from ``min / margin`` to ``max * margin`` of those seen,
        ``|V_i|`` up to ``margin`` times the largest seen (the rates at ``max_leg_speed_mps``,
        twice the supervisor's limit by default). Seeded: the same bounds every start.
        """
        rng = np.random.default_rng(seed)
        half = np.array([0.13, 0.11, 0.05, np.radians(10.0), np.radians(11.0), np.radians(21.5)])
        lam_min, lam_max, v_max, kept = np.inf, 0.0, np.zeros(6), 0
        tries = 0
        while kept < n and tries < 50 * n:
            tries += 1
            pose = model.home + rng.uniform(-1.0, 1.0, 6) * half
            if model.ik(pose).violations:
                continue
            d = model.joint_dynamics(pose)
            if d.rcond <= 0.0:
                continue
            ev = np.linalg.eigvalsh(0.5 * (d.M + d.M.T))
            lam_min, lam_max = min(lam_min, ev[0]), max(lam_max, ev[-1])
            rates = rng.normal(size=6)
            rates *= max_leg_speed_mps / np.abs(rates).max()
            twist = np.linalg.solve(d.J, rates)
            dv = model.joint_dynamics(pose, twist)
            v_max = np.maximum(v_max, np.abs(dv.V))
            kept += 1
        return cls(float(lam_min / margin), float(lam_max * margin), v_max_n=tuple(float(v) * margin for v in v_max),
                   samples=kept)


class PlausibilityCheck:
    """The servo's model, the bounds and the state history, and a work area: ``reason(snap)`` per snapshot."""

    def __init__(self, model, history: StateHistory, bounds: PlausibilityBounds | None = None):
        self.vector = model.vector
        self.gvec = np.asarray(model.gravity, dtype=float)
        self.history = history
        self.bounds = bounds if bounds is not None else PlausibilityBounds.from_model(model)
        self._b = self.bounds.vector()
        self._work = np.zeros(WORK_SIZE)

    def reason(self, snap) -> str | None:
        """None when ``snap`` (a ``DynamicsSnapshot``) is plausible, else the rejection reason."""
        h = self.history
        i = h.index(snap.state_seq, snap.state_sample_time_ns)
        if i < 0:
            return "unknown_state"
        code = check_terms(self.vector, self.gvec, snap.pose, snap.twist, snap.M, snap.V, snap.G, snap.J, h.legs[i],
                           h.rates[i], self._b, self._work)
        return None if code == OK else CHECK_REASONS[code]

    def warm_up(self) -> None:
        z6 = np.zeros(6)
        check_terms(self.vector, self.gvec, z6, z6, np.eye(6), z6, z6, np.eye(6), z6, z6, self._b, self._work)
