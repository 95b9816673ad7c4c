"""The drive conformance suite, unchanged (``tests/unit/test_drive_conformance.py``), against the CANopen master and the drive node.

The suite runs in a subprocess under ``SPM_DRIVE_FACTORY=hil.canopen_factory:conformance_node``
(a namespace and a node process of its own, ``hil.canopen_factory``), so that its real-time
checks run as a user's would. The factory writes each test's timing evidence
(``SPM_CONFORMANCE_TIMING``): the latest wake-up past its deadline and how many TPDO sets came
back too late to be read. A failed check is run again (three times at most) only when that evidence
shows this VM spoiled it (``_spoiled_by``: the harness missing a deadline, TPDOs that came back
after the next deadline's read or not within 3 ms), so that no drive could have had a new sample
in time. Any other
failure, and one that fails four times, fails here with the suite's message and the evidence.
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

from tests.support.canopen_machine import skip_if_too_slow

REPO = Path(__file__).resolve().parents[2]
SUITE = "tests/unit/test_drive_conformance.py"
FACTORY = "hil.canopen_factory:conformance_node"
STALL_US = 5000.0  # servo_loop.loop.STALL_NS
PERIOD_US = 1000.0  # a wake-up this late is a missed deadline
PREPARE_MARGIN_US = 300.0  # servo_loop.drive.PREPARE_MARGIN_NS: a wake-up this late may leave no time to prepare
ATTEMPTS = 4  # the first run, then up to three repeats of the failed checks the VM spoiled (a few seconds each)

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
    """Why this VM, not the drive, made the test fail (None: it did not).

    The harness missing a deadline (a wake-up a period late or more: its reads come late, so a
    sample is older than two periods when read); a SYNC without an answer within 3 ms; TPDOs back
    later than the time to the next read (0.7 ms), or stale reads, each either with its SYNC sent
    and the answer not back, or after a wake-up late enough (0.3 ms, the loop's prepare margin)
    for the SYNC to be skipped, as the contract lets it be. A stale read with no SYNC sent for it
    and no such wake-up, or a failing check with none of these, is the drive's and fails.
    """
    late = max((e["max_late_us"] for e in evidence), default=0.0)
    if late >= PERIOD_US:
        return f"the harness woke {late / 1000:.1f} ms late (a missed deadline{', a stall' if late > STALL_US else ''})"
    lost = sum(e.get("unanswered_syncs", 0) for e in evidence)
    if lost:
        return f"{lost} SYNCs without an answer within 3 ms (the node or the receive thread did not run)"
    slow = sum(e["tpdo_back_over_700us"] for e in evidence)
    stale = sum(e["stale_reads"] for e in evidence)
    awaiting = sum(e.get("stale_awaiting_answer", 0) for e in evidence)
    worst = max((e["tpdo_back_max_us"] or 0.0 for e in evidence), default=0.0)
    if stale > awaiting and late < PREPARE_MARGIN_US:
        return None  # a stale read with no SYNC sent for it, the harness on time: the drive's doing
    if slow or stale:
        return (f"{stale} stale reads ({awaiting} with their SYNC sent, the answer not back; the harness up to "
                f"{late:.0f} us late), {slow} TPDO sets back more than 0.7 ms after their SYNC (worst {worst:.0f} us)")
    return None


def test_the_suite_passes_against_the_canopen_master_and_the_drive_node(tmp_path):
    try:
        _the_suite_passes(tmp_path)
    except AssertionError as e:
        # the failure stands unless the machine, measured right after it with kernels that have nothing to do
        # with the fieldbus, runs far slower than its usual speed (tests/support/canopen_machine.py)
        note = skip_if_too_slow([], "the conformance suite against the drive node")
        raise AssertionError(f"{e}\n{note}") from e


def _the_suite_passes(tmp_path):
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
