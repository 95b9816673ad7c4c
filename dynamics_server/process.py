"""The dynamics server process: ``spm dynamics-server`` and ``python -m dynamics_server``.

The paper's PC as an operating-system process. Each cycle takes the newest servo state from
a ring channel of depth 1 (``try_recv``: no Python callback), runs the warm-started FK and the
dynamics (``dynamics_server.compute``), pads the cycle to the timing model's duration
(default 2-3 ms), and publishes the snapshot (``express``, real-time priority, ``DROP``). It
never blocks the servo, and the servo never waits for it. Injected faults of the snapshot
path (publish delay, drop probability, extra compute time) serve the latency experiments.

Configuration: one validated, frozen :class:`ServerConfig`, read from ``--config FILE`` (JSON,
what ``spm launch`` writes as ``RUN_DIR/server_config.json``) and/or given as command-line
options, which override the file's values.

Start-up (:func:`main`): the configuration validated (or exit 2), kernels compiled and warmed,
the session opened (loopback only by default) and every publisher, subscriber and the
liveliness token declared in one ``ExitStack``; then one JSON line ``{"event": "ready",
"endpoints": [...]}`` on stdout. SIGINT/SIGTERM or a ``shutdown`` run-control message end it with
exit code 0 after writing its statistics (``dynamics_server.json`` in the run directory).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import dataclasses
import faulthandler
import json
import os
import secrets
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from spm_model import OptionError, SetupError, ValidationError
from spm_model.argcheck import boolean, directory_path, endpoints_list, integer, real, text

from .timing import CycleTiming, DelayModel

if TYPE_CHECKING:
    from spm_model import PlatformModel

from .cli import CONFIG_NAME, build_parser  # noqa: F401 - the command line, light to import
SEED_MAX = 2 ** 32 - 1
SERVER_ID_MAX_CHARS = 64  # protocol.messages: the configured id plus "/" and 8 hex digits of this start


@dataclass(frozen=True)
class ServerConfig:
    """Everything the dynamics server needs, validated; ``spm launch`` writes it as JSON."""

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
    auth_file: str | None = None  # the run's credentials file (protocol.credentials), role "dynamics"
    no_auth: bool = False  # explicitly without credentials (loopback only still): tests and experiments
    allow_remote: bool = False
    run_id: int | None = None  # the run served: states and run control of other runs are refused and counted

    def __post_init__(self):
        from protocol.keys import validate_namespace

        validate_namespace(self.namespace)
        for name in ("listen", "connect"):
            object.__setattr__(self, name, endpoints_list(f"--{name}", getattr(self, name)))
        CycleTiming.parse(self.timing)
        DelayModel.parse(self.publish_delay, "--publish-delay")
        DelayModel.parse(self.extra_compute, "--extra-compute")
        real("--drop-probability", self.drop_probability, 0.0, 1.0, what="a probability")
        integer("--seed", self.seed, 0, SEED_MAX)
        text("--server-id", self.server_id, min_chars=1, max_chars=SERVER_ID_MAX_CHARS - 9)
        directory_path("--run-dir", self.run_dir)
        if self.auth_file is not None and not isinstance(self.auth_file, str):
            raise OptionError("--auth-file", self.auth_file, "must be a file name or null")
        boolean("--allow-remote", self.allow_remote)
        boolean("--no-auth", self.no_auth)
        if self.run_id is not None:
            integer("--run-id", self.run_id, 0, 2 ** 64 - 1)
        from protocol.credentials import check_auth_options

        check_auth_options(self.auth_file, self.no_auth, "the server", "--auth-file", "--no-auth", "--no-auth")

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=1)

    @classmethod
    def from_json(cls, text_: str, source: str) -> "ServerConfig":
        try:
            d = json.loads(text_)
        except ValueError as e:
            raise OptionError("--config", source, f"is not JSON ({e})") from None
        names = {f.name for f in dataclasses.fields(cls)}
        if not isinstance(d, dict):
            raise OptionError("--config", source, f"must be a JSON object, not {json.dumps(d)[:60]}")
        if set(d) - names:
            raise OptionError("--config", source, f"has unknown keys {sorted(set(d) - names)}; allowed: {sorted(names)}")
        return cls(**{k: tuple(v) if k in ("listen", "connect") and isinstance(v, list) else v for k, v in d.items()})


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
        self.decode_errors = 0  # undecodable servo states and run-control messages
        self.foreign_states = 0  # well-formed states of another run: not computed from
        self.control_rejected = {"undecodable": 0, "foreign_run": 0}  # run-control messages not obeyed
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
                "delayed": self.delayed, "decode_errors": self.decode_errors, "foreign_states": self.foreign_states,
                "control_rejected": dict(self.control_rejected), "fk_failed": self.fk_failed,
                "publish_errors": self.publish_errors,
                "states_seen": self.states_seen, "compute_us": pct(self.compute_us), "cycle_us": pct(self.cycle_us),
                "longest_cycle_gap_ms": self.longest_gap_ms}


# Sleep until 300 us before a deadline, then spin: a server that spins through its whole 2-3 ms
# cycle shortens the snapshot transport but slows the servo's tick by competing for the cores
# (the A/B runs and their date: docs/architecture.md). SPM_SERVER_SPIN_US overrides it.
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


@dataclass
class Ports:
    """The server's declared zenoh handles (held in the caller's ``ExitStack``)."""

    states: object  # subscriber of servo states, ring of 1
    control: object  # subscriber of run control, FIFO
    snapshots: object  # publisher of snapshots


class DynamicsServer:
    """The server's cycle over its ports; ``run`` returns its statistics."""

    def __init__(self, cfg: ServerConfig, model: PlatformModel | None = None):
        self.cfg = cfg
        self.timing = CycleTiming.parse(cfg.timing)
        self.publish_delay = DelayModel.parse(cfg.publish_delay, "--publish-delay")
        self.extra = DelayModel.parse(cfg.extra_compute, "--extra-compute")
        from .compute import DynamicsComputer  # the numba kernels: imported to run, not for --help

        self.rng = np.random.default_rng(cfg.seed)
        self.computer = DynamicsComputer(model)
        self.stats = ServerStats()
        self.stop = False
        self.stop_reason = ""
        self._pending = collections.deque()  # (due_ns, snapshot copy)
        # sequence numbers start at the wall clock's microseconds, so a restarted server continues
        # above its predecessor's and the servo's gate does not take its snapshots for replays
        self._seq = time.time_ns() // 1000
        # this start's own id: a restarted server is told apart from its predecessor in every snapshot
        self.server_id = f"{cfg.server_id}/{secrets.token_hex(4)}"

    def warm_up(self) -> None:
        from protocol import codec

        c = self.computer
        legs = c.model.ik(c.model.home).lengths_m
        c.compute(legs, np.zeros(6))
        c.reset()
        codec.warm_up()

    def _take_control(self, ports: Ports) -> None:
        from protocol.codec import DecodeError, decode_control

        m = ports.control.try_recv()
        while m is not None:
            try:
                rc = decode_control(m.payload.to_bytes())
            except DecodeError:
                self.stats.decode_errors += 1
                self.stats.control_rejected["undecodable"] += 1
            else:
                if self.cfg.run_id is not None and rc.run_id != self.cfg.run_id:
                    self.stats.control_rejected["foreign_run"] += 1  # a command for another run: not ours to obey
                elif rc.command == "shutdown":
                    self.stop = True
                    self.stop_reason = f"run control shutdown: {rc.reason}"
            m = ports.control.try_recv()

    def run(self, ports: Ports) -> dict:
        """Cycle until stopped (a signal sets ``stop``, or a ``shutdown`` message); returns ``ServerStats.summary()``."""
        import zenoh

        from protocol.codec import DecodeError, decode_servo_state, encode
        from protocol.messages import DynamicsSnapshot

        snap = DynamicsSnapshot.empty()
        snap.server_id = self.server_id
        c = self.computer
        st = self.stats
        latest = None
        latest_arrival = 0
        next_period = time.monotonic_ns()
        last_cycle_end = None

        def put(s, now):
            s.publish_time_ns = now
            try:
                ports.snapshots.put(encode(s))
                st.published += 1
            except (zenoh.ZError, ValueError):  # a failed put or an unencodable snapshot: counted, serving on
                st.publish_errors += 1

        def service(now):
            while self._pending and self._pending[0][0] <= now:
                _, s = self._pending.popleft()
                put(s, time.monotonic_ns())

        while not self.stop:
            self._take_control(ports)
            if self.stop:
                break
            if self.timing.kind == "period":
                _wait_until(next_period, service=service)
                next_period += int(self.timing.a_ms * 1e6)
                now = time.monotonic_ns()
                if next_period <= now:  # skipped periods: realign, do not bunch
                    next_period = now + int(self.timing.a_ms * 1e6)
            s = ports.states.try_recv()
            if s is not None:
                try:
                    state = decode_servo_state(s.payload.to_bytes())
                except DecodeError:
                    st.decode_errors += 1
                    s = None
                else:
                    if self.cfg.run_id is not None and state.run_id != self.cfg.run_id:
                        st.foreign_states += 1
                        s = None
                    else:
                        latest = state
                        latest_arrival = time.monotonic_ns()
                        st.states_seen += 1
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
            snap.seq = self._seq
            self._seq += 1
            snap.state_seq = latest.seq
            snap.state_sample_time_ns = latest.sample_time_ns
            snap.compute_start_ns = start
            snap.compute_end_ns = end
            snap.set_terms(c.data)
            if self.cfg.drop_probability > 0.0 and self.rng.uniform() < self.cfg.drop_probability:
                st.dropped += 1
                continue
            d = self.publish_delay.sample_ns(self.rng)
            if d > 0:
                st.delayed += 1
                self._pending.append((end + d, snap.copy()))
                service(time.monotonic_ns())
            else:
                put(snap, time.monotonic_ns())
        return st.summary()


