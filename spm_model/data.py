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
from numba import njit, types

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


_V, _M = types.float64[::1], types.float64[:, ::1]
_RV = types.Array(types.float64, 1, "C", readonly=True)
_RM = types.Array(types.float64, 2, "C", readonly=True)


@njit([types.boolean(_V, _V, _M, _V, _V, _M, src_v, src_v, src_m, src_v, src_v, src_m)
       for src_v, src_m in ((_V, _M), (_RV, _RM))], cache=True, nogil=True)
def _copy_terms_kernel(pose, twist, M, V, G, J, pose_s, twist_s, M_s, V_s, G_s, J_s):
    """Copy the six terms in one call; False (nothing copied) unless every shape matches its source's."""
    if pose.shape != pose_s.shape or twist.shape != twist_s.shape or M.shape != M_s.shape \
            or V.shape != V_s.shape or G.shape != G_s.shape or J.shape != J_s.shape:
        return False
    pose[:] = pose_s
    twist[:] = twist_s
    M[:, :] = M_s
    V[:] = V_s
    G[:] = G_s
    J[:, :] = J_s
    return True


def copy_terms(dst, src) -> None:
    """Copy ``pose``, ``twist``, ``M``, ``V``, ``G``, ``J`` from ``src`` into ``dst``'s own arrays (no allocation).

    One compiled call when all twelve are C-contiguous float64 arrays with matching shapes (the
    servo's and the server's own buffers, every tick); numpy's assignment (with its broadcasting
    and conversions) otherwise. Both copy the same values.
    """
    try:
        if _copy_terms_kernel(dst.pose, dst.twist, dst.M, dst.V, dst.G, dst.J,
                              src.pose, src.twist, src.M, src.V, src.G, src.J):
            return
    except TypeError:  # another dtype, layout or a read-only target: numpy's assignment below
        pass
    dst.pose[:] = src.pose
    dst.twist[:] = src.twist
    dst.M[:] = src.M
    dst.V[:] = src.V
    dst.G[:] = src.G
    dst.J[:] = src.J
