"""Monte Carlo studies (``spm study``) and what they need of a run: the disturbance's amplitude scale."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.support.engines import spm, spm_json, store_rows
from experiments import study as S
from experiments.sweep import WALL_CLOCK_FIELDS, Point, run_point
from hil.disturbance import disturbance_from_option
from spm_model import OptionError


def test_disturbance_scale_multiplies_every_amplitude_and_one_is_the_same_object():
    d = disturbance_from_option("forces")
    assert d.scaled(1.0) is d  # the default runs are untouched, bit for bit
    h = d.scaled(0.5)
    t = np.linspace(0, 10, 101)
    assert np.array_equal(h.evaluate(t), 0.5 * d.evaluate(t))
    assert np.array_equal(d.evaluate(t), disturbance_from_option("forces").evaluate(t))  # the original is unchanged


def test_point_keys_without_a_scale_are_those_of_earlier_sweeps():
    p = Point("enhanced", "paper", "none")
    assert "disturbance_scale" not in p.key  # points.jsonl of sweeps before the scale still resume
    assert '"disturbance_scale": 0.5' in Point("enhanced", "paper", "none", disturbance_scale=0.5).key


def test_a_zero_scaled_disturbance_runs_as_no_disturbance():
    a = run_point(Point("enhanced", "paper", "none", disturbance="forces", duration_s=1.0, disturbance_scale=0.0))
    b = run_point(Point("enhanced", "paper", "none", disturbance="none", duration_s=1.0))
    c = run_point(Point("enhanced", "paper", "none", disturbance="forces", duration_s=1.0))
    skip = {*WALL_CLOCK_FIELDS, "key", "disturbance", "disturbance_scale"}
    assert {k: v for k, v in a.items() if k not in skip} == {k: v for k, v in b.items() if k not in skip}
    assert c["rms_x_mm"] > 1.2 * a["rms_x_mm"]  # the unscaled disturbance does act
    assert a["disturbance_scale"] == 0.0 and "disturbance_scale" not in c


# ---------------------------------------------------------------------------------------------
# The study's specification and its draws


def test_draw_seeds_are_deterministic_common_to_cells_and_controllers():
    spec = S.StudySpec(draws=6, seed=11, payload_errors=(S.Level(0.0, 0.0), S.Level(0.0, 0.2)))
    seeds = S.draw_seeds(spec)
    assert seeds == S.draw_seeds(S.StudySpec(draws=6, seed=11))  # the cells do not change the draws
    assert len({s["seed"] for s in seeds}) == 6
    assert S.draw_seeds(S.StudySpec(draws=8, seed=11))[:6] == seeds  # more draws extend, never reshuffle
    assert S.draw_seeds(S.StudySpec(draws=6, seed=12)) != seeds
    draws, points = S.plan(spec)
    assert len(draws) == 2 * 2 * 6 and len(points) == len({p.key for p in points})
    for d in draws:  # draw i: the same seed and drawn payload error for every controller in a cell
        twin = next(e for e in draws if e.cell == d.cell and e.draw == d.draw and e.controller != d.controller)
        assert (twin.seed, twin.payload_error) == (d.seed, d.payload_error)
        if d.cell.payload_error.fixed:
            assert d.payload_error == 0.0
        else:
            assert 0.0 <= d.payload_error <= 0.2
        assert set(d.ages) == {0.0, 50.0, 200.0, 500.0}
    drawn = {d.payload_error for d in draws if not d.cell.payload_error.fixed}
    assert len(drawn) == 6  # a distribution is drawn per draw


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_study_files_toml_and_yaml_give_the_same_spec(tmp_path):
    (tmp_path / "cmd.csv").write_text("t,x,y,z,alpha,beta,gamma\n0,0,0,0,0,0,0\n10,0,0,0,0,0,0\n")
    toml = _write(tmp_path, "s.toml", """name = "t"
draws = 7
controllers = ["enhanced"]
trajectories = ["aggressive:0.6", "cmd.csv"]
payload_errors = [0.0, {uniform = [0.0, 0.2]}]
disturbance_scales = [0.5, 1.0]
timing = ["pc:2:3", "const:5"]
tolerance_ages_ms = []
""")
    yaml = _write(tmp_path, "s.yaml", """name: t
