"""Build the simulated drive from a drive request: the plant truth, its disturbance, the drive.

``make_drive(request)`` is the default drive factory (``--drive simulated``, i.e.
``hil.factory:make_drive``): a ``servo_loop.drive.DriveRequest`` in, a ``SimulatedDrive`` over a
plant whose truth is the request's nominal parameters changed as its options say.
"""

from __future__ import annotations

import numpy as np

from servo_loop.drive import DriveRequest
from spm_model import PlatformParams

from .disturbance import Disturbance, disturbance_from_option
from .plant import Plant, PlantConfig
from .sim_drive import SimulatedDrive


def make_drive(request: DriveRequest, disturbance: Disturbance | None = None,
               plant_config: PlantConfig | None = None) -> SimulatedDrive:
    """The simulated drive for ``request``.

    ``disturbance`` and ``plant_config`` override what the request's ``disturbance``,
    ``payload_error`` and ``amplifier_tau_s`` would build (``spm simulate`` builds them once for
    its summary and passes them here).
    """
    cfg = plant_config if plant_config is not None else PlantConfig(
        payload_error=request.payload_error, amplifier_tau_s=request.amplifier_tau_s)
    dist = disturbance if disturbance is not None else disturbance_from_option(request.disturbance)
    return SimulatedDrive(Plant(request.params, cfg, dist))


def applied_force_xy(disturbance: Disturbance | str, nominal: PlatformParams, payload_error: float, t) -> np.ndarray:
    """The disturbance's horizontal force on a run's true upper body at times ``t`` (s): (len(t), 2), N.

    The centroid force of (22.a) plus ``-m a_b`` of a base motion on the upper body whose
    payload is ``(1 + payload_error)`` times the nominal one: the reference the enhanced SMC's
    disturbance estimate is judged against (Fig. 7). The one place this force is computed
    (``spm simulate``, ``spm launch`` and the reports call it).
    """
    dist = disturbance if isinstance(disturbance, Disturbance) else disturbance_from_option(disturbance)
    truth = PlantConfig(payload_error=payload_error).true_params(nominal)
    return dist.applied_force_xy(t, truth.upper_body().mass_kg)
