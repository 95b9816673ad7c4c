"""The dynamics server process: ``spm dynamics-server`` and ``python -m dynamics_server``.

The paper's PC as an operating-system process. Each cycle takes the newest servo state from
a ring channel of depth 1 (``try_recv``: no Python callback), runs the warm-started FK and the
dynamics (``dynamics_server.compute``), pads the cycle to the timing model's duration
(default 2-3 ms), and publishes the snapshot (``express``, real-time priority, ``DROP``). It
never blocks the servo, and the servo never waits for it. Injected faults of the snapshot
path (publish delay, drop probability, extra compute time) serve the latency experiments.

Start-up: kernels compiled and warmed, session opened (loopback only by default), the
liveliness token declared; then one JSON line ``{"event": "ready", "endpoints": [...]}`` on
stdout. SIGINT/SIGTERM or a ``shutdown`` run-control message end it with exit code 0 after
writing its statistics (``dynamics_server.json`` in ``--run-dir``).
"""

from __future__ import annotations

import argparse
import faulthandler
import collections
import json
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spm_model import ParameterError, PlatformModel

from .compute import DynamicsComputer
from .timing import CycleTiming, DelayModel


@dataclass(frozen=True)
class ServerConfig:
    namespace: str = "spm"
    listen: tuple = ("tcp/127.0.0.1:0",)
    connect: tuple = ()
    timing: str = "pc:2:3"
    seed: int = 0
    publish_delay: str = "none"
    drop_probability: float = 0.0
    extra_compute: str = "none"
    server_id: str = "dynamics-server"
    run_dir: str | None = None
    auth_file: str | None = None  # JSON {"usrpwd": {...}, "tls": {...}} (protocol.zenoh_config.security_from_file)

    def __post_init__(self):
        CycleTiming.parse(self.timing)
        DelayModel.parse(self.publish_delay, "--publish-delay")
        DelayModel.parse(self.extra_compute, "--extra-compute")
        if not (isinstance(self.drop_probability, (int, float)) and 0.0 <= self.drop_probability <= 1.0):
            raise ParameterError("--drop-probability", self.drop_probability, "must be a probability in [0, 1]")
        if isinstance(self.seed, bool) or not (isinstance(self.seed, int) and 0 <= self.seed < 2 ** 32):
            raise ParameterError("--seed", self.seed, "must be an integer in [0, 2^32)")
        if not (isinstance(self.server_id, str) and 0 < len(self.server_id) <= 64):
            raise ParameterError("--server-id", self.server_id, "must be 1..64 characters")
        if self.run_dir is not None:  # created on start-up: an existing file (or one on its path) is in the way
            d = Path(self.run_dir)
            if d.exists() and not d.is_dir() or any(q.exists() and not q.is_dir() for q in d.parents):
                raise ParameterError("--run-dir", self.run_dir, "must be a directory path (a file is in the way)")


class ServerStats:
    """What the server reports about itself: counts, kernel compute time and cycle time.

    The per-cycle times are kept for the last ``keep`` cycles (a ring: ~9 min at 2-3 ms per
    cycle), and the buffers are written through once here, so that their pages are resident
    from the start. Left as ``np.zeros`` (pages mapped on first write) they showed in a soak as
    a steady growth of the server's RSS, ~0.3 MB/min, until the 3.2 MB were filled.
    """

    def __init__(self, keep: int = 200_000):
        self.cycles = 0
        self.published = 0
        self.dropped = 0
        self.delayed = 0
        self.decode_errors = 0
        self.fk_failed = 0
        self.publish_errors = 0
        self.states_seen = 0
        self.compute_us = np.full(keep, np.nan)  # np.full writes every page: resident now, not later
        self.cycle_us = np.full(keep, np.nan)
        self.n = 0  # cycles added (the ring holds the last min(n, keep))
        self.longest_gap_ms = 0.0

    def add(self, compute_us: float, cycle_us: float) -> None:
        i = self.n % self.compute_us.size
        self.compute_us[i] = compute_us
        self.cycle_us[i] = cycle_us
        self.n += 1

    def summary(self) -> dict:
        def pct(a):
            a = a[: min(self.n, a.size)]
            if a.size == 0:
                return {"p50": None, "p99": None, "max": None}
            return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}

        return {"cycles": self.cycles, "published": self.published, "dropped": self.dropped,
                "delayed": self.delayed, "decode_errors": self.decode_errors, "fk_failed": self.fk_failed,
                "publish_errors": self.publish_errors,
                "states_seen": self.states_seen, "compute_us": pct(self.compute_us), "cycle_us": pct(self.cycle_us),
                "longest_cycle_gap_ms": self.longest_gap_ms}


# Sleep until 300 us before a deadline, then spin. Measured in A/B runs on this 2-core VM: a
# server that spins through its whole 2-3 ms cycle shortens the snapshot transport by ~200 us but
# slows the servo's tick (p50 124-183 us against 103-145) by competing for the cores; staleness
# p50 is 5.0 ms either way. SPM_SERVER_SPIN_US overrides it for such experiments.
SPIN_NS = int(float(os.environ.get("SPM_SERVER_SPIN_US", "300")) * 1000)
IDLE_AFTER_NS = 200_000_000  # no new servo state for this long: stop cycling, idle until one comes


