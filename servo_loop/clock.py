"""The clock seam of the servo loop: virtual time for ``spm simulate``, the real clock for ``spm servo``.

``sleep_until(deadline_ns)`` returns the wake time. The real clock sleeps to ``spin_us``
before the deadline, then spins on ``time.monotonic_ns`` (CLOCK_MONOTONIC, the clock zenoh
timestamps and the dynamics server share on one host); the virtual clock jumps, and can be
told to stall (a test of how the loop survives a stalled machine).
"""

from __future__ import annotations

import os
import time


class VirtualClock:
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


# Measured on this VM (``spm bench``): any sleep before a tick makes that tick's Python code
# 4-5x slower (read 64 us instead of 14, the whole tick 110 us instead of 29), as if the idle
# vCPU came back with cold caches. Spinning the whole period (yielding to other threads) keeps
# the tick at ~30-50 us, at the price of one busy core. Machines without this effect can
# sleep most of the period: ``--spin-us 150`` (and under ``--rt`` it sleeps: see ``servo_loop.rt``).
DEFAULT_SPIN_US = 1e9  # no sleep at all: spin (and yield) the whole period


class RealClock:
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

    @staticmethod
    def now_ns() -> int:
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
