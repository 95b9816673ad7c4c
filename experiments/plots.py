"""Figures of runs as PNG files: the paper's Figures 4-7, loop timing, and parameter sweeps.

Every function takes the per-tick record of ``servo_loop.record`` (a dict of 1-D arrays,
one entry per 1 ms tick) or rows of summary numbers, writes PNG files and returns their
paths. Nothing else is touched: the output directory is created if missing, and every
figure is closed once saved, so repeated calls do not accumulate memory.

* ``paper_figures``: Kim & Lee's Fig. 4 (tracking errors in the six operating coordinates),
  Fig. 5 (sliding function of one leg against the boundary layer ``+-s0``), Fig. 6 (the
  commanded force of that leg against the drive's 720 N peak) and Fig. 7 (the applied
  horizontal force at the centroid against the enhanced SMC's estimate ``w_hat``);
* ``timing_figures``: wake-up latency and measured period, staleness of the dynamics
  snapshot in use, and the time spent in each stage of a tick;
* ``sweep_figure``: summary numbers against staleness (log axis, zero shown at the left edge).

The backend is Agg (files only, no display).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import ticker  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

from . import metrics  # noqa: E402

# Titles at a fixed height above their axes: with ``axes.titley`` unset, matplotlib places every title
# above the axes' tick labels by measuring them at each draw (``_update_title_position``), which took
# 5 of 12 s of a run's seven figures here. No figure of ours has tick labels on top.
matplotlib.rcParams["axes.titley"] = 1.0

DPI = 110
PEAK_FORCE_N = 720.0  # the drive's peak force (paper, section 2)
LIMITED_BIT = 4  # servo_loop.drive.Status.LIMITED: a force command was clipped to the peak force
POSE = ("x", "y", "z", "alpha", "beta", "gamma")
POSE_LABEL = ("x", "y", "z", r"$\alpha$", r"$\beta$", r"$\gamma$")
POSE_UNIT = ("mm", "mm", "mm", "deg", "deg", "deg")
POSE_SCALE = np.array([1e3, 1e3, 1e3, 180 / np.pi, 180 / np.pi, 180 / np.pi])

# the paper draws the conventional SMC dashed and the enhanced SMC solid
_STYLE = {
    "conventional": dict(color="tab:red", linestyle="--", label="conventional SMC"),
    "enhanced": dict(color="tab:blue", linestyle="-", label="enhanced SMC"),
    "pid": dict(color="tab:green", linestyle="-.", label="PID"),
}
_EXTRA_COLORS = ("tab:purple", "tab:orange", "tab:brown", "tab:olive", "tab:cyan", "tab:pink", "tab:gray")
_ORDER = ("conventional", "enhanced", "pid")
_PANEL = "abcdefghijklmnopqrstuvwxyz"


def _style(name: str, others: list[str]) -> dict:
    if name in _STYLE:
        return dict(_STYLE[name])
    i = others.index(name) if name in others else 0
    return dict(color=_EXTRA_COLORS[i % len(_EXTRA_COLORS)], linestyle=":", label=name)


def _ordered(runs: dict) -> list[str]:
    """Controller names in the paper's order (conventional, enhanced), then PID, then the rest as given."""
    known = [k for k in _ORDER if k in runs]
    return known + [k for k in runs if k not in _ORDER]


def _styles(names: list[str]) -> dict:
    others = [n for n in names if n not in _STYLE]
    return {n: _style(n, others) for n in names}


def _margins(fig, left: float, right: float, top: float, bottom: float, hspace: float | None = None,
             wspace: float | None = None) -> None:
    """Fixed margins in inches (and the subplots' spacing as fractions), instead of ``tight_layout``.

    ``tight_layout`` measures every tick label of every axis to place the axes, and that was most
    of the time spent on a run's figures (5 of 13 s for seven); each figure's layout is known, so
    its margins are set once.
    """
    w, h = fig.get_size_inches()
    fig.subplots_adjust(left=left / w, right=1 - right / w, top=1 - top / h, bottom=bottom / h,
                        hspace=hspace, wspace=wspace)


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _default_home() -> np.ndarray:
    """The default platform's home pose (absolute, m and rad); the command is drawn as an offset from it."""
    try:
        from spm_model import default_params

        return np.asarray(default_params().geometry.home_pose(), dtype=float)
    except Exception:  # pragma: no cover - the model package is part of the project
        return np.zeros(6)


# ---------------------------------------------------------------------------------------------
# The paper's Figures 4-7


def paper_figures(runs: dict[str, dict], out_dir: Path, s0_mps: float, applied_xy: np.ndarray | None,
                  leg: int = 1, *, home: np.ndarray | None = None,
                  peak_force_n: float = PEAK_FORCE_N) -> list[Path]:
    """Write the paper's Figures 4-7 for every run in ``runs`` (controller name -> columns).

    ``applied_xy`` is the (n, 2) horizontal force on the upper body (N) against which the
    estimate is drawn in Fig. 7 (``Disturbance.applied_force_xy``); Fig. 7 is written only if
    some run has a nonzero estimate ``w_hat``. ``leg`` (1-based) selects the leg of Figs. 5
    and 6. ``home`` (absolute pose, m and rad; the default platform's if None) is the origin
    of the command drawn in Fig. 4, which the paper's trajectory (21) gives as offsets.
    Without ``applied_xy`` Fig. 7 shows the estimate alone. Bad input (no run, a leg outside
    1..6, an ``applied_xy`` not matching the runs) raises ValueError before anything is written.
    Returns the paths written, in figure order.
    """
    if not runs:
        raise ValueError("paper_figures needs at least one run")
    if not 1 <= int(leg) <= 6:
        raise ValueError(f"leg must be 1..6, got {leg!r}")
    leg = int(leg)
    names = _ordered(runs)
    styles = _styles(names)
    home = _default_home() if home is None else np.asarray(home, dtype=float)
    if applied_xy is not None:
        applied_xy = np.asarray(applied_xy, dtype=float)
        if applied_xy.ndim != 2 or applied_xy.shape[1] < 2:
            raise ValueError(f"applied_xy must be (n, 2), got shape {applied_xy.shape}")
        for n in names:
            if _has_estimate(runs[n]) and np.asarray(runs[n]["t_s"]).size != applied_xy.shape[0]:
                raise ValueError(f"applied_xy has {applied_xy.shape[0]} rows, the {n} run "
                                 f"{np.asarray(runs[n]['t_s']).size} ticks")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [
        _fig4(runs, names, styles, out_dir / "fig4_tracking_errors.png", home),
        _fig5(runs, names, styles, out_dir / "fig5_sliding_functions.png", s0_mps, leg),
        _fig6(runs, names, styles, out_dir / "fig6_control_forces.png", leg, peak_force_n),
    ]
    p7 = _fig7(runs, names, styles, out_dir / "fig7_disturbance.png", applied_xy)
    if p7 is not None:
        paths.append(p7)
    return paths


