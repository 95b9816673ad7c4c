"""Staleness sweeps: the --quick contract, resuming, the tolerance definition."""

import json
import subprocess
import sys

import pytest

from experiments.sweep import doubling, tolerance

ROW_KEYS = ("controller", "trajectory", "staleness_ms", "period_ms", "rms_x_mm", "rms_y_mm", "rms_z_mm", "max_abs_s")


def _sweep(out, *extra):
    p = subprocess.run([sys.executable, "-m", "spm_cli.main", "sweep", "--quick", "--json", "--no-progress", "--out",
                        str(out), *extra], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "q"
    return out, _sweep(out)


def test_quick_sweep_json_contract(quick):
    _, res = quick
    assert res["rows"]
    for r in res["rows"]:
        for k in ROW_KEYS:
            assert k in r, k
    assert {r["controller"] for r in res["rows"]} == {"conventional", "enhanced", "pid", "frozen"}
    assert set(res["tolerance_ms"]) == {"conventional", "enhanced", "pid"}
    for c, tol in res["tolerance_ms"].items():
        assert tol is None or tol >= 0
    # the zero-staleness reference and a stale point of every controller are there
    ages = {(r["controller"], r["staleness_ms"]) for r in res["rows"] if r["model"].startswith(("none", "const"))}
    for c in ("conventional", "enhanced", "pid"):
        assert (c, 0.0) in ages and (c, 500.0) in ages


def test_quick_sweep_writes_its_files(quick):
    out, _ = quick
    for f in ("results.csv", "results.json", "points.jsonl", "config.json"):
        assert (out / f).exists(), f
    assert list((out / "plots").glob("*.png"))


def test_sweep_resumes_without_redoing_finished_points(quick, tmp_path):
    out, first = quick
    lines = (out / "points.jsonl").read_text().splitlines()
    # an interrupted sweep: keep half the finished points (and a line cut in the middle)
    part = tmp_path / "part"
    part.mkdir()
    (part / "points.jsonl").write_text("\n".join(lines[: len(lines) // 2]) + "\n" + lines[-1][:40])
    again = _sweep(part)
    after = (part / "points.jsonl").read_text().splitlines()
    assert len(after) == len(lines)  # the cut line was dropped, only the missing points were run
    assert all(json.loads(x)["key"] for x in after)
    key = lambda r: (r["controller"], r["model"])  # noqa: E731
    a = {key(r): r["rms_x_mm"] for r in first["rows"]}
    b = {key(r): r["rms_x_mm"] for r in again["rows"]}
    assert a == b  # deterministic: resumed results equal a fresh run's


def test_tolerance_and_doubling_definitions():
    curve = [(0, 1.0), (1, 1.05), (5, 1.09), (10, 1.2), (50, 1.05), (100, 2.5)]
    assert tolerance(curve) == 5  # the first excursion beyond 10% ends the tolerance
    assert doubling(curve) == 100
    assert doubling([(0, 1.0), (10, 1.5)]) is None  # never doubled within the grid
