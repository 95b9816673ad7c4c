"""The figure writers of ``experiments.plots`` on synthetic records: valid PNGs, the right set of files."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.image as mpimg  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from experiments import plots  # noqa: E402
from servo_loop import record as R  # noqa: E402

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
N = 2000
S0 = 0.06
HOME = np.array([0.0, 0.0, 0.7648191, 0.0, 0.0, 0.0])


def synthetic_columns(kind: str, n: int = N, seed: int = 0) -> dict:
    """Every record column, filled with plausible signals; ``kind`` sets the error size and the estimate."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 1e-3
    c = {name: np.zeros(n) for name in R.COLUMNS}
    c["t_s"] = t
    c["tick"] = np.arange(n, dtype=float)
    err_scale = {"conventional": 5e-3, "enhanced": 3e-4, "pid": 2e-3}.get(kind, 1e-3)
    cmd = np.column_stack([0.03 * np.cos(1.88 * np.pi * t), 0.04 * np.sin(1.88 * np.pi * t),
                           0.01 * np.sin(6 * t), np.zeros(n), np.radians(4) * np.sin(0.86 * np.pi * t),
                           np.radians(5) * np.sin(0.74 * np.pi * t)]) + HOME
    for i, ax in enumerate(plots.POSE):
        c[f"pose_des_{ax}"] = cmd[:, i]
        scale = err_scale if i < 3 else err_scale * 0.05
        c[f"pose_true_{ax}"] = cmd[:, i] + scale * np.sin(3 * t + i) + 0.1 * scale * rng.standard_normal(n)
    s_amp = {"conventional": 0.3, "enhanced": 0.02}.get(kind, 0.1)
    for j in range(1, 7):
        c[f"s{j}"] = s_amp * np.sin(2 * np.pi * 0.5 * t + j) + 1e-3 * rng.standard_normal(n)
        c[f"u_cmd{j}"] = 200 + 300 * np.sin(2 * np.pi * 0.7 * t + j) + 5 * rng.standard_normal(n)
        c[f"l_des{j}"] = 0.8 + 0.01 * np.sin(t + j)
        c[f"l_meas{j}"] = c[f"l_des{j}"] + 1e-4 * np.sin(3 * t)
    applied = applied_force(t)
    c["dist_fx"], c["dist_fy"] = applied[:, 0], applied[:, 1]
    if kind == "enhanced":
        c["w_hat_fx"] = applied[:, 0] * (1 - np.exp(-5 * t)) + 3 * rng.standard_normal(n)
        c["w_hat_fy"] = applied[:, 1] * (1 - np.exp(-5 * t)) + 3 * rng.standard_normal(n)
    c["write_status"][:3] = 4.0  # force-limited ticks at the start
    c["wake_late_us"] = np.abs(rng.lognormal(2.0, 0.8, n))
    c["dt_us"] = 1000 + rng.normal(0, 8, n)
    c["dt_us"][0] = 0.0
    c["staleness_ms"] = 2.0 + (np.arange(n) % 3)
    c["snap_new"] = (np.arange(n) % 3 == 0).astype(float)
    for k, m in (("read_us", 12), ("poll_us", 1.4), ("update_us", 2.4), ("write_us", 0.9), ("publish_us", 0.1)):
        c[k] = m * rng.lognormal(0.0, 0.3, n)
    c["compute_us"] = sum(c[k] for k in ("read_us", "poll_us", "update_us", "write_us", "publish_us"))
    return c


def applied_force(t):
    return np.column_stack([180 * np.sin(0.86 * np.pi * t) + 120 * np.sin(1.26 * np.pi * t),
                            150 * np.sin(1.06 * np.pi * t) + 80 * np.sin(1.74 * np.pi * t)])


def assert_png(path, min_px: int = 100):
    assert path.is_file() and path.stat().st_size > 1000, path
    assert path.read_bytes()[:8] == PNG_SIGNATURE, path
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > min_px and img.shape[1] > min_px, (path, img.shape)
    assert np.ptp(img[..., :3]) > 0, f"{path} is blank"


@pytest.fixture(scope="module")
def runs():
    return {"conventional": synthetic_columns("conventional", seed=1),
            "enhanced": synthetic_columns("enhanced", seed=2)}


def test_paper_figures_writes_all_four(tmp_path, runs):
    out = tmp_path / "new" / "dir"  # created on demand
    t = runs["enhanced"]["t_s"]
    paths = plots.paper_figures(runs, out, S0, applied_force(t), leg=2, home=HOME)
    names = [p.name for p in paths]
    assert names == ["fig4_tracking_errors.png", "fig5_sliding_functions.png", "fig6_control_forces.png",
                     "fig7_disturbance.png"]
    for p in paths:
        assert p.parent == out
        assert_png(p)
    assert plt.get_fignums() == [], "figures must be closed after saving"


