"""Reports of run and sweep directories: ``spm report DIR``.

``write_report(dir)`` looks at ``dir``, decides what it holds, and writes two files:

* ``report.html``: self-contained (inline CSS, every figure embedded as a base64 PNG data
  URI, no external resource), readable offline and attachable to a mail;
* ``report.md``: the same text and tables, with the figures referenced as PNG files by a
  path relative to the Markdown file.

Directories it understands (``detect_kind``):

* ``"simulate"``: written by ``spm simulate --out DIR`` (``summary.json``, ``options.json``,
  ``record.npy`` + ``record.json``);
* ``"launch"``: written by ``spm launch --out DIR`` (``summary.json``, ``launch.json``,
  ``servo.json``, ``dynamics_server.json``, ``record.bin``/``record.npy``, ``plots/``);
* ``"sweep"``: written by ``spm sweep --out DIR`` (``results.json`` with ``config``,
  ``rows`` and ``tolerance_ms``; ``plots/*.png``);
* ``"study"``: written by ``spm study --out DIR`` (``study.json`` with ``cells``, ``draws.csv``,
  ``plots/study_*.png``: medians with their 95% intervals drawn as bands).

A run's report reads from the top: how the run ended when not at its end (STOPPED by the
supervisor with its reason, time and the dynamics in use; ENDED EARLY; INTERRUPTED; a process
that FAILED), then the verdict (the paper's claims for the run's controller, each met or not
with this run's figures, judged by ``experiments.study``'s one definition of each claim), then
the figures, then the tables (headline numbers, launch timing, settings, all values). One tick
count is shown, the loop's (the per-tick record's rows); when a supervisor stop cut the
summary's numbers short the report says which first K of those N ticks they cover. No table
row is a null: null keys are named once, below their table.

For a run the paper's Figures 4-7 and the loop-timing / staleness / stage-time figures are
taken from ``DIR/plots/`` when they are there and drawn into it (``experiments.plots``) from
the per-tick record when they are not (or always, with ``replot=True``). For a sweep every
PNG of ``DIR/plots/`` is shown; if there is none, ``sweep.png`` is drawn from the rows.
Missing optional keys show as "n/a"; keys the report does not know are still listed (the
settings tables and the "all values" sections are flattened from the JSON files).
"""

from __future__ import annotations

import base64
import html
import json
import math
import os
from pathlib import Path

import numpy as np

from spm_model import OptionError

DEFAULT_S0_MPS = 0.06  # the paper's boundary layer, unless the run's options say otherwise
PEAK_FORCE_N = 720.0  # the drive's peak force (paper, section 2)

PAPER_FIGURES = ("fig4_tracking_errors.png", "fig5_sliding_functions.png", "fig6_control_forces.png",
                 "fig7_disturbance.png")
TIMING_FIGURES = ("loop_timing.png", "staleness.png", "stage_times.png")
_RUN_KINDS = {"simulate": "spm simulate run", "launch": "spm launch run (two processes)"}
NA = "n/a"

_CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; max-width: 1100px;
       margin: 1.5em auto; padding: 0 1em; color: #222; line-height: 1.45; }
