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
    plain = html.unescape(text)
    # tolerance, the grid it was resolved on, what that grid says, doubling
    assert ('>enhanced</td><td class="num">8</td><td>0, 2, 8 ms</td><td>8 ms (within 10% up to the grid\'s largest '
            'age: the limit is 8 ms or more)</td><td>never within the grid<') in plain
    assert '>conventional</td><td class="num">n/a</td><td>0, 2, 8 ms</td><td>n/a</td><td>2<' in plain
    assert "Staleness tolerance: the largest constant snapshot age of the grid at which" in plain  # defined here
    assert "experiments/sweep.py" not in plain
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


# ---------------------------------------------------------------------------------------------
# The run report tells the truth at a glance (issue 14, section 3): how the run ended first, then the
# verdict on the paper's claims, then the figures, then the tables; one tick count; no rows of nulls.


def _h2(text: str) -> list[str]:
    return re.findall(r"<h2>([^<]*)</h2>", text)


def _first_block(text: str) -> str:
    """The first element after the page's <h1>."""
    body = text.split("</h1>", 1)[1].lstrip()
    return body[: body.index("\n")]


@pytest.fixture(scope="module")
def sim_report(sim_dir) -> dict:
    """``spm report`` of the 1 s paper run, once for the tests of its text: ``{"out", "html", "md"}``."""
    out = report_json(sim_dir)
    return {"out": out, "html": Path(out["html"]).read_text(), "md": Path(out["markdown"]).read_text()}


def test_run_report_opens_with_the_verdict_then_figures_then_tables(sim_dir, sim_report):
    from experiments.study import CLAIMS, CLAIMS_OF

    text = sim_report["html"]
    heads = _h2(text)
    assert heads[0].startswith("Verdict")
    assert heads.index("Figures") == 1 and heads.index("Headline numbers") == 2
    assert heads[3:] == ["Settings", "All values"]
    assert text.index("<h2>Figures</h2>") < text.index("<img") < text.index("<h2>Headline numbers</h2>")
    assert '<p class="alert">' not in text  # the run ended at its end: nothing to say before the verdict
    # one definition of each claim: experiments.study's, for this controller's claims, in its order
    rows = re.findall(r"<tr><td>(\w+)</td><td>([^<]*)</td><td>([^<]*)</td><td>([^<]*)</td></tr>", text)
    assert [r[0] for r in rows] == list(CLAIMS_OF["enhanced"])
    for name, definition, this_run, verdict in rows:
        assert html.unescape(definition) == CLAIMS[name]
    verdicts = {r[0]: r[3] for r in rows}
    assert verdicts["smaller_rms_xy"] == "not judged in a single run"  # needs a conventional run beside it
    assert verdicts["estimate_tracks_disturbance"] == "not applicable"  # a 1 s run ends before t = 2 s
    assert verdicts["inside_boundary_layer"] == "met" and verdicts["no_saturation_after_start"] == "met"
    summary = json.loads((sim_dir / "summary.json").read_text())
    assert f"max |s| {summary['max_abs_s']:.4f} m/s" in html.unescape(text)  # this run's figure beside the claim
    md = sim_report["md"]
    assert md.index("## Verdict") < md.index("## Figures") < md.index("## Headline numbers") < md.index("## Settings")


@pytest.mark.parametrize("summary,expect", [
    ({"controller": "enhanced", "max_abs_s": 0.02, "rms_error": {"x_mm": 0.3, "y_mm": 0.3},
      "disturbance_estimate": {"x_corr": 0.99, "y_corr": 0.9}, "saturated_frac_steady": 0.0,
      "supervisor_stop_s": None},
     {"inside_boundary_layer": "met", "smaller_rms_xy": "not judged in a single run",
      "estimate_tracks_disturbance": "NOT MET", "no_saturation_after_start": "met"}),
    ({"controller": "enhanced", "max_abs_s": 0.07, "disturbance_estimate": None, "saturated_frac_steady": 0.001,
      "supervisor_stop_s": None},
     {"inside_boundary_layer": "NOT MET", "smaller_rms_xy": "not judged in a single run",
      "estimate_tracks_disturbance": "not applicable", "no_saturation_after_start": "NOT MET"}),
    ({"controller": "conventional", "max_abs_s": 0.58, "saturated_frac_steady": 0.0, "supervisor_stop_s": 2.5},
     {"leaves_boundary_layer": "met", "no_saturation_after_start": "NOT MET"}),
    ({"controller": "pid", "max_abs_s": 0.1, "saturated_frac_steady": 0.0, "supervisor_stop_s": None},
     {"no_saturation_after_start": "met"}),
], ids=["enhanced-estimate-fails", "enhanced-outside-and-limited", "conventional-stopped", "pid"])
def test_the_verdict_judges_the_claims_as_the_study_does(summary, expect):
    from experiments.study import draw_claims

    v = report.run_verdict(summary)
    assert {c["claim"]: c["status"] for c in v["claims"]} == expect
    # the same judgement as the study's per-draw one, claim by claim
    judged = draw_claims(report.claims_row(summary), summary["controller"], None)
    for c in v["claims"]:
        if c["claim"] in judged and judged[c["claim"]] is not None:
            assert (c["status"] == "met") is judged[c["claim"]]
    assert v["met"] == sum(s == "met" for s in expect.values())
    assert v["not_met"] == sum(s == "NOT MET" for s in expect.values())


