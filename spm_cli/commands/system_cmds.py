"""``spm launch``, ``spm servo``, ``spm dynamics-server``: the two-process real-time system."""

from __future__ import annotations

from ..args import add_json
from ..run_args import _number, add_run_options, limited, run_fields


def launch_table(s: dict) -> str:
    from .sim_cmd import summary_table

    lp = s["loop"]
    lines = [summary_table(s)]
    lines.append(f"loop: {lp['ticks']} ticks, period us p50 {lp['period_us']['p50']:.1f} p99 {lp['period_us']['p99']:.1f} "
                 f"max {lp['period_us']['max']:.0f}; wake latency us p50 {lp['wake_latency_us']['p50']:.1f} "
                 f"p99 {lp['wake_latency_us']['p99']:.1f} max {lp['wake_latency_us']['max']:.0f}; "
                 f"deadline misses {lp['deadline_misses']}; tick compute us p50 {lp['tick_compute_us']['p50']:.1f}"
                 + (f" (plus the drive's prepare in the wait, p50 {lp['drive_prepare_us']['p50']:.1f})"
                    if (lp.get("drive_prepare_us") or {}).get("p50") is not None else ""))
    st = s.get("stalls") or {}
    tr, dc = s["transport_us"], s["dynamics_compute_us"]
    lines.append(f"snapshot publish->use us p50 {tr['p50']:.0f} p99 {tr['p99']:.0f}; dynamics compute us p50 "
                 f"{dc.get('p50', float('nan')):.1f} p99 {dc.get('p99', float('nan')):.1f}; stalls > 5 ms: "
                 f"{st.get('count')} (longest {st.get('longest_ms', 0):.1f} ms)")
    b = s.get("boundary_exits")
    if b:
        lines.append(f"ticks outside the boundary layer: {b['ticks_outside']}, of which {b['not_near_stall']} not within "
                     f"{b['window_ms']:g} ms after a stall")
    a = s.get("rms_error_away_from_stalls")
    if a and a.get("x_mm") is not None:
        lines.append(f"rms error away from stalls ({100 * a['fraction_of_ticks']:.0f}% of ticks not within "
                     f"{a['after_ms']:g} ms after one): x {a['x_mm']:.3f} y {a['y_mm']:.3f} z {a['z_mm']:.3f} mm")
    sn = s.get("snapshots") or {}
    if sn:
        lines.append(f"snapshots: published {sn.get('published')}, used {sn.get('used')}, rejected "
                     f"{sn.get('rejected') or 'none'}")
    early = s.get("ended_early")
    if early:
        lines.append("ENDED EARLY: " + "; ".join(f"{p}: {why}" for p, why in early["processes"].items()))
    rej = {p: {k: v for k, v in (r or {}).items() if v} for p, r in (s.get("run_control_rejected") or {}).items()}
    if any(rej.values()):
        lines.append("run-control messages refused: " + "; ".join(f"{p} {r}" for p, r in rej.items() if r))
    lines.append(f"exit code {s.get('exit_code')} (processes {s['exit_codes']}), left running: "
                 f"{s.get('left_running') or 'nothing'}; run directory {s['run_dir']}")
    return "\n".join(lines)


def add_launch_options(p) -> None:
    add_run_options(p)
    p.add_argument("--dynamics-timing", default="pc:2:3",
                   help="dynamics server cycle: pc:A:B (default pc:2:3, the paper's PC), pc-normal:MEAN:SD, period:P, "
                        "fast (ms)")
    p.add_argument("--publish-delay", default="none", help="injected delay of each snapshot at the server's publisher: "
                                                            "none, const:D, uniform:A:B, normal:MEAN:SD (ms)")
    p.add_argument("--drop-probability", type=limited("--drop-probability"), default=0.0,
                   help="injected probability of dropping a snapshot")
    p.add_argument("--extra-compute", default="none", help="injected extra compute time per dynamics cycle (as "
                                                           "--publish-delay)")
    p.add_argument("--rt", action="store_true", help="opt-in real-time settings for the servo: SCHED_FIFO, CPU "
                                                     "affinity, mlockall, gc freeze")
    p.add_argument("--rt-priority", type=limited("--rt-priority"), default=80)
    p.add_argument("--rt-cpus", default="", help="comma-separated CPUs for the servo loop with --rt")
    p.add_argument("--spin-us", type=limited("--spin-us"), default=None,
                   help="spin before each 1 ms deadline, sleep before that (default: the whole period; 300 with "
                        "--rt, where a whole-period spin would be throttled by the kernel)")
    p.add_argument("--namespace", default=None, help="zenoh key namespace (default: a fresh one per run)")
    p.add_argument("--auth-file", default=None, help="a credentials file of your own (spm credentials DIR; e.g. "
                                                     "with TLS for two hosts); default: fresh ones for each run")
    p.add_argument("--no-plots", action="store_true", help="do not write plots into the run directory")


