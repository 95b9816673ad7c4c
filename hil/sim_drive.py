"""The simulated drive: the drive contract of ``servo_loop.drive`` honoured over the simulated plant.

It behaves as a real CiA 402 force-mode drive would: forces act only in ``OPERATION_ENABLED``
(the holding brakes release on the first force command after enabling), commands are
clipped to the peak force and quantised by the DAC, a quick stop runs the drive's own
deceleration ramp and then disables with brakes on, a fault (for example a leg at its hard
stop) removes torque, brakes and latches until ``FAULT_RESET``. The encoders are incremental
3000-pulse encoders with x4 decoding on the 25 mm screws: ``counts = floor(l / q)`` with
``q = 2.08 um``, reported at the centre of the count, ``(counts + 1/2) q``.

The plant runs on the time the caller passes (``now_ns``): virtual time in ``spm simulate``,
the real clock in the real-time servo, so a stall of the machine acts on the plant as a
stall would on real hardware. ``truth()`` offers the plant's true state (``PlantTruth``) for the
error metrics. Fault injection hooks are for tests.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from servo_loop.drive import (Cia402StateMachine, Drive, DriveCommand, DriveState, EncoderSample, FaultCode,
                              PlantTruth, Status)

from .plant import BRAKED, FLAG_NUMERIC, FLAG_OVER_TRAVEL, FLAG_STOPPED, QUICK_STOP, TORQUE, Plant


_LIMITED = int(Status.LIMITED)
_NOT_ENABLED = int(Status.NOT_ENABLED)
_NON_FINITE = int(Status.NON_FINITE)
_STALE = int(Status.STALE_SAMPLE)
_BAD = int(Status.BAD_COMMAND)
_F8 = np.dtype(np.float64)


@njit(cache=True, nogil=True)
def encode_counts(lengths, q, offset, frozen, frozen_counts, counts, position):
    """Incremental encoders: ``floor(l / q)`` plus injected offsets, frozen axes hold; metres at the count's centre."""
    for j in range(6):
        if frozen[j]:
            counts[j] = frozen_counts[j]
        else:
            counts[j] = np.int64(math.floor(lengths[j] / q)) + offset[j]
            frozen_counts[j] = counts[j]
        position[j] = (counts[j] + 0.5) * q


@njit(cache=True, nogil=True)
def clip_and_quantize(force, peak, step, out):
    """Clip to +-peak and round to the DAC step; returns -1 if non-finite (nothing written), else 1 if clipped."""
    for j in range(6):
        if not (abs(force[j]) < np.inf):
            return -1
    limited = 0
    for j in range(6):
        f = force[j]
        if f > peak:
            f = peak
            limited = 1
        elif f < -peak:
            f = -peak
            limited = 1
        if step > 0.0:
            f = np.round(f / step) * step
        out[j] = f
    return limited


@njit(cache=True, nogil=True)
def latch_command(force, peak, step, u_next, u, at_once):
    """``clip_and_quantize`` into ``u_next``, and into ``u`` too when ``at_once`` (the write acts immediately)."""
    r = clip_and_quantize(force, peak, step, u_next)
    if r >= 0 and at_once:
        for j in range(6):
            u[j] = u_next[j]
    return r


@njit(cache=True, nogil=True)
def copy_truth(pose_out, legs_out, dist_out, pose, legs, dist):
    """The plant's truth into the record's blocks in one call."""
    for j in range(6):
        pose_out[j] = pose[j]
        legs_out[j] = legs[j]
    for j in range(9):
        dist_out[j] = dist[j]


class SimulatedTruth(PlantTruth):
    """The simulated plant's true pose, leg lengths and disturbance at the drive's last read."""

    def __init__(self, drive: "SimulatedDrive"):
        self._plant = drive.plant
        self._lengths = drive.true_lengths

    def fill(self, pose_out: np.ndarray, legs_out: np.ndarray, disturbance_out: np.ndarray) -> bool:
        plant = self._plant
        if pose_out.shape == (6,) and legs_out.shape == (6,) and disturbance_out.shape == (9,):
            copy_truth(pose_out, legs_out, disturbance_out, plant.state, self._lengths, plant.dist)
        else:  # numpy's assignment and its errors
            pose_out[:] = plant.pose
            legs_out[:] = self._lengths
            disturbance_out[:] = plant.dist
        return True


