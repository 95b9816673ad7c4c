"""``spm study``: Monte Carlo studies of the paper's claims, each figure a distribution, not a point.

A study is a grid of *cells* (trajectory x payload error x disturbance amplitude scale x timing
model) run for every controller, with N *draws* per cell. Draw ``i`` has the same simulation
seed and the same random draws in every cell and for every controller (common random numbers),
so the controllers are compared pairwise, draw by draw. The seeds come from the study seed by
``numpy.random.SeedSequence(seed, spawn_key=(i, stream))``: stream 0 the simulation's seed,
1 the payload error, 2 the disturbance scale, so adding a cell or a controller changes no other
draw. A payload error or scale is a fixed level (a number) or ``{uniform = [lo, hi]}``, drawn per
draw (the cell is then the distribution).

Each draw is one ``spm simulate`` run with the cell's timing model (the claims run) plus, if the
study names ``tolerance_ages_ms``, one run per constant snapshot age (``none`` for 0,
``const:A``), from which the draw's staleness tolerance follows (``experiments.sweep.tolerance``:
the largest age at which the RMS position error is within 10% of age 0, at every age up to it).
Every run is a sweep point (``experiments.sweep.Point``), so it runs on the same engines, lands in
the same ``points.jsonl`` and resumes the same way.

Per controller and cell the summary gives, of each figure (``FIGURES``), the median and a 95%
interval (the 2.5 and 97.5 percentiles of the draws, linear interpolation; with few draws
this is close to their range), the probability that each paper claim (``CLAIMS``) holds (the
fraction of the draws where it applies and holds, with a 95% Wilson interval), and the
distribution of the tolerance.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from spm_model import OptionError

from .executors import EngineSpec, open_executor
from .sweep import Point, load_points, run_points, tolerance

S0_MPS = 0.06  # the paper's boundary layer (ControllerConfig's s0_mps); the claims of Fig. 5 are about it
# the thresholds tests/test_simulate.py asserts for the paper's run (seed 0)
CLEARLY_SMALLER = 0.2  # "clearly smaller": at most a fifth of the conventional SMC's, in x and in y
CORR_MIN = 0.95  # "tracks the applied force": correlation at least this, in x and in y, over t >= 2 s
CONTROLLERS = ("enhanced", "conventional", "pid")
# (row key, label, unit) of each figure the summary gives a median and 95% interval of
FIGURES = (
    ("rms_x_mm", "RMS x error", "mm"),
    ("rms_y_mm", "RMS y error", "mm"),
    ("rms_z_mm", "RMS z error", "mm"),
    ("max_abs_s", "max |s|", "m/s"),
    ("frac_outside_boundary", "fraction of ticks outside the boundary layer", ""),
    ("peak_force_n", "peak force", "N"),
    ("saturated_frac", "saturated fraction of ticks", ""),
)
CLAIMS = {
    "inside_boundary_layer": (
        f"Fig. 5b (enhanced SMC): max |s| over the run, every leg, stays inside the boundary layer: <= {S0_MPS:g} m/s"),
    "leaves_boundary_layer": (
        f"Fig. 5a (conventional SMC): max |s| over the run leaves the boundary layer: > {S0_MPS:g} m/s"),
    "smaller_rms_xy": (
        f"Fig. 4 (enhanced SMC): RMS x and RMS y errors each at most {CLEARLY_SMALLER:g} x the conventional SMC's "
        f"in the same cell and draw (same seed and drawn values); only in studies with both controllers"),
    "estimate_tracks_disturbance": (
        f"Fig. 7 (enhanced SMC): the disturbance estimate's correlation with the applied horizontal force is >= "
        f"{CORR_MIN:g} in x and in y over t >= 2 s (not applicable without a disturbance or for runs of 2 s or less)"),
    "no_saturation_after_start": (
        "Fig. 6 / section 4 (every controller): no force command limited to the drive's peak after the start "
        "transient (t >= 0.1 s), and no supervisor stop"),
}
CLAIMS_OF = {
    "enhanced": ("inside_boundary_layer", "smaller_rms_xy", "estimate_tracks_disturbance", "no_saturation_after_start"),
    "conventional": ("leaves_boundary_layer", "no_saturation_after_start"),
    "pid": ("no_saturation_after_start",),
}
QUICK_DRAWS = 3
QUICK_DURATION_S = 4.0  # the estimate claim is judged over t >= 2 s: 2 s of it
QUICK_TOLERANCE_AGES_MS = (0, 200)
MAX_DRAWS = 100000
SPEC_KEYS = ("name", "draws", "seed", "controllers", "trajectories", "payload_errors", "disturbance_scales", "timing",
             "disturbance", "duration_s", "tolerance_ages_ms")


# ---------------------------------------------------------------------------------------------
# The study's specification


@dataclass(frozen=True)
class Level:
    """A number of a cell: fixed (``lo == hi``) or drawn per draw uniformly in ``[lo, hi]``."""

    lo: float
    hi: float

    @property
    def fixed(self) -> bool:
        return self.lo == self.hi

    def value(self, u: float) -> float:
        """The draw's value for a uniform variate ``u`` in [0, 1)."""
        return self.lo if self.fixed else self.lo + (self.hi - self.lo) * u

    def to_json(self):
        return self.lo if self.fixed else {"uniform": [self.lo, self.hi]}

    def label(self) -> str:
        return f"{self.lo:g}" if self.fixed else f"U({self.lo:g}, {self.hi:g})"