def _wait_until(deadline_ns: int, spin_ns: int = SPIN_NS, service=None) -> int:
    """Sleep, then spin (yielding), until ``deadline_ns`` (CLOCK_MONOTONIC); ``service()`` runs while waiting."""
    while True:
        now = time.monotonic_ns()
        if service is not None:
            service(now)
        ahead = deadline_ns - now
        if ahead <= 0:
            return now
        if ahead > spin_ns:
            time.sleep(min(ahead - spin_ns, 500_000) * 1e-9)
        else:
            os.sched_yield()


class DynamicsServer:
    def __init__(self, cfg: ServerConfig, model: PlatformModel | None = None):
        self.cfg = cfg
        self.timing = CycleTiming.parse(cfg.timing)
        self.publish_delay = DelayModel.parse(cfg.publish_delay, "--publish-delay")
        self.extra = DelayModel.parse(cfg.extra_compute, "--extra-compute")
        self.rng = np.random.default_rng(cfg.seed)
        self.computer = DynamicsComputer(model)
        self.stats = ServerStats()
        self.stop = False
        self._pending = collections.deque()  # (due_ns, snapshot copy)

    def warm_up(self) -> None:
        from protocol import codec

        c = self.computer
        legs = c.model.ik(c.model.home).lengths_m
        c.compute(legs, np.zeros(6))
        c.reset()
        codec.warm_up()

    def run(self, session, keys, announce) -> dict:
        import zenoh

        from protocol.codec import DecodeError, decode_control, decode_servo_state, encode
        from protocol.messages import DynamicsSnapshot

        sub = session.declare_subscriber(keys.servo_state, zenoh.handlers.RingChannel(1))
        ctl = session.declare_subscriber(keys.control, zenoh.handlers.FifoChannel(16))
        pub = session.declare_publisher(keys.snapshot, express=True, priority=zenoh.Priority.REAL_TIME,
                                        congestion_control=zenoh.CongestionControl.DROP)
        token = session.liveliness().declare_token(keys.alive_dynamics)
        announce()
        snap = DynamicsSnapshot.empty()
        snap.server_id = self.cfg.server_id
        c = self.computer
        st = self.stats
        latest = None
        latest_arrival = 0
        # sequence numbers start at the wall clock's microseconds, so a restarted server continues
        # above its predecessor's and the servo's gate does not take its snapshots for replays
        seq = time.time_ns() // 1000
        next_period = time.monotonic_ns()
        last_cycle_end = None

        def put(s, now):
            s.publish_time_ns = now
            try:
                pub.put(encode(s))
                st.published += 1
            except Exception:  # noqa: BLE001 -- counted; the server keeps serving
                st.publish_errors += 1

        def service(now):
            while self._pending and self._pending[0][0] <= now:
                _, s = self._pending.popleft()
                put(s, time.monotonic_ns())

        try:
            while not self.stop:
                m = ctl.try_recv()
                while m is not None:
                    try:
                        rc = decode_control(m.payload.to_bytes())
                        if rc.command == "shutdown":
                            self.stop = True
                    except DecodeError:
                        st.decode_errors += 1
                    m = ctl.try_recv()
                if self.stop:
                    break
                if self.timing.kind == "period":
                    _wait_until(next_period, service=service)
                    next_period += int(self.timing.a_ms * 1e6)
                    now = time.monotonic_ns()
                    if next_period <= now:  # skipped periods: realign, do not bunch
                        next_period = now + int(self.timing.a_ms * 1e6)
                s = sub.try_recv()
                if s is not None:
                    try:
                        latest = decode_servo_state(s.payload.to_bytes())
                        latest_arrival = time.monotonic_ns()
                        st.states_seen += 1
                    except DecodeError:
                        st.decode_errors += 1
                        s = None
                idle = latest is None or time.monotonic_ns() - latest_arrival > IDLE_AFTER_NS
                if idle or (self.timing.kind == "fast" and s is None):
                    service(time.monotonic_ns())
                    if idle:
                        time.sleep(1e-3)  # no servo (yet, or any more): wait without spinning
                    else:
                        os.sched_yield()
                    continue
                start = time.monotonic_ns()
                if last_cycle_end is not None:
                    st.longest_gap_ms = max(st.longest_gap_ms, (start - last_cycle_end) * 1e-6)
                ok = c.compute(latest.legs_m, latest.leg_rates_mps)
                kernel_end = time.monotonic_ns()
                target = self.timing.cycle_ns(self.rng) + self.extra.sample_ns(self.rng)
                end = _wait_until(start + target, service=service) if target > 0 else kernel_end
                last_cycle_end = end
                st.cycles += 1
                st.add((kernel_end - start) * 1e-3, (end - start) * 1e-3)
                if not ok:
                    st.fk_failed += 1
                    c.reset()
                    continue
                snap.run_id = latest.run_id
                snap.seq = seq
                seq += 1
                snap.state_seq = latest.seq
                snap.state_sample_time_ns = latest.sample_time_ns
                snap.compute_start_ns = start
                snap.compute_end_ns = end
                snap.pose[:] = c.pose
                snap.twist[:] = c.twist
                snap.fk_iterations = c.fk_iterations
                snap.fk_residual_m = c.fk_residual_m
                snap.fk_converged = c.fk_converged
                snap.M[:] = c.M
                snap.V[:] = c.V
                snap.G[:] = c.G
                snap.J[:] = c.J
                if self.cfg.drop_probability > 0.0 and self.rng.uniform() < self.cfg.drop_probability:
                    st.dropped += 1
                    continue
                d = self.publish_delay.sample_ns(self.rng)
                if d > 0:
                    st.delayed += 1
                    self._pending.append((end + d, _copy(snap)))
                    service(time.monotonic_ns())
                else:
                    put(snap, time.monotonic_ns())
        finally:
            for h in (token, sub, ctl, pub):
                try:
                    h.undeclare()
                except Exception:  # noqa: BLE001
                    pass
        return st.summary()


