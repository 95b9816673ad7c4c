"""The platform's typed, frozen, validated parameter set: geometry, rigid bodies, actuators.

Frames and conventions (written once here, tested in ``tests/unit/test_frames.py``):

* **Base frame** ``{B}``: origin at the centre of the base joint circle, in the plane of the
  base U-joint centres; ``z`` up (against gravity); ``x`` along the bisector of the base
  joints of legs 1 and 6, so the hexapod is mirror-symmetric about the ``x``-``z`` plane.
* **Platform frame** ``{P}``: origin at the upper-platform *centroid*, the centre of the
  platform S-joint circle, in the plane of those joints; axes parallel to ``{B}`` at home.
* **Pose** ``X = [x, y, z, alpha, beta, gamma]``: the centroid in ``{B}`` in metres (``z`` is
  the absolute height, as in the paper's Table 1) and the orientation of ``{P}`` as
  ``R = Rz(gamma) @ Ry(beta) @ Rx(alpha)`` (roll ``alpha`` about the base ``x`` axis first,
  then pitch ``beta`` about base ``y``, then yaw ``gamma`` about base ``z``), in radians
  inside the code and degrees at the user interface.
* **Twist** ``nu = [v, omega]``: the centroid's linear velocity and the platform's angular
  velocity, both in ``{B}`` (m/s, rad/s).
* **Leg length** ``l_i``: distance between the centres of base joint ``i`` and platform joint
  ``i`` (m). The leg force ``u_i`` (N) is positive when the actuator pushes the joints apart.
* **Legs** are numbered 1..6 counter-clockwise seen from above, leg 1 at a small positive
  angle from ``+x``; arrays index them 0..5.

Every default value carries the reason it was chosen beside it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from .errors import ParameterError

EULER_CONVENTION = (
    "R = Rz(gamma) @ Ry(beta) @ Rx(alpha): extrinsic rotations about the base frame's "
    "x (alpha, roll), then y (beta, pitch), then z (gamma, yaw)"
)
POSE_NAMES = ("x", "y", "z", "alpha", "beta", "gamma")
STANDARD_GRAVITY_MPS2 = 9.80665




def _finite(name: str, value, *, positive: bool = False, nonneg: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ParameterError(name, value, "must be a real number") from None
    if not math.isfinite(v):
        raise ParameterError(name, value, "must be finite")
    if positive and not v > 0.0:
        raise ParameterError(name, value, "must be > 0")
    if nonneg and not v >= 0.0:
        raise ParameterError(name, value, "must be >= 0")
    return v


def _inertia(name: str, value) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.shape != (3, 3):
        raise ParameterError(name, value, "must be a 3x3 matrix (kg m^2)")
    if not np.all(np.isfinite(a)):
        raise ParameterError(name, value, "must be finite")
    if not np.allclose(a, a.T, rtol=0.0, atol=1e-12 * max(1.0, np.abs(a).max())):
        raise ParameterError(name, value, "must be symmetric")
    w = np.linalg.eigvalsh(a)
    if w.min() <= 0.0:
        raise ParameterError(name, value, f"must be positive definite (smallest eigenvalue {w.min():.3g})")
    # A physical inertia also satisfies the triangle inequality of its principal moments.
    if w[0] + w[1] < w[2] * (1.0 - 1e-9):
        raise ParameterError(name, value, "principal moments must satisfy I1 + I2 >= I3 (physical inertia)")
    return a


@dataclass(frozen=True)
class HexapodGeometry:
    """Joint layout of a semi-regular 6-6 hexapod, mirror-symmetric about the x-z plane.

    Base joints sit in pairs centred at 0, 120 and 240 deg, platform joints in pairs centred at
    60, 180 and 300 deg; ``*_pair_separation_deg`` is the angle between the two joints of a pair.
    The defaults are the result of ``python -m spm_model.fit`` (see ``docs/geometry_fit.md``),
    which fits the single-DOF limits to the paper's Table 1.
    """

    base_radius_m: float = 0.5186102  # fit to Table 1 (base joint circle, 1.04 m across)
    platform_radius_m: float = 0.2967316  # fit to Table 1 (platform joint circle)
    base_pair_separation_deg: float = 18.272238  # fit to Table 1
    platform_pair_separation_deg: float = 20.431035  # fit to Table 1
    home_height_m: float = 0.7648191  # fit to Table 1: centroid height at home (table: 0.72..0.82)
    stroke_min_m: float = 0.7998639  # fit to Table 1: joint-to-joint length, fully retracted
    stroke_max_m: float = 0.8934873  # fit to Table 1: fully extended (a 94 mm usable stroke)
    end_stop_travel_m: float = 0.003  # rubber bumper travel beyond the stroke before the hard stop

    def __post_init__(self):
        for f in ("base_radius_m", "platform_radius_m", "home_height_m", "stroke_min_m", "stroke_max_m",
                  "end_stop_travel_m"):
            _finite(f"geometry.{f}", getattr(self, f), positive=True)
        for f in ("base_pair_separation_deg", "platform_pair_separation_deg"):
            v = _finite(f"geometry.{f}", getattr(self, f))
            if not 0.0 < v < 120.0:
                raise ParameterError(f"geometry.{f}", v, "must be in (0, 120) degrees")
        if not self.stroke_min_m < self.stroke_max_m:
            raise ParameterError("geometry.stroke_min_m", self.stroke_min_m,
                                 f"must be < stroke_max_m = {self.stroke_max_m}")
        lengths = np.linalg.norm(
            self.platform_joints_m() + np.array([0.0, 0.0, self.home_height_m]) - self.base_joints_m(), axis=1)
        if lengths.min() < self.stroke_min_m or lengths.max() > self.stroke_max_m:
            raise ParameterError("geometry.home_height_m", self.home_height_m,
                                 f"home leg lengths {lengths.min():.4f}..{lengths.max():.4f} m must lie inside "
                                 f"the stroke [{self.stroke_min_m}, {self.stroke_max_m}] m")

    def base_joints_m(self) -> np.ndarray:
        """Base U-joint centres in the base frame, shape (6, 3), m; leg order 1..6."""
        h = 0.5 * self.base_pair_separation_deg
        # leg 2k uses the + joint of base pair k, leg 2k+1 the - joint of base pair k+1
        b = np.empty((6, 3))
        for k in range(3):
            a0 = math.radians(120.0 * k + h)
            a1 = math.radians(120.0 * (k + 1) - h)
            b[2 * k] = (self.base_radius_m * math.cos(a0), self.base_radius_m * math.sin(a0), 0.0)
            b[2 * k + 1] = (self.base_radius_m * math.cos(a1), self.base_radius_m * math.sin(a1), 0.0)
        return b

    def platform_joints_m(self) -> np.ndarray:
        """Platform S-joint centres in the platform frame, shape (6, 3), m; leg order 1..6."""
        h = 0.5 * self.platform_pair_separation_deg
        p = np.empty((6, 3))
        for k in range(3):
            c = 120.0 * k + 60.0
            a0 = math.radians(c - h)
            a1 = math.radians(c + h)
            p[2 * k] = (self.platform_radius_m * math.cos(a0), self.platform_radius_m * math.sin(a0), 0.0)
            p[2 * k + 1] = (self.platform_radius_m * math.cos(a1), self.platform_radius_m * math.sin(a1), 0.0)
        return p

    def home_pose(self) -> np.ndarray:
        """Home pose ``[x, y, z, alpha, beta, gamma]`` (m, rad), shape (6,)."""
        return np.array([0.0, 0.0, self.home_height_m, 0.0, 0.0, 0.0])


@dataclass(frozen=True)
class RigidBody:
    """A rigid body: mass, centre of mass and inertia about the centre of mass, in its own frame."""

    mass_kg: float
    com_m: tuple = (0.0, 0.0, 0.0)
    inertia_kgm2: tuple = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    name: str = "body"

    def __post_init__(self):
        _finite(f"{self.name}.mass_kg", self.mass_kg, positive=True)
        c = np.asarray(self.com_m, dtype=float)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise ParameterError(f"{self.name}.com_m", self.com_m, "must be 3 finite numbers (m)")
        _inertia(f"{self.name}.inertia_kgm2", self.inertia_kgm2)

    @property
    def com(self) -> np.ndarray:
        return np.asarray(self.com_m, dtype=float)

    @property
    def inertia(self) -> np.ndarray:
        return np.asarray(self.inertia_kgm2, dtype=float)


@dataclass(frozen=True)
class LegBody:
    """One of a leg's two bodies, axisymmetric about the leg axis.

    The cylinder hangs on the base U-joint, the piston on the platform S-joint. Its centre of
    mass lies on the leg axis ``com_from_joint_m`` from its own joint (towards the other joint).
    Only the transverse moment of inertia about the centre of mass enters the model: the spin
    about the leg's own axis is neglected (axial moment taken as zero), as in Tsai's derivation.
    """

    mass_kg: float
    com_from_joint_m: float
    transverse_inertia_kgm2: float
    name: str = "leg body"

    def __post_init__(self):
        _finite(f"{self.name}.mass_kg", self.mass_kg, positive=True)
        _finite(f"{self.name}.com_from_joint_m", self.com_from_joint_m, nonneg=True)
        _finite(f"{self.name}.transverse_inertia_kgm2", self.transverse_inertia_kgm2, positive=True)


@dataclass(frozen=True)
class Actuator:
    """An electro-mechanical linear actuator: AC servo motor on a ball screw (paper, section 2)."""

    screw_lead_m: float = 0.025  # paper: ball screw lead 25 mm
    rotor_inertia_kgm2: float = 0.14e-4  # a 200 W low-inertia AC servo rotor (catalogue value, e.g. 0.14e-4)
    screw_inertia_kgm2: float = 0.25e-4  # steel screw 16 mm x 0.5 m, m r^2 / 2 = 0.25e-4, with its coupling
    viscous_friction_nspm: float = 60.0  # motor, screw seals and lubricant: 12 N at 0.2 m/s
    coulomb_friction_n: float = 10.0  # preloaded nut drag ~0.04 N m; not in the controller's model (paper)
    coulomb_smoothing_mps: float = 0.002  # tanh width of the Coulomb law (numerical, 1 count/ms is 2 mm/s)
    rated_force_n: float = 240.0  # paper
    peak_force_n: float = 720.0  # paper
    encoder_pulses_per_rev: int = 3000  # paper
    quadrature: int = 4  # x4 decoding of the A/B channels
    end_stop_stiffness_npm: float = 2.0e6  # bumper: 6 kN at full 3 mm travel stops a leg at 0.5 m/s
    end_stop_damping_nspm: float = 3.0e3  # bumper damping (about 0.3 of critical for 15 kg)

    def __post_init__(self):
        for f in ("screw_lead_m", "rotor_inertia_kgm2", "screw_inertia_kgm2", "rated_force_n", "peak_force_n",
                  "coulomb_smoothing_mps", "end_stop_stiffness_npm"):
            _finite(f"actuator.{f}", getattr(self, f), positive=True)
        for f in ("viscous_friction_nspm", "coulomb_friction_n", "end_stop_damping_nspm"):
            _finite(f"actuator.{f}", getattr(self, f), nonneg=True)
        if self.peak_force_n < self.rated_force_n:
            raise ParameterError("actuator.peak_force_n", self.peak_force_n,
                                 f"must be >= rated_force_n = {self.rated_force_n}")
        for f in ("encoder_pulses_per_rev", "quadrature"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
                raise ParameterError(f"actuator.{f}", v, "must be a positive integer")

    @property
    def reflected_mass_kg(self) -> float:
        """Rotor and screw inertia seen at the nut: ``J (2 pi / lead)^2``, kg."""
        return (self.rotor_inertia_kgm2 + self.screw_inertia_kgm2) * (2.0 * math.pi / self.screw_lead_m) ** 2

    @property
    def counts_per_rev(self) -> int:
        return int(self.encoder_pulses_per_rev * self.quadrature)

    @property
    def metres_per_count(self) -> float:
        """Leg travel per decoded encoder count, m (25 mm / 12000 = 2.08 um)."""
        return self.screw_lead_m / self.counts_per_rev


def _default_plate() -> RigidBody:
    # Aluminium plate 0.66 m across and 12 mm thick, pocketed, with its joint brackets: 10 kg (a
    # full 12 mm disc would be 11 kg). Its mid-plane sits 15 mm above the S-joint centres. Disc
    # inertia: m r^2 / 4 transverse, m r^2 / 2 polar. A heavier plate (17 kg was tried) makes the
    # paper's experiment exceed the 720 N peak force near t = 9.7 s, which the paper did not report.
    m, r = 10.0, 0.33
    return RigidBody(mass_kg=m, com_m=(0.0, 0.0, 0.015),
                     inertia_kgm2=((m * r * r / 4, 0.0, 0.0), (0.0, m * r * r / 4, 0.0), (0.0, 0.0, m * r * r / 2)),
                     name="plate")


def _default_payload(mass_kg: float = 64.0) -> RigidBody:
    # The paper's 64 kg payload as a steel block 0.40 x 0.40 x 0.051 m resting on the plate
    # (top of plate at 25 mm): its centre 50 mm above the joint plane. Box inertia m (b^2 + c^2) / 12.
    a, b, c = 0.40, 0.40, 0.051
    m = mass_kg
    return RigidBody(mass_kg=m, com_m=(0.0, 0.0, 0.025 + c / 2),
                     inertia_kgm2=((m * (b * b + c * c) / 12, 0.0, 0.0), (0.0, m * (a * a + c * c) / 12, 0.0),
                                   (0.0, 0.0, m * (a * a + b * b) / 12)),
                     name="payload")


@dataclass(frozen=True)
class PlatformParams:
    """The whole parameter set of the platform; frozen, validated on construction."""

    geometry: HexapodGeometry = field(default_factory=HexapodGeometry)
    plate: RigidBody = field(default_factory=_default_plate)
    payload: RigidBody = field(default_factory=_default_payload)
    # Cylinder: 200 W motor 0.9 kg, aluminium housing 1.3 kg, screw and nut 0.8 kg; a 0.55 m long
    # body whose centre of mass is 0.22 m from the base U-joint; transverse inertia ~ m L^2 / 12.
    cylinder: LegBody = field(default_factory=lambda: LegBody(3.0, 0.22, 0.075, name="cylinder"))
    # Piston: 30 mm aluminium tube and rod end, 0.9 kg, 0.5 m long, centre 0.25 m from the S-joint.
    piston: LegBody = field(default_factory=lambda: LegBody(0.9, 0.25, 0.019, name="piston"))
    actuator: Actuator = field(default_factory=Actuator)
    gravity_mps2: float = STANDARD_GRAVITY_MPS2

    def __post_init__(self):
        for name, typ in (("geometry", HexapodGeometry), ("plate", RigidBody), ("payload", RigidBody),
                          ("cylinder", LegBody), ("piston", LegBody), ("actuator", Actuator)):
            if not isinstance(getattr(self, name), typ):
                raise ParameterError(name, getattr(self, name), f"must be a {typ.__name__}")
        _finite("gravity_mps2", self.gravity_mps2, nonneg=True)
        lmin = self.geometry.stroke_min_m
        for leg in (self.cylinder, self.piston):
            if leg.com_from_joint_m > lmin:
                raise ParameterError(f"{leg.name}.com_from_joint_m", leg.com_from_joint_m,
                                     f"must lie on the leg, <= stroke_min_m = {lmin}")

    # ----------------------------------------------------------------- derived bodies
    def upper_body(self) -> RigidBody:
        """Plate and payload combined into one rigid body in the platform frame."""
        bodies = (self.plate, self.payload)
        m = sum(b.mass_kg for b in bodies)
        c = sum(b.mass_kg * b.com for b in bodies) / m
        inertia = np.zeros((3, 3))
        for b in bodies:
            d = b.com - c
            inertia += b.inertia + b.mass_kg * (d @ d * np.eye(3) - np.outer(d, d))
        return RigidBody(mass_kg=m, com_m=tuple(c), inertia_kgm2=tuple(map(tuple, inertia)), name="upper body")

    def with_payload_scale(self, fraction: float) -> "PlatformParams":
        """The same platform with the payload's mass and inertia scaled by ``1 + fraction``."""
        f = _finite("payload_error", fraction)
        if not f > -1.0:
            raise ParameterError("payload_error", fraction, "must be > -1 (payload mass stays positive)")
        p = self.payload
        return dataclasses.replace(self, payload=dataclasses.replace(
            p, mass_kg=p.mass_kg * (1.0 + f), inertia_kgm2=tuple(map(tuple, p.inertia * (1.0 + f)))))

    def replace(self, **changes) -> "PlatformParams":
        return dataclasses.replace(self, **changes)

    def model_vector(self) -> np.ndarray:
        """Pack into the flat float64 vector the numba kernels read (layout in ``spm_model.layout``)."""
        from . import layout as L

        v = np.zeros(L.SIZE)
        g = self.geometry
        v[L.BASE:L.BASE + 18] = g.base_joints_m().ravel()
        v[L.PLAT:L.PLAT + 18] = g.platform_joints_m().ravel()
        ub = self.upper_body()
        v[L.M_P] = ub.mass_kg
        v[L.C_P:L.C_P + 3] = ub.com
        v[L.I_P:L.I_P + 9] = ub.inertia.ravel()
        v[L.M_1], v[L.E_1], v[L.I_1] = self.cylinder.mass_kg, self.cylinder.com_from_joint_m, \
            self.cylinder.transverse_inertia_kgm2
        v[L.M_2], v[L.E_2], v[L.I_2] = self.piston.mass_kg, self.piston.com_from_joint_m, \
            self.piston.transverse_inertia_kgm2
        a = self.actuator
        v[L.M_A] = a.reflected_mass_kg
        v[L.B_V] = a.viscous_friction_nspm
        v[L.F_C] = a.coulomb_friction_n
        v[L.V_C] = a.coulomb_smoothing_mps
        v[L.K_ES] = a.end_stop_stiffness_npm
        v[L.C_ES] = a.end_stop_damping_nspm
        v[L.GRAV] = self.gravity_mps2
        v[L.L_MIN] = g.stroke_min_m
        v[L.L_MAX] = g.stroke_max_m
        v[L.HOME:L.HOME + 6] = g.home_pose()
        return v

    def to_dict(self) -> dict:
        """The whole parameter set in SI units, as ``spm geometry --json`` prints it."""
        g = self.geometry
        a = self.actuator

        def body(b: RigidBody) -> dict:
            return {"mass_kg": b.mass_kg, "com_m": list(map(float, b.com)), "inertia_kgm2": b.inertia.tolist()}

        def leg(b: LegBody, joint: str) -> dict:
            it = b.transverse_inertia_kgm2
            return {"mass_kg": b.mass_kg, "com_m": [0.0, 0.0, b.com_from_joint_m],
                    "inertia_kgm2": [[it, 0.0, 0.0], [0.0, it, 0.0], [0.0, 0.0, 0.0]],
                    "frame": f"leg frame: origin at the {joint} joint centre, z along the leg towards the other joint;"
                             " axial inertia neglected"}

        return {
            "frames": {
                "base": "origin at the base joint circle centre, z up, x along the bisector of legs 1 and 6",
                "platform": "origin at the upper-platform centroid (S-joint circle centre), axes parallel to base at home",
            },
            "euler_convention": EULER_CONVENTION,
            "base_joints_m": g.base_joints_m().tolist(),
            "platform_joints_m": g.platform_joints_m().tolist(),
            "home_pose": {"x_m": 0.0, "y_m": 0.0, "z_m": g.home_height_m, "alpha_deg": 0.0, "beta_deg": 0.0,
                          "gamma_deg": 0.0},
            "stroke_m": [g.stroke_min_m, g.stroke_max_m],
            "hard_stop_m": [g.stroke_min_m - g.end_stop_travel_m, g.stroke_max_m + g.end_stop_travel_m],
            "geometry": dataclasses.asdict(g),
            "bodies": {
                "plate": body(self.plate),
                "payload": body(self.payload),
                "upper_body": body(self.upper_body()),
                "cylinder": leg(self.cylinder, "base U-"),
                "piston": leg(self.piston, "platform S-"),
            },
            "actuator": {
                **dataclasses.asdict(a),
                "reflected_mass_kg": a.reflected_mass_kg,
                "metres_per_count": a.metres_per_count,
                "counts_per_rev": a.counts_per_rev,
            },
            "gravity_mps2": self.gravity_mps2,
        }


def default_params() -> PlatformParams:
    """The laboratory platform of the paper: Table 1's workspace, 64 kg payload, 200 W actuators."""
    return PlatformParams()