def parse_level(option: str, v, lo: float, hi: float) -> Level:
    """A number, or ``{uniform = [a, b]}`` (``{"uniform": [a, b]}``), every value in [lo, hi]."""
    allowed = f"must be numbers in [{lo:g}, {hi:g}] or {{uniform = [a, b]}} with {lo:g} <= a <= b <= {hi:g}"
    if isinstance(v, dict):
        if set(v) != {"uniform"}:
            raise OptionError(option, v, allowed)
        ab = v["uniform"]
        if not (isinstance(ab, (list, tuple)) and len(ab) == 2):
            raise OptionError(option, v, allowed)
        a, b = (_finite_number(option, x, allowed, whole=v) for x in ab)
        if not (lo <= a <= b <= hi):
            raise OptionError(option, v, allowed)
        return Level(a, b)
    x = _finite_number(option, v, allowed)
    if not lo <= x <= hi:
        raise OptionError(option, v, allowed)
    return Level(x, x)


def _finite_number(option, v, allowed, whole=None) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise OptionError(option, v if whole is None else whole, allowed)
    return float(v)


def _level_text(option: str, text: str, lo: float, hi: float) -> tuple:
    """A command-line list ``0,0.1,uniform:0:0.2`` of levels; an error shows the item as typed."""
    allowed = f"must be a comma list of numbers in [{lo:g}, {hi:g}] or uniform:A:B ranges ({lo:g} <= A <= B <= {hi:g})"
    out = []
    for item in (x.strip() for x in str(text).split(",")):
        try:
            if item.startswith("uniform:"):
                parts = item.split(":")
                if len(parts) != 3:
                    raise ValueError(item)
                v = {"uniform": [float(parts[1]), float(parts[2])]}
            else:
                v = float(item)
            out.append(parse_level(option, v, lo, hi))
        except (ValueError, OptionError):
            raise OptionError(option, item, allowed) from None
    if not out:
        raise OptionError(option, text, "needs at least one value")
    return tuple(out)


