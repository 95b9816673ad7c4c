"""The servo process: ``spm servo`` and ``python -m servo_loop``.

The paper's DSP as an operating-system process: the loop of ``servo_loop.loop`` on the real
clock (CLOCK_MONOTONIC, absolute 1 ms deadlines, sleep then spin), the zenoh dynamics link
and the drive its configuration names (default the simulated drive over the HIL plant, run on
the real elapsed time). The only process entry point of the servo: it alone touches zenoh,
files, signals and clocks.

Four steps, each a function:

1. :func:`build`: everything validated from ``servo_config.json`` (or exit 2) and every kernel
   compiled and warmed, before anything is opened;
2. :func:`wait_for_start`: the session open (loopback only by default), the liveliness token
   declared, one JSON line ``{"event": "ready", ...}`` printed, then the launcher's ``start``
   awaited (or, with ``autostart``, the dynamics server's liveliness);
3. :func:`run_loop`: the opt-in real-time settings applied, the loop run, the drive disabled
   and the record closed; run-control messages are taken off the wire and decoded here, in
   the shell, every ``CONTROL_EVERY`` ticks (never inside telemetry);
4. :func:`summarise`: ``servo.json`` written, ``{"event": "done", ...}`` printed.

Sessions, publishers, subscribers and the record are held in one ``ExitStack``: whatever was
opened is released, in reverse order, however the run ends. SIGINT and SIGTERM stop the loop at
the next tick with the same clean shutdown.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import faulthandler
import json
import math
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from spm_model import OptionError, SetupError, ValidationError
from spm_model.argcheck import boolean, endpoints_list, integer

from . import options as run_limits
from . import record as rec
from .rearm import RearmPolicy
from .rt import RtSettings, apply_rt, effective_spin_us, release_rt

if TYPE_CHECKING:  # the loop (numba kernels) is imported where it runs, not for --help
    from .loop import ServoLoop

from .cli import CONFIG_NAME, build_parser  # noqa: F401 - the command line, light to import
CONTROL_EVERY = 10  # ticks between two looks at the run-control subscriber (10 ms at 1 ms)


@dataclass(frozen=True)
class ServoProcessConfig:
    """Everything the servo process needs, validated; the launcher writes it as JSON."""

    run: dict = field(default_factory=dict)  # RunConfig fields
    namespace: str = "spm"
    listen: tuple = ("tcp/127.0.0.1:0",)
    connect: tuple = ()
    autostart: bool = False
    start_timeout_s: float = 120.0
    stale_after_ms: float = 20.0
    fallback_after_ms: float = 250.0
    rt: dict = field(default_factory=dict)  # RtSettings fields
    auth_file: str | None = None  # the run's credentials file (protocol.credentials), role "servo"
    no_auth: bool = False  # explicitly without credentials (loopback only still): tests and experiments
    allow_remote: bool = False
    run_id: int | None = None
    record_every: int = 1  # keep one tick in N in the per-tick record (soak runs)
    rearm: dict | None = None  # RearmPolicy fields: re-arm after a supervisor stop (soak runs); None: never

    def __post_init__(self):
        from protocol.keys import validate_namespace

        from .run_setup import RunConfig

        RunConfig.from_dict(self.run)  # a dict of valid run options
        validate_namespace(self.namespace)
        for name in ("listen", "connect"):
            object.__setattr__(self, name, endpoints_list(name, getattr(self, name)))
        for name in ("autostart", "allow_remote", "no_auth"):
            boolean(name, getattr(self, name))
        run_limits.check("--start-timeout", self.start_timeout_s, "start_timeout_s")
        run_limits.check("--stale-after", self.stale_after_ms, "stale_after_ms")
        run_limits.check("--fallback-after", self.fallback_after_ms, "fallback_after_ms")
        self.rt_settings()
        if self.auth_file is not None and not isinstance(self.auth_file, str):
            raise OptionError("auth_file", self.auth_file, "must be a file name or null")
        from protocol.credentials import check_auth_options

        check_auth_options(self.auth_file, self.no_auth, "the servo", "auth_file", "no_auth", '"no_auth": true')
        if self.run_id is not None:
            integer("run_id", self.run_id, 0, 2 ** 64 - 1)
        run_limits.check("--record-every", self.record_every, "record_every")
        self.rearm_policy()

    def rt_settings(self) -> RtSettings:
        if not isinstance(self.rt, dict):
            raise OptionError("rt", self.rt, "must be an object of real-time settings (RtSettings fields)")
        try:
            return RtSettings(**{**self.rt, "cpus": tuple(self.rt.get("cpus", ()))})
        except TypeError:
            allowed = sorted(f.name for f in dataclasses.fields(RtSettings))
            raise OptionError("rt", self.rt, f"unknown or bad real-time settings; allowed keys: {allowed}") from None

    def rearm_policy(self) -> RearmPolicy | None:
        if self.rearm is None:
            return None
        if not isinstance(self.rearm, dict):
            raise OptionError("rearm", self.rearm, "must be an object of RearmPolicy fields or null")
        try:
            return RearmPolicy(**self.rearm)
        except TypeError:
            allowed = sorted(f.name for f in dataclasses.fields(RearmPolicy))
            raise OptionError("rearm", self.rearm, f"unknown re-arm settings; allowed keys: {allowed}") from None

    def to_json(self) -> str:
        d = dataclasses.asdict(self)
        d["fallback_after_ms"] = None if math.isinf(self.fallback_after_ms) else self.fallback_after_ms
        return json.dumps(d, indent=1)

    @classmethod
    def from_json(cls, text: str, source: str | None = None, overrides: dict | None = None) -> "ServoProcessConfig":
        """``source``: the file's name, for the error messages; ``overrides``: fields replacing the file's
        (the command line's), applied before the configuration is validated."""
        try:
            d = json.loads(text)
        except ValueError as e:
            raise OptionError("--config", source or text[:60], f"is not JSON ({e})") from None
        names = {f.name for f in dataclasses.fields(cls)}
        if not isinstance(d, dict):
            raise OptionError("--config", source or d, f"must be a JSON object, not {json.dumps(d)[:60]}")
        if set(d) - names:
            raise OptionError("--config", source, f"has unknown keys {sorted(set(d) - names)}; allowed: {sorted(names)}")
        if d.get("fallback_after_ms") is None:
            d["fallback_after_ms"] = math.inf
        for k in ("listen", "connect"):
            if isinstance(d.get(k), list):
                d[k] = tuple(d[k])
        if overrides:
            if "run" in overrides and isinstance(d.get("run"), dict):
                overrides = {**overrides, "run": {**d["run"], **overrides["run"]}}
            d.update(overrides)
        return cls(**d)


def _announce(event: str, **kw) -> None:
    sys.stdout.write(json.dumps({"event": event, "role": "servo", "pid": os.getpid(), **kw}) + "\n")
    sys.stdout.flush()


class Stop:
    """Why the run must end, set by a signal handler or a run-control message; handed to the loop once it runs."""

    def __init__(self):
        self.reason: str | None = None
        self.loop: ServoLoop | None = None

    def request(self, reason: str) -> None:
        if self.reason is None:
            self.reason = reason
        if self.loop is not None:
            self.loop.request_stop(reason)


class ControlInbox:
    """The run-control subscriber, drained and decoded once per message by the process shell.

    ``poll()`` returns the commands for this run, oldest first; undecodable payloads and
    commands for another run are counted (``counts``), never acted on.
    """

    def __init__(self, subscriber, run_id: int):
        self.sub = subscriber
        self.run_id = run_id
        self.counts = {"accepted": 0, "undecodable": 0, "foreign_run": 0}

    def poll(self) -> list[str]:
        from protocol.codec import DecodeError, decode_control

        out = []
        m = self.sub.try_recv()
        while m is not None:
            try:
                rc = decode_control(m.payload.to_bytes())
            except DecodeError:
                self.counts["undecodable"] += 1
            else:
                if rc.run_id != self.run_id:
                    self.counts["foreign_run"] += 1
                else:
                    self.counts["accepted"] += 1
                    out.append((rc.command, rc.reason))
            m = self.sub.try_recv()
        return out


@dataclass
class ServoParts:
    """What ``build`` validated and made: nothing here holds a socket or a file yet."""

    cfg: ServoProcessConfig
    run_dir: Path
    setup: object  # servo_loop.run_setup.RunSetup
    rt: RtSettings
    settings: object  # protocol.zenoh_config.ZenohSettings
    keys: object  # protocol.keys.Keys
    run_id: int
    drive: object  # servo_loop.drive.Drive
    clock: object  # servo_loop.clock.RealClock
    bounds: object = None  # protocol.plausibility.PlausibilityBounds of the model, taken once in build


def build(cfg: ServoProcessConfig, run_dir: Path) -> ServoParts:
    """Validate and build everything from the configuration, then compile and warm every kernel."""
    from protocol.keys import Keys
    from protocol.messages import new_run_id
    from protocol.zenoh_config import secure_settings

    from .clock import RealClock
    from .run_setup import RunConfig, RunSetup

    setup = RunSetup(RunConfig.from_dict(cfg.run))
    rt = cfg.rt_settings()
    settings = secure_settings(cfg.auth_file, role="servo", namespace=cfg.namespace, listen=cfg.listen,
                               connect=cfg.connect, allow_remote=cfg.allow_remote)
    parts = ServoParts(cfg=cfg, run_dir=run_dir, setup=setup, rt=rt, settings=settings, keys=Keys(cfg.namespace),
                       run_id=cfg.run_id or new_run_id(), drive=setup.drive(realtime=True, run_dir=run_dir),
                       clock=RealClock(spin_us=effective_spin_us(rt)))
    from protocol.plausibility import PlausibilityBounds

    parts.bounds = PlausibilityBounds.from_model(setup.model)  # the gate's physics bounds, before any socket
    _warm(parts)
    return parts


def _warm(parts: ServoParts) -> None:
    """Compile every kernel a tick runs, on throw-away buffers (no zenoh, no record, no drive I/O)."""
    from protocol import codec
    from protocol.link import NullLink
    from protocol.messages import ServoState

    from .clock import VirtualClock

    from protocol.plausibility import PlausibilityCheck, StateHistory

    codec.warm_up()
    codec.ServoStateEncoder()(ServoState.empty())
    PlausibilityCheck(parts.setup.model, StateHistory(), parts.bounds).warm_up()
    parts.setup.build_loop(VirtualClock(), NullLink(), rec.MemoryRecord(1), drive=parts.drive).warm_up()


def _isolate_loop_cpu(stack: contextlib.ExitStack, open_session, settings):
    """Open the session; with ``SPM_SERVO_MAIN_CPU=N`` (an experiment hook) zenoh's threads avoid CPU N."""
    main_cpu = os.environ.get("SPM_SERVO_MAIN_CPU")
    if main_cpu is not None:
        others = set(range(os.cpu_count() or 1)) - {int(main_cpu)}
        os.sched_setaffinity(0, others or {int(main_cpu)})  # zenoh's threads inherit this
    session = stack.enter_context(open_session(settings))
    if main_cpu is not None:
        os.sched_setaffinity(0, {int(main_cpu)})  # the loop thread alone
    return session


def wait_for_start(parts: ServoParts, link, inbox: ControlInbox, stop: Stop) -> bool:
    """Wait for the launcher's ``start`` (or the server's liveliness with ``autostart``); False: do not run."""
    deadline = time.monotonic() + parts.cfg.start_timeout_s
    while stop.reason is None and time.monotonic() < deadline:
        link.drain_liveliness()
        if parts.cfg.autostart and link.server_alive:
            return True
        for command, why in inbox.poll():
            if command == "start":
                return True
            if command in ("stop", "shutdown"):
                stop.request(f"run control {command} before start")
        time.sleep(0.002)
    if stop.reason is None:
        stop.request("no start within start_timeout_s")
    return False


def run_loop(parts: ServoParts, loop: ServoLoop, inbox: ControlInbox, stop: Stop) -> dict:
    """Run the loop with run control polled every ``CONTROL_EVERY`` ticks; returns what the real-time settings did."""

    def take_control(view) -> None:
        for command, why in inbox.poll():
            if command in ("stop", "shutdown"):
                stop.request(f"run control {command}: {why}")

    loop.observe(take_control, every=CONTROL_EVERY)
    stop.loop = loop
    if stop.reason is not None:
        loop.request_stop(stop.reason)
    rt_applied = apply_rt(parts.rt)
    rt_applied["spin_us"] = parts.clock.spin_ns * 1e-3
    try:
        loop.run()
    finally:
        release_rt(parts.rt)
    return rt_applied


STALL_LIST_MAX = 100


def _stall_list(cols) -> list:
    """``[[t_s, late_ms], ...]``: the stalls (``loop.STALL_NS``), in time order (the longest 100 if more).

    ``t_s`` is the record's own value, not rounded: a supervisor stop on the tick that ended a
    stall carries the same ``t_s`` and compares equal to it (``experiments.metrics.stall_before_stop``).
    """
    from .loop import STALL_NS

    late = cols["wake_late_us"] if cols["t_s"].size else np.zeros(0)
    i = np.flatnonzero(late > STALL_NS * 1e-3)
    if i.size > STALL_LIST_MAX:
        i = np.sort(i[np.argsort(late[i])[-STALL_LIST_MAX:]])
    return [[float(cols["t_s"][j]), round(float(late[j]) * 1e-3, 3)] for j in i]


def _pct(a) -> dict:
    a = np.asarray(a, float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"p50": None, "p99": None, "max": None}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def summarise(parts: ServoParts, loop: ServoLoop, link_counts: dict, control_counts: dict, rt_applied: dict,
              reason: str) -> dict:
    """The servo's summary (``servo.json``) from its loop, its link's counters and its record."""
    cols = rec.load_record(parts.run_dir)
    new = cols["snap_new"] > 0 if cols["t_s"].size else np.zeros(0, bool)
    st = loop.stats
    hist = loop.hist
    return {
        "run_id": parts.run_id,
        "exit_reason": reason,
        "ticks": st.ticks,
        "deadline_misses": st.deadline_misses,
        "end_wake_late_us": st.end_late_ns * 1e-3,  # a stall that ended the run (no tick after it)
        "reentries": loop.controller.reentries,
        "overruns": st.overruns,
        "stalls": {"count": st.stalls, "longest_ms": st.longest_stall_ms, "list": _stall_list(cols)},
        "limited_ticks": st.limited_ticks,
        "snapshots_used": st.snapshots_used,
        "fallbacks": st.fallbacks,
        "observer_errors": {"count": st.observer_errors, "first": st.first_observer_error or None},
        "supervisor": None if loop.supervisor is None else {**loop.supervisor.verdict.describe(),
                                                            "snapshot": loop.stop_snapshot},
        "rearms": None if loop.rearm is None else {"count": loop.rearm.count, "history": loop.rearm.history},
        "period_us": _pct(cols["dt_us"][1:]),
        "wake_latency_us": _pct(cols["wake_late_us"]),
        "tick_compute_us": _pct(cols["compute_us"]),
        "stage_us": {k: _pct(cols[f"{k}_us"]) for k in ("read", "poll", "update", "write", "publish")},
        # the same tick in the servo thread's CPU time: what the code cost, whatever the machine took away
        "tick_cpu_us": _pct(cols["tick_cpu_us"]),
        "stage_cpu_us": {"read_and_poll": _pct(cols["read_cpu_us"]), "update": _pct(cols["update_cpu_us"]),
                         "write_and_publish": _pct(cols["tick_cpu_us"] - cols["read_cpu_us"] - cols["update_cpu_us"])},
        "drive_prepare_us": _pct(cols["prepare_us"]),  # Drive.prepare, in the wait before each tick
        "staleness_ms": _pct(cols["staleness_ms"]),
        "transport_us": _pct(cols["snap_transport_us"][new]),
        "histograms": {"period_us": hist.period.summary(), "wake_latency_us": hist.wake.summary()},
        "link": link_counts,
        "run_control": control_counts,
        "drive": {"name": loop.drive.name, "state": loop.drive.state.name},
        "drive_state": loop.drive.state.name,
        "rt": rt_applied,
        "t0_ns": loop.t0_ns,
    }


def load_config(a) -> tuple[ServoProcessConfig, Path]:
    """The configuration the arguments name, with their overrides applied (validated)."""
    run_dir = Path(a.run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise OptionError("--run-dir", a.run_dir, "must be a directory, not an existing file")
    cfg_path = Path(a.config) if a.config else run_dir / CONFIG_NAME
    if not a.config and not cfg_path.is_file():
        raise OptionError("--run-dir", a.run_dir, f"must be a run directory holding {CONFIG_NAME} (or give --config)")
    if not cfg_path.is_file():
        raise OptionError("--config", str(cfg_path), "must be an existing servo configuration (JSON)")
    try:
        text = cfg_path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise OptionError("--config", str(cfg_path), f"must be a readable text file ({e})") from None
    changes = {}
    if a.connect:
        changes["connect"] = tuple(a.connect)
    if a.namespace is not None:
        changes["namespace"] = a.namespace
    if a.autostart:
        changes["autostart"] = True
    if a.drive is not None:
        changes["run"] = {"drive": a.drive}
    if a.auth_file is not None and a.no_auth:
        raise OptionError("--no-auth", True, "contradicts --auth-file: give one of them")
    if a.auth_file is not None:
        changes.update(auth_file=a.auth_file, no_auth=False)
    if a.no_auth:
        changes.update(auth_file=None, no_auth=True)
    return ServoProcessConfig.from_json(text, source=str(cfg_path), overrides=changes), run_dir


def main(argv=None, args=None) -> int:
    a = args if args is not None else build_parser().parse_args(argv)
    try:
        cfg, run_dir = load_config(a)
        parts = build(cfg, run_dir)
    except (ValidationError, SetupError) as e:
        sys.stderr.write(f"servo: error: {e}\n")
        return 2
    return run(parts)


def run(parts: ServoParts) -> int:
    """Steps 2-4 with every resource scoped; the process's exit code."""
    import zenoh

    from protocol.zenoh_config import listening_endpoints, open_session

    from .telemetry import TelemetryPublisher
    from .zenoh_link import ZenohLink

    stop = Stop()

    def on_signal(signum, frame):
        stop.request(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # kill -USR1 PID: every thread's stack to stderr
    run_dir, keys, cfg = parts.run_dir, parts.keys, parts.cfg
    run_dir.mkdir(parents=True, exist_ok=True)
    with contextlib.ExitStack() as stack:
        session = _isolate_loop_cpu(stack, open_session, parts.settings)
        link = stack.enter_context(ZenohLink(session, keys, parts.run_id, model=parts.setup.model,
                                                bounds=parts.bounds))
        inbox = ControlInbox(stack.enter_context(session.declare_subscriber(keys.control,
                                                                            zenoh.handlers.FifoChannel(16))),
                             parts.run_id)
        record = stack.enter_context(rec.FileRecord(run_dir, meta={"run_id": parts.run_id, "role": "servo"},
                                                    every=cfg.record_every))
        loop = parts.setup.build_loop(parts.clock, link, record, drive=parts.drive, run_id=parts.run_id,
                                      stale_after_ms=cfg.stale_after_ms, fallback_after_ms=cfg.fallback_after_ms,
                                      rearm=cfg.rearm_policy(), histograms=True)
        tele = stack.enter_context(TelemetryPublisher(session, keys.telemetry, parts.run_id, rejected=link.rejected))
        loop.observe(tele, every=10)
        stack.enter_context(session.liveliness().declare_token(keys.alive_servo))
        _announce("ready", endpoints=listening_endpoints(session), run_id=parts.run_id, namespace=cfg.namespace)
        if not wait_for_start(parts, link, inbox, stop):
            _announce("done", run_id=parts.run_id, reason=stop.reason, ran=False)
            return 0 if not stop.reason.startswith("no start") else 3
        rt_applied = run_loop(parts, loop, inbox, stop)
        for sig in (signal.SIGTERM, signal.SIGINT):  # shutting down already: a late signal must not kill
            signal.signal(sig, signal.SIG_IGN)      # the process while it writes its results
        reason = stop.reason or loop.stats.stopped_reason or "end of run"
        summary = summarise(parts, loop, link.counts, dict(inbox.counts), rt_applied, reason)
    (run_dir / "servo.json").write_text(json.dumps(summary, indent=1, default=float) + "\n")
    _announce("done", run_id=parts.run_id, reason=reason, ran=True, ticks=loop.stats.ticks)
    return 0