def run_figures(run_dir: Path, controller: str, s0_mps: float, applied_xy, title: str, cols=None) -> list[Path]:
    """A run's seven figures (the paper's 4-7 and the three timing ones) into ``run_dir/plots``.

    ``cols``: the run's record, if already loaded. Drawn in this process, one after another:
    3.4-4.1 s for all seven on this 2-core VM (16 December 2026). Half of them drawn in a second
    (``spawn``) process was slower there, 5.1-5.5 s, its start-up (numpy, matplotlib) costing
    more than it saved; so there is no parallel mode. Returns the paths written.
    """
    if cols is None:
        from servo_loop import record as rec

        cols = rec.load_record(Path(run_dir))
    out = Path(run_dir) / "plots"
    return paper_figures({controller: cols}, out, s0_mps, applied_xy) + timing_figures(cols, out, title=title)


def _fig4(runs, names, styles, path, home) -> Path:
    fig, axes = plt.subplots(2, 3, figsize=(14, 7), sharex=True)
    ref = runs[names[0]]
    t_ref = np.asarray(ref["t_s"], dtype=float)
    cmd = np.column_stack([np.asarray(ref[f"pose_des_{c}"], dtype=float) for c in POSE])
    cmd = (cmd - home[None, :]) * POSE_SCALE[None, :]
    errors = {n: metrics.pose_errors(runs[n]) for n in names}
    for i, ax in enumerate(axes.flat):
        # the command, on its own (right-hand) scale, light grey behind the errors
        c_i = cmd[:, i]
        if np.nanmax(c_i) - np.nanmin(c_i) > 1e-6:
            axc = ax.twinx()
            axc.plot(t_ref, c_i, color="0.6", linewidth=0.9, alpha=0.6, zorder=0)
            axc.set_ylabel(f"command {POSE_LABEL[i]} ({POSE_UNIT[i]})", color="0.45", fontsize=8)
            axc.tick_params(axis="y", colors="0.45", labelsize=7)
            ax.set_zorder(axc.get_zorder() + 1)
            ax.patch.set_visible(False)
        else:
            ax.text(0.01, 0.03, f"command {POSE_LABEL[i]} = {np.nanmean(c_i):.3g} {POSE_UNIT[i]} throughout",
                    transform=ax.transAxes, fontsize=8, color="0.4")
        rms_txt = []
        for n in names:
            t = np.asarray(runs[n]["t_s"], dtype=float)
            st = styles[n]
            rms = float(np.sqrt(np.nanmean(errors[n][:, i] ** 2)))
            ax.plot(t, errors[n][:, i], color=st["color"], linestyle=st["linestyle"], linewidth=1.0)
            rms_txt.append(f"{n} {rms:.3g}")
        ax.axhline(0.0, color="k", linewidth=0.5)
        ax.set_title(f"{POSE_LABEL[i]} error\nRMS ({POSE_UNIT[i]}): " + ", ".join(rms_txt), fontsize=9)
        ax.set_ylabel(f"error {POSE_LABEL[i]} ({POSE_UNIT[i]})")
        ax.grid(True, alpha=0.3)
        if i >= 3:
            ax.set_xlabel("time (s)")
    handles = [Line2D([], [], color="0.6", linewidth=1.2, label="command (right scale)")]
    handles += [Line2D([], [], color=styles[n]["color"], linestyle=styles[n]["linestyle"], label=styles[n]["label"])
                for n in names]
    fig.legend(handles=handles, loc="upper right", ncol=len(handles), fontsize=9, frameon=False)
    fig.suptitle("Fig. 4  Tracking errors in the operating coordinates (true pose - command)", x=0.01,
                 ha="left")
    _margins(fig, left=0.75, right=0.7, top=1.05, bottom=0.6, hspace=0.32, wspace=0.5)
    return _save(fig, path)


