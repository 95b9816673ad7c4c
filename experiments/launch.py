"""``spm launch``: the two real processes, started, run, stopped and summarized.

Validates every option first (nothing starts on bad input), creates the run directory,
starts the dynamics server and then the servo as two OS processes, each in its own process
group, reads each one's ``ready`` line (its real zenoh endpoints), connects its own session
to both and waits until both liveliness tokens are present, sends ``start``, waits for the
servo to finish its run, then shuts the server down. On Ctrl-C / SIGTERM it sends ``stop`` to
the servo (which disables the drive first), then shuts the server down; anything still alive
after the grace period is killed with its whole process group. It leaves no process behind.

The run directory holds ``launch.json`` (options and endpoints), ``servo_config.json``,
the servo's per-tick record (``record.bin``/``record.npy``), ``servo.json``,
``dynamics_server.json``, both processes' stderr, ``summary.json`` and plots.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dynamics_server.process import CONFIG_NAME as SERVER_CONFIG_NAME
from dynamics_server.process import ServerConfig
from dynamics_server.timing import CycleTiming, DelayModel
from servo_loop import record as rec
from servo_loop.process import CONFIG_NAME, ServoProcessConfig
from servo_loop.rt import RtSettings
from servo_loop.run_setup import RunConfig, RunSetup
from servo_loop import options as run_limits
from spm_model import OptionError

from . import fieldbus_launch, metrics
from .run_dirs import CREDENTIALS_DIR, default_run_dir

#: ``spm launch`` / ``spm demo`` exit codes (documented in docs/experiments.md)
from .exit_codes import (EXIT_BAD_INPUT, EXIT_ENDED_EARLY, EXIT_FAILED, EXIT_INTERRUPTED,  # noqa: E402,F401
                         EXIT_OK, EXIT_SUPERVISOR_STOP)


@dataclass(frozen=True)
class LaunchOptions(RunConfig):
    """``RunConfig`` plus the real system's options (timing, injected faults, real-time, security)."""

    dynamics_timing: str = "pc:2:3"
    publish_delay: str = "none"
    drop_probability: float = 0.0
    extra_compute: str = "none"
    rt: bool = False
    rt_priority: int = 80
    rt_cpus: tuple = ()
    spin_us: float | None = None  # see servo_loop.rt: None = whole period, or 300 us with --rt
    namespace: str | None = None  # default: a fresh one per run, so parallel runs never cross-talk
    auth_file: str | None = None
    ready_timeout_s: float = 120.0
    stale_after_ms: float = 20.0
    fallback_after_ms: float = 250.0
    plots: bool = True
    record_every: int = 1  # keep one tick in N of the per-tick record (long soak runs)
    rearm: bool = False  # re-arm after a supervisor stop (servo_loop.rearm; soak runs only)

    def __post_init__(self):
        super().__post_init__()
        CycleTiming.parse(self.dynamics_timing, "--dynamics-timing")
        DelayModel.parse(self.publish_delay, "--publish-delay")
        DelayModel.parse(self.extra_compute, "--extra-compute")
        run_limits.check("--drop-probability", self.drop_probability)
        RtSettings(enabled=self.rt, priority=self.rt_priority, cpus=tuple(self.rt_cpus), spin_us=self.spin_us)
        if self.namespace is not None:
            from protocol.keys import validate_namespace

            validate_namespace(self.namespace)
        if self.auth_file is not None:  # malformed or unsafe credentials fail here, before anything starts
            from protocol.zenoh_config import secure_settings

            secure_settings(self.auth_file, role="launcher")
        run_limits.check("--record-every", self.record_every, "record_every")
        run_limits.check("--ready-timeout", self.ready_timeout_s, "ready_timeout_s")
        run_limits.check("--stale-after", self.stale_after_ms, "stale_after_ms")
        run_limits.check("--fallback-after", self.fallback_after_ms, "fallback_after_ms")