_ARG_FIELDS = {"namespace": "namespace", "listen": "listen", "connect": "connect", "timing": "timing", "seed": "seed",
               "publish_delay": "publish_delay", "drop_probability": "drop_probability",
               "extra_compute": "extra_compute", "server_id": "server_id", "run_dir": "run_dir",
               "auth_file": "auth_file", "allow_remote": "allow_remote", "no_auth": "no_auth", "run_id": "run_id"}


def config_from_args(a) -> ServerConfig:
    """The file's configuration (``--config``) with every option given on the command line applied over it."""
    base: dict = {}
    if a.config is not None:
        p = Path(a.config)
        if not p.is_file():
            raise OptionError("--config", a.config, "must be an existing JSON configuration file")
        try:
            base = dataclasses.asdict(ServerConfig.from_json(p.read_text(), source=a.config))
        except (OSError, UnicodeDecodeError) as e:
            raise OptionError("--config", a.config, f"must be a readable text file ({e})") from None
    for arg, fld in _ARG_FIELDS.items():
        v = getattr(a, arg)
        if v is not None:
            base[fld] = tuple(v) if fld in ("listen", "connect") else v
    # either of the two on the command line replaces the file's choice; both at once contradict
    if a.auth_file is not None and not a.no_auth:
        base["no_auth"] = False
    elif a.no_auth and a.auth_file is None:
        base["auth_file"] = None
    return ServerConfig(**base)


