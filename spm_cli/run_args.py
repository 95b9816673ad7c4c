"""The run options ``spm simulate`` and ``spm launch`` share, parsed into ``RunOptions``."""

from __future__ import annotations

import argparse
import math

from spm_model import OptionError

from .args import add_json


def limited(option: str):
    """A number parser for a run option, with the one limit ``servo_loop.options.LIMITS`` gives it."""
    from servo_loop.options import LIMITS

    lim = LIMITS[option]
    b = lim.bounds()
    return _number(option, b["lo"], b["hi"], lim.unit, integer=lim.integer, lo_open=lim.lo_open)


def _number(option: str, lo: float, hi: float, unit: str, integer: bool = False, lo_open: bool = False):
    def parse(text: str):
        try:
            v = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if integer else 'a number'}; "
                                             f"allowed: {_range(lo, hi, lo_open)} {unit}") from None
        if not math.isfinite(v) or v > hi or v < lo or (lo_open and v == lo):
            raise argparse.ArgumentTypeError(f"{text!r} is outside the allowed {_range(lo, hi, lo_open)} {unit}")
        return v

    parse.__name__ = option
    parse.bounds = {"lo": lo, "hi": hi, "lo_open": lo_open, "integer": integer}  # for tests/unit/test_bad_options.py
    return parse


def _range(lo, hi, lo_open):
    return f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"


def add_run_options(p) -> None:
    p.add_argument("--controller", default="enhanced", choices=["conventional", "enhanced", "pid"],
                   help="the servo's controller (default: enhanced SMC, the paper's)")
    p.add_argument("--trajectory", default="paper", metavar="paper|aggressive|FILE.csv",
                   help="command: eq. (21), a ~1 Hz workspace-spanning motion (aggressive:F at F Hz, at most "
                        "1.2), or a CSV of timed poses (header t,x,y,z,alpha,beta,gamma: s from 0, strictly "
                        "increasing; m from home; deg), interpolated by a natural cubic spline through every row "
                        "(continuous velocity and acceleration, zero acceleration at the first and last row); a CSV "
                        "must last the whole --duration")
    p.add_argument("--disturbance", default="forces", metavar="forces|base-motion|none|FILE.csv",
                   help="eq. (22.a) forces at the centroid, eq. (22.b) base motion, nothing, or a CSV table")
    p.add_argument("--duration", type=limited("--duration"), default=10.0,
                   help="run length in seconds (default 10, the paper's)")
    p.add_argument("--seed", type=limited("--seed"), default=0,
                   help="seed of every random choice (timing models, injected jitter)")
    p.add_argument("--payload-error", type=limited("--payload-error"), default=0.0,
                   help="the plant's payload is (1 + this) x what the controller believes (default 0)")
    add_drive_options(p)
    p.add_argument("--plot", metavar="DIR", default=None, help="write the paper's Figures 4-7 as PNG files here")
    p.add_argument("--out", metavar="DIR", default=None, help="write summary.json and the per-tick record here")
    add_json(p)


def add_drive_options(p) -> None:
    """``--drive`` and ``--drive-option``: the drive factory and its settings (``docs/writing_a_drive.md``)."""
    from servo_loop.options import DEFAULT_DRIVE, DRIVES

    p.add_argument("--drive", default=DEFAULT_DRIVE, metavar="NAME|module:callable",
                   help=f"the drive: {', '.join(DRIVES)} (default {DEFAULT_DRIVE}, the HIL plant), or a factory of your "
                        "own, module:callable taking a servo_loop.drive.DriveRequest (docs/writing_a_drive.md)")
    p.add_argument("--drive-option", action="append", default=[], metavar="KEY=VALUE",
                   help="a setting for the drive's factory (repeatable), e.g. channel=can0")


def drive_options(args) -> dict:
    """``--drive-option KEY=VALUE ...`` as a dict; a malformed or repeated key is an OptionError."""
    out = {}
    for item in args.drive_option or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip() or key.strip() in out:
            raise OptionError("--drive-option", item, "must be KEY=VALUE, each KEY once")
        out[key.strip()] = value
    return out


def run_fields(args) -> dict:
    """The ``RunConfig`` fields the shared options set."""
    return dict(controller=args.controller, trajectory=args.trajectory, disturbance=args.disturbance,
                duration_s=float(args.duration), seed=int(args.seed), payload_error=float(args.payload_error),
                out_dir=args.out, plot_dir=args.plot, drive=args.drive, drive_options=drive_options(args))