class Child:
    """One child process in its own process group, its ready line read by a thread."""

    def __init__(self, name: str, argv: list, run_dir: Path, env=None, **popen):
        """``popen``: further ``subprocess.Popen`` arguments (the tests add ``cwd``, ``preexec_fn``)."""
        self.name = name
        self.err_path = Path(run_dir) / f"{name}.stderr"
        self.err = open(self.err_path, "wb")
        self.p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=self.err, start_new_session=True, env=env,
                                  **popen)
        self.lines: list[dict] = []
        self._cv = threading.Condition()
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self):
        for raw in self.p.stdout:
            try:
                d = json.loads(raw)
            except ValueError:
                continue
            with self._cv:
                self.lines.append(d)
                self._cv.notify_all()
        with self._cv:
            self._cv.notify_all()

    def wait_event(self, event: str, timeout_s: float) -> dict | None:
        end = time.monotonic() + timeout_s
        with self._cv:
            while True:
                for d in self.lines:
                    if d.get("event") == event:
                        return d
                left = end - time.monotonic()
                if left <= 0 or self.p.poll() is not None and not self._t.is_alive():
                    return None
                self._cv.wait(min(left, 0.2))

    def signal(self, sig) -> None:
        if self.p.poll() is None:
            try:
                os.killpg(self.p.pid, sig)
            except ProcessLookupError:
                pass

    def finish(self, grace_s: float) -> int:
        """Wait up to ``grace_s``; then SIGTERM the group, then SIGKILL it. Returns the exit code."""
        try:
            return self.p.wait(grace_s)
        except subprocess.TimeoutExpired:
            self.signal(signal.SIGTERM)
        try:
            return self.p.wait(5.0)
        except subprocess.TimeoutExpired:
            self.signal(signal.SIGKILL)
            return self.p.wait(5.0)
        finally:
            self.err.close()

    def __enter__(self) -> "Child":
        return self

    def __exit__(self, *exc) -> None:
        """Leave nothing behind: a child still running is stopped (SIGTERM, then SIGKILL), stragglers killed."""
        if self.p.poll() is None:
            self.signal(signal.SIGTERM)
            self.finish(5.0)
        self.signal(signal.SIGKILL)  # stragglers in the group (none expected)
        self.err.close()

    def group_alive(self) -> bool:
        try:
            os.killpg(self.p.pid, 0)
            return True
        except ProcessLookupError:
            return False
        except PermissionError:
            return True


def _run_dir(opts: LaunchOptions) -> Path:
    if opts.out_dir:
        return Path(opts.out_dir)
    return default_run_dir(time.strftime("%Y%m%d-%H%M%S"), os.getpid())


