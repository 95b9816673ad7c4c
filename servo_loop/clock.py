"""The clock seam of the servo loop: virtual time for ``spm simulate``, the real clock for ``spm servo``.

``sleep_until(deadline_ns)`` returns the wake time. The real clock sleeps to ``spin_us``
before the deadline, then spins on ``time.monotonic_ns`` (CLOCK_MONOTONIC, the clock zenoh
timestamps and the dynamics server share on one host); the virtual clock jumps, and can be
told to stall (a test of how the loop survives a stalled machine).
"""

from __future__ import annotations

import os
import time
from abc import ABC, abstractmethod


class Clock(ABC):
    """The loop's time seam: ``now_ns``, ``sleep_until`` an absolute deadline, and when a tick's write happens."""

    realtime: bool  # True: CLOCK_MONOTONIC, the loop's work takes real time; False: virtual time

    @abstractmethod
    def now_ns(self) -> int:
        """The current time (ns)."""

    @abstractmethod
    def sleep_until(self, deadline_ns: int) -> int:
        """Wait until ``deadline_ns`` (or later: a stall); returns the wake-up time (ns)."""

    @abstractmethod
    def write_time_ns(self, k: int, wake_ns: int) -> int:
        """The time at which tick ``k``, woken at ``wake_ns``, writes the drive (ns)."""


class VirtualClock(Clock):
    """Deterministic time: ``sleep_until`` returns the deadline (plus any injected stall)."""

    realtime = False

    def __init__(self, start_ns: int = 0):
        self._t = int(start_ns)
        self._stalls: list[tuple[int, int]] = []  # (at_ns, duration_ns), sorted
        self.write_delays: dict[int, int] = {}  # deadline index -> ns from the wake to the drive write

    def write_delay_ns(self, k: int) -> int:
        """How long after its wake-up tick ``k`` writes the drive (0 unless replayed from a real run).

        A real tick writes after its read and its compute, and the machine can stall in between
        (the tick overruns); ``experiments.replay`` sets these so the held command lasts as long
        as it did. The clock itself does not advance: the next wake-up is replayed as recorded.
        """
        return self.write_delays.get(k, 0)

    def write_time_ns(self, k: int, wake_ns: int) -> int:
        """In virtual time a tick's work takes no time: it writes at its wake-up (plus a replayed delay)."""
        d = self.write_delays.get(k, 0)
        return wake_ns + d if d else wake_ns

    def now_ns(self) -> int:
        return self._t

    def add_stall(self, at_ns: int, duration_ns: int) -> None:
        """From ``at_ns`` on, the next wake-up comes ``duration_ns`` late."""
        self.add_stalls([(at_ns, duration_ns)])

    def add_stalls(self, stalls) -> None:
        """Many ``(at_ns, duration_ns)`` at once (a replayed trace: one per tick)."""
        self._stalls.extend((int(a), int(d)) for a, d in stalls)
        self._stalls.sort(reverse=True)  # the next one at the end: popped in O(1)

    def sleep_until(self, deadline_ns: int) -> int:
        t = max(self._t, int(deadline_ns))
        while self._stalls and self._stalls[-1][0] <= t:
            _, d = self._stalls.pop()
            t += d
        self._t = t
        return t

    def advance(self, dt_ns: int) -> None:
        self._t += int(dt_ns)


# No sleep at all by default: spin (and yield) the whole period. On the shared VMs this project
# was measured on, a sleep before a tick made that tick's Python several times slower, as if the
# idle vCPU came back with cold caches (the figures and their dates: docs/architecture.md, "What
# this machine taught the design"). Machines without this effect can sleep most of the period:
# ``--spin-us 150`` (and under ``--rt`` it sleeps: see ``servo_loop.rt``).
DEFAULT_SPIN_US = 1e9


class RealClock(Clock):
    """CLOCK_MONOTONIC with sleep-then-spin waits on absolute deadlines.

    ``spin_us``: how long before the deadline the sleep ends and the spin begins. While
    spinning, ``yield_spin`` calls ``sched_yield`` so that other threads (zenoh's) can run on
    this core without it going idle.
    """

    realtime = True

    def __init__(self, spin_us: float = DEFAULT_SPIN_US, yield_spin: bool | None = None):
        self.spin_ns = int(spin_us * 1000)
        if yield_spin is None:
            yield_spin = os.environ.get("SPM_SPIN_YIELD", "1") != "0"
        self.yield_spin = yield_spin

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def write_time_ns(self, k: int, wake_ns: int) -> int:
        """The write happens now, after the tick's read and update took real time."""
        return time.monotonic_ns()

    def sleep_until(self, deadline_ns: int) -> int:
        now = time.monotonic_ns()
        ahead = deadline_ns - self.spin_ns - now
        if ahead > 0:
            time.sleep(ahead * 1e-9)
        y = os.sched_yield if self.yield_spin else None
        while True:
            now = time.monotonic_ns()
            if now >= deadline_ns:
                return now
            if y is not None:
                y()
