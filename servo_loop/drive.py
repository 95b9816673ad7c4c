"""The drive contract: the seam where the simulated plant today and a real drive later plug in.

Six actuator axes behind one interface:

* ``read(now_ns, sample)`` fills an :class:`EncoderSample` in place (counts, metres, the
  sample time) and returns :class:`Status` bits (a plain ``int`` in the per-tick calls, so that
  the loop does no enum arithmetic);
* ``write(force_n, now_ns)`` commands forces in newtons and returns a status;
* ``command(cmd, now_ns)`` drives the power state machine, modelled on CiA 402
  (IEC 61800-7-201): switch-on disabled, ready to switch on, switched on, operation enabled,
  quick stop active, fault reaction active, fault;
* ``enable``, ``disable``, ``quick_stop``, ``fault_reset`` are the usual command sequences;
* ``truth()`` optionally offers the plant's true state (:class:`PlantTruth`; simulated plants);
* a drive is built by a factory ``make(request: DriveRequest) -> Drive``, named on the command
  line as ``--drive module:callable`` (``servo_loop.run_setup.DRIVES`` lists the built-in names).

Nothing here raises inside the loop: every per-tick call returns status bits, and faults
latch in the ``FAULT`` state until a ``FAULT_RESET``. ``docs/writing_a_drive.md`` explains
how to put a real EtherCAT/CANopen CiA 402 drive or an analog amplifier behind it;
``tests/unit/test_drive_conformance.py`` is the suite every drive must pass.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from enum import IntEnum, IntFlag
from typing import Mapping

import numpy as np

from spm_model import PlatformParams

N_AXES = 6
ENABLE_TIMEOUT_S = 1.0  # how long a caller waits for OPERATION_ENABLED after ``enable``
PREPARE_MARGIN_NS = 300_000  # ``prepare`` is called only this long or longer before the deadline it names


class DriveState(IntEnum):
    """CiA 402 power states (object 0x6041 statusword decoded)."""

    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7


class DriveCommand(IntEnum):
    """CiA 402 controlword commands (object 0x6040)."""

    SHUTDOWN = 0  # -> READY_TO_SWITCH_ON
    SWITCH_ON = 1  # -> SWITCHED_ON
    ENABLE_OPERATION = 2  # -> OPERATION_ENABLED
    DISABLE_OPERATION = 3  # -> SWITCHED_ON
    DISABLE_VOLTAGE = 4  # -> SWITCH_ON_DISABLED
    QUICK_STOP = 5  # -> QUICK_STOP_ACTIVE (from OPERATION_ENABLED) or SWITCH_ON_DISABLED
    FAULT_RESET = 6  # FAULT -> SWITCH_ON_DISABLED


class Status(IntFlag):
    """Bits returned by ``read``, ``write`` and ``command``; ``OK`` is zero."""

    OK = 0
    NOT_ENABLED = 1  # write while not OPERATION_ENABLED: no force applied
    FAULT = 2  # the drive is in FAULT or FAULT_REACTION_ACTIVE
    LIMITED = 4  # a force command was clipped to the peak force
    NON_FINITE = 8  # a command held NaN or inf: refused, the previous command is kept
    REFUSED = 16  # a state-machine command not allowed from the current state
    QUICK_STOP = 32  # quick stop in progress
    STALE_SAMPLE = 64  # read returned no new sample (sample time did not advance)
    COMM_ERROR = 128  # the link to the drive failed this cycle
    BAD_COMMAND = 256  # a force command of the wrong shape or type: refused, the previous command is kept


class FaultCode(IntEnum):
    """Why a drive latched ``FAULT`` (0 when none)."""

    NONE = 0
    OVER_TRAVEL = 1  # a leg reached its hard stop
    FOLLOWING_ERROR = 2
    ENCODER = 3
    OVER_CURRENT = 4
    COMMUNICATION = 5
    INJECTED = 6  # a test provoked it
    INTERNAL = 7


# allowed transitions: (state, command) -> new state
_TRANSITIONS = {
    (DriveState.SWITCH_ON_DISABLED, DriveCommand.SHUTDOWN): DriveState.READY_TO_SWITCH_ON,
    (DriveState.SWITCH_ON_DISABLED, DriveCommand.DISABLE_VOLTAGE): DriveState.SWITCH_ON_DISABLED,
    (DriveState.SWITCH_ON_DISABLED, DriveCommand.QUICK_STOP): DriveState.SWITCH_ON_DISABLED,
    (DriveState.READY_TO_SWITCH_ON, DriveCommand.SWITCH_ON): DriveState.SWITCHED_ON,
    (DriveState.READY_TO_SWITCH_ON, DriveCommand.SHUTDOWN): DriveState.READY_TO_SWITCH_ON,
    (DriveState.READY_TO_SWITCH_ON, DriveCommand.DISABLE_VOLTAGE): DriveState.SWITCH_ON_DISABLED,
    (DriveState.READY_TO_SWITCH_ON, DriveCommand.QUICK_STOP): DriveState.SWITCH_ON_DISABLED,
    (DriveState.SWITCHED_ON, DriveCommand.ENABLE_OPERATION): DriveState.OPERATION_ENABLED,
    (DriveState.SWITCHED_ON, DriveCommand.SWITCH_ON): DriveState.SWITCHED_ON,
    (DriveState.SWITCHED_ON, DriveCommand.SHUTDOWN): DriveState.READY_TO_SWITCH_ON,
    (DriveState.SWITCHED_ON, DriveCommand.DISABLE_VOLTAGE): DriveState.SWITCH_ON_DISABLED,
    (DriveState.SWITCHED_ON, DriveCommand.QUICK_STOP): DriveState.SWITCH_ON_DISABLED,
    (DriveState.OPERATION_ENABLED, DriveCommand.ENABLE_OPERATION): DriveState.OPERATION_ENABLED,
    (DriveState.OPERATION_ENABLED, DriveCommand.DISABLE_OPERATION): DriveState.SWITCHED_ON,
    (DriveState.OPERATION_ENABLED, DriveCommand.SHUTDOWN): DriveState.READY_TO_SWITCH_ON,
    (DriveState.OPERATION_ENABLED, DriveCommand.DISABLE_VOLTAGE): DriveState.SWITCH_ON_DISABLED,
    (DriveState.OPERATION_ENABLED, DriveCommand.QUICK_STOP): DriveState.QUICK_STOP_ACTIVE,
    (DriveState.QUICK_STOP_ACTIVE, DriveCommand.DISABLE_VOLTAGE): DriveState.SWITCH_ON_DISABLED,
    (DriveState.QUICK_STOP_ACTIVE, DriveCommand.QUICK_STOP): DriveState.QUICK_STOP_ACTIVE,
}


_STATE_BITS = {st: 0 for st in DriveState}
_STATE_BITS[DriveState.FAULT] = int(Status.FAULT)
_STATE_BITS[DriveState.FAULT_REACTION_ACTIVE] = int(Status.FAULT)
_STATE_BITS[DriveState.QUICK_STOP_ACTIVE] = int(Status.QUICK_STOP)


class Cia402StateMachine:
    """The CiA 402 power state machine alone: pure, no I/O, shared by drive implementations.

    ``apply`` never raises; it returns ``Status.OK`` or ``Status.REFUSED``. Faults latch:
    ``fault(code)`` moves any state to ``FAULT_REACTION_ACTIVE``; the drive calls
    ``fault_reaction_done()`` when its reaction (torque off, brake on) is complete, and only
    ``FAULT_RESET`` with the fault condition cleared leaves ``FAULT``.
    """

    def __init__(self):
        self.state = DriveState.NOT_READY_TO_SWITCH_ON
        self.fault_code = FaultCode.NONE

    def power_up_done(self) -> None:
        """Power-up (or re-open) complete: ``SWITCH_ON_DISABLED``, unless a fault is latched."""
        if self.state not in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE):
            self.state = DriveState.SWITCH_ON_DISABLED

    def apply(self, cmd: DriveCommand, fault_condition_cleared: bool = True) -> Status:
        try:
            cmd = DriveCommand(cmd)
        except ValueError:
            return Status.REFUSED | self.status_bits()
        if self.state in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE):
            if cmd == DriveCommand.FAULT_RESET and self.state == DriveState.FAULT and fault_condition_cleared:
                self.state = DriveState.SWITCH_ON_DISABLED
                self.fault_code = FaultCode.NONE
                return Status.OK
            return Status.REFUSED | Status.FAULT
        nxt = _TRANSITIONS.get((self.state, cmd))
        if nxt is None:
            return Status.REFUSED
        self.state = nxt
        return Status.OK

    def fault(self, code: FaultCode) -> None:
        if self.state not in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE):
            self.state = DriveState.FAULT_REACTION_ACTIVE
            self.fault_code = FaultCode(code)

    def fault_reaction_done(self) -> None:
        if self.state == DriveState.FAULT_REACTION_ACTIVE:
            self.state = DriveState.FAULT

    def quick_stop_done(self) -> None:
        if self.state == DriveState.QUICK_STOP_ACTIVE:
            self.state = DriveState.SWITCH_ON_DISABLED

    @property
    def enabled(self) -> bool:
        return self.state == DriveState.OPERATION_ENABLED

    def status_bits(self) -> int:
        """``Status`` bits of the current state, as a plain int (cheap enough for every tick)."""
        return _STATE_BITS[self.state]


class EncoderSample:
    """One read of the six encoders, preallocated and filled in place by ``Drive.read``."""

    __slots__ = ("counts", "position_m", "sample_time_ns")

    def __init__(self):
        self.counts = np.zeros(N_AXES, dtype=np.int64)  # decoded encoder counts (x4 quadrature)
        self.position_m = np.zeros(N_AXES)  # leg length (m): counts times metres per count, plus offset
        self.sample_time_ns = 0  # when the encoders were latched, on the servo's clock


class PlantTruth(ABC):
    """Optional capability of a drive with a simulated plant behind it: the plant's true state.

    The servo's error metrics compare the *true* pose with the command; only a simulated or
    hardware-in-the-loop plant knows it. A drive offers it through :meth:`Drive.truth`, which
    real hardware leaves at ``None``; a drive whose plant runs in another process (a drive
    node) can offer it too, from whatever channel that process writes.
    """

    @abstractmethod
    def fill(self, pose_out: np.ndarray, legs_out: np.ndarray, disturbance_out: np.ndarray) -> bool:
        """The truth at the sample the last ``read`` returned, written in place; False if unknown for it.

        ``pose_out`` (6,) m and rad, absolute, base frame; ``legs_out`` (6,) true leg lengths, m;
        ``disturbance_out`` (9,): the external wrench at the centroid (N, N m) and the base's
        acceleration (m/s^2), as ``hil.disturbance`` defines the channels. Called once per tick,
        after the write; must not block, allocate or raise.
        """


@dataclass(frozen=True)
class DriveRequest:
    """What a drive factory (``--drive module:callable``) is given to build one drive.

    A factory is any callable ``make(request: DriveRequest) -> Drive``. The simulated drive's
    is ``hil.factory:make_drive``; a real drive's factory reads what it needs from ``options``
    (its ``--drive-option KEY=VALUE`` settings: bus, channel, node ids) and the platform's
    nominal ``params`` (metres per count, peak force), and ignores the plant settings.
    """

    params: PlatformParams  # the nominal platform: metres per count, peak force, stroke, home
    disturbance: str = "forces"  # the plant's disturbance (simulated plants only)
    payload_error: float = 0.0  # the plant's payload is (1 + this) x nominal (simulated plants only)
    amplifier_tau_s: float = 0.0  # first-order amplifier lag of the simulated plant, s
    seed: int = 0
    realtime: bool = True  # False: virtual time (spm simulate)
    run_dir: str | None = None  # where the drive may write its own records
    period_ns: int = 1_000_000  # the servo's period
    options: Mapping[str, str] = field(default_factory=dict)  # drive-specific --drive-option KEY=VALUE


class Drive(ABC):
    """Six force-controlled linear actuators with encoders.

    Attributes every implementation provides: ``metres_per_count`` (m), ``peak_force_n`` (N,
    the force limit the drive enforces), ``counts_offset_m`` (m, with
    ``position_m = counts * metres_per_count + counts_offset_m``), ``name``.

    Timing: ``read`` and ``write`` are called once per servo tick and must return within a
    small fraction of the period, without blocking on I/O. ``command`` may be asynchronous on
    real hardware (the drive's statusword follows a few cycles later); callers that need a state
    poll ``state`` (``ServoLoop.start`` waits up to ``ENABLE_TIMEOUT_S`` for ``OPERATION_ENABLED``).
    A force command must be a float64 array of shape (6,); anything else is refused with
    ``Status.BAD_COMMAND``.
    """

    name = "drive"
    metres_per_count: float
    peak_force_n: float
    counts_offset_m: float = 0.0

    @abstractmethod
    def open(self, now_ns: int) -> Status:
        """Connect and power up; afterwards the state is ``SWITCH_ON_DISABLED`` (or ``FAULT``)."""

    @abstractmethod
    def close(self, now_ns: int) -> None:
        """Disable (brakes on) and release the hardware; safe to call twice."""

    @abstractmethod
    def read(self, now_ns: int, sample: EncoderSample) -> int:
        """Latch the encoders into ``sample``; never raises; ``Status`` bits as an int."""

    @abstractmethod
    def write(self, force_n: np.ndarray, now_ns: int) -> int:
        """Command leg forces (N, (6,), positive extends); applied only in ``OPERATION_ENABLED``."""

    @abstractmethod
    def command(self, cmd: DriveCommand, now_ns: int) -> Status:
        """One state-machine command; ``Status.REFUSED`` when not allowed from the current state."""

    def prepare(self, sample_ns: int) -> None:
        """The loop will next ``read`` at ``sample_ns`` (ns, its next deadline); called while it waits.

        A drive may do the work for that sample ahead of time: a fieldbus drive with distributed
        clocks latches its inputs at such a sync instant; the simulated drive integrates its plant
        up to it, so that the tick's ``read`` only covers the wake-up's lateness. The loop calls it
        at most once per tick, only when the deadline is more than ``PREPARE_MARGIN_NS`` away, and
        never after a stop was requested. It must return well within that margin and never raise.
        The default does nothing: a drive that reads its hardware in ``read`` needs nothing else.
        """

    @property
    @abstractmethod
    def state(self) -> DriveState: ...

    @property
    @abstractmethod
    def fault_code(self) -> FaultCode: ...

    def status_word(self) -> int:
        """Compact status for telemetry: ``state | fault_code << 8``."""
        return int(self.state) | int(self.fault_code) << 8

    def warm_up(self) -> None:
        """Compile or load whatever the per-tick calls need, before the loop starts, without touching hardware.

        Called once, on a drive that is not open. The default does nothing; the simulated drive
        runs its plant's kernels on a throw-away copy.
        """

    def truth(self) -> PlantTruth | None:
        """The plant's truth, if this drive can report it (simulated and HIL drives); None for real hardware."""
        return None

    # ---------------------------------------------------------------- command sequences
    def enable(self, now_ns: int) -> Status:
        """``SWITCH_ON_DISABLED -> ... -> OPERATION_ENABLED``; a no-op when enabled; refused from a fault."""
        if self.state == DriveState.OPERATION_ENABLED:
            return Status.OK
        st = Status.OK
        for cmd in (DriveCommand.SHUTDOWN, DriveCommand.SWITCH_ON, DriveCommand.ENABLE_OPERATION):
            st |= self.command(cmd, now_ns)
            if st & Status.REFUSED:
                return st
        return st

    def disable(self, now_ns: int) -> Status:
        """Power stage off, brakes on: to ``SWITCH_ON_DISABLED`` (a no-op there; refused in a fault)."""
        if self.state in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE):
            return Status.FAULT | Status.REFUSED  # torque is already off and the brakes on
        return self.command(DriveCommand.DISABLE_VOLTAGE, now_ns)

    def quick_stop(self, now_ns: int) -> Status:
        return self.command(DriveCommand.QUICK_STOP, now_ns)

    def fault_reset(self, now_ns: int) -> Status:
        return self.command(DriveCommand.FAULT_RESET, now_ns)
