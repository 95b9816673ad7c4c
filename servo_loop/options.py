"""The limits of every run option, in one table that every place validating or parsing them reads; the drive names.

``RunConfig``, ``LoopOptions``, the servo and launcher configurations and the ``spm`` command
line all check a run option against the same :data:`LIMITS` entry, so an option has one limit
and one error message wherever it is given (``--duration 0`` on the command line, or
``"duration_s": 0`` in a ``servo_config.json``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from spm_model.argcheck import integer, interval_text, real

__all__ = ["Limit", "LIMITS", "RUN_DURATION_MAX_S", "check", "DRIVES", "DEFAULT_DRIVE"]

#: The drives known by name to ``--drive`` (their factories); anything else must be ``module:callable``.
#: ``canopen``: the CiA 402 master over CANopen (real time; ``spm launch`` starts its drive node);
#: ``canopen-sim``: its deterministic twin, the simulated drive behind the fieldbus's timing (``spm simulate``).
DRIVES = {"simulated": "hil.factory:make_drive", "canopen": "servo_loop.fieldbus.canopen_drive:make_drive",
          "canopen-sim": "hil.canopen_sim:make_drive"}
DEFAULT_DRIVE = "simulated"

RUN_DURATION_MAX_S = 86400.0  # a day: the longest soak (spm soak --minutes 1440)


@dataclass(frozen=True)
class Limit:
    """An interval a numeric option must lie in, and how its error message words it."""

    lo: float | None
    hi: float | None
    lo_open: bool = False
    hi_open: bool = False
    unit: str = ""
    what: str = "a number"
    integer: bool = False
    allow_inf: bool = False  # +inf means "never" (fallback_after_ms)

    def check(self, name: str, value):
        """``value`` as ``int`` or ``float`` if allowed; else ``OptionError(name, value, ...)``."""
        if self.integer:
            return integer(name, value, None if self.lo is None else int(self.lo),
                           None if self.hi is None else int(self.hi), unit=self.unit)
        return real(name, value, self.lo, self.hi, lo_open=self.lo_open, hi_open=self.hi_open, unit=self.unit,
                    what=self.what, allow_inf=self.allow_inf)

    @property
    def text(self) -> str:
        """The interval as the messages write it (``"(0, 86400] s"``)."""
        return interval_text(self.lo, self.hi, self.lo_open, self.hi_open, self.unit)

    def bounds(self) -> dict:
        """``{"lo", "hi", "lo_open", "integer"}``: what the command line's number parsers carry."""
        return {"lo": self.lo, "hi": self.hi if self.hi is not None else math.inf, "lo_open": self.lo_open,
                "integer": self.integer}


#: Every numeric run option, by its command-line name.
LIMITS: dict[str, Limit] = {
    "--duration": Limit(0.0, RUN_DURATION_MAX_S, lo_open=True, unit="s", what="a number of seconds"),
    "--seed": Limit(0, 2 ** 32 - 1, integer=True),
    "--payload-error": Limit(-0.5, 1.0, what="a fraction"),
    "--amplifier-tau": Limit(0.0, 0.1, unit="s", what="a time constant"),
    "--period": Limit(1e-4, 0.1, unit="s", what="a period"),
    "--stale-after": Limit(0.0, None, lo_open=True, unit="ms", what="a number of ms"),
    "--fallback-after": Limit(0.0, None, lo_open=True, unit="ms", what="a number of ms", allow_inf=True),
    "--record-every": Limit(1, 1000, integer=True),
    "--start-timeout": Limit(0.0, 3600.0, lo_open=True, unit="s", what="a number of seconds"),
    "--ready-timeout": Limit(0.0, 3600.0, lo_open=True, unit="s", what="a number of seconds"),
    "--drop-probability": Limit(0.0, 1.0, what="a probability"),
    "--spin-us": Limit(0.0, 1e9, unit="us", what="a number of microseconds"),
    "--rt-priority": Limit(1, 99, integer=True),
    "--minutes": Limit(0.0, RUN_DURATION_MAX_S / 60.0, lo_open=True, unit="min", what="a number of minutes"),
    "--attempts": Limit(1, 10, integer=True),
}


def check(option: str, value, name: str | None = None):
    """Check ``value`` against ``LIMITS[option]``; errors name ``name`` (default the option itself)."""
    return LIMITS[option].check(name or option, value)