def launch(opts: LaunchOptions, log=lambda s: print(s, file=sys.stderr), watch=None, on_summary=None,
           progress=None) -> dict:
    """Run the two-process system once; returns the summary dict (also written to the run directory).

    ``watch(pids: dict)`` is called about every 50 ms while the run goes (the soak test samples
    resident memory with it). ``on_summary(summary)`` is called as soon as the summary is
    written, before the figures are drawn (the command line prints it then); if it returns False no
    figures are drawn. ``progress(t)``
    (a ``Telemetry`` or None) is called about every 0.25 s while the run goes, with the servo's
    newest telemetry (a live progress line). The summary's ``phases_s``: ``startup`` (to both
    processes ready), ``run`` (start command to the servo's last tick), ``summary`` (from the
    last tick to the summary written) and, once drawn, ``figures``.
    """
    setup = RunSetup(opts)  # validates the trajectory (stroke), controller and drive options up front
    fieldbus = fieldbus_launch.plan(opts.drive, opts.drive_options, int(round(setup.period_s * 1e9)), log)
    if fieldbus is not None:  # --drive canopen: the run's own CAN bus, and the drive node as a third process
        opts = fieldbus_launch.with_fieldbus_options(opts, fieldbus)
    run_dir = _run_dir(opts)
    run_dir.mkdir(parents=True, exist_ok=True)
    from protocol.credentials import create_credentials
    from protocol.messages import new_run_id

    run_id = new_run_id()
    ns = opts.namespace or f"spm/run{run_id:016x}"
    # every run its own credentials (a 0700 directory, 0600 files) unless the user brings theirs
    auth_file = opts.auth_file or str(create_credentials(run_dir / CREDENTIALS_DIR))
    base = {f.name for f in dataclasses.fields(RunConfig)}
    run_cfg = {k: v for k, v in dataclasses.asdict(opts).items() if k in base}
    servo_cfg = ServoProcessConfig(run=run_cfg, namespace=ns, rt={"enabled": opts.rt, "priority": opts.rt_priority,
                                                                  "cpus": list(opts.rt_cpus), "spin_us": opts.spin_us},
                                   auth_file=auth_file, run_id=run_id, stale_after_ms=opts.stale_after_ms,
                                   fallback_after_ms=opts.fallback_after_ms, record_every=opts.record_every,
                                   rearm={} if opts.rearm else None)
    (run_dir / CONFIG_NAME).write_text(servo_cfg.to_json() + "\n")
    launch_info = {"options": {k: (v if not isinstance(v, float) or math.isfinite(v) else None)
                               for k, v in dataclasses.asdict(opts).items()},
                   "namespace": ns, "run_id": run_id, "run_dir": str(run_dir), "credentials": auth_file}
    server_cfg = ServerConfig(namespace=ns, timing=opts.dynamics_timing, seed=opts.seed,
                              publish_delay=opts.publish_delay, drop_probability=opts.drop_probability,
                              extra_compute=opts.extra_compute, run_dir=str(run_dir), auth_file=auth_file,
                              run_id=run_id)
    (run_dir / SERVER_CONFIG_NAME).write_text(server_cfg.to_json() + "\n")
    py = sys.executable
    server_argv = [py, "-m", "dynamics_server", "--config", str(run_dir / SERVER_CONFIG_NAME)]
    interrupted = {"sig": None}
    with contextlib.ExitStack() as stack:
        _catch_signals(stack, interrupted)
        t_start = time.monotonic()
        log(f"spm launch: starting the dynamics server and the servo{' and the drive node' if fieldbus else ''} "
            f"(3-4 s with the kernels compiled by make install; without, numba compiles them first) ...")
        node = _start_drive_node(stack, fieldbus, run_dir, opts) if fieldbus is not None else None
        server = stack.enter_context(Child("dynamics_server", server_argv, run_dir))
        ready_s = server.wait_event("ready", opts.ready_timeout_s)
        if ready_s is None:
            raise RuntimeError(f"the dynamics server did not become ready (see {run_dir}/dynamics_server.stderr)")
        servo_argv = [py, "-m", "servo_loop", "--run-dir", str(run_dir)]
        for ep in ready_s["endpoints"]:
            servo_argv += ["--connect", ep]
        servo = stack.enter_context(Child("servo", servo_argv, run_dir,
                                          env=fieldbus.servo_env() if fieldbus is not None else None))
        ready_v = servo.wait_event("ready", opts.ready_timeout_s)
        if ready_v is None:
            raise RuntimeError(f"the servo did not become ready (see {run_dir}/servo.stderr)")
        launch_info["endpoints"] = {"dynamics_server": ready_s["endpoints"], "servo": ready_v["endpoints"]}
        launch_info["pids"] = {"dynamics_server": server.p.pid, "servo": servo.p.pid}
        if node is not None:
            launch_info["pids"]["drive_node"] = node.p.pid
        (run_dir / "launch.json").write_text(json.dumps(launch_info, indent=1) + "\n")
        session, control = _control_session(stack, ns, ready_s["endpoints"] + ready_v["endpoints"], auth_file)
        if not _wait_liveliness(session, ns, timeout_s=10.0):
            raise RuntimeError("both processes announced ready but their liveliness tokens did not appear")
        t_ready = time.monotonic()
        log(f"spm launch: both processes ready after {t_ready - t_start:.1f} s; running "
            f"{setup.duration_s:g} s ({run_dir})")
        telemetry = _telemetry_ring(stack, session, ns) if progress is not None else None
        _send(control, run_id, "start", "launcher")
        t_go = time.monotonic()
        next_progress = t_go
        deadline = time.monotonic() + setup.duration_s + 30.0
        stop_sent = 0.0
        term_sent = False
        while servo.p.poll() is None and time.monotonic() < deadline:
            if interrupted["sig"] is not None and not stop_sent:
                log("spm launch: interrupted; stopping the servo (drive disabled first)")
                _send(control, run_id, "stop", f"launcher got {signal.Signals(interrupted['sig']).name}")
                stop_sent = time.monotonic()
            if stop_sent and time.monotonic() - stop_sent > 5.0 and not term_sent:
                servo.signal(signal.SIGTERM)  # the stop message went unheard: the signal does the same
                term_sent = True
            if watch is not None:
                watch(launch_info["pids"])
            if telemetry is not None and time.monotonic() >= next_progress:
                next_progress += 0.25
                progress(_newest_telemetry(telemetry))
            time.sleep(0.05)
        t_servo_done = time.monotonic()
        rc_servo = servo.finish(15.0)
        server_left_first = server.p.poll() is not None  # it ended before the launcher asked it to
        node_left_first = node is not None and node.p.poll() is not None
        _send(control, run_id, "shutdown", "run over")
        rc_server = server.finish(10.0)
        rc_node = _stop_drive_node(node, fieldbus.reaction_s if rc_servo != 0 else 0.0) if node is not None else None
        summary = summarize_run(run_dir, setup, opts, rc_servo, rc_server, interrupted["sig"])
        summary["left_running"] = [c.name for c in (server, servo, node) if c is not None and c.group_alive()]
        if node is not None:
            _fieldbus_summary(summary, run_dir, rc_node)
        summary["ended_early"] = ended_early(summary, interrupted["sig"] is not None, server_left_first,
                                             node_left_first)
        summary["exit_code"] = exit_code(summary)
        t_last_tick = _last_tick_monotonic(run_dir, summary, t_servo_done)
        summary["phases_s"] = {"startup": t_ready - t_start, "run": t_last_tick - t_go,
                               "summary": time.monotonic() - t_last_tick}
        (run_dir / "summary.json").write_text(json.dumps(summary, indent=1, default=float) + "\n")
    figures = on_summary(summary) if on_summary is not None else True
    if opts.plots and summary.get("ticks") and figures is not False:
        t0 = time.monotonic()
        log(f"spm launch: drawing the figures into {run_dir / 'plots'} ...")
        n = _plots(run_dir, summary, setup)
        summary["phases_s"]["figures"] = time.monotonic() - t0
        log(f"spm launch: {n} figures drawn in {summary['phases_s']['figures']:.1f} s")
        (run_dir / "summary.json").write_text(json.dumps(summary, indent=1, default=float) + "\n")
    return summary


