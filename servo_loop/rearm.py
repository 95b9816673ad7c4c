"""Re-arming after a supervisor stop, for endurance runs (``spm soak``): never on by default.

A supervisor breach ends a normal run once the drive is disabled. With a ``Rearm`` policy the
loop instead keeps ticking with the drive disabled (brakes on) for ``hold_s``, then resets a
latched fault, enables the drive again and resumes the command *from the breach time*: the
desired trajectory is shifted by the time lost, so it restarts where the platform was
stopped (within its quick-stop distance), not where the command has got to since. The
controller starts afresh, its reaching-phase alleviation armed at the resume tick (``s = 0``,
the small remaining error taken back smoothly); the supervisor's limits apply again. Each
re-arm is counted and its breach kept (``history``); after ``max_rearms`` the run ends as a
normal one would.

This exists because this shared VM stalls for 100-170 ms every minute or two, and each such
stall is, correctly, a breach for a platform moving at speed: a soak must be able to survive
its environment to measure memory, misses and losses over minutes. A real installation
would re-arm only on an operator's command.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from spm_model import ParameterError

from .drive import DriveState, Status

IDLE, HOLDING, ENABLING = 0, 1, 2


@dataclass(frozen=True)
class RearmPolicy:
    hold_s: float = 1.0  # at rest, brakes on, before enabling again
    max_rearms: int = 100
    enable_timeout_s: float = 1.0

    def __post_init__(self):
        for f in ("hold_s", "enable_timeout_s"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise ParameterError(f"rearm.{f}", v, "must be a number of seconds > 0")
        if isinstance(self.max_rearms, bool) or not (isinstance(self.max_rearms, int) and self.max_rearms >= 1):
            raise ParameterError("rearm.max_rearms", self.max_rearms, "must be an integer >= 1")


class Rearm:
    """The re-arm state machine; ``step`` is called by the loop every tick while ``active``."""

    def __init__(self, policy: RearmPolicy):
        self.policy = policy
        self.phase = IDLE
        self.count = 0
        self.history: list[dict] = []
        self._since_s = 0.0
        self._t_breach_s = 0.0

    @property
    def active(self) -> bool:
        return self.phase != IDLE

    def allowed(self) -> bool:
        return self.count < self.policy.max_rearms

    def begin(self, t_s: float, t_breach_s: float, breach: dict) -> None:
        """The drive is disabled after a breach at ``t_breach_s``: hold, then re-enable."""
        self.phase = HOLDING
        self._since_s = t_s
        self._t_breach_s = t_breach_s
        self.history.append({**breach, "stopped_s": t_s})

    def step(self, loop, t_s: float, wake: int) -> None:
        drive = loop.drive
        if self.phase == HOLDING:
            if t_s - self._since_s < self.policy.hold_s:
                return
            if drive.state == DriveState.FAULT:
                drive.fault_reset(wake)
            st = drive.enable(wake)
            if st & Status.REFUSED and drive.state == DriveState.FAULT:
                self._give_up(loop, "the drive refused to leave its fault state")
                return
            self.phase = ENABLING
            self._since_s = t_s
        elif self.phase == ENABLING:
            if drive.state == DriveState.OPERATION_ENABLED:
                # resume the command from the breach: shift it by the time lost since
                loop.t_offset_s += t_s - self._t_breach_s
                loop.ctl.reset()
                loop.supervisor.reset(loop)
                self.count += 1
                self.history[-1]["resumed_s"] = t_s
                self.phase = IDLE
            elif t_s - self._since_s > self.policy.enable_timeout_s:
                self._give_up(loop, f"the drive did not enable (state {drive.state.name})")

    def _give_up(self, loop, why: str) -> None:
        self.phase = IDLE
        loop.stop_requested = True
        loop.stats.stopped_reason = f"re-arm failed: {why}"
