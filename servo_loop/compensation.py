"""Staleness compensation (beyond the paper): correct a stale snapshot with what the servo knows now.

The snapshot's ``M``, ``V``, ``G`` belong to the pose and leg rates of the state it was computed
from. The servo knows its *current* leg lengths and rates. Two selectable corrections:

* ``velocity``: keep ``M`` and ``G`` (they depend on the pose only, which moves slowly), and
  recompute the velocity-dependent ``V`` at the snapshot's pose with the current twist
  ``nu = J_s^-1 ldot_now`` (the snapshot's Jacobian);
* ``pose``: one Newton step from the snapshot's pose towards the current legs,
  ``dX = J_s^-1 (l_now - l(X_s))`` (angles through ``E^-1``), then ``M``, ``V``, ``G`` at that pose
  with the current twist: the model evaluated at the present, from a stale starting point.

Each is one numba kernel with a preallocated work area; ``spm bench`` reports the per-tick
cost and ``spm sweep`` how far each extends the staleness tolerance.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from spm_model import DynamicsData
from spm_model import dynamics as spm_dynamics
from spm_model import kinematics as kin
from spm_model.argcheck import one_of
from spm_model.layout import work_offsets
from spm_model.linalg import lu_factor, lu_solve

MODES = ("none", "velocity", "pose")
_NONE, _VELOCITY, _POSE = 0, 1, 2

_W, WORK = work_offsets(("A", 36), ("tw", 6), ("d", 6), ("pc", 6), ("pr", 6), ("R", 9), ("arms", 18),
                        ("units", 18), ("ls", 6), ("J", 36))
_W_A, _W_TW, _W_D, _W_PC, _W_PR = _W["A"], _W["tw"], _W["d"], _W["pc"], _W["pr"]
_W_R, _W_ARMS, _W_UNITS, _W_LS, _W_J = _W["R"], _W["arms"], _W["units"], _W["ls"], _W["J"]


@njit(cache=True, nogil=True)
def compensate(mode, model, pose_s, J_s, M_s, V_s, G_s, l_now, ld_now, gvec, M, V, G, work, dyn_work, piv):
    """Corrected ``M``, ``V``, ``G`` (out) for a stale snapshot; returns False when it could not (kept as is)."""
    A = work[_W_A:_W_A + 36].reshape(6, 6)
    tw = work[_W_TW:_W_TW + 6]
    d = work[_W_D:_W_D + 6]
    pc = work[_W_PC:_W_PC + 6]
    pr = work[_W_PR:_W_PR + 6]
    R = work[_W_R:_W_R + 9].reshape(3, 3)
    arms = work[_W_ARMS:_W_ARMS + 18].reshape(6, 3)
    units = work[_W_UNITS:_W_UNITS + 18].reshape(6, 3)
    ls = work[_W_LS:_W_LS + 6]
    Jc = work[_W_J:_W_J + 36].reshape(6, 6)
    for a in range(6):
        for b in range(6):
            A[a, b] = J_s[a, b]
            M[a, b] = M_s[a, b]
        V[a] = V_s[a]
        G[a] = G_s[a]
    if lu_factor(A, piv) < 1e-12:
        return False
    for k in range(6):
        pc[k] = pose_s[k]
    if mode == _POSE:
        kin.leg_geometry(model, pose_s, R, arms, units, ls)
        for i in range(6):
            d[i] = l_now[i] - ls[i]
        lu_solve(A, piv, d, tw)  # a small twist-like displacement
        kin.twist_to_pose_rate(pose_s, tw, pr)
        for k in range(6):
            pc[k] = pose_s[k] + pr[k]
        kin.leg_geometry(model, pc, R, arms, units, ls)
        kin.leg_jacobian(units, arms, A)
        if lu_factor(A, piv) < 1e-12:
            return False
    lu_solve(A, piv, ld_now, tw)  # the current twist
    rc = spm_dynamics.joint_space_dynamics(model, pc, tw, gvec, M, V, G, Jc, dyn_work, piv)
    if rc > 0.0 and mode == _POSE:
        return True
    for a in range(6):  # velocity mode (only V replaced), or a failure (everything restored)
        for b in range(6):
            M[a, b] = M_s[a, b]
        G[a] = G_s[a]
        if rc <= 0.0:
            V[a] = V_s[a]
    return rc > 0.0


class Compensator:
    """Preallocated output terms and work of ``compensate``; ``apply`` returns the terms to use."""

    def __init__(self, mode: str, model_vector: np.ndarray, gvec: np.ndarray):
        one_of("--compensation", mode, MODES)
        self.mode = mode
        self.code = MODES.index(mode)
        self.model = model_vector
        self.gvec = np.asarray(gvec, dtype=float)
        self.out = DynamicsData()  # M, V, G corrected (pose, twist and J stay those of the snapshot)
        self.work = np.zeros(WORK)
        self.dyn_work = np.zeros(spm_dynamics.DYN_WORK_SIZE)
        self.piv = np.zeros(6, dtype=np.int64)
        self.failures = 0

    def apply(self, snap: DynamicsData, l_now: np.ndarray, ld_now: np.ndarray) -> DynamicsData:
        """The terms of ``snap`` (the stale ones in use) corrected with the current legs and rates."""
        o = self.out
        if not compensate(self.code, self.model, snap.pose, snap.J, snap.M, snap.V, snap.G, l_now, ld_now, self.gvec,
                          o.M, o.V, o.G, self.work, self.dyn_work, self.piv):
            self.failures += 1
        return o
