"""``spm simulate``: the deterministic one-process run in virtual time."""

from __future__ import annotations

from ..run_args import add_run_options, run_fields


# what the supervisor's breach value is, by reason (servo_loop.supervisor)
_BREACH_VALUE = {"leg soft limit": ("length", " m"), "leg speed": ("rate", " m/s"), "tracking error": ("error", " m"),
                 "encoder jump": ("step", " m")}


def stall_text(st: dict) -> str:
    """``N ms after a M ms stall of this machine``, for a ``supervisor_stop_after_stall`` entry."""
    return f"{st['stop_after_ms']:.0f} ms after a {st['ms']:.0f} ms stall of this machine"


def snap_text(snap: dict) -> str:
    """``snapshot seq N of server X, A ms old (status)``, for a supervisor stop's ``snapshot`` entry."""
    if snap.get("seq") is None or snap.get("status") in ("none", "fallback"):
        return f"{snap.get('status', 'none')} dynamics (no server snapshot)"
    return (f"snapshot seq {snap['seq']} of server {snap.get('server_id') or '?'}, {snap['age_ms']:.2f} ms old "
            f"({snap['status']})")


def summary_table(s: dict) -> str:
    """Human-readable summary of a run."""
    lines = [f"controller {s['controller']}, trajectory {s.get('trajectory')}, disturbance {s.get('disturbance')}, "
             f"staleness {s.get('staleness_model', '-')}, {s['duration_s']:.3f} s"]
    lines.append("              x mm     y mm     z mm  alpha deg  beta deg  gamma deg")
    for k in ("rms_error", "max_error"):
        e = s[k]
        lines.append(f"{k[:3]} error  {e['x_mm']:8.3f} {e['y_mm']:8.3f} {e['z_mm']:8.3f}  {e['alpha_deg']:9.4f} "
                     f"{e['beta_deg']:9.4f}  {e['gamma_deg']:9.4f}")
    lines.append(f"max |s| {s['max_abs_s']:.4f} m/s, outside boundary layer {100 * s['frac_outside_boundary']:.2f}% "
                 f"of ticks; peak force {s['peak_force_n']:.0f} N, limited {100 * s['saturated_frac']:.3f}% of ticks; "
                 f"chattering index {s['chattering_index_n']:.1f} N (after 0.1 s: "
                 f"{s.get('chattering_index_steady_n', float('nan')):.1f} N)")
    d = s.get("disturbance_estimate")
    if d and all(d.get(k) is not None for k in ("x_corr", "y_corr", "x_rel_rms", "y_rel_rms")):
        lines.append(f"disturbance estimate (t >= 2 s): corr x {d['x_corr']:.3f} y {d['y_corr']:.3f}, "
                     f"relative RMS error x {d['x_rel_rms']:.3f} y {d['y_rel_rms']:.3f}")
    elif d:
        lines.append("disturbance estimate: not computed (it is judged from t >= 2 s; this run is shorter)")
    if s.get("supervisor_stop_s") is not None:
        sup = s.get("supervisor") or {}
        what = sup.get("reason")
        if sup.get("leg") is not None and sup.get("value") is not None:
            name, unit = _BREACH_VALUE.get(what, ("value", ""))
            what += f" (leg {sup['leg']}, {name} {sup['value']:.6g}{unit})"
        lines.append(f"STOPPED by the supervisor at t = {s['supervisor_stop_s']:.3f} s: {what} "
                     f"(figures above cover the run until then)")
        snap = sup.get("snapshot")
        if snap:  # the model the commanded forces came from: a forged or broken one shows as such
            lines.append(f"  dynamics in use: {snap_text(snap)}")
        st = s.get("supervisor_stop_after_stall")
        if st:
            from experiments.metrics import STOP_AFTER_STALL_S

            burst = (f"; {st['stalled_ms']:.0f} ms of stalls in the {1e3 * STOP_AFTER_STALL_S:.0f} ms before the stop"
                     if st["stalls"] > 1 else "")
            lines.append(f"  {stall_text(st)} (it ended at t = {st['t_s']:.3f} s{burst}): {st['why']}")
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

        opts = RunOptions(**run_fields(args), staleness=args.staleness)
        summary, _ = simulate(opts)
        if args.json:
            emit_json(summary)
        else:
            print(summary_table(summary))
        return 0


COMMANDS = [Simulate()]