@dataclass(frozen=True)
class StudySpec:
    """What a study runs; validated on construction (the option names are the CLI's)."""

    name: str = "paper-claims"
    draws: int = 200
    seed: int = 0
    controllers: tuple = ("enhanced", "conventional")
    trajectories: tuple = ("paper",)
    payload_errors: tuple = (Level(0.0, 0.0), Level(0.1, 0.1), Level(0.2, 0.2))
    disturbance_scales: tuple = (Level(1.0, 1.0),)
    timing: tuple = ("pc:2:3",)
    disturbance: str = "forces"
    duration_s: float = 10.0
    tolerance_ages_ms: tuple = (0, 50, 200, 500)
    quick: bool = False

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name.strip():
            raise OptionError("name", self.name, "must be a non-empty string")
        if isinstance(self.draws, bool) or not isinstance(self.draws, int) or not 1 <= self.draws <= MAX_DRAWS:
            raise OptionError("--draws", self.draws, f"must be an integer in [1, {MAX_DRAWS}]")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 2 ** 32:
            raise OptionError("--seed", self.seed, "must be an integer in [0, 2^32)")
        if not self.controllers:
            raise OptionError("--controllers", self.controllers, "needs at least one controller")
        for c in self.controllers:
            if c not in CONTROLLERS:
                raise OptionError("--controllers", c, f"must be among {', '.join(CONTROLLERS)}")
        if len(set(self.controllers)) != len(self.controllers):
            raise OptionError("--controllers", ",".join(self.controllers), "names a controller twice")
        for opt, vals in (("--trajectories", self.trajectories), ("--timing", self.timing),
                          ("--payload-errors", self.payload_errors),
                          ("--disturbance-scales", self.disturbance_scales)):
            if not vals:
                raise OptionError(opt, vals, "needs at least one value")
            if len(set(vals)) != len(vals):
                raise OptionError(opt, [v.to_json() if isinstance(v, Level) else v for v in vals],
                                     "names a value twice (each is a cell)")
        for opt, vals in (("--payload-errors", self.payload_errors), ("--disturbance-scales", self.disturbance_scales)):
            for v in vals:
                if not isinstance(v, Level):
                    raise OptionError(opt, v, "must be parsed levels (parse_level)")
        if not (isinstance(self.duration_s, (int, float)) and not isinstance(self.duration_s, bool)
                and math.isfinite(self.duration_s) and 0 < self.duration_s <= 600):
            raise OptionError("--duration", self.duration_s, "must be in (0, 600] s")
        for a in self.tolerance_ages_ms:
            if isinstance(a, bool) or not (isinstance(a, (int, float)) and math.isfinite(a) and a >= 0):
                raise OptionError("--tolerance-ages", a, "ages must be numbers of ms >= 0")
        if self.tolerance_ages_ms and 0 not in self.tolerance_ages_ms:
            raise OptionError("--tolerance-ages", ",".join(f"{a:g}" for a in self.tolerance_ages_ms),
                                 "must include 0 (the reference of the tolerance), or be empty for none")
        from dynamics_server.timing import StalenessModel

        for t in self.timing:
            try:
                StalenessModel.parse(t)
            except OptionError as e:
                raise OptionError("--timing", t, e.allowed) from None

    def to_json(self) -> dict:
        d = {k: getattr(self, k) for k in SPEC_KEYS}
        d["payload_errors"] = [v.to_json() for v in self.payload_errors]
        d["disturbance_scales"] = [v.to_json() for v in self.disturbance_scales]
        for k in ("controllers", "trajectories", "timing", "tolerance_ages_ms"):
            d[k] = list(d[k])
        d["quick"] = self.quick
        return d


PAYLOAD_RANGE = (-0.5, 1.0)  # RunConfig's --payload-error
SCALE_RANGE = (0.0, 10.0)


def spec_from_mapping(m: dict, base_dir: Path | None = None, source: str = "study file") -> dict:
    """The ``StudySpec`` fields a study file's mapping sets (unknown keys are an error naming them)."""
    if not isinstance(m, dict):
        raise OptionError("FILE", source, "must hold a table (mapping) of study settings")
    if "study" in m and isinstance(m["study"], dict) and len(m) == 1:
        m = m["study"]  # a [study] table is allowed
    unknown = sorted(set(m) - set(SPEC_KEYS))
    if unknown:
        raise OptionError("FILE", source, f"unknown keys {unknown}; allowed: {', '.join(SPEC_KEYS)}")
    out: dict = {}
    for k, v in m.items():
        opt = {"draws": "--draws", "seed": "--seed", "duration_s": "--duration"}.get(k, "--" + k.replace("_", "-"))
        if k in ("controllers", "trajectories", "timing", "tolerance_ages_ms", "payload_errors",
                 "disturbance_scales"):
            if not isinstance(v, list):
                raise OptionError(opt, v, f"{k} must be a list in the {source}")
        if k == "payload_errors":
            out[k] = tuple(parse_level(opt, x, *PAYLOAD_RANGE) for x in v)
        elif k == "disturbance_scales":
            out[k] = tuple(parse_level(opt, x, *SCALE_RANGE) for x in v)
        elif k == "trajectories":
            if not all(isinstance(x, str) for x in v):
                raise OptionError(opt, v, "must be a list of trajectory names or CSV paths")
            out[k] = tuple(_resolve_csv(x, base_dir) for x in v)
        elif k in ("controllers", "timing"):
            if not all(isinstance(x, str) for x in v):
                raise OptionError(opt, v, "must be a list of strings")
            out[k] = tuple(v)
        elif k == "tolerance_ages_ms":
            out[k] = tuple(v)
        elif k == "disturbance":
            if not isinstance(v, str):
                raise OptionError("--disturbance", v, "must be forces, base-motion, none or a CSV path")
            out[k] = _resolve_csv(v, base_dir)
        else:
            out[k] = v
    return out


