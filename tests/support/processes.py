"""Helpers for tests that start the real servo and dynamics server processes themselves."""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import selectors
import signal
import subprocess
import sys
import time
from pathlib import Path

from experiments import metrics
from servo_loop.process import ServoProcessConfig
from servo_loop.run_setup import RunConfig


class Proc:
    """A child in its own process group; ``event(name)`` waits for one of its JSON stdout lines."""

    def __init__(self, argv, cwd=None, env=None):
        self.p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
                                  cwd=cwd, env=env)
        self.lines: list[dict] = []

    def event(self, name: str, timeout_s: float = 120.0) -> dict:
        sel = selectors.DefaultSelector()
        sel.register(self.p.stdout, selectors.EVENT_READ)
        end = time.monotonic() + timeout_s
        for d in self.lines:
            if d.get("event") == name:
                return d
        while time.monotonic() < end:
            if not sel.select(timeout=0.2):
                if self.p.poll() is not None:
                    break
                continue
            raw = self.p.stdout.readline()
            if not raw:
                break
            try:
                d = json.loads(raw)
            except ValueError:
                continue
            self.lines.append(d)
            if d.get("event") == name:
                return d
        raise AssertionError(f"no {name!r} event; stderr: {self.p.stderr.read().decode()[-2000:]}")

    def kill(self, sig=signal.SIGKILL) -> None:
        try:
            os.killpg(self.p.pid, sig)
        except ProcessLookupError:
            pass

    def close(self) -> int | None:
        if self.p.poll() is None:
            self.kill(signal.SIGTERM)
            try:
                self.p.wait(10)
            except subprocess.TimeoutExpired:
                self.kill(signal.SIGKILL)
                self.p.wait(5)
        self.kill(signal.SIGKILL)
        return self.p.returncode


def server(namespace: str, *extra: str) -> Proc:
    """A dynamics server; without ``--auth-file`` in ``extra``, explicitly without credentials (``--no-auth``)."""
    auth = [] if "--auth-file" in extra else ["--no-auth"]
    return Proc([sys.executable, "-m", "dynamics_server", "--namespace", namespace, *auth, *extra])


def servo(run_dir: Path, namespace: str, connect: list, duration_s: float, **cfg) -> Proc:
    """A servo (autostart unless told); without ``auth_file`` in ``cfg``, explicitly without credentials."""
    run_dir.mkdir(parents=True, exist_ok=True)
    if cfg.get("auth_file") is None:
        cfg["no_auth"] = True
    run = dataclasses.asdict(RunConfig(duration_s=duration_s, **cfg.pop("run", {})))
    c = ServoProcessConfig(run=run, namespace=namespace, **{"autostart": True, **cfg})
    (run_dir / "servo_config.json").write_text(c.to_json())
    argv = [sys.executable, "-m", "servo_loop", "--run-dir", str(run_dir)]
    for ep in connect:
        argv += ["--connect", ep]
    return Proc(argv)


def send_control(endpoints, namespace: str, run_id: int, command: str, reason: str = "test",
                 auth_file=None, role: str = "launcher") -> None:
    """Publish a ``RunControl`` to a running system from a session of the test's own (``role``'s credentials)."""
    import zenoh

    from protocol.codec import encode
    from protocol.keys import Keys
    from protocol.messages import RunControl
    from protocol.zenoh_config import open_session, secure_settings

    s = open_session(secure_settings(auth_file, role=role if auth_file else None, listen=(), connect=tuple(endpoints),
                                     require_connect=True, connect_timeout_ms=20_000))
    try:
        pub = s.declare_publisher(Keys(namespace).control, congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(0.3)
        for _ in range(3):
            pub.put(encode(RunControl(run_id, command, time.monotonic_ns(), reason)))
            time.sleep(0.02)
    finally:
        s.close()


MAX_STALL_MS = 100.0  # a longer stall can make the supervisor stop the run (the platform drifted)


# A stop that experiments.metrics.stall_before_stop puts after a stall (one of STALL_CAUSED_STOPS
# within STOP_AFTER_STALL_S of a stall of STOP_STALL_MS or more) was the stall's doing: a 55 ms stall at the paper run's start, while the first commands are at the peak
# force (the trajectory starts 2.6 mm above home), flung leg 2 by 11 mm and the saturated braking
# that followed tripped the 50 ms saturation rule 54 ms later (measured, 2026-12-12).
def stall_spoiled(servo_json: dict, max_stall_ms: float = MAX_STALL_MS) -> bool:
    """A real-time run this shared VM spoiled: a stall beyond ``max_stall_ms``, or a stop it caused."""
    st = servo_json.get("stalls") or {}
    sup = servo_json.get("supervisor") or {}
    reason = sup.get("reason", "ok")
    if (st.get("longest_ms") or 0.0) > max_stall_ms or reason in ("consecutive deadline misses", "drive fault"):
        return True
    return metrics.stall_before_stop(sup, st.get("list")) is not None


def retry_spoiled(run_once, attempts: int = 3, max_stall_ms: float = MAX_STALL_MS):
    """Run ``run_once() -> (result, servo_json)`` until a run is not stall-spoiled; fail saying why otherwise."""
    import pytest

    seen = []
    for _ in range(attempts):
        result, sj = run_once()
        if not stall_spoiled(sj, max_stall_ms):
            return result
        seen.append(((sj.get("stalls") or {}).get("longest_ms"), (sj.get("supervisor") or {}).get("reason")))
    pytest.fail(f"{attempts} real-time runs in a row were spoiled by this machine's stalls "
                f"(longest stall ms, supervisor): {seen}")


def retry_spoiled_in(base: Path, run_once_in, attempts: int = 3, max_stall_ms: float = MAX_STALL_MS):
    """``retry_spoiled`` with each attempt ``run_once_in(d)`` in a fresh directory ``base/attemptN``."""
    dirs = (Path(base) / f"attempt{i}" for i in itertools.count(1))

    def once():
        d = next(dirs)
        d.mkdir(parents=True)
        return run_once_in(d)

    return retry_spoiled(once, attempts, max_stall_ms)