class SimulatedDrive(Drive):
    name = "simulated"

    def __init__(self, plant: Plant):
        self.plant = plant
        act = plant.nominal.actuator
        self.metres_per_count = act.metres_per_count
        self.counts_offset_m = 0.5 * act.metres_per_count  # positions are reported at the count's centre
        self.peak_force_n = float(act.peak_force_n)
        bits = plant.config.dac_bits
        self.dac_step_n = 2.0 * self.peak_force_n / (2 ** bits) if bits > 0 else 0.0
        self._sm = Cia402StateMachine()
        self._mode = BRAKED
        self._u = np.zeros(6)  # the command acting now (N)
        self._u_next = np.zeros(6)  # the command latched by the last write
        self._u_old = np.zeros(6)
        self._t_switch: int | None = None  # when it takes over
        self._t_ns: int | None = None
        self._lengths = np.zeros(6)
        self._last_sample_ns = -1
        # fault injection (tests)
        self.encoder_offset_counts = np.zeros(6, dtype=np.int64)
        self.encoder_frozen = np.zeros(6, dtype=bool)
        self._frozen_counts = np.zeros(6, dtype=np.int64)
        self.over_travel_events = 0
        self.watchdog_trips = 0
        self._watchdog_ns = int(plant.config.watchdog_s * 1e9)
        self._t_last_write: int | None = None

    # ---------------------------------------------------------------- time
    def _advance_to(self, now_ns: int) -> None:
        """Integrate the plant up to ``now_ns``; the watchdog trips first if no command came in time."""
        wd = self._watchdog_ns
        if wd and self._mode == TORQUE and self._t_last_write is not None and now_ns - self._t_last_write > wd \
                and self._sm.state == DriveState.OPERATION_ENABLED:
            t_trip = self._t_last_write + wd
            if t_trip > self._t_ns:
                self._advance_segments(t_trip)
            self.watchdog_trips += 1
            self._fault_reaction(FaultCode.COMMUNICATION)
        if self._t_switch is None and self._t_ns is not None and now_ns <= self._t_ns:
            return  # nothing to integrate (a read right after prepare): as _advance_segments would, one call sooner
        self._advance_segments(now_ns)

    def _fault_reaction(self, code: FaultCode) -> None:
        """A fault whose reaction is the quick-stop ramp, then the brakes (FAULT once at rest)."""
        if self._sm.state in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE):
            return
        ramping = self._mode == QUICK_STOP
        self._sm.fault(code)
        if self._mode == TORQUE:
            self.plant.start_quick_stop()
            self._mode = QUICK_STOP
        elif not ramping:  # braked: nothing moves, the reaction is complete at once
            self._brake()
            self._sm.fault_reaction_done()

    def _advance_segments(self, now_ns: int) -> None:
        """Integrate the plant up to ``now_ns``: the old command until a latched write, the new one after."""
        if self._t_ns is None:
            self._t_ns = now_ns
            self.plant.legs(self._lengths)
            return
        if self._t_switch is None and now_ns <= self._t_ns:
            return  # nothing to integrate (a read right after prepare): the state and its leg lengths stand
        dt1 = 0.0
        mode1 = self._mode
        t_ns = self._t_ns
        if self._t_switch is not None:  # a command latched since the last advance
            ts = min(self._t_switch, now_ns)
            dt1 = max(0, ts - t_ns) * 1e-9
            self._u_old[...] = self._u
            self._u[...] = self._u_next
            self._t_switch = None
            self._mode = TORQUE  # the first command after enabling releases the brakes
            t_from = max(ts, t_ns)
        else:
            t_from = t_ns
        d = now_ns - t_from
        dt2 = d * 1e-9 if d > 0 else 0.0  # max(0, d) * 1e-9
        flags = self.plant.advance_two(dt1, mode1, self._u_old, dt2, self._mode, self._u, self._lengths)
        if now_ns > t_ns:
            self._t_ns = now_ns
        if not flags:
            return
        if flags & (FLAG_OVER_TRAVEL | FLAG_NUMERIC):
            if flags & FLAG_OVER_TRAVEL:
                self.over_travel_events += 1
            self._fault(FaultCode.OVER_TRAVEL if flags & FLAG_OVER_TRAVEL else FaultCode.INTERNAL)
        elif flags & FLAG_STOPPED and self._sm.state == DriveState.QUICK_STOP_ACTIVE:
            self._sm.quick_stop_done()
            self._brake()
        elif flags & FLAG_STOPPED and self._sm.state == DriveState.FAULT_REACTION_ACTIVE:
            self._sm.fault_reaction_done()
            self._brake()

    def _brake(self) -> None:
        self._mode = BRAKED
        self._u[:] = 0.0
        self._u_next[:] = 0.0
        self._t_switch = None
        self.plant.state[6:12] = 0.0

    def _fault(self, code: FaultCode) -> None:
        if self._sm.state == DriveState.FAULT_REACTION_ACTIVE and self._mode == QUICK_STOP:
            self._sm.fault_reaction_done()  # a second fault during the reaction: brake at once
        self._sm.fault(code)
        self._brake()  # fault reaction: torque off, brakes on
        self._sm.fault_reaction_done()

    # ---------------------------------------------------------------- contract
    def open(self, now_ns: int) -> Status:
        """Power up (or re-open): ``SWITCH_ON_DISABLED`` with brakes on; a latched fault stays latched."""
        self._advance_to(now_ns)
        self._sm.power_up_done()
        self._brake()
        return Status.OK

    def close(self, now_ns: int) -> None:
        self._advance_to(now_ns)
        if self._sm.state not in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE):
            self._sm.apply(DriveCommand.DISABLE_VOLTAGE)
        self._brake()

    def prepare(self, sample_ns: int) -> None:
        """Integrate the plant up to the next sample instant now, while the loop waits for it.

        The command latched by the last write holds until the next write, which follows the
        next read, so the motion up to ``sample_ns`` is already determined and this is the same
        integration ``read`` would do then (``read`` adds only the wake-up's lateness). Nothing is
        done for an instant not ahead of the plant, or before a latched write takes effect (a
        replayed tick whose write came after the next deadline). A ``command`` given after this
        and before ``sample_ns`` acts from ``sample_ns``: at most one period later, as a
        distributed-clock drive applies its controlword at the next sync instant.
        """
        if self._t_ns is None or sample_ns <= self._t_ns:
            return
        if self._t_switch is not None and sample_ns < self._t_switch:
            return
        self._advance_to(sample_ns)

    def read(self, now_ns: int, sample: EncoderSample) -> int:
        self._advance_to(now_ns)
        encode_counts(self._lengths, self.metres_per_count, self.encoder_offset_counts, self.encoder_frozen,
                      self._frozen_counts, sample.counts, sample.position_m)
        st = self._sm.status_bits()
        if now_ns == self._last_sample_ns:
            st |= _STALE
        sample.sample_time_ns = now_ns
        self._last_sample_ns = now_ns
        return st

    def write(self, force_n: np.ndarray, now_ns: int) -> int:
        """Latch a new command at ``now_ns``; the plant integrates up to it at the next read or command."""
        st = self._sm.status_bits()
        if self._sm.state != DriveState.OPERATION_ENABLED:
            return st | _NOT_ENABLED
        if not isinstance(force_n, np.ndarray) or force_n.shape != (6,) or force_n.dtype != _F8:
            return st | _BAD
        later = self._t_ns is not None and now_ns > self._t_ns
        r = latch_command(force_n, self.peak_force_n, self.dac_step_n, self._u_next, self._u, not later)
        if r < 0:
            return st | _NON_FINITE
        if later:
            self._t_switch = now_ns  # the old command (and brake state) act until now
        else:  # the command acts now (latch_command copied it into _u)
            self._t_switch = None
            self._mode = TORQUE  # the first command after enabling releases the brakes
        self._t_last_write = now_ns  # the watchdog's reference
        return st | _LIMITED if r else st

    def command(self, cmd: DriveCommand, now_ns: int) -> Status:
        self._advance_to(now_ns)
        before = self._sm.state
        st = self._sm.apply(cmd)
        after = self._sm.state
        if after != before:
            if after == DriveState.QUICK_STOP_ACTIVE:
                if self._mode == BRAKED:  # nothing was ever commanded: the brakes already hold it
                    self._sm.quick_stop_done()
                else:
                    self.plant.start_quick_stop()
                    self._mode = QUICK_STOP
            elif after != DriveState.OPERATION_ENABLED:
                self._brake()
        return st | self._sm.status_bits()

    @property
    def state(self) -> DriveState:
        return self._sm.state

    @property
    def fault_code(self) -> FaultCode:
        return self._sm.fault_code

    def warm_up(self) -> None:
        """Run every kernel of the per-tick calls once on a throw-away drive over a copy of this plant's setup."""
        p = self.plant
        twin = SimulatedDrive(Plant(p.nominal, p.config, p.disturbance))
        s = EncoderSample()
        twin.open(0)
        twin.enable(0)
        for i in range(1, 4):
            twin.prepare(i * 1_000_000)
            twin.read(i * 1_000_000 + 1000, s)
            twin.write(np.zeros(6), i * 1_000_000 + 2000)
        twin.truth().fill(np.zeros(6), np.zeros(6), np.zeros(9))
        twin.close(4_000_000)

    def truth(self) -> SimulatedTruth:
        """The plant's truth (the simulated drive always knows it)."""
        return SimulatedTruth(self)

    # ---------------------------------------------------------------- fault injection (tests)
    def inject_fault(self, now_ns: int, code: FaultCode = FaultCode.INJECTED) -> None:
        """A fault detected at ``now_ns``: torque off and brakes on at once (latched until FAULT_RESET)."""
        self._advance_to(now_ns)
        self._fault(code)

    def fault_reaction(self, now_ns: int, code: FaultCode = FaultCode.COMMUNICATION) -> None:
        """A fault at ``now_ns`` whose reaction is the quick-stop ramp, then the brakes (a lost master's)."""
        self._advance_to(now_ns)
        self._fault_reaction(code)

    @property
    def true_lengths(self) -> np.ndarray:
        """The plant's true leg lengths at the last read (simulation truth, m)."""
        return self._lengths

    @property
    def time_ns(self) -> int | None:
        """How far the plant is integrated (ns, the caller's clock); None before the first call."""
        return self._t_ns

    @property
    def brakes_engaged(self) -> bool:
        return self._mode == BRAKED