def _copy(s):
    from protocol.messages import DynamicsSnapshot

    return DynamicsSnapshot(s.run_id, s.seq, s.state_seq, s.state_sample_time_ns, s.compute_start_ns,
                            s.compute_end_ns, s.publish_time_ns, s.pose.copy(), s.twist.copy(), s.fk_iterations,
                            s.fk_residual_m, s.fk_converged, s.M.copy(), s.V.copy(), s.G.copy(), s.J.copy(),
                            s.server_id)


def build_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = p or argparse.ArgumentParser(prog="python -m dynamics_server", description=__doc__.split("\n")[0])
    p.add_argument("--namespace", default="spm", help="key-expression namespace (default spm)")
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="zenoh endpoint to listen on (default tcp/127.0.0.1:0: loopback, OS-chosen port)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="zenoh endpoint to connect to")
    p.add_argument("--timing", default="pc:2:3", help="pc:A:B (default pc:2:3), pc-normal:MEAN:SD, period:P, fast (ms)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--publish-delay", default="none", help="injected publish delay: none, const:D, uniform:A:B, "
                                                           "normal:MEAN:SD (ms)")
    p.add_argument("--drop-probability", type=float, default=0.0, help="probability of dropping a snapshot")
    p.add_argument("--extra-compute", default="none", help="injected extra compute time per cycle (same forms)")
    p.add_argument("--server-id", default="dynamics-server")
    p.add_argument("--run-dir", default=None, help="write dynamics_server.json (statistics) here on exit")
    p.add_argument("--auth-file", default=None, help="JSON security settings: zenoh user/password (usrpwd) and/or "
                                                     "TLS certificates (docs/security.md)")
    p.add_argument("--allow-remote", action="store_true", help="permit non-loopback endpoints (multi-host use)")
    return p


def config_from_args(a) -> ServerConfig:
    return ServerConfig(namespace=a.namespace, listen=tuple(a.listen or ("tcp/127.0.0.1:0",)),
                        connect=tuple(a.connect), timing=a.timing, seed=a.seed, publish_delay=a.publish_delay,
                        drop_probability=a.drop_probability, extra_compute=a.extra_compute, server_id=a.server_id,
                        run_dir=a.run_dir, auth_file=a.auth_file)


def main(argv=None, args=None) -> int:
    a = args if args is not None else build_parser().parse_args(argv)
    try:
        cfg = config_from_args(a)
        from protocol.keys import Keys
        from protocol.zenoh_config import listening_endpoints, open_session, secure_settings

        keys = Keys(cfg.namespace)
        settings = secure_settings(cfg.auth_file, listen=cfg.listen, connect=cfg.connect,
                                   allow_remote=bool(getattr(a, "allow_remote", False)))
    except ParameterError as e:
        sys.stderr.write(f"dynamics-server: error: {e}\n")
        return 2
    server = DynamicsServer(cfg)

    def on_signal(signum, frame):
        server.stop = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # kill -USR1 PID: every thread's stack to stderr
    server.warm_up()
    session = open_session(settings)
    try:
        endpoints = listening_endpoints(session)

        def announce():
            line = {"event": "ready", "role": "dynamics_server", "pid": os.getpid(), "endpoints": endpoints,
                    "namespace": cfg.namespace, "timing": server.timing.text()}
            if cfg.run_dir:
                Path(cfg.run_dir).mkdir(parents=True, exist_ok=True)
                (Path(cfg.run_dir) / "dynamics_server.endpoints.json").write_text(json.dumps(line) + "\n")
            sys.stdout.write(json.dumps(line) + "\n")
            sys.stdout.flush()

        summary = server.run(session, keys, announce)
    finally:
        for sig in (signal.SIGTERM, signal.SIGINT):  # shutting down: a late signal must not kill the write-up
            signal.signal(sig, signal.SIG_IGN)
        session.close()
    summary.update({"config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in cfg.__dict__.items()},
                    "timing": server.timing.text()})
    if cfg.run_dir:
        (Path(cfg.run_dir) / "dynamics_server.json").write_text(json.dumps(summary, indent=1) + "\n")
    return 0
