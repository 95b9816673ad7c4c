"""``spm sweep``: how stale may the dynamics be before tracking degrades? Deterministic simulation grids.

Each grid point is one ``spm simulate`` run (virtual time, so the answer does not depend on
this machine's load). Axes: the snapshot timing model (``const:D`` age; ``uniform:A:B``;
``period:P:D``, an update every P ms that arrives D ms late; a recorded ``trace:``), the
controller (conventional, enhanced, PID, and ``frozen``: the enhanced SMC with M, V, G
computed once at home and never updated), the trajectory (the paper's, the ~1 Hz
``aggressive`` one, any CSV), the disturbance on or off, the payload error, and the servo's
staleness compensation.

The default grid runs the constant age from 0 to 2 s, log-spaced, and extends it (up to the
run length) until every controller's RMS position error has at least doubled against its
zero-staleness run, or says it never did. Points run in parallel on the available cores (the
local process pool) or on a Dask cluster (``experiments.executors``: ``--scheduler``), each
finished point is appended to ``points.jsonl`` at once, so an interrupted sweep resumes
without redoing them, on either engine. Outputs: ``results.csv``, ``results.json``, ``plots/``.

Staleness tolerance (``TOLERANCE_DEFINITION``): the largest staleness at which a controller's
RMS position error (``sqrt(rms_x^2 + rms_y^2 + rms_z^2)``) stays within 10% of its
zero-staleness run, at every grid point up to it. It is resolved on the grid's constant ages
only: a tolerance of 50 ms on the grid 0, 5, 50, 500 ms says the error was within 10% at 50 ms
and not at 500 ms, so the limit lies in [50, 500) ms. ``results.json`` gives the grid of each
controller's curve (``tolerance_grid_ms``) and the grid age after the tolerance
(``tolerance_next_ms``, None when the error stayed within 10% over the whole grid).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from spm_model import OptionError
from spm_model.argcheck import real

from .executors import EngineSpec, RunFailed, open_executor

CONTROLLERS = ("conventional", "enhanced", "pid", "frozen")
DEFAULT_AGES_MS = (0, 1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000)
EXTENSION_MS = (5000, 10000)
QUICK_AGES_MS = (0, 5, 50, 500)
TOLERANCE_FRACTION = 0.10
TOLERANCE_DEFINITION = (
    "staleness tolerance: the largest constant snapshot age of the grid at which the RMS position error "
    "sqrt(rms_x^2 + rms_y^2 + rms_z^2) stays within 10% of the zero-age run's, at every age of the grid up to it; "
    "the true limit lies between it and the grid's next age")
SWEEP_RUN_MAX_S = 600.0  # the longest single run of a sweep grid (s)
ROW_KEYS = ("controller", "trajectory", "staleness_ms", "period_ms", "rms_x_mm", "rms_y_mm", "rms_z_mm",
            "max_abs_s")
# fields of a row that measure this machine's wall clock, not the simulation: they differ between two runs of
# the same point (everything else in a row is a deterministic function of the point)
WALL_CLOCK_FIELDS = ("wall_s", "update_us_p50")
# test hook: seconds each run sleeps first, so a test can kill a Dask worker while it holds runs
TEST_SLEEP_ENV = "SPM_TEST_RUN_SLEEP_S"


@dataclass(frozen=True)
class Point:
    """One simulation of the grid."""

    controller: str
    trajectory: str
    staleness: str  # the timing model (``--staleness``)
    disturbance: str = "forces"
    payload_error: float = 0.0
    compensation: str = "none"
    duration_s: float = 10.0
    seed: int = 0
    disturbance_scale: float = 1.0  # the disturbance's amplitudes x this (spm study)

    @property
    def key(self) -> str:
        d = dataclasses.asdict(self)
        if d["disturbance_scale"] == 1.0:  # the keys of points.jsonl written before the scale existed
            del d["disturbance_scale"]
        return json.dumps(d, sort_keys=True)


@dataclass(frozen=True)
class SweepConfig:
    controllers: tuple = CONTROLLERS
    trajectories: tuple = ("paper", "aggressive")
    ages_ms: tuple = DEFAULT_AGES_MS
    uniform_ages_ms: tuple = (2, 10, 50, 200)  # uniform:0:2A, the same mean age A with jitter
    periods_ms: tuple = (2, 5, 10, 20, 50, 100, 200)  # period:P:0 and period:P:P
    disturbances: tuple = ("forces", "none")
    payload_errors: tuple = (0.0, 0.1)
    compensations: tuple = ("none", "velocity", "pose")
    traces: tuple = ()
    duration_s: float = 10.0
    extend: bool = True
    seed: int = 0

    def __post_init__(self):
        for c in self.controllers:
            if c not in CONTROLLERS:
                raise OptionError("--controllers", c, f"must be among {', '.join(CONTROLLERS)}")
        if not self.controllers:
            raise OptionError("--controllers", self.controllers, "needs at least one controller")
        if not self.trajectories:
            raise OptionError("--trajectories", self.trajectories, "needs at least one trajectory")
        if not self.disturbances:
            raise OptionError("--disturbances", self.disturbances, "needs at least one disturbance")
        if not self.compensations:
            raise OptionError("--compensation", self.compensations, "needs at least one compensation mode")
        for pe in self.payload_errors:
            if isinstance(pe, bool) or not (isinstance(pe, (int, float)) and math.isfinite(pe) and -0.5 <= pe <= 1.0):
                raise OptionError("--payload-errors", pe, "payload errors must be fractions in [-0.5, 1.0]")
        for a in (*self.ages_ms, *self.uniform_ages_ms, *self.periods_ms):
            if not (isinstance(a, (int, float)) and math.isfinite(a) and a >= 0):
                raise OptionError("--ages", a, "ages and periods must be numbers of ms >= 0")
        if 0 not in self.ages_ms:
            raise OptionError("--ages", self.ages_ms, "must include 0 (the reference of the tolerance)")
        from servo_loop.compensation import MODES

        for m in self.compensations:
            if m not in MODES:
                raise OptionError("--compensation", m, f"must be among {', '.join(MODES)}")
        real("--duration", self.duration_s, 0.0, SWEEP_RUN_MAX_S, lo_open=True, unit="s", what="a number of seconds")
        from dynamics_server.timing import StalenessModel

        for tr in self.traces:
            try:
                StalenessModel.parse(f"trace:{tr}")
            except OptionError as e:
                raise OptionError("--trace", tr, e.allowed) from None


def quick_config() -> SweepConfig:
    """A grid small enough for CI: the paper's trajectory, 2 s, four ages, every controller."""
    return SweepConfig(trajectories=("paper",), ages_ms=QUICK_AGES_MS, uniform_ages_ms=(), periods_ms=(10,),
                       disturbances=("forces",), payload_errors=(0.0,), compensations=("none",), duration_s=2.0,
                       extend=False)


