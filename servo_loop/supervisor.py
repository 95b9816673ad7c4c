"""The safety supervisor of the servo: documented limits, checked every tick, a quick stop on a breach.

Between the controller and the drive, every tick, in this order:

=====================  ==========================================================  ==============
check                  breach when                                                  default
=====================  ==========================================================  ==============
drive fault            the drive reports ``FAULT`` (its own reaction has run)       --
consecutive misses     one wake-up skipped more than ``max_consecutive_misses``      150 (150 ms)
encoder jump           a leg moved more than ``max_leg_speed_mps * 4`` in one tick   2.4 m/s
frozen encoder         a leg's count unchanged ``frozen_encoder_s`` while its        50 ms,
                       command moves faster than ``frozen_min_rate_mps``            20 mm/s
leg soft limits        a measured leg within ``soft_margin_m`` of the stroke, unless   0.3 mm
                       its command is back inside and it is not moving outward
leg speed              a measured leg rate above ``max_leg_speed_mps``               0.6 m/s
tracking error         a leg's error above ``max_tracking_error_m``                  25 mm
force saturation       commands beyond the drive's peak in ``saturation_s`` worth   50 ms (50
                       of consecutive ticks (a stall between them does not count)   ticks)
snapshot age           the dynamics in use older than ``max_snapshot_age_ms``        10 s
=====================  ==========================================================  ==============

The supervisor only judges (as LinuxCNC's ``estop_latch`` outputs a signal and the wiring
decides what stops): ``check`` takes the tick's measurements and command as explicit inputs and
returns a :class:`Verdict`, ok or a latched stop with its :class:`StopReason`, the leg, the
offending value and the holding force to write. The loop acts on it: it writes that holding
force (the gravity load ``G`` of the dynamics in use), commands the drive's quick stop
(decelerate on its ramp and hold, then disable with the brakes on), and ends the run once the
drive is disabled (or hands it to the re-arm policy, ``servo_loop.rearm``). Nothing raises: a
breach is a state, counted and reported. The fallback from stale dynamics
(``LoopOptions.fallback_after_ms``) is not a breach; only a snapshot older than
``max_snapshot_age_ms`` is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from numba import njit

from spm_model import ParameterError

from .drive import DriveState, Status

_LIMITED = int(Status.LIMITED)
_FAULTED = (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE)


class StopReason(IntEnum):
    """Why the supervisor stopped the platform (the record's ``supervisor`` column holds the value)."""

    OK = 0
    DRIVE_FAULT = 1
    CONSECUTIVE_MISSES = 2
    ENCODER_JUMP = 3
    FROZEN_ENCODER = 4
    SOFT_LIMIT = 5
    LEG_SPEED = 6
    TRACKING_ERROR = 7
    FORCE_SATURATION = 8
    SNAPSHOT_AGE = 9

    @property
    def text(self) -> str:
        """The reason as the summaries and reports print it (``"leg soft limit"``)."""
        return _REASON_TEXT[self]


_REASON_TEXT = {
    StopReason.OK: "ok", StopReason.DRIVE_FAULT: "drive fault",
    StopReason.CONSECUTIVE_MISSES: "consecutive deadline misses", StopReason.ENCODER_JUMP: "encoder jump",
    StopReason.FROZEN_ENCODER: "frozen encoder", StopReason.SOFT_LIMIT: "leg soft limit",
    StopReason.LEG_SPEED: "leg speed", StopReason.TRACKING_ERROR: "tracking error",
    StopReason.FORCE_SATURATION: "force saturation", StopReason.SNAPSHOT_AGE: "snapshot age",
}
#: Reason texts by code, for readers of a record's ``supervisor`` column.
REASONS = {int(r): r.text for r in StopReason}


@dataclass(frozen=True)
class SupervisorLimits:
    # The Table 1 stroke leaves the paper's trajectory 1.0 mm at its closest and PID's measured
    # legs 0.5 mm: the soft limits sit 0.3 mm inside the stroke (commands are checked against them
    # before a run), the rubber bumpers 3 mm beyond it, then the hard stops.
    soft_margin_m: float = 0.0003
    max_leg_speed_mps: float = 0.6  # 200 W motor at 3000 rpm on a 25 mm lead: 1.25 m/s; half of that
    max_tracking_error_m: float = 0.025  # a following-error band: the conventional SMC reaches 13 mm
    saturation_s: float = 0.05
    max_snapshot_age_ms: float = 10_000.0
    max_consecutive_misses: int = 150  # a 150 ms stall: the platform drifted ~3 mm under a held force
    frozen_encoder_s: float = 0.05  # a leg commanded at 20 mm/s moves 1 mm (480 counts) in 50 ms
    frozen_min_rate_mps: float = 0.02
    enabled: bool = True

    def __post_init__(self):
        for f in ("soft_margin_m", "max_leg_speed_mps", "max_tracking_error_m", "saturation_s", "max_snapshot_age_ms",
                  "frozen_encoder_s", "frozen_min_rate_mps"):
            v = getattr(self, f)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ParameterError(f"supervisor.{f}", v, "must be a finite number > 0")
        if not (isinstance(self.max_consecutive_misses, int) and self.max_consecutive_misses >= 1):
            raise ParameterError("supervisor.max_consecutive_misses", self.max_consecutive_misses,
                                 "must be an integer >= 1")


@njit(cache=True, nogil=True)
def leg_checks(counts, prev_counts, primed, position, vel, l_d, ld_d, u, q, dt_s, t_s, lo, hi, max_speed, max_err,
               frozen_s, frozen_rate, frozen_since, out):
    """The per-leg checks in order (encoder jump, frozen encoder, soft limits, speed, tracking error).

    Updates ``prev_counts`` and ``frozen_since`` (6,) in place; on a breach writes
    ``out = [code, leg, value]`` (a ``StopReason`` value) and returns True. ``u`` is only read by
    the caller's saturation check.
    """
    if primed:
        for j in range(6):
            step = abs(counts[j] - prev_counts[j]) * q
            if step > 4.0 * max_speed * dt_s:
                out[0], out[1], out[2] = 3.0, j, step
                return True
            if counts[j] == prev_counts[j] and abs(ld_d[j]) > frozen_rate:
                if frozen_since[j] != frozen_since[j]:  # NaN: not frozen yet
                    frozen_since[j] = t_s
                elif t_s - frozen_since[j] > frozen_s:
                    out[0], out[1], out[2] = 4.0, j, t_s - frozen_since[j]
                    return True
            elif counts[j] != prev_counts[j]:
                frozen_since[j] = np.nan
    for j in range(6):
        prev_counts[j] = counts[j]
    for j in range(6):
        lj = position[j]
        # beyond a soft limit is a breach unless the leg is being brought back: its command lies
        # inside the leg and it is not moving further out (a re-armed soak, or an overshoot)
        if (lj < lo and not (l_d[j] > lj and vel[j] >= 0.0)) or (lj > hi and not (l_d[j] < lj and vel[j] <= 0.0)):
            out[0], out[1], out[2] = 5.0, j, lj
            return True
        if abs(vel[j]) > max_speed:
            out[0], out[1], out[2] = 6.0, j, vel[j]
            return True
        e = lj - l_d[j]
        if abs(e) > max_err:
            out[0], out[1], out[2] = 7.0, j, e
            return True
    return False


#: ``Supervisor._limits``: the per-leg checks' constant limits, in this order, in one array.
LIM_LO, LIM_HI, LIM_SPEED, LIM_ERR, LIM_FROZEN_S, LIM_FROZEN_RATE, LIM_PERIOD, N_LIMITS = range(8)


@njit(cache=True, nogil=True)
def leg_checks_packed(counts, prev_counts, primed, position, vel, l_d, ld_d, q, dt_s, t_s, limits, frozen_since,
                      out):
    """``leg_checks`` with its constant limits from one array (``LIM_*``) and ``max(dt_s, period)`` taken here.

    Eleven arguments fewer per tick than ``leg_checks`` (numba unboxes each); the same checks in
    the same order. ``u`` is not needed (``leg_checks`` does not read it).
    """
    dt = limits[LIM_PERIOD] if limits[LIM_PERIOD] > dt_s else dt_s  # Python's max(dt_s, period), NaN and all
    return leg_checks(counts, prev_counts, primed, position, vel, l_d, ld_d, vel, q, dt, t_s, limits[LIM_LO],
                      limits[LIM_HI], limits[LIM_SPEED], limits[LIM_ERR], limits[LIM_FROZEN_S],
                      limits[LIM_FROZEN_RATE], frozen_since, out)


class Verdict:
    """The supervisor's judgement, preallocated and updated in place by ``Supervisor.check``.

    Attributes
    ----------
    reason : StopReason
        ``OK``, or why the platform must stop; latched until ``Supervisor.reset``.
    leg : int
        The leg concerned, 0..5, or -1.
    value : float
        The offending value (m, m/s, N, ms, counts: by reason; the drive's fault code for a drive fault).
    t_s : float or None
        Run time of the breach (s).
    hold_force_n : (6,) float64
        The force to write before the quick stop: the gravity load of the dynamics in use (N).
    new : bool
        True only on the check that found the breach: the loop acts on it then, once.
    """

    __slots__ = ("reason", "leg", "value", "t_s", "hold_force_n", "new")

    def __init__(self):
        self.hold_force_n = np.zeros(6)
        self.clear()

    def clear(self) -> None:
        self.reason = StopReason.OK
        self.leg = -1
        self.value = 0.0
        self.t_s = None
        self.new = False

    @property
    def stop(self) -> bool:
        """A stop is latched."""
        return self.reason != StopReason.OK

    @property
    def text(self) -> str:
        """``"ok"`` or ``"quick stop: leg soft limit (leg 5, 0.8)"``: the telemetry's supervisor field."""
        if not self.stop:
            return "ok"
        if self.leg >= 0:
            return f"quick stop: {self.reason.text} (leg {self.leg + 1}, {self.value:.4g})"
        return f"quick stop: {self.reason.text} ({self.value:.4g})"

    def describe(self) -> dict:
        """``{"code", "reason", "leg" (1..6 or None), "value", "t_s"}`` for the summaries."""
        return {"code": int(self.reason), "reason": self.reason.text, "leg": self.leg + 1 if self.leg >= 0 else None,
                "value": self.value, "t_s": self.t_s}


class Supervisor:
    """Per-tick checks with preallocated state; ``check`` returns the (latched) verdict."""

    def __init__(self, limits: SupervisorLimits, stroke_m: tuple[float, float], period_s: float):
        self.lim = limits
        self.lo = stroke_m[0] + limits.soft_margin_m
        self.hi = stroke_m[1] - limits.soft_margin_m
        self.period_s = period_s
        self._prev_counts = np.zeros(6, dtype=np.int64)
        self._frozen_since = np.empty(6)
        self._sat_limit_ticks = max(1, int(round(limits.saturation_s / period_s)))
        self._out = np.zeros(3)
        self._last_misses = 0
        self.verdict = Verdict()
        self.breaches = 0
        self._limits = np.zeros(N_LIMITS)
        self._limits[[LIM_LO, LIM_HI, LIM_SPEED, LIM_ERR, LIM_FROZEN_S, LIM_FROZEN_RATE, LIM_PERIOD]] = (
            self.lo, self.hi, limits.max_leg_speed_mps, limits.max_tracking_error_m, limits.frozen_encoder_s,
            limits.frozen_min_rate_mps, period_s)
        self.reset(0)

    def reset(self, deadline_misses: int) -> None:
        """Clear a breach and the checks' memory (the drive is enabled again: ``servo_loop.rearm``).

        ``deadline_misses``: the loop's total so far; only misses after it count.
        """
        self.verdict.clear()
        self._primed = False
        self._frozen_since[:] = np.nan
        self._sat_ticks = 0  # consecutive ticks whose previous command the drive clipped
        self._last_misses = deadline_misses

    def _breach(self, reason: int, leg: int, value: float, t_s: float, hold_force_n: np.ndarray) -> Verdict:
        v = self.verdict
        v.reason, v.leg, v.value, v.t_s, v.new = StopReason(reason), leg, float(value), t_s, True
        v.hold_force_n[:] = hold_force_n
        self.breaches += 1
        return v

    def check(self, t_s: float, counts: np.ndarray, position_m: np.ndarray, rates_mps: np.ndarray,
              l_d: np.ndarray, ld_d: np.ndarray, u: np.ndarray, dt_s: float, drive_state: DriveState,
              fault_code: int, last_write_status: int, snapshot_age_ms: float, deadline_misses: int,
              metres_per_count: float, hold_force_n: np.ndarray) -> Verdict:
        """Judge one tick; returns the verdict (``verdict.new`` when this check found the breach).

        Parameters
        ----------
        t_s : run time (s). counts : (6,) int64 encoder counts. position_m, rates_mps : (6,) measured
        leg lengths (m) and rates (m/s). l_d, ld_d : (6,) desired lengths and rates. u : (6,) the
        command about to be written (N). dt_s : time between the last two encoder samples (s).
        drive_state, fault_code : the drive's. last_write_status : ``Status`` bits of the previous
        write. snapshot_age_ms : age of the dynamics in use (ms). deadline_misses : the loop's total.
        metres_per_count : the encoders' resolution (m). hold_force_n : (6,) the gravity load of the
        dynamics in use (N), written before a quick stop.

        Once a stop is latched the checks do not run again until ``reset``; the latched verdict
        is returned with ``new`` False.
        """
        v = self.verdict
        if v.reason != StopReason.OK:
            v.new = False
            return v
        lim = self.lim
        if not lim.enabled:
            return v
        if drive_state in _FAULTED:
            return self._breach(StopReason.DRIVE_FAULT, -1, float(fault_code), t_s, hold_force_n)
        misses = deadline_misses - self._last_misses
        self._last_misses = deadline_misses
        if misses > lim.max_consecutive_misses:
            return self._breach(StopReason.CONSECUTIVE_MISSES, -1, misses, t_s, hold_force_n)
        out = self._out
        if leg_checks_packed(counts, self._prev_counts, self._primed, position_m, rates_mps, l_d, ld_d, metres_per_count,
                             dt_s, t_s, self._limits, self._frozen_since, out):
            return self._breach(int(out[0]), int(out[1]), float(out[2]), t_s, hold_force_n)
        self._primed = True
        # Counted in ticks, not wall time: after a stall of the machine the controller catches up
        # with a burst of large commands, and the stall itself (one held command) is not sustained
        # control effort (in wall time, one stall between two clipped commands read as a long
        # saturation: docs/experiments.md, the soak).
        if last_write_status & _LIMITED:  # the drive clipped the previous command
            self._sat_ticks += 1
            if self._sat_ticks > self._sat_limit_ticks:
                return self._breach(StopReason.FORCE_SATURATION, int(np.argmax(np.abs(u))), float(np.abs(u).max()),
                                    t_s, hold_force_n)
        else:
            self._sat_ticks = 0
        if snapshot_age_ms > lim.max_snapshot_age_ms:
            return self._breach(StopReason.SNAPSHOT_AGE, -1, snapshot_age_ms, t_s, hold_force_n)
        return v