def launch_options(args):
    import os

    from experiments.launch import LaunchOptions
    from spm_model import OptionError

    n = os.cpu_count() or 1
    try:
        cpus = tuple(int(c) for c in args.rt_cpus.split(",") if c.strip())
    except ValueError:
        raise OptionError("--rt-cpus", args.rt_cpus, f"must be comma-separated CPU numbers in 0..{n - 1}") from None
    if not all(0 <= c < n for c in cpus):
        raise OptionError("--rt-cpus", args.rt_cpus, f"must be comma-separated CPU numbers in 0..{n - 1}")
    return LaunchOptions(**{**run_fields(args), "dynamics_timing": args.dynamics_timing,
                            "publish_delay": args.publish_delay, "drop_probability": float(args.drop_probability),
                            "extra_compute": args.extra_compute, "rt": args.rt, "rt_priority": int(args.rt_priority),
                            "rt_cpus": cpus, "spin_us": args.spin_us, "namespace": args.namespace, "auth_file": args.auth_file,
                            "plots": not args.no_plots})


class Launch:
    name = "launch"
    help = "run the dynamics server and the servo as two real processes over zenoh (default: the paper's 10 s run)"

    def add_arguments(self, p):
        add_launch_options(p)

    def run(self, args):
        from experiments.launch import launch

        from ..main import emit_json

        from ..progress import ProgressLine

        opts = launch_options(args)
        line = ProgressLine(opts.duration_s, "launch ", enabled=None if not args.json else False)

        def show(summary):  # as soon as it is written, before the figures are drawn
            line.done()
            if args.json:
                emit_json(summary)
            else:
                print(launch_table(summary), flush=True)

        summary = launch(opts, on_summary=show, progress=line.update_from_telemetry if line.enabled else None)
        return summary.get("exit_code", 1)  # experiments.launch.EXIT_*: documented in docs/experiments.md


class Servo:
    name = "servo"
    help = "the servo process alone (normally started by spm launch)"

    def add_arguments(self, p):
        from servo_loop.cli import build_parser

        build_parser(p)

    def run(self, args):
        from servo_loop.process import main

        return main(args=args)


class DynamicsServer:
    name = "dynamics-server"
    help = "the dynamics server process alone (normally started by spm launch)"

    def add_arguments(self, p):
        from dynamics_server.cli import build_parser

        build_parser(p)

    def run(self, args):
        from dynamics_server.process import main

        return main(args=args)


class Credentials:
    name = "credentials"
    help = "write fresh credentials (every role's password, owner-only files) for hand-started or two-host runs"

    def add_arguments(self, p):
        p.add_argument("directory", help="where to write credentials.json and users.txt (created, mode 0700)")
        p.add_argument("--tls-ca", default=None, help="TLS: the root CA certificate (PEM) both hosts trust")
        p.add_argument("--tls-cert", default=None, help="TLS: this node's certificate (PEM)")
        p.add_argument("--tls-key", default=None, help="TLS: this node's private key (PEM)")
        p.add_argument("--force", action="store_true", help="replace credentials already in DIRECTORY")
        add_json(p)

    def run(self, args):
        from pathlib import Path

        from protocol.credentials import FILE_NAME, check_private, create_credentials
        from protocol.zenoh_config import TlsSettings
        from spm_model import OptionError

        from ..main import emit_json

        d = Path(args.directory)
        if d.exists() and not d.is_dir():
            raise OptionError("directory", args.directory, "must be a directory (or not exist yet)")
        if (d / FILE_NAME).exists() and not args.force:
            raise OptionError("directory", args.directory, f"already holds {FILE_NAME}: give --force to replace "
                                                           "them (every process of a run must then get the new file)")
        tls = None
        given = {"--tls-ca": args.tls_ca, "--tls-cert": args.tls_cert, "--tls-key": args.tls_key}
        if any(v is not None for v in given.values()):
            missing = [k for k, v in given.items() if v is None]
            if missing:
                raise OptionError(missing[0], None, "TLS needs all of --tls-ca, --tls-cert and --tls-key")
            for k, v in given.items():
                if not Path(v).is_file():
                    raise OptionError(k, v, "must be an existing PEM file")
            check_private("--tls-key", Path(args.tls_key))  # readable by its owner only, like the passwords
            t = TlsSettings(str(Path(args.tls_ca).resolve()), str(Path(args.tls_cert).resolve()),
                            str(Path(args.tls_key).resolve()))
            tls = {"root_ca_certificate": t.root_ca_certificate, "certificate": t.certificate,
                   "private_key": t.private_key, "mutual": t.mutual, "verify_name_on_connect": t.verify_name_on_connect}
        path = create_credentials(d, tls=tls)
        if args.json:
            emit_json({"credentials": str(path), "tls": tls is not None})
        else:
            print(f"credentials for the roles servo, dynamics, launcher, monitor: {path} (mode 0600; give it to "
                  "every process of the run with --auth-file)")
        return 0