def _controller_and_model(ctl: str, staleness: str) -> tuple[str, str]:
    return ("enhanced", "frozen") if ctl == "frozen" else (ctl, staleness)


def grid(cfg: SweepConfig, ages=None) -> list[Point]:
    """Every point of the configured grid (the constant-age axis ``ages`` may be an extension)."""
    ages = cfg.ages_ms if ages is None else ages
    pts = []
    base = dict(duration_s=cfg.duration_s, seed=cfg.seed)
    main_dist = cfg.disturbances[0]
    for traj in cfg.trajectories:
        for dist in cfg.disturbances:
            for ctl in cfg.controllers:
                if ctl == "frozen":
                    if ages is cfg.ages_ms:
                        pts.append(Point("frozen", traj, "frozen", dist, **base))
                    continue
                for comp in cfg.compensations:
                    if comp != "none" and ctl == "pid":
                        continue  # PID uses G only; compensation is for the model-based controllers
                    for a in ages:
                        pts.append(Point(ctl, traj, "none" if a == 0 else f"const:{a:g}", dist,
                                         compensation=comp, **base))
        if ages is not cfg.ages_ms:
            continue
        for ctl in cfg.controllers:
            if ctl in ("frozen", "pid"):
                continue
            for a in cfg.uniform_ages_ms:
                pts.append(Point(ctl, traj, f"uniform:0:{2 * a:g}", main_dist, **base))
            for p in cfg.periods_ms:
                pts.append(Point(ctl, traj, f"period:{p:g}:0", main_dist, **base))
                pts.append(Point(ctl, traj, f"period:{p:g}:{p:g}", main_dist, **base))
            for pe in cfg.payload_errors:
                if pe == 0.0:
                    continue
                for a in ages:
                    pts.append(Point(ctl, traj, "none" if a == 0 else f"const:{a:g}", main_dist, pe, **base))
            for tr in cfg.traces:
                pts.append(Point(ctl, traj, f"trace:{tr}", main_dist, **base))
    # unique, in order
    seen, out = set(), []
    for p in pts:
        if p.key not in seen:
            seen.add(p.key)
            out.append(p)
    return out