def _last_tick_monotonic(run_dir: Path, summary: dict, fallback: float) -> float:
    """The launcher's ``time.monotonic()`` of the servo's last tick (one host, one CLOCK_MONOTONIC)."""
    try:
        servo = json.loads((run_dir / "servo.json").read_text())
        return (int(servo["t0_ns"]) + float(summary["loop"]["ticks"]) * 1e6) * 1e-9
    except (OSError, ValueError, KeyError, TypeError):
        return fallback


def _telemetry_ring(stack: contextlib.ExitStack, session, ns: str):
    """The servo's telemetry, newest only (a ring of one), for the progress line."""
    import zenoh

    from protocol.keys import Keys

    return stack.enter_context(session.declare_subscriber(Keys(ns).telemetry, zenoh.handlers.RingChannel(1)))


def _newest_telemetry(sub):
    from protocol.codec import DecodeError, decode_telemetry

    smp = sub.try_recv()
    if smp is None:
        return None
    try:
        return decode_telemetry(smp.payload.to_bytes())
    except DecodeError:
        return None


def ended_early(summary: dict, interrupted: bool, server_left_first: bool,
                node_left_first: bool = False) -> dict | None:
    """``{"process", "why", "processes"}`` when a process ended the run early, for a reason other than the run's
    end or the user's stop; ``processes`` maps every such process to its reason, ``process`` is the first.

    The servo: any end but the run's end, a supervisor stop (or a failed re-arm) and, when the
    user interrupted the launcher, the launcher's own stop; so a SIGTERM sent to the servo alone,
    or a run-control stop the launcher never sent, is named. The server: leaving before the
    launcher's ``shutdown`` (its own summary says why, e.g. a run-control message or a signal).
    The drive node (``--drive canopen``): leaving before the servo ended and the launcher stopped it.
    """
    codes = summary.get("exit_codes") or {}
    found = {}
    why = summary.get("servo_exit_reason")
    if why is None and codes.get("servo") not in (0, None):
        found["servo"] = f"exit code {codes.get('servo')} without a summary"
    elif why is not None:
        own = why == "end of run" or why.startswith(("supervisor:", "re-arm failed"))
        if not own and not (interrupted and why.startswith("run control stop: launcher got")):
            found["servo"] = why
    if server_left_first:
        found["dynamics_server"] = (summary.get("dynamics_server_exit_reason")
                                    or f"exit code {codes.get('dynamics_server')}")
    if node_left_first:
        found["drive_node"] = f"exit code {codes.get('drive_node')} before the servo ended"
    if not found:
        return None
    first = next(iter(found))
    return {"process": first, "why": found[first], "processes": found}


