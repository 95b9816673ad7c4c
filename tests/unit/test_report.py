"""``spm report DIR``: self-contained HTML and Markdown reports of run and sweep directories."""

from __future__ import annotations

import base64
import html
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments import report
from experiments.simulate import RunOptions, simulate
from servo_loop import record as R

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
DATA_URI = re.compile(r'<img src="data:image/png;base64,([A-Za-z0-9+/=]+)"')


def spm_report(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "spm_cli.main", "report", *map(str, args)], capture_output=True,
                          text=True, timeout=120, cwd=cwd)


def report_json(*args) -> dict:
    p = spm_report(*args, "--json")
    assert p.returncode == 0, p.stderr
    lines = p.stdout.strip().splitlines()
    assert len(lines) == 1, p.stdout  # exactly one JSON object on stdout
    return json.loads(lines[0])


def embedded_pngs(text: str) -> list[bytes]:
    return [base64.b64decode(m) for m in DATA_URI.findall(text)]


def assert_self_contained(text: str) -> None:
    # no resource outside the file: every src/href is a data URI, no stylesheet or script links
    assert not re.findall(r'(?:src|href)="(?!data:)', text)
    assert "<link" not in text and "<script" not in text


def markdown_images(md: Path) -> list[Path]:
    return [(md.parent / m).resolve() for m in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md.read_text())]


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("report") / "sim"
    simulate(RunOptions(duration_s=1.0, out_dir=str(d)))
    return d


def test_simulate_run_report(sim_dir):
    out = report_json(sim_dir)
    summary = json.loads((sim_dir / "summary.json").read_text())
    assert out["kind"] == "run"
    assert Path(out["html"]) == (sim_dir / "report.html").resolve()
    assert Path(out["markdown"]) == (sim_dir / "report.md").resolve()
    text = Path(out["html"]).read_text()
    assert_self_contained(text)

    # the headline numbers of summary.json, formatted as the report promises
    e, m = summary["rms_error"], summary["max_error"]
    for v in (e["x_mm"], e["y_mm"], e["z_mm"], m["x_mm"], m["z_mm"]):
        assert f">{v:.3f}<" in text
    for v in (e["alpha_deg"], e["beta_deg"], e["gamma_deg"]):
        assert f">{v:.4f}<" in text
    assert f"{summary['max_abs_s']:.4f} m/s" in text
    assert f"{summary['peak_force_n']:.1f} N" in text
    assert f"{100 * summary['saturated_frac']:.3f} %" in text
    assert f"{summary['chattering_index_n']:.2f} N" in text
    d = summary["disturbance_estimate"]
    if d["x_corr"] is None:  # a 1 s run ends before the estimate's window (t >= 2 s) begins
        assert "disturbance estimate vs applied</td><td>n/a (not computed" in text
    else:
        assert f"{d['x_corr']:.3f} / {d['y_corr']:.3f}" in text
        assert f"{d['x_rel_rms']:.3f} / {d['y_rel_rms']:.3f}" in text
    st = summary["staleness_ms"]
    assert f"{st['p50']:.2f} / {st['p99']:.2f} / {st['max']:.2f} ms" in text
    assert "spm simulate run" in text and html.escape(str(sim_dir.resolve())) in text
    assert "pc:2:3" in text  # a setting from options.json

    # the plots were not there: the paper's figures and the timing figures were drawn into DIR/plots
    names = {Path(p).name for p in out["figures"]}
    assert set(report.PAPER_FIGURES) | set(report.TIMING_FIGURES) <= names
    pngs = embedded_pngs(text)
    assert len(pngs) >= 4 and len(pngs) == len(out["figures"])
    assert all(p.startswith(PNG_SIGNATURE) for p in pngs)
    assert pngs[0] == (sim_dir / "plots" / "fig4_tracking_errors.png").read_bytes()
    assert "stays inside" in text and "tracks the applied" in text  # captions state the paper's claims

    md = Path(out["markdown"])
    imgs = markdown_images(md)
    assert {p.name for p in imgs} == names
    assert all(p.is_file() for p in imgs)
    assert "](plots/fig5_sliding_functions.png)" in md.read_text()  # relative paths
    assert f"| RMS | {e['x_mm']:.3f} |" in md.read_text()