def _model_axes(staleness: str) -> tuple[float | None, float]:
    """``(staleness_ms, period_ms)`` of a timing model: the nominal age of the data and the update period."""
    parts = staleness.split(":")
    k = parts[0]
    if k == "none":
        return 0.0, 1.0
    if k == "const":
        return float(parts[1]), 1.0
    if k == "uniform":
        return 0.5 * (float(parts[1]) + float(parts[2])), 1.0
    if k == "period":
        return float(parts[2]), float(parts[1])
    if k in ("pc", "pc0"):
        return None, 0.5 * (float(parts[1]) + float(parts[2]))
    return None, None  # frozen, trace


_WARM = {"done": False}


def run_point(p: Point) -> dict:
    """One grid point (runs in a worker process)."""
    from .simulate import RunOptions, SimulationSetup, simulate

    sleep_s = float(os.environ.get(TEST_SLEEP_ENV) or 0)
    if sleep_s > 0:
        time.sleep(sleep_s)
    ctl, model = _controller_and_model(p.controller, p.staleness)
    opts = RunOptions(controller=ctl, trajectory=p.trajectory, disturbance=p.disturbance, staleness=model,
                      duration_s=p.duration_s, seed=p.seed, payload_error=p.payload_error, compensation=p.compensation)
    setup = SimulationSetup(opts)
    if p.disturbance_scale != 1.0:  # only then: the default runs stay bit-for-bit those of spm simulate
        setup.disturbance = setup.disturbance.scaled(p.disturbance_scale)
    t0 = time.perf_counter()
    s, cols = simulate(opts, setup, warm=not _WARM["done"])
    _WARM["done"] = True
    age, period = _model_axes(p.staleness)
    e = s["rms_error"]
    est = s.get("disturbance_estimate") or {}
    row = {
        "controller": p.controller, "trajectory": p.trajectory,
        # frozen: no age axis (computed once at home); trace: the replayed run's measured p50
        "staleness_ms": age if age is not None else (None if p.staleness == "frozen" else s["staleness_ms"]["p50"]),
        "period_ms": period,
        "rms_x_mm": e["x_mm"], "rms_y_mm": e["y_mm"], "rms_z_mm": e["z_mm"],
        "max_abs_s": s["max_abs_s"],
        "rms_pos_mm": math.sqrt(e["x_mm"] ** 2 + e["y_mm"] ** 2 + e["z_mm"] ** 2),
        "rms_alpha_deg": e["alpha_deg"], "rms_beta_deg": e["beta_deg"], "rms_gamma_deg": e["gamma_deg"],
        "max_x_mm": s["max_error"]["x_mm"], "max_y_mm": s["max_error"]["y_mm"], "max_z_mm": s["max_error"]["z_mm"],
        "frac_outside_boundary": s["frac_outside_boundary"], "saturated_frac": s["saturated_frac"],
        "saturated_frac_steady": s.get("saturated_frac_steady"), "peak_force_n": s.get("peak_force_n"),
        "estimate_x_corr": est.get("x_corr"), "estimate_y_corr": est.get("y_corr"),
        "supervisor_stop_s": s.get("supervisor_stop_s"), "stopped_reason": s.get("stopped_reason"),
        "staleness_p50_ms": s["staleness_ms"]["p50"], "staleness_max_ms": s["staleness_ms"]["max"],
        "model": p.staleness, "disturbance": p.disturbance, "payload_error": p.payload_error,
        "compensation": p.compensation, "duration_s": p.duration_s, "seed": p.seed,
        "update_us_p50": s.get("update_us_p50"), "over_travel_events": s["over_travel_events"],
        "wall_s": time.perf_counter() - t0, "source": "simulate", "key": p.key,
    }
    if p.disturbance_scale != 1.0:
        row["disturbance_scale"] = p.disturbance_scale
    return row