def test_fig7_skipped_without_estimate(tmp_path):
    runs = {"conventional": synthetic_columns("conventional", n=500), "pid": synthetic_columns("pid", n=500, seed=3)}
    t = runs["pid"]["t_s"]
    paths = plots.paper_figures(runs, tmp_path, S0, applied_force(t))
    assert [p.name for p in paths] == ["fig4_tracking_errors.png", "fig5_sliding_functions.png",
                                       "fig6_control_forces.png"]
    assert not (tmp_path / "fig7_disturbance.png").exists()
    for p in paths:
        assert_png(p)


def test_single_run_without_applied_force(tmp_path):
    # one run (as spm simulate --plot DIR passes it), no applied force: the estimate is still drawn
    c = synthetic_columns("enhanced", n=500)
    paths = plots.paper_figures({"enhanced": c}, tmp_path, S0, None)
    assert [p.name for p in paths][-1] == "fig7_disturbance.png"
    for p in paths:
        assert_png(p)


def test_paper_figures_rejects_bad_input(tmp_path, runs):
    t = runs["enhanced"]["t_s"]
    tmp_path = tmp_path / "never"
    with pytest.raises(ValueError):
        plots.paper_figures(runs, tmp_path, S0, applied_force(t), leg=7)
    with pytest.raises(ValueError):
        plots.paper_figures({}, tmp_path, S0, None)
    with pytest.raises(ValueError):
        plots.paper_figures(runs, tmp_path, S0, applied_force(t[:-5]))
    with pytest.raises(ValueError):
        plots.paper_figures(runs, tmp_path, S0, applied_force(t)[:, 0])
    assert not tmp_path.exists(), "bad input is refused before anything is written"
    assert plt.get_fignums() == []


def test_timing_figures(tmp_path, runs):
    paths = plots.timing_figures(runs["enhanced"], tmp_path / "timing", title="synthetic")
    assert [p.name for p in paths] == ["loop_timing.png", "staleness.png", "stage_times.png"]
    for p in paths:
        assert_png(p)
    assert plt.get_fignums() == []


def test_timing_figures_constant_and_missing_columns(tmp_path):
    # a simulation: zero wake-up latency, an exact period, integer staleness; and a record without stage times
    c = synthetic_columns("conventional", n=500)
    c["wake_late_us"] = np.zeros(500)
    c["dt_us"] = np.full(500, 1000.0)
    for k in ("read_us", "poll_us", "update_us", "write_us", "publish_us", "compute_us"):
        del c[k]
    paths = plots.timing_figures(c, tmp_path)
    assert len(paths) == 3
    for p in paths:
        assert_png(p)


def sweep_rows():
    rows = []
    for ctl, base in (("enhanced", 0.3), ("conventional", 5.0), ("pid", 2.0)):
        for traj, f in (("paper", 1.0), ("aggressive", 1.6)):
            for st in (0, 1, 2, 5, 10):
                for seed in (0, 1):  # repeats are averaged
                    g = base * f * (1 + st / 10) * (1 + 0.01 * seed)
                    rows.append({"controller": ctl, "trajectory": traj, "staleness_ms": st, "seed": seed,
                                 "rms_x_mm": g, "rms_y_mm": 0.8 * g, "rms_z_mm": 0.2 * g,
                                 "max_abs_s": 0.01 * g if ctl != "pid" else None})
    return rows


def test_sweep_figure_zero_staleness_groups_and_trajectories(tmp_path):
    out = plots.sweep_figure(sweep_rows(), tmp_path / "sweeps" / "staleness.png")
    assert out == tmp_path / "sweeps" / "staleness.png"
    assert_png(out)
    assert plt.get_fignums() == []


def test_sweep_figure_variants(tmp_path):
    rows = [r for r in sweep_rows() if r["trajectory"] == "paper" and r["staleness_ms"] > 0]
    assert_png(plots.sweep_figure(rows, tmp_path / "one_traj.png", y_keys=("rms_x_mm",)))
    rows0 = [r for r in sweep_rows() if r["staleness_ms"] in (0, 1) and r["controller"] == "enhanced"]
    assert_png(plots.sweep_figure(rows0, tmp_path / "zero_and_one.png", y_keys=("rms_x_mm", "rms_z_mm", "max_abs_s")))
    # a single x value is a column of points with nothing to read across: not drawn (the sweep says so instead)
    only0 = [r for r in sweep_rows() if r["staleness_ms"] == 0]
    with pytest.raises(ValueError, match="every row has the same staleness_ms"):
        plots.sweep_figure(only0, tmp_path / "only_zero.png")
    assert not (tmp_path / "only_zero.png").exists()
    with pytest.raises(ValueError):
        plots.sweep_figure([], tmp_path / "empty.png")
    with pytest.raises(ValueError):
        plots.sweep_figure([{"controller": "x", "staleness_ms": -1, "rms_x_mm": 1}], tmp_path / "neg.png")
    plt.close("all")
