"""The servo process: ``spm servo`` and ``python -m servo_loop``.

The paper's DSP as an operating-system process: the loop of ``servo_loop.loop`` on the real
clock (CLOCK_MONOTONIC, absolute 1 ms deadlines, sleep then spin), the zenoh dynamics link
and the drive its configuration names (default the simulated drive over the HIL plant, run on
the real elapsed time). The only process entry point of the servo: it alone touches zenoh,
files, signals and clocks.

Sequence: build and validate everything from ``servo_config.json`` (or exit 2), compile and
warm every kernel, open the session (loopback only by default), declare the liveliness token,
print one JSON line ``{"event": "ready", ...}``, wait for the launcher's ``start`` (or, with
``--autostart``, for the dynamics server's liveliness), apply the opt-in real-time settings,
run, then disable the drive, close the record, write ``servo.json`` and exit 0. SIGINT and
SIGTERM stop the loop at the next tick, with the same clean shutdown.
"""

from __future__ import annotations

import argparse
import faulthandler
import dataclasses
import json
import math
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from spm_model import ParameterError

from . import record as R
from .controllers import Controller
from .loop import STALL_NS
from .rearm import Rearm, RearmPolicy
from .rt import RtSettings, apply_rt, effective_spin_us, release_rt

CONFIG_NAME = "servo_config.json"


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
    auth_file: str | None = None
    allow_remote: bool = False
    run_id: int | None = None
    record_every: int = 1  # keep one tick in N in the per-tick record (soak runs)
    rearm: dict | None = None  # RearmPolicy fields: re-arm after a supervisor stop (soak runs); None: never

    def __post_init__(self):
        from protocol.keys import validate_namespace

        from .run_setup import RunConfig

        def real(name, v, ok, allowed):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v) or not ok(v):
                raise ParameterError(name, v, allowed)

        RunConfig.from_dict(self.run)  # a dict of valid run options
        validate_namespace(self.namespace)
        for name in ("listen", "connect"):
            eps = getattr(self, name)
            if not isinstance(eps, (tuple, list)) or not all(isinstance(e, str) for e in eps):
                raise ParameterError(name, eps, "must be a list of endpoint strings")
            object.__setattr__(self, name, tuple(eps))
        for name in ("autostart", "allow_remote"):
            if not isinstance(getattr(self, name), bool):
                raise ParameterError(name, getattr(self, name), "must be true or false")
        real("start_timeout_s", self.start_timeout_s, lambda v: 0 < v <= 3600, "must be in (0, 3600] s")
        real("stale_after_ms", self.stale_after_ms, lambda v: 0 < v < math.inf, "must be a number of ms > 0")
        real("fallback_after_ms", self.fallback_after_ms, lambda v: v > 0, "must be a number of ms > 0 (or null)")
        if not isinstance(self.rt, dict):
            raise ParameterError("rt", self.rt, "must be an object of real-time settings (RtSettings fields)")
        try:
            RtSettings(**{**self.rt, "cpus": tuple(self.rt.get("cpus", ()))})
        except TypeError:
            allowed = sorted(f.name for f in dataclasses.fields(RtSettings))
            raise ParameterError("rt", self.rt, f"unknown or bad real-time settings; allowed keys: {allowed}") from None
        if self.auth_file is not None and not isinstance(self.auth_file, str):
            raise ParameterError("auth_file", self.auth_file, "must be a file name or null")
        if self.run_id is not None and (isinstance(self.run_id, bool) or not isinstance(self.run_id, int)
                                        or not 0 <= self.run_id < 2 ** 64):
            raise ParameterError("run_id", self.run_id, "must be an unsigned 64-bit integer or null")
        if isinstance(self.record_every, bool) or not (isinstance(self.record_every, int)
                                                       and 1 <= self.record_every <= 1000):
            raise ParameterError("record_every", self.record_every, "must be an integer 1..1000")
        if self.rearm is not None:
            if not isinstance(self.rearm, dict):
                raise ParameterError("rearm", self.rearm, "must be an object of RearmPolicy fields or null")
            try:
                RearmPolicy(**self.rearm)
            except TypeError:
                allowed = sorted(f.name for f in dataclasses.fields(RearmPolicy))
                raise ParameterError("rearm", self.rearm, f"unknown re-arm settings; allowed keys: {allowed}") from None

    def to_json(self) -> str:
        d = dataclasses.asdict(self)
        d["fallback_after_ms"] = None if math.isinf(self.fallback_after_ms) else self.fallback_after_ms
        return json.dumps(d, indent=1)

    @classmethod
    def from_json(cls, text: str, source: str | None = None) -> "ServoProcessConfig":
        """``source``: the file's name, for the error messages."""
        try:
            d = json.loads(text)
        except ValueError as e:
            raise ParameterError("--config", source or text[:60], f"is not JSON ({e})") from None
        names = {f.name for f in dataclasses.fields(cls)}
        if not isinstance(d, dict):
            raise ParameterError("--config", source or d, f"must be a JSON object, not {json.dumps(d)[:60]}")
        if set(d) - names:
            raise ParameterError("--config", sorted(set(d) - names), f"unknown keys; allowed: {sorted(names)}")
        if d.get("fallback_after_ms") is None:
            d["fallback_after_ms"] = math.inf
        for k in ("listen", "connect"):
            if isinstance(d.get(k), list):
                d[k] = tuple(d[k])
        return cls(**d)


