"""The constant model plus its work area: a facade over the kernels for off-loop use, and the maker of its Data.

The 1 ms loop and the dynamics server call the kernels directly with their own buffers;
this class is for tools, tests, trajectory preparation, start-up and fallback dynamics and
the CLI. ``create_data`` makes the preallocated ``DynamicsData`` that the terms travel in
(pinocchio's Model/Data split); ``joint_dynamics`` fills one (a new one unless given).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import dynamics as dyn
from . import kinematics as kin
from .data import DynamicsData
from .params import PlatformParams, default_params

FK_TOL_M = 1e-10
FK_MAX_ITER = 30


@dataclass(frozen=True)
class IKResult:
    lengths_m: np.ndarray  # (6,)
    units: np.ndarray  # (6, 3) unit leg vectors, base frame
    arms_m: np.ndarray  # (6, 3) platform joint offsets from the centroid, base frame
    violations: int  # bit i: leg i outside the stroke

    @property
    def violating_legs(self) -> list[int]:
        """Leg numbers (1..6) outside the stroke."""
        return [i + 1 for i in range(6) if self.violations >> i & 1]


@dataclass(frozen=True)
class FKResult:
    pose: np.ndarray  # (6,) m, rad
    iterations: int
    residual_m: float
    converged: bool


class PlatformModel:
    """Model (constant parameters, packed once) plus a work area."""

    def __init__(self, params: PlatformParams | None = None):
        self.params = params if params is not None else default_params()
        self.vector = self.params.model_vector()
        self.home = self.params.geometry.home_pose()
        self.gravity = dyn.gravity_vector(self.vector)
        self._kw = kin.KinematicsWork()
        self._dw = dyn.DynamicsWork()

    # ------------------------------------------------------------------ kinematics
    def ik(self, pose) -> IKResult:
        w = self._kw
        bad = kin.leg_geometry(self.vector, np.asarray(pose, dtype=float), w.R, w.arms, w.units, w.lengths)
        return IKResult(w.lengths.copy(), w.units.copy(), w.arms.copy(), int(bad))

    def jacobian(self, pose) -> np.ndarray:
        r = self.ik(pose)
        J = np.empty((6, 6))
        kin.leg_jacobian(r.units, r.arms_m, J)
        return J

    def leg_rates(self, pose, twist) -> tuple[np.ndarray, np.ndarray]:
        """``(ldot, jdot_nu)`` (m/s, m/s^2)."""
        r = self.ik(pose)
        ld, jdn = np.empty(6), np.empty(6)
        kin.leg_velocity_terms(r.units, r.arms_m, r.lengths_m, np.asarray(twist, dtype=float), ld, jdn)
        return ld, jdn

    def fk(self, lengths, guess=None, tol_m: float = FK_TOL_M, max_iter: int = FK_MAX_ITER) -> FKResult:
        g = self.home if guess is None else np.asarray(guess, dtype=float)
        out = np.empty(6)
        it, res, ok = kin.forward_kinematics(self.vector, np.asarray(lengths, dtype=float), g, out, self._kw.fk,
                                             self._kw.piv, tol_m, max_iter)
        return FKResult(out, int(it), float(res), bool(ok))

    def legs_from_pose_derivatives(self, pose, pose_rate, pose_acc):
        """``(l, ldot, lddot, violations)`` for one trajectory point."""
        l, ld, ldd = np.empty(6), np.empty(6), np.empty(6)
        bad = kin.legs_from_pose_derivatives(self.vector, np.asarray(pose, float), np.asarray(pose_rate, float),
                                             np.asarray(pose_acc, float), l, ld, ldd, self._kw.traj)
        return l, ld, ldd, int(bad)

    # ------------------------------------------------------------------ dynamics
    def _g(self, gvec):
        return self.gravity if gvec is None else np.asarray(gvec, dtype=float)

    def create_data(self) -> DynamicsData:
        """A new :class:`spm_model.data.DynamicsData`: the preallocated buffers of the terms (the model's 'Data')."""
        return DynamicsData()

    def joint_dynamics(self, pose, twist=None, gvec=None, out: DynamicsData | None = None) -> DynamicsData:
        """``M``, ``V``, ``G``, ``J`` of eq. (1) at ``pose`` and ``twist`` (default at rest), into ``out``.

        ``out`` (default: a new ``DynamicsData``) gets the terms, the pose and twist they belong
        to, and ``rcond`` (0 at a singular pose, where the terms are not valid). Returns ``out``.
        """
        w = self._dw
        d = out if out is not None else DynamicsData()
        d.pose[:] = pose
        if twist is None:
            d.twist[:] = 0.0
        else:
            d.twist[:] = twist
        d.rcond = float(dyn.joint_space_dynamics(self.vector, d.pose, d.twist, self._g(gvec), d.M, d.V, d.G, d.J,
                                                 w.dyn, w.piv))
        d.fk_iterations, d.fk_residual_m, d.fk_converged = 0, 0.0, True
        return d

    def inverse_dynamics(self, pose, twist, twist_rate, wrench=None, gvec=None) -> np.ndarray:
        u = np.empty(6)
        wr = np.zeros(6) if wrench is None else np.asarray(wrench, dtype=float)
        dyn.inverse_dynamics(self.vector, np.asarray(pose, float), np.asarray(twist, float),
                             np.asarray(twist_rate, float), wr, self._g(gvec), u, self._dw.dyn, self._dw.piv)
        return u

    def forward_dynamics(self, pose, twist, u, wrench=None, gvec=None) -> np.ndarray:
        out = np.empty(6)
        wr = np.zeros(6) if wrench is None else np.asarray(wrench, dtype=float)
        dyn.forward_dynamics(self.vector, np.asarray(pose, float), np.asarray(twist, float), np.asarray(u, float),
                             wr, self._g(gvec), out, self._dw.dyn, self._dw.piv)
        return out

    def static_forces(self, pose) -> np.ndarray:
        """Actuator forces (N) that hold the platform still at ``pose`` against gravity."""
        z = np.zeros(6)
        return self.inverse_dynamics(pose, z, z)

    def energy(self, pose, twist, gvec=None) -> tuple[float, float]:
        t, u = dyn.mechanical_energy(self.vector, np.asarray(pose, float), np.asarray(twist, float), self._g(gvec),
                                     self._dw.dyn, self._dw.piv)
        return float(t), float(u)


def offset_pose_to_absolute(home: np.ndarray, offset_m_deg) -> np.ndarray:
    """User pose (offsets from home in m, angles in degrees) to the kernels' absolute pose (m, rad)."""
    o = np.asarray(offset_m_deg, dtype=float)
    p = home.astype(float).copy()
    p[:3] += o[:3]
    p[3:] += np.radians(o[3:])
    return p
