"""The dynamics server's computation, pure: measured legs in, FK pose and M, V, G out.

What the paper's PC did every 2-3 ms: Newton-Raphson forward kinematics warm-started from
the previous solution, the platform twist from the measured leg rates (``nu = J^-1 ldot``),
then the joint-space inertia, Coriolis/centrifugal plus viscous, and gravity terms of eq. (1)
(``spm_model.dynamics.joint_space_dynamics``). One numba kernel; the same code runs inside
``spm simulate``'s simulated dynamics link and in the real dynamics server process.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from spm_model import PlatformModel
from spm_model import dynamics as dyn
from spm_model import kinematics as kin
from spm_model.layout import work_offsets
from spm_model.linalg import lu_factor, lu_solve
from spm_model.model import FK_MAX_ITER, FK_TOL_M

_T, TMP_SIZE = work_offsets(("R", 9), ("arms", 18), ("units", 18), ("len", 6), ("J", 36))
_T_R, _T_ARMS, _T_UNITS, _T_LEN, _T_J = _T["R"], _T["arms"], _T["units"], _T["len"], _T["J"]


@njit(cache=True, nogil=True)
def dynamics_from_legs(model, legs, rates, guess, gvec, tol_m, max_iter, pose, twist, M, V, G, J, fk_work, piv,
                       dyn_work, tmp):
    """FK, twist and joint-space dynamics from measured legs.

    Parameters
    ----------
    legs, rates : (6,) measured leg lengths (m) and rates (m/s).
    guess : (6,) warm start (the previous pose).
    gvec : (3,) gravity the controller's model assumes (fixed base: ``[0, 0, -g]``).
    pose, twist, M, V, G, J : out.
    fk_work : (kin.FK_WORK_SIZE,); piv : (6,) int64; dyn_work : (dyn.DYN_WORK_SIZE,); tmp : (TMP_SIZE,).

    Returns
    -------
    (fk_iterations, fk_residual_m, fk_converged, rcond) ; outputs other than ``pose`` are
    valid only when converged and ``rcond > 0``.
    """
    it, res, ok = kin.forward_kinematics(model, legs, guess, pose, fk_work, piv, tol_m, max_iter)
    if not ok:
        return it, res, False, 0.0
    R = tmp[_T_R:_T_R + 9].reshape(3, 3)
    arms = tmp[_T_ARMS:_T_ARMS + 18].reshape(6, 3)
    units = tmp[_T_UNITS:_T_UNITS + 18].reshape(6, 3)
    lens = tmp[_T_LEN:_T_LEN + 6]
    A = tmp[_T_J:_T_J + 36].reshape(6, 6)
    kin.leg_geometry(model, pose, R, arms, units, lens)
    kin.leg_jacobian(units, arms, A)
    if lu_factor(A, piv) < 1e-12:
        return it, res, ok, 0.0
    lu_solve(A, piv, rates, twist)
    rc = dyn.joint_space_dynamics(model, pose, twist, gvec, M, V, G, J, dyn_work, piv)
    return it, res, ok, rc


_K, COMPUTE_WORK = work_offsets(("fk", kin.FK_WORK_SIZE), ("dyn", dyn.DYN_WORK_SIZE), ("tmp", TMP_SIZE))
_K_FK, _K_DYN, _K_TMP = _K["fk"], _K["dyn"], _K["tmp"]


@njit(cache=True, nogil=True)
def dynamics_from_legs_packed(model, legs, rates, guess, gvec, tol_m, max_iter, pose, twist, M, V, G, J, work, piv):
    """``dynamics_from_legs`` with its three scratch areas in one buffer (``COMPUTE_WORK`` float64), and the
    warm start ``guess`` moved to the new pose when the result is valid (converged, ``rcond > 0``).

    One call and three array arguments fewer per computation (numba unboxes each argument of
    each call); the same kernel, so the same numbers.
    """
    it, res, ok, rc = dynamics_from_legs(model, legs, rates, guess, gvec, tol_m, max_iter, pose, twist, M, V, G, J,
                                         work[_K_FK:_K_FK + kin.FK_WORK_SIZE], piv,
                                         work[_K_DYN:_K_DYN + dyn.DYN_WORK_SIZE], work[_K_TMP:_K_TMP + TMP_SIZE])
    if ok and rc > 0.0:
        for k in range(6):
            guess[k] = pose[k]
    return it, res, ok, rc


class DynamicsComputer:
    """The constant model plus the server's work area and warm-start memory; results in ``data``."""

    def __init__(self, model: PlatformModel | None = None, tol_m: float = FK_TOL_M, max_iter: int = FK_MAX_ITER):
        self.model = model if model is not None else PlatformModel()
        self.vector = self.model.vector
        self.gvec = self.model.gravity.copy()
        self.tol_m = float(tol_m)
        self.max_iter = int(max_iter)
        self.guess = self.model.home.copy()
        self.data = self.model.create_data()  # pose, twist, M, V, G, J and the FK's outcome
        self._work = np.zeros(COMPUTE_WORK)  # the kernel's scratch: FK, dynamics, geometry
        self._piv = np.zeros(6, dtype=np.int64)

    def compute(self, legs: np.ndarray, rates: np.ndarray) -> bool:
        """Fill ``data`` from measured legs (m) and rates (m/s); True when valid. Warm-starts from the last good pose."""
        d = self.data
        it, res, ok, rc = dynamics_from_legs_packed(self.vector, legs, rates, self.guess, self.gvec, self.tol_m,
                                                    self.max_iter, d.pose, d.twist, d.M, d.V, d.G, d.J, self._work,
                                                    self._piv)
        d.fk_iterations, d.fk_residual_m, d.fk_converged, d.rcond = int(it), float(res), bool(ok), float(rc)
        return bool(ok) and rc > 0.0

    def compute_into(self, legs: np.ndarray, rates: np.ndarray, out) -> bool:
        """``compute``, the terms written straight into ``out`` (a ``DynamicsSnapshot`` or ``DynamicsData``:
        ``pose``, ``twist``, ``M``, ``V``, ``G``, ``J`` and the FK's outcome) instead of ``data``.

        The same kernel and warm start as ``compute``: the snapshot gets the numbers ``set_terms``
        would have copied from ``data``, without the copy. ``data`` is left as it was; ``out``'s
        terms are meaningful only when this returns True.
        """
        it, res, ok, rc = dynamics_from_legs_packed(self.vector, legs, rates, self.guess, self.gvec, self.tol_m,
                                                    self.max_iter, out.pose, out.twist, out.M, out.V, out.G, out.J,
                                                    self._work, self._piv)
        out.fk_iterations, out.fk_residual_m, out.fk_converged = int(it), float(res), bool(ok)
        return bool(ok) and rc > 0.0

    def reset(self) -> None:
        self.guess[:] = self.model.home
