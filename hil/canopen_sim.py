"""``--drive canopen-sim``: the deterministic twin of the CANopen drive's timing, over virtual time.

The simulated drive (the HIL plant, its disturbance, the DAC, the end stops) behind the timing
of ``--drive canopen`` (``servo_loop.fieldbus.canopen_drive``), so that ``spm simulate``, its
sweeps and latency experiments include the fieldbus:

* the SYNC goes out in ``prepare`` (the loop's wait), ``sync_after_write_us`` after the tick's
  write (in virtual time a tick's work takes no time, so this is the real tick's remaining
  work: the publish, the record, the observers); a caller that never prepares gets a SYNC
  from each read instead, for the next read, as the master does;
* the node handles the SYNC ``sync_to_node_us`` after it was sent: it latches the encoders
  there and applies the torques written before the SYNC (target torque in per mille of the
  rated force, then the drive's DAC), so a command acts from that instant;
* the TPDO set is back at the master ``tpdo_back_us`` after the SYNC; a read before that finds
  nothing new (``STALE_SAMPLE``) and gets the previous sample again;
* the sample's time is the SYNC's send time, on the servo's clock, as the master stamps it.

So the sample age at ``read`` is the read time minus the SYNC's send time (about a period less
the tick's work) and the command-to-effect time is ``sync_after_write_us + sync_to_node_us``.
The defaults are the delays measured between the master and the drive node (their p50, 16
December 2026, ``docs/writing_a_drive.md`` section 6); each is a ``--drive-option``. State-machine
commands act at once on the plant (the real master waits a few SYNC cycles for the statusword;
virtual time cannot wait). Deterministic: the same options give the same run, bit for bit.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from servo_loop.drive import (N_AXES, Drive, DriveCommand, DriveRequest, DriveState, EncoderSample, FaultCode,
                              PlantTruth, Status)
from servo_loop.fieldbus import mapping as M
from servo_loop.fieldbus.canopen_drive import FALLBACK_AFTER_READS, LATE_SYNC_NS, clip_to_permille
from spm_model import OptionError

from .factory import make_drive as make_simulated
from .sim_drive import SimulatedDrive

S = DriveState
_STATE_BITS = {st: 0 for st in DriveState}
_STATE_BITS[S.FAULT] = _STATE_BITS[S.FAULT_REACTION_ACTIVE] = int(Status.FAULT)
_STATE_BITS[S.QUICK_STOP_ACTIVE] = int(Status.QUICK_STOP)
_STALE, _COMM, _NOT_ENABLED, _BAD, _NON_FINITE, _LIMITED = (
    int(Status.STALE_SAMPLE), int(Status.COMM_ERROR), int(Status.NOT_ENABLED), int(Status.BAD_COMMAND),
    int(Status.NON_FINITE), int(Status.LIMITED))
_EVENTS = 4  # SYNCs in flight at once (a prepare's and a read's fallback, at most, in practice)

#: The twin's settings (``--drive-option KEY=VALUE``), their defaults and what they mean.
OPTIONS = {
    # defaults: the p50s of two 10 s spm launch --drive canopen runs (2026-12-16, load average 2.9-3.2,
    # drive.twin_timing_us of their summaries: 140/131, 8.8/9.1, 386/386 us)
    "sync_after_write_us": (140.0, "the SYNC goes out this long after the tick's write (us)"),
    "sync_to_node_us": (9.0, "SYNC sent -> the node latches the encoders and applies the torques (us)"),
    "tpdo_back_us": (390.0, "SYNC sent -> the TPDO set complete at the master (us)"),
    "bitrate": (1_000_000, "bit rate (bit/s) whose bus load is checked, as --drive canopen does"),
    "heartbeat_ms": (10, "heartbeat period of node and master (ms), for the bus load"),
}


class TwinTiming:
    """The twin's delays (ns), validated from ``--drive-option`` strings."""

    def __init__(self, options, period_ns: int):
        unknown = sorted(set(options) - set(OPTIONS))
        if unknown:
            raise OptionError("--drive-option", unknown[0], f"is not a setting of canopen-sim; allowed: "
                                                            f"{', '.join(OPTIONS)}")
        vals = {}
        for key in ("sync_after_write_us", "sync_to_node_us", "tpdo_back_us"):
            raw = options.get(key, OPTIONS[key][0])
            try:
                v = float(str(raw))
            except ValueError:
                v = math.nan
            if not (math.isfinite(v) and 0.0 <= v <= 0.9 * period_ns * 1e-3):
                raise OptionError(f"--drive-option {key}", raw, f"must be a number of microseconds in "
                                                                f"[0, {0.9 * period_ns * 1e-3:g}] (90% of the period)")
            vals[key] = int(round(v * 1000))
        if vals["tpdo_back_us"] < vals["sync_to_node_us"]:
            raise OptionError("--drive-option tpdo_back_us", options.get("tpdo_back_us", OPTIONS["tpdo_back_us"][0]),
                              f"must be at least sync_to_node_us ({vals['sync_to_node_us'] / 1000:g}): the TPDOs "
                              "answer the SYNC")
        ints = {}
        for key, lo, hi in (("bitrate", 10_000, 1_000_000), ("heartbeat_ms", 1, 1000)):
            raw = options.get(key, OPTIONS[key][0])
            try:
                ints[key] = int(str(raw), 0)
            except ValueError:
                raise OptionError(f"--drive-option {key}", raw, f"must be an integer in [{lo}, {hi}]") from None
            if not lo <= ints[key] <= hi or (key == "bitrate" and ints[key] not in _BITRATES):
                raise OptionError(f"--drive-option {key}", raw,
                                  f"must be {'a CiA 301 bit rate in bit/s' if key == 'bitrate' else 'an integer'} in "
                                  f"[{lo}, {hi}]")
        self.sync_after_write_ns = vals["sync_after_write_us"]
        self.sync_to_node_ns = vals["sync_to_node_us"]
        self.tpdo_back_ns = vals["tpdo_back_us"]
        self.period_ns = int(period_ns)
        self.budget = M.check_budget(
            M.layout_budget(ints["bitrate"], period_ns * 1e-9, heartbeat_s=ints["heartbeat_ms"] * 1e-3),
            name="--drive-option", value=f"bitrate={ints['bitrate']} heartbeat_ms={ints['heartbeat_ms']} "
                                         f"(servo period {period_ns / 1000:g} us)")

    def as_dict(self) -> dict:
        return {"sync_after_write_us": self.sync_after_write_ns / 1000, "sync_to_node_us": self.sync_to_node_ns / 1000,
                "tpdo_back_us": self.tpdo_back_ns / 1000, **self.budget.as_dict()}