def _resolve_csv(value: str, base_dir: Path | None) -> str:
    """A CSV path of a study file is relative to the file; it is stored absolute (workers need the same path)."""
    if value.lower().endswith(".csv") and base_dir is not None and not Path(value).is_absolute():
        return str((base_dir / value).resolve())
    return value


def load_study_file(path) -> dict:
    """The ``StudySpec`` fields of a TOML (``.toml``) or YAML (``.yaml``/``.yml``) study file."""
    p = Path(path)
    if not p.is_file():
        raise OptionError("FILE", str(path), "must be an existing study file (.toml, or .yaml/.yml)")
    suffix = p.suffix.lower()
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise OptionError("FILE", str(path), f"must be UTF-8 text (byte {e.start}: {e.reason})") from None
    if suffix == ".toml":
        import tomllib

        try:
            m = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise OptionError("FILE", str(path), f"is not valid TOML ({e})") from None
    elif suffix in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError:
            raise OptionError("FILE", str(path), "is YAML, which needs PyYAML (pip install pyyaml, or the "
                                                    "'cluster' extra, which brings it); or write the study as "
                                                    "TOML") from None
        try:
            m = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise OptionError("FILE", str(path), f"is not valid YAML ({' '.join(str(e).split())})") from None
    else:
        raise OptionError("FILE", str(path), "must end in .toml, .yaml or .yml")
    try:
        return spec_from_mapping(m, p.resolve().parent, source=str(path))
    except OptionError as e:
        if e.name == "FILE":
            raise
        raise OptionError(e.name, e.value, f"{e.allowed} (in {path})") from None


def quick_spec(spec: StudySpec) -> StudySpec:
    """``--quick``: at most 3 draws per cell, runs of at most 4 s, tolerance ages (0, 200) ms."""
    return dataclasses.replace(spec, draws=min(spec.draws, QUICK_DRAWS), duration_s=min(spec.duration_s,
                                                                                        QUICK_DURATION_S),
                               tolerance_ages_ms=QUICK_TOLERANCE_AGES_MS if spec.tolerance_ages_ms else (),
                               quick=True)


# ---------------------------------------------------------------------------------------------
# Cells, draws and their points


@dataclass(frozen=True)
class Cell:
    """A cell's settings (without the controller)."""

    trajectory: str
    payload_error: Level
    disturbance_scale: Level
    timing: str

    def to_json(self) -> dict:
        return {"trajectory": self.trajectory, "payload_error": self.payload_error.to_json(),
                "disturbance_scale": self.disturbance_scale.to_json(), "timing": self.timing}

    def label(self) -> str:
        return (f"{self.trajectory}, payload {self.payload_error.label()}, disturbance x"
                f"{self.disturbance_scale.label()}, {self.timing}")


def cells(spec: StudySpec) -> list[Cell]:
    return [Cell(tr, pe, ds, tm) for tr in spec.trajectories for pe in spec.payload_errors
            for ds in spec.disturbance_scales for tm in spec.timing]


def draw_seeds(spec: StudySpec) -> list[dict]:
    """Per draw: the simulation's seed and the uniform variates of the payload error and the scale."""
    out = []
    for i in range(spec.draws):
        seed = int(np.random.SeedSequence(spec.seed, spawn_key=(i, 0)).generate_state(1)[0])
        u_pe = float(np.random.default_rng(np.random.SeedSequence(spec.seed, spawn_key=(i, 1))).random())
        u_ds = float(np.random.default_rng(np.random.SeedSequence(spec.seed, spawn_key=(i, 2))).random())
        out.append({"draw": i, "seed": seed, "u_payload": u_pe, "u_scale": u_ds})
    return out