def exit_code(summary: dict) -> int:
    """The launch's exit code (the ``EXIT_*`` table at the top of this module)."""
    codes = summary.get("exit_codes") or {}
    clean = (codes.get("servo") == 0 and codes.get("dynamics_server") == 0 and codes.get("drive_node", 0) == 0
             and not summary.get("left_running"))
    if summary.get("interrupted_by"):
        return EXIT_INTERRUPTED if clean else EXIT_FAILED
    if summary.get("ended_early"):
        return EXIT_ENDED_EARLY
    if not clean:
        return EXIT_FAILED
    if summary.get("supervisor_stop_s") is not None:
        return EXIT_SUPERVISOR_STOP
    return EXIT_OK


def _start_drive_node(stack: contextlib.ExitStack, fieldbus, run_dir: Path, opts: LaunchOptions) -> Child:
    """The run's CAN bus (its namespace, removed last) and the drive node on it, ready (``--drive canopen``)."""
    stack.enter_context(fieldbus.bus())
    node = stack.enter_context(Child("drive_node", fieldbus.node_argv(run_dir, opts.disturbance, opts.payload_error),
                                     run_dir))
    if node.wait_event("ready", opts.ready_timeout_s) is None:
        raise RuntimeError(f"the drive node did not become ready (see {run_dir}/drive_node.stderr)")
    return node


def _stop_drive_node(node: Child, reaction_s: float) -> int:
    """After the servo (which disabled the drive and set the node pre-operational): SIGTERM, it records and exits.

    ``reaction_s``: a servo that did not end cleanly left the node to its own reaction to a lost
    master; it is given that long to take it (and record it) first.
    """
    if reaction_s > 0:
        try:
            node.p.wait(reaction_s)
        except subprocess.TimeoutExpired:
            pass
    node.signal(signal.SIGTERM)
    return node.finish(10.0)


def _fieldbus_summary(summary: dict, run_dir: Path, rc_node) -> None:
    """The summary's ``drive`` keys and the node's exit code (``experiments.fieldbus_launch``)."""
    servo = json.loads((run_dir / "servo.json").read_text()) if (run_dir / "servo.json").exists() else {}
    summary["exit_codes"]["drive_node"] = rc_node
    summary["drive"] = fieldbus_launch.drive_summary(run_dir, servo.get("t0_ns"), summary.get("supervisor"))


