"""Opt-in real-time settings of the servo process (``--rt``): never applied by default.

SCHED_FIFO at a priority, CPU affinity, ``mlockall`` (no page faults once running), and a
frozen, disabled garbage collector (no collection pauses inside the loop). Each setting
reports whether it took effect; a VM or a container may refuse some (this does not stop the
run, the summary says what was applied).

The wait before each deadline (``spin_us``) belongs here too, because the right value depends
on the scheduling class. Without ``--rt`` the loop spins the whole period, yielding
(``servo_loop.clock``: on the VMs measured, docs/architecture.md, a sleep slows the next tick). Under
SCHED_FIFO a whole-period spin is wrong twice over: ``sched_yield`` yields only to real-time
threads of the same priority, so zenoh's ordinary threads on that CPU starve, and once the
real-time tasks of a CPU have used ``/proc/sys/kernel/sched_rt_runtime_us`` (950 ms) of a
second the kernel throttles them for the rest of it, a 50 ms stall every second. With
``--rt`` the loop therefore sleeps until ``RT_SPIN_US`` before each deadline.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
from dataclasses import dataclass

from spm_model import OptionError

from . import options as run_limits

from .clock import DEFAULT_SPIN_US as FULL_PERIOD_SPIN_US  # no sleep: spin (and yield) the whole period

MCL_CURRENT, MCL_FUTURE = 1, 2
RT_SPIN_US = 300.0  # spin before each deadline under SCHED_FIFO (the rest of the period sleeps)


@dataclass(frozen=True)
class RtSettings:
    enabled: bool = False
    priority: int = 80  # SCHED_FIFO priority, 1..99
    cpus: tuple = ()  # CPU affinity; empty: leave as is
    lock_memory: bool = True
    freeze_gc: bool = True
    spin_us: float | None = None  # spin before each deadline (us); None: whole period, RT_SPIN_US with --rt

    def __post_init__(self):
        if self.spin_us is not None:  # 1000 us or more: spin the whole 1 ms period
            run_limits.check("--spin-us", self.spin_us)
        run_limits.check("--rt-priority", self.priority)
        n = os.cpu_count() or 1
        for c in self.cpus:
            if not (isinstance(c, int) and 0 <= c < n):
                raise OptionError("--rt-cpus", self.cpus, f"must be CPU numbers in 0..{n - 1}")


def effective_spin_us(s: RtSettings) -> float:
    """The spin before each deadline (us) that the servo's clock uses under these settings."""
    if s.spin_us is not None:
        return float(s.spin_us)
    return RT_SPIN_US if s.enabled else FULL_PERIOD_SPIN_US


def apply_rt(s: RtSettings) -> dict:
    """Apply what ``s`` asks for; returns ``{setting: "ok" | "error: ..."}``."""
    out = {}
    if not s.enabled:
        return {"enabled": False}
    out["enabled"] = True
    if s.cpus:
        try:
            os.sched_setaffinity(0, set(s.cpus))
            out["affinity"] = "ok"
        except OSError as e:
            out["affinity"] = f"error: {e}"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(s.priority))
        out["sched_fifo"] = "ok"
    except (OSError, AttributeError) as e:
        out["sched_fifo"] = f"error: {e}"
    if s.lock_memory:
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
                out["mlockall"] = f"error: errno {ctypes.get_errno()}"
            else:
                out["mlockall"] = "ok"
        except OSError as e:
            out["mlockall"] = f"error: {e}"
    if s.freeze_gc:
        gc.collect()
        gc.freeze()
        gc.disable()
        out["gc"] = "frozen and disabled"
    return out


def release_rt(s: RtSettings) -> None:
    """Back to normal scheduling and garbage collection after the loop (before writing results)."""
    if not s.enabled:
        return
    if s.freeze_gc:
        gc.enable()
        gc.unfreeze()
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass
