"""The dynamics terms at one state, in named preallocated buffers: the 'Data' beside the constant model.

One shape for the terms everywhere they travel (pinocchio's Model/Data split): the dynamics
server computes into a :class:`DynamicsData`, ``protocol.messages.DynamicsSnapshot.set_terms``
copies it onto the wire message, the servo's ``ActiveDynamics`` keeps the terms in use in
one, its start-up and fallback dynamics and its staleness compensation fill one. The model
creates it (``PlatformModel.create_data``); nothing reallocates its arrays afterwards, and
:func:`copy_terms` copies between any two objects that carry the same named terms (a
``DynamicsData`` or a ``DynamicsSnapshot``) in place.

Units and frames (``spm_model.params``): ``pose`` ``[x, y, z, alpha, beta, gamma]`` (m, rad,
base frame, absolute), ``twist`` ``[v, omega]`` (m/s, rad/s, base frame), ``M`` (6, 6) joint-space
inertia (kg), ``V`` (6,) velocity forces (N), ``G`` (6,) gravity forces (N), ``J`` (6, 6) leg
Jacobian (``ldot = J @ twist``).
"""

from __future__ import annotations

import numpy as np

__all__ = ["TERMS", "DynamicsData", "copy_terms"]

#: The named dynamics terms and their shapes, in wire order.
TERMS = (("pose", (6,)), ("twist", (6,)), ("M", (6, 6)), ("V", (6,)), ("G", (6,)), ("J", (6, 6)))


class DynamicsData:
    """Preallocated buffers of the dynamics terms at one state, plus how the forward kinematics went.

    Attributes
    ----------
    pose, twist : (6,) float64
        The state the terms belong to (m, rad; m/s, rad/s).
    M : (6, 6) float64
        Joint-space inertia (kg), symmetric positive definite when valid.
    V, G : (6,) float64
        Velocity (Coriolis, centrifugal, viscous) and gravity forces (N).
    J : (6, 6) float64
        Leg Jacobian.
    fk_iterations : int
        Newton iterations of the forward kinematics that found ``pose`` (0 when the pose was given).
    fk_residual_m : float
        Its final leg-length residual (m).
    fk_converged : bool
        Whether it converged (True when the pose was given).
    rcond : float
        Reciprocal condition estimate of ``J``'s factorisation; 0 when the terms are not valid
        (a singular pose).
    """

    __slots__ = ("pose", "twist", "M", "V", "G", "J", "fk_iterations", "fk_residual_m", "fk_converged", "rcond")

    def __init__(self):
        self.pose = np.zeros(6)
        self.twist = np.zeros(6)
        self.M = np.eye(6)
        self.V = np.zeros(6)
        self.G = np.zeros(6)
        self.J = np.eye(6)
        self.fk_iterations = 0
        self.fk_residual_m = 0.0
        self.fk_converged = True
        self.rcond = 0.0

    @property
    def valid(self) -> bool:
        """The forward kinematics converged and the Jacobian is regular."""
        return bool(self.fk_converged) and self.rcond > 0.0

    def copy(self) -> "DynamicsData":
        """A new, independent copy (for tools and tests; never inside the 1 ms loop)."""
        out = DynamicsData()
        copy_terms(out, self)
        out.fk_iterations, out.fk_residual_m = self.fk_iterations, self.fk_residual_m
        out.fk_converged, out.rcond = self.fk_converged, self.rcond
        return out


def copy_terms(dst, src) -> None:
    """Copy ``pose``, ``twist``, ``M``, ``V``, ``G``, ``J`` from ``src`` into ``dst``'s own arrays (no allocation)."""
    dst.pose[:] = src.pose
    dst.twist[:] = src.twist
    dst.M[:] = src.M
    dst.V[:] = src.V
    dst.G[:] = src.G
    dst.J[:] = src.J
