"""``spm drive-check``: the conformance suite against a factory the user names, one line per check, or JSON; exit 0 only if all pass."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from hil.conformance import DriveUnderTest
from hil.plant import Plant
from servo_loop.clock import VirtualClock

from tests.unit.test_conformance_checks import UnclippedDrive

REPO = Path(__file__).resolve().parents[2]
FACTORY = "tests.system.test_drive_check:unclipped"


def unclipped() -> DriveUnderTest:
    """A conformance factory (no arguments) of a drive that does not clip at its peak force."""
    d = UnclippedDrive(Plant())
    return DriveUnderTest(drive=d, clock=VirtualClock(start_ns=5_000_000_000), inject_fault=d.inject_fault,
                          still_tolerance_counts=0)


def test_a_drive_that_fails_a_check_is_reported_per_check_and_exits_1():
    r = subprocess.run([sys.executable, "-m", "spm_cli.main", "drive-check", "--drive", FACTORY, "--json"], cwd=REPO, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 1, r.stderr[-2000:]
    out = json.loads(r.stdout)  # exactly one JSON object on stdout
    assert set(out) == {"passed", "failed", "checks"}
    assert out["passed"] + out["failed"] == len(out["checks"]) >= 79
    assert all(set(c) == {"name", "ok", "detail"} for c in out["checks"])
    bad = sorted(c["name"] for c in out["checks"] if not c["ok"])
    check = "test_force_above_peak_is_limited_and_accelerates_no_faster"
    assert bad == [f"{check}[{FACTORY}-extend]", f"{check}[{FACTORY}-retract]"], bad
    assert all("above: " in c["detail"] for c in out["checks"] if not c["ok"])