def test_the_verdict_of_a_run_without_a_controlled_tick_judges_nothing():
    v = report.run_verdict({"controller": "enhanced", "ticks": 0, "supervisor_stop_s": 0.0,
                            "error": "stopped by the supervisor before the first tick"})
    assert not v["judged"] and v["met"] == v["not_met"] == 0


@pytest.fixture(scope="module")
def stopped_dir(tmp_path_factory) -> Path:
    """A run the supervisor stops: PID under the base motion (22.b) hits leg 4's soft limit at t = 3.929 s."""
    d = tmp_path_factory.mktemp("report-stopped") / "pid"
    simulate(RunOptions(controller="pid", disturbance="base-motion", duration_s=4.0, out_dir=str(d)))
    _placeholder_figures(d)  # its text is the subject, not its figures
    return d


def test_a_stopped_run_report_says_so_first_with_reason_time_dynamics_and_ticks(stopped_dir):
    summary = json.loads((stopped_dir / "summary.json").read_text())
    assert summary["supervisor_stop_s"] is not None and summary["supervisor"]["reason"] == "leg soft limit"
    n = len(R.load_record(stopped_dir)["t_s"])
    k = summary["ticks"]
    assert k < n  # the record runs on while the drive stops the platform
    out = report_json(stopped_dir)
    text = html.unescape(Path(out["html"]).read_text())
    first = _first_block(text)
    assert first.startswith('<p class="alert"><strong>STOPPED by the supervisor</strong>')
    assert f"at t = {summary['supervisor_stop_s']:.3f} s: leg soft limit (leg 4, length " in first
    snap = summary["supervisor"]["snapshot"]
    assert f"Dynamics in use: snapshot seq {snap['seq']} of server sim, {snap['age_ms']:.2f} ms old (fresh)" in first
    assert f"cover the first {k} of the {n} ticks, until the stop" in first
    # one tick count: the loop's, with the controlled part named as such
    assert f"<td>ticks</td><td>{n} (the numbers cover the first {k}, until the stop)</td>" in text
    assert f"{n} ticks in the per-tick record" not in text
    # the stop fails the claim made of every controller
    assert re.search(r"<td>no_saturation_after_start</td>.*the supervisor stopped the platform at t = 3\.929 s"
                     r"</td><td>NOT MET</td>", text)
    md = Path(out["markdown"]).read_text()
    assert md.split("\n", 2)[2].startswith("> **STOPPED by the supervisor** at t = 3.929 s")


def test_peak_force_is_labelled_commanded_and_applied(sim_dir, sim_report):
    summary = json.loads((sim_dir / "summary.json").read_text())
    text = html.unescape(sim_report["html"])
    assert f"<td>peak force commanded (any leg)</td><td>{summary['peak_force_n']:.1f} N</td>" in text
    assert (f"<td>peak force applied (each command limited to the drive's {summary['drive_peak_force_n']:g} N peak)"
            f"</td><td>{summary['peak_force_applied_n']:.1f} N</td>") in text
    assert "(drive peak 720 N)" not in text  # the old label that read as the applied force
    assert f"peak commanded force {summary['peak_force_n']:.1f} N (any leg), applied at most" in text  # Fig. 6


def test_the_start_offset_of_trajectory_21_is_explained_beside_the_max_error(sim_dir, sim_report):
    s = json.loads((sim_dir / "summary.json").read_text())
    text = html.unescape(sim_report["html"])
    assert abs(s["max_error"]["z_mm"] + s["start_error"]["z_mm"]) < 1e-9  # the max z error is the start offset
    assert "<td>max |e| after the first 0.1 s</td>" in text
    assert f">{s['max_error_steady']['z_mm']:.3f}<" in text
    assert "<td>at t = 0 (the command's start offset)</td>" in text
    para = (f"The max z error, {s['max_error']['z_mm']:.3f} mm, is the command's start: trajectory (21) starts 2.61 mm "
            f"above home (z(0) = 0.02·sin(π/24) m) while the platform stands at home, so the z error is "
            f"{s['start_error']['z_mm']:.3f} mm at t = 0; after the first 0.1 s the max z error is "
            f"{s['max_error_steady']['z_mm']:.3f} mm.")
    tables = text.index("Tracking errors")
    assert tables < text.index(para, tables) < text.index("Sliding function, forces")  # beside the max error ...
    assert text.index(para) < text.index("<h2>Headline numbers</h2>")  # ... and in Fig. 4's caption