def _announce(event: str, **kw) -> None:
    sys.stdout.write(json.dumps({"event": event, "role": "servo", "pid": os.getpid(), **kw}) + "\n")
    sys.stdout.flush()


def _warm(setup, loop) -> None:
    """Compile every kernel a tick runs, on throw-away objects (no zenoh, no record)."""
    from protocol import codec

    codec.warm_up()
    codec.encode(loop.state)
    loop.warm_up()
    d = setup.drive()
    from .drive import EncoderSample

    s = EncoderSample()
    d.open(0)
    d.enable(0)
    for i in range(1, 4):
        d.read(i * 1_000_000, s)
        d.write(np.zeros(6), i * 1_000_000)
    d.close(4_000_000)
    loop.initial_dynamics(s.position_m, np.zeros(6))
    loop.initial_dynamics(None, None, pose=setup.model.home)
    if loop.probe is not None:
        loop.probe(np.zeros(len(R.COLUMNS)))


STALL_LIST_MAX = 100


def _stall_list(cols) -> list:
    """``[[t_s, late_ms], ...]``: the stalls (``loop.STALL_NS``), in time order (the longest 100 if more).

    ``t_s`` is the record's own value, not rounded: a supervisor stop on the tick that ended a
    stall carries the same ``t_s`` and compares equal to it (``experiments.metrics.stall_before_stop``).
    """
    late = cols["wake_late_us"] if cols["t_s"].size else np.zeros(0)
    i = np.flatnonzero(late > STALL_NS * 1e-3)
    if i.size > STALL_LIST_MAX:
        i = np.sort(i[np.argsort(late[i])[-STALL_LIST_MAX:]])
    return [[float(cols["t_s"][j]), round(float(late[j]) * 1e-3, 3)] for j in i]


def summarize_servo(loop, link, hist, rt_applied: dict, reason: str, run_dir: Path) -> dict:
    cols = R.load_record(run_dir)
    new = cols["snap_new"] > 0 if cols["t_s"].size else np.zeros(0, bool)

    def pct(a):
        a = np.asarray(a, float)
        a = a[np.isfinite(a)]
        if a.size == 0:
            return {"p50": None, "p99": None, "max": None}
        return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}

    st = loop.stats
    return {
        "run_id": loop.run_id,
        "exit_reason": reason,
        "ticks": st.ticks,
        "deadline_misses": st.deadline_misses,
        "end_wake_late_us": st.end_late_ns * 1e-3,  # a stall that ended the run (no tick after it)
        "reentries": loop.ctl.reentries,
        "overruns": st.overruns,
        "stalls": {"count": st.stalls, "longest_ms": st.longest_stall_ms, "list": _stall_list(cols)},
        "limited_ticks": st.limited_ticks,
        "snapshots_used": st.snapshots_used,
        "fallbacks": st.fallbacks,
        "supervisor": loop.supervisor.describe() if loop.supervisor is not None else None,
        "rearms": None if loop.rearm is None else {"count": loop.rearm.count, "history": loop.rearm.history},
        "period_us": pct(cols["dt_us"][1:]),
        "wake_latency_us": pct(cols["wake_late_us"]),
        "tick_compute_us": pct(cols["compute_us"]),
        "stage_us": {k: pct(cols[f"{k}_us"]) for k in ("read", "poll", "update", "write", "publish")},
        "drive_prepare_us": pct(cols["prepare_us"]),  # Drive.prepare, in the wait before each tick
        "staleness_ms": pct(cols["staleness_ms"]),
        "transport_us": pct(cols["snap_transport_us"][new]),
        "histograms": {"period_us": hist.period.summary(), "wake_latency_us": hist.wake.summary()},
        "link": link.counts,
        "drive_state": loop.drive.state.name,
        "rt": rt_applied,
        "t0_ns": loop.t0_ns,
    }


