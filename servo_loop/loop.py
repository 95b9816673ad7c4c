"""The servo loop: read drive -> take the newest snapshot -> update the controller -> write drive -> publish.

One loop for ``spm simulate`` and the real-time ``spm servo``; only three seams differ: the
clock (virtual or real), the dynamics link (simulated timing model or zenoh) and the drive
(simulated or real). Ticks run on absolute deadlines ``t0 + k * period``; a tick that wakes a
full period late or more skips the missed deadlines (it does not bunch them) and counts
them. While it waits for a deadline at least ``PREPARE_MARGIN_NS`` away, the loop names it to
the drive (``Drive.prepare``: the simulated drive integrates its plant up to it there, so the
tick's read covers only the wake-up's lateness; the record's ``prepare_us`` column shows the cost).
Integrators and filters use the measured elapsed time. Nothing is allocated per tick:
the controller, the velocity filter, the active dynamics and the record row are
preallocated, and every kernel is compiled and warmed in ``warm_up`` before the first tick.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from numba import njit

from spm_model import ParameterError

from . import record as R
from .active_dynamics import FALLBACK, INITIAL, NONE, ActiveDynamics
from .controllers import Controller
from .drive import ENABLE_TIMEOUT_S, PREPARE_MARGIN_NS, Drive, DriveState, EncoderSample, Status
from .trajectory import LegTrajectory
from .velocity import DEFAULT_CUTOFF_HZ, VelocityEstimator


@dataclass(frozen=True)
class LoopConfig:
    """Timing and policy of the loop (validated)."""

    period_s: float = 1e-3
    duration_s: float = 10.0
    velocity_cutoff_hz: float = DEFAULT_CUTOFF_HZ
    telemetry_every: int = 10  # publish telemetry every N ticks (100 Hz at 1 ms)
    stale_after_ms: float = 20.0  # a snapshot older than this is reported stale (still used)
    fallback_after_ms: float = 250.0  # older than this (or the server gone): the fallback model

    def __post_init__(self):
        if not (math.isfinite(self.period_s) and 1e-4 <= self.period_s <= 0.1):
            raise ParameterError("period_s", self.period_s, "must be between 0.0001 and 0.1 s")
        if not (math.isfinite(self.duration_s) and 0 < self.duration_s <= 86400):
            raise ParameterError("--duration", self.duration_s, "must be a number of seconds in (0, 86400]")
        if not (isinstance(self.telemetry_every, int) and self.telemetry_every >= 1):
            raise ParameterError("telemetry_every", self.telemetry_every, "must be an integer >= 1")
        if not (self.stale_after_ms > 0):
            raise ParameterError("stale_after_ms", self.stale_after_ms, "must be > 0 ms")
        if not (self.fallback_after_ms > 0):
            raise ParameterError("fallback_after_ms", self.fallback_after_ms, "must be > 0 ms")


@njit(cache=True, nogil=True)
def desired_at(t_s, period_s, L, LD, LDD, l, ld, ldd):
    """Linear interpolation of the sampled leg command at ``t_s`` (clamped to its ends)."""
    n = L.shape[0]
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
        l[j] = L[i, j] + f * (L[i + 1, j] - L[i, j])
        ld[j] = LD[i, j] + f * (LD[i + 1, j] - LD[i, j])
        ldd[j] = LDD[i, j] + f * (LDD[i + 1, j] - LDD[i, j])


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


class NullLink:
    """A dynamics link that never delivers (the servo keeps its initial dynamics)."""

    counts: dict = {}

    def start(self, now_ns: int) -> None:
        pass

    def poll(self, now_ns: int, state):
        return None

    def publish(self, state, now_ns: int) -> None:
        pass

    def close(self) -> None:
        pass


STALL_NS = 5_000_000  # a wake-up later than this is a stall (counted, listed, and its aftermath set apart)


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


class ServoLoop:
    """The loop over its seams. ``run()`` returns ``LoopStats``; the record holds the rest."""

    def __init__(self, config: LoopConfig, drive: Drive, link, clock, controller: Controller, legs: LegTrajectory,
                 record, initial_dynamics, run_id: int = 0, probe=None, telemetry=None, supervisor=None,
                 state_msg=None, hist=None, compensator=None, before_tick=None, rearm=None):
        self.cfg = config
        self.drive = drive
        self.link = link
        self.clock = clock
        self.ctl = controller
        self.legs = legs
        self.rec = record
        self.initial_dynamics = initial_dynamics  # callable(l, ld) -> (M, V, G, J, pose, twist)
        self.run_id = run_id
        self.probe = probe  # callable(row) filling truth columns (simulation only)
        self.telemetry = telemetry  # callable(loop, k) every telemetry_every ticks
        self.supervisor = supervisor
        self.hist = hist  # LoopHistograms fed every tick (real-time runs)
        self.comp = compensator  # servo_loop.compensation.Compensator, or None
        self.before_tick = before_tick  # callable(loop, k, wake): test hooks (fault injection)
        self.rearm = rearm  # servo_loop.rearm.Rearm (soak runs), or None: a breach ends the run
        self.t_offset_s = 0.0  # the command runs this far behind the clock (time lost to re-arms)
        self.vel_dt_s = 0.0  # time between the last two encoder samples
        self.last_write_status = 0
        self.period_ns = int(round(config.period_s * 1e9))
        self.n_ticks = min(legs.n, int(round(config.duration_s / config.period_s)) + 1)
        self.sample = EncoderSample()
        self.vel = VelocityEstimator(drive.metres_per_count, config.velocity_cutoff_hz)
        self.dyn = ActiveDynamics(config.stale_after_ms, config.fallback_after_ms)
        self.l_d = np.zeros(6)
        self.ld_d = np.zeros(6)
        self.ldd_d = np.zeros(6)
        self.w_hat = np.zeros(6)
        self.stats = LoopStats()
        if state_msg is None:
            from protocol.messages import ServoState

            state_msg = ServoState.empty()
        self.state = state_msg
        self.state.run_id = run_id
        self.t0_ns = 0
        self._prev_wake = None
        self._prev_sample = None
        self.stop_requested = False
        self.k = 0
        self.prepare_ns = -1  # time ``drive.prepare`` took before the coming wake-up (-1: not called)

    # ---------------------------------------------------------------- start-up and shutdown
    def warm_up(self) -> None:
        """Compile and run every kernel once on throw-away buffers (no drive I/O)."""
        L = self.legs
        desired_at(0.0, L.period_s, L.l, L.ld, L.ldd, self.l_d, self.ld_d, self.ldd_d)
        c = Controller(self.ctl.config)
        c.update(0.0, 0.0, self.l_d, self.ld_d, self.l_d, self.ld_d, self.ldd_d, self.dyn.M, self.dyn.V, self.dyn.G)
        c.update(1e-3, 1e-3, self.l_d, self.ld_d, self.l_d, self.ld_d, self.ldd_d, self.dyn.M, self.dyn.V,
                 self.dyn.G)
        v = VelocityEstimator(self.drive.metres_per_count)
        v.update(np.zeros(6, dtype=np.int64), 1e-3)
        v.update(np.ones(6, dtype=np.int64), 1e-3)
        task_space_estimate(self.dyn.J, self.dyn.M, self.w_hat, self.w_hat)
        if self.comp is not None:
            self.dyn.pose[:] = self.legs.pose[0]
            self.comp.apply(self.dyn, self.legs.l[0], self.ld_d)
        if self.supervisor is not None:
            from .supervisor import leg_checks

            z6 = np.zeros(6)
            leg_checks(np.zeros(6, dtype=np.int64), np.zeros(6, dtype=np.int64), True, z6, z6, z6, z6, z6, 1e-6,
                       1e-3, 0.0, -1.0, 1.0, 1.0, 1.0, 1.0, 1.0, np.full(6, np.nan), np.zeros(3))
        row = np.zeros(len(R.COLUMNS))
        for est in (True, False):
            pack_row(row, _LEGS0, self.l_d, self.l_d, self.l_d, self.l_d, self.l_d, self.l_d, self.l_d, _POSE_DES0,
                     self.l_d, _W_HAT0, self.dyn.J, self.dyn.M, est)

    def start(self) -> None:
        """Open and enable the drive; compute the initial dynamics at the measured start pose."""
        now = self.clock.now_ns()
        self.drive.open(now)
        self.drive.read(now, self.sample)
        M, V, G, J, pose, twist = self.initial_dynamics(self.sample.position_m, np.zeros(6))
        self.dyn.set(M, V, G, J, pose, twist, self.sample.sample_time_ns, INITIAL)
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

    def stop(self, reason: str = "end of run") -> None:
        """Disable the drive first (brakes on), then close the link and the record."""
        now = self.clock.now_ns()
        try:
            self.drive.disable(now)
        finally:
            self.drive.close(now)
            self.link.close()
            self.rec.close()
        if not self.stats.stopped_reason:
            self.stats.stopped_reason = reason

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
        while k < n and not self.stop_requested:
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
        c0 = pc()
        drive = self.drive
        sample = self.sample
        st_read = drive.read(wake, sample)
        prev_sample = self._prev_sample
        dts = 0.0 if prev_sample is None else (sample.sample_time_ns - prev_sample) * 1e-9
        self._prev_sample = sample.sample_time_ns
        self.vel_dt_s = dts
        self.vel.update(sample.counts, dts)
        state = self.state
        state.seq = k
        state.sample_time_ns = sample.sample_time_ns
        state.legs_m[:] = sample.position_m
        state.leg_rates_mps[:] = self.vel.v
        state.drive_state = int(drive.state)
        state.drive_status = int(st_read)
        c1 = pc()
        snap = self.link.poll(wake, state)
        dyn = self.dyn
        new = snap is not None
        if new:
            dyn.accept(snap, wake)
            self.stats.snapshots_used += 1
        if dyn.refresh_status(sample.sample_time_ns) == FALLBACK and dyn.status != FALLBACK:
            self._fallback()  # too old: the dynamics at the last good pose, at rest
        elif dyn.status != FALLBACK and getattr(self.link, "server_lost", False):
            self._fallback()  # the server's liveliness token went away: do not wait for the age
        c2 = pc()
        t_s = (wake - self.t0_ns) * 1e-9
        prev = self._prev_wake
        dt = 0.0 if prev is None else (wake - prev) * 1e-9
        self._prev_wake = wake
        if self.rearm is not None and self.rearm.active:
            self.rearm.step(self, t_s, wake)
        t_des = t_s - self.t_offset_s
        L = self.legs
        desired_at(t_des, L.period_s, L.l, L.ld, L.ldd, self.l_d, self.ld_d, self.ldd_d)
        ctl = self.ctl
        if self.comp is not None and dyn.status != NONE:
            M, V, G = self.comp.apply(dyn, sample.position_m, self.vel.v)
        else:
            M, V, G = dyn.M, dyn.V, dyn.G
        u = ctl.update(t_s, dt, sample.position_m, self.vel.v, self.l_d, self.ld_d, self.ldd_d, M, V, G)
        if self.supervisor is not None:
            u = self.supervisor.check(self, k, wake, u)
        c3 = pc()
        if self.clock.realtime:
            now = self.clock.now_ns()
        else:
            d = self.clock.write_delay_ns(k)
            now = wake + d if d else wake
        st_write = drive.write(u, now)
        self.last_write_status = st_write
        if st_write & _LIMITED:
            self.stats.limited_ticks += 1
        c4 = pc()
        self.link.publish(state, now)
        c5 = pc()
        self.stats.ticks += 1
        if self.hist is not None:
            self.hist.add(dt * 1e6, late * 1e-3)
        if late > STALL_NS:
            self.stats.stalls += 1
            self.stats.longest_stall_ms = max(self.stats.longest_stall_ms, late * 1e-6)
        # ---- record (off the critical path: after the write and the publish)
        row = self.rec.row()
        row[0] = t_s
        row[1] = k
        row[2] = late * 1e-3
        row[3] = dt * 1e6
        row[4] = (c1 - c0) * 1e-3
        row[5] = (c2 - c1) * 1e-3
        row[6] = (c3 - c2) * 1e-3
        row[7] = (c4 - c3) * 1e-3
        row[8] = (c5 - c4) * 1e-3
        row[9] = (c5 - c0) * 1e-3
        i = min(int(round(t_des / L.period_s)), L.n - 1)
        pack_row(row, _LEGS0, sample.position_m, self.vel.v, self.l_d, self.ld_d, ctl.s, u, ctl.phi_hat, _POSE_DES0,
                 L.pose[i], _W_HAT0, dyn.J, dyn.M, ctl.kind == 1)
        row[_SNAP_SEQ] = dyn.seq
        row[_SNAP_STATE_SEQ] = dyn.state_seq
        row[_STALE] = (sample.sample_time_ns - dyn.state_sample_time_ns) * 1e-6
        row[_DYN_STATUS] = dyn.status
        row[_DRIVE_STATE] = state.drive_state
        row[_DRIVE_STATUS] = int(st_read)
        row[_WRITE_STATUS] = int(st_write)
        row[_MISSED] = self.stats.deadline_misses
        row[_SUPERVISOR] = 0 if self.supervisor is None else self.supervisor.code
        row[_SNAP_NEW] = 1.0 if new else 0.0
        row[_SNAP_TRANSPORT] = dyn.transport_ns * 1e-3 if new else np.nan
        row[_SNAP_COMPUTE] = dyn.compute_ns * 1e-3 if new else np.nan
        row[_WAKE_NS] = wake
        row[_PREPARE] = self.prepare_ns * 1e-3 if self.prepare_ns >= 0 else np.nan
        if self.probe is not None:
            self.probe(row)
        self.rec.commit(wake)
        if self.telemetry is not None and k % self.cfg.telemetry_every == 0:
            self.telemetry(self, k)

    def _fallback(self) -> None:
        """Switch to the dynamics at the last good pose, at rest (computed by the servo's own model, once).

        Kept until a new snapshot is accepted; the record's ``dyn_status`` column shows it (4).
        """
        self.stats.fallbacks += 1
        M, V, G, J, pose, twist = self.initial_dynamics(None, None, pose=self.dyn.pose)
        self.dyn.set(M, V, G, J, pose, twist, self.dyn.state_sample_time_ns, FALLBACK)


_LIMITED = int(Status.LIMITED)
_LEGS0 = R.col("l_meas1")
assert [R.col(f"{b}1") for b in ("l_meas", "ld_meas", "l_des", "ld_des", "s", "u_cmd", "phi_hat")] == \
    list(range(_LEGS0, _LEGS0 + 42, 6)), "pack_row expects the seven leg blocks contiguous"
_POSE_DES0 = R.col("pose_des_x")
_W_HAT0 = R.col("w_hat_fx")
_SNAP_SEQ = R.col("snap_seq")
_SNAP_STATE_SEQ = R.col("snap_state_seq")
_STALE = R.col("staleness_ms")
_DYN_STATUS = R.col("dyn_status")
_DRIVE_STATE = R.col("drive_state")
_DRIVE_STATUS = R.col("drive_status")
_WRITE_STATUS = R.col("write_status")
_MISSED = R.col("missed_total")
_SUPERVISOR = R.col("supervisor")
_SNAP_NEW = R.col("snap_new")
_SNAP_TRANSPORT = R.col("snap_transport_us")
_SNAP_COMPUTE = R.col("snap_compute_us")
_WAKE_NS = R.col("wake_ns")
_PREPARE = R.col("prepare_us")
