"""Whether this machine, now, runs slow enough that a CANopen system test's timing failure is the machine's.

The CANopen path is Python threads on both sides of the bus (python-can, canopen): the master's
tick costs ~170-200 us of a 1 ms period here at this VM's usual speed, and its drive node and
receive thread need the rest of the two cores. The same VM sometimes runs about 1.6-1.8x slower
for tens of minutes (16 December 2026, 22:04-22:35: `spm bench --only model` ik 2.2-2.5 us against
1.37-1.46 us): the master's tick then took 470-920 us at the median, 6-36% of the deadlines were
missed, and no CANopen run was on time, while every other system test passed.

So a CANopen system test that has failed on this machine's timing (every repeat spoiled, or the
conformance suite failing) measures the machine with kernels that have nothing to do with the
fieldbus (``spm bench --only model``: IK, FK, dynamics, on each CPU, against this machine's
figures of 16 December at its usual speed): the slowness was one vCPU's. At ``SLOWDOWN_SKIP`` or more, the test is skipped with the
figures: visible in the summary, never a pass. Below it the failure stands, so a CANopen change
that slows the master fails on a machine running at its usual speed.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

import pytest

#: ``spm bench --only model`` on this VM at its usual speed (16 December 2026, 20:54, load < 2), us
REFERENCE_US = {"ik_us": 1.37, "fk_warm_us": 3.47, "dynamics_us": 5.51}
#: the median ratio to REFERENCE_US at which the machine is too slow for the 1 ms CANopen cycle: its usual
#: speed measured 0.95-1.11 today, the slow spells 1.55-1.82
SLOWDOWN_SKIP = 1.4


def tick_figures(run_dir: Path) -> dict | None:
    """``{"tick_p50_us", "misses", "ticks"}`` of a run directory's servo.json, or None without one."""
    try:
        sj = json.loads((Path(run_dir) / "servo.json").read_text())
        return {"tick_p50_us": float(sj["tick_compute_us"]["p50"]), "misses": int(sj["deadline_misses"]),
                "ticks": int(sj["ticks"])}
    except (OSError, ValueError, KeyError, TypeError):
        return None


def slowdown(bench: dict) -> float:
    """The median of the model kernels' times over ``REFERENCE_US`` (1.0: this machine at its usual speed)."""
    return statistics.median(float(bench[k]) / v for k, v in REFERENCE_US.items())


def measure_slowdown() -> tuple[float, dict]:
    """``spm bench --only model --json`` now on each CPU this process may use, pinned there (a few seconds each):
    ``(slowdown of the slowest CPU, its bench with "cpu" and every CPU's "slowdowns")``.

    Per CPU, because the slowness is a CPU's: on 16 December one vCPU measured 1.54-1.65x while the
    other measured 1.09-1.10x, minute after minute, and a CANopen launch needs both (the drive node
    on one, the servo loop on the other).
    """
    worst, per_cpu = None, {}
    for cpu in sorted(os.sched_getaffinity(0)):
        r = subprocess.run([sys.executable, "-m", "spm_cli.main", "bench", "--only", "model", "--json"],
                           capture_output=True, text=True, timeout=300,
                           preexec_fn=lambda c=cpu: os.sched_setaffinity(0, {c}))
        bench = json.loads(r.stdout)
        per_cpu[cpu] = slowdown(bench)
        if worst is None or per_cpu[cpu] > worst[0]:
            worst = (per_cpu[cpu], {**bench, "cpu": cpu})
    worst[1]["slowdowns"] = {c: round(v, 2) for c, v in per_cpu.items()}
    return worst


def _describe(figures: list) -> str:
    return "; ".join(f"tick p50 {f['tick_p50_us']:.0f} us, {f['misses']} of {f['ticks']} deadlines missed"
                     for f in figures if f is not None) or "no tick figures"


def skip_if_too_slow(figures: list, what: str, measured: tuple[float, dict] | None = None) -> str:
    """Skip, with the figures, when the machine now runs ``SLOWDOWN_SKIP`` times slower or more; else return
    a line saying how fast it measured (for the failure's message).

    ``figures``: the failed runs' ``tick_figures`` (for the message); ``measured``: a
    ``measure_slowdown()`` result, taken now if None.
    """
    ratio, bench = measured if measured is not None else measure_slowdown()
    if ratio >= SLOWDOWN_SKIP:
        kernels = ", ".join(f"{k} {bench[k]:.2f}" for k in REFERENCE_US)
        where = f" on CPU {bench['cpu']} (per CPU: {bench.get('slowdowns')})" if "cpu" in bench else ""
        pytest.skip(f"{what}: this machine runs {ratio:.2f}x slower than its usual speed now{where} (spm bench "
                    f"--only model: {kernels} us), too slow for the 1 ms CANopen cycle (the failed runs: "
                    f"{_describe(figures)}); not a verdict on the code")
    return (f"(the machine measured right after: {ratio:.2f}x its usual speed at worst, per CPU "
            f"{bench.get('slowdowns', '-')}; below {SLOWDOWN_SKIP}x the failure stands)")


def retry_or_skip(base: Path, run_once_in, what: str):
    """``retry_spoiled_in``; when every attempt was spoiled, skip if the machine measures too slow now."""
    from tests.support.processes import retry_spoiled_in

    try:
        return retry_spoiled_in(base, run_once_in)
    except pytest.fail.Exception:
        note = skip_if_too_slow([tick_figures(r) for r in sorted(Path(base).glob("attempt*/run"))], what)
        sys.stderr.write(f"{what}: {note}\n")
        raise
