"""``spm report DIR``: a self-contained HTML report and a Markdown twin of a run, sweep or study directory."""

from __future__ import annotations

from ..args import add_json


class Report:
    name = "report"
    help = ("write DIR/report.html (self-contained, figures embedded) and DIR/report.md for a run directory "
            "(spm simulate/launch --out), a sweep directory (spm sweep --out) or a study directory (spm study --out)")

    def add_arguments(self, p):
        p.add_argument("dir", metavar="DIR", help="the run, sweep or study directory")
        p.add_argument("--out", metavar="FILE.html", default=None,
                       help="write the HTML here instead of DIR/report.html (the Markdown goes beside it)")
        p.add_argument("--replot", action="store_true",
                       help="redraw the figures into DIR/plots even if they are there already")
        add_json(p)

    def run(self, args):
        from experiments.report import write_report

        from ..main import emit_json

        if args.out is not None:  # the HTML's directory is created: no file may be in its way
            from pathlib import Path

            from spm_model import OptionError

            for parent in Path(args.out).parents:
                if parent.exists():
                    if not parent.is_dir():
                        raise OptionError("--out", args.out, f"must be a file name in a directory "
                                                                f"({str(parent)!r} is a file)")
                    break
        out = write_report(args.dir, args.out, replot=args.replot)
        if args.json:
            emit_json(out)
        else:
            print(f"{out['kind']} report: {out['html']} and {out['markdown']} ({len(out['figures'])} figures)")
        return 0


COMMANDS = [Report()]
