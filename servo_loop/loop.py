"""The servo loop: every 1 ms, read the drive -> update (dynamics, controller, supervisor) -> write the drive.

One loop for ``spm simulate`` and the real-time ``spm servo``, built from its seams: the clock
(virtual or real), the drive (``servo_loop.drive.Drive``), the dynamics link
(``protocol.link.DynamicsLink``: the simulated server or zenoh), the controller, the command
trajectory and the record; everything else comes from one :class:`LoopOptions`.

A tick, as ros2_control's controller manager runs one over its claimed interfaces:

1. **read**: ``drive.read`` into the preallocated sample; leg rates from the counts;
   the servo state for the server is filled; ``link.poll`` gives the newest accepted snapshot,
   copied into the dynamics in use (or the fallback when it is too old or the server left);
2. **update**: the command at this time, the staleness compensation, the controller; the
   supervisor judges the tick (explicit inputs, a :class:`servo_loop.supervisor.Verdict`) and
   the re-arm policy says what to do (:class:`servo_loop.rearm.RearmAction`);
3. **write**: only the loop commands the drive: on a new stop verdict the holding force and
   the quick stop, then the tick's force command; then ``link.publish`` of the state.

Then the tick's row is completed (the drive's ``PlantTruth`` if it offers one), handed to the
record, and the observers get a read-only :class:`servo_loop.view.TickView`.

Ticks run on absolute deadlines ``t0 + k * period``; a tick that wakes a full period late or
more skips the missed deadlines (it does not bunch them) and counts them. While it waits for a
deadline at least ``PREPARE_MARGIN_NS`` away, the loop names it to the drive (``Drive.prepare``:
the simulated drive integrates its plant up to it there, so the tick's read covers only the
wake-up's lateness; the record's ``prepare_us`` column shows the cost). Integrators and filters
use the measured elapsed time. Nothing is allocated per tick: the controller, the velocity
filter, the dynamics in use and the tick row are preallocated, and every kernel is compiled
and warmed in ``warm_up`` before the first tick. Nothing raises through the loop: faults are
status bits, counted, and handled by the supervisor's policy.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from numba import njit

from protocol.link import DynamicsLink
from protocol.messages import ServoState
from spm_model import DynamicsData, OptionError, PlatformModel
from spm_model.argcheck import boolean, integer, one_of, real

from . import options as run_limits
from .clock import Clock
from .active_dynamics import FALLBACK, INITIAL, NONE, STATUS_NAMES, ActiveDynamics
from .compensation import MODES as COMPENSATION_MODES
from .compensation import Compensator
from .controllers import ENHANCED, Controller
from .drive import ENABLE_TIMEOUT_S, PREPARE_MARGIN_NS, Drive, DriveState, EncoderSample, Status
from .histograms import LoopHistograms
from .rearm import Rearm, RearmAction, RearmPolicy
from .record import COLUMNS, INDEX, Record, block
from .startup_dynamics import StartupDynamics
from .supervisor import Supervisor, SupervisorLimits, leg_checks, leg_checks_packed
from .trajectory import LegTrajectory
from .velocity import DEFAULT_CUTOFF_HZ, VelocityEstimator
from .view import TickView

STALL_NS = 5_000_000  # a wake-up later than this is a stall (counted, listed, and its aftermath set apart)


@dataclass(frozen=True)
class LoopOptions:
    """Everything the loop needs besides its seams; validated, frozen for a run.

    Attributes
    ----------
    model : PlatformModel or None
        The servo's own copy of the constant model (start-up and fallback dynamics, the
        compensation, the supervisor's stroke); None: the default platform.
    period_s, duration_s : float
        The tick period and the run's length (s).
    velocity_cutoff_hz : float
        The encoder-rate filter's cut-off (Hz).
    stale_after_ms, fallback_after_ms : float
        A snapshot older than the first is reported stale (still used); older than the second
        (``inf``: never), or once the server is gone, the fallback dynamics replace it.
    supervisor : SupervisorLimits or None
        The safety supervisor's limits; None: no supervisor (a few tests and benchmarks).
    rearm : RearmPolicy or None
        Re-arm after a supervisor stop (soak runs); None: a stop ends the run.
    compensation : str
        Staleness compensation: ``none``, ``velocity`` or ``pose`` (``servo_loop.compensation``).
    frozen_at_home : bool
        Start from the dynamics at home whatever the measured legs (``--staleness frozen``).
    run_id : int
        Stamped into every servo state.
    histograms : bool
        Keep period and wake-up histograms (the real-time servo's telemetry).
    """

    model: PlatformModel | None = field(default=None, compare=False, repr=False)
    period_s: float = 1e-3
    duration_s: float = 10.0
    velocity_cutoff_hz: float = DEFAULT_CUTOFF_HZ
    stale_after_ms: float = 20.0
    fallback_after_ms: float = 250.0
    supervisor: SupervisorLimits | None = field(default_factory=SupervisorLimits)
    rearm: RearmPolicy | None = None
    compensation: str = "none"
    frozen_at_home: bool = False
    run_id: int = 0
    histograms: bool = False

    def __post_init__(self):
        object.__setattr__(self, "period_s", run_limits.check("--period", self.period_s, "period_s"))
        object.__setattr__(self, "duration_s", run_limits.check("--duration", self.duration_s))
        real("velocity_cutoff_hz", self.velocity_cutoff_hz, 1.0, 5000.0, unit="Hz")
        run_limits.check("--stale-after", self.stale_after_ms, "stale_after_ms")
        run_limits.check("--fallback-after", self.fallback_after_ms, "fallback_after_ms")
        one_of("--compensation", self.compensation, COMPENSATION_MODES)
        boolean("frozen_at_home", self.frozen_at_home)
        boolean("histograms", self.histograms)
        integer("run_id", self.run_id, 0, 2 ** 64 - 1)
        if self.supervisor is not None and not isinstance(self.supervisor, SupervisorLimits):
            raise OptionError("supervisor", self.supervisor, "must be SupervisorLimits or None")
        if self.rearm is not None and not isinstance(self.rearm, RearmPolicy):
            raise OptionError("rearm", self.rearm, "must be a RearmPolicy or None")


@njit(cache=True, nogil=True)
def desired_at(t_s, period_s, l_grid, ld_grid, ldd_grid, l, ld, ldd):
    """Linear interpolation of the sampled leg command (``(n, 6)`` grids, m, m/s, m/s^2) at ``t_s`` (clamped)."""
    n = l_grid.shape[0]
    x = t_s / period_s
    if x <= 0.0:
        i = 0
        f = 0.0
    elif x >= n - 1:
        i = n - 2
        f = 1.0
    else:
        i = int(x)
        f = x - i
    for j in range(6):
        l[j] = l_grid[i, j] + f * (l_grid[i + 1, j] - l_grid[i, j])
        ld[j] = ld_grid[i, j] + f * (ld_grid[i + 1, j] - ld_grid[i, j])
        ldd[j] = ldd_grid[i, j] + f * (ldd_grid[i + 1, j] - ldd_grid[i, j])


@njit(cache=True, nogil=True)
def task_space_estimate(J, M, phi_hat, out):
    """``w_hat = J^T M Phi_hat`` (6,): the perturbation estimate seen as a wrench at the centroid."""
    for a in range(6):
        s = 0.0
        for i in range(6):
            mp = 0.0
            for k in range(6):
                mp += M[i, k] * phi_hat[k]
            s += J[i, a] * mp
        out[a] = s


@njit(cache=True, nogil=True)
def pack_row(row, legs0, l, ld, l_d, ld_d, s, u, phi, pose0, pose_des, w0, J, M, estimate):
    """Copy the seven leg blocks (contiguous from ``legs0``), the desired pose and ``w_hat`` into a record row."""
    for j in range(6):
        row[legs0 + j] = l[j]
        row[legs0 + 6 + j] = ld[j]
        row[legs0 + 12 + j] = l_d[j]
        row[legs0 + 18 + j] = ld_d[j]
        row[legs0 + 24 + j] = s[j]
        row[legs0 + 30 + j] = u[j]
        row[legs0 + 36 + j] = phi[j]
        row[pose0 + j] = pose_des[j]
    if estimate:
        task_space_estimate(J, M, phi, row[w0:w0 + 6])
    else:
        for j in range(6):
            row[w0 + j] = 0.0


@njit(cache=True, nogil=True)
def pack_tick_row(row, t_s, k, late_ns, dt_s, c0, c1, c2, c3, c4, c5, legs0, l, ld, l_d, ld_d, s, u, phi, pose0,
                  pose_des, w0, J, M, estimate, ids, age_ms, dyn_status, drive_state, st_read, st_write, misses,
                  reason, new, wake, pns):
    """The tick's row but for the truth and the CPU times, in one call.

    The first ten columns (time, index, lateness, period, stage times from ``perf_counter_ns``
    stamps ``c0..c5``), ``pack_row``'s blocks, then the snapshot and status columns from
    ``snap_seq`` to ``prepare_us``: ``ids`` is ``ActiveDynamics.row_ids`` (snapshot seq, state
    seq, transport and compute us, as floats), ``age_ms`` the staleness, the transport and
    compute times only on a ``new`` snapshot (NaN otherwise), ``pns`` the prepare time in ns
    (negative: not called, NaN).
    """
    row[0] = t_s
    row[1] = k
    row[2] = late_ns * 1e-3
    row[3] = dt_s * 1e6
    row[4] = (c1 - c0) * 1e-3
    row[5] = (c2 - c1) * 1e-3
    row[6] = (c3 - c2) * 1e-3
    row[7] = (c4 - c3) * 1e-3
    row[8] = (c5 - c4) * 1e-3
    row[9] = (c5 - c0) * 1e-3
    pack_row(row, legs0, l, ld, l_d, ld_d, s, u, phi, pose0, pose_des, w0, J, M, estimate)
    row[_SNAP_SEQ] = ids[0]
    row[_SNAP_SEQ + 1] = ids[1]
    row[_SNAP_SEQ + 2] = age_ms
    row[_SNAP_SEQ + 3] = dyn_status
    row[_SNAP_SEQ + 4] = drive_state
    row[_SNAP_SEQ + 5] = st_read
    row[_SNAP_SEQ + 6] = st_write
    row[_SNAP_SEQ + 7] = misses
    row[_SNAP_SEQ + 8] = reason
    row[_SNAP_SEQ + 9] = 1.0 if new else 0.0
    row[_SNAP_SEQ + 10] = ids[2] if new else np.nan
    row[_SNAP_SEQ + 11] = ids[3] if new else np.nan
    row[_SNAP_SEQ + 12] = wake
    row[_SNAP_SEQ + 13] = pns * 1e-3 if pns >= 0 else np.nan


@dataclass
class LoopStats:
    ticks: int = 0
    deadline_misses: int = 0  # deadlines of the run skipped because a tick woke a full period late or more
    end_late_ns: int = 0  # how late the wake-up was that came after the run's last deadline (0: it ended on a tick)
    overruns: int = 0  # ticks whose work ended after the next deadline
    limited_ticks: int = 0
    stalls: int = 0  # wake-ups more than STALL_NS late
    longest_stall_ms: float = 0.0
    snapshots_used: int = 0
    fallbacks: int = 0
    stopped_reason: str = ""
    observer_errors: int = 0  # exceptions raised by observers (telemetry, run control), caught and counted
    first_observer_error: str = ""


Observer = Callable[[TickView], None]


class ServoLoop:
    """The loop over its seams; ``run()`` returns ``LoopStats``, the record holds the rest.

    Parameters
    ----------
    clock : Clock
        ``now_ns()``, ``sleep_until(deadline_ns) -> wake_ns``, ``write_time_ns`` (``servo_loop.clock``).
    drive : Drive
        The six axes (``servo_loop.drive``).
    link : DynamicsLink
        The dynamics server (``protocol.link``).
    controller : Controller
        The control law with its preallocated state (``servo_loop.controllers``).
    trajectory : LegTrajectory
        The command, sampled on the servo grid (``servo_loop.trajectory.sample_legs``).
    record : Record
        Where each tick's row goes (``servo_loop.record``).
    options : LoopOptions
    """

    def __init__(self, clock, drive: Drive, link: DynamicsLink, controller: Controller, trajectory: LegTrajectory,
                 record: Record, options: LoopOptions | None = None):
        opts = options if options is not None else LoopOptions()
        if not isinstance(link, DynamicsLink):
            raise OptionError("link", type(link).__name__, "must implement protocol.link.DynamicsLink")
        if not isinstance(drive, Drive):
            raise OptionError("drive", type(drive).__name__, "must implement servo_loop.drive.Drive")
        if not isinstance(clock, Clock):
            raise OptionError("clock", type(clock).__name__, "must implement servo_loop.clock.Clock")
        self.options = opts
        self.clock = clock
        self.drive = drive
        self.link = link
        self.controller = controller
        self.trajectory = trajectory
        self.record = record
        model = opts.model if opts.model is not None else PlatformModel()
        self.model = model
        g = model.params.geometry
        self.supervisor = None if opts.supervisor is None else \
            Supervisor(opts.supervisor, (g.stroke_min_m, g.stroke_max_m), opts.period_s)
        self.rearm = None if opts.rearm is None else Rearm(opts.rearm)
        self.compensator = None if opts.compensation == "none" else \
            Compensator(opts.compensation, model.vector, model.gravity)
        self.startup = StartupDynamics(model, frozen_at_home=opts.frozen_at_home)
        self._own = DynamicsData()  # start-up and fallback terms, computed by the servo's own model
        self.period_ns = int(round(opts.period_s * 1e9))
        self.n_ticks = min(trajectory.n, int(round(opts.duration_s / opts.period_s)) + 1)
        self.sample = EncoderSample()
        self.vel = VelocityEstimator(drive.metres_per_count, opts.velocity_cutoff_hz)
        self.active = ActiveDynamics(opts.stale_after_ms, opts.fallback_after_ms)
        self.l_d = np.zeros(6)
        self.ld_d = np.zeros(6)
        self.ldd_d = np.zeros(6)
        self.stats = LoopStats()
        self.hist = LoopHistograms() if opts.histograms else None
        self.state = ServoState.empty()
        self.state.run_id = opts.run_id
        self.truth = drive.truth()
        self.row = np.full(len(COLUMNS), np.nan)
        self._truth_pose = self.row[block("pose_true")]
        self._truth_legs = self.row[block("l_true")]
        self._truth_dist = self.row[block("dist_")]
        self.view = TickView(self.row, self.stats, None if self.supervisor is None else self.supervisor.verdict,
                             self.active.data.pose, self.hist, controller.name, controller.s0_mps, opts.run_id,
                             opts.period_s)
        self._observers: list[tuple[int, Observer]] = []
        self.before_tick: Callable | None = None  # tests only: ``fn(loop, k, wake_ns)`` (fault injection)
        self.t_offset_s = 0.0  # the command runs this far behind the clock (time lost to re-arms)
        self.vel_dt_s = 0.0  # time between the last two encoder samples
        self.last_write_status = 0
        self.t0_ns = 0
        self._prev_wake = None
        self._prev_sample = None
        self._stop_reason: str | None = None
        self.stop_snapshot: dict | None = None  # the dynamics in use at a supervisor stop (seq, server id, age)
        self.k = 0
        self.prepare_ns = -1  # time ``drive.prepare`` took before the coming wake-up (-1: not called)
        # the tick's CPU time per stage (the record's *_cpu_us), measured on real time only: each reading of
        # the thread's CPU clock is a system call (~0.5 us here), and in virtual time wall time means nothing
        self._cpu_clock = time.thread_time_ns if clock.realtime else None

    # ---------------------------------------------------------------- observers and stopping
    def observe(self, fn: Observer, every: int = 1) -> None:
        """Call ``fn(view)`` after every ``every``-th tick (deadline index a multiple of it), after the record.

        An exception from ``fn`` is caught and counted (``LoopStats.observer_errors``), never raised
        through the loop.
        """
        integer("every", every, 1)
        self._observers.append((every, fn))

    def request_stop(self, reason: str) -> None:
        """End the run at the next tick, cleanly (signals, run control, a monitor's Ctrl-C); safe from a handler."""
        if self._stop_reason is None:
            self._stop_reason = str(reason)

    @property
    def stop_requested(self) -> bool:
        return self._stop_reason is not None

    @property
    def stop_reason(self) -> str | None:
        """Why ``request_stop`` was called (None if it was not)."""
        return self._stop_reason

    # ---------------------------------------------------------------- start-up and shutdown
    def warm_up(self) -> None:
        """Compile and run every kernel once on throw-away buffers (no drive I/O)."""
        traj = self.trajectory
        desired_at(0.0, traj.period_s, traj.l, traj.ld, traj.ldd, self.l_d, self.ld_d, self.ldd_d)
        d = self.active.data
        c = Controller(self.controller.config)
        c.update(0.0, 0.0, self.l_d, self.ld_d, self.l_d, self.ld_d, self.ldd_d, d.M, d.V, d.G)
        c.update(1e-3, 1e-3, self.l_d, self.ld_d, self.l_d, self.ld_d, self.ldd_d, d.M, d.V, d.G)
        v = VelocityEstimator(self.drive.metres_per_count)
        v.update(np.zeros(6, dtype=np.int64), 1e-3)
        v.update(np.ones(6, dtype=np.int64), 1e-3)
        w = np.zeros(6)
        task_space_estimate(d.J, d.M, w, w)
        if self.compensator is not None:
            scratch = DynamicsData()
            scratch.pose[:] = traj.pose[0]
            self.compensator.apply(scratch, traj.l[0], self.ld_d)
        if self.supervisor is not None:
            z6 = np.zeros(6)
            leg_checks(np.zeros(6, dtype=np.int64), np.zeros(6, dtype=np.int64), True, z6, z6, z6, z6, z6, 1e-6,
                       1e-3, 0.0, -1.0, 1.0, 1.0, 1.0, 1.0, 1.0, np.full(6, np.nan), np.zeros(3))
            leg_checks_packed(np.zeros(6, dtype=np.int64), np.zeros(6, dtype=np.int64), True, z6, z6, z6, z6, 1e-6,
                              1e-3, 0.0, self.supervisor._limits.copy(), np.full(6, np.nan), np.zeros(3))
        row = np.zeros(len(COLUMNS))
        for est in (True, False):
            pack_tick_row(row, 0.0, 0, 0, 0.0, 0, 0, 0, 0, 0, 0, _LEGS0, self.l_d, self.l_d, self.l_d, self.l_d,
                          self.l_d, self.l_d, self.l_d, _POSE_DES0, self.l_d, _W_HAT0, d.J, d.M, est,
                          np.zeros(4), 0.0, 0, 0, 0, 0, 0, 0, est, 0, -1 if est else 0)
        self.startup.at_start(DynamicsData(), traj.l[0])
        self.drive.warm_up()

    def start(self) -> None:
        """Open and enable the drive; compute the initial dynamics at the measured start pose."""
        now = self.clock.now_ns()
        self.drive.open(now)
        self.drive.read(now, self.sample)
        self.active.use(self.startup.at_start(self._own, self.sample.position_m), self.sample.sample_time_ns, INITIAL)
        self.link.start(now)
        st = self.drive.enable(now)
        deadline = now + int(ENABLE_TIMEOUT_S * 1e9)
        while not st & Status.REFUSED and self.drive.state != DriveState.OPERATION_ENABLED:
            if self.clock.now_ns() >= deadline:  # a real drive's statusword follows its controlword
                break
            self.clock.sleep_until(self.clock.now_ns() + self.period_ns)
            st |= self.drive.read(self.clock.now_ns(), self.sample)
        if st & Status.REFUSED or self.drive.state != DriveState.OPERATION_ENABLED:
            raise RuntimeError(f"drive {self.drive.name} did not enable (state {self.drive.state.name}, "
                               f"status {int(st)})")
        self.t0_ns = self.clock.now_ns() + self.period_ns
        self.view.t0_ns = self.t0_ns

    def stop(self, reason: str = "end of run") -> None:
        """Disable the drive first (brakes on), then close it (the loop opened it); flush the record.

        The link and the record belong to whoever made them (they close them); the record is
        closed here too (it is idempotent) so that it is complete when ``run`` returns.
        """
        now = self.clock.now_ns()
        try:
            self.drive.disable(now)
        finally:
            self.drive.close(now)
            self.record.close()
        if not self.stats.stopped_reason:
            self.stats.stopped_reason = self._stop_reason or reason

    # ---------------------------------------------------------------- the loop
    def run(self) -> LoopStats:
        self.start()
        try:
            self._loop()
        finally:
            self.stop()
        return self.stats

    def _loop(self) -> None:
        P = self.period_ns
        k = 0
        n = self.n_ticks
        clock = self.clock
        drive = self.drive
        pc = time.perf_counter_ns
        while k < n and self._stop_reason is None:
            deadline = self.t0_ns + k * P
            if deadline - clock.now_ns() > PREPARE_MARGIN_NS:
                p0 = pc()
                drive.prepare(deadline)  # the drive's own work for the coming sample, while the loop waits
                self.prepare_ns = pc() - p0
            else:
                self.prepare_ns = -1
            wake = clock.sleep_until(deadline)
            late = wake - deadline  # the wake-up latency against the deadline the loop slept for
            if late >= P:
                skipped = min(late // P, n - k)  # only the run's own deadlines are missed
                k += skipped
                self.stats.deadline_misses += skipped
                if k >= n:
                    # woke after the run's end: no tick follows, so only here is this stall known
                    self.stats.end_late_ns = late
                    break
            self.tick(k, wake, late)
            k += 1
            if clock.now_ns() > self.t0_ns + k * P:
                self.stats.overruns += 1
        self.k = k

    def tick(self, k: int, wake: int, late: int) -> None:
        """One tick at deadline index ``k`` woken at ``wake`` (ns), ``late`` ns after its intended deadline."""
        if self.before_tick is not None:
            self.before_tick(self, k, wake)
        pc = time.perf_counter_ns
        cpu = self._cpu_clock
        if cpu is not None:
            u0 = cpu()
        c0 = pc()
        # ---- read
        drive = self.drive
        sample = self.sample
        st_read = drive.read(wake, sample)
        prev_sample = self._prev_sample
        dts = 0.0 if prev_sample is None else (sample.sample_time_ns - prev_sample) * 1e-9
        self._prev_sample = sample.sample_time_ns
        self.vel_dt_s = dts
        state = self.state
        rates = self.vel.update_into(sample.counts, dts, sample.position_m, state.legs_m, state.leg_rates_mps)
        state.seq = k
        state.sample_time_ns = sample.sample_time_ns
        state.drive_state = int(drive.state)
        state.drive_status = int(st_read)
        c1 = pc()
        link = self.link
        snap = link.poll(wake, state)
        active = self.active
        new = snap is not None
        if new:
            active.accept(snap, wake)
            self.stats.snapshots_used += 1
        if active.refresh_status(sample.sample_time_ns) == FALLBACK and active.status != FALLBACK:
            self._fallback()  # too old: the dynamics at the last good pose, at rest
        elif active.status != FALLBACK and link.server_lost:
            self._fallback()  # the server's liveliness token went away: do not wait for the age
        c2 = pc()
        if cpu is not None:
            u2 = cpu()
        # ---- update
        t_s = (wake - self.t0_ns) * 1e-9
        prev = self._prev_wake
        dt = 0.0 if prev is None else (wake - prev) * 1e-9
        self._prev_wake = wake
        if self.rearm is not None and self.rearm.active:
            self._rearm_step(t_s, wake)
        t_des = t_s - self.t_offset_s
        traj = self.trajectory
        l_d, ld_d, ldd_d = self.l_d, self.ld_d, self.ldd_d
        desired_at(t_des, traj.period_s, traj.l, traj.ld, traj.ldd, l_d, ld_d, ldd_d)
        ctl = self.controller
        terms = self.compensator.apply(active.data, sample.position_m, rates) \
            if self.compensator is not None and active.status != NONE else active.data
        u = ctl.update(t_s, dt, sample.position_m, rates, l_d, ld_d, ldd_d, terms.M, terms.V, terms.G)
        sup = self.supervisor
        age_ms = (sample.sample_time_ns - active.state_sample_time_ns) * 1e-6  # the staleness of the terms in use
        if sup is not None:
            if sup.verdict.stop:
                self._after_stop(t_s)
            else:
                v = sup.check(t_s, sample.counts, sample.position_m, rates, l_d, ld_d, u, dts,
                              drive.state, drive.fault_code, self.last_write_status, age_ms, self.stats.deadline_misses,
                              drive.metres_per_count, active.data.G)
                if v.new:
                    self._note_stop_snapshot(sample.sample_time_ns)
                if v.new and drive.state == DriveState.OPERATION_ENABLED:
                    # hand the drive a sane holding force first (the gravity load of the dynamics in use):
                    # its quick-stop loop starts from the last command, which may be the faulty one
                    drive.write(v.hold_force_n, wake)
                    drive.quick_stop(wake)
        c3 = pc()
        if cpu is not None:
            u3 = cpu()
        # ---- write
        now = self.clock.write_time_ns(k, wake)
        st_write = drive.write(u, now)
        self.last_write_status = st_write
        stats = self.stats
        if st_write & _LIMITED:
            stats.limited_ticks += 1
        c4 = pc()
        link.publish(state, now)
        c5 = pc()
        if cpu is not None:
            u5 = cpu()
        # ---- account and record (off the critical path: after the write and the publish)
        stats.ticks += 1
        if self.hist is not None:
            self.hist.add(dt * 1e6, late * 1e-3)
        if late > STALL_NS:
            stats.stalls += 1
            stats.longest_stall_ms = max(stats.longest_stall_ms, late * 1e-6)
        row = self.row
        i = min(int(round(t_des / traj.period_s)), traj.n - 1)
        d = active.data
        pack_tick_row(row, t_s, k, late, dt, c0, c1, c2, c3, c4, c5, _LEGS0, sample.position_m, rates, l_d, ld_d,
                      ctl.s, u, ctl.phi_hat, _POSE_DES0, traj.pose[i], _W_HAT0, d.J, d.M, ctl.kind == ENHANCED,
                      active.row_ids, age_ms, active.status, state.drive_state, int(st_read), int(st_write),
                      stats.deadline_misses, 0 if sup is None else int(sup.verdict.reason), new, wake,
                      self.prepare_ns)
        if cpu is not None:
            row[_CPU0:_CPU0 + 3] = ((u2 - u0) * 1e-3, (u3 - u2) * 1e-3, (u5 - u0) * 1e-3)
        if self.truth is not None:
            self.truth.fill(self._truth_pose, self._truth_legs, self._truth_dist)
        self.record.append(row, wake)
        for every, fn in self._observers:
            if k % every == 0:
                try:
                    fn(self.view)
                except Exception as e:  # noqa: BLE001 -- an observer is code outside the loop: counted, never raised
                    stats.observer_errors += 1
                    if not stats.first_observer_error:
                        stats.first_observer_error = f"{type(e).__name__}: {e}"

    # ---------------------------------------------------------------- what the verdicts ask for
    def _note_stop_snapshot(self, sample_time_ns: int) -> None:
        """Which dynamics were in use when the supervisor stopped the platform (a forged model shows as such)."""
        a = self.active
        self.stop_snapshot = {"seq": a.seq if a.seq >= 0 else None, "server_id": a.server_id or None, "status": STATUS_NAMES.get(a.status, "none"),
                              "age_ms": (sample_time_ns - a.state_sample_time_ns) * 1e-6}

    def _after_stop(self, t_s: float) -> None:
        """A stop was acted on: once the drive is disabled, end the run, or hand it to the re-arm policy."""
        if self.drive.state not in (DriveState.SWITCH_ON_DISABLED, DriveState.FAULT):
            return
        rearm = self.rearm
        if rearm is not None and rearm.active:
            return  # holding or enabling again
        verdict = self.supervisor.verdict
        if rearm is not None and rearm.allowed():
            rearm.begin(t_s, verdict.t_s, verdict.describe())
            return
        self._end(f"supervisor: {verdict.text}")

    def _rearm_step(self, t_s: float, wake: int) -> None:
        drive = self.drive
        action = self.rearm.step(t_s, drive.state)
        if action == RearmAction.ENABLE:
            if drive.state == DriveState.FAULT:
                drive.fault_reset(wake)
            st = drive.enable(wake)
            if st & Status.REFUSED and drive.state == DriveState.FAULT:
                action = self.rearm.refused()
        elif action == RearmAction.RESUME:
            self.t_offset_s += self.rearm.time_lost_s  # resume the command where the platform was stopped
            self.controller.reset()
            self.supervisor.reset(self.stats.deadline_misses)
        if action == RearmAction.GIVE_UP:
            self._end(self.rearm.reason)

    def _end(self, reason: str) -> None:
        self.request_stop(reason)
        self.stats.stopped_reason = reason

    def _fallback(self) -> None:
        """Switch to the dynamics at the last good pose, at rest (computed by the servo's own model, once).

        Kept until a new snapshot is accepted; the record's ``dyn_status`` column shows it (4).
        """
        self.stats.fallbacks += 1
        a = self.active
        a.use(self.startup.at_pose(self._own, a.data.pose), a.state_sample_time_ns, FALLBACK)


_LIMITED = int(Status.LIMITED)
_LEGS0 = INDEX["l_meas1"]
assert [INDEX[f"{b}1"] for b in ("l_meas", "ld_meas", "l_des", "ld_des", "s", "u_cmd", "phi_hat")] == \
    list(range(_LEGS0, _LEGS0 + 42, 6)), "pack_row expects the seven leg blocks contiguous"
_POSE_DES0 = INDEX["pose_des_x"]
_W_HAT0 = INDEX["w_hat_fx"]
_SNAP_SEQ = INDEX["snap_seq"]
_SNAP_STATE_SEQ = INDEX["snap_state_seq"]
_STALE = INDEX["staleness_ms"]
_DYN_STATUS = INDEX["dyn_status"]
_DRIVE_STATE = INDEX["drive_state"]
_DRIVE_STATUS = INDEX["drive_status"]
_WRITE_STATUS = INDEX["write_status"]
_MISSED = INDEX["missed_total"]
_SUPERVISOR = INDEX["supervisor"]
_SNAP_NEW = INDEX["snap_new"]
_SNAP_TRANSPORT = INDEX["snap_transport_us"]
_SNAP_COMPUTE = INDEX["snap_compute_us"]
_WAKE_NS = INDEX["wake_ns"]
_PREPARE = INDEX["prepare_us"]
_TAIL_END = _PREPARE + 1
assert [INDEX[c] for c in ("snap_seq", "snap_state_seq", "staleness_ms", "dyn_status", "drive_state", "drive_status",
                            "write_status", "missed_total", "supervisor", "snap_new", "snap_transport_us",
                            "snap_compute_us", "wake_ns", "prepare_us")] == list(range(_SNAP_SEQ, _TAIL_END)), \
    "tick writes these columns as one slice"
_CPU0 = INDEX["read_cpu_us"]
assert [INDEX[c] for c in ("read_cpu_us", "update_cpu_us", "tick_cpu_us")] == list(range(_CPU0, _CPU0 + 3))
_NAN = math.nan
assert [INDEX[c] for c in ("t_s", "tick", "wake_late_us", "dt_us", "read_us", "poll_us", "update_us", "write_us",
                            "publish_us", "compute_us")] == list(range(10)), "tick writes the first ten columns by index"