@dataclass
class Draw:
    """One (controller, cell, draw): its claims run and its tolerance runs."""

    controller: str
    cell: Cell
    draw: int
    seed: int
    payload_error: float
    disturbance_scale: float
    run: Point
    ages: dict = field(default_factory=dict)  # age ms -> Point


def _round(x: float) -> float:
    return float(f"{x:.12g}")  # a drawn value as it is written into the points' keys


def plan(spec: StudySpec) -> tuple[list[Draw], list[Point]]:
    """Every draw of the study and the distinct points they need."""
    seeds = draw_seeds(spec)
    draws, points, seen = [], [], set()

    def add(p: Point) -> Point:
        if p.key not in seen:
            seen.add(p.key)
            points.append(p)
        return p

    for cell in cells(spec):
        for ctl in spec.controllers:
            for s in seeds:
                pe = _round(cell.payload_error.value(s["u_payload"]))
                ds = _round(cell.disturbance_scale.value(s["u_scale"]))
                base = dict(disturbance=spec.disturbance, payload_error=pe, duration_s=float(spec.duration_s),
                            seed=s["seed"], disturbance_scale=ds)
                d = Draw(ctl, cell, s["draw"], s["seed"], pe, ds, add(Point(ctl, cell.trajectory, cell.timing, **base)))
                for a in spec.tolerance_ages_ms:
                    d.ages[float(a)] = add(Point(ctl, cell.trajectory, "none" if a == 0 else f"const:{a:g}", **base))
                draws.append(d)
    return draws, points


# ---------------------------------------------------------------------------------------------
# Claims and statistics


def draw_claims(row: dict, controller: str, conventional_row: dict | None) -> dict:
    """``{claim: True|False|None}`` of one draw (None: the claim does not apply to this draw)."""
    out = {}
    for name in CLAIMS_OF[controller]:
        if name == "inside_boundary_layer":
            out[name] = bool(row["max_abs_s"] <= S0_MPS)
        elif name == "leaves_boundary_layer":
            out[name] = bool(row["max_abs_s"] > S0_MPS)
        elif name == "smaller_rms_xy":
            if conventional_row is None:
                continue  # the study has no conventional SMC to compare with: not a claim of this study
            out[name] = bool(row["rms_x_mm"] <= CLEARLY_SMALLER * conventional_row["rms_x_mm"]
                             and row["rms_y_mm"] <= CLEARLY_SMALLER * conventional_row["rms_y_mm"])
        elif name == "estimate_tracks_disturbance":
            cx, cy = row.get("estimate_x_corr"), row.get("estimate_y_corr")
            out[name] = None if cx is None or cy is None else bool(cx >= CORR_MIN and cy >= CORR_MIN)
        elif name == "no_saturation_after_start":
            sat = row.get("saturated_frac_steady")
            out[name] = bool(sat is not None and sat == 0.0 and row.get("supervisor_stop_s") is None)
    return out