COMMANDS = [Launch(), Servo(), DynamicsServer(), Credentials()]


MONITOR_EPILOG = """\
what it watches: by default the newest launch run directory under runs/ (where
spm launch puts its runs); --run-dir DIR one of your own (spm launch --out DIR;
it need not exist yet); --next the first run directory made after the monitor
started; --connect with --namespace a system started by hand. It waits until
the run is ready and ends by itself within 2 s of the run's end, leaving the
final figures on the terminal. On a terminal: one screen of 80 columns (q or
Ctrl-C leaves); otherwise a line a second; --json: one object at the end.

exit codes:
  0    watched the run live until it ended (or for --duration)
  2    bad input, refused before anything started
  5    the run had already ended (or was abandoned) before it could be watched
  6    --duration ran out before any telemetry came
  130  left before the run's end (Ctrl-C, q, SIGTERM)
"""


class Monitor:
    name = "monitor"
    help = ("show a run live on one 80-column screen (loop timing, staleness, tracking errors, s against the "
            "boundary layer, drive and supervisor, stalls)")

    def add_arguments(self, p):
        import argparse
        import textwrap

        p.formatter_class = argparse.RawDescriptionHelpFormatter  # the epilog's table as written
        p.description = textwrap.fill(self.help, 80)
        p.epilog = MONITOR_EPILOG  # experiments.monitor.EXIT_CODES (tests/unit/test_monitor.py keeps them equal)
        p.add_argument("--run-dir", default=None, metavar="DIR",
                       help="the run directory of an spm launch (default: the newest under runs/); waits for it to "
                            "exist and get ready")
        p.add_argument("--next", action="store_true",
                       help="wait for the next run: the first launch run directory under runs/ made after now")
        p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                       help="zenoh endpoint(s) of a system started by hand (with --namespace)")
        p.add_argument("--namespace", default=None, help="key namespace (with --connect)")
        p.add_argument("--auth-file", default=None, help="the run's credentials file (default with a run directory: "
                                                          "the run's own, from launch.json); the monitor's role "
                                                          "publishes nothing")
        p.add_argument("--duration", type=_number("--duration", 0, 86400, "s", lo_open=True), default=None,
                       help="stop after watching this many seconds, counted once connected to the run (default: "
                            "until the run ends)")
        add_json(p)

    def run(self, args):
        from pathlib import Path

        from experiments import run_dirs
        from experiments.monitor import Target, display_for, read_launch_info, watch
        from protocol.keys import validate_namespace
        from protocol.zenoh_config import secure_settings
        from spm_model import OptionError

        from ..main import emit_json

        if args.run_dir is not None and args.connect:
            raise OptionError("--connect", ",".join(args.connect), "cannot be combined with --run-dir: give one")
        if args.next and (args.run_dir is not None or args.connect):
            name, value = ("--run-dir", args.run_dir) if args.run_dir is not None else ("--connect", args.connect[0])
            raise OptionError(name, value, "cannot be combined with --next (which waits for the next run "
                                           "directory under runs/)")
        if args.namespace is not None and not args.connect:
            raise OptionError("--namespace", args.namespace, "needs --connect (a run directory names its own)")
        if args.connect:
            if args.namespace is None:
                raise OptionError("--connect", args.connect[0], "needs --namespace")
            ns = validate_namespace(args.namespace)
            # endpoints and credentials checked before connecting
            secure_settings(args.auth_file, role="monitor", namespace=ns, listen=(), connect=tuple(args.connect))
            target = Target("connect", endpoints=tuple(args.connect), namespace=ns, auth_file=args.auth_file)
        else:
            if args.auth_file is not None:
                secure_settings(args.auth_file, role="monitor", listen=(), connect=())
            run_dir = None
            if args.run_dir is not None:
                run_dir = Path(args.run_dir)
                up = next((q for q in (run_dir, *run_dir.parents) if q.exists()), None)
                if up is not None and not up.is_dir():
                    raise OptionError("--run-dir", args.run_dir, "must be a run directory, or a path where spm launch "
                                                                 f"--out can make one ({up} is not a directory)")
                if run_dirs.launch_run_dirs(run_dir):
                    raise OptionError("--run-dir", args.run_dir, "holds run directories (launch-*) itself: give one "
                                                                 "of them, or leave --run-dir out for the newest")
                state, _ = run_dirs.run_status(run_dir)
                if state == "ready":
                    read_launch_info(run_dir)  # a malformed launch.json is refused before anything is shown
            pick = "given" if run_dir is not None else ("next" if args.next else "newest")
            target = Target(pick, run_dir=run_dir, auth_file=args.auth_file)
        res = watch(target, args.duration, display_for(args.json))
        if args.json:
            emit_json(res)
        return res["exit_code"]  # experiments.monitor.EXIT_*: documented in docs/experiments.md and above