def _progress(done: int, total: int, t0: float, out=sys.stderr, first: int = 0) -> None:
    """The sweep's progress bar on ``out``: runs done of ``total``, time elapsed and an estimate of the time left.

    Parameters
    ----------
    done, total : int
        Runs finished (resumed ones included) and runs of the grid.
    t0 : float
        ``time.monotonic()`` when this session started running.
    out : file
        Where the bar goes (stderr).
    first : int
        Runs already finished when this session started (resumed from ``points.jsonl``): the
        estimate is from this session's runs only, and there is none before its first run ends.
    """
    w = 30
    f = done / total if total else 1.0
    el = time.monotonic() - t0
    ran = done - first
    left = (f"{el / ran * (total - done):5.0f} s left" if ran > 0 and done < total
            else "    0 s left" if done >= total else "time left: after the first run")
    out.write(f"\r[{'#' * int(w * f)}{'.' * (w - int(w * f))}] {done}/{total}  {el:5.0f} s elapsed, {left} ")
    out.flush()


def run_points(points: list, store: Path, ex, progress, done_rows: dict, fn=None, log=None) -> dict:
    """Run the points not in ``done_rows`` on the executor ``ex``, appending each finished row to ``store``.

    ``progress``: True (a bar on stderr), False, or a callable ``(done, total, t0)``, called after every
    finished row (a KeyboardInterrupt it raises is a Ctrl-C). On Ctrl-C the outstanding runs are
    cancelled and the finished rows stay written; a failing run cancels the rest and raises
    ``RunFailed``. ``log``: where lines about lost workers go (default stderr).
    """
    fn = run_point if fn is None else fn
    say = log or (lambda m: sys.stderr.write(("\n" if progress is True else "") + m + "\n"))
    todo = [p for p in points if p.key not in done_rows]
    total = len(points)
    t0 = time.monotonic()
    n = total - len(todo)
    show = (lambda d, tot, start, first=n: _progress(d, tot, start, first=first)) if progress is True \
        else (progress or None)
    if show:
        show(n, total, t0)
    if not todo:
        if progress is True:
            sys.stderr.write("\n")  # the bar's line ends before anything else is written
        return done_rows
    futs = {}
    reported = 0
    with store.open("a") as f:
        try:
            for p in todo:
                futs[ex.submit(fn, p)] = p
            for fut in ex.as_completed(futs):
                p = futs.pop(fut)
                try:
                    row = ex.result(fut)
                except (KeyboardInterrupt, SystemExit):
                    raise
                except Exception as e:  # noqa: BLE001 -- reported with its point, never swallowed
                    raise RunFailed(p, ex.describe()["kind"], e) from e
                done_rows[row["key"]] = row
                f.write(json.dumps(row) + "\n")
                f.flush()
                n += 1
                lost = ex.lost()
                for ev in lost[reported:]:
                    say(f"a Dask worker was lost ({ev['worker']}) holding {len(ev['keys'])} runs; the scheduler "
                        f"runs them again on the other workers")
                reported = len(lost)
                if show:
                    show(n, total, t0)
        except BaseException:
            ex.cancel(list(futs))
            raise
    if progress is True:
        sys.stderr.write("\n")
    return done_rows


def load_points(store: Path) -> dict:
    """Finished points of an earlier (possibly interrupted) sweep; a cut last line is removed."""
    rows = {}
    if store.exists():
        raw = store.read_bytes()
        if raw and not raw.endswith(b"\n"):  # interrupted mid-write: drop the partial line
            store.write_bytes(raw[: raw.rfind(b"\n") + 1])
        for line in store.read_text().splitlines():
            try:
                r = json.loads(line)
                rows[r["key"]] = r
            except (ValueError, KeyError):
                continue  # a line cut by an interruption
    return rows


