"""``spm sweep``: staleness and latency sweeps (deterministic simulation grids, or the real system)."""

from __future__ import annotations

import math
import time
from pathlib import Path

from spm_model import OptionError

from ..args import add_json
from ..run_args import _number


def add_scheduler(p) -> None:
    """``--scheduler``: the engine of a sweep or study (the local process pool unless given)."""
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT|local:N",
                   help="run the simulations on the Dask scheduler at tcp://HOST:PORT, or on an in-process Dask "
                        "cluster of N workers on 127.0.0.1 (local:N); default: $SPM_SCHEDULER if set, else the "
                        "local process pool. Needs the 'cluster' extra (distributed)")


def engine_line(engine: dict | None) -> str:
    """One line saying what ran the runs, and which of them were run again after a worker was lost."""
    if not engine:
        return ""
    if engine.get("kind") == "process-pool":
        return f"engine: local process pool, {engine.get('workers')} workers"
    text = f"engine: Dask at {engine.get('scheduler')} ({engine.get('workers')} workers at the start)"
    lost = engine.get("workers_lost") or 0
    if lost:
        n = engine.get("retried_runs")
        text += (f"; {lost} worker{'s' if lost != 1 else ''} lost, the {n} run{'s' if n != 1 else ''} "
                 f"{'they' if lost != 1 else 'it'} held run again by the scheduler")
    return text


def interrupted(command: str, out) -> int:
    import sys

    sys.stderr.write(f"\nspm {command}: interrupted; finished points are kept in {out}/points.jsonl - run "
                     f"the same command with --out {out} to resume (on any engine)\n")
    return 130


def run_failed(command: str, out, e) -> int:
    import sys
    import traceback

    sys.stderr.write("".join(traceback.format_exception(e.cause)))
    sys.stderr.write(f"spm {command}: error: {e}; the finished points are kept in {out}/points.jsonl\n")
    return 1


def _floats(option, text):
    try:
        vals = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise OptionError(option, text, "must be comma-separated numbers") from None
    if not vals or not all(math.isfinite(v) for v in vals):
        raise OptionError(option, text, "must be comma-separated finite numbers (at least one)")
    return vals


def _names(option, text):
    names = tuple(x.strip() for x in text.split(",") if x.strip())
    if not names:
        raise OptionError(option, text, "must be a comma list of at least one name")
    return names


# the singular option names the validators below report, to the sweep's list options
_LIST_OPTION = {"--controller": "--controllers", "--trajectory": "--trajectories", "--disturbance": "--disturbances"}


def _check(fn, *a, **kw):
    """``fn(*a, **kw)``; a OptionError naming a single-run option is reported under the sweep's list option."""
    try:
        return fn(*a, **kw)
    except OptionError as e:
        if e.name in _LIST_OPTION:
            raise OptionError(_LIST_OPTION[e.name], e.value, e.allowed) from None
        raise


def summary_lines(res: dict, out) -> list[str]:
    """The human summary of a sweep: runs, engine, the tolerance's definition and grid, each controller's."""
    from experiments.sweep import TOLERANCE_DEFINITION, grid_text, tolerance_text

    lines = [f"{res['points']} runs in {res['wall_s']:.0f} s -> {out}/results.csv, results.json, plots/"]
    if res.get("engine"):
        lines.append(f"  {engine_line(res['engine'])}")
    grids = res.get("tolerance_grid_ms") or {}
    nxt = res.get("tolerance_next_ms") or {}
    head = res.get("headline_case") or {}
    import textwrap

    lines += textwrap.wrap(res.get("tolerance_definition") or TOLERANCE_DEFINITION, 100, initial_indent="  ",
                           subsequent_indent="    ")
    same = len({tuple(g) for g in grids.values()}) == 1
    if grids and same:
        case = ", ".join(f"{k} {v}" for k, v in head.items()) if head else ""
        lines.append(f"  grid of constant snapshot ages: {grid_text(next(iter(grids.values())))}"
                     + (f" ({case})" if case else ""))
    for c, tol in res["tolerance_ms"].items():
        d = (res.get("doubled_at_ms") or {}).get(c)
        lines.append(f"  {c:13s} staleness tolerance {tolerance_text(tol, nxt.get(c))}"
                     + ("" if same or c not in grids else f" on the grid {grid_text(grids[c])}")
                     + f"; error doubled at: {'never within the grid' if d is None else f'{d:g} ms'}")
    for name, why in (res.get("figures_not_drawn") or {}).items():
        lines.append(f"  plots/{name} {why}")
    return lines