def _catch_signals(stack: contextlib.ExitStack, interrupted: dict) -> None:
    """SIGINT and SIGTERM set ``interrupted["sig"]`` (the launcher then stops the servo cleanly) until ``stack`` ends."""

    def on_signal(signum, frame):
        interrupted["sig"] = signum

    for sig in (signal.SIGINT, signal.SIGTERM):
        stack.callback(signal.signal, sig, signal.signal(sig, on_signal))


def _control_session(stack: contextlib.ExitStack, ns, endpoints, auth_file):
    """The launcher's own session to both processes and its run-control publisher, held by ``stack``."""
    import zenoh

    from protocol.keys import Keys
    from protocol.zenoh_config import open_session, secure_settings

    s = stack.enter_context(open_session(secure_settings(auth_file, role="launcher", namespace=ns, listen=(),
                                                         connect=tuple(endpoints))))
    pub = stack.enter_context(s.declare_publisher(Keys(ns).control, express=True,
                                                  congestion_control=zenoh.CongestionControl.BLOCK))
    return s, pub


def _wait_liveliness(session, ns, timeout_s: float) -> bool:
    import zenoh

    from protocol.keys import Keys

    k = Keys(ns)
    seen = set()
    end = time.monotonic() + timeout_s
    with session.liveliness().declare_subscriber(k.alive_any, zenoh.handlers.FifoChannel(64), history=True) as sub:
        while time.monotonic() < end and not {k.alive_servo, k.alive_dynamics} <= seen:
            ev = sub.try_recv()
            if ev is None:
                time.sleep(0.01)
                continue
            if ev.kind == zenoh.SampleKind.PUT:
                seen.add(str(ev.key_expr))
    return {k.alive_servo, k.alive_dynamics} <= seen


def _send(pub, run_id, command, reason):
    from protocol.codec import encode
    from protocol.messages import RunControl

    for _ in range(3):  # idempotent; repeated in case a subscriber was still matching
        pub.put(encode(RunControl(run_id, command, time.monotonic_ns(), reason)))
        time.sleep(0.02)


def _reject_keys():
    from protocol.codec import DECODE_REASONS
    from protocol.gate import REJECTION_REASONS

    return set(DECODE_REASONS) | set(REJECTION_REASONS)


REJECT_KEYS = _reject_keys()


def _pct(a, keys=(50, 99)):
    return metrics.percentiles(a, keys)