h1 { font-size: 1.5em; border-bottom: 2px solid #444; padding-bottom: .2em; }
h2 { font-size: 1.25em; margin-top: 1.8em; border-bottom: 1px solid #bbb; }
h3 { font-size: 1.05em; margin-top: 1.3em; }
div.scroll { overflow-x: auto; margin: .6em 0 1em; }
table { border-collapse: collapse; font-size: .9em; }
th, td { border: 1px solid #999; padding: .25em .6em; text-align: left; vertical-align: top; }
th { background: #eee; }
td.num { text-align: right; font-variant-numeric: tabular-nums; font-family: Menlo, Consolas, monospace; }
figure { margin: 1em 0 2em; }
figure img { max-width: 100%; border: 1px solid #ccc; }
figcaption { font-size: .9em; color: #333; margin-top: .3em; }
p.note { color: #8a4b00; background: #fff5e6; border-left: 3px solid #e0a040; padding: .3em .6em; }
p.alert { color: #5c0000; background: #fde8e8; border-left: 5px solid #c00000; padding: .5em .8em; font-size: 1.05em; }
code { background: #f3f3f3; padding: 0 .2em; }
details { margin: .8em 0; }
summary { cursor: pointer; font-weight: 600; }
"""


# ---------------------------------------------------------------------------------------------
# Reading a directory


def _bad_dir(d: Path, why: str) -> OptionError:
    return OptionError("DIR", str(d), why)


def _read_json(path: Path, d: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise _bad_dir(d, f"{path.name} is not readable JSON ({type(e).__name__})") from None


def _read_json_opt(path: Path):
    """A JSON file's content, or None if it is missing or unreadable (optional files)."""
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None


def detect_kind(directory) -> str:
    """``"simulate"``, ``"launch"``, ``"sweep"`` or ``"study"``; anything else raises OptionError naming ``DIR``."""
    d = Path(directory)
    if not d.is_dir():
        raise _bad_dir(d, "must be an existing run, sweep or study directory")
    if (d / "study.json").is_file():
        return "study"
    if (d / "results.json").is_file():
        return "sweep"
    if (d / "summary.json").is_file():
        if (d / "launch.json").is_file():
            return "launch"
        if (d / "options.json").is_file() or (d / "record.json").is_file():
            return "simulate"
    raise _bad_dir(d, "is neither a run directory (summary.json with options.json or launch.json, from spm "
                      "simulate/launch --out) nor a sweep directory (results.json, from spm sweep --out) nor a "
                      "study directory (study.json, from spm study --out)")


# ---------------------------------------------------------------------------------------------
# Formatting


def _num(v):
    """``v`` as a finite float, or None (bools, strings, None and non-finite numbers are not numbers here)."""
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def fmt(v, spec: str = ".3f", unit: str = "", scale: float = 1.0) -> str:
    """A number formatted with ``spec`` (times ``scale``) and ``unit``; "n/a" if it is not a finite number."""
    f = _num(v)
    if f is None:
        return NA
    s = format(f * scale, spec)
    return f"{s} {unit}" if unit else s


def fmt_pct(v, decimals: int = 2) -> str:
    """A fraction as a percentage."""
    return fmt(v, f".{decimals}f", "%", 100.0)


def _get(d, *keys):
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def _triplet(d, spec: str, unit: str) -> str:
    """``p50 / p99 / max`` of a percentile dict."""
    if not isinstance(d, dict):
        return NA
    return " / ".join(fmt(d.get(k), spec) for k in ("p50", "p99", "max")) + (f" {unit}" if unit else "")


def _value_text(v) -> str:
    """Any JSON value as one line of text (settings tables)."""
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return format(v, ".6g") if math.isfinite(v) else str(v)
    if isinstance(v, (list, tuple)):
        if all(not isinstance(x, (dict, list, tuple)) for x in v):
            return "[" + ", ".join(_value_text(x) for x in v) + "]"
        return json.dumps(v, default=str)
    if isinstance(v, dict):
        return json.dumps(v, default=str)
    return str(v)


def flatten(d, prefix: str = "") -> list[tuple[str, str]]:
    """Nested dicts as ``(dotted.key, text)`` rows; empty dicts and lists are shown as such."""
    rows: list[tuple[str, str]] = []
    if not isinstance(d, dict):
        return [(prefix or "value", _value_text(d))]
    for k, v in d.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, dict) and v:
            rows.extend(flatten(v, key))
        else:
            rows.append((key, _value_text(v)))
    return rows


def _cell(key: str, v) -> str:
    """A sweep-table cell, formatted by the key's unit suffix."""
    f = _num(v)
    if f is None:
        return NA if v is None else _value_text(v)
    if isinstance(v, int) and not isinstance(v, bool):
        return str(v)
    k = key.lower()
    if k.endswith("_mm"):
        return format(f, ".3f")
    if k.endswith("_deg"):
        return format(f, ".4f")
    if k == "max_abs_s" or k.endswith("_mps"):
        return format(f, ".4f")
    if k.endswith("_s"):
        return format(f, ".3f")
    if "frac" in k:
        return format(f, ".4f")
    if k.endswith("_n"):
        return format(f, ".1f")
    if k.endswith("_us"):
        return format(f, ".1f")
    if k.endswith("_ms"):
        return format(f, ".6g")
    return format(f, ".4g")


# ---------------------------------------------------------------------------------------------
# The document: a list of blocks, rendered to HTML and to Markdown
#
#   ("h", level, text) | ("p", text) | ("note", text) | ("alert", heading, text)
#   | ("table", headers, rows, numeric_cols)
#   | ("figure", path, caption) | ("details", title, blocks)


def _table(headers, rows, numeric=()) -> tuple:
    return ("table", list(headers), [list(r) for r in rows], set(numeric))


def _figure_block(path: Path, caption: str) -> tuple:
    return ("figure", Path(path), caption)


def render_html(title: str, blocks: list) -> str:
    out = ["<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
           '<meta name="viewport" content="width=device-width, initial-scale=1">',
           f"<title>{html.escape(title)}</title>", f"<style>{_CSS}</style>", "</head>", "<body>",
           f"<h1>{html.escape(title)}</h1>"]
    out.extend(_html_blocks(blocks))
    out += ["</body>", "</html>", ""]
    return "\n".join(out)


def _html_blocks(blocks) -> list[str]:
    e = html.escape
    out = []
    for b in blocks:
        kind = b[0]
        if kind == "h":
            lvl = min(max(int(b[1]), 2), 4)
            out.append(f"<h{lvl}>{e(b[2])}</h{lvl}>")
        elif kind == "p":
            out.append(f"<p>{e(b[1])}</p>")
        elif kind == "note":
            out.append(f'<p class="note">{e(b[1])}</p>')
        elif kind == "alert":  # how the run ended, when not at its end: first, before anything else
            out.append(f'<p class="alert"><strong>{e(b[1])}</strong> {e(b[2])}</p>')
        elif kind == "table":
            _, headers, rows, numeric = b
            out.append('<div class="scroll"><table>')
            out.append("<thead><tr>" + "".join(f"<th>{e(str(h))}</th>" for h in headers) + "</tr></thead>")
            out.append("<tbody>")
            for r in rows:
                cells = []
                for i, c in enumerate(r):
                    cls = ' class="num"' if i in numeric else ""
                    cells.append(f"<td{cls}>{e(str(c))}</td>")
                out.append("<tr>" + "".join(cells) + "</tr>")
            out.append("</tbody></table></div>")
        elif kind == "figure":
            _, path, caption = b
            data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
            out.append("<figure>")
            out.append(f'<img src="data:image/png;base64,{data}" alt="{e(Path(path).name, quote=True)}">')
            out.append(f"<figcaption><b>{e(Path(path).name)}</b>: {e(caption)}</figcaption>")
            out.append("</figure>")
        elif kind == "details":
            out.append(f"<details><summary>{e(b[1])}</summary>")
            out.extend(_html_blocks(b[2]))
            out.append("</details>")
        else:  # pragma: no cover - a programming error
            raise ValueError(f"unknown block {kind!r}")
    return out


def _md_cell(text) -> str:
    return str(text).replace("\\", "\\\\").replace("|", "\\|").replace("\n", " ")


def render_markdown(title: str, blocks: list, md_dir: Path) -> str:
    out = [f"# {title}", ""]
    out.extend(_md_blocks(blocks, Path(md_dir), 2))
    return "\n".join(out).rstrip() + "\n"


def _md_blocks(blocks, md_dir: Path, depth: int) -> list[str]:
    out = []
    for b in blocks:
        kind = b[0]
        if kind == "h":
            out += ["#" * min(max(int(b[1]), 2), 6) + " " + b[2], ""]
        elif kind == "p":
            out += [b[1], ""]
        elif kind == "note":
            out += [f"> **Note:** {b[1]}", ""]
        elif kind == "alert":
            out += [f"> **{b[1]}** {b[2]}", ""]
        elif kind == "table":
            _, headers, rows, numeric = b
            out.append("| " + " | ".join(_md_cell(h) for h in headers) + " |")
            out.append("|" + "|".join(" ---: " if i in numeric else " --- " for i in range(len(headers))) + "|")
            for r in rows:
                out.append("| " + " | ".join(_md_cell(c) for c in r) + " |")
            out.append("")
        elif kind == "figure":
            _, path, caption = b
            rel = Path(os.path.relpath(Path(path).resolve(), md_dir.resolve())).as_posix()
            out += [f"![{Path(path).name}]({rel})", "", f"*{Path(path).name}*: {caption}", ""]
        elif kind == "details":
            out += ["#" * min(depth + 1, 6) + " " + b[1], ""]
            out.extend(_md_blocks(b[2], md_dir, depth + 1))
    return out


# ---------------------------------------------------------------------------------------------
# Runs


def s0_from_options(options) -> float:
    """The boundary layer s0 (m/s): an ``s0_mps``/``s0`` option if the run has one, else the paper's 0.06."""
    if isinstance(options, dict):
        for k in ("s0_mps", "s0", "boundary_layer_mps"):
            f = _num(options.get(k))
            if f is not None and f > 0:
                return f
        for v in options.values():
            if isinstance(v, dict):
                f = s0_from_options(v)
                if f != DEFAULT_S0_MPS:
                    return f
    return DEFAULT_S0_MPS


def applied_force_xy(options: dict, summary: dict, t):
    """The disturbance's horizontal force on the upper body at times ``t`` (n, 2), or None if unknown.

    The name comes from the options (``--disturbance`` as given, a CSV path included) or
    else from the summary; the mass is the default platform's upper body with the payload
    scaled by ``1 + payload_error``.
    """
    from hil.factory import applied_force_xy as applied
    from spm_model import ValidationError, default_params

    names = [n for n in (_get(options, "disturbance"), _get(summary, "disturbance")) if isinstance(n, str) and n]
    pe = _num(_get(options, "payload_error"))
    if pe is None:
        pe = _num(_get(summary, "payload_error")) or 0.0
    for name in names:
        try:
            return applied(name, default_params(), pe, t)
        except (ValidationError, UnicodeDecodeError):  # an unresolvable name only drops the reference curve
            continue
    return None


def _has_estimate(cols) -> bool:
    return any(k in cols and np.any(np.nan_to_num(np.asarray(cols[k], dtype=float)) != 0.0)
               for k in ("w_hat_fx", "w_hat_fy"))


def run_figures(d: Path, kind: str, summary: dict, options: dict, cols, replot: bool = False):
    """The run's figures in ``d/plots`` (drawn there if missing): ``(paths, notes)``."""
    plot_dir = d / "plots"
    notes: list[str] = []
    have = lambda names: all((plot_dir / n).is_file() for n in names)  # noqa: E731
    if cols is not None and cols.get("t_s") is not None and len(cols["t_s"]) > 0:
        from . import plots

        need_paper = replot or not have(PAPER_FIGURES[:3]) or (
            not (plot_dir / PAPER_FIGURES[3]).is_file() and _has_estimate(cols))
        if need_paper:
            try:
                controller = str(summary.get("controller") or options.get("controller") or "run")
                applied = applied_force_xy(options, summary, cols["t_s"])
                plots.paper_figures({controller: cols}, plot_dir, s0_from_options(options), applied, leg=1)
            except Exception as e:  # noqa: BLE001 - the report still has its tables
                notes.append(f"could not draw the paper's figures from the record: {type(e).__name__}: {e}")
        if replot or not have(TIMING_FIGURES):
            try:
                plots.timing_figures(cols, plot_dir, title=f"spm {kind} {d.name}")
            except Exception as e:  # noqa: BLE001
                notes.append(f"could not draw the timing figures from the record: {type(e).__name__}: {e}")
    elif cols is not None and not (have(PAPER_FIGURES[:3]) and have(TIMING_FIGURES)):
        notes.append("the per-tick record is empty, so missing figures could not be drawn")
    known = PAPER_FIGURES + TIMING_FIGURES
    paths = [plot_dir / n for n in known if (plot_dir / n).is_file()]
    if plot_dir.is_dir():
        paths += sorted(p for p in plot_dir.glob("*.png") if p.name not in known)
    return paths, notes


def _load_cols(d: Path):
    from servo_loop.record import load_record

    try:
        cols = load_record(d)
    except Exception as e:  # noqa: BLE001
        return None, (f"the per-tick record could not be read ({type(e).__name__}: {e}); figures missing from "
                      "plots/ could not be drawn")
    return cols, None


def _kv_blocks(d, headers=("key", "value"), empty="(none recorded)") -> list:
    """A flattened JSON object as a key/value table without rows of nulls; the null keys named in one line."""
    rows = flatten(d)
    shown = [r for r in rows if r[1] != "null"]
    nulls = [k for k, v in rows if v == "null"]
    out = [_table(list(headers), shown or [[empty, ""]])]
    if nulls:
        out.append(("p", "Not set (null): " + ", ".join(nulls) + "."))
    return out


# ---------------------------------------------------------------------------------------------
# The verdict: the paper's claims, judged on this run by experiments.study's one definition of each

MET, NOT_MET, NOT_APPLICABLE = "met", "NOT MET", "not applicable"
SINGLE_RUN = "not judged in a single run"
_CONTROLLER_NAMES = {"enhanced": "enhanced SMC", "conventional": "conventional SMC",
                     "pid": "PID with gravity feed-forward"}
START_OFFSET_MM = 0.5  # a command that starts this far (or more) from where the platform stands is explained
START_OFFSET_DEG = 0.05
_AXES = (("x_mm", "x", "mm", ".3f"), ("y_mm", "y", "mm", ".3f"), ("z_mm", "z", "mm", ".3f"),
         ("alpha_deg", "α", "deg", ".4f"), ("beta_deg", "β", "deg", ".4f"), ("gamma_deg", "γ", "deg", ".4f"))


def claims_row(summary: dict) -> dict | None:
    """The run's summary as the per-draw row ``experiments.study.draw_claims`` judges.

    Parameters
    ----------
    summary : dict
        A run's ``summary.json`` (``spm simulate`` or ``spm launch``).

    Returns
    -------
    dict or None
        The keys a sweep row gives the claims (``max_abs_s`` in m/s, ``rms_x_mm``, ``rms_y_mm``,
        ``estimate_x_corr``, ``estimate_y_corr``, ``saturated_frac_steady``, ``supervisor_stop_s``);
        None when the run has no controlled tick to judge (no ``max_abs_s``).
    """
    if _num(summary.get("max_abs_s")) is None:
        return None
    rms = summary.get("rms_error") if isinstance(summary.get("rms_error"), dict) else {}
    de = summary.get("disturbance_estimate") if isinstance(summary.get("disturbance_estimate"), dict) else {}
    return {"max_abs_s": float(summary["max_abs_s"]), "rms_x_mm": rms.get("x_mm"), "rms_y_mm": rms.get("y_mm"),
            "estimate_x_corr": de.get("x_corr"), "estimate_y_corr": de.get("y_corr"),
            "saturated_frac_steady": summary.get("saturated_frac_steady"),
            "supervisor_stop_s": summary.get("supervisor_stop_s")}


def _claim_figures(name: str, s: dict) -> str:
    """This run's figures a claim is judged by, as one phrase."""
    from . import metrics
    from .study import CORR_MIN, S0_MPS

    if name in ("inside_boundary_layer", "leaves_boundary_layer"):
        mas = _num(s.get("max_abs_s"))
        return (f"max |s| {fmt(mas, '.4f', 'm/s')} = {fmt(None if mas is None else mas / S0_MPS, '.2f')} × s0 "
                f"(s0 = {S0_MPS:g} m/s, any leg); outside the layer on {fmt_pct(s.get('frac_outside_boundary'), 2)} "
                "of ticks")
    if name == "smaller_rms_xy":
        rms = s.get("rms_error") if isinstance(s.get("rms_error"), dict) else {}
        return (f"RMS x {fmt(rms.get('x_mm'), '.3f', 'mm')}, y {fmt(rms.get('y_mm'), '.3f', 'mm')}: the claim compares "
                "them with the conventional SMC's under the same conditions, which a single run does not have (run "
                "spm simulate --controller conventional with the same options, or spm study)")
    if name == "estimate_tracks_disturbance":
        de = s.get("disturbance_estimate") if isinstance(s.get("disturbance_estimate"), dict) else {}
        if _num(de.get("x_corr")) is None or _num(de.get("y_corr")) is None:
            return (f"no estimate to judge over t ≥ {metrics.ESTIMATE_FROM_S:g} s (the run ends by then, or its "
                    "disturbance is none or constant)")
        return (f"correlation with the applied force over t ≥ {metrics.ESTIMATE_FROM_S:g} s: x "
                f"{fmt(de.get('x_corr'), '.3f')}, y {fmt(de.get('y_corr'), '.3f')} (≥ {CORR_MIN:g} needed in each)")
    if name == "no_saturation_after_start":
        stop = _num(s.get("supervisor_stop_s"))
        return (f"force-limited on {fmt_pct(s.get('saturated_frac_steady'), 3)} of the ticks at t ≥ "
                f"{metrics.STEADY_FROM_S:g} s; "
                + (f"the supervisor stopped the platform at t = {stop:.3f} s" if stop is not None
                   else "no supervisor stop"))
    return ""


def run_verdict(summary: dict) -> dict:
    """The paper's claims for this run's controller, each met or not, with this run's figures.

    The claims, their definitions and their judgement are ``experiments.study``'s (``CLAIMS``,
    ``CLAIMS_OF``, ``draw_claims``), the ones ``spm study`` counts over many draws.
    ``smaller_rms_xy`` compares the enhanced SMC with the conventional SMC under the same
    conditions; a single run has no such pair, so it is ``"not judged in a single run"``.

    Parameters
    ----------
    summary : dict
        A run's ``summary.json``.

    Returns
    -------
    dict
        ``controller``; ``claims``: a list of ``{"claim", "definition", "status", "this_run"}``,
        ``status`` one of ``"met"``, ``"NOT MET"``, ``"not applicable"`` (the claim's figure does
        not exist in this run), ``"not judged in a single run"``; ``met`` and ``not_met``: counts;
        ``judged``: False when the run has no controlled tick (nothing to judge).
    """
    from .study import CLAIMS, CLAIMS_OF, draw_claims

    ctl = str(summary.get("controller"))
    names = CLAIMS_OF.get(ctl, ())
    row = claims_row(summary)
    judged = draw_claims(row, ctl, None) if row is not None and names else {}
    out = []
    for n in names:
        if n == "smaller_rms_xy":
            status = SINGLE_RUN
        elif judged.get(n) is None:
            status = NOT_APPLICABLE
        else:
            status = MET if judged[n] else NOT_MET
        out.append({"claim": n, "definition": CLAIMS[n], "status": status, "this_run": _claim_figures(n, summary)})
    return {"controller": ctl, "claims": out, "judged": row is not None,
            "met": sum(c["status"] == MET for c in out), "not_met": sum(c["status"] == NOT_MET for c in out)}


def _verdict_blocks(summary: dict, kind: str, stopped_cut: str | None) -> list:
    v = run_verdict(summary)
    ctl = v["controller"]
    name = _CONTROLLER_NAMES.get(ctl, ctl)
    blocks: list = [("h", 2, "Verdict: the paper's claims on this run")]
    if not v["claims"]:
        blocks.append(("p", f"The paper makes no claim about a controller named {ctl!r}."))
        return blocks
    if not v["judged"]:
        blocks.append(("p", f"Nothing to judge: the run has no controlled tick ({summary.get('error', 'no max |s|')})."))
        return blocks
    n_judged = v["met"] + v["not_met"]
    other = [c for c in v["claims"] if c["status"] not in (MET, NOT_MET)]
    text = (f"{name}: {v['met']} of {n_judged} claim{'s' if n_judged != 1 else ''} met"
            + (f" (not met: {', '.join(c['claim'] for c in v['claims'] if c['status'] == NOT_MET)})"
               if v["not_met"] else "")
            + "".join(f"; {c['claim']}: {c['status']}" for c in other) + ".")
    if ctl == "pid":
        text += (" The paper's controllers are the two sliding mode controllers; of its claims only the one made of "
                 "every controller applies to PID.")
    k = _num(summary.get("ticks"))
    if stopped_cut and k is not None:
        text += f" Judged on the {int(k)} ticks until the supervisor's stop."
    if kind == "launch":
        st = summary.get("stalls") if isinstance(summary.get("stalls"), dict) else {}
        if _num(st.get("count")):
            text += (f" On two processes the figures include what this machine's {fmt(st.get('count'), '.0f')} "
                     f"stalls over 5 ms did (longest {fmt(st.get('longest_ms'), '.1f', 'ms')}): a stall holds the "
                     "last force.")
    blocks.append(("p", text))
    blocks.append(_table(["claim", "the paper's claim, as judged here (experiments/study.py)", "this run", "verdict"],
                         [[c["claim"], c["definition"], c["this_run"], c["status"]] for c in v["claims"]]))
    return blocks


# ---------------------------------------------------------------------------------------------
# How the run ended, first


def _end_statements(summary: dict, kind: str, n_ticks: int | None, t_end: float | None) -> tuple[list, str | None]:
    """``([("alert", heading, text), ...], cut)``: STOPPED / ENDED EARLY / INTERRUPTED / FAILED statements.

    ``cut`` is the sentence saying which ticks the numbers cover when a stop cut them short.
    """
    from .exit_codes import EXIT_FAILED, EXIT_INTERRUPTED
    from .run_text import breach_text, snap_text, stall_detail

    s = summary
    out = []
    cut = None
    code = s.get("exit_code")
    code_text = f" Exit code {code}." if code is not None else ""
    if s.get("error") and _num(s.get("max_abs_s")) is None:
        out.append(("alert", "NO RESULT", f"{s['error']}.{code_text}"))
    stop = _num(s.get("supervisor_stop_s"))
    if stop is not None:
        sup = s.get("supervisor") if isinstance(s.get("supervisor"), dict) else {}
        text = f"at t = {stop:.3f} s: {breach_text(sup) if sup else s.get('stopped_reason', NA)}."
        snap = sup.get("snapshot")
        if isinstance(snap, dict) and snap:
            text += f" Dynamics in use: {snap_text(snap)}."
        st = s.get("supervisor_stop_after_stall")
        if isinstance(st, dict) and st:
            text += f" It came {stall_detail(st)}."
        k = _num(s.get("ticks"))
        if k is not None:
            k = int(k)
            if n_ticks is not None and n_ticks > k:
                cut = (f"The numbers of this report (the verdict and the tables) cover the first {k} of the {n_ticks} "
                       f"ticks, until the stop; the plots show all {n_ticks}, the last {n_ticks - k} after it, as "
                       "the drive stopped the platform.")
            else:
                cut = f"The numbers of this report cover the {k} ticks until the stop."
            text += " " + cut
        out.append(("alert", "STOPPED by the supervisor", text + (code_text if kind == "launch" else
                                                                  " spm simulate exits with code 3 for it.")))
    early = s.get("ended_early")
    if isinstance(early, dict) and early:
        procs = early.get("processes") if isinstance(early.get("processes"), dict) else {
            early.get("process"): early.get("why")}
        when = f" at t = {t_end:.3f} s" if t_end is not None else ""
        out.append(("alert", "ENDED EARLY", f"the run ended{when}, before its end: "
                    + "; ".join(f"the {p} ended it: {why}" for p, why in procs.items()) + "." + code_text))
    sig = s.get("interrupted_by")
    if sig:
        when = f" at t = {t_end:.3f} s" if t_end is not None else ""
        out.append(("alert", "INTERRUPTED", f"by {sig} to the launcher (the user's stop){when}"
                    + ("; every process stopped cleanly." if code == EXIT_INTERRUPTED else ".") + code_text))
    if code == EXIT_FAILED and not sig:
        codes = s.get("exit_codes") if isinstance(s.get("exit_codes"), dict) else {}
        left = s.get("left_running") or []
        out.append(("alert", "A PROCESS FAILED", "exit codes " + ", ".join(f"{p} {c}" for p, c in codes.items())
                    + (f"; left running: {', '.join(map(str, left))}" if left else "") + "." + code_text))
    return out, cut


# ---------------------------------------------------------------------------------------------
# The tables


def _error_table(summary: dict) -> tuple:
    headers = ["error", "x (mm)", "y (mm)", "z (mm)", "α (deg)", "β (deg)", "γ (deg)"]
    rows = []
    for key, label in (("rms_error", "RMS"), ("max_error", "max |e|"),
                       ("max_error_steady", "max |e| after the first 0.1 s"),
                       ("start_error", "at t = 0 (the command's start offset)")):
        e = summary.get(key) if isinstance(summary.get(key), dict) else {}
        if all(_num(e.get(a)) is None for a, *_ in _AXES):
            continue  # no row of nulls: an older summary without the key
        rows.append([label] + [fmt(e.get(a), spec) for a, _, _, spec in _AXES])
    return _table(headers, rows, numeric=range(1, 7))


def start_offset_text(summary: dict) -> str | None:
    """Why the max error of an axis is large when the command starts away from where the platform stands.

    Trajectory (21) starts 2.61 mm above home (``z(0) = 0.02 sin(pi/24)`` m) while the platform
    stands at home, so the whole run's max z error is that offset at t = 0; ``max_error_steady``
    (t >= 0.1 s) is given beside it.

    Parameters
    ----------
    summary : dict
        A run's summary with ``start_error``, ``max_error`` and ``max_error_steady`` (mm, deg).

    Returns
    -------
    str or None
        One paragraph, or None when every start offset is below 0.5 mm and 0.05 deg (or the keys are missing).
    """
    start = summary.get("start_error") if isinstance(summary.get("start_error"), dict) else {}
    mx = summary.get("max_error") if isinstance(summary.get("max_error"), dict) else {}
    steady = summary.get("max_error_steady") if isinstance(summary.get("max_error_steady"), dict) else {}
    parts = []
    for key, label, unit, spec in _AXES:
        e0 = _num(start.get(key))
        if e0 is None or abs(e0) < (START_OFFSET_MM if unit == "mm" else START_OFFSET_DEG):
            continue
        m = _num(mx.get(key))
        is_max = m is not None and abs(abs(e0) - m) <= 1e-9 * max(1.0, m)
        later = _num(steady.get(key))
        after = f"; after the first 0.1 s the max {label} error is {format(later, spec)} {unit}" if later is not None \
            else ""
        if summary.get("trajectory") == "paper" and key == "z_mm":
            parts.append(f"The max z error{'' if m is None else f', {m:.3f} mm,'} "
                         f"{'is' if is_max else 'includes'} the command's start: trajectory (21) starts "
                         f"{-e0:.2f} mm above home (z(0) = 0.02·sin(π/24) m) while the platform stands at home, so "
                         f"the z error is {e0:.3f} mm at t = 0{after}.")
        else:
            parts.append(f"The command starts {format(-e0, '+' + spec)} {unit} in {label} away from where the "
                         f"platform stands (the error is {format(e0, spec)} {unit} at t = 0): the max {label} error "
                         f"{'is that offset' if is_max else 'includes it'}{after}.")
    return " ".join(parts) or None


def _rows(pairs) -> list[list[str]]:
    """``[label, text]`` rows, leaving out those whose text is None (no rows of nulls)."""
    return [[label, text] for label, text in pairs if text is not None]


def _opt_triplet(d, spec: str, unit: str) -> str | None:
    """``p50 / p99 / max`` of a percentile dict; None if it is missing or holds none of them."""
    if not isinstance(d, dict) or all(_num(d.get(k)) is None for k in ("p50", "p99", "max")):
        return None
    return _triplet(d, spec, unit)


def _opt(v, spec: str = ".3f", unit: str = "") -> str | None:
    return None if _num(v) is None else fmt(v, spec, unit)


def _headline_rows(summary: dict, s0: float, kind: str, options: dict, n_ticks: int | None) -> list[list[str]]:
    from . import metrics

    s = summary
    stop = _num(s.get("supervisor_stop_s"))
    asked = _num(options.get("duration_s"))
    dur = _num(s.get("duration_s"))
    dur_text = None if dur is None else (
        fmt(dur, ".3f", "s") + (f" (until the stop; {asked:g} s asked)" if stop is not None and asked is not None
                                else " (until the stop)" if stop is not None else ""))
    k = _num(s.get("ticks"))
    n = n_ticks if n_ticks is not None else (None if k is None else int(k))
    tick_text = None if n is None else (
        f"{n}" + (f" (the numbers cover the first {int(k)}, until the stop)" if stop is not None and k is not None
                  and int(k) < n else ""))
    mas = _num(s.get("max_abs_s"))
    peak = _num(s.get("drive_peak_force_n")) or PEAK_FORCE_N
    rows = _rows([
        ("controller", _value_text(s["controller"]) if s.get("controller") is not None else None),
        ("trajectory", _value_text(s["trajectory"]) if s.get("trajectory") is not None else None),
        ("disturbance", _value_text(s["disturbance"]) if s.get("disturbance") is not None else None),
        ("staleness model", _value_text(s["staleness_model"]) if s.get("staleness_model") is not None else None),
        ("duration", dur_text),
        ("ticks", tick_text),
        ("max |s| (any leg)", None if mas is None else f"{mas:.4f} m/s ({mas / s0:.2f} × s0, s0 = {s0:g} m/s)"),
        ("ticks outside the boundary layer ±s0 (any leg)", None if _num(s.get("frac_outside_boundary")) is None
         else fmt_pct(s.get("frac_outside_boundary"), 2)),
        ("peak force commanded (any leg)", _opt(s.get("peak_force_n"), ".1f", "N")),
        (f"peak force applied (each command limited to the drive's {peak:g} N peak)",
         _opt(s.get("peak_force_applied_n"), ".1f", "N")),
        ("ticks force-limited: whole run / after the first 0.1 s", None if _num(s.get("saturated_frac")) is None
         else f"{fmt_pct(s.get('saturated_frac'), 3)} / {fmt_pct(s.get('saturated_frac_steady'), 3)}"),
        (f"chattering index (RMS above {metrics.CHATTER_CUTOFF_HZ:g} Hz, worst leg)",
         None if _num(s.get("chattering_index_n")) is None else fmt(s.get("chattering_index_n"), ".2f", "N")
         + (f"; after {metrics.STEADY_FROM_S:g} s: {fmt(s.get('chattering_index_steady_n'), '.2f', 'N')}"
            if _num(s.get("chattering_index_steady_n")) is not None else "")),
    ])
    de = s.get("disturbance_estimate")
    if isinstance(de, dict) and all(_num(v) is None for v in de.values()):
        rows.append(["disturbance estimate vs applied", f"{NA} (not computed: the window from "
                     f"t = {metrics.ESTIMATE_FROM_S:g} s is empty, or the applied force or the estimate is constant)"])
    elif isinstance(de, dict):
        rows.append([f"disturbance estimate vs applied (t ≥ {metrics.ESTIMATE_FROM_S:g} s): correlation x / y",
                     f"{fmt(de.get('x_corr'), '.3f')} / {fmt(de.get('y_corr'), '.3f')}"])
        rows.append(["disturbance estimate: relative RMS error x / y",
                     f"{fmt(de.get('x_rel_rms'), '.3f')} / {fmt(de.get('y_rel_rms'), '.3f')}"])
    elif s.get("controller") is not None:
        rows.append(["disturbance estimate", f"{NA} (only the enhanced SMC estimates it)"])
    rows += _rows([("staleness of the dynamics snapshot p50 / p99 / max",
                    _opt_triplet(s.get("staleness_ms"), ".2f", "ms"))])
    if kind == "simulate":
        rows += _rows([(label, _opt(s.get(key), spec, unit)) for key, label, spec, unit in (
            ("deadline_misses", "deadline misses", ".0f", ""), ("snapshots_used", "snapshots used", ".0f", ""),
            ("over_travel_events", "over-travel events", ".0f", ""), ("wall_s", "wall time", ".2f", "s"),
            ("realtime_factor", "faster than real time", ".1f", "×"))])
        if isinstance(s.get("link"), dict):
            rows.append(["simulated link", ", ".join(f"{k} {_value_text(v)}" for k, v in s["link"].items()
                                                     if v is not None)])
    return rows


def _launch_rows(summary: dict) -> list[list[str]]:
    s = summary
    loop = s.get("loop") if isinstance(s.get("loop"), dict) else {}
    ph = s.get("phases_s") if isinstance(s.get("phases_s"), dict) else {}
    misses = loop.get("deadline_misses", s.get("deadline_misses"))
    st = s.get("stalls") if isinstance(s.get("stalls"), dict) else None
    be = s.get("boundary_exits") if isinstance(s.get("boundary_exits"), dict) else None
    rows = _rows([
        ("start-up: launch to both processes ready", _opt(ph.get("startup"), ".1f", "s")),
        ("run: start command to the servo's last tick", _opt(ph.get("run"), ".2f", "s")),
        ("summary: last tick to the summary written", _opt(ph.get("summary"), ".2f", "s")),
        ("figures drawn in", _opt(ph.get("figures"), ".1f", "s")),
        ("tick period p50 / p99 / max", _opt_triplet(loop.get("period_us"), ".1f", "µs")),
        ("wake-up latency p50 / p99 / max", _opt_triplet(loop.get("wake_latency_us"), ".1f", "µs")),
        ("deadline misses", None if _num(misses) is None else fmt(misses, ".0f")
         + (f" of {fmt(loop.get('ticks'), '.0f')} ticks" if _num(loop.get("ticks")) is not None else "")),
        ("overruns", _opt(loop.get("overruns"), ".0f")),
        ("tick compute p50 / p99 / max", _opt_triplet(loop.get("tick_compute_us"), ".1f", "µs")),
        ("drive prepare (plant, in the wait) p50 / p99 / max", _opt_triplet(loop.get("drive_prepare_us"), ".1f", "µs")),
        ("snapshot transport p50 / p99 / max", _opt_triplet(s.get("transport_us"), ".1f", "µs")),
        ("dynamics compute p50 / p99 / max", _opt_triplet(s.get("dynamics_compute_us"), ".1f", "µs")),
        ("dynamics server cycle p50 / p99 / max", _opt_triplet(s.get("dynamics_cycle_us"), ".1f", "µs")),
        ("stalls over 5 ms (count, longest)", None if st is None else
         f"{fmt(st.get('count'), '.0f')}, {fmt(st.get('longest_ms'), '.2f', 'ms')}"),
        ("boundary-layer exits: ticks outside / not near a stall", None if be is None else
         f"{fmt(be.get('ticks_outside'), '.0f')} / {fmt(be.get('not_near_stall'), '.0f')}"
         + (f" (window {fmt(be.get('window_ms'), 'g')} ms after a stall)" if "window_ms" in be else "")),
    ])
    sn = s.get("snapshots")
    if isinstance(sn, dict):
        rej = sn.get("rejected")
        rej_txt = (", ".join(f"{k} {_value_text(v)}" for k, v in rej.items()) or "none") if isinstance(rej, dict) \
            else _value_text(rej)
        rows.append(["snapshots published / used; rejected",
                     f"{fmt(sn.get('published'), '.0f')} / {fmt(sn.get('used'), '.0f')}; {rej_txt}"])
    rt = s.get("rt")
    rt_on = rt.get("enabled") if isinstance(rt, dict) else rt
    ec = s.get("exit_codes")
    rows += _rows([
        ("real-time scheduling", None if rt_on is None else _value_text(rt_on)),
        ("exit codes", ", ".join(f"{k} {_value_text(v)}" for k, v in ec.items()) if isinstance(ec, dict) else None),
        ("spm launch exit code", None if s.get("exit_code") is None else _value_text(s.get("exit_code"))),
        ("servo exit reason", None if s.get("servo_exit_reason") is None else _value_text(s["servo_exit_reason"])),
        ("interrupted by", None if not s.get("interrupted_by") else _value_text(s["interrupted_by"])),
        ("processes left running", None if "left_running" not in s else (
            ", ".join(map(str, s["left_running"])) if s["left_running"] else "none")),
    ])
    return rows


def _captions(summary: dict, s0: float, kind: str, cut: str | None) -> dict:
    from . import metrics

    s = summary
    ctl = str(s.get("controller", "?"))
    mas = _num(s.get("max_abs_s"))
    frac = _num(s.get("frac_outside_boundary"))
    inside = "" if mas is None else (
        f" This run ({ctl}): max |s| over all legs {mas:.4f} m/s = {mas / s0:.2f} × s0, outside the layer on "
        f"{fmt_pct(frac, 2)} of ticks: {'inside ±s0 throughout' if frac == 0 else 'it leaves the layer'}.")
    rms = s.get("rms_error") if isinstance(s.get("rms_error"), dict) else {}
    de = s.get("disturbance_estimate") if isinstance(s.get("disturbance_estimate"), dict) else None
    est = (f" This run: from t = {metrics.ESTIMATE_FROM_S:g} s, correlation x {fmt(de.get('x_corr'), '.3f')}, "
           f"y {fmt(de.get('y_corr'), '.3f')}; relative RMS error x {fmt(de.get('x_rel_rms'), '.3f')}, "
           f"y {fmt(de.get('y_rel_rms'), '.3f')}.") if de and any(_num(v) is not None for v in de.values()) else ""
    virtual = (" In spm simulate the clock is virtual: the period is exactly 1 ms and the wake-up latency zero "
               "by construction; only the stage times are measured.") if kind == "simulate" else ""
    start = start_offset_text(s)
    peak = _num(s.get("drive_peak_force_n")) or PEAK_FORCE_N
    applied = _num(s.get("peak_force_applied_n"))
    after_stop = (" The numbers in these captions end at the supervisor's stop; the plots run past it (see STOPPED "
                  "above).") if cut else ""
    return {
        "fig4_tracking_errors.png":
            "Fig. 4 of the paper: tracking errors (true pose − command) in the six operating coordinates x, y, z "
            "(mm) and α, β, γ (deg), with the command in grey on the right-hand scale. The paper claims the "
            "enhanced SMC's errors are clearly smaller than the conventional SMC's."
            + (f" This run ({ctl}): RMS x {fmt(rms.get('x_mm'), '.3f')} mm, y {fmt(rms.get('y_mm'), '.3f')} mm, "
               f"z {fmt(rms.get('z_mm'), '.3f')} mm." if rms else "") + (f" {start}" if start else "") + after_stop,
        "fig5_sliding_functions.png":
            f"Fig. 5: the sliding function s of leg 1 against the boundary layer ±s0 (s0 = {s0:g} m/s, grey band). "
            "The paper claims the enhanced SMC's s stays inside ±s0 for the whole run, while the conventional "
            "SMC's often leaves it." + inside,
        "fig6_control_forces.png":
            f"Fig. 6: the commanded force u of leg 1, with the drive's {peak:g} N peak drawn when the force "
            "comes near it; crosses mark force-limited ticks. The paper claims no chattering for either "
            f"controller. This run: peak commanded force {fmt(s.get('peak_force_n'), '.1f', 'N')} (any leg)"
            + (f", applied at most {applied:.1f} N (the drive limits each command to its {peak:g} N peak)"
               if applied is not None else "")
            + f"; chattering index {fmt(s.get('chattering_index_n'), '.2f', 'N')} RMS above "
            f"{metrics.CHATTER_CUTOFF_HZ:g} Hz; force-limited on {fmt_pct(s.get('saturated_frac'), 3)} of ticks.",
        "fig7_disturbance.png":
            "Fig. 7: the horizontal force the disturbance applies at the centroid (eq. 22; solid black) and the "
            "enhanced SMC's estimate ŵ (dashed). The paper claims the estimate tracks the applied d_x, d_y: "
            "exponentially at the start (time-varying sliding surface) and closely in steady state." + est,
        "loop_timing.png":
            "Servo loop timing: histograms (log counts) of the wake-up latency and of the measured period of the "
            "1 ms tick, with p50, p99 and max marked. The paper's DSP runs the servo every 1 ms." + virtual,
        "staleness.png":
            "Age of the dynamics snapshot (forward kinematics, m_jk, V_j, G_j) the servo uses at each tick: "
            "histogram, over the run, and the first 100 ms with new snapshots marked. The paper's PC delivers "
            "them asynchronously every 2–3 ms and the servo never waits for it. This run: p50 / p99 / max "
            f"{_triplet(s.get('staleness_ms'), '.2f', 'ms')}.",
        "stage_times.png":
            "Time spent in each stage of a servo tick (read the drive, poll for a snapshot, controller update, "
            "write the forces, publish the state; and the whole tick), on a log axis against the 1 ms period. "
            "Box p25–p75, whiskers p1–p99.",
    }


def _run_report(d: Path, kind: str, replot: bool):
    summary = _read_json(d / "summary.json", d)
    if not isinstance(summary, dict):
        raise _bad_dir(d, "summary.json must hold a JSON object")
    if kind == "launch":
        launch = _read_json_opt(d / "launch.json")
        launch = launch if isinstance(launch, dict) else {}
        options = launch.get("options") if isinstance(launch.get("options"), dict) else {}
    else:
        launch = {}
        options = _read_json_opt(d / "options.json")
        options = options if isinstance(options, dict) else {}
    s0 = s0_from_options(options)
    cols, rec_note = _load_cols(d)
    figures, fig_notes = run_figures(d, kind, summary, options, cols, replot)

    # one tick count: the loop's (the per-tick record's rows; the launch summary's loop.ticks)
    loop = summary.get("loop") if isinstance(summary.get("loop"), dict) else {}
    n_ticks = None
    t_end = None
    if cols is not None and cols.get("t_s") is not None and len(cols["t_s"]) > 0:
        n_ticks = int(len(cols["t_s"]))
        t_end = float(cols["t_s"][-1])
    elif _num(loop.get("ticks")) is not None:
        n_ticks = int(loop["ticks"])

    title = f"{_RUN_KINDS[kind]}: {d.resolve()}"
    blocks: list = []
    ends, cut = _end_statements(summary, kind, n_ticks, t_end)
    blocks.extend(ends)
    blocks.extend(_verdict_blocks(summary, kind, cut))

    blocks.append(("h", 2, "Figures"))
    for n in ([rec_note] if rec_note else []) + fig_notes:
        blocks.append(("note", n))
    caps = _captions(summary, s0, kind, cut)
    if not figures:
        blocks.append(("note", "no figures"))
    for p in figures:
        blocks.append(_figure_block(p, caps.get(p.name, "a figure found in plots/.")))

    blocks.append(("h", 2, "Headline numbers"))
    blocks.append(("p", f"From {d.resolve()}/summary.json ({_RUN_KINDS[kind]}); the plots above are from plots/, "
                        "drawn from the per-tick record when missing."))
    blocks.append(("h", 3, "Tracking errors (true pose − command)"))
    blocks.append(_error_table(summary))
    start = start_offset_text(summary)
    if start:
        blocks.append(("p", start))
    blocks.append(("h", 3, "Sliding function, forces, disturbance estimate, staleness"))
    blocks.append(_table(["quantity", "value"], _headline_rows(summary, s0, kind, options, n_ticks)))
    if kind == "launch":
        blocks.append(("h", 3, "Launch timing and the two processes"))
        blocks.append(_table(["quantity", "value"], _launch_rows(summary)))

    blocks.append(("h", 2, "Settings"))
    blocks.append(("p", f"The options that produced this run ({'launch.json' if kind == 'launch' else 'options.json'})"
                        f"; boundary layer s0 = {s0:g} m/s for the figures."))
    blocks.extend(_kv_blocks(options, ("option", "value")))
    if kind == "launch":
        proc = {k: v for k, v in launch.items() if k != "options"}
        if proc:
            blocks.append(("h", 3, "Processes (launch.json)"))
            blocks.extend(_kv_blocks(proc))
        for name in ("servo_config.json", "servo.json", "dynamics_server.json"):
            extra = _read_json_opt(d / name)
            if extra is not None:
                blocks.append(("details", f"{name}", _kv_blocks(extra, empty="(empty)")))

    blocks.append(("h", 2, "All values"))
    blocks.append(("details", "summary.json, flattened", _kv_blocks(summary)))
    return title, blocks, figures


# ---------------------------------------------------------------------------------------------
# Sweeps

_ROW_ORDER = ("controller", "trajectory", "staleness_ms", "period_ms", "rms_x_mm", "rms_y_mm", "rms_z_mm",
              "rms_alpha_deg", "rms_beta_deg", "rms_gamma_deg", "max_abs_s", "frac_outside_boundary",
              "peak_force_n", "saturated_frac", "chattering_index_n")


_ROW_HIDDEN = ("key",)  # spm sweep's resume key: the point's settings again, as one JSON string


def _sweep_columns(rows: list[dict]) -> list[str]:
    seen = [k for k in dict.fromkeys(k for r in rows for k in r) if k not in _ROW_HIDDEN]
    return [k for k in _ROW_ORDER if k in seen] + [k for k in seen if k not in _ROW_ORDER]


def _sweep_caption(name: str) -> str:
    against = ("RMS x, y, z tracking errors (mm) and max |s| (m/s) of each run against the {x} (log axis; zero at "
               "the left edge), one line per {g}")
    paper = " The paper's PC delivers a new dynamics snapshot every 2–3 ms; how far beyond that does tracking hold?"
    if name == "sweep.png":
        return against.format(x="snapshot staleness", g="controller (line style per trajectory)") + "." + paper
    if name.startswith("staleness_const_"):
        dist = name.removeprefix("staleness_const_").removesuffix(".png")
        return (against.format(x="constant snapshot age", g="controller (line style per trajectory)")
                + f"; disturbance {dist}, nominal payload, no compensation." + paper)
    if name == "compensation.png":
        return (against.format(x="constant snapshot age", g="controller and staleness compensation")
                + ": what the servo's compensation of a stale snapshot buys.")
    if name == "update_period.png":
        return (against.format(x="snapshot update period", g="controller; D=0: delivered at once, D=P: a period "
                                                             "late") + ".")
    if name == "real_vs_simulated.png":
        return (against.format(x="staleness", g="controller") + ": the real two-process system (injected delay) "
                "against the simulation at the same age.")
    return "a figure of the sweep (from plots/)."


def _sweep_report(d: Path, replot: bool):
    res = _read_json(d / "results.json", d)
    if not isinstance(res, dict):
        raise _bad_dir(d, "results.json must hold a JSON object")
    rows = res.get("rows")
    if rows is None:
        rows = []
    if not isinstance(rows, list):
        raise _bad_dir(d, "results.json 'rows' must be a list of objects")
    rows = [r for r in rows if isinstance(r, dict)]
    config = res.get("config")
    if not isinstance(config, dict):
        config = _read_json_opt(d / "config.json")
        config = config if isinstance(config, dict) else {}
    tol = res.get("tolerance_ms")

    notes = []
    plot_dir = d / "plots"
    pngs = sorted(plot_dir.glob("*.png")) if plot_dir.is_dir() else []
    not_drawn = res.get("figures_not_drawn") if isinstance(res.get("figures_not_drawn"), dict) else {}
    if (not pngs or replot) and rows:
        xs = {_num(r.get("staleness_ms")) for r in rows} - {None}
        if len(xs) < 2:  # a column of points: nothing to read across
            not_drawn = {**not_drawn, "sweep.png": "not drawn: every run has the same snapshot staleness"
                         + (f" ({next(iter(xs)):g} ms)" if xs else "") + ", so there is no curve to draw"}
        else:
            try:
                from .plots import sweep_figure

                sweep_figure(rows, plot_dir / "sweep.png")
            except Exception as e:  # noqa: BLE001
                notes.append(f"could not draw the sweep figure from the rows: {type(e).__name__}: {e}")
        pngs = sorted(plot_dir.glob("*.png")) if plot_dir.is_dir() else []

    title = f"spm sweep: {d.resolve()}"
    blocks: list = []
    controllers = list(dict.fromkeys(str(r.get("controller")) for r in rows if "controller" in r))
    stal = sorted({_num(r.get("staleness_ms")) for r in rows if _num(r.get("staleness_ms")) is not None})
    blocks.append(("p", f"Report of the sweep directory {d.resolve()}: {len(rows)} runs"
                        + (f", controllers {', '.join(controllers)}" if controllers else "")
                        + (f", staleness {', '.join(format(v, 'g') for v in stal)} ms" if stal else "")
                        + ". Rows from results.json (also in results.csv; the resume key column is left out "
                          "here); figures from plots/."))
    err = d / "plots_error.txt"
    if err.is_file():
        notes.append("spm sweep could not draw all its figures: " + err.read_text(errors="replace").strip())
    for n in notes:
        blocks.append(("note", n))

    blocks.append(("h", 2, "Staleness tolerance"))
    if isinstance(tol, dict) and tol:
        from .sweep import TOLERANCE_DEFINITION, grid_text, tolerance_text

        dbl = res.get("doubled_at_ms") if isinstance(res.get("doubled_at_ms"), dict) else None
        grids = _tolerance_grids(res, rows, config, list(tol))
        nxt = res.get("tolerance_next_ms") if isinstance(res.get("tolerance_next_ms"), dict) else {}
        head = res.get("headline_case") if isinstance(res.get("headline_case"), dict) else {}
        definition = res.get("tolerance_definition") or TOLERANCE_DEFINITION
        blocks.append(("p", definition[0].upper() + definition[1:] + ". It is resolved on the grid of ages the sweep "
                       "ran, no finer: a tolerance of 50 ms on the grid 0, 5, 50, 500 ms says the error was within "
                       "10% at 50 ms and not at 500 ms, so the limit lies in [50, 500) ms."
                       + (" The case: " + ", ".join(f"{k} {v}" for k, v in head.items()) + "." if head else "")
                       + (" Error doubled at: the first grid age at which the RMS position error was at least twice "
                          "the zero-age run's." if dbl else "") + " n/a: null in results.json (no zero-age run)."))
        headers = ["controller", "tolerated staleness (ms)", "grid it was resolved on", "what the grid says"] \
            + (["error doubled at (ms)"] if dbl else [])
        trows = []
        for k, v in tol.items():
            g = grids.get(k)
            nx = nxt.get(k) if k in nxt else _next_on(g, _num(v))
            trows.append([str(k), fmt(v, "g"), grid_text(g) if g else NA,
                          tolerance_text(_num(v), _num(nx)) if _num(v) is not None else NA]
                         + ([(fmt(dbl.get(k), "g") if _num(dbl.get(k)) is not None else
                              "never within the grid" if g and _num(v) is not None else NA)] if dbl else []))
        blocks.append(_table(headers, trows, numeric=[1]))
    else:
        blocks.append(("p", "results.json holds no tolerance_ms table."))

    blocks.append(("h", 2, "Results"))
    if rows:
        cols = _sweep_columns(rows)
        numeric = [i for i, k in enumerate(cols) if any(_num(r.get(k)) is not None for r in rows)]
        blocks.append(_table(cols, [[_cell(k, r.get(k)) if k in r else "" for k in cols] for r in rows], numeric))
    else:
        blocks.append(("note", "results.json holds no rows"))

    blocks.append(("h", 2, "Settings"))
    blocks.append(_table(["setting", "value"], flatten(config) or [["(none recorded)", ""]]))
    other = {k: v for k, v in res.items() if k not in ("config", "rows", "tolerance_ms", "doubled_at_ms",
                                                        "tolerance_definition", "figures_not_drawn")}
    if other:
        blocks.append(("h", 3, "Other entries of results.json"))
        blocks.append(_table(["key", "value"], flatten(other)))

    blocks.append(("h", 2, "Figures"))
    for name, why in not_drawn.items():
        blocks.append(("note", f"{name} {why}."))
    if not pngs:
        blocks.append(("note", "no figures"))
    for p in pngs:
        blocks.append(_figure_block(p, _sweep_caption(p.name)))
    return title, blocks, pngs


def _next_on(grid, tol):
    """The grid age after ``tol`` (ms), or None (older results.json files have no tolerance_next_ms)."""
    if not grid or tol is None:
        return None
    later = [a for a in grid if a > tol]
    return min(later) if later else None


def _tolerance_grids(res: dict, rows: list[dict], config: dict, controllers: list) -> dict:
    """Each controller's grid of constant ages (ms) its tolerance was resolved on.

    From ``tolerance_grid_ms`` when results.json has it; else from the rows of the headline case
    (constant-age models), else the sweep's ``ages_ms``.
    """
    g = res.get("tolerance_grid_ms")
    if isinstance(g, dict) and g:
        return {k: [a for a in v if _num(a) is not None] for k, v in g.items() if isinstance(v, list)}
    head = res.get("headline_case") if isinstance(res.get("headline_case"), dict) else {}
    out = {}
    for c in controllers:
        ages = sorted({_num(r.get("staleness_ms")) for r in rows if r.get("controller") == c
                       and str(r.get("model", "none")).startswith(("none", "const:"))
                       and all(r.get(k) == v for k, v in head.items() if k in r)} - {None})
        if ages:
            out[c] = ages
    if out:
        return out
    ages = res.get("ages_ms") or config.get("ages_ms")
    if isinstance(ages, list):
        return {c: sorted(a for a in (_num(x) for x in ages) if a is not None) for c in controllers}
    return {}


_STUDY_FIGURES = ("study_figures.png", "study_claims.png", "study_tolerance.png")
_STUDY_CAPTIONS = {
    "study_figures.png": "Each figure's median (line) and 95% interval (band: 2.5-97.5 percentiles of the draws) per "
                         "controller and cell.",
    "study_claims.png": "The probability that each paper claim holds (line) and its 95% Wilson interval (band), per "
                        "controller and cell.",
    "study_tolerance.png": "The staleness tolerance of the draws (the largest constant snapshot age at which the RMS "
                           "position error stays within 10% of age 0): median and 95% interval (band).",
}


def _interval_text(v, spec: str = ".3g") -> str:
    if not isinstance(v, dict) or _num(v.get("median")) is None:
        return NA
    return f"{fmt(v.get('median'), spec)} [{fmt(v.get('lo'), spec)}, {fmt(v.get('hi'), spec)}]"


def _study_report(d: Path, replot: bool):
    res = _read_json(d / "study.json", d)
    if not isinstance(res, dict) or not isinstance(res.get("cells", []), list):
        raise _bad_dir(d, "study.json must hold an object with a list of cells")
    cells = [c for c in res.get("cells", []) if isinstance(c, dict)]
    spec = res.get("study") if isinstance(res.get("study"), dict) else {}
    notes = []
    plot_dir = d / "plots"
    have = [plot_dir / n for n in _STUDY_FIGURES if (plot_dir / n).is_file()]
    if (not have or replot) and cells:
        try:
            from .plots import study_figures

            study_figures(res, plot_dir)
        except Exception as e:  # noqa: BLE001
            notes.append(f"could not draw the study's figures: {type(e).__name__}: {e}")
        have = [plot_dir / n for n in _STUDY_FIGURES if (plot_dir / n).is_file()]
    err = d / "plots_error.txt"
    if err.is_file():
        notes.append("spm study could not draw its figures: " + err.read_text(errors="replace").strip())

    title = f"spm study: {d.resolve()}"
    blocks: list = []
    eng = res.get("engine") if isinstance(res.get("engine"), dict) else {}
    blocks.append(("p", f"Report of the study directory {d.resolve()}: study {spec.get('name', NA)!s}, "
                        f"{len(cells)} controller-and-cell combinations, {fmt(res.get('draws_total'), 'g')} draws, "
                        f"{fmt(res.get('points'), 'g')} simulations"
                        + (" (--quick: a smoke test, not the study's answer)" if spec.get("quick") else "")
                        + f". Engine: {eng.get('kind', NA)}"
                        + (f", {eng.get('workers_lost')} workers lost and the {eng.get('retried_runs')} runs they held "
                           f"run again" if eng.get("workers_lost") else "") + "."))
    for n in notes:
        blocks.append(("note", n))
    fig_def = res.get("figures_defined") if isinstance(res.get("figures_defined"), dict) else {}
    setting_keys = ("trajectory", "payload_error", "disturbance_scale", "timing")

    blocks.append(("h", 2, "Claims"))
    claims_def = res.get("claims_defined") if isinstance(res.get("claims_defined"), dict) else {}
    if claims_def:
        blocks.append(_table(["claim", "definition (per draw)"], [[k, str(v)] for k, v in claims_def.items()]))
    names = list(dict.fromkeys(n for c in cells for n in (c.get("claims") or {})))
    crow = []
    for c in cells:
        det = c.get("claims_detail") or {}
        row = [str(c.get("controller")), *[_value_text(c.get(k)) for k in setting_keys]]
        for n in names:
            p = (c.get("claims") or {}).get(n)
            dd = det.get(n) or {}
            row.append(NA if n not in (c.get("claims") or {}) else
                       f"{fmt(p, '.2f')} ({fmt(dd.get('holds'), 'g')}/{fmt(dd.get('of'), 'g')}; "
                       f"{fmt(dd.get('lo'), '.2f')}-{fmt(dd.get('hi'), '.2f')})")
        crow.append(row)
    blocks.append(("p", "Probability that the claim holds: the fraction of the draws where it applies and holds "
                        "(holds/of), with its 95% Wilson interval. n/a: the claim is not one of this controller's."))
    blocks.append(_table(["controller", *setting_keys, *names], crow))

    blocks.append(("h", 2, "Figures: median [95% interval]"))
    keys = list(fig_def) or list(dict.fromkeys(k for c in cells for k in (c.get("figures") or {})))
    frow = [[str(c.get("controller")), *[_value_text(c.get(k)) for k in setting_keys],
             *[_interval_text((c.get("figures") or {}).get(k)) for k in keys]] for c in cells]
    heads = [f"{k} ({fig_def[k]['unit']})" if isinstance(fig_def.get(k), dict) and fig_def[k].get("unit") else k
             for k in keys]
    blocks.append(_table(["controller", *setting_keys, *heads], frow))

    if any(isinstance(c.get("tolerance_ms"), dict) for c in cells):
        blocks.append(("h", 2, "Staleness tolerance"))
        ages = spec.get("tolerance_ages_ms") if isinstance(spec.get("tolerance_ages_ms"), list) else []
        if ages:
            from .sweep import grid_text

            blocks.append(("p", "Each draw's tolerance: the largest constant snapshot age of the grid "
                                f"{grid_text(ages)} at which the RMS position error stays within 10% of age 0's, at "
                                "every age of the grid up to it; the true limit lies between it and the grid's next "
                                "age (no finer than the grid)."))
        trow = []
        for c in cells:
            t = c.get("tolerance_ms") if isinstance(c.get("tolerance_ms"), dict) else {}
            counts = t.get("counts") if isinstance(t.get("counts"), dict) else {}
            trow.append([str(c.get("controller")), *[_value_text(c.get(k)) for k in setting_keys],
                         _interval_text(t, "g"), ", ".join(f"{a} ms: {n}" for a, n in counts.items())])
        blocks.append(_table(["controller", *setting_keys, "tolerance ms, median [95%]", "draws per tolerance"], trow))

    blocks.append(("h", 2, "Figures"))
    if not have:
        blocks.append(("note", "no figures"))
    for p in have:
        blocks.append(_figure_block(p, _STUDY_CAPTIONS.get(p.name, "a figure of the study")))
    blocks.append(("h", 2, "Settings"))
    blocks.append(_table(["setting", "value"], flatten(spec) or [["(none recorded)", ""]]))
    blocks.append(_table(["engine", "value"], flatten(eng) or [["(none recorded)", ""]]))
    return title, blocks, have


# ---------------------------------------------------------------------------------------------


def write_report(directory, out_html=None, *, replot: bool = False) -> dict:
    """Write the report of a run or sweep directory.

    ``out_html`` defaults to ``DIR/report.html``; the Markdown goes beside it with the
    suffix ``.md``. ``replot`` redraws the figures even if ``plots/`` holds them. Returns
    ``{"html": path, "markdown": path, "kind": "run"|"sweep"|"study", "figures": [png paths]}``.
    Raises OptionError naming ``DIR`` for a directory that is neither kind and naming
    ``--out`` for an output name that does not end in ``.html``.
    """
    d = Path(directory)
    kind = detect_kind(d)
    out_html = Path(out_html) if out_html is not None else d / "report.html"
    if out_html.suffix.lower() not in (".html", ".htm"):
        raise OptionError("--out", str(out_html), "must be a file name ending in .html")
    if out_html.is_dir():
        raise OptionError("--out", str(out_html), "must be a file name, not a directory")
    md = out_html.with_suffix(".md")
    if kind == "sweep":
        title, blocks, figures = _sweep_report(d, replot)
    elif kind == "study":
        title, blocks, figures = _study_report(d, replot)
    else:
        title, blocks, figures = _run_report(d, kind, replot)
    out_html.parent.mkdir(parents=True, exist_ok=True)
    out_html.write_text(render_html(title, blocks), encoding="utf-8")
    md.write_text(render_markdown(title, blocks, md.parent), encoding="utf-8")
    return {"html": str(out_html.resolve()), "markdown": str(md.resolve()),
            "kind": kind if kind in ("sweep", "study") else "run", "figures": [str(Path(p).resolve()) for p in figures]}
