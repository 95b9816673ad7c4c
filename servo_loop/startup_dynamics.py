"""The servo's own copy of the model: start-up and fallback dynamics, never inside the 1 ms loop.

Before the first snapshot arrives, the servo computes the dynamics once at its measured
start pose (FK from home, at rest). When the dynamics server is lost (snapshot too old, or
its liveliness token gone), it falls back to the dynamics at the last good pose, at rest:
``M`` and ``G`` there, ``V`` zero, computed once at the switch. Both fill a preallocated
``spm_model.DynamicsData``.
"""

from __future__ import annotations

import numpy as np

from spm_model import DynamicsData, PlatformModel


class StartupDynamics:
    """``at_start(out, legs)`` and ``at_pose(out, pose)`` fill ``out`` with the model's terms at rest."""

    def __init__(self, model: PlatformModel, frozen_at_home: bool = False):
        self.model = model
        self.frozen_at_home = frozen_at_home  # --staleness frozen: the terms at home, never updated

    def at_pose(self, out: DynamicsData, pose: np.ndarray) -> DynamicsData:
        """The terms at ``pose`` (m, rad), at rest: the fallback at the last good pose."""
        return self.model.joint_dynamics(pose, None, out=out)

    def at_start(self, out: DynamicsData, legs_m: np.ndarray) -> DynamicsData:
        """The terms at the pose the measured ``legs_m`` give (FK from home), at rest; home if FK fails."""
        m = self.model
        if self.frozen_at_home:
            return self.at_pose(out, m.home)
        f = m.fk(legs_m, m.home)
        return self.at_pose(out, f.pose if f.converged else m.home)