def _fig5(runs, names, styles, path, s0, leg) -> Path:
    n = len(names)
    fig, axes = plt.subplots(n, 1, figsize=(10, 2.6 * n + 0.8), sharex=True, squeeze=False)
    for k, (ax, name) in enumerate(zip(axes[:, 0], names)):
        c = runs[name]
        t = np.asarray(c["t_s"], dtype=float)
        s = np.asarray(c[f"s{leg}"], dtype=float)
        st = styles[name]
        ax.axhspan(-s0, s0, color="0.85", alpha=0.5, zorder=0)
        ax.plot(t, s, color=st["color"], linewidth=0.9, label=f"s{leg}")
        ax.axhline(s0, color="k", linestyle="--", linewidth=0.9, label=rf"$\pm s_0$ = $\pm${s0:g} m/s")
        ax.axhline(-s0, color="k", linestyle="--", linewidth=0.9)
        s_all = np.column_stack([np.asarray(c[f"s{j}"], dtype=float) for j in range(1, 7)])
        out_leg = float(np.mean(np.abs(s) > s0))
        out_any = float(np.mean(np.any(np.abs(s_all) > s0, axis=1)))
        ax.text(0.01, 0.96, f"max |s{leg}| = {np.nanmax(np.abs(s)):.3g} m/s;  outside the layer: "
                            f"{100 * out_leg:.1f} % of ticks (leg {leg}), {100 * out_any:.1f} % (any leg)",
                transform=ax.transAxes, va="top", fontsize=8,
                bbox=dict(boxstyle="round", facecolor="white", alpha=0.8, edgecolor="0.8"))
        lim = max(1.3 * float(np.nanmax(np.abs(s))), 1.8 * s0)
        ax.set_ylim(-lim, lim)
        ax.set_title(f"({_PANEL[k]}) {st['label']}", loc="left")
        ax.set_ylabel(f"s{leg} (m/s)")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="upper right", ncol=2, framealpha=0.8)
    axes[-1, 0].set_xlabel("time (s)")
    fig.suptitle(f"Fig. 5  Sliding function of leg {leg} and the boundary layer", x=0.01, ha="left")
    _margins(fig, left=0.85, right=0.2, top=0.65, bottom=0.55, hspace=0.3)
    return _save(fig, path)


def _fig6(runs, names, styles, path, leg, peak) -> Path:
    n = len(names)
    fig, axes = plt.subplots(n, 1, figsize=(10, 2.8 * n + 0.8), sharex=True, sharey=True, squeeze=False)
    u_all = [np.asarray(runs[name][f"u_cmd{leg}"], dtype=float) for name in names]
    lo = min(float(np.nanmin(u)) for u in u_all)
    hi = max(float(np.nanmax(u)) for u in u_all)
    span = max(hi - lo, 1.0)
    # draw a peak line when the force comes near it (within 40 % of the limit), extending the axis to it
    show_hi = hi > 0.6 * peak
    show_lo = lo < -0.6 * peak
    hi = max(hi, peak) if show_hi else hi
    lo = min(lo, -peak) if show_lo else lo
    span = hi - lo
    lo, hi = lo - 0.06 * span, hi + 0.14 * span  # headroom above for the notes
    if show_hi and show_lo:
        peak_label = f"drive peak $\\pm${peak:g} N"
    else:
        peak_label = f"drive peak {'+' if show_hi else '-'}{peak:g} N"
    any_limited = False
    for k, (ax, name, u) in enumerate(zip(axes[:, 0], names, u_all)):
        c = runs[name]
        t = np.asarray(c["t_s"], dtype=float)
        st = styles[name]
        ax.plot(t, u, color=st["color"], linewidth=0.9)
        for on, v in ((show_hi, peak), (show_lo, -peak)):
            if on:
                ax.axhline(v, color="k", linestyle="--", linewidth=0.9)
        note = f"peak |u{leg}| = {np.nanmax(np.abs(u)):.0f} N"
        if not (show_hi or show_lo):
            note += f" (drive peak {peak:g} N off scale)"
        dt_s = float(np.nanmedian(np.diff(t))) if t.size > 1 else 1e-3
        chat = metrics.chattering_index(np.nan_to_num(u)[:, None], dt_s)
        note += f";  content above {metrics.CHATTER_CUTOFF_HZ:g} Hz: {chat:.2g} N RMS"
        if "write_status" in c:
            ws = np.nan_to_num(np.asarray(c["write_status"], dtype=float)).astype(np.int64)
            lim = (ws & LIMITED_BIT) != 0
            note += f";  force-limited ticks (any leg): {int(lim.sum())}"
            if lim.any():
                any_limited = True
                ax.plot(t[lim], u[lim], "x", color="k", markersize=4)
        ax.text(0.01, 0.97, note, transform=ax.transAxes, va="top", fontsize=8,
                bbox=dict(boxstyle="round", facecolor="white", alpha=0.8, edgecolor="0.8"))
        ax.set_ylim(lo, hi)
        ax.set_title(f"({_PANEL[k]}) {st['label']}", loc="left")
        ax.set_ylabel(f"u{leg} (N)")
        ax.grid(True, alpha=0.3)
    handles = []
    if show_hi or show_lo:
        handles.append(Line2D([], [], color="k", linestyle="--", linewidth=0.9, label=peak_label))
    if any_limited:
        handles.append(Line2D([], [], color="k", marker="x", linestyle="none", markersize=4,
                              label="force limited (any leg)"))
    if handles:
        fig.legend(handles=handles, loc="upper right", ncol=len(handles), fontsize=9, frameon=False)
    axes[-1, 0].set_xlabel("time (s)")
    fig.suptitle(f"Fig. 6  Commanded force u{leg} of leg {leg}", x=0.01, ha="left")
    _margins(fig, left=0.85, right=0.2, top=0.7, bottom=0.55, hspace=0.3)
    return _save(fig, path)


def _has_estimate(c) -> bool:
    keys = ("w_hat_fx", "w_hat_fy")
    if not all(k in c for k in keys):
        return False
    return any(np.any(np.nan_to_num(np.asarray(c[k], dtype=float)) != 0.0) for k in keys)