def test_out_option_puts_the_markdown_beside_the_html(sim_dir, tmp_path):
    out = report_json(sim_dir, "--out", tmp_path / "elsewhere" / "r.html")
    assert Path(out["html"]) == (tmp_path / "elsewhere" / "r.html").resolve()
    assert Path(out["markdown"]) == (tmp_path / "elsewhere" / "r.md").resolve()
    imgs = markdown_images(Path(out["markdown"]))
    assert imgs and all(p.is_file() and p.parent == (sim_dir / "plots").resolve() for p in imgs)


def test_existing_figures_are_reused_and_extra_pngs_shown(sim_dir, tmp_path):
    d = tmp_path / "sim"
    shutil.copytree(sim_dir, d, ignore=shutil.ignore_patterns("report.*", "record.csv"))
    marker = (d / "plots" / "fig4_tracking_errors.png").read_bytes()
    shutil.copy(d / "plots" / "stage_times.png", d / "plots" / "zz_extra.png")
    out = report_json(d)
    assert (d / "plots" / "fig4_tracking_errors.png").read_bytes() == marker
    assert [Path(p).name for p in out["figures"]][-1] == "zz_extra.png"


def _fake_launch_dir(d: Path, sim_dir: Path) -> None:
    """The files of an ``spm launch --out`` run, the record written the way the servo writes it (record.bin)."""
    d.mkdir(parents=True)
    cols = R.load_record(sim_dir)
    n = 300
    a = np.column_stack([cols[c][:n] for c in R.COLUMNS])
    (d / "record.bin").write_bytes(a.astype("<f8").tobytes())
    (d / "record.json").write_text(json.dumps({"columns": list(R.COLUMNS), "dtype": "<f8",
                                               "meta": {"run_id": 1, "role": "servo"}}))
    s = json.loads((sim_dir / "summary.json").read_text())
    for k in ("wall_s", "realtime_factor", "link", "snapshots_used", "over_travel_events", "deadline_misses"):
        s.pop(k, None)
    pct = lambda a, b, c: {"p50": a, "p99": b, "max": c}  # noqa: E731
    s.update({
        "staleness_model": "measured (server timing pc:2:3)",
        "loop": {"period_us": pct(1000.0, 1012.345, 1534.5), "wake_latency_us": pct(3.5, 12.25, 533.0),
                 "deadline_misses": 7, "ticks": n, "overruns": 1, "tick_compute_us": pct(41.5, 95.0, 210.0)},
        "transport_us": pct(80.0, 250.0, 900.0), "dynamics_compute_us": pct(23.0, 60.0, 110.0),
        "stalls": {"count": 2, "longest_ms": 7.25},
        "boundary_exits": {"ticks_outside": 0, "not_near_stall": 0, "stalls": 2, "window_ms": 50.0},
        "snapshots": {"published": 120, "used": 110, "rejected": {"replayed": 3}},
        "rt": {"enabled": False}, "exit_codes": {"servo": 0, "dynamics_server": 0},
        "servo_exit_reason": "end of run", "a_new_key": {"nested": 1},
        "disturbance_estimate": {"x_corr": 0.95473, "x_rel_rms": 0.20241, "y_corr": 0.9505, "y_rel_rms": 0.22777},
    })
    (d / "summary.json").write_text(json.dumps(s))
    (d / "launch.json").write_text(json.dumps({
        "options": {"controller": "enhanced", "trajectory": "paper", "disturbance": "forces", "duration_s": 0.3,
                    "dynamics_timing": "pc:2:3", "stale_after_ms": 20.0, "rt": False},
        "namespace": "spm/run<test>&1", "endpoints": {"servo": ["tcp/127.0.0.1:1"]}, "pids": {"servo": 1}}))
    (d / "servo.json").write_text(json.dumps({"exit_reason": "end of run", "ticks": n}))
    (d / "dynamics_server.json").write_text(json.dumps({"cycles": 120}))


def test_launch_run_report(sim_dir, tmp_path):
    d = tmp_path / "launch"
    _fake_launch_dir(d, sim_dir)
    out = report_json(d)
    assert out["kind"] == "run"
    text = Path(out["html"]).read_text()
    assert_self_contained(text)
    assert "spm launch run" in text
    assert "1000.0 / 1012.3 / 1534.5 µs" in text  # loop period
    assert "3.5 / 12.2 / 533.0 µs" in text  # wake latency
    assert "7 of 300 ticks" in text  # deadline misses
    assert "41.5 / 95.0 / 210.0 µs" in text and "80.0 / 250.0 / 900.0 µs" in text
    assert "2, 7.25 ms" in text  # stalls
    assert "servo 0, dynamics_server 0" in text and "replayed 3" in text
    assert "spm/run&lt;test&gt;&amp;1" in text and "spm/run<test>" not in text  # escaped
    assert "a_new_key.nested" in text  # unknown keys still listed
    assert "0.955 / 0.951" in text and "0.202 / 0.228" in text  # disturbance estimate corr, rel. RMS
    assert len(embedded_pngs(text)) == 7  # drawn from record.bin: Figs. 4-7 and three timing figures


