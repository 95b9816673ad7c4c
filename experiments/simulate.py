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
from dynamics_server.simulated_link import SimulatedLink
from dynamics_server.timing import StalenessModel
from hil.canopen_sim import CanopenTwinDrive
from hil.disturbance import disturbance_from_option
from hil.factory import applied_force_xy, make_drive
from hil.plant import PlantConfig
from hil.sim_drive import SimulatedDrive
from protocol.link import NullLink
from servo_loop import record as rec
from servo_loop.clock import VirtualClock
from servo_loop.drive import Drive
from servo_loop.run_setup import DEFAULT_DRIVE, RunConfig, RunSetup
from spm_model import PlatformModel

from . import metrics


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
        if self.cfg.drive != DEFAULT_DRIVE:
            self.drive(realtime=False)  # a factory that refuses virtual time (--drive canopen) says so now

    def sim_drive(self) -> Drive:
        """The drive of the run: the simulated one over this setup's plant, or the ``--drive`` factory's."""
        if self.cfg.drive == DEFAULT_DRIVE:
            return make_drive(self.drive_request(realtime=False), self.disturbance, self.plant_cfg)
        return self.drive(realtime=False)

    def build(self, clock=None, **loop_changes):
        """The loop over virtual time, the simulated link and the drive; returns ``(loop, plant or None)``.

        ``loop_changes``: further ``LoopOptions`` fields (a re-arm policy, say).
        """
        drive = self.sim_drive()
        link = self._link()
        if clock is None:
            clock = link.trace.clock() if isinstance(link, SimulatedLink) and link.trace is not None \
                else VirtualClock()
        # the timing model is the experiment here: no server can be lost in virtual time, so the
        # fallback (which replaces any snapshot older than 250 ms) would only hide the staleness studied
        loop = self.build_loop(clock, link, rec.MemoryRecord(self.legs.n), drive=drive, fallback_after_ms=math.inf,
                               frozen_at_home=self.staleness.kind == "frozen",
                               **{"supervisor": self.supervisor_limits if self.use_supervisor else None,
                                  **loop_changes})
        return loop, drive.plant if isinstance(drive, SimulatedDrive) else None

    def _link(self):
        s = self.staleness
        if s.kind == "frozen":
            return NullLink()
        trace = None
        if s.kind == "trace":
            from .replay import TraceSchedule

            trace = TraceSchedule.load(s.trace_dir, self.period_s)
        return SimulatedLink(s, DynamicsComputer(self.model), seed=self.opts.seed, trace=trace)

    def applied_force(self, t) -> np.ndarray:
        """The disturbance's horizontal force on the plant's true upper body at times ``t`` (N), (len(t), 2)."""
        return applied_force_xy(self.disturbance, self.model.params, self.opts.payload_error, t)


def warm_up_kernels(setup: SimulationSetup) -> None:
    """Compile and exercise every kernel a run uses, on a throw-away 20-tick run."""
    opts = dataclasses.replace(setup.opts, duration_s=0.02, out_dir=None, plot_dir=None)
    s2 = SimulationSetup(opts, setup.model)
    loop, _ = s2.build()
    loop.warm_up()
    loop.run()


def simulate(opts: RunOptions, setup: SimulationSetup | None = None, warm: bool = True, progress=None):
    """Run one deterministic simulation; returns ``(summary, columns)``.

    ``progress(view)``: an observer (``ServoLoop.observe``) called every 10th tick with the
    ``TickView`` (a live progress line); it reads, never changes, the run.
    """
    setup = setup if setup is not None else SimulationSetup(opts)
    if warm:
        warm_up_kernels(setup)
    loop, plant = setup.build()
    if progress is not None:
        loop.observe(progress, every=10)
    loop.warm_up()
    t0 = time.perf_counter()
    stats = loop.run()
    wall = time.perf_counter() - t0
    cols = loop.record.columns()
    applied = setup.applied_force(cols["t_s"])
    summary = metrics.summarize(cols, opts.controller, loop.controller.s0_mps, setup.period_s, applied,
                                peak_force_limit_n=loop.drive.peak_force_n)
    summary.update({
        "trajectory": setup.legs.name,
        "disturbance": setup.disturbance.name,
        "staleness_model": setup.staleness.text(),
        "seed": opts.seed,
        "payload_error": opts.payload_error,
        "wall_s": wall,
        "realtime_factor": setup.duration_s / wall if wall > 0 else None,
        "deadline_misses": stats.deadline_misses,
        "reentries": loop.controller.reentries,
        "snapshots_used": stats.snapshots_used,
        "link": loop.link.counts,
        "over_travel_events": loop.drive.over_travel_events if isinstance(loop.drive, SimulatedDrive) else None,
        "compensation": opts.compensation,
        "supervisor": None if loop.supervisor is None else {**loop.supervisor.verdict.describe(),
                                                            "snapshot": loop.stop_snapshot},
        "stopped_reason": stats.stopped_reason,
        "update_us_p50": float(np.median(cols["update_us"])),
    })
    if isinstance(loop.drive, CanopenTwinDrive):  # the fieldbus twin: its timing model, and what it did
        summary["drive"] = {"name": loop.drive.name, **loop.drive.timing.as_dict(), **loop.drive.counters}
    if opts.out_dir:
        write_run_dir(Path(opts.out_dir), summary, cols, opts)
    if opts.plot_dir:
        from .plots import paper_figures

        paper_figures({opts.controller: cols}, Path(opts.plot_dir), loop.controller.s0_mps, applied)
    return summary, cols


def write_run_dir(d: Path, summary: dict, cols: dict, opts: RunOptions) -> None:
    d.mkdir(parents=True, exist_ok=True)
    (d / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    (d / "options.json").write_text(json.dumps(opts.to_dict(), indent=2) + "\n")
    np.save(d / "record.npy", np.column_stack([cols[c] for c in rec.COLUMNS]))
    (d / "record.json").write_text(json.dumps({"columns": list(rec.COLUMNS), "dtype": "<f8"}, indent=1))
    rec.write_csv(cols, d / "record.csv")
