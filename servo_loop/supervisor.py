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

A breach writes the gravity load ``G`` as a holding force, then commands the drive's quick stop
(decelerate on its ramp and hold, then disable with the brakes on), records the reason, the leg and the offending value, and ends the run once
the drive is disabled. Nothing raises: a breach is a state, counted and reported. The
fallback from stale dynamics (``LoopConfig.fallback_after_ms``) is not a breach; only a
snapshot older than ``max_snapshot_age_ms`` is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from spm_model import ParameterError

from .drive import DriveState, Status

_LIMITED = int(Status.LIMITED)

OK = 0
REASONS = {
    0: "ok", 1: "drive fault", 2: "consecutive deadline misses", 3: "encoder jump", 4: "frozen encoder",
    5: "leg soft limit", 6: "leg speed", 7: "tracking error", 8: "force saturation", 9: "snapshot age",
}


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
    ``out = [code, leg, value]`` and returns True. ``u`` is only read by the caller's saturation check.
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


class Supervisor:
    """Per-tick checks with preallocated state; ``check`` returns the command to write."""

    def __init__(self, limits: SupervisorLimits, stroke_m: tuple[float, float], peak_force_n: float,
                 period_s: float):
        self.lim = limits
        self.lo = stroke_m[0] + limits.soft_margin_m
        self.hi = stroke_m[1] - limits.soft_margin_m
        self.peak = float(peak_force_n)
        self.period_s = period_s
        self._prev_counts = np.zeros(6, dtype=np.int64)
        self._frozen_since = np.empty(6)
        self._sat_limit_ticks = max(1, int(round(limits.saturation_s / period_s)))
        self._out = np.zeros(3)
        self._last_misses = 0
        self.breaches = 0
        self.reset()

    @property
    def state_name(self) -> str:
        if self.code == OK:
            return "ok"
        return f"quick stop: {REASONS[self.code]} (leg {self.leg + 1}, {self.value:.4g})" if self.leg >= 0 else \
            f"quick stop: {REASONS[self.code]} ({self.value:.4g})"

    def reset(self, loop=None) -> None:
        """Clear a breach and the checks' memory (``servo_loop.rearm``: the drive is enabled again)."""
        self.code = OK
        self.leg = -1
        self.value = 0.0
        self.t_breach = None
        self._primed = False
        self._frozen_since[:] = np.nan
        self._sat_ticks = 0  # consecutive ticks whose previous command the drive clipped
        self._stopping = False
        if loop is not None:
            self._last_misses = loop.stats.deadline_misses

    def describe(self) -> dict:
        return {"code": self.code, "reason": REASONS[self.code], "leg": self.leg + 1 if self.leg >= 0 else None,
                "value": self.value, "t_s": self.t_breach}

    def _breach(self, loop, code: int, leg: int, value: float, t_s: float, wake: int) -> None:
        if self.code != OK:
            return
        self.code, self.leg, self.value, self.t_breach = code, leg, float(value), t_s
        self.breaches += 1
        if loop.drive.state == DriveState.OPERATION_ENABLED:
            # hand the drive a sane holding force first (the gravity load of the dynamics in use):
            # its quick-stop loop starts from the last command, which may be the faulty one
            loop.drive.write(loop.dyn.G, wake)
            loop.drive.quick_stop(wake)
        self._stopping = True

    def check(self, loop, k: int, wake: int, u: np.ndarray) -> np.ndarray:
        """Run the checks; on a breach command the quick stop (the drive then ignores ``u``)."""
        if self._stopping:
            if loop.drive.state in (DriveState.SWITCH_ON_DISABLED, DriveState.FAULT):
                rearm = loop.rearm
                if rearm is not None and rearm.active:
                    return u  # holding or enabling again (servo_loop.rearm)
                if rearm is not None and rearm.allowed():
                    rearm.begin((wake - loop.t0_ns) * 1e-9, self.t_breach, self.describe())
                    return u
                loop.stop_requested = True
                loop.stats.stopped_reason = f"supervisor: {self.state_name}"
            return u
        if not self.lim.enabled:
            return u
        L = self.lim
        t_s = (wake - loop.t0_ns) * 1e-9
        drive = loop.drive
        if drive.state in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE):
            self._breach(loop, 1, -1, float(drive.fault_code), t_s, wake)
            return u
        misses = loop.stats.deadline_misses - self._last_misses
        self._last_misses = loop.stats.deadline_misses
        if misses > L.max_consecutive_misses:
            self._breach(loop, 2, -1, misses, t_s, wake)
            return u
        s = loop.sample
        if leg_checks(s.counts, self._prev_counts, self._primed, s.position_m, loop.vel.v, loop.l_d, loop.ld_d, u,
                      drive.metres_per_count, max(loop.vel_dt_s, self.period_s), t_s, self.lo, self.hi,
                      L.max_leg_speed_mps, L.max_tracking_error_m, L.frozen_encoder_s, L.frozen_min_rate_mps,
                      self._frozen_since, self._out):
            self._breach(loop, int(self._out[0]), int(self._out[1]), float(self._out[2]), t_s, wake)
            return u
        self._primed = True
        # Counted in ticks, not wall time: after a stall of the machine the controller catches up
        # with a burst of large commands, and the stall itself (one held command) is not sustained
        # control effort. Measured in a soak: a 76 ms stall with one clipped command before and
        # after it read as 80 ms of saturation.
        if loop.last_write_status & _LIMITED:  # the drive clipped the previous command
            self._sat_ticks += 1
            if self._sat_ticks > self._sat_limit_ticks:
                self._breach(loop, 8, int(np.argmax(np.abs(u))), float(np.abs(u).max()), t_s, wake)
                return u
        else:
            self._sat_ticks = 0
        age_ms = (s.sample_time_ns - loop.dyn.state_sample_time_ns) * 1e-6
        if age_ms > L.max_snapshot_age_ms:
            self._breach(loop, 9, -1, age_ms, t_s, wake)
        return u
