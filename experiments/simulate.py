"""Deterministic simulation in one process and virtual time: ``spm simulate``.

The servo loop of ``servo_loop.loop`` over three seams: a virtual clock, the simulated
dynamics link (the dynamics server's computation under a timing model) and the simulated
drive over the HIL plant. Same options as the real system (controller, trajectory,
disturbance, staleness, duration, seed, payload error), a summary dict and a per-tick record.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dynamics_server.compute import DynamicsComputer
from hil.disturbance import disturbance_from_option
from hil.factory import make_drive, make_truth_probe
from hil.plant import PlantConfig
from servo_loop import record as R
from servo_loop.clock import VirtualClock
from servo_loop.controllers import Controller
from servo_loop.loop import ServoLoop
from servo_loop.run_setup import RunConfig, RunSetup
from servo_loop.startup_dynamics import StartupDynamics
from spm_model import PlatformModel

from . import metrics
from .staleness import SimulatedLink, StalenessModel


@dataclass(frozen=True)
class RunOptions(RunConfig):
    """``RunConfig`` plus the simulated dynamics link's timing model (``--staleness``)."""

    staleness: str = "pc:2:3"

    def __post_init__(self):
        super().__post_init__()
        StalenessModel.parse(self.staleness)


class SimulationSetup(RunSetup):
    """``RunSetup`` with the simulation's own seams: the plant's disturbance and config, the timing model."""

    def __init__(self, opts: RunOptions, model: PlatformModel | None = None):
        super().__init__(opts, model)
        self.opts = opts
        self.disturbance = disturbance_from_option(opts.disturbance)
        self.plant_cfg = PlantConfig(payload_error=opts.payload_error, amplifier_tau_s=opts.amplifier_tau_s)
        self.staleness = StalenessModel.parse(opts.staleness)
        self.use_supervisor = True
        # the timing model is the experiment here: no server can be lost in virtual time, so the
        # fallback (which replaces any snapshot older than 250 ms) would only hide the staleness studied
        self.loop_cfg = dataclasses.replace(self.loop_cfg, fallback_after_ms=math.inf)

    def build(self, clock=None):
        drive = make_drive(self.model.params, self.disturbance, plant_config=self.plant_cfg)
        link = self._link()
        if clock is None:
            clock = link.trace.clock() if getattr(link, "trace", None) is not None else VirtualClock()
        loop = ServoLoop(self.loop_cfg, drive, link, clock, Controller(self.controller_cfg), self.legs,
                         R.MemoryRecord(self.legs.n),
                         StartupDynamics(self.model, frozen_at_home=self.staleness.kind == "frozen"),
                         probe=make_truth_probe(drive), compensator=self.compensator(),
                         supervisor=self.supervisor(drive.peak_force_n) if self.use_supervisor else None)
        return loop, drive.plant

    def _link(self):
        from servo_loop.loop import NullLink

        s = self.staleness
        if s.kind == "frozen":
            return NullLink()
        trace = None
        if s.kind == "trace":
            from .replay import TraceSchedule

            trace = TraceSchedule.load(s.trace_dir, self.loop_cfg.period_s)
        return SimulatedLink(s, DynamicsComputer(self.model), seed=self.opts.seed, trace=trace)


def warm_up_kernels(setup: SimulationSetup) -> None:
    """Compile and exercise every kernel a run uses, on a throw-away 20-tick run."""
    opts = dataclasses.replace(setup.opts, duration_s=0.02, out_dir=None, plot_dir=None)
    s2 = SimulationSetup(opts, setup.model)
    loop, _ = s2.build()
    loop.warm_up()
    loop.run()


def simulate(opts: RunOptions, setup: SimulationSetup | None = None, warm: bool = True):
    """Run one deterministic simulation; returns ``(summary, columns)``."""
    setup = setup if setup is not None else SimulationSetup(opts)
    if warm:
        warm_up_kernels(setup)
    loop, plant = setup.build()
    loop.warm_up()
    t0 = time.perf_counter()
    stats = loop.run()
    wall = time.perf_counter() - t0
    cols = loop.rec.columns()
    applied = setup.disturbance.applied_force_xy(cols["t_s"], plant.params.upper_body().mass_kg)
    summary = metrics.summarize(cols, opts.controller, loop.ctl.s0_mps, setup.loop_cfg.period_s, applied)
    summary.update({
        "trajectory": setup.legs.name,
        "disturbance": setup.disturbance.name,
        "staleness_model": setup.staleness.text(),
        "seed": opts.seed,
        "payload_error": opts.payload_error,
        "wall_s": wall,
        "realtime_factor": setup.duration_s / wall if wall > 0 else None,
        "deadline_misses": stats.deadline_misses,
        "reentries": loop.ctl.reentries,
        "snapshots_used": stats.snapshots_used,
        "link": dict(getattr(loop.link, "counts", {})),
        "over_travel_events": loop.drive.over_travel_events,
        "compensation": opts.compensation,
        "supervisor": loop.supervisor.describe() if loop.supervisor is not None else None,
        "stopped_reason": stats.stopped_reason,
        "update_us_p50": float(np.median(cols["update_us"])),
    })
    if opts.out_dir:
        write_run_dir(Path(opts.out_dir), summary, cols, opts)
    if opts.plot_dir:
        from .plots import paper_figures

        paper_figures({opts.controller: cols}, Path(opts.plot_dir), loop.ctl.s0_mps, applied)
    return summary, cols


def write_run_dir(d: Path, summary: dict, cols: dict, opts: RunOptions) -> None:
    d.mkdir(parents=True, exist_ok=True)
    (d / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    (d / "options.json").write_text(json.dumps(opts.to_dict(), indent=2) + "\n")
    np.save(d / "record.npy", np.column_stack([cols[c] for c in R.COLUMNS]))
    (d / "record.json").write_text(json.dumps({"columns": list(R.COLUMNS), "dtype": "<f8"}, indent=1))
    R.write_csv(cols, d / "record.csv")