_BITRATES = (10_000, 20_000, 50_000, 125_000, 250_000, 500_000, 800_000, 1_000_000)


class TwinTruth(PlantTruth):
    """The plant's truth latched with the sample the twin's last read returned (at the node's SYNC)."""

    def __init__(self, drive: "CanopenTwinDrive"):
        self._d = drive

    def fill(self, pose_out: np.ndarray, legs_out: np.ndarray, disturbance_out: np.ndarray) -> bool:
        i = self._d._returned_slot
        if i < 0:
            return False
        d = self._d
        pose_out[:] = d._ev_pose[i]
        legs_out[:] = d._ev_legs[i]
        disturbance_out[:] = d._ev_dist[i]
        return True


class CanopenTwinDrive(Drive):
    """The simulated drive behind the CANopen drive's SYNC and PDO timing (see the module's docstring)."""

    name = "canopen-sim"

    def __init__(self, inner: SimulatedDrive, timing: TwinTiming):
        self.inner = inner
        self.timing = timing
        self.metres_per_count = inner.metres_per_count
        self.counts_offset_m = inner.counts_offset_m
        self.peak_force_n = inner.peak_force_n
        act = inner.plant.nominal.actuator
        self._rated_n = float(act.rated_force_n)
        self._per_newton = 1000.0 / self._rated_n
        self.period_ns = timing.period_ns
        self._opened = False
        self._pending = np.zeros(N_AXES)  # the last valid write (N, after the per-mille scaling)
        self._has_pending = False
        self._permille = np.zeros(N_AXES, dtype=np.int64)
        # SYNC events: send time, when the TPDOs are back, the latched counts/positions/truth
        self._ev_sync = np.zeros(_EVENTS, dtype=np.int64)
        self._ev_avail = np.zeros(_EVENTS, dtype=np.int64)
        self._ev_counts = np.zeros((_EVENTS, N_AXES), dtype=np.int64)
        self._ev_pos = np.zeros((_EVENTS, N_AXES))
        self._ev_pose = np.zeros((_EVENTS, 6))
        self._ev_legs = np.zeros((_EVENTS, 6))
        self._ev_dist = np.zeros((_EVENTS, 9))
        self._n_sync = 0  # SYNCs sent
        self._returned = 0  # the SYNC number of the last sample a read returned (1-based; 0: none)
        self._returned_slot = -1
        self._seq_at_last_read = 0
        self._reads_since_prepare = FALLBACK_AFTER_READS + 1
        self._on_grid = False
        self._sync_deadline = -1
        self._t_last = None  # the latest time any call named (the SYNC of a prepare follows the tick's write)
        self._latch = EncoderSample()
        self._truth = TwinTruth(self)
        self.counters = {"syncs": 0, "fallback_syncs": 0, "late_syncs": 0, "stale_reads": 0}

    # ---------------------------------------------------------------- the SYNC and its answer
    def _sync(self, t_sync: int) -> None:
        """The master sends a SYNC at ``t_sync``: the node latches and applies at ``t_sync + sync_to_node``."""
        tm = self.timing
        t_node = t_sync + tm.sync_to_node_ns
        inner = self.inner
        inner.read(t_node, self._latch)  # the plant up to the node's SYNC, under the command acting until then
        if self._has_pending and inner.state == S.OPERATION_ENABLED:
            inner.write(self._pending, t_node)  # the torques written before this SYNC act from here
        self._has_pending = False  # a torque acts at one SYNC; the node holds it until the next RPDOs
        n = self._n_sync + 1
        i = n % _EVENTS
        self._ev_sync[i] = t_sync
        self._ev_avail[i] = t_sync + tm.tpdo_back_ns
        self._ev_counts[i] = self._latch.counts
        self._ev_pos[i] = self._latch.position_m
        self._ev_pose[i] = inner.plant.pose
        self._ev_legs[i] = inner.true_lengths
        self._ev_dist[i] = inner.plant.dist
        self._n_sync = n
        self.counters["syncs"] += 1

    def _seen(self, now_ns: int) -> None:
        if self._t_last is None or now_ns > self._t_last:
            self._t_last = now_ns

    # ---------------------------------------------------------------- the contract
    def open(self, now_ns: int) -> Status:
        st = self.inner.open(now_ns)
        self._seen(now_ns)
        self._has_pending = False
        self._sync(now_ns)
        self._ev_avail[self._n_sync % _EVENTS] = now_ns  # open waits for the first TPDOs, as the master does
        self._opened = True
        self._sync_deadline = -1
        self._seq_at_last_read = self._n_sync
        return st

    def close(self, now_ns: int) -> None:
        self._seen(now_ns)
        self.inner.close(now_ns)
        self._has_pending = False
        self._opened = False

    def prepare(self, sample_ns: int) -> None:
        """The SYNC for the read at ``sample_ns``, ``sync_after_write_us`` after the tick's work."""
        self._reads_since_prepare = 0
        if not self._opened or sample_ns <= self._sync_deadline or self._t_last is None:
            return
        self._on_grid = self._sync_deadline > 0 and (sample_ns - self._sync_deadline) % self.period_ns == 0
        # never two SYNCs within a quarter period (the master's rule): in virtual time, where commands
        # take no time, the SYNC then goes out as soon as the rule allows, if that is before the deadline
        # the loop waits for ``sample_ns`` once the previous deadline has passed: the SYNC follows the later of
        # that deadline and the tick's last call (its write) by the rest of the tick's work
        t_work = max(self._t_last, sample_ns - self.period_ns)
        t = max(t_work + self.timing.sync_after_write_ns,
                int(self._ev_sync[self._n_sync % _EVENTS]) + self.period_ns // 4)
        if t > sample_ns:
            return
        self._sync_deadline = sample_ns
        self._sync(t)

    def read(self, now_ns: int, sample: EncoderSample) -> int:
        if not self._opened:
            return _STALE | _COMM | _STATE_BITS[self.inner.state]
        self._seen(now_ns)
        st = _STATE_BITS[self.inner.state]
        newest = 0
        for back in range(min(_EVENTS - 1, self._n_sync)):
            n = self._n_sync - back
            if n <= self._returned:
                break
            if self._ev_avail[n % _EVENTS] <= now_ns:
                newest = n
                break
        if newest:
            i = newest % _EVENTS
            sample.counts[:] = self._ev_counts[i]
            sample.position_m[:] = self._ev_pos[i]
            sample.sample_time_ns = int(self._ev_sync[i])
            self._returned = newest
            self._returned_slot = i
        else:
            st |= _STALE
            self.counters["stale_reads"] += 1
        self._reads_since_prepare += 1
        if self._n_sync == self._seq_at_last_read and self._reads_since_prepare > FALLBACK_AFTER_READS and \
                now_ns - self._ev_sync[self._n_sync % _EVENTS] >= self.period_ns // 4:
            self._sync(now_ns)  # no SYNC since the last read, from a caller that does not prepare: one now
            self.counters["fallback_syncs"] += 1
        self._seq_at_last_read = self._n_sync
        return st

    def write(self, force_n: np.ndarray, now_ns: int) -> int:
        self._seen(now_ns)
        inner = self.inner
        st = _STATE_BITS[inner.state]
        if inner.state != S.OPERATION_ENABLED or not self._opened:
            return st | _NOT_ENABLED
        if not isinstance(force_n, np.ndarray) or force_n.shape != (N_AXES,) or force_n.dtype != np.float64:
            return st | _BAD
        r = clip_to_permille(force_n, self.peak_force_n, self._per_newton, self._permille)
        if r < 0:
            return st | _NON_FINITE
        np.multiply(self._permille, self._rated_n / 1000.0, out=self._pending)  # what the node receives
        self._has_pending = True
        if self._on_grid and now_ns > self._sync_deadline:
            # a late tick (a replayed one): the loop will not prepare the next deadline, so the master sends
            # the torques and the SYNC from this write, as the real one does
            ahead = self._sync_deadline + -(-(now_ns - self._sync_deadline) // self.period_ns) * self.period_ns
            if ahead - now_ns < LATE_SYNC_NS:
                self._sync_deadline = ahead
                self._sync(now_ns)
                self.counters["late_syncs"] += 1
        return st | _LIMITED if r else st

    def command(self, cmd: DriveCommand, now_ns: int) -> Status:
        self._seen(now_ns)
        before = self.inner.state
        st = self.inner.command(cmd, now_ns)
        after = self.inner.state
        if after != S.OPERATION_ENABLED or before != S.OPERATION_ENABLED:
            self._has_pending = False  # torques written before enabling never act (the node waits for new ones)
        return st

    @property
    def state(self) -> DriveState:
        return self.inner.state

    @property
    def fault_code(self) -> FaultCode:
        return self.inner.fault_code

    def truth(self) -> PlantTruth:
        return self._truth

    def warm_up(self) -> None:
        """The inner drive's kernels and this twin's own path, on a throw-away copy."""
        self.inner.warm_up()
        p = self.inner.plant
        from .plant import Plant

        twin = CanopenTwinDrive(SimulatedDrive(Plant(p.nominal, p.config, p.disturbance)), self.timing)
        s = EncoderSample()
        twin.open(0)
        twin.enable(0)
        for k in range(1, 4):
            twin.read(k * self.period_ns, s)
            twin.write(np.zeros(N_AXES), k * self.period_ns)
            twin.prepare((k + 1) * self.period_ns)
        twin.truth().fill(np.zeros(6), np.zeros(6), np.zeros(9))
        twin.close(5 * self.period_ns)

    # ---------------------------------------------------------------- fault injection (tests)
    def inject_fault(self, now_ns: int, code: FaultCode = FaultCode.INJECTED) -> None:
        self._seen(now_ns)
        self.inner.inject_fault(now_ns, code)

    @property
    def plant(self):
        return self.inner.plant


def make_drive(request: DriveRequest) -> CanopenTwinDrive:
    """``--drive canopen-sim``: the simulated drive of ``request`` behind the CANopen timing of its options."""
    timing = TwinTiming(dict(request.options), request.period_ns)
    return CanopenTwinDrive(make_simulated(dataclasses.replace(request, options={})), timing)


class PreparingVirtualClock:
    """Virtual time that names each deadline to the drive while it "waits", as ``ServoLoop`` does (``Drive.prepare``)."""

    def __init__(self, drive: Drive, start_ns: int = 0):
        from servo_loop.clock import VirtualClock

        self._clock = VirtualClock(start_ns=start_ns)
        self.drive = drive
        self.realtime = False

    def now_ns(self) -> int:
        return self._clock.now_ns()

    def write_time_ns(self, k: int, wake_ns: int) -> int:
        return self._clock.write_time_ns(k, wake_ns)

    def sleep_until(self, deadline_ns: int) -> int:
        from servo_loop.drive import PREPARE_MARGIN_NS

        if deadline_ns - self._clock.now_ns() > PREPARE_MARGIN_NS:
            self.drive.prepare(deadline_ns)
        return self._clock.sleep_until(deadline_ns)

