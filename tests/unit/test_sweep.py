"""Staleness sweeps: the --quick contract, resuming, the tolerance definition."""

import json
import subprocess
import sys

import pytest

from experiments.sweep import doubling, next_age, tolerance, tolerance_text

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


def test_the_quick_sweep_says_which_grid_its_tolerance_was_resolved_on(quick):
    out, res = quick
    on_disk = json.loads((out / "results.json").read_text())
    for r in (res, on_disk):
        assert r["tolerance_grid_ms"] == {c: [0.0, 5.0, 50.0, 500.0] for c in ("conventional", "enhanced", "pid")}
        for c, tol in r["tolerance_ms"].items():
            later = [a for a in r["tolerance_grid_ms"][c] if a > tol]
            assert r["tolerance_next_ms"][c] == (min(later) if later else None)
        assert r["tolerance_definition"].startswith("staleness tolerance: the largest constant snapshot age of the grid")
    from spm_cli.commands.sweep_cmd import summary_lines

    text = "\n".join(summary_lines(res, out))
    assert "grid of constant snapshot ages: 0, 5, 50, 500 ms" in text
    assert "staleness tolerance: the largest constant snapshot age of the grid at which" in text  # defined
    for c, tol in res["tolerance_ms"].items():
        assert f"{c:13s} staleness tolerance {tolerance_text(tol, res['tolerance_next_ms'][c])}" in text


def test_a_figure_with_a_single_x_value_is_not_drawn_but_said(quick):
    out, res = quick
    # --quick runs one update period (10 ms): the update-period figure would be a column of points
    assert not (out / "plots" / "update_period.png").exists()
    assert res["figures_not_drawn"] == {"update_period.png": "not drawn: every run has the same update period "
                                                             "(10 ms), so there is no curve to draw"}
    assert (out / "plots" / "staleness_const_forces.png").is_file()  # four ages: drawn
    from spm_cli.commands.sweep_cmd import summary_lines

    assert summary_lines(res, out)[-1] == ("  plots/update_period.png not drawn: every run has the same update period "
                                           "(10 ms), so there is no curve to draw")


def test_next_age_and_tolerance_text():
    curve = [(0, 1.0), (5, 1.05), (50, 1.09), (500, 1.5)]
    assert tolerance(curve) == 50 and next_age(curve, 50) == 500
    assert next_age(curve[:3], 50) is None and next_age(curve, None) is None
    assert tolerance_text(50, 500) == ("50 ms (within 10% at 50 ms, not at 500 ms: the limit lies in [50, 500) ms)")
    assert tolerance_text(50, None) == "50 ms (within 10% up to the grid's largest age: the limit is 50 ms or more)"
    assert tolerance_text(None, None).startswith("-")


def test_the_progress_line_never_says_nan(monkeypatch):
    import io

    import experiments.sweep as sw

    monkeypatch.setattr(sw.time, "monotonic", lambda: 106.0)
    lines = []
    for done, first in ((0, 0), (5, 5), (6, 5), (17, 5)):
        buf = io.StringIO()
        sw._progress(done, 17, 100.0, out=buf, first=first)
        lines.append(buf.getvalue())
    assert all("nan" not in x for x in lines)
    assert lines[0].endswith("0/17      6 s elapsed, time left: after the first run ")
    assert lines[1].endswith("time left: after the first run ")  # resumed rows say nothing of this session's speed
    assert lines[2].endswith("6/17      6 s elapsed,    66 s left ")  # one run in 6 s, 11 to go
    assert lines[3].endswith("17/17      6 s elapsed,     0 s left ")
