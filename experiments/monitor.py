"""``spm monitor``: watch a running system's telemetry live in the terminal.

Connects its own zenoh session to the endpoints of a run (``launch.json`` in the run
directory, or ``--connect`` and ``--namespace``), subscribes to the servo's decimated telemetry
(~100 Hz) and shows loop timing, staleness, tracking errors, ``s`` against the boundary layer
and the drive state, refreshed in place; ``--json`` instead collects for ``--duration`` seconds
and prints one summary object.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from servo_loop.drive import DriveState
from spm_model import OptionError


def endpoints_of(run_dir: Path) -> tuple[list, str]:
    p = Path(run_dir) / "launch.json"
    if not p.is_file():
        raise OptionError("--run-dir", str(run_dir), "must hold the launch.json of a running spm launch")
    d = json.loads(p.read_text())
    eps = [e for v in (d.get("endpoints") or {}).values() for e in v]
    if not eps:
        raise OptionError("--run-dir", str(run_dir), "launch.json names no endpoints yet (still starting?)")
    return eps, d["namespace"]


def line(m) -> str:
    bar = "".join("#" if abs(v) > m.s0 else ("+" if abs(v) > 0.5 * m.s0 else ".") for v in m.s)
    e = m.pose_error
    return (f"t {m.t_s:7.3f} s  {m.controller:12s} drive {DriveState(m.drive_state).name:18s} "
            f"dyn {m.dynamics_status:8s} stale {m.staleness_ms:6.2f} ms  period p99 {m.period_us[1]:7.1f} us  "
            f"wake p99 {m.wake_latency_us[1]:7.1f} us  misses {m.deadline_misses:5d}  "
            f"err mm {e[0]:+6.2f} {e[1]:+6.2f} {e[2]:+6.2f}  s/s0 [{bar}] max {np.abs(m.s).max() / m.s0:4.2f}  "
            f"sup {m.supervisor}")


def monitor(endpoints, namespace, duration_s: float | None, as_json: bool, out=sys.stdout,
            auth_file: str | None = None) -> dict:
    import zenoh

    from protocol.codec import DecodeError, decode_telemetry
    from protocol.keys import Keys
    from protocol.zenoh_config import open_session, secure_settings

    n = bad = 0
    last = None
    t0 = time.monotonic()
    max_s = 0.0
    settings = secure_settings(auth_file, role="monitor", namespace=namespace, listen=(), connect=tuple(endpoints))
    with open_session(settings) as s, \
            s.declare_subscriber(Keys(namespace).telemetry, zenoh.handlers.FifoChannel(1024)) as sub:
        try:
            while duration_s is None or time.monotonic() - t0 < duration_s:
                smp = sub.try_recv()
                if smp is None:
                    time.sleep(0.01)
                    continue
                try:
                    m = decode_telemetry(smp.payload.to_bytes())
                except DecodeError:
                    bad += 1
                    continue
                n += 1
                last = m
                max_s = max(max_s, float(np.abs(m.s).max()))
                if not as_json and n % 5 == 0:
                    out.write("\r" + line(m))
                    out.flush()
        except KeyboardInterrupt:
            pass
    if not as_json:
        out.write("\n")
    res = {"messages": n, "undecodable": bad, "max_abs_s": max_s}
    if last is not None:
        res.update({"t_s": last.t_s, "ticks": last.ticks, "deadline_misses": last.deadline_misses,
                    "staleness_ms": last.staleness_ms, "dynamics_status": last.dynamics_status,
                    "drive_state": DriveState(last.drive_state).name, "period_us": last.period_us.tolist(),
                    "wake_latency_us": last.wake_latency_us.tolist(), "rejected": last.rejected,
                    "supervisor": last.supervisor})
    return res
