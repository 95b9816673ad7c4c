"""The drive conformance suite, unchanged (``tests/unit/test_drive_conformance.py``), against the CANopen master and the drive node.

The suite runs in a subprocess under ``SPM_DRIVE_FACTORY=hil.canopen_factory:conformance_node``
(a namespace and a node process of its own, ``hil.canopen_factory``), so that its real-time
checks run as a user's would. The factory writes each test's timing evidence
(``SPM_CONFORMANCE_TIMING``): the latest wake-up past its deadline and how many TPDO sets came
back too late to be read. A failed check is run again (twice at most) only when that evidence
shows this VM spoiled it: a stall (a wake-up more than 5 ms late), or TPDOs that came back
after the next deadline's read, so that no drive could have had a new sample. Any other
failure, and one that fails three times, fails here with the suite's message and the evidence.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SUITE = "tests/unit/test_drive_conformance.py"
FACTORY = "hil.canopen_factory:conformance_node"
STALL_US = 5000.0  # servo_loop.loop.STALL_NS
ATTEMPTS = 3

pytestmark = pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None,
                                reason="the CAN namespace needs root and iproute2")


def _run(tmp: Path, tag: str, select: list[str] | None = None) -> tuple[dict, dict, str]:
    """Run the suite (or the ``select``ed node ids); ``({nodeid: (outcome, message)}, {nodeid: [evidence]}, output)``."""
    xml, timing = tmp / f"{tag}.xml", tmp / f"{tag}.timing.jsonl"
    args = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", f"--junitxml={xml}", "-o",
            "junit_family=xunit1"]
    args += select if select else [SUITE, "-k", "TestDriveConformance and conformance_node"]
    env = {**os.environ, "SPM_DRIVE_FACTORY": FACTORY, "SPM_CONFORMANCE_TIMING": str(timing)}
    r = subprocess.run(args, cwd=REPO, env=env, capture_output=True, text=True, timeout=900)
    results = {}
    for case in ET.parse(xml).getroot().iter("testcase"):
        nodeid = f"{SUITE}::{case.get('classname').split('.')[-1]}::{case.get('name')}"  # as pytest names it
        bad = case.find("failure") if case.find("failure") is not None else case.find("error")
        skipped = case.find("skipped")
        outcome = "failed" if bad is not None else "skipped" if skipped is not None else "passed"
        results[nodeid] = (outcome, "" if bad is None else (bad.get("message") or "")[:400])
    evidence: dict[str, list] = {}
    if timing.exists():
        for line in timing.read_text().splitlines():
            e = json.loads(line)
            evidence.setdefault(e["test"], []).append(e)
    return results, evidence, r.stdout[-3000:] + r.stderr[-2000:]


def _spoiled_by(evidence: list) -> str | None:
    """Why this VM, not the drive, made the test fail (None: it did not)."""
    late = max((e["max_late_us"] for e in evidence), default=0.0)
    if late > STALL_US:
        return f"a stall of this machine (a wake-up {late / 1000:.1f} ms late)"
    slow = sum(e["tpdo_back_over_700us"] for e in evidence)
    stale = sum(e["stale_reads"] for e in evidence)
    if stale and slow:
        worst = max(e["tpdo_back_max_us"] or 0.0 for e in evidence)
        return (f"{stale} stale reads, {slow} TPDO sets back more than 0.7 ms after their SYNC (the time to the "
                f"read; worst {worst:.0f} us)")
    return None


def test_the_suite_passes_against_the_canopen_master_and_the_drive_node(tmp_path):
    results, evidence, out = _run(tmp_path, "run1")
    assert results, f"no conformance test ran:\n{out}"
    assert len(results) >= 79, sorted(results)
    history = []
    failed = {k: v for k, v in results.items() if v[0] == "failed"}
    for attempt in range(2, ATTEMPTS + 1):
        if not failed:
            break
        real = {}
        for nodeid, (_, msg) in failed.items():
            why = _spoiled_by(evidence.get(nodeid, []))
            if why is None:
                real[nodeid] = (msg, evidence.get(nodeid))
            else:
                history.append(f"attempt {attempt - 1}: {nodeid.split('::')[-1]} spoiled by {why}: {msg[:120]}")
        assert not real, "conformance failures this VM did not cause:\n" + "\n".join(
            f"{k.split('::')[-1]}: {m}\n  evidence {e}" for k, (m, e) in real.items())
        results2, evidence, out = _run(tmp_path, f"run{attempt}", sorted(failed))
        failed = {k: v for k, v in results2.items() if v[0] == "failed"}
    for line in history:
        sys.stderr.write(f"conformance against the drive node, repeated: {line}\n")
    assert not failed, (f"failed {ATTEMPTS} times, each spoiled by this machine's timing:\n"
                        + "\n".join(f"{k.split('::')[-1]}: {v[1]}" for k, v in failed.items())
                        + "\nhistory:\n" + "\n".join(history))
    skipped = sorted(k.split("::")[-1] for k, v in results.items() if v[0] == "skipped")
    assert all("QUICK_STOP_ACTIVE" in s for s in skipped), skipped  # only the rows a drive at rest cannot show
