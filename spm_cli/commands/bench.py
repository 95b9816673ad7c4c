"""``spm bench``: kernel, loop and transport benchmarks (medians after warm-up)."""

from __future__ import annotations

from ..args import add_json


#: experiments.bench.SECTIONS' names, here so that ``spm bench --help`` imports no numpy (a test keeps them equal)
SECTION_NAMES = ("loop", "model", "servo", "transport")


class Bench:
    name = "bench"
    help = "benchmarks: medians after warm-up in microseconds, kernels against their numpy references"

    def add_arguments(self, p):
        p.add_argument("--quick", action="store_true", help="fewer repetitions (a smoke run, noisier figures)")
        p.add_argument("--only", action="append", choices=SECTION_NAMES, help="run only this section (repeatable)")
        add_json(p)

    def run(self, args):
        from experiments.bench import run

        from ..main import emit_json

        res = run(args.only, quick=args.quick)
        if args.json:
            emit_json(res)
        else:
            for k, v in res.items():
                print(f"{k:32s} {v}")
        return 0


COMMANDS = [Bench()]
