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

Like the supervisor, the policy only decides: ``step`` returns a :class:`RearmAction` and the
loop does it (resets the drive's fault and enables it, or resumes: shifts the command, resets
the controller and the supervisor, or ends the run).

This exists because this shared VM stalls for 100-170 ms every minute or two, and each such
stall is, correctly, a breach for a platform moving at speed: a soak must be able to survive
its environment to measure memory, misses and losses over minutes. A real installation
would re-arm only on an operator's command.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

from spm_model import OptionError

from .drive import DriveState

IDLE, HOLDING, ENABLING = 0, 1, 2


class RearmAction(IntEnum):
    """What the loop must do this tick for the re-arm policy."""

    NONE = 0  # nothing (holding at rest, or waiting for the drive to report enabled)
    ENABLE = 1  # reset the drive's fault if it has one, then enable it; report a refusal with ``refused``
    RESUME = 2  # the drive is enabled: shift the command by ``time_lost_s``, reset controller and supervisor
    GIVE_UP = 3  # end the run with ``reason``


@dataclass(frozen=True)
class RearmPolicy:
    hold_s: float = 1.0  # at rest, brakes on, before enabling again
    max_rearms: int = 100
    enable_timeout_s: float = 1.0

    def __post_init__(self):
        for f in ("hold_s", "enable_timeout_s"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise OptionError(f"rearm.{f}", v, "must be a number of seconds > 0")
        if isinstance(self.max_rearms, bool) or not (isinstance(self.max_rearms, int) and self.max_rearms >= 1):
            raise OptionError("rearm.max_rearms", self.max_rearms, "must be an integer >= 1")


class Rearm:
    """The re-arm state machine; the loop calls ``step`` every tick while ``active`` and does what it returns."""

    def __init__(self, policy: RearmPolicy):
        self.policy = policy
        self.phase = IDLE
        self.count = 0
        self.history: list[dict] = []
        self.time_lost_s = 0.0  # with RESUME: how far the command is shifted (s)
        self.reason = ""  # with GIVE_UP: why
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

    def step(self, t_s: float, drive_state: DriveState) -> RearmAction:
        if self.phase == HOLDING:
            if t_s - self._since_s < self.policy.hold_s:
                return RearmAction.NONE
            self.phase = ENABLING
            self._since_s = t_s
            return RearmAction.ENABLE
        if self.phase == ENABLING:
            if drive_state == DriveState.OPERATION_ENABLED:
                # resume the command from the breach: shift it by the time lost since
                self.time_lost_s = t_s - self._t_breach_s
                self.count += 1
                self.history[-1]["resumed_s"] = t_s
                self.phase = IDLE
                return RearmAction.RESUME
            if t_s - self._since_s > self.policy.enable_timeout_s:
                return self._give_up(f"the drive did not enable (state {drive_state.name})")
        return RearmAction.NONE

    def refused(self) -> RearmAction:
        """The drive refused to leave its fault state when told to enable: give up."""
        return self._give_up("the drive refused to leave its fault state")

    def _give_up(self, why: str) -> RearmAction:
        self.phase = IDLE
        self.reason = f"re-arm failed: {why}"
        return RearmAction.GIVE_UP