def _fig7(runs, names, styles, path, applied_xy) -> Path | None:
    est = [n for n in names if _has_estimate(runs[n])]
    if not est:
        return None
    fig, axes = plt.subplots(2, 1, figsize=(10, 6.4), sharex=True)
    for i, (ax, axis) in enumerate(zip(axes, ("x", "y"))):
        if applied_xy is not None:
            t_ref = np.asarray(runs[est[0]]["t_s"], dtype=float)
            ax.plot(t_ref, applied_xy[:, i], color="k", linewidth=1.6)
        notes = []
        for n in est:
            c = runs[n]
            t = np.asarray(c["t_s"], dtype=float)
            st = styles[n]
            ax.plot(t, np.asarray(c[f"w_hat_f{axis}"], dtype=float), color=st["color"], linestyle="--",
                    linewidth=1.1)
            if applied_xy is not None and t.size == applied_xy.shape[0]:
                d = metrics.disturbance_estimate(c, applied_xy)
                if d.get(f"{axis}_corr") is not None:
                    notes.append(f"{st['label']}: corr {d[f'{axis}_corr']:.3f}, "
                                 f"rel. RMS error {d[f'{axis}_rel_rms']:.2f}")
        if notes:
            ax.set_title(f"from t = {metrics.ESTIMATE_FROM_S:g} s:  " + ";  ".join(notes), loc="right", fontsize=8)
        ax.axhline(0.0, color="0.5", linewidth=0.5)
        ax.set_title(f"({_PANEL[i]}) {axis} direction", loc="left")
        ax.set_ylabel(f"force {axis} (N)")
        ax.grid(True, alpha=0.3)
    handles = []
    if applied_xy is not None:
        handles.append(Line2D([], [], color="k", linewidth=1.6, label="applied ($d_x$, $d_y$)"))
    handles += [Line2D([], [], color=styles[n]["color"], linestyle="--", linewidth=1.1,
                       label=f"estimated, {styles[n]['label']}") for n in est]
    fig.legend(handles=handles, loc="upper right", ncol=len(handles), fontsize=9, frameon=False)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle("Fig. 7  Applied and estimated horizontal force at the centroid", x=0.01, ha="left")
    _margins(fig, left=0.85, right=0.2, top=0.7, bottom=0.55, hspace=0.3)
    return _save(fig, path)


# ---------------------------------------------------------------------------------------------
# Loop timing


def _finite(a) -> np.ndarray:
    a = np.asarray(a, dtype=float).ravel()
    return a[np.isfinite(a)]


def _stats_text(a: np.ndarray, unit: str) -> str:
    if a.size == 0:
        return "no data"
    p50, p99, mx = np.percentile(a, 50), np.percentile(a, 99), a.max()
    return f"p50 {p50:.4g} {unit}\np99 {p99:.4g} {unit}\nmax {mx:.4g} {unit}\nn = {a.size}"


def _hist_log(ax, a: np.ndarray, unit: str, color: str, bins: int = 80) -> None:
    """Histogram on a log count axis, with p50, p99 and max drawn as vertical lines."""
    if a.size == 0:
        ax.text(0.5, 0.5, "no data", transform=ax.transAxes, ha="center", va="center")
        return
    lo, hi = float(a.min()), float(a.max())
    if hi - lo < 1.0:
        # (nearly) constant, as in a simulation: a narrow bar in a readable window around it
        mid, half = 0.5 * (lo + hi), max(5.0, 0.02 * abs(0.5 * (lo + hi)))
        lo, hi, bins = mid - half, mid + half, 41
    ax.hist(a, bins=bins, range=(lo, hi), color=color, alpha=0.8)
    ax.set_yscale("log")
    ax.set_ylim(bottom=0.5, top=a.size * 3.0)
    ax.ticklabel_format(axis="x", useOffset=False, style="plain")
    for q, ls in ((50, "-"), (99, "--")):
        ax.axvline(np.percentile(a, q), color="k", linestyle=ls, linewidth=0.9, label=f"p{q}")
    ax.axvline(a.max(), color="tab:red", linestyle=":", linewidth=1.1, label="max")
    ax.text(0.98, 0.96, _stats_text(a, unit), transform=ax.transAxes, ha="right", va="top", fontsize=8,
            family="monospace", bbox=dict(boxstyle="round", facecolor="white", alpha=0.85, edgecolor="0.8"))
    ax.set_ylabel("ticks (log)")
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="upper center")


def timing_figures(cols: dict, out_dir: Path, title: str = "") -> list[Path]:
    """Write ``loop_timing.png``, ``staleness.png`` and ``stage_times.png`` for one run.

    The measured period ``dt_us`` of the first tick (no previous tick, recorded as 0) is left
    out of its histogram. Missing columns are drawn as "no data" rather than failing.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    prefix = f"{title}: " if title else ""
    return [_loop_timing(cols, out_dir, prefix), _staleness(cols, out_dir, prefix), _stage_times(cols, out_dir, prefix)]


def _loop_timing(cols: dict, out_dir: Path, prefix: str) -> Path:
    """Wake-up latency and measured period of the tick, log-count histograms."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.4))
    wake = _finite(cols.get("wake_late_us", []))
    dt = np.asarray(cols.get("dt_us", []), dtype=float)
    dt = _finite(dt[1:] if dt.size and dt[0] == 0 else dt)
    _hist_log(axes[0], wake, "us", "tab:blue")
    axes[0].set_title("wake-up latency")
    axes[0].set_xlabel("wake_late (us)")
    _hist_log(axes[1], dt, "us", "tab:green")
    axes[1].set_title("measured tick period")
    axes[1].set_xlabel("dt (us)")
    fig.suptitle(f"{prefix}servo loop timing", x=0.01, ha="left")
    _margins(fig, left=0.75, right=0.2, top=0.6, bottom=0.55, wspace=0.2)
    return _save(fig, out_dir / "loop_timing.png")


