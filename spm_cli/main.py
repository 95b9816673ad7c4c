"""The ``spm`` console script: one entry point, one subcommand per job.

Every subcommand that reports takes ``--json`` and then prints exactly one JSON object on
stdout (diagnostics go to stderr). Invalid input exits with code 2 and one line on stderr
naming the parameter, the value and what is allowed.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

from spm_model import SetupError, ValidationError

from . import commands


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports a usage error as a single line and exit code 2."""

    def error(self, message: str):  # noqa: D401
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def _jsonable(o):
    import numpy as np

    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    if isinstance(o, (np.floating, float)):
        f = float(o)
        return f if math.isfinite(f) else None
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, np.bool_):
        return bool(o)
    return o


def emit_json(obj) -> None:
    """Print ``obj`` as the one JSON object of a ``--json`` run (non-finite numbers become null)."""
    sys.stdout.write(json.dumps(_jsonable(obj), allow_nan=False) + "\n")
    sys.stdout.flush()


def version() -> str:
    """The installed distribution's version (``stewart-rt``), or the source tree's when not installed."""
    from importlib import metadata

    try:
        return metadata.version("stewart-rt")
    except metadata.PackageNotFoundError:
        return "0+unknown"


class _Version(argparse.Action):
    """``--version``, looked up only when asked for (importlib.metadata costs ~0.1 s of every start)."""

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"spm {version()}")
        parser.exit()


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The ``spm`` parser. ``only``: add the options of that subcommand alone (the others get their name and
    help line), so that ``spm CMD --help`` and a run import only what ``CMD`` needs; None: every subcommand's."""
    p = OneLineParser(prog="spm", description="Stewart platform real-time control: model, simulation, "
                                              "two-process servo and dynamics server, experiments.")
    p.add_argument("--version", action=_Version, nargs=0, help="print the version and exit")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    sub.required = True
    for cmd in commands.ALL:
        sp = sub.add_parser(cmd.name, help=cmd.help, description=cmd.help)
        if only is None or cmd.name == only:
            cmd.add_arguments(sp)
        sp.set_defaults(_cmd=cmd)
    return p


def _command_named(argv: list[str]) -> str | None:
    """The subcommand ``argv`` names (its first word that is one), or None."""
    names = {c.name for c in commands.ALL}
    for a in argv:
        if not a.startswith("-"):
            return a if a in names else None
    return None


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    name = _command_named(argv)
    parser = build_parser(only=name) if name is not None else build_parser(only="")
    args = parser.parse_args(argv)
    try:
        return int(args._cmd.run(args) or 0)
    except (ValidationError, SetupError) as e:
        sys.stderr.write(f"spm {args.command}: error: {e}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write(f"spm {args.command}: interrupted\n")
        return 130


if __name__ == "__main__":
    sys.exit(main())
