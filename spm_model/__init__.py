"""The 6-6 Stewart platform model shared by the servo, the dynamics server and the plant.

The error vocabulary of the whole project (``errors``) and its argument checks (``argcheck``),
geometry and parameters (``params``), kinematics and dynamics kernels (``kinematics``,
``dynamics``, numba), their numpy references (``reference``), the dynamics terms' data object
(``data``), single-DOF workspace limits (``workspace``) and the Table 1 geometry fit (``fit``).
Imports none of the project's other packages.

The names below are loaded on first use (PEP 562), so that ``from spm_model import OptionError``
(every command line's error handling) does not compile or load the numba kernels.
"""

from __future__ import annotations

from .lazy import lazy_exports

_WHERE = {
    "ArgumentTypeError": "errors", "OptionError": "errors", "ParameterError": "errors", "SetupError": "errors",
    "SpmError": "errors", "ValidationError": "errors",
    "EULER_CONVENTION": "params", "POSE_NAMES": "params", "Actuator": "params", "HexapodGeometry": "params",
    "LegBody": "params", "PlatformParams": "params", "RigidBody": "params", "default_params": "params",
    "DynamicsData": "data", "copy_terms": "data",
    "FKResult": "model", "IKResult": "model", "PlatformModel": "model", "offset_pose_to_absolute": "model",
}

__getattr__, __dir__, __all__ = lazy_exports(__name__, _WHERE)
