"""``spm soak --minutes N``: the two-process system run continuously, watched for leaks and drift.

The looping ``aggressive`` trajectory at 0.6 Hz (periodic, so it can run for hours) on the real
processes, with the per-tick record kept one tick in ten. During the run the launcher samples
each process's resident memory (``VmRSS``) every ``sample_s``; afterwards the record gives the
deadline misses per minute (and their trend), and the counters of both processes account for
every snapshot: published by the server, arrived at the servo, accepted, rejected with a reason,
superseded in the ring, or lost in transport.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from servo_loop.record import load_record

from .launch import LaunchOptions, launch


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def soak(minutes: float, out_dir: Path | None = None, controller: str = "enhanced", trajectory: str = "aggressive:0.6",
         sample_s: float = 10.0, disturbance: str = "none", rearm: bool = True, log=lambda s: None) -> dict:
    """Run the soak and return its report (see the module docstring; ``completed`` is False when
    the servo stopped before ``minutes``). With ``rearm`` (the default) a supervisor stop is
    followed by a re-arm (``servo_loop.rearm``): every one is listed under ``rearms``."""
    duration = float(minutes) * 60.0
    series: dict[str, list] = {"t_s": [], "servo": [], "dynamics_server": []}
    t_start = {"t": None}
    last = {"t": -1e9}

    def watch(pids):
        now = time.monotonic()
        if t_start["t"] is None:
            t_start["t"] = now
        if now - last["t"] >= sample_s:
            last["t"] = now
            series["t_s"].append(now - t_start["t"])
            for role in ("servo", "dynamics_server"):
                series[role].append(rss_mb(pids[role]))

    opts = LaunchOptions(controller=controller, trajectory=trajectory, disturbance=disturbance, duration_s=duration,
                         plots=False, rearm=rearm,
                         record_every=10, out_dir=str(out_dir) if out_dir else None)
    s = launch(opts, log=log, watch=watch)
    run = Path(s["run_dir"])
    c = load_record(run)
    minute = (c["t_s"] // 60).astype(int)
    missed = c["missed_total"]
    per_min = []
    for m in range(int(minute.max()) + 1 if minute.size else 0):
        sel = missed[minute == m]
        if sel.size:
            prev = missed[minute == m - 1][-1] if m > 0 and np.any(minute == m - 1) else 0.0
            per_min.append(float(sel[-1] - prev))
    slope = float(np.polyfit(np.arange(len(per_min)), per_min, 1)[0]) if len(per_min) >= 3 else None
    # Missed deadlines count this machine's stalls as much as the software. What the software
    # alone does is its own cost per tick: its median per minute, and that median's trend.
    comp_min = [float(np.median(c["compute_us"][minute == m])) for m in range(len(per_min))
                if np.any(minute == m)]
    comp_slope = float(np.polyfit(np.arange(len(comp_min)), comp_min, 1)[0]) if len(comp_min) >= 3 else None
    import json

    servo = json.loads((run / "servo.json").read_text())
    server = json.loads((run / "dynamics_server.json").read_text())
    link = servo["link"]
    from .launch import REJECT_KEYS

    rejected = {k: v for k, v in link.items() if k in REJECT_KEYS and v}
    published = server["published"]

    settle_s = min(30.0, duration / 4)  # the first seconds free start-up garbage (measured: -4 MB)

    def growth(role):
        v = [x for t, x in zip(series["t_s"], series[role]) if x is not None and t >= settle_s]
        # from the first sample after the run has settled to the last
        return {"start_mb": v[0] if v else None, "end_mb": v[-1] if v else None,
                "growth_mb": (v[-1] - v[0]) if len(v) >= 2 else None, "from_s": settle_s}

    ran_s = float(c["t_s"][-1]) if c["t_s"].size else 0.0
    # the record keeps one tick in ten: the last kept row is within 10 ms of the end
    sup = s.get("supervisor") or {}
    completed = sup.get("reason", "ok") == "ok" and ran_s >= duration - 0.05
    half = len(per_min) // 2
    return {
        "minutes": minutes,
        "ran_minutes": ran_s / 60.0,
        "completed": completed,
        "disturbance": disturbance,
        "run_dir": str(run),
        "exit_codes": s["exit_codes"],
        "left_running": s.get("left_running"),
        "supervisor": s.get("supervisor"),
        "rearms": s.get("rearms"),
        "rss": {role: growth(role) for role in ("servo", "dynamics_server")},
        "rss_series_mb": series,
        "deadline_misses_per_minute": per_min,
        "misses_trend_per_minute2": slope,
        "tick_compute_us_p50_per_minute": comp_min,
        "tick_compute_trend_us_per_minute": comp_slope,
        "misses_first_half_mean": float(np.mean(per_min[:half])) if half else None,
        "misses_second_half_mean": float(np.mean(per_min[half:])) if half else None,
        "stalls": s.get("stalls"),
        "snapshots": {
            "published": published,
            "arrived": link["arrived"],
            "accepted": link["accepted"],
            "rejected": rejected,
            "superseded": link["superseded"],
            "lost_in_transport": max(0, published - link["arrived"]),
            "accounted": link["arrived"] == link["accepted"] + sum(rejected.values()) + link["superseded"],
        },
        "rms_error": s.get("rms_error"),
        "staleness_ms": s.get("staleness_ms"),
        "loop": s.get("loop"),
    }