def build_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = p or argparse.ArgumentParser(prog="python -m servo_loop", description=__doc__.split("\n")[0])
    p.add_argument("--run-dir", required=True, help="run directory: servo_config.json in, record and servo.json out")
    p.add_argument("--config", default=None, help=f"configuration file (default RUN_DIR/{CONFIG_NAME})")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="zenoh endpoint of the dynamics server (overrides the configuration)")
    p.add_argument("--namespace", default=None, help="key-expression namespace (overrides the configuration)")
    p.add_argument("--autostart", action="store_true",
                   help="start when the dynamics server is alive instead of waiting for a launcher's start")
    return p


def main(argv=None, args=None) -> int:
    a = args if args is not None else build_parser().parse_args(argv)
    run_dir = Path(a.run_dir)
    try:
        if run_dir.exists() and not run_dir.is_dir():
            raise ParameterError("--run-dir", a.run_dir, "must be a directory, not an existing file")
        cfg_path = Path(a.config) if a.config else run_dir / CONFIG_NAME
        if not a.config and not cfg_path.is_file():
            raise ParameterError("--run-dir", a.run_dir, f"must be a run directory holding {CONFIG_NAME} "
                                                         "(or give --config)")
        if not cfg_path.is_file():
            raise ParameterError("--config", str(cfg_path), "must be an existing servo configuration (JSON)")
        try:
            text = cfg_path.read_text()
        except (OSError, UnicodeDecodeError) as e:
            raise ParameterError("--config", str(cfg_path), f"must be a readable text file ({e})") from None
        cfg = ServoProcessConfig.from_json(text, source=str(cfg_path))
        if a.connect:
            cfg = dataclasses.replace(cfg, connect=tuple(a.connect))
        if a.namespace is not None:
            cfg = dataclasses.replace(cfg, namespace=a.namespace)
        if a.autostart:
            cfg = dataclasses.replace(cfg, autostart=True)
        return run(cfg, run_dir)
    except ParameterError as e:
        sys.stderr.write(f"servo: error: {e}\n")
        return 2