def main(argv=None, args=None) -> int:
    a = args if args is not None else build_parser().parse_args(argv)
    try:
        cfg = config_from_args(a)
        from protocol.keys import Keys
        from protocol.zenoh_config import secure_settings

        keys = Keys(cfg.namespace)
        settings = secure_settings(cfg.auth_file, role="dynamics", namespace=cfg.namespace, listen=cfg.listen,
                                   connect=cfg.connect, allow_remote=cfg.allow_remote)
    except (ValidationError, SetupError) as e:
        sys.stderr.write(f"dynamics-server: error: {e}\n")
        return 2
    server = DynamicsServer(cfg)

    def on_signal(signum, frame):
        server.stop = True
        server.stop_reason = signal.Signals(signum).name

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # kill -USR1 PID: every thread's stack to stderr
    server.warm_up()
    summary = serve(server, cfg, keys, settings)
    summary.update({"config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in cfg.__dict__.items()},
                    "timing": server.timing.text(), "exit_reason": server.stop_reason or "stopped",
                    "server_id": server.server_id})
    if cfg.run_dir:
        (Path(cfg.run_dir) / "dynamics_server.json").write_text(json.dumps(summary, indent=1) + "\n")
    return 0


def serve(server: DynamicsServer, cfg: ServerConfig, keys, settings) -> dict:
    """Open the session and the server's ports, announce ``ready``, run; everything released on the way out."""
    import zenoh

    from protocol.zenoh_config import listening_endpoints, open_session

    with contextlib.ExitStack() as stack:
        session = stack.enter_context(open_session(settings))
        ports = Ports(
            states=stack.enter_context(session.declare_subscriber(keys.servo_state, zenoh.handlers.RingChannel(1))),
            control=stack.enter_context(session.declare_subscriber(keys.control, zenoh.handlers.FifoChannel(16))),
            snapshots=stack.enter_context(session.declare_publisher(
                keys.snapshot, express=True, priority=zenoh.Priority.REAL_TIME,
                congestion_control=zenoh.CongestionControl.DROP)))
        stack.enter_context(session.liveliness().declare_token(keys.alive_dynamics))
        line = {"event": "ready", "role": "dynamics_server", "pid": os.getpid(), "endpoints": listening_endpoints(session),
                "namespace": cfg.namespace, "timing": server.timing.text(), "server_id": server.server_id}
        if cfg.run_dir:
            Path(cfg.run_dir).mkdir(parents=True, exist_ok=True)
            (Path(cfg.run_dir) / "dynamics_server.endpoints.json").write_text(json.dumps(line) + "\n")
        sys.stdout.write(json.dumps(line) + "\n")
        sys.stdout.flush()
        try:
            return server.run(ports)
        finally:
            for sig in (signal.SIGTERM, signal.SIGINT):  # shutting down: a late signal must not kill the write-up
                signal.signal(sig, signal.SIG_IGN)
