"""``spm study``: Monte Carlo studies of the paper's claims (distributions over seeds, payload, disturbance, ...)."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

from spm_model import OptionError, ValidationError

from ..args import add_json
from ..run_args import _number
from .sweep_cmd import _check, _floats, _names, add_scheduler, engine_line, interrupted, run_failed


class Study:
    name = "study"
    help = ("Monte Carlo study of the paper's claims: N draws per cell (seeds, payload error, disturbance scale, "
            "trajectory, timing model) for each controller: medians, 95 percent intervals, claim probabilities")

    def add_arguments(self, p):
        p.add_argument("file", metavar="FILE", nargs="?", default=None,
                       help="a study file (.toml; .yaml/.yml if PyYAML is installed); options override it. "
                            "Default: the paper's claims over 200 draws x payload errors 0, 0.1, 0.2 x both SMCs")
        p.add_argument("--quick", action="store_true",
                       help="shrink the study for CI: at most 3 draws per cell, runs of at most 4 s, tolerance "
                            "ages 0 and 200 ms")
        p.add_argument("--out", default=None, metavar="DIR",
                       help="study directory (default runs/study-TIME); rerun with the same DIR to resume")
        p.add_argument("--draws", type=_number("--draws", 1, 100000, "", integer=True), default=None,
                       help="draws per controller and cell (default 200)")
        p.add_argument("--seed", type=_number("--seed", 0, 2 ** 32 - 1, "", integer=True), default=None,
                       help="the study seed; each draw's seeds derive from it (numpy SeedSequence)")
        p.add_argument("--controllers", default=None, help="comma list of enhanced,conventional,pid")
        p.add_argument("--trajectories", default=None,
                       help="comma list of paper, aggressive, aggressive:F (Hz), FILE.csv (a CSV: as in spm simulate "
                            "--help, spline-interpolated, lasting the whole --duration)")
        p.add_argument("--payload-errors", default=None,
                       help="comma list of payload error fractions or uniform:A:B ranges drawn per draw")
        p.add_argument("--disturbance-scales", default=None,
                       help="comma list of disturbance amplitude scales (1: the paper's) or uniform:A:B ranges")
        p.add_argument("--timing", default=None,
                       help="comma list of timing models of the dynamics (--staleness of spm simulate; default pc:2:3)")
        p.add_argument("--disturbance", default=None, metavar="forces|base-motion|none|FILE.csv",
                       help="the disturbance whose amplitudes the scales multiply (default forces, eq. 22.a)")
        p.add_argument("--duration", type=_number("--duration", 0, 600, "s", lo_open=True), default=None,
                       help="seconds per run (default 10; --quick 4)")
        p.add_argument("--tolerance-ages", default=None,
                       help="constant snapshot ages in ms for each draw's staleness tolerance (comma list with 0; "
                            "'none' for no tolerance runs; default 0,50,200,500)")
        p.add_argument("--workers", type=_number("--workers", 1, 64, "", integer=True), default=None,
                       help="parallel simulations of the local process pool (default: every core)")
        add_scheduler(p)
        p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
        add_json(p)

    def run(self, args):
        from experiments import study as S
        from experiments.executors import RunFailed, engine_from_options
        from hil.disturbance import disturbance_from_option
        from servo_loop.run_setup import RunConfig, RunSetup, check_dir_option, csv_option

        from ..main import emit_json

        # ---- every option validated before anything runs
        out = Path(args.out) if args.out else Path("runs") / f"study-{time.strftime('%Y%m%d-%H%M%S')}"
        check_dir_option("--out", args.out)
        fields = S.load_study_file(args.file) if args.file is not None else {}
        try:
            spec = S.StudySpec(**fields)
        except ValidationError as e:
            if args.file is None:
                raise
            raise OptionError(e.name, e.value, f"{e.allowed} (in {args.file})") from None
        if args.quick:
            spec = S.quick_spec(spec)
        changes = {}
        if args.draws is not None:
            changes["draws"] = int(args.draws)
        if args.seed is not None:
            changes["seed"] = int(args.seed)
        if args.controllers is not None:
            changes["controllers"] = _names("--controllers", args.controllers)
        if args.trajectories is not None:
            changes["trajectories"] = _names("--trajectories", args.trajectories)
        if args.timing is not None:
            changes["timing"] = _names("--timing", args.timing)
        if args.payload_errors is not None:
            changes["payload_errors"] = S._level_text("--payload-errors", args.payload_errors, *S.PAYLOAD_RANGE)
        if args.disturbance_scales is not None:
            changes["disturbance_scales"] = S._level_text("--disturbance-scales", args.disturbance_scales,
                                                          *S.SCALE_RANGE)
        if args.disturbance is not None:
            changes["disturbance"] = args.disturbance
        if args.duration is not None:
            changes["duration_s"] = float(args.duration)
        if args.tolerance_ages is not None:
            changes["tolerance_ages_ms"] = (() if args.tolerance_ages.strip() == "none"
                                            else _floats("--tolerance-ages", args.tolerance_ages))
        spec = dataclasses.replace(spec, **changes)
        for tr in spec.trajectories:  # the command over the whole run (length, stroke)
            _check(RunSetup, RunConfig(trajectory=tr, disturbance="none", duration_s=spec.duration_s))
        _check(csv_option, "--disturbance", spec.disturbance, disturbance_from_option, spec.disturbance)
        engine = engine_from_options(args.scheduler, args.workers)
        # ---- run
        try:
            res = S.run_study(spec, out, engine=engine, progress=not args.no_progress)
        except KeyboardInterrupt:
            return interrupted("study", out)
        except RunFailed as e:
            return run_failed("study", out, e)
        res["out_dir"] = str(out)
        if args.json:
            emit_json(res)
            return 0
        print(f"study {spec.name!r}: {res['draws_total']} draws, {res['points']} runs in {res['wall_s']:.0f} s -> "
              f"{out}/study.json, draws.csv, plots/")
        print(f"  {engine_line(res['engine'])}")
        for c in res["cells"]:
            f = c["figures"]

            def iv(k, spec_=".3g"):
                v = f.get(k)
                return "n/a" if not v else f"{v['median']:{spec_}} [{v['lo']:{spec_}}, {v['hi']:{spec_}}]"

            print(f"  {c['controller']:12s} {c['label']}: RMS x {iv('rms_x_mm')} mm, y {iv('rms_y_mm')} mm, "
                  f"max|s| {iv('max_abs_s')} m/s, peak {iv('peak_force_n', '.0f')} N")
            claims = ", ".join(f"{k} {'n/a' if v is None else f'{v:.2f}'}" for k, v in c["claims"].items())
            print(f"  {'':12s}   P(claim): {claims}")
            t = c.get("tolerance_ms")
            if t and t.get("median") is not None:
                print(f"  {'':12s}   tolerance {t['median']:g} ms [{t['lo']:g}, {t['hi']:g}]")
        return 0


COMMANDS = [Study()]