def _case(r) -> tuple:
    return (r["controller"], r["trajectory"], r["disturbance"], r["payload_error"], r["compensation"])


def const_curves(rows: list[dict]) -> dict:
    """``{case: [(age_ms, rms_pos_mm), ...]}`` for the constant-age axis, sorted by age."""
    curves: dict = {}
    for r in rows:
        if r["model"] == "none" or r["model"].startswith("const:"):
            curves.setdefault(_case(r), []).append((r["staleness_ms"], r["rms_pos_mm"]))
    return {k: sorted(v) for k, v in curves.items()}


def tolerance(curve: list[tuple]) -> float | None:
    """Largest age at which the RMS position error is within 10% of age 0, at every age up to it."""
    if not curve or curve[0][0] != 0:
        return None
    ref = curve[0][1]
    best = 0.0
    for a, e in curve:
        if e > ref * (1 + TOLERANCE_FRACTION):
            break
        best = a
    return best


def next_age(curve: list[tuple], tol: float | None) -> float | None:
    """The grid age after the tolerance ``tol`` (ms): the first at which the error was over 10%; None if none was.

    Parameters
    ----------
    curve : list of (float, float)
        ``(age_ms, rms_pos_mm)`` sorted by age, as ``const_curves`` gives it.
    tol : float or None
        The curve's ``tolerance`` (ms).

    Returns
    -------
    float or None
        The smallest grid age above ``tol`` (ms), or None when ``tol`` is the grid's largest age
        (the error stayed within 10% over the whole grid) or is None.
    """
    if tol is None:
        return None
    later = [a for a, _ in curve if a > tol]
    return min(later) if later else None


def grid_text(ages_ms) -> str:
    """``0, 5, 50, 500 ms``: a grid of ages as the output writes it."""
    return ", ".join(f"{a:g}" for a in ages_ms) + " ms" if ages_ms else "no ages"


def tolerance_text(tol: float | None, nxt: float | None) -> str:
    """What a tolerance resolved on a grid says: ``50 ms (within 10% at 50 ms, not at 500 ms: ...)``.

    Parameters
    ----------
    tol : float or None
        The tolerance (ms), ``tolerance``'s; None: not computed (no zero-age run of the case).
    nxt : float or None
        The grid age after it (ms), ``next_age``'s.

    Returns
    -------
    str
        The tolerance with the bracket the grid puts the true limit in.
    """
    if tol is None:
        return "- (no zero-age run to compare with)"
    if nxt is None:
        return f"{tol:g} ms (within 10% up to the grid's largest age: the limit is {tol:g} ms or more)"
    return f"{tol:g} ms (within 10% at {tol:g} ms, not at {nxt:g} ms: the limit lies in [{tol:g}, {nxt:g}) ms)"


def doubling(curve: list[tuple]) -> float | None:
    """The first age at which the RMS position error has at least doubled (None: never within the grid)."""
    if not curve or curve[0][0] != 0:
        return None
    ref = curve[0][1]
    for a, e in curve:
        if e >= 2 * ref:
            return a
    return None