def summarize_run(run_dir: Path, setup: RunSetup, opts: LaunchOptions, rc_servo, rc_server, sig) -> dict:
    """The ``spm simulate`` summary keys from the servo's record, plus the real system's timing."""
    out = {"run_dir": str(run_dir), "exit_codes": {"servo": rc_servo, "dynamics_server": rc_server},
           "interrupted_by": signal.Signals(sig).name if sig else None}
    servo = json.loads((run_dir / "servo.json").read_text()) if (run_dir / "servo.json").exists() else {}
    server = json.loads((run_dir / "dynamics_server.json").read_text()) \
        if (run_dir / "dynamics_server.json").exists() else {}
    if not (run_dir / "record.json").exists():
        out["error"] = "the servo wrote no record"
        return out
    cols = rec.load_record(run_dir)
    if cols["t_s"].size == 0:
        out["error"] = "the servo's record is empty"
        return out
    applied = applied_force(cols, setup, opts)
    s = metrics.summarize(cols, opts.controller, setup.controller_cfg.smc.s0_mps, setup.period_s, applied,
                          peak_force_limit_n=setup.model.params.actuator.peak_force_n)
    new = cols["snap_new"] > 0
    s.update({
        "trajectory": setup.legs.name,
        "disturbance": opts.disturbance,
        "dynamics_timing": opts.dynamics_timing,
        "staleness_model": f"measured (server timing {opts.dynamics_timing})",
        "loop": {"period_us": _pct(cols["dt_us"][1:]), "wake_latency_us": _pct(cols["wake_late_us"]),
                 "deadline_misses": servo.get("deadline_misses"), "ticks": int(cols["t_s"].size),
                 "overruns": servo.get("overruns"), "tick_compute_us": _pct(cols["compute_us"]),
                 "tick_cpu_us": _pct(cols["tick_cpu_us"]),  # the same read -> publish in the thread's CPU time
                 # the drive's own work for the next sample, done while the loop waits (Drive.prepare):
                 # the simulated drive's plant integration, outside the tick's read -> publish
                 "drive_prepare_us": _pct(cols["prepare_us"])},
        "staleness_ms": _pct(cols["staleness_ms"]),
        "transport_us": {k: v for k, v in _pct(cols["snap_transport_us"][new]).items()},
        "dynamics_compute_us": {k: v for k, v in (server.get("compute_us") or {}).items()},
        "dynamics_cycle_us": server.get("cycle_us"),
        # the keys (count, longest ms); servo.json also lists each stall with its time
        "stalls": {k: v for k, v in servo["stalls"].items() if k in ("count", "longest_ms")}
        if servo.get("stalls") else None,
        "reentries": servo.get("reentries"),  # smooth re-entries after stalls (servo_loop.controllers)
        # a supervisor stop that came soon after a stall of this machine (a stall holds the last force)
        "supervisor_stop_after_stall": metrics.stall_before_stop(servo.get("supervisor"),
                                                                 (servo.get("stalls") or {}).get("list")),
        "boundary_exits": metrics.boundary_exits_vs_stalls(cols, setup.controller_cfg.smc.s0_mps),
        "rms_error_away_from_stalls": metrics.rms_away_from_stalls(cols),
        "snapshots": {"published": server.get("published"), "used": int(new.sum()),
                      "arrived": (servo.get("link") or {}).get("arrived"),
                      "superseded": (servo.get("link") or {}).get("superseded"),
                      "rejected": {k: v for k, v in (servo.get("link") or {}).items() if v and k in REJECT_KEYS}},
        "fallbacks": servo.get("fallbacks"),
        "supervisor": servo.get("supervisor"),
        "rearms": servo.get("rearms"),
        "rt": servo.get("rt"),
        "servo_exit_reason": servo.get("exit_reason"),
        "dynamics_server_exit_reason": server.get("exit_reason"),
        "run_control_rejected": {"servo": {k: v for k, v in (servo.get("run_control") or {}).items()
                                           if k != "accepted"},
                                 "dynamics_server": server.get("control_rejected")},
        "dynamics_server_id": server.get("server_id"),
        "run_dir": str(run_dir),
    })
    s.update({k: v for k, v in out.items() if k not in s})
    return s


def applied_force(cols, setup: RunSetup, opts: RunConfig) -> np.ndarray:
    """The disturbance's horizontal force on the plant's true upper body at each tick (N), (n, 2)."""
    from hil.factory import applied_force_xy

    return applied_force_xy(opts.disturbance, setup.model.params, opts.payload_error, cols["t_s"])


def _plots(run_dir: Path, summary: dict, setup: RunSetup) -> int:
    """The run's figures into ``run_dir/plots``; how many were drawn (0 and plots_error.txt on a failure)."""
    try:
        from .plots import run_figures

        cols = rec.load_record(run_dir)
        applied = applied_force(cols, setup, setup.cfg)
        return len(run_figures(run_dir, summary["controller"], setup.controller_cfg.smc.s0_mps, applied,
                               title=f"spm launch {run_dir.name}", cols=cols))
    except Exception as e:  # noqa: BLE001 -- plots are a convenience; the run's data is already written
        (run_dir / "plots_error.txt").write_text(f"{type(e).__name__}: {e}\n")
        return 0