COMMANDS.append(Monitor())


class Soak:
    name = "soak"
    help = "run the two-process system continuously and watch memory, deadline misses and snapshot losses"

    def add_arguments(self, p):
        p.add_argument("--minutes", type=limited("--minutes"), default=10.0,
                       help="how long (default 10)")
        p.add_argument("--controller", default="enhanced", choices=["conventional", "enhanced", "pid"])
        p.add_argument("--trajectory", default="aggressive:0.6",
                       help="a periodic trajectory (default aggressive:0.6, the aggressive one at 0.6 Hz; see "
                            "docs/experiments.md for why not 1.2)")
        p.add_argument("--disturbance", default="none", metavar="forces|base-motion|none|FILE.csv",
                       help="default none (margin for the catch-up after this VM's stalls; docs/experiments.md)")
        p.add_argument("--no-rearm", action="store_true",
                       help="end at the first supervisor stop instead of re-arming (servo_loop/rearm.py)")
        p.add_argument("--sample", type=_number("--sample", 1, 600, "s"), default=10.0,
                       help="resident-memory sampling period (s)")
        p.add_argument("--out", default=None, metavar="DIR", help="run directory")
        add_json(p)

    def run(self, args):
        from pathlib import Path

        from experiments.soak import soak
        from servo_loop.run_setup import csv_option
        from servo_loop.trajectory import trajectory_from_option
        from spm_model import OptionError

        from ..main import emit_json

        try:  # a trajectory that cannot run for --minutes (the paper's: 10 s) fails here, not as "--duration"
            csv_option("--trajectory", args.trajectory, trajectory_from_option, args.trajectory, args.minutes * 60.0)
        except OptionError as e:
            if e.name != "--duration":
                raise
            raise OptionError("--trajectory", args.trajectory, f"cannot run for --minutes {args.minutes:g}: "
                                                                  f"{e.allowed}") from None
        res = soak(args.minutes, Path(args.out) if args.out else None, args.controller, args.trajectory, args.sample,
                   disturbance=args.disturbance, rearm=not args.no_rearm, log=lambda m: print(m, file=__import__("sys").stderr))
        if args.json:
            emit_json(res)  # with the RSS series (every --sample s): a slow leak shows as a slope
        else:
            print(f"soak {args.minutes:g} min: ran {res['ran_minutes']:.2f} min "
                  f"({'completed' if res['completed'] else 'NOT completed: ' + str(res['supervisor'])}), "
                  f"exit codes {res['exit_codes']}, left running {res['left_running'] or 'nothing'}")
            for role, r in res["rss"].items():
                print(f"  {role:16s} RSS {r['start_mb']:.1f} -> {r['end_mb']:.1f} MB (growth {r['growth_mb']:+.1f} MB)")
            print(f"  deadline misses per minute: {res['deadline_misses_per_minute']} "
                  f"(trend {res['misses_trend_per_minute2']} per min^2)")
            print(f"  snapshots: {res['snapshots']}")
            r = res.get("rearms") or {}
            if r.get("count"):
                print(f"  re-armed {r['count']} times after: "
                      + ", ".join(f"{h['reason']} at {h['t_s']:.1f} s" for h in r["history"]))
        ok = res["exit_codes"] == {"servo": 0, "dynamics_server": 0} and not res["left_running"] and res["completed"]
        return 0 if ok else 1


COMMANDS.append(Soak())
