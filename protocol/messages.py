"""The typed messages exchanged over Zenoh: servo state, dynamics snapshot, telemetry, run control.

Each message is a ``@dataclass(slots=True)`` with a schema name (``SCHEMA``) and an integer
wire version (``VERSION``) as class constants. Arrays are float64 numpy arrays of the shapes
given in the field tables of ``docs/protocol.md``; ``protocol.codec`` is the only place that
turns them into bytes and back, and the only place that validates them.

Times are ``CLOCK_MONOTONIC`` nanoseconds (``time.monotonic_ns()``) of the host that stamped
them. Identifiers and counters are unsigned 64-bit integers.

The classes compare by identity (``eq=False``): numpy arrays make field-wise ``==``
ambiguous; compare fields explicitly where needed.
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from spm_model.data import DynamicsData, copy_terms

#: CiA-402 state codes fit one byte; the status word with fault bits fits 32 bits.
DRIVE_STATE_MAX = 255
DRIVE_STATUS_MAX = 2**32 - 1
#: ``Telemetry.dynamics_status`` values: no snapshot yet, a fresh one, a stale one (older
#: than the freshness limit but still used), or the controller fell back to a nominal model.
DYNAMICS_STATUSES = ("none", "fresh", "stale", "fallback")
#: ``RunControl.command`` values.
COMMANDS = ("start", "stop", "shutdown")

#: Upper bounds on string lengths (characters), enforced by the codec on both sides.
SERVER_ID_MAX_CHARS = 64
CONTROLLER_MAX_CHARS = 64
SUPERVISOR_MAX_CHARS = 128
REASON_MAX_CHARS = 200
REJECTED_KEY_MAX_CHARS = 32
REJECTED_MAX_ENTRIES = 32


def new_run_id() -> int:
    """A random, non-zero unsigned 64-bit run identifier.

    Returns
    -------
    int
        In ``[1, 2**64 - 1]``; drawn from the OS CSPRNG so two runs never share one by accident.
    """
    while True:
        r = secrets.randbits(64)
        if r:
            return r


def _z(*shape: int) -> np.ndarray:
    return np.zeros(shape, dtype=np.float64)


@dataclass(slots=True, eq=False)
class ServoState:
    """Servo -> dynamics server, every 1 ms tick: the measured leg state.

    Attributes
    ----------
    run_id : int
        uint64, random per run (``new_run_id``).
    seq : int
        uint64, increments by one per servo tick.
    sample_time_ns : int
        ``CLOCK_MONOTONIC`` ns at which the encoders were sampled (servo host).
    legs_m : (6,) float64
        Leg lengths (m).
    leg_rates_mps : (6,) float64
        Leg extension rates (m/s).
    drive_state : int
        CiA-402 state code, 0..255.
    drive_status : int
        uint32 status word / fault bits.
    """

    SCHEMA: ClassVar[str] = "spm.servo_state"
    VERSION: ClassVar[int] = 1

    run_id: int
    seq: int
    sample_time_ns: int
    legs_m: np.ndarray
    leg_rates_mps: np.ndarray
    drive_state: int
    drive_status: int

    @classmethod
    def empty(cls) -> "ServoState":
        """A zero-filled message (arrays preallocated), e.g. as a reusable buffer."""
        return cls(0, 0, 0, _z(6), _z(6), 0, 0)


@dataclass(slots=True, eq=False)
class DynamicsSnapshot:
    """Dynamics server -> servo, every 2-3 ms: the joint-space dynamics at one measured state.

    Attributes
    ----------
    run_id : int
        uint64, the run this snapshot belongs to.
    seq : int
        uint64, increments per published snapshot.
    state_seq : int
        uint64, ``seq`` of the ``ServoState`` it was computed from.
    state_sample_time_ns : int
        ``sample_time_ns`` of that ``ServoState`` (servo host clock, echoed back).
    compute_start_ns, compute_end_ns, publish_time_ns : int
        ``CLOCK_MONOTONIC`` ns on the server's host; non-decreasing in that order.
    pose : (6,) float64
        Forward-kinematics pose ``[x, y, z, alpha, beta, gamma]`` (m, rad).
    twist : (6,) float64
        ``[v, omega]`` (m/s, rad/s).
    fk_iterations : int
        Newton iterations used by the forward kinematics, >= 0.
    fk_residual_m : float
        Final leg-length residual (m), finite and >= 0.
    fk_converged : bool
        Whether the forward kinematics converged.
    M : (6, 6) float64
        Joint-space inertia (kg); symmetric positive definite.
    V : (6,) float64
        Velocity (Coriolis/centripetal) forces (N).
    G : (6,) float64
        Gravity forces (N).
    J : (6, 6) float64
        Leg Jacobian (leg rates = ``J @ twist``; 1 for the linear rows, m/rad for the angular).
    server_id : str
        Name of the publishing server, at most 64 characters.
    """

    SCHEMA: ClassVar[str] = "spm.dynamics_snapshot"
    VERSION: ClassVar[int] = 1

    run_id: int
    seq: int
    state_seq: int
    state_sample_time_ns: int
    compute_start_ns: int
    compute_end_ns: int
    publish_time_ns: int
    pose: np.ndarray
    twist: np.ndarray
    fk_iterations: int
    fk_residual_m: float
    fk_converged: bool
    M: np.ndarray
    V: np.ndarray
    G: np.ndarray
    J: np.ndarray
    server_id: str

    @classmethod
    def empty(cls) -> "DynamicsSnapshot":
        """A zero-filled snapshot with preallocated arrays: the target of ``decode_snapshot_into``.

        ``M`` is the identity so the empty snapshot itself is encodable.
        """
        return cls(0, 0, 0, 0, 0, 0, 0, _z(6), _z(6), 0, 0.0, False, np.eye(6), _z(6), _z(6), _z(6, 6), "")

    def set_terms(self, data: DynamicsData) -> "DynamicsSnapshot":
        """Copy the dynamics terms and the forward kinematics' outcome from ``data`` into this snapshot, in place.

        The one way a snapshot is filled from the server's computation (the dynamics server
        process and the simulated link both use it); identifiers and times are the caller's.
        """
        copy_terms(self, data)
        self.fk_iterations = int(data.fk_iterations)
        self.fk_residual_m = float(data.fk_residual_m)
        self.fk_converged = bool(data.fk_converged)
        return self

    def copy(self) -> "DynamicsSnapshot":
        """A new, independent copy (a delayed publish holds one; never inside the servo's loop)."""
        out = DynamicsSnapshot.empty()
        for f in ("run_id", "seq", "state_seq", "state_sample_time_ns", "compute_start_ns", "compute_end_ns",
                  "publish_time_ns", "server_id"):
            setattr(out, f, getattr(self, f))
        return out.set_terms(self)


@dataclass(slots=True, eq=False)
class Telemetry:
    """Servo -> monitors, about 100 Hz: the loop's health and the controller's state.

    Attributes
    ----------
    run_id, seq : int
        uint64.
    time_ns : int
        ``CLOCK_MONOTONIC`` ns when the record was made (servo host).
    t_s : float
        Run time (s).
    controller : str
        Controller name, at most 64 characters.
    drive_state : int
        CiA-402 state code, 0..255.
    dynamics_status : str
        One of ``"none"``, ``"fresh"``, ``"stale"``, ``"fallback"``.
    staleness_ms : float
        Age of the dynamics in use (ms), >= 0.
    period_us : (3,) float64
        Tick period p50, p99, max so far (us).
    wake_latency_us : (3,) float64
        Wake-up latency p50, p99, max so far (us).
    deadline_misses, ticks : int
        uint64 counters.
    pose_error : (6,) float64
        Pose tracking error (mm, mm, mm, deg, deg, deg).
    s : (6,) float64
        Sliding functions (m/s).
    s0 : float
        Boundary-layer width of the sliding functions (m/s).
    u : (6,) float64
        Commanded leg forces (N).
    rejected : dict[str, int]
        Rejected snapshots by reason (``SnapshotGate.counts``); at most 32 entries, keys at
        most 32 characters, values uint64.
    supervisor : str
        Supervisor state, ``"ok"`` or a quick-stop reason; at most 128 characters.
    """

    SCHEMA: ClassVar[str] = "spm.telemetry"
    VERSION: ClassVar[int] = 1

    run_id: int
    seq: int
    time_ns: int
    t_s: float
    controller: str
    drive_state: int
    dynamics_status: str
    staleness_ms: float
    period_us: np.ndarray
    wake_latency_us: np.ndarray
    deadline_misses: int
    ticks: int
    pose_error: np.ndarray
    s: np.ndarray
    s0: float
    u: np.ndarray
    rejected: dict[str, int] = field(default_factory=dict)
    supervisor: str = "ok"

    @classmethod
    def empty(cls) -> "Telemetry":
        """A zero-filled record with preallocated arrays."""
        return cls(0, 0, 0, 0.0, "", 0, "none", 0.0, _z(3), _z(3), 0, 0, _z(6), _z(6), 0.0, _z(6), {}, "ok")


@dataclass(slots=True, eq=False)
class RunControl:
    """Launcher -> processes: start, stop or shut down a run.

    Attributes
    ----------
    run_id : int
        uint64, the run the command is for.
    command : str
        One of ``"start"``, ``"stop"``, ``"shutdown"``.
    time_ns : int
        ``CLOCK_MONOTONIC`` ns when the launcher sent it.
    reason : str
        Free text, at most 200 characters.
    """

    SCHEMA: ClassVar[str] = "spm.run_control"
    VERSION: ClassVar[int] = 1

    run_id: int
    command: str
    time_ns: int
    reason: str = ""


MESSAGE_TYPES = (ServoState, DynamicsSnapshot, Telemetry, RunControl)