def _staleness(cols: dict, out_dir: Path, prefix: str) -> Path:
    """The age of the dynamics snapshot in use: histogram, over the run, the first 100 ms."""
    fig = plt.figure(figsize=(12, 6.4))
    gs = fig.add_gridspec(2, 2, width_ratios=(1, 1.6))
    ax_h = fig.add_subplot(gs[:, 0])
    ax_t = fig.add_subplot(gs[0, 1])
    ax_z = fig.add_subplot(gs[1, 1])
    st_raw = np.asarray(cols.get("staleness_ms", []), dtype=float)
    t = np.asarray(cols.get("t_s", np.arange(st_raw.size) * 1e-3), dtype=float)
    st = _finite(st_raw)
    if st.size:
        lo, hi = np.floor(st.min()), np.ceil(st.max())
        integral = bool(np.all(st == np.round(st)))
        edges = np.arange(lo - 0.5, hi + 1.5, 1.0) if integral and hi - lo <= 200 else 60
        ax_h.hist(st, bins=edges, color="tab:purple", alpha=0.8, edgecolor="white", linewidth=0.8)
        ax_h.set_ylim(bottom=0.5, top=st.size * 3.0)
        ax_h.set_yscale("log")
        ax_h.axvline(np.percentile(st, 50), color="k", linewidth=0.9, label="p50")
        ax_h.axvline(np.percentile(st, 99), color="k", linestyle="--", linewidth=0.9, label="p99")
        ax_h.axvline(st.max(), color="tab:red", linestyle=":", linewidth=1.1, label="max")
        ax_h.text(0.98, 0.96, _stats_text(st, "ms"), transform=ax_h.transAxes, ha="right", va="top", fontsize=8,
                  family="monospace", bbox=dict(boxstyle="round", facecolor="white", alpha=0.85, edgecolor="0.8"))
        ax_h.legend(fontsize=8, loc="upper left")
        w = 100 if st_raw.size >= 2000 else 1  # windows of 100 ticks: a dense sawtooth reads as a band
        if w > 1:
            m = st_raw.size // w
            blk = st_raw[: m * w].reshape(m, w)
            tb = t[: m * w].reshape(m, w)[:, 0]
            with np.errstate(all="ignore"):
                bmin, bmax, bmean = np.nanmin(blk, axis=1), np.nanmax(blk, axis=1), np.nanmean(blk, axis=1)
            ax_t.fill_between(tb, bmin, bmax, step="post", color="tab:purple", alpha=0.25,
                              label=f"min-max per {w} ticks")
            ax_t.plot(tb, bmean, color="tab:purple", linewidth=1.0, drawstyle="steps-post",
                      label=f"mean per {w} ticks")
            ax_t.legend(fontsize=8, loc="upper right")
        else:
            ax_t.plot(t, st_raw, color="tab:purple", linewidth=0.7, drawstyle="steps-post")
        z = t <= t[0] + 0.1 if t.size else np.zeros(0, bool)
        ax_z.plot(t[z], st_raw[z], color="tab:purple", linewidth=1.0, drawstyle="steps-post",
                  marker=".", markersize=3, label="staleness")
        if "snap_new" in cols:
            new = np.nan_to_num(np.asarray(cols["snap_new"], dtype=float)) > 0
            m = z & new
            ax_z.plot(t[m], st_raw[m], "v", color="tab:orange", markersize=5, label="new snapshot")
        ax_z.legend(fontsize=8, loc="upper right")
    else:
        for ax in (ax_h, ax_t, ax_z):
            ax.text(0.5, 0.5, "no data", transform=ax.transAxes, ha="center", va="center")
    ax_h.set_title("histogram")
    ax_h.set_xlabel("staleness (ms)")
    ax_h.set_ylabel("ticks (log)")
    ax_t.set_title("over the run")
    ax_t.set_ylabel("staleness (ms)")
    ax_z.set_title("first 100 ms")
    ax_z.set_xlabel("time (s)")
    ax_z.set_ylabel("staleness (ms)")
    for ax in (ax_h, ax_t, ax_z):
        ax.grid(True, alpha=0.3)
    fig.suptitle(f"{prefix}age of the dynamics snapshot in use", x=0.01, ha="left")
    _margins(fig, left=0.75, right=0.2, top=0.6, bottom=0.55, hspace=0.35, wspace=0.22)
    return _save(fig, out_dir / "staleness.png")


def _stage_times(cols: dict, out_dir: Path, prefix: str) -> Path:
    """Time per stage of a tick, box plots on a log axis against the 1 ms period."""
    stages = [k for k in ("read_us", "poll_us", "update_us", "write_us", "publish_us", "compute_us")]
    data = [_finite(cols.get(k, [])) for k in stages]
    data = [np.clip(d, 1e-3, None) for d in data]  # log axis: a zero duration is drawn at 1 ns
    fig, ax = plt.subplots(figsize=(11, 5))
    present = [i for i, d in enumerate(data) if d.size]
    if present:
        ax.boxplot([data[i] for i in present], whis=(1, 99), showfliers=True,
                   flierprops=dict(marker=".", markersize=2, alpha=0.4, markeredgecolor="0.4"),
                   medianprops=dict(color="tab:red"))
        ax.set_xticks(range(1, len(present) + 1))
        ax.set_xticklabels([stages[i].removesuffix("_us") + ("\n(whole tick)" if stages[i] == "compute_us" else "")
                            for i in present])
        ax.set_yscale("log")
        top = max(max(float(d.max()) for d in data if d.size), 1000.0)
        for j, i in enumerate(present, start=1):
            d = data[i]
            ax.text(j, top * 2.2, f"p50 {np.percentile(d, 50):.3g}\np99 {np.percentile(d, 99):.3g}\n"
                                  f"max {d.max():.3g}", ha="center", va="bottom", fontsize=7.5, family="monospace")
        ax.axhline(1000.0, color="tab:red", linestyle="--", linewidth=0.9, label="1 ms tick period")
        ax.legend(fontsize=8, loc="lower right")
        ax.set_ylim(top=max(top, 1000.0) * 30)
    else:
        ax.text(0.5, 0.5, "no data", transform=ax.transAxes, ha="center", va="center")
    ax.set_ylabel("time (us, log)")
    ax.set_title("box: p25-p75, whiskers: p1-p99, dots beyond", fontsize=9)
    ax.grid(True, alpha=0.3, axis="y", which="both")
    fig.suptitle(f"{prefix}time spent in each stage of a tick", x=0.01, ha="left")
    _margins(fig, left=0.85, right=0.2, top=0.7, bottom=0.75)
    return _save(fig, out_dir / "stage_times.png")