def _fake_sweep(d: Path, with_plot: bool) -> None:
    rows = []
    for ctl, base in (("conventional", 3.0), ("enhanced", 0.3)):
        for st in (0.0, 2.0, 8.0):
            rows.append({"controller": ctl, "trajectory": "paper", "staleness_ms": st, "period_ms": 1.0,
                         "rms_x_mm": base * (1 + st / 4), "rms_y_mm": base * 1.1, "rms_z_mm": base / 2,
                         "max_abs_s": 0.02 * (1 + st), "seed": 0, "note": "a <b> & c",
                         "key": json.dumps({"controller": ctl, "resume_key_marker": st})})
    rows[0].pop("rms_z_mm")  # a missing optional key
    d.mkdir(parents=True)
    (d / "results.json").write_text(json.dumps({
        "config": {"duration_s": 2.0, "staleness_ms": [0, 2, 8], "controllers": ["conventional", "enhanced"]},
        "rows": rows, "tolerance_ms": {"conventional": None, "enhanced": 8.0},
        "doubled_at_ms": {"conventional": 2.0, "enhanced": None}, "wall_s": 12.5}))
    (d / "results.csv").write_text("controller,staleness_ms\n")
    (d / "plots").mkdir()
    if with_plot:
        from experiments.plots import sweep_figure

        sweep_figure(rows, d / "plots" / "mine.png")


@pytest.mark.parametrize("with_plot", [False, True], ids=["plots-empty", "plots-given"])
def test_sweep_report(tmp_path, with_plot):
    d = tmp_path / "sweep"
    _fake_sweep(d, with_plot)
    out = report_json(d)
    assert out["kind"] == "sweep"
    names = [Path(p).name for p in out["figures"]]
    assert names == (["mine.png"] if with_plot else ["sweep.png"])
    assert (d / "plots" / "sweep.png").is_file() is not with_plot
    text = Path(out["html"]).read_text()
    assert_self_contained(text)
    assert len(embedded_pngs(text)) == 1
    assert ">0.300<" in text and ">4.500<" in text  # rms_x_mm with 3 decimals
    assert ">0.1800<" in text  # max_abs_s with 4 decimals
    assert "a &lt;b&gt; &amp; c" in text  # an extra key, escaped
    assert '>enhanced</td><td class="num">8</td><td class="num">n/a<' in text  # tolerance, doubling
    assert '>conventional</td><td class="num">n/a</td><td class="num">2<' in text
    assert "resume_key_marker" not in text  # spm sweep's resume key column is left out
    assert "wall_s" in text and "controllers" in text  # other entries and the config
    md = Path(out["markdown"])
    imgs = markdown_images(md)
    assert [p.name for p in imgs] == names and all(p.is_file() for p in imgs)


def test_bad_directory_exits_2_with_one_line(tmp_path):
    bad = tmp_path / "not_a_run"
    bad.mkdir()
    (bad / "something.txt").write_text("x")
    for d in (bad, tmp_path / "missing"):
        p = spm_report(d, "--json")
        assert p.returncode == 2
        assert p.stdout == ""
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and "DIR" in lines[0] and str(d) in lines[0], p.stderr
    (bad / "results.json").write_text("{not json")
    p = spm_report(bad)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "results.json" in p.stderr


def test_out_must_be_html(sim_dir, tmp_path):
    p = spm_report(sim_dir, "--out", tmp_path / "r.txt")
    assert p.returncode == 2 and "--out" in p.stderr and len(p.stderr.strip().splitlines()) == 1


def test_applied_force_falls_back_to_none():
    t = np.arange(5) * 1e-3
    assert report.applied_force_xy({"disturbance": "no-such-file.csv"}, {}, t) is None
    f = report.applied_force_xy({"disturbance": "forces", "payload_error": 0.2}, {}, t)
    assert f.shape == (5, 2)
    assert report.s0_from_options({}) == 0.06 and report.s0_from_options({"s0_mps": 0.1}) == 0.1
