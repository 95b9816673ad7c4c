"""``spm simulate``: the deterministic one-process run in virtual time."""

from __future__ import annotations

from experiments.run_text import breach_text, snap_text, stall_detail, stall_text  # noqa: F401 (demo: stall_text)

from ..run_args import add_run_options, run_fields


def stopped_lines(s: dict) -> list[str]:
    """The STOPPED line of a run the supervisor stopped, with what preceded it (a stall) and the dynamics in use."""
    sup = s.get("supervisor") or {}
    lines = [f"STOPPED by the supervisor at t = {s['supervisor_stop_s']:.3f} s: {breach_text(sup)} "
             f"(the figures below cover the run until then)"]
    snap = sup.get("snapshot")
    if snap:  # the model the commanded forces came from: a forged or broken one shows as such
        lines.append(f"  dynamics in use: {snap_text(snap)}")
    st = s.get("supervisor_stop_after_stall")
    if st:
        lines.append(f"  {stall_detail(st)}")
    return lines


_AXES = ("x_mm", "y_mm", "z_mm", "alpha_deg", "beta_deg", "gamma_deg")


def error_rows(s: dict) -> list[str]:
    """The tracking-error table: RMS, max, max after the start transient, and the command's start offset."""
    def row(label, e):
        return (f"{label:13s}{e['x_mm']:8.3f} {e['y_mm']:8.3f} {e['z_mm']:8.3f}  {e['alpha_deg']:9.4f} "
                f"{e['beta_deg']:9.4f}  {e['gamma_deg']:9.4f}")

    out = ["              x mm     y mm     z mm  alpha deg  beta deg  gamma deg", row("rms error", s["rms_error"]),
           row("max error", s["max_error"])]
    steady = s.get("max_error_steady")
    if steady and all(steady.get(k) is not None for k in _AXES):
        out.append(row("max, t>=0.1s", steady))
    start = s.get("start_error")
    if start and all(start.get(k) is not None for k in _AXES):
        out.append(row("start offset", start))
        if max(abs(start[k]) for k in ("x_mm", "y_mm", "z_mm")) > 0.5:
            out.append("  (the command starts away from where the platform stands: trajectory (21) starts 2.61 mm "
                       "above home, so the max z error is that offset at t = 0)" if s.get("trajectory") == "paper"
                       else "  (the command starts away from where the platform stands: the max error includes it)")
    return out


def summary_table(s: dict) -> str:
    """Human-readable summary of a run."""
    lines = []
    if s.get("supervisor_stop_s") is not None:  # first: everything below is of a run cut short
        lines += stopped_lines(s)
    lines += [f"controller {s['controller']}, trajectory {s.get('trajectory')}, disturbance {s.get('disturbance')}, "
             f"staleness {s.get('staleness_model', '-')}, {s['duration_s']:.3f} s"]
    lines += error_rows(s)
    applied = s.get("peak_force_applied_n")
    force = (f"peak force commanded {s['peak_force_n']:.0f} N, applied {applied:.0f} N (drive peak "
             f"{s['drive_peak_force_n']:.0f} N)" if applied is not None else f"peak force {s['peak_force_n']:.0f} N")
    lines.append(f"max |s| {s['max_abs_s']:.4f} m/s, outside boundary layer {100 * s['frac_outside_boundary']:.2f}% "
                 f"of ticks; {force}, limited {100 * s['saturated_frac']:.3f}% of ticks; "
                 f"chattering index {s['chattering_index_n']:.1f} N (after 0.1 s: "
                 f"{s.get('chattering_index_steady_n', float('nan')):.1f} N)")
    d = s.get("disturbance_estimate")
    if d and all(d.get(k) is not None for k in ("x_corr", "y_corr", "x_rel_rms", "y_rel_rms")):
        lines.append(f"disturbance estimate (t >= 2 s): corr x {d['x_corr']:.3f} y {d['y_corr']:.3f}, "
                     f"relative RMS error x {d['x_rel_rms']:.3f} y {d['y_rel_rms']:.3f}")
    elif d:
        lines.append("disturbance estimate: not computed (it is judged from t >= 2 s; this run is shorter)")
    st = s["staleness_ms"]
    lines.append(f"staleness ms: p50 {st['p50']:.2f}  p99 {st['p99']:.2f}  max {st['max']:.2f}")
    if s.get("wall_s") is not None and s.get("realtime_factor") is not None:
        lines.append(f"wall {s['wall_s']:.2f} s, {s['realtime_factor']:.1f}x real time")
    return "\n".join(lines)


class Simulate:
    name = "simulate"
    help = "deterministic simulation of the servo, dynamics link and plant in virtual time"

    def add_arguments(self, p):
        add_run_options(p)
        p.add_argument("--staleness", default="pc:2:3", metavar="MODEL",
                       help="snapshot timing: none, const:D, uniform:A:B, period:P:D, pc:A:B (default pc:2:3, the "
                            "paper's PC between two processes: 0.2 ms transport to it, 0.1 ms back, as spm bench "
                            "measures here; pc:A:B:UP:DOWN or pc:A:B:T to set it), pc0:A:B (the PC without "
                            "transport: the default before issue 14), frozen, trace:RUN_DIR (ms)")

    def run(self, args):
        from experiments.simulate import RunOptions, simulate

        from ..main import emit_json

        from ..progress import ProgressLine

        opts = RunOptions(**run_fields(args), staleness=args.staleness)
        line = ProgressLine(opts.duration_s, "simulate ", enabled=None if not args.json else False)
        summary, _ = simulate(opts, progress=line.update_from_view if line.enabled else None)
        line.done()
        if args.json:
            emit_json(summary)
        else:
            print(summary_table(summary))
        from experiments.exit_codes import EXIT_OK, EXIT_SUPERVISOR_STOP

        return EXIT_SUPERVISOR_STOP if summary.get("supervisor_stop_s") is not None else EXIT_OK


COMMANDS = [Simulate()]