# ---------------------------------------------------------------------------------------------
# Sweeps

_Y_LABELS = {
    "rms_x_mm": "RMS x error (mm)", "rms_y_mm": "RMS y error (mm)", "rms_z_mm": "RMS z error (mm)",
    "rms_alpha_deg": r"RMS $\alpha$ error (deg)", "rms_beta_deg": r"RMS $\beta$ error (deg)",
    "rms_gamma_deg": r"RMS $\gamma$ error (deg)", "max_abs_s": "max |s| (m/s)",
    "frac_outside_boundary": "fraction of ticks outside the boundary layer", "peak_force_n": "peak force (N)",
    "chattering_index_n": "chattering index (N)", "saturated_frac": "fraction of ticks force-limited",
}
_X_LABELS = {"staleness_ms": "staleness (ms)"}
_TRAJ_STYLES = ("-", "--", ":", "-.", (0, (5, 1, 1, 1)), (0, (1, 3)))
_MARKERS = ("o", "s", "^", "D", "v", "P", "X")


class _PlainLogFormatter(ticker.LogFormatter):
    """Log-axis labels as plain numbers (0.3, 6, 20) rather than powers of ten."""

    def _num_to_string(self, x, vmin, vmax):
        return f"{x:.6g}"


def _num(v):
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if np.isfinite(f) else None


def _spaced_ticks(pos: np.ndarray, min_ratio: float = 1.25) -> list[float]:
    """The distinct positive x values, leaving out any within ``min_ratio`` of the previous tick
    (a measured 5.018 ms beside a simulated 5 ms would print over each other on a log axis)."""
    out: list[float] = []
    for v in np.unique(pos):
        if not out or v / out[-1] >= min_ratio:
            out.append(float(v))
    return out