class Sweep:
    name = "sweep"
    help = "staleness sweeps: how stale may the dynamics be, and how much latency can the servo take?"

    def add_arguments(self, p):
        p.add_argument("--quick", action="store_true", help="a grid small enough for CI (2 s runs, 4 ages)")
        p.add_argument("--out", default=None, metavar="DIR", help="sweep directory (default runs/sweep-TIME); "
                                                                  "rerun with the same DIR to resume")
        p.add_argument("--workers", type=_number("--workers", 1, 64, "", integer=True), default=None,
                       help="parallel simulations of the local process pool (default: every core)")
        add_scheduler(p)
        p.add_argument("--controllers", default=None, help="comma list of conventional,enhanced,pid,frozen")
        p.add_argument("--trajectories", default=None, help="comma list of paper,aggressive,FILE.csv (a CSV: as in "
                                                               "spm simulate --help, spline-interpolated, lasting the "
                                                               "whole --duration)")
        p.add_argument("--ages", default=None, help="constant snapshot ages in ms (comma list, must include 0)")
        p.add_argument("--disturbances", default=None, help="comma list of forces,base-motion,none,FILE.csv")
        p.add_argument("--payload-errors", default=None, help="comma list of payload error fractions")
        p.add_argument("--compensation", default=None, help="comma list of none,velocity,pose")
        p.add_argument("--trace", action="append", default=[], metavar="RUN_DIR",
                       help="also replay the timing of a recorded spm launch run")
        from experiments.sweep import SWEEP_RUN_MAX_S

        p.add_argument("--duration", type=_number("--duration", 0, SWEEP_RUN_MAX_S, "s", lo_open=True), default=None,
                       help="seconds per run (default 10; --quick 2)")
        p.add_argument("--real", action="store_true", help="sweep injected snapshot delay on the real two-process "
                                                           "system (each point runs in real time)")
        p.add_argument("--delays", default="0,2,5,10,20,50,100", help="injected publish delays in ms for --real")
        p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
        add_json(p)

    def run(self, args):
        import dataclasses

        from experiments.executors import RunFailed, engine_from_options
        from experiments.sweep import SweepConfig, quick_config, real_sweep, sweep

        from ..main import emit_json

        from servo_loop.run_setup import RunConfig, RunSetup, check_dir_option, csv_option

        # ---- every option validated before anything runs
        out = Path(args.out) if args.out else Path("runs") / f"sweep-{time.strftime('%Y%m%d-%H%M%S')}"
        check_dir_option("--out", args.out)
        delays = _floats("--delays", args.delays)
        if any(d < 0 for d in delays):
            raise OptionError("--delays", args.delays, "injected delays must be >= 0 ms")
        cfg = quick_config() if args.quick else SweepConfig()
        changes = {}
        # (argument, SweepConfig field, option, parser) of the comma-separated grid axes
        for attr, field, opt, parse in (("controllers", "controllers", "--controllers", _names),
                                        ("trajectories", "trajectories", "--trajectories", _names),
                                        ("ages", "ages_ms", "--ages", _floats),
                                        ("disturbances", "disturbances", "--disturbances", _names),
                                        ("payload_errors", "payload_errors", "--payload-errors", _floats),
                                        ("compensation", "compensations", "--compensation", _names)):
            if getattr(args, attr) is not None:
                changes[field] = parse(opt, getattr(args, attr))
        if args.trace:
            changes["traces"] = tuple(args.trace)
        if args.duration is not None:
            changes["duration_s"] = float(args.duration)
        cfg = dataclasses.replace(cfg, **changes)
        if args.real and args.scheduler is not None:
            raise OptionError("--scheduler", args.scheduler, "runs simulated sweeps; --real runs the two processes "
                                                                "on this machine, one run at a time")
        engine = None if args.real else engine_from_options(args.scheduler, args.workers)
        if args.real:
            from experiments.launch import LaunchOptions

            controllers = cfg.controllers if args.controllers is not None else ("enhanced", "conventional")
            trajectory = cfg.trajectories[0] if args.trajectories is not None else "paper"
            duration = args.duration or (3.0 if args.quick else 10.0)
            # the simulated overlay real_sweep runs afterwards, and the real points (each a spm launch)
            SweepConfig(controllers=tuple(controllers), trajectories=(trajectory,), duration_s=duration, extend=False)
            for c in controllers:
                opts = _check(LaunchOptions, controller=c, trajectory=trajectory, duration_s=duration)
            _check(RunSetup, opts)  # the command over the whole run (length, stroke)
        else:
            from hil.disturbance import disturbance_from_option

            for tr in cfg.trajectories:  # the command over the whole run (length, stroke)
                _check(RunSetup, RunConfig(trajectory=tr, disturbance="none", duration_s=cfg.duration_s))
            for d in cfg.disturbances:
                _check(csv_option, "--disturbance", d, disturbance_from_option, d)
        # ---- run
        if args.real:
            res = real_sweep(out, delays_ms=delays, controllers=controllers, trajectory=trajectory,
                             duration_s=duration, progress=not args.no_progress)
        else:
            try:
                res = sweep(cfg, out, progress=not args.no_progress, engine=engine)
            except KeyboardInterrupt:
                return interrupted("sweep", out)
            except RunFailed as e:
                return run_failed("sweep", out, e)
        keys = ("controller", "trajectory", "staleness_ms", "period_ms", "rms_x_mm", "rms_y_mm", "rms_z_mm",
                "max_abs_s", "model", "disturbance", "payload_error", "compensation", "rms_pos_mm", "source")
        if args.json:
            emit_json({"rows": [{k: r.get(k) for k in keys} for r in res["rows"]],
                       "tolerance_ms": res["tolerance_ms"], "doubled_at_ms": res.get("doubled_at_ms"),
                       "tolerance_grid_ms": res.get("tolerance_grid_ms"),
                       "tolerance_next_ms": res.get("tolerance_next_ms"),
                       "tolerance_definition": res.get("tolerance_definition"),
                       "never_doubled_within_grid": res.get("never_doubled_within_grid"),
                       "headline_case": res.get("headline_case"), "points": res["points"], "wall_s": res["wall_s"],
                       "figures_not_drawn": res.get("figures_not_drawn"),
                       "engine": res.get("engine"), "out_dir": str(out)})
        else:
            print("\n".join(summary_lines(res, out)))
        return 0


COMMANDS = [Sweep()]
