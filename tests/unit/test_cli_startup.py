"""The command line starts light: ``--help`` of every command imports none of the heavy libraries, ``--version``.

``spm CMD --help`` must answer in well under a second (issue 14: <= 0.5 s here); what makes it
slow is importing numpy, numba, matplotlib or zenoh, so that is what is checked (timing itself
belongs in benchmarks). Each case runs in a fresh interpreter.
"""

import subprocess
import sys

import pytest

from spm_cli.commands import ALL

HEAVY = ("numpy", "numba", "matplotlib", "zenoh", "scipy", "distributed")
PROBE = """
import sys
from spm_cli.main import main
try:
    main(sys.argv[1:])
except SystemExit:
    pass
print(",".join(m for m in {heavy!r} if m in sys.modules), file=sys.stderr)
"""


def _loaded(*argv) -> list[str]:
    p = subprocess.run([sys.executable, "-c", PROBE.format(heavy=HEAVY), *argv], capture_output=True, text=True,
                       timeout=120)
    return [m for m in p.stderr.strip().splitlines()[-1].split(",") if m] if p.stderr.strip() else []


@pytest.mark.parametrize("cmd", [""] + [c.name for c in ALL])
def test_help_imports_no_heavy_library(cmd):
    assert _loaded(*([cmd] if cmd else []), "--help") == []


def test_version():
    from spm_cli.main import version

    p = subprocess.run([sys.executable, "-m", "spm_cli.main", "--version"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and p.stdout.strip() == f"spm {version()}" and version().count(".") >= 2


def test_bench_sections_are_named_in_the_command_line():
    from experiments.bench import SECTIONS
    from spm_cli.commands.bench import SECTION_NAMES

    assert tuple(sorted(SECTIONS)) == SECTION_NAMES


@pytest.mark.parametrize("cmd", ["simulate", "launch", "sweep", "study"])
def test_trajectory_help_documents_the_csv_spline_and_length(cmd):
    """How a CSV trajectory is interpolated, and that it must last the run, is in --help (issue 14)."""
    from spm_cli.main import build_parser

    sub = dict(build_parser()._subparsers._group_actions[0].choices)[cmd]
    opt = "--trajectory" if cmd in ("simulate", "launch") else "--trajectories"
    (action,) = [a for a in sub._actions if opt in a.option_strings]
    assert "spline" in action.help and "--duration" in action.help