def run(cfg: ServoProcessConfig, run_dir: Path) -> int:
    import zenoh

    from protocol.codec import DecodeError, decode_control
    from protocol.keys import Keys
    from protocol.messages import ServoState, new_run_id
    from protocol.zenoh_config import listening_endpoints, open_session, secure_settings

    from .clock import RealClock
    from .loop import NullLink, ServoLoop
    from .run_setup import RunConfig, RunSetup
    from .startup_dynamics import StartupDynamics
    from .telemetry import LoopHistograms, TelemetryPublisher
    from .zenoh_link import ZenohLink

    # ---- everything validated before anything starts
    setup = RunSetup(RunConfig.from_dict(cfg.run))
    rt = RtSettings(**{**cfg.rt, "cpus": tuple(cfg.rt.get("cpus", ()))})
    keys = Keys(cfg.namespace)
    settings = secure_settings(cfg.auth_file, listen=cfg.listen, connect=cfg.connect, allow_remote=cfg.allow_remote)
    run_id = cfg.run_id or new_run_id()
    drive = setup.drive()
    probe = None
    if hasattr(drive, "plant"):
        from hil.factory import make_truth_probe

        probe = make_truth_probe(drive)
    stop = {"requested": False, "reason": "end of run"}

    def on_signal(signum, frame):
        stop["requested"] = True
        stop["reason"] = signal.Signals(signum).name

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # kill -USR1 PID: every thread's stack to stderr
    run_dir.mkdir(parents=True, exist_ok=True)
    hist = LoopHistograms()
    state = ServoState.empty()
    clock = RealClock(spin_us=effective_spin_us(rt))
    warm_loop = ServoLoop(setup.loop_cfg, setup.drive(), NullLink(), clock, Controller(setup.controller_cfg),
                          setup.legs, R.MemoryRecord(1), StartupDynamics(setup.model), probe=probe, state_msg=state,
                          compensator=setup.compensator(), supervisor=setup.supervisor())
    _warm(setup, warm_loop)

    main_cpu = os.environ.get("SPM_SERVO_MAIN_CPU")  # experiment hook, see below
    if main_cpu is not None:
        others = set(range(os.cpu_count() or 1)) - {int(main_cpu)}
        os.sched_setaffinity(0, others or {int(main_cpu)})  # zenoh's threads inherit this
    session = open_session(settings)
    if main_cpu is not None:
        os.sched_setaffinity(0, {int(main_cpu)})  # the loop thread alone
    link = tele = token = ctl = None
    try:
        link = ZenohLink(session, keys, run_id)
        ctl = session.declare_subscriber(keys.control, zenoh.handlers.FifoChannel(16))
        rec = R.FileRecord(run_dir, meta={"run_id": run_id, "role": "servo"}, every=cfg.record_every)
        loop = ServoLoop(dataclasses.replace(setup.loop_cfg, stale_after_ms=cfg.stale_after_ms,
                                             fallback_after_ms=cfg.fallback_after_ms),
                         drive, link, clock, Controller(setup.controller_cfg), setup.legs, rec,
                         StartupDynamics(setup.model), run_id=run_id, probe=probe, state_msg=state, hist=hist,
                         compensator=setup.compensator(), supervisor=setup.supervisor(drive.peak_force_n),
                         rearm=None if cfg.rearm is None else Rearm(RearmPolicy(**cfg.rearm)))
        truth = (lambda: drive.plant.pose) if probe is not None else None
        tele = TelemetryPublisher(session, keys.telemetry, run_id, hist, truth_pose=truth)

        def telemetry(lp, k):
            tele(lp, k)
            m = ctl.try_recv()
            while m is not None:
                try:
                    rc = decode_control(m.payload.to_bytes())
                    if rc.run_id == run_id and rc.command in ("stop", "shutdown"):
                        stop["requested"] = True
                        stop["reason"] = f"run control {rc.command}: {rc.reason}"
                except DecodeError:
                    pass
                m = ctl.try_recv()
            if stop["requested"]:
                lp.stop_requested = True

        loop.telemetry = telemetry
        token = session.liveliness().declare_token(keys.alive_servo)
        _announce("ready", endpoints=listening_endpoints(session), run_id=run_id, namespace=cfg.namespace)
        # ---- wait for the start
        deadline = time.monotonic() + cfg.start_timeout_s
        started = False
        while not stop["requested"] and time.monotonic() < deadline:
            link.start(0)
            if cfg.autostart and link.server_alive:
                started = True
                break
            m = ctl.try_recv()
            if m is not None:
                try:
                    rc = decode_control(m.payload.to_bytes())
                    if rc.run_id == run_id and rc.command == "start":
                        started = True
                        break
                    if rc.run_id == run_id and rc.command in ("stop", "shutdown"):
                        stop["requested"] = True
                        stop["reason"] = f"run control {rc.command} before start"
                except DecodeError:
                    pass
            time.sleep(0.002)
        if not started:
            if not stop["requested"]:
                stop["reason"] = "no start within start_timeout_s"
            rec.close()
            _announce("done", run_id=run_id, reason=stop["reason"], ran=False)
            return 0 if stop["requested"] else 3
        rt_applied = apply_rt(rt)
        rt_applied["spin_us"] = clock.spin_ns * 1e-3
        try:
            loop.stop_requested = stop["requested"]
            loop.run()
        finally:
            release_rt(rt)
        for sig in (signal.SIGTERM, signal.SIGINT):  # shutting down already: a late signal must not kill
            signal.signal(sig, signal.SIG_IGN)      # the process while it writes its results
        reason = stop["reason"] if stop["requested"] else (loop.stats.stopped_reason or "end of run")
        summary = summarize_servo(loop, link, hist, rt_applied, reason, run_dir)
        (run_dir / "servo.json").write_text(json.dumps(summary, indent=1, default=float) + "\n")
        _announce("done", run_id=run_id, reason=reason, ran=True, ticks=loop.stats.ticks)
        return 0
    finally:
        for h in (tele, token, ctl):
            try:
                if h is not None:
                    (h.close if hasattr(h, "close") else h.undeclare)()
            except Exception:  # noqa: BLE001
                pass
        session.close()