def analyse(rows: list[dict], cfg: SweepConfig) -> dict:
    curves = const_curves(rows)
    by_case = {}
    for case, c in curves.items():
        name = "|".join(str(x) for x in case)
        t = tolerance(c)
        by_case[name] = {"tolerance_ms": t, "doubled_at_ms": doubling(c), "max_age_ms": c[-1][0],
                         "next_age_ms": next_age(c, t)}
    head = (cfg.trajectories[0], cfg.disturbances[0], 0.0, "none")
    tol = {}
    dbl = {}
    grid_ms = {}
    nxt = {}
    for ctl in cfg.controllers:
        if ctl == "frozen":
            continue
        c = curves.get((ctl, *head))
        tol[ctl] = tolerance(c) if c else None
        dbl[ctl] = doubling(c) if c else None
        grid_ms[ctl] = [a for a, _ in c] if c else []  # the ages the tolerance was resolved on
        nxt[ctl] = next_age(c, tol[ctl]) if c else None
    frozen = {r["trajectory"] + "|" + r["disturbance"]: r["rms_pos_mm"] for r in rows if r["controller"] == "frozen"}
    # how far each compensation extends the tolerance, per controller, trajectory and disturbance
    comp: dict = {}
    for (ctl, traj, dist, pe, mode), c in curves.items():
        if pe != 0.0:
            continue
        comp.setdefault(f"{ctl}|{traj}|{dist}", {})[mode] = {"tolerance_ms": tolerance(c), "doubled_at_ms": doubling(c)}
    comp = {k: v for k, v in comp.items() if len(v) > 1}
    import statistics

    base_us = [r["update_us_p50"] for r in rows if r.get("compensation") == "none" and r.get("update_us_p50")]
    cost = {}
    for mode in cfg.compensations:
        us = [r["update_us_p50"] for r in rows if r.get("compensation") == mode and r.get("update_us_p50")]
        if us and base_us:
            cost[mode] = statistics.median(us) - statistics.median(base_us)
    never = [k for k, v in by_case.items() if v["doubled_at_ms"] is None]
    return {"tolerance_ms": tol, "doubled_at_ms": dbl, "tolerance_grid_ms": grid_ms, "tolerance_next_ms": nxt,
            "tolerance_definition": TOLERANCE_DEFINITION, "by_case": by_case, "frozen_rms_pos_mm": frozen,
            "compensation": comp, "compensation_cost_us_per_tick": cost,
            "never_doubled_within_grid": never,
            "headline_case": {"trajectory": head[0], "disturbance": head[1], "payload_error": 0.0,
                              "compensation": "none"}}