draws: 7
controllers: [enhanced]
trajectories: ["aggressive:0.6", cmd.csv]
payload_errors: [0.0, {uniform: [0.0, 0.2]}]
disturbance_scales: [0.5, 1.0]
timing: ["pc:2:3", "const:5"]
tolerance_ages_ms: []
""")
    a, b = S.StudySpec(**S.load_study_file(toml)), S.StudySpec(**S.load_study_file(yaml))
    assert a == b
    assert a.payload_errors == (S.Level(0.0, 0.0), S.Level(0.0, 0.2))
    assert a.trajectories[1] == str((tmp_path / "cmd.csv").resolve())  # relative to the study file
    assert len(S.cells(a)) == 2 * 2 * 2 * 2


@pytest.mark.parametrize("text, name", [
    ("bogus = 1\n", "FILE"),
    ("draws = 0\n", "--draws"),
    ("draws = 1.5\n", "--draws"),
    ("controllers = ['lqr']\n", "--controllers"),
    ("payload_errors = [2.0]\n", "--payload-errors"),
    ("payload_errors = [{uniform = [0.3, 0.1]}]\n", "--payload-errors"),
    ("payload_errors = [{normal = [0, 1]}]\n", "--payload-errors"),
    ("disturbance_scales = [-1]\n", "--disturbance-scales"),
    ("timing = ['bogus']\n", "--timing"),
    ("tolerance_ages_ms = [5, 10]\n", "--tolerance-ages"),
    ("payload_errors = 0.1\n", "--payload-errors"),
    ("draws = = 1\n", "FILE"),
])
def test_bad_study_files_name_the_setting(tmp_path, text, name):
    with pytest.raises(OptionError) as e:
        S.StudySpec(**S.load_study_file(_write(tmp_path, "s.toml", text)))
    assert e.value.name == name


# ---------------------------------------------------------------------------------------------
# The quick study of the paper's claims, through the CLI


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("study") / "q"
    return out, spm_json("study", "--quick", "--no-progress", "--out", out)


FIGURE_KEYS = ("rms_x_mm", "rms_y_mm", "rms_z_mm", "max_abs_s", "frac_outside_boundary", "peak_force_n",
               "saturated_frac")


def test_quick_study_json_shape(quick):
    out, res = quick
    spec = res["study"]
    assert spec["quick"] and spec["draws"] == S.QUICK_DRAWS and spec["duration_s"] == S.QUICK_DURATION_S
    assert spec["payload_errors"] == [0.0, 0.1, 0.2] and spec["controllers"] == ["enhanced", "conventional"]
    cells = res["cells"]
    assert [(c["controller"], c["payload_error"]) for c in cells] == [
        (ctl, pe) for pe in (0.0, 0.1, 0.2) for ctl in ("enhanced", "conventional")]
    for c in cells:
        for k in ("controller", "trajectory", "payload_error", "disturbance_scale", "timing", "figures", "claims"):
            assert k in c, k
        assert c["draws"] == S.QUICK_DRAWS
        assert set(c["figures"]) == set(FIGURE_KEYS)
        for k, f in c["figures"].items():
            assert f["lo"] <= f["median"] <= f["hi"], k
        assert set(c["claims"]) == set(S.CLAIMS_OF[c["controller"]])
        t = c["tolerance_ms"]
        assert t["lo"] <= t["median"] <= t["hi"] and sum(t["counts"].values()) == S.QUICK_DRAWS
    assert res["points"] == len(store_rows(out)) == 2 * 3 * S.QUICK_DRAWS * (1 + len(S.QUICK_TOLERANCE_AGES_MS))
    assert set(res["claims_defined"]) == set(S.CLAIMS)
    for f in ("study.json", "draws.csv", "points.jsonl", "config.json"):
        assert (out / f).is_file(), f
    assert sorted(p.name for p in (out / "plots").glob("*.png")) == sorted(S_FIGS)


S_FIGS = ("study_figures.png", "study_claims.png", "study_tolerance.png")


def _claims_run_rows(out, res):
    """The claims runs' rows (the cell's timing model, pc:2:3) per (controller, payload error), from points.jsonl."""
    rows = {}
    for r in store_rows(out):
        if r["model"] == res["study"]["timing"][0]:
            rows.setdefault((r["controller"], r["payload_error"]), {})[r["seed"]] = r
    return rows


def test_quick_study_figures_and_claims_follow_from_the_runs(quick):
    out, res = quick
    rows = _claims_run_rows(out, res)
    for c in res["cells"]:
        mine = rows[(c["controller"], c["payload_error"])]
        assert len(mine) == c["draws"]  # one claims run per draw, each with its own seed
        xs = [r["rms_x_mm"] for r in mine.values()]
        assert c["figures"]["rms_x_mm"]["median"] == pytest.approx(float(np.median(xs)), rel=1e-12)
        assert min(xs) <= c["figures"]["rms_x_mm"]["lo"] and c["figures"]["rms_x_mm"]["hi"] <= max(xs)
        for name, p in c["claims"].items():
            d = c["claims_detail"][name]
            assert 0.0 <= p <= 1.0 and p == d["holds"] / d["of"] and d["lo"] <= p <= d["hi"]
        if c["controller"] == "enhanced":
            inside = np.mean([r["max_abs_s"] <= S.S0_MPS for r in mine.values()])
            assert c["claims"]["inside_boundary_layer"] == inside
            conv = rows[("conventional", c["payload_error"])]
            smaller = np.mean([mine[s]["rms_x_mm"] <= S.CLEARLY_SMALLER * conv[s]["rms_x_mm"]
                               and mine[s]["rms_y_mm"] <= S.CLEARLY_SMALLER * conv[s]["rms_y_mm"] for s in mine])
            assert c["claims"]["smaller_rms_xy"] == smaller  # paired by draw: the same seeds
        else:
            assert c["claims"]["leaves_boundary_layer"] == np.mean([r["max_abs_s"] > S.S0_MPS for r in mine.values()])


def test_the_paper_claims_hold_in_the_quick_study_with_the_nominal_payload(quick):
    _, res = quick
    nominal = {c["controller"]: c["claims"] for c in res["cells"] if c["payload_error"] == 0.0}
    assert nominal["enhanced"]["inside_boundary_layer"] == 1.0  # Fig. 5b
    assert nominal["enhanced"]["smaller_rms_xy"] == 1.0  # Fig. 4
    assert nominal["enhanced"]["estimate_tracks_disturbance"] == 1.0  # Fig. 7
    assert nominal["conventional"]["leaves_boundary_layer"] == 1.0  # Fig. 5a


def test_a_rerun_of_the_study_has_nothing_left_to_run(quick):
    out, res = quick
    spec = S.quick_spec(S.StudySpec())
    assert res["study"] == spec.to_json()
    _, points = S.plan(spec)
    done = {r["key"] for r in store_rows(out)}
    assert {p.key for p in points} == done  # run_points skips every one of them on a rerun (tests/unit/test_sweep.py)


def test_the_study_report_draws_intervals_as_bands(quick, tmp_path, monkeypatch):
    out, res = quick
    p = spm("report", out, "--json")
    assert p.returncode == 0, p.stderr
    rep = json.loads(p.stdout)
    assert rep["kind"] == "study" and sorted(f.rsplit("/", 1)[1] for f in rep["figures"]) == sorted(S_FIGS)
    text = (out / "report.html").read_text()
    assert "Claims" in text and "inside_boundary_layer" in text and "95% Wilson" in text
    assert text.count('<img src="data:image/png;base64,') == len(S_FIGS)  # self-contained
    assert (out / "report.md").is_file()
    assert "the largest constant snapshot age of the grid 0, 200 ms at which" in text  # the grid it was resolved on
    # every interval is a band: one fill_between per controller and panel, across the three payload errors
    import matplotlib.axes

    from experiments.plots import study_figures

    calls = []
    real = matplotlib.axes.Axes.fill_between
    monkeypatch.setattr(matplotlib.axes.Axes, "fill_between",
                        lambda self, x, *a, **k: calls.append(list(x)) or real(self, x, *a, **k))
    study_figures(res, tmp_path / "plots")
    panels = {ctl: len(FIGURE_KEYS) + len(S.CLAIMS_OF[ctl]) + 1 for ctl in ("enhanced", "conventional")}  # +tolerance
    assert len(calls) == sum(panels.values())
    assert all(x == [0.0, 0.1, 0.2] for x in calls)