def interval(values) -> dict | None:
    """Median and the 2.5 / 97.5 percentiles (``lo`` / ``hi``) of the finite values; None if there are none."""
    a = np.asarray([v for v in values if v is not None], dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return None
    lo, med, hi = np.percentile(a, [2.5, 50.0, 97.5])
    return {"median": float(med), "lo": float(lo), "hi": float(hi), "n": int(a.size)}


def wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The 95% Wilson score interval of a probability from ``k`` successes in ``n`` trials."""
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, c - h), min(1.0, c + h))


def summarize(spec: StudySpec, draws: list[Draw], rows: dict) -> tuple[list[dict], list[dict]]:
    """``(cells, draw_rows)``: the per-controller-and-cell summary, and one flat row per draw."""
    by = {(d.controller, d.cell, d.draw): d for d in draws}
    per_draw = []
    cell_out = []
    for cell in cells(spec):
        for ctl in spec.controllers:
            ds = [d for d in draws if d.controller == ctl and d.cell == cell]
            recs = []
            for d in ds:
                row = rows[d.run.key]
                conv = by.get(("conventional", cell, d.draw)) if ctl == "enhanced" else None
                claims = draw_claims(row, ctl, rows[conv.run.key] if conv is not None else None)
                tol = None
                if d.ages:
                    curve = sorted((a, rows[p.key]["rms_pos_mm"]) for a, p in d.ages.items())
                    tol = tolerance(curve)
                rec = {"controller": ctl, **cell.to_json(), "draw": d.draw, "seed": d.seed,
                       "payload_error_value": d.payload_error, "disturbance_scale_value": d.disturbance_scale,
                       **{k: row.get(k) for k, _, _ in FIGURES},
                       "estimate_x_corr": row.get("estimate_x_corr"), "estimate_y_corr": row.get("estimate_y_corr"),
                       "saturated_frac_steady": row.get("saturated_frac_steady"),
                       "supervisor_stop_s": row.get("supervisor_stop_s"), "tolerance_ms": tol,
                       **{f"claim_{k}": v for k, v in claims.items()}}
                recs.append((rec, claims))
                per_draw.append(rec)
            figures = {k: interval(r[k] for r, _ in recs) for k, _, _ in FIGURES}
            claims_p, detail = {}, {}
            names = [n for n in CLAIMS_OF[ctl] if any(n in c for _, c in recs)]
            for n in names:
                vals = [c[n] for _, c in recs if c.get(n) is not None]
                k = sum(vals)
                lo, hi = wilson(k, len(vals))
                claims_p[n] = k / len(vals) if vals else None
                detail[n] = {"holds": int(k), "of": len(vals), "lo": lo, "hi": hi}
            tol = None
            if spec.tolerance_ages_ms:
                tvals = [r["tolerance_ms"] for r, _ in recs]
                tol = interval(tvals) or {}
                tol["counts"] = {f"{a:g}": sum(1 for t in tvals if t == float(a)) for a in spec.tolerance_ages_ms}
            cell_out.append({"controller": ctl, **cell.to_json(), "disturbance": spec.disturbance,
                             "duration_s": float(spec.duration_s), "draws": len(recs), "label": cell.label(),
                             "figures": figures, "claims": claims_p, "claims_detail": detail,
                             "tolerance_ms": tol})
    return cell_out, per_draw


# ---------------------------------------------------------------------------------------------
# Running a study


def run_study(spec: StudySpec, out_dir: Path, engine: EngineSpec | None = None, progress=True, log=None) -> dict:
    """Run (or resume) ``spec`` into ``out_dir``: ``points.jsonl``, ``study.json``, ``draws.csv``, ``plots/``."""
    engine = engine if engine is not None else EngineSpec()
    draws, points = plan(spec)
    t0 = time.monotonic()
    with open_executor(engine) as ex:  # first: a scheduler that does not answer is an error before any file
        out_dir.mkdir(parents=True, exist_ok=True)
        store = out_dir / "points.jsonl"
        (out_dir / "config.json").write_text(json.dumps(spec.to_json(), indent=1) + "\n")
        done = load_points(store)
        done = run_points(points, store, ex, progress, done, log=log)
        described = ex.describe()
    cell_out, per_draw = summarize(spec, draws, done)
    res = {"kind": "study", "study": spec.to_json(), "cells": cell_out, "claims_defined": dict(CLAIMS),
           "figures_defined": {k: {"label": lab, "unit": u} for k, lab, u in FIGURES},
           "interval": "median and 2.5-97.5 percentiles of the draws; claims: fraction of the draws where the "
                       "claim applies and holds, with a 95% Wilson interval in claims_detail",
           "points": len(points), "draws_total": len(draws), "wall_s": time.monotonic() - t0, "engine": described}
    write_outputs(out_dir, res, per_draw)
    return res


def write_outputs(out_dir: Path, res: dict, per_draw: list[dict]) -> None:
    (out_dir / "study.json").write_text(json.dumps(res, indent=1, default=float) + "\n")
    keys = list(dict.fromkeys(k for r in per_draw for k in r))
    with (out_dir / "draws.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for r in per_draw:
            w.writerow({k: (json.dumps(v) if isinstance(v, dict) else v) for k, v in r.items()})
    err = out_dir / "plots_error.txt"
    try:
        from .plots import study_figures

        study_figures(res, out_dir / "plots")
        if err.exists():
            err.unlink()
    except Exception as e:  # noqa: BLE001 -- figures are derived; the data is already written
        err.write_text(f"{type(e).__name__}: {e}\n")