def sweep_figure(rows: list[dict], out_path: Path, x_key: str = "staleness_ms",
                 y_keys=("rms_x_mm", "rms_y_mm", "rms_z_mm", "max_abs_s"), group_key: str = "controller") -> Path:
    """One subplot per ``y_keys`` entry against ``x_key`` on a log axis, one line per ``group_key`` value.

    A zero ``x`` cannot sit on a log axis: those points are drawn at a stand-in position left
    of the smallest positive value, behind a dotted separator, with the tick labelled "0".
    If the rows hold several ``trajectory`` values each gets its own line style. Rows that
    repeat a (group, trajectory, x) are averaged for the line and shown as small dots.
    Rows missing ``x`` or a y value are left out of that curve. A y axis whose positive values
    span more than a factor of 10 is drawn on a log scale. Rows with a single distinct ``x``
    value raise ValueError (a column of points, nothing to read across: say so instead,
    ``experiments.sweep.figure_plan``).
    """
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    y_keys = tuple(y_keys)
    if not y_keys:
        raise ValueError("sweep_figure needs at least one y key")
    pts = [r for r in rows if _num(r.get(x_key)) is not None]
    if not pts:
        raise ValueError(f"no row has a numeric {x_key!r}")
    xs = np.array([_num(r[x_key]) for r in pts])
    if np.any(xs < 0):
        raise ValueError(f"{x_key} must be >= 0 on a log axis")
    if np.unique(xs).size < 2:
        raise ValueError(f"every row has the same {x_key} ({xs[0]:g}): nothing to draw against it")
    pos = xs[xs > 0]
    has_zero = bool(np.any(xs == 0))
    if pos.size:
        x_zero = float(pos.min()) / (4.0 if pos.max() / pos.min() > 10 else 2.0)
    else:
        x_zero = 1.0
    groups = list(dict.fromkeys(str(r.get(group_key, "")) for r in pts))
    trajs = list(dict.fromkeys(str(r.get("trajectory", "")) for r in pts))
    multi_traj = len(trajs) > 1
    gstyle = {}
    for i, g in enumerate(groups):
        st = _STYLE.get(g)
        gstyle[g] = (st["color"] if st else _EXTRA_COLORS[i % len(_EXTRA_COLORS)], _MARKERS[i % len(_MARKERS)])
    tstyle = {tr: _TRAJ_STYLES[i % len(_TRAJ_STYLES)] for i, tr in enumerate(trajs)}

    n = len(y_keys)
    ncols = n if n <= 3 else (2 if n == 4 else 3)
    nrows = -(-n // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.2 * ncols, 3.9 * nrows + 0.6), squeeze=False)
    legend = {}
    for k, yk in enumerate(y_keys):
        ax = axes.flat[k]
        all_y = []
        for g in groups:
            for tr in trajs:
                sel = [(xv if xv > 0 else x_zero, _num(r.get(yk)))
                       for r, xv in zip(pts, xs)
                       if str(r.get(group_key, "")) == g and str(r.get("trajectory", "")) == tr]
                sel = [(a, b) for a, b in sel if b is not None]
                if not sel:
                    continue
                arr = np.array(sel)
                ux = np.unique(arr[:, 0])
                uy = np.array([arr[arr[:, 0] == u, 1].mean() for u in ux])
                color, marker = gstyle[g]
                label = g if not multi_traj else f"{g} / {tr}"
                if has_zero and ux[0] == x_zero:
                    # zero is not on the log scale: its point is joined to the rest by a thin dotted line
                    ax.plot(ux[:2], uy[:2], color=color, linestyle=":", linewidth=0.9)
                    ax.plot(ux[:1], uy[:1], color=color, marker=marker, markersize=5, linestyle="none")
                    ax.plot(ux[1:], uy[1:], color=color, linestyle=tstyle[tr], marker=marker, markersize=5,
                            linewidth=1.3)
                else:
                    ax.plot(ux, uy, color=color, linestyle=tstyle[tr], marker=marker, markersize=5, linewidth=1.3)
                if (g, tr) not in legend:
                    legend[(g, tr)] = Line2D([], [], color=color, linestyle=tstyle[tr], marker=marker, markersize=5,
                                             linewidth=1.3, label=label)
                if arr.shape[0] > ux.size:
                    ax.plot(arr[:, 0], arr[:, 1], ".", color=color, alpha=0.4, markersize=4)
                all_y.extend(arr[:, 1].tolist())
        ax.set_xscale("log")
        if has_zero:
            # the stand-in for zero: a labelled tick and a separator between it and the real axis
            sep = float(np.sqrt(x_zero * pos.min())) if pos.size else x_zero * 1.5
            ax.axvline(sep, color="0.5", linestyle=":", linewidth=1.0)
            ax.set_xlim(left=x_zero / 1.6)
            tv = _spaced_ticks(pos)
            ax.set_xticks([x_zero] + tv)
            ax.set_xticklabels(["0"] + [f"{v:.3g}" for v in tv])
            ax.xaxis.set_minor_locator(ticker.NullLocator())
        elif pos.size:
            tv = _spaced_ticks(pos)
            ax.set_xticks(tv)
            ax.set_xticklabels([f"{v:.3g}" for v in tv])
            ax.xaxis.set_minor_locator(ticker.NullLocator())
        ally = np.array(all_y)
        if ally.size and np.all(ally > 0) and ally.max() / ally.min() > 10:  # groups decades apart
            ax.set_yscale("log")
            ax.yaxis.set_major_formatter(_PlainLogFormatter())  # plain numbers, not 6x10^0
            ax.yaxis.set_minor_formatter(_PlainLogFormatter(minor_thresholds=(2, 0.5)))
        ax.set_xlabel(_X_LABELS.get(x_key, x_key) + (" (log; 0 at the left edge)" if has_zero else " (log)"))
        ax.set_ylabel(_Y_LABELS.get(yk, yk))
        ax.set_title(_Y_LABELS.get(yk, yk), fontsize=10)
        ax.grid(True, alpha=0.3, which="both")
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    fig.suptitle(f"sweep over {x_key}, by {group_key}" + (" and trajectory" if multi_traj else ""), x=0.01, ha="left")
    # one legend for all panels, under the title; the panels start below it
    height = fig.get_figheight()
    ncol = min(len(legend), 4)
    legend_rows = -(-len(legend) // max(ncol, 1))
    top = 1.0 - (0.28 + 0.24 * legend_rows) / height
    if legend:
        fig.legend(handles=list(legend.values()), loc="upper center", bbox_to_anchor=(0.5, 1.0 - 0.3 / height),
                   ncol=ncol, fontsize=9, frameon=False)
    fig.tight_layout(rect=(0, 0, 1, top))
    return _save(fig, out_path)


# ---------------------------------------------------------------------------------------------
# Monte Carlo studies (spm study): intervals drawn as shaded bands around the median


_CELL_AXES = ("trajectory", "payload_error", "disturbance_scale", "timing")
_CELL_AXIS_LABEL = {"trajectory": "trajectory", "payload_error": "payload error (fraction)",
                    "disturbance_scale": "disturbance amplitude scale", "timing": "timing model"}


def _study_x(cells: list[dict]):
    """``(x of each cell, tick labels or None, axis label)``: a numeric axis when only one numeric setting varies."""
    varying = [a for a in _CELL_AXES if len({json_key(c.get(a)) for c in cells}) > 1]
    if len(varying) == 1 and all(_num(c.get(varying[0])) is not None for c in cells):
        a = varying[0]
        return [float(c[a]) for c in cells], None, _CELL_AXIS_LABEL[a]
    labels = list(dict.fromkeys(_cell_label(c, varying) for c in cells))
    return [labels.index(_cell_label(c, varying)) for c in cells], labels, "cell"


def json_key(v) -> str:
    import json

    return json.dumps(v, sort_keys=True)


_CELL_SHORT = {"trajectory": "", "payload_error": "payload ", "disturbance_scale": "dist. x", "timing": ""}


def _cell_label(c: dict, axes) -> str:
    def show(v):
        if isinstance(v, dict) and "uniform" in v:
            return f"U({v['uniform'][0]:g},{v['uniform'][1]:g})"
        if isinstance(v, str) and len(v) > 14:
            return "..." + v[-11:]  # a CSV path: its end
        return f"{v:g}" if isinstance(v, (int, float)) else str(v)

    return "\n".join(f"{_CELL_SHORT[a]}{show(c.get(a))}" for a in axes) or "the cell"


def _band(ax, x, ticks, lo, med, hi, color, label, marker, slot=(0, 1)):
    """One controller's median and band: a continuous band on a numeric axis, a box per cell on a categorical one
    (``slot``: this controller's place ``(i, n)`` side by side within a cell's width)."""
    lo, med, hi = (np.array([np.nan if v is None else v for v in a], dtype=float) for a in (lo, med, hi))
    x = np.asarray(x, dtype=float)
    o = np.argsort(x, kind="stable")
    x, lo, med, hi = x[o], lo[o], med[o], hi[o]
    if ticks is None and x.size > 1:
        ax.fill_between(x, lo, hi, color=color, alpha=0.22, linewidth=0)
        ax.plot(x, med, color=color, marker=marker, markersize=4, linewidth=1.3, label=label)
    else:
        w = 0.7 / slot[1]
        for i in range(x.size):  # unrelated cells are not joined
            a = x[i] - 0.35 + slot[0] * w
            ax.fill_between([a, a + w], [lo[i]] * 2, [hi[i]] * 2, color=color, alpha=0.25, linewidth=0,
                            label=label if i == 0 else None)
            ax.plot([a, a + w], [med[i]] * 2, color=color, linewidth=1.8)


def _study_panels(cells, panels, title, out_path, ylim01=False):
    """A subplot per entry ``(title, ylabel, fn(cell) -> (lo, median, hi) or None)`` of ``panels``.

    Each controller gets a band (its interval) and its median in every subplot.
    """
    controllers = list(dict.fromkeys(c["controller"] for c in cells))
    n = len(panels)
    ncols = min(n, 3) if n != 4 else 2
    nrows = -(-n // ncols)
    height = 3.3 * nrows + 1.0
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.8 * ncols, height), squeeze=False)
    # fixed margins, no layout engine: it would draw every figure twice
    fig.subplots_adjust(left=0.95 / (4.8 * ncols), right=1 - 0.15 / (4.8 * ncols), bottom=0.75 / height,
                        top=1 - 0.75 / height, wspace=0.38, hspace=0.55)
    # every controller has the same cells: one x axis for all
    x, ticks, axis_label = _study_x([c for c in cells if c["controller"] == controllers[0]])
    for k, (ptitle, ylabel, fn) in enumerate(panels):
        ax = axes.flat[k]
        for i, ctl in enumerate(controllers):
            cc = [c for c in cells if c["controller"] == ctl]
            vals = [fn(c) or (None, None, None) for c in cc]
            if all(v[1] is None for v in vals):
                continue
            st = _style(ctl, controllers)
            _band(ax, x[:len(cc)], ticks, [v[0] for v in vals], [v[1] for v in vals], [v[2] for v in vals],
                  st["color"], st["label"], _MARKERS[i % len(_MARKERS)], slot=(i, len(controllers)))
        if ticks is not None:
            ax.set_xlim(-0.5, len(ticks) - 0.5)
            ax.set_xticks(range(len(ticks)))
            ax.set_xticklabels(ticks, fontsize=7)
        if not ax.has_data():
            ax.text(0.5, 0.5, "not applicable to these runs", transform=ax.transAxes, ha="center", va="center",
                    color="0.4")
        if ylim01:
            ax.set_ylim(-0.03, 1.03)
        ax.set_title(ptitle, fontsize=10)
        ax.set_ylabel(ylabel)
        ax.set_xlabel(axis_label if ticks is None else "")
        ax.grid(True, alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    legend = {}
    for ax in list(axes.flat)[:n]:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            legend.setdefault(lab, h)
    handles, labels = list(legend.values()), list(legend)
    if handles:
        fig.legend(handles, labels, loc="upper right", bbox_to_anchor=(1.0, 1.0 - 0.05 / height), fontsize=9,
                   frameon=False, ncol=min(len(labels), 3))
    fig.suptitle(title, x=0.01, y=1 - 0.08 / height, ha="left", va="top", fontsize=11)
    return _save(fig, out_path)


def study_figures(res: dict, out_dir: Path) -> list[Path]:
    """The figures of a study (``experiments.study``): medians with their 95% intervals as bands.

    ``study_figures.png``: each figure's median and 2.5-97.5 percentile band per controller
    against the cell; ``study_claims.png``: each claim's probability with its 95% Wilson band;
    ``study_tolerance.png``: the staleness tolerance's median and band (if the study has one).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cells = [c for c in res.get("cells", []) if isinstance(c, dict)]
    if not cells:
        return []
    defined = res.get("figures_defined", {})
    n_draws = max((c.get("draws") or 0) for c in cells)
    out = []

    def fig_of(key):
        def fn(c):
            f = (c.get("figures") or {}).get(key)
            return None if not f else (f.get("lo"), f.get("median"), f.get("hi"))
        return fn

    panels = []
    for key, d in defined.items():
        unit = d.get("unit") or ""
        panels.append((d.get("label", key), f"{key}" + (f" ({unit})" if unit else ""), fig_of(key)))
    out.append(_study_panels(cells, panels, f"study: median and 95% interval over {n_draws} draws per cell",
                             out_dir / "study_figures.png"))
    names = list(dict.fromkeys(n for c in cells for n in (c.get("claims") or {})))
    if names:
        def claim_of(name):
            def fn(c):
                d = (c.get("claims_detail") or {}).get(name)
                p = (c.get("claims") or {}).get(name)
                return None if d is None or p is None else (d.get("lo"), p, d.get("hi"))
            return fn

        out.append(_study_panels(cells, [(n.replace("_", " "), "probability", claim_of(n)) for n in names],
                                 "study: probability that each paper claim holds (band: 95% Wilson interval)",
                                 out_dir / "study_claims.png", ylim01=True))
    if any(c.get("tolerance_ms") for c in cells):
        def tol(c):
            t = c.get("tolerance_ms") or {}
            return None if t.get("median") is None else (t.get("lo"), t.get("median"), t.get("hi"))

        out.append(_study_panels(cells, [("staleness tolerance", "tolerance (ms)", tol)],
                                 "study: staleness tolerance (RMS position within 10% of age 0), median and 95% "
                                 "interval", out_dir / "study_tolerance.png"))
    return out