def sweep(cfg: SweepConfig, out_dir: Path, workers: int | None = None, progress=True,
          engine: EngineSpec | None = None, log=None) -> dict:
    """Run the grid of ``cfg`` into ``out_dir`` (resuming from its ``points.jsonl``).

    ``engine``: where the runs go (``experiments.executors``; default the local process pool of
    ``workers`` processes). ``progress``: as ``run_points``.
    """
    engine = engine if engine is not None else EngineSpec("pool", workers=workers)
    t0 = time.monotonic()
    with open_executor(engine) as ex:  # first: a scheduler that does not answer is an error before any file
        out_dir.mkdir(parents=True, exist_ok=True)
        store = out_dir / "points.jsonl"
        (out_dir / "config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=1) + "\n")
        done = load_points(store)
        pts = grid(cfg)
        done = run_points(pts, store, ex, progress, done, log=log)
        ages = list(cfg.ages_ms)
        if cfg.extend:
            # extend the constant-age axis until every curve has doubled (or the run length is reached)
            for ext in EXTENSION_MS:
                res = analyse([done[p.key] for p in pts if p.key in done], cfg)
                if not res["never_doubled_within_grid"] or ext > cfg.duration_s * 1000:
                    break
                ages.append(ext)
                extra = [p for p in grid(cfg, ages=(ext,)) if p.key not in {q.key for q in pts}]
                pts += extra
                done = run_points(pts, store, ex, progress, done, log=log)
        described = ex.describe()
    rows = [done[p.key] for p in pts if p.key in done]
    res = analyse(rows, cfg)
    res.update({"config": dataclasses.asdict(cfg), "rows": rows, "points": len(rows),
                "wall_s": time.monotonic() - t0, "ages_ms": ages, "engine": described})
    write_outputs(out_dir, res)
    return res


def _x_values(rows: list[dict], x_key: str) -> list[float]:
    """The distinct numeric values of ``x_key`` in ``rows``, sorted."""
    return sorted({float(r[x_key]) for r in rows if isinstance(r.get(x_key), (int, float))
                   and not isinstance(r.get(x_key), bool) and math.isfinite(r[x_key])})


def figure_plan(rows: list[dict], res: dict) -> tuple[list[tuple], dict]:
    """The sweep's figures: ``([(file name, rows, x_key), ...], {file name: why it is not drawn})``.

    A figure whose rows hold a single x value (``spm sweep --quick`` runs one update period) would
    be a column of points with nothing to read across: it is not drawn, and the reason is given
    instead (``results.json``: ``figures_not_drawn``).
    """
    const = [r for r in rows if r["model"] == "none" or r["model"].startswith("const:")]
    head = res.get("headline_case", {})
    sets = []
    for dist in sorted({r["disturbance"] for r in const}):
        sel = [r for r in const if r["disturbance"] == dist and r["payload_error"] == 0.0
               and r["compensation"] == "none"]
        if sel:
            sets.append((f"staleness_const_{dist}.png", sel, "staleness_ms", "snapshot age"))
    comp = [r for r in const if r["compensation"] != "none" or (
        r["disturbance"] == head.get("disturbance") and r["payload_error"] == 0.0
        and r["controller"] in ("enhanced", "conventional"))]
    if any(r["compensation"] != "none" for r in comp):
        sets.append(("compensation.png", [{**r, "controller": f"{r['controller']}+{r['compensation']}"} for r in comp],
                     "staleness_ms", "snapshot age"))
    per = [r for r in rows if r["model"].startswith("period:")]
    if per:
        sets.append(("update_period.png", [{**r, "controller": f"{r['controller']} D={'P' if r['staleness_ms'] else '0'}"}
                                           for r in per], "period_ms", "update period"))
    real = [r for r in rows if r.get("source") == "launch"]
    if real:
        sim = [r for r in const if r["controller"] in {x["controller"] for x in real}
               and r["trajectory"] in {x["trajectory"] for x in real}
               and r["disturbance"] == "forces" and r["payload_error"] == 0.0 and r["compensation"] == "none"]
        # one line per controller and system: the real one solid beside its simulation
        sets.append(("real_vs_simulated.png", [{**r, "controller": f"{r['controller']} (real)"} for r in real]
                     + [{**r, "controller": f"{r['controller']} (simulated)"} for r in sim], "staleness_ms",
                     "staleness"))
    draw, skipped = [], {}
    for name, sel, x_key, what in sets:
        xs = _x_values(sel, x_key)
        if len(xs) < 2:
            skipped[name] = (f"not drawn: every run has the same {what}"
                             + (f" ({xs[0]:g} ms)" if xs else "") + ", so there is no curve to draw")
        else:
            draw.append((name, sel, x_key))
    return draw, skipped


def write_outputs(out_dir: Path, res: dict) -> None:
    rows = res["rows"]
    draw, skipped = figure_plan(rows, res)
    res["figures_not_drawn"] = skipped
    (out_dir / "results.json").write_text(json.dumps(res, indent=1, default=float) + "\n")
    keys = list(ROW_KEYS) + [k for k in (rows[0] if rows else {}) if k not in ROW_KEYS and k != "key"]
    with (out_dir / "results.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    try:
        from .plots import sweep_figure

        plots = out_dir / "plots"
        plots.mkdir(exist_ok=True)
        for name in skipped:  # drawn by an earlier session of this directory: it would contradict the note
            (plots / name).unlink(missing_ok=True)
        for name, sel, x_key in draw:
            sweep_figure(sel, plots / name, x_key=x_key)
    except Exception as e:  # noqa: BLE001 -- figures are derived; the data is already written
        (out_dir / "plots_error.txt").write_text(f"{type(e).__name__}: {e}\n")


@dataclass(frozen=True)
class RealPoint:
    """One real two-process run with an injected snapshot delay."""

    controller: str
    trajectory: str
    publish_delay_ms: float
    drop_probability: float = 0.0
    duration_s: float = 10.0
    seed: int = 0

    @property
    def key(self) -> str:
        return json.dumps({"real": dataclasses.asdict(self)}, sort_keys=True)


def run_real_point(p: RealPoint, work_dir: Path) -> dict:
    """A ``spm launch`` run with ``--publish-delay const:D``, as a sweep row (staleness as measured)."""
    from .launch import LaunchOptions, launch

    delay = "none" if p.publish_delay_ms == 0 else f"const:{p.publish_delay_ms:g}"
    run = work_dir / f"real-{p.controller}-{p.trajectory}-{p.publish_delay_ms:g}ms-drop{p.drop_probability:g}"
    s = launch(LaunchOptions(controller=p.controller, trajectory=p.trajectory, duration_s=p.duration_s, seed=p.seed,
                             publish_delay=delay, drop_probability=p.drop_probability, out_dir=str(run),
                             plots=False), log=lambda m: None)
    e = s["rms_error"]
    pub = s["snapshots"]["used"] or 1
    return {
        "controller": p.controller, "trajectory": p.trajectory, "staleness_ms": s["staleness_ms"]["p50"],
        "period_ms": s["loop"]["ticks"] / pub,
        "rms_x_mm": e["x_mm"], "rms_y_mm": e["y_mm"], "rms_z_mm": e["z_mm"], "max_abs_s": s["max_abs_s"],
        "rms_pos_mm": math.sqrt(e["x_mm"] ** 2 + e["y_mm"] ** 2 + e["z_mm"] ** 2),
        "rms_alpha_deg": e["alpha_deg"], "rms_beta_deg": e["beta_deg"], "rms_gamma_deg": e["gamma_deg"],
        "frac_outside_boundary": s["frac_outside_boundary"], "saturated_frac": s["saturated_frac"],
        "staleness_p50_ms": s["staleness_ms"]["p50"], "staleness_max_ms": s["staleness_ms"]["max"],
        "model": f"launch:publish-delay={delay}:drop={p.drop_probability:g}", "disturbance": "forces",
        "payload_error": 0.0, "compensation": "none", "duration_s": p.duration_s, "seed": p.seed,
        "injected_delay_ms": p.publish_delay_ms, "stalls": s["stalls"]["count"],
        "deadline_misses": s["loop"]["deadline_misses"], "run_dir": str(run), "source": "launch", "key": p.key,
    }


def real_sweep(out_dir: Path, delays_ms=(0, 2, 5, 10, 20, 50, 100), controllers=("enhanced", "conventional"),
               trajectory: str = "paper", duration_s: float = 10.0, progress: bool = True) -> dict:
    """The injected-latency sweep over the real system: sequential (each point is real time)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    store = out_dir / "points.jsonl"
    done = load_points(store)
    pts = [RealPoint(c, trajectory, float(d), duration_s=duration_s) for c in controllers for d in delays_ms]
    t0 = time.monotonic()
    resumed = 0  # points of an earlier session met so far: the time left is estimated from this session's runs
    with store.open("a") as f:
        for i, p in enumerate(pts):
            if progress:
                _progress(i, len(pts), t0, first=resumed)
            if p.key in done:
                resumed += 1
                continue
            row = run_real_point(p, out_dir / "runs")
            done[p.key] = row
            f.write(json.dumps(row) + "\n")
            f.flush()
    if progress:
        _progress(len(pts), len(pts), t0, first=resumed)
        sys.stderr.write("\n")
    # the same cases in simulation at the measured staleness, for the overlay
    sim_cfg = SweepConfig(controllers=tuple(controllers), trajectories=(trajectory,),
                          ages_ms=tuple(sorted({0, *[float(round(done[p.key]["staleness_ms"])) for p in pts]})),
                          uniform_ages_ms=(), periods_ms=(), disturbances=("forces",), payload_errors=(0.0,),
                          duration_s=duration_s, extend=False)
    sim_pts = grid(sim_cfg)
    with open_executor(EngineSpec("pool")) as ex:
        done = run_points(sim_pts, store, ex, progress, done)
    rows = [done[p.key] for p in pts] + [done[p.key] for p in sim_pts]
    res = analyse([r for r in rows if r["source"] == "simulate"], sim_cfg)
    res.update({"config": {"real": True, "delays_ms": list(delays_ms), "controllers": list(controllers),
                           "trajectory": trajectory, "duration_s": duration_s},
                "rows": rows, "points": len(rows), "wall_s": time.monotonic() - t0})
    write_outputs(out_dir, res)
    return res