def test_start_offset_text_of_other_commands():
    e0 = {"x_mm": 1.5, "y_mm": 0.0, "z_mm": 0.1, "alpha_deg": 0.0, "beta_deg": 0.0, "gamma_deg": 0.0}
    s = {"trajectory": "cmd.csv", "start_error": e0, "max_error": {**e0, "x_mm": 1.5},
         "max_error_steady": {**e0, "x_mm": 0.2}}
    t = report.start_offset_text(s)
    assert t.startswith("The command starts -1.500 mm in x away from where the platform stands")
    assert "the max x error is that offset; after the first 0.1 s the max x error is 0.200 mm." in t
    assert "z" not in t.split("x error")[0]  # 0.1 mm is not worth explaining
    assert report.start_offset_text({"start_error": {k: 0.0 for k in e0}}) is None
    assert report.start_offset_text({}) is None


def _placeholder_figures(d: Path) -> None:
    """Placeholder PNGs in ``d/plots``: a test of the report's text need not wait for the figures to be drawn."""
    (d / "plots").mkdir(exist_ok=True)
    for name in (*report.PAPER_FIGURES, *report.TIMING_FIGURES):
        (d / "plots" / name).write_bytes(PNG_SIGNATURE + b"not drawn: a placeholder")


def test_launch_report_has_no_rows_of_nulls_and_says_how_it_ended(sim_dir, tmp_path):
    d = tmp_path / "launch"
    _fake_launch_dir(d, sim_dir)
    _placeholder_figures(d)  # the text is the subject here (test_launch_run_report draws the figures)
    s = json.loads((d / "summary.json").read_text())
    s.update({"interrupted_by": None, "left_running": [], "exit_code": 4, "rearms": None,
              "phases_s": {"startup": 4.25, "run": 0.31, "summary": 0.42},
              "ended_early": {"process": "servo", "why": "run control stop: someone else",
                              "processes": {"servo": "run control stop: someone else"}}})
    (d / "summary.json").write_text(json.dumps(s))
    text = html.unescape(Path(report_json(d)["html"]).read_text())
    first = _first_block(text)
    assert first.startswith('<p class="alert"><strong>ENDED EARLY</strong> the run ended at t = 0.299 s')
    assert "the servo ended it: run control stop: someone else" in first and "Exit code 4." in first
    assert "interrupted by" not in text  # no row of nulls ...
    assert not re.search(r"<td[^>]*>(null|n/a|n/a / n/a / n/a[^<]*)</td>", text)
    assert re.search(r"Not set \(null\): [^<]*\binterrupted_by\b", text)  # ... the null keys named once instead
    assert "<td>processes left running</td><td>none</td>" in text
    # launch timing: the phases of the launch
    assert "<td>start-up: launch to both processes ready</td><td>4.2 s</td>" in text
    assert "<td>summary: last tick to the summary written</td><td>0.42 s</td>" in text
    assert "<td>ticks</td><td>300</td>" in text and "7 of 300 ticks" in text  # one tick count


def test_kv_blocks_leave_nulls_out_and_name_them():
    blocks = report._kv_blocks({"a": 1, "b": None, "c": {"d": None, "e": "x"}})
    assert blocks[0][2] == [["a", "1"], ["c.e", "x"]]
    assert blocks[1] == ("p", "Not set (null): b, c.d.")
    assert len(report._kv_blocks({"a": 1})) == 1


def test_sweep_report_names_the_grid_and_does_not_draw_a_single_x(tmp_path):
    """A sweep of one staleness value: no figure with one x (a note says so), and the tolerance's grid named."""
    d = tmp_path / "sweep1"
    d.mkdir()
    rows = [{"controller": c, "trajectory": "paper", "staleness_ms": 10.0, "rms_x_mm": 1.0, "rms_y_mm": 1.0,
             "rms_z_mm": 1.0, "max_abs_s": 0.02, "model": "period:10:10"} for c in ("enhanced", "pid")]
    (d / "results.json").write_text(json.dumps({
        "rows": rows, "tolerance_ms": {"enhanced": 50.0, "pid": 0.0},
        "tolerance_grid_ms": {"enhanced": [0, 5, 50, 500], "pid": [0, 5, 50, 500]},
        "tolerance_next_ms": {"enhanced": 500.0, "pid": 5.0},
        "figures_not_drawn": {"update_period.png": "not drawn: every run has the same update period (10 ms), so "
                                                   "there is no curve to draw"}}))
    out = report_json(d)
    assert out["figures"] == [] and not (d / "plots" / "sweep.png").exists()
    text = html.unescape(Path(out["html"]).read_text())
    assert "sweep.png not drawn: every run has the same snapshot staleness (10 ms), so there is no curve to draw." \
        in text
    assert "update_period.png not drawn: every run has the same update period (10 ms)" in text
    assert ("<td>enhanced</td><td class=\"num\">50</td><td>0, 5, 50, 500 ms</td><td>50 ms (within 10% at 50 ms, not "
            "at 500 ms: the limit lies in [50, 500) ms)</td>") in text
    assert "<td>0 ms (within 10% at 0 ms, not at 5 ms: the limit lies in [0, 5) ms)</td>" in text
