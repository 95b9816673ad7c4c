"""The CiA 402 master drive over CANopen: ``servo_loop.drive.Drive`` for a six-axis device, ``canopen`` over python-can.

``open``: connect, NMT pre-operational, SDO configuration (mode 10 CST, the packed PDO mapping
of :mod:`.mapping`, SYNC period, heartbeat producer and consumer, rated force, max torque,
quick-stop option and ramp, abort-connection option) each read back and compared, written
only where it differs, read back again; NMT operational; the first sample. The master is
itself a ``canopen.LocalNode`` (``master_id``) so that its heartbeat is canopen's producer.

Timing (``docs/writing_a_drive.md``, the worked CANopen section): the servo is the SYNC
producer. ``prepare(deadline)``, called by the loop while it waits (at least 0.3 ms, in
practice ~0.9 ms, before the deadline), sends the SYNC: the node latches the encoders and
applies the torques of the last ``write`` at that SYNC, and its TPDOs are back before the
deadline. ``read`` takes the newest complete set of TPDOs (all three), stamped with that
SYNC's send time on ``CLOCK_MONOTONIC``; none new since the last read is ``STALE_SAMPLE``.
``write`` packs the two RPDOs of torques; they take effect at the next SYNC, and go out just
before it (every SYNC sends the torques written since the previous one first), so their ~0.15 ms
of sending leaves the tick's path for the loop's wait, as the simulated drive's integration
does. A caller that never calls ``prepare`` gets its RPDOs sent by ``write`` and a SYNC from
each read, for the next read; a loop that prepares but skipped it once (a tick that overran)
gets one stale read, and that read sends the SYNC for the next (``FALLBACK_AFTER_READS``).

Heartbeats: the node's are consumed here (``read`` checks their age, counting only the time
the servo ran: a stall of this machine is not the node's silence); the master's own come from
canopen's producer of the master's ``LocalNode``.

Frames are received by canopen's ``can.Notifier`` thread: its callbacks fill preallocated
buffers (a double buffer per TPDO set), and ``read`` only copies the newest one. Nothing
raises inside ``read``/``write``/``prepare``: faults are bits. EMCY latches ``FAULT`` with
the mapped code; no heartbeat of the node within ``heartbeat_misses * heartbeat_ms`` latches
``COMM_ERROR`` and ``FAULT(COMMUNICATION)``.
"""

from __future__ import annotations

import math
import os
import struct
import sys
import time
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np
from numba import njit

from spm_model import OptionError, PlatformParams, SetupError
from spm_model.argcheck import existing_file

from ..drive import (PREPARE_MARGIN_NS, Cia402StateMachine, Drive, DriveCommand, DriveRequest, DriveState,
                     EncoderSample, FaultCode, PlantTruth, Status)
from . import cia402 as X
from . import mapping as M
from .pdo_struct import pdo_struct
from .transport import TransportSetupError, TransportSpec, open_bus

S, C = DriveState, DriveCommand
_NOT_ENABLED, _LIMITED, _NON_FINITE, _BAD = (int(Status.NOT_ENABLED), int(Status.LIMITED), int(Status.NON_FINITE),
                                              int(Status.BAD_COMMAND))
_STALE, _COMM, _FAULT, _REFUSED = int(Status.STALE_SAMPLE), int(Status.COMM_ERROR), int(Status.FAULT), \
    int(Status.REFUSED)
_STATE_BITS = {st: 0 for st in DriveState}
_STATE_BITS[S.FAULT] = _STATE_BITS[S.FAULT_REACTION_ACTIVE] = _FAULT
_STATE_BITS[S.QUICK_STOP_ACTIVE] = int(Status.QUICK_STOP)
_SYNC_RING = 64
DIAG_N = 1 << 16
# The heartbeat consumer counts silence only while it runs itself: a read more than this after the
# previous one means the servo did not run (a stall of this machine), and the node's heartbeats could
# not have been taken in meanwhile, so that time is not held against the node.
WATCH_GAP_NS = 5_000_000
# A read that finds no SYNC sent since the previous one sends one itself, for the next read, once the caller
# has not called prepare for more than this many reads: a loop whose tick overran (no time left to prepare)
# gets one stale read, and that read's SYNC serves the next one. Not from every read with no SYNC since the
# previous: sent ~0.2 ms before the next prepare, it kept the prepare's SYNC from going out (two within a
# quarter period) and the loop stayed on read-time SYNCs. Under load (load average 6, 2026-12-16) a loop
# woke 1-6 ms late at every tick of its first 10 and never prepared; waiting for 8 such reads left the
# node without a SYNC for 20 ms.
FALLBACK_AFTER_READS = 1
# A write with its tick's next deadline less than this away sends the SYNC itself: the loop prepares only a
# deadline PREPARE_MARGIN_NS or more away, and the rest of its tick (the publish, the record) follows the
# write. Under load (a wake-up 0.3 ms late and more in 17% of the ticks, 2026-12-16) those ticks had no
# SYNC at all and their next read was stale. Only for a caller whose deadlines lie on a grid of periods
# (ServoLoop's): of one whose next deadline follows its late wake-up (the conformance harness) the write
# cannot tell the next deadline, and an early SYNC would be answered after the read.
LATE_SYNC_NS = PREPARE_MARGIN_NS + 200_000
ANSWER_TIMEOUT_NS = 3_000_000  # a SYNC unanswered this long is taken as lost (see _answered_seq)
CLOSE_TIMEOUT_MS = 500  # close waits this long for the disable before the node goes pre-operational
REPORT_NAME = "drive_canopen.json"  # the master's record in the run directory, written at close
TIMES_NAME = "drive_canopen_times.npz"  # its SYNC and write times (ns, CLOCK_MONOTONIC)
PRE_OPERATIONAL, OPERATIONAL = 127, 5
# canopen's receive thread must get the GIL within a fraction of the period of a frame's arrival. CPython
# hands it over after sys.getswitchinterval() (5 ms by default) when the holder does not release it, and
# a servo thread spinning on its deadline re-takes it at once after each sched_yield: measured here, TPDO
# sets then came back 5-10 ms late. 0.1 ms while the drive is open (restored at close).
GIL_SWITCH_INTERVAL_S = 1e-4


class DriveSetupError(SetupError):
    """The drive could not be opened (no answer, a configuration that does not read back); one line."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))


OPTION = "--drive-option"  # how the errors name a setting: ``--drive-option node_id``


def _int(options: Mapping[str, str], key: str, default: int, lo: int, hi: int, unit: str = "") -> int:
    raw = options.get(key, default)
    allowed = f"must be an integer in [{lo}, {hi}]{' ' + unit if unit else ''}"
    try:
        v = int(str(raw), 0)
    except ValueError:
        raise OptionError(f"{OPTION} {key}", raw, allowed) from None
    if not lo <= v <= hi:
        raise OptionError(f"{OPTION} {key}", raw, allowed)
    return v


def _real(options: Mapping[str, str], key: str, default: float, lo: float, hi: float, unit: str = "") -> float:
    raw = options.get(key, default)
    allowed = f"must be a number in [{lo:g}, {hi:g}]{' ' + unit if unit else ''}"
    try:
        v = float(str(raw))
    except ValueError:
        raise OptionError(f"{OPTION} {key}", raw, allowed) from None
    if not (math.isfinite(v) and lo <= v <= hi):
        raise OptionError(f"{OPTION} {key}", raw, allowed)
    return v


#: The settings of ``--drive canopen`` (``--drive-option KEY=VALUE``), with what each means.
OPTIONS = {
    "interface": "python-can interface: udp_multicast (default here), socketcan, remote, virtual",
    "channel": "the bus: a multicast group (udp_multicast), can0 (socketcan), ws://127.0.0.1:PORT/ (remote)",
    "bitrate": "bit rate, bit/s (CiA 301 rates; default 1000000)",
    "netns": "udp_multicast: the project's network namespace (default spm-can)",
    "port": "udp_multicast: the UDP port",
    "node_id": "the six-axis device's node id (default 2)",
    "master_id": "the master's own node id, for its heartbeat (default 1)",
    "heartbeat_ms": "heartbeat period of node and master, ms (default 10)",
    "heartbeat_misses": "the node's heartbeats missed before the master declares it lost (default 3: 30 ms)",
    "master_timeout_ms": "the node declares the master lost after this long without its heartbeat (default 250)",
    "sync_loss_cycles": "the node's SYNC-loss reaction after this many missed cycles (0: off; default 250)",
    "command_timeout_ms": "how long a state-machine command waits for the statusword (default 50)",
    "quick_stop_decel_mps2": "the drive's quick-stop ramp, m/s^2 (0x6085; default 8)",
    "eds": "the device's EDS file (default the shipped spm_hexapod.eds)",
    "truth_ring": "the drive node's truth ring (default RUN_DIR/drive_node_truth.ring)",
    "rx_priority": "SCHED_FIFO priority of canopen's receive thread (0: normal; default 0)",
    # read by spm launch for the drive node it starts (the master ignores them)
    "node_rt_priority": "spm launch: SCHED_FIFO priority of the drive node process (0: normal)",
    "node_cpu": "spm launch: the drive node's CPU (auto: the last one; none: any)",
    "servo_cpu": "spm launch: the servo loop's CPU (auto: one other than the node's; none: any, the default)",
    "node_inject_at_s": "spm launch: the node raises node_inject_code this long after its first SYNC (a test)",
    "node_inject_code": "spm launch: the EMCY code to inject (default 0x8611, following error)",
}


@dataclass(frozen=True)
class CanopenDriveConfig:
    """The master's options (validated; ``from_options`` parses ``--drive-option`` strings).

    Heartbeats: both the node and the master produce one every ``heartbeat_ms``. The master
    declares the node lost after ``heartbeat_misses`` periods (3 x 10 ms: the servo must know at
    once), counted only while the servo itself runs (see ``Cia402CanopenDrive.read``). The node
    declares the master lost after ``master_timeout_ms`` (0x1016) and takes its own reaction,
    as after ``sync_loss_cycles`` missed SYNCs (0x2000:2 of the simulated node; a real drive has
    its own, vendor-specific, setting): both 250 ms by default, the simulated drive's watchdog,
    longer than the supervisor's 150 ms of missed ticks, so that the drive does not stop a
    servo through a stall the servo itself rides out (this VM's stalls of 13-49 ms of the servo
    alone tripped a 30 ms consumer at the node; 2026-12-16).
    """

    transport: TransportSpec = field(default_factory=TransportSpec)
    node_id: int = 2
    master_id: int = 1
    heartbeat_ms: int = 10
    heartbeat_misses: int = 3
    master_timeout_ms: int = 250
    sync_loss_cycles: int = 250
    command_timeout_ms: int = 50
    period_ns: int = 1_000_000
    quick_stop_decel_mps2: float = 8.0
    eds: str | None = None
    truth_ring: str | None = None
    rx_priority: int = 0  # SCHED_FIFO priority of canopen's receive thread (0: leave it as it is; opt-in)
    node_rt_priority: int = 0  # the drive node spm launch starts (the master does not use these three)
    node_cpu: int | None = None  # the node's CPU (None: any)
    servo_cpu: int | None = None  # the servo loop's CPU (None: any; spm launch passes it as SPM_SERVO_MAIN_CPU)
    node_inject_at_s: float | None = None
    node_inject_code: int = 0x8611
    run_dir: str | None = None  # where the master writes its own record (drive_canopen.json) at close

    def __post_init__(self):
        for name, v, lo, hi in (("node_id", self.node_id, 1, 127), ("master_id", self.master_id, 1, 127),
                                ("heartbeat_ms", self.heartbeat_ms, 1, 1000),
                                ("heartbeat_misses", self.heartbeat_misses, 1, 1000),
                                ("master_timeout_ms", self.master_timeout_ms, 0, 65535),
                                ("sync_loss_cycles", self.sync_loss_cycles, 0, 65535),
                                ("command_timeout_ms", self.command_timeout_ms, 5, 1000),
                                ("period_ns", self.period_ns, 250_000, 100_000_000),
                                ("rx_priority", self.rx_priority, 0, 99),
                                ("node_rt_priority", self.node_rt_priority, 0, 99),
                                ("node_inject_code", self.node_inject_code, 0x1000, 0xFFFF)):
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise OptionError(f"{OPTION} {name}", v, f"must be an integer in [{lo}, {hi}]")
        if self.node_id == self.master_id:
            raise OptionError(f"{OPTION} master_id", self.master_id, f"must differ from node_id {self.node_id}")
        if not (math.isfinite(self.quick_stop_decel_mps2) and 0.1 <= self.quick_stop_decel_mps2 <= 100):
            raise OptionError(f"{OPTION} quick_stop_decel_mps2", self.quick_stop_decel_mps2,
                              "must be a number in [0.1, 100] m/s^2")
        n_cpu = os.cpu_count() or 1
        for name, cpu in (("node_cpu", self.node_cpu), ("servo_cpu", self.servo_cpu)):
            if cpu is not None and (isinstance(cpu, bool) or not (isinstance(cpu, int) and 0 <= cpu < n_cpu)):
                raise OptionError(f"{OPTION} {name}", cpu, f"must be auto, none or a CPU in [0, {n_cpu - 1}]")
        if self.node_inject_at_s is not None and not (math.isfinite(self.node_inject_at_s)
                                                      and 0 <= self.node_inject_at_s <= 86400):
            raise OptionError(f"{OPTION} node_inject_at_s", self.node_inject_at_s, "must be a number in [0, 86400] s")
        M.check_budget(self.budget(), name=OPTION, value=self.budget_settings())

    def budget(self) -> M.BusBudget:
        return M.layout_budget(self.transport.bitrate_bps, self.period_ns * 1e-9, heartbeat_s=self.heartbeat_ms * 1e-3)

    def budget_settings(self) -> str:
        """The settings the bus load follows from, as ``--drive-option`` words (the budget error shows them)."""
        return (f"bitrate={self.transport.bitrate_bps} heartbeat_ms={self.heartbeat_ms} "
                f"(servo period {self.period_ns / 1000:g} us)")

    @property
    def consumer_ms(self) -> int:
        return self.heartbeat_ms * self.heartbeat_misses

    @classmethod
    def from_options(cls, options: Mapping[str, str], period_ns: int = 1_000_000, run_dir: str | None = None):
        """The configuration of ``--drive-option KEY=VALUE`` strings (:data:`OPTIONS`); one-line OptionErrors."""
        unknown = sorted(set(options) - set(OPTIONS))
        if unknown:
            raise OptionError(OPTION, unknown[0], f"is not a setting of the canopen drive; allowed: "
                                                  f"{', '.join(OPTIONS)}")
        try:
            transport = TransportSpec.from_options(options)
        except OptionError as e:
            raise e.renamed(f"{OPTION} {e.name}") from None
        ring = options.get("truth_ring")
        if ring is None and run_dir:
            from pathlib import Path

            from .truth_ring import FILE_NAME

            ring = str(Path(run_dir) / FILE_NAME)
        inject_at = options.get("node_inject_at_s")
        n_cpu = os.cpu_count() or 1
        raw_cpu = str(options.get("node_cpu", "none")).strip().lower()
        if raw_cpu == "auto":
            node_cpu = n_cpu - 1 if n_cpu >= 2 else None
        elif raw_cpu == "none":
            node_cpu = None
        else:
            node_cpu = _int(options, "node_cpu", 0, 0, n_cpu - 1)
        raw_servo = str(options.get("servo_cpu", "none")).strip().lower()
        if raw_servo == "auto":
            servo_cpu = None if n_cpu < 2 else (0 if node_cpu != 0 else 1)
        elif raw_servo == "none":
            servo_cpu = None
        else:
            servo_cpu = _int(options, "servo_cpu", 0, 0, n_cpu - 1)
        eds = options.get("eds")
        if eds is not None:
            existing_file(f"{OPTION} eds", eds, "an existing EDS file (CiA 306)")
        return cls(transport=transport, node_id=_int(options, "node_id", 2, 1, 127),
                   master_id=_int(options, "master_id", 1, 1, 127),
                   heartbeat_ms=_int(options, "heartbeat_ms", 10, 1, 1000, "ms"),
                   heartbeat_misses=_int(options, "heartbeat_misses", 3, 1, 1000),
                   master_timeout_ms=_int(options, "master_timeout_ms", 250, 0, 65535, "ms"),
                   sync_loss_cycles=_int(options, "sync_loss_cycles", 250, 0, 65535),
                   command_timeout_ms=_int(options, "command_timeout_ms", 50, 5, 1000, "ms"),
                   quick_stop_decel_mps2=_real(options, "quick_stop_decel_mps2", 8.0, 0.1, 100.0, "m/s^2"),
                   rx_priority=_int(options, "rx_priority", 0, 0, 99),
                   node_rt_priority=_int(options, "node_rt_priority", 0, 0, 99), node_cpu=node_cpu, servo_cpu=servo_cpu,
                   node_inject_at_s=None if inject_at is None else _real(options, "node_inject_at_s", 0, 0, 86400,
                                                                         "s"),
                   node_inject_code=_int(options, "node_inject_code", 0x8611, 0x1000, 0xFFFF),
                   period_ns=period_ns, eds=eds, truth_ring=ring, run_dir=run_dir)


@njit(cache=True, nogil=True)
def clip_to_permille(force, peak, per_newton, out):
    """Clip to +-peak, then per mille of the rated force, rounded, into ``out`` (int64); -1 if non-finite, 1 if clipped."""
    for j in range(6):
        if not (abs(force[j]) < np.inf):
            return -1
    limited = 0
    for j in range(6):
        f = force[j]
        if f > peak:
            f = peak
            limited = 1
        elif f < -peak:
            f = -peak
            limited = 1
        v = math.floor(f * per_newton + 0.5)
        out[j] = max(-32768, min(32767, v))
    return limited


class RingTruth(PlantTruth):
    """The node's true state for the last sample, from its shared-memory ring (found by the SYNC's time)."""

    def __init__(self, drive: "Cia402CanopenDrive", path: str):
        self._drive = drive
        self._path = path
        self._reader = None
        self._row = np.zeros(24)

    def fill(self, pose_out, legs_out, disturbance_out) -> bool:
        try:
            if self._reader is None:
                from .truth_ring import DIST, LEGS, POSE, TruthRingReader

                self._reader = TruthRingReader(self._path)
                self._sl = (POSE, LEGS, DIST)
            if not self._reader.find(self._drive.last_sample_sync_ns, self._drive.period_ns, self._row):
                return False
            p, l, d = self._sl
            pose_out[:] = self._row[p]
            legs_out[:] = self._row[l]
            disturbance_out[:] = self._row[d]
            return True
        except (OSError, ValueError):
            return False


class Cia402CanopenDrive(Drive):
    """Six axes of one CiA 402 device in cyclic synchronous torque, over any python-can bus."""

    name = "canopen"

    def __init__(self, params: PlatformParams, config: CanopenDriveConfig | None = None):
        act = params.actuator
        self.cfg = config if config is not None else CanopenDriveConfig()
        self.metres_per_count = act.metres_per_count
        self.counts_offset_m = 0.5 * act.metres_per_count  # counts referred to the leg length, at the count's centre
        self.peak_force_n = float(act.peak_force_n)
        self.rated_force_n = float(act.rated_force_n)
        self.period_ns = self.cfg.period_ns
        self.budget = self.cfg.budget()
        self._per_newton = 1000.0 / self.rated_force_n
        self._net = self._node = self._master = None
        self._switch_interval = None  # the interpreter's GIL switch interval while open lowered it, to restore at close
        self._operational = False
        self._state = S.NOT_READY_TO_SWITCH_ON
        self._axis_state = [S.NOT_READY_TO_SWITCH_ON] * M.N_AXES
        self._fault_code = FaultCode.NONE
        self._comm_lost = False
        self._cw = 0
        self.emcy_log: list[tuple[int, int, int]] = []  # (t_ns, code, error register)
        self.heartbeat_lost = 0
        # SYNC bookkeeping (main thread writes; the notifier thread reads _sync_seq)
        self._sync_seq = 0
        self._sync_t = np.zeros(_SYNC_RING, dtype=np.int64)
        self._sync_deadline = -1
        self._seq_at_last_read = 0
        self._reads_since_prepare = FALLBACK_AFTER_READS + 1  # until the caller shows that it prepares
        self._rpdo_pending = False  # torques written, to go out before the next SYNC
        self._on_grid = False  # the caller's deadlines are a whole number of periods apart (see prepare)
        self.last_sample_sync_ns = 0
        # the position set: pending per TPDO, then a double buffer of complete sets
        self._tp_seq = [-1, -1, -1]
        self._set_seq = 0  # the SYNC the set being received answers
        self._answer_next = 1  # the oldest SYNC not answered yet
        self._pend = np.zeros(M.N_AXES, dtype=np.int64)
        self._done = np.zeros((2, M.N_AXES), dtype=np.int64)
        self._done_seq = -1
        self._returned_seq = -1
        self._raw = np.zeros(M.N_AXES, dtype=np.int64)
        self._last_raw = np.zeros(M.N_AXES, dtype=np.int64)
        self._counts = np.zeros(M.N_AXES, dtype=np.int64)
        self._dwrap = np.zeros(M.N_AXES, dtype=np.int64)
        self._have_counts = False
        self._permille = np.zeros(M.N_AXES, dtype=np.int64)
        self._last_hb_ns = None
        self._last_watch_ns = None  # the previous read: the heartbeat consumer's own liveness
        self.heartbeat_lost_at_ns = None  # when the consumer declared the node lost (CLOCK_MONOTONIC)
        self.heartbeat_silent_ms = None  # how long the node had been silent then (own stalls excluded)
        self._node_nmt = None
        # diagnostics, rings of DIAG_N (the last ~65 s at 1 kHz): what the summary's timing comes from
        self.tpdo_back_ns = np.zeros(DIAG_N, dtype=np.int64)  # SYNC sent to its last TPDO received
        self.sync_sent_ns = np.zeros(DIAG_N, dtype=np.int64)  # every SYNC's send time
        self.write_ns = np.zeros(DIAG_N, dtype=np.int64)  # every applied write's time (the command delay's start)
        self.sample_age_ns = np.zeros(DIAG_N, dtype=np.int64)  # read time minus the sample's SYNC, fresh reads
        self._n_age = 0
        self._n_write = 0
        self.counters = {"syncs": 0, "fallback_syncs": 0, "late_syncs": 0, "sets": 0, "unanswered_syncs": 0,
                         "stale_reads": 0, "stale_awaiting_answer": 0, "reads": 0, "writes": 0, "errors": 0}
        self._truth = RingTruth(self, self.cfg.truth_ring) if self.cfg.truth_ring else None

    # ================================================================ connection and configuration
    def _connect(self) -> None:
        import canopen
        from canopen.objectdictionary import ODVariable, ObjectDictionary

        cfg = self.cfg
        bus = open_bus(cfg.transport, side="master")
        net = canopen.Network(bus)
        net.connect()
        try:
            from .eds import EDS_PATH

            node = net.add_node(cfg.node_id, str(cfg.eds or EDS_PATH))
            od = ObjectDictionary()
            for index, name, dtype, default in ((0x1000, "Device type", 0x0007, 0), (0x1001, "Error register", 0x0005, 0),
                                                (0x1017, "Producer heartbeat time", 0x0006, cfg.heartbeat_ms)):
                v = ODVariable(name, index, 0)
                v.data_type, v.access_type, v.default = dtype, "rw", default
                od.add_object(v)
            master = net.create_node(cfg.master_id, od)
            master.nmt.send_command(0x01)  # the master is OPERATIONAL; its heartbeat says so
            master.nmt.start_heartbeat(cfg.heartbeat_ms)
            node.nmt.add_heartbeat_callback(self._on_heartbeat)
            self._rx_priority_applied = None
            node.emcy.add_callback(self._on_emcy)
            node.sdo.RESPONSE_TIMEOUT = 0.2
        except BaseException:
            net.disconnect()
            raise
        import can

        self._net, self._node, self._master = net, node, master
        self._sync_msg = can.Message(arbitration_id=0x080, data=bytearray(), is_extended_id=False)

    def _sdo_var(self, index: int, sub: int = 0):
        """canopen's SDO variable of ``index:sub`` (a plain variable has no subindex of its own)."""
        from canopen.objectdictionary import ODVariable

        if isinstance(self._node.object_dictionary[index], ODVariable):
            return self._node.sdo[index]
        return self._node.sdo[index][sub]

    def _sdo_get(self, index: int, sub: int = 0):
        var = self._sdo_var(index, sub)
        return var, var.raw

    def _ensure(self, index: int, sub: int, value: int, what: str) -> None:
        """Read ``index:sub``; write ``value`` if it differs; read back and compare."""
        var, now = self._sdo_get(index, sub)
        if now != value:
            var.raw = value
            now = var.raw
            if now != value:
                raise DriveSetupError(f"drive node {self.cfg.node_id}: 0x{index:04X}:{sub} ({what}) reads back "
                                      f"{now} after writing {value}")

    def _configure_pdo(self, p: M.Pdo):
        maps = self._node.rpdo if p.direction == "rx" else self._node.tpdo
        m = maps[p.number]
        m.read()
        want = [(i, s, b) for i, s, b in p.objects]
        have = [(v.index, v.subindex, v.length) for v in m.map]
        if not (m.enabled and m.cob_id == p.cob_id(self.cfg.node_id) and m.trans_type == p.trans_type and have == want):
            m.clear()
            for i, s, b in want:
                m.add_variable(i, s, b)
            m.cob_id = p.cob_id(self.cfg.node_id)
            m.trans_type = p.trans_type
            m.enabled = True
            m.save()
            m.read()
            have = [(v.index, v.subindex, v.length) for v in m.map]
            if have != want or m.cob_id != p.cob_id(self.cfg.node_id) or m.trans_type != p.trans_type:
                raise DriveSetupError(f"drive node {self.cfg.node_id}: {m.name} reads back {have} "
                                      f"(COB-ID 0x{m.cob_id:X}, type {m.trans_type}) after writing {want}")
        return m

    def _configure(self) -> None:
        cfg, node, act_q = self.cfg, self._node, self.metres_per_count
        node.nmt.state = "PRE-OPERATIONAL"
        self._ensure(M.HEARTBEAT_PRODUCER, 0, cfg.heartbeat_ms, "producer heartbeat time, ms")
        self._ensure(M.HEARTBEAT_CONSUMER, 1, cfg.master_id << 16 | cfg.master_timeout_ms,
                     "consumer heartbeat of the master")
        self._ensure(M.CYCLE_PERIOD, 0, cfg.period_ns // 1000, "communication cycle period, us")
        self._ensure(M.SYNC_COB_ID, 0, 0x80, "COB-ID SYNC")
        if M.SIM_CONTROL in node.object_dictionary:
            self._ensure(M.SIM_CONTROL, M.SIM_SYNC_LOSS_CYCLES, cfg.sync_loss_cycles, "SYNC-loss cycles")
        rated_mn = int(round(self.rated_force_n * 1000))
        max_pm = int(round(1000 * self.peak_force_n / self.rated_force_n))
        decel = int(round(cfg.quick_stop_decel_mps2 / act_q))
        for a in range(M.N_AXES):
            ax = lambda base: M.axis_index(base, a)  # noqa: E731
            self._ensure(ax(M.MODES_OF_OPERATION), 0, M.MODE_CST, f"mode of operation, axis {a + 1}")
            _, shown = self._sdo_get(ax(M.MODES_DISPLAY))
            if shown != M.MODE_CST:
                raise DriveSetupError(f"drive node {cfg.node_id}: axis {a + 1} shows mode {shown} (0x6061), not 10 (CST)")
            self._ensure(ax(M.RATED_TORQUE), 0, rated_mn, f"rated force (mN), axis {a + 1}")
            self._ensure(ax(M.MAX_TORQUE), 0, max_pm, f"max torque (per mille), axis {a + 1}")
            self._ensure(ax(M.QUICK_STOP_OPTION), 0, M.QUICK_STOP_RAMP_THEN_DISABLED, f"quick stop option, axis {a + 1}")
            self._ensure(ax(M.QUICK_STOP_DECELERATION), 0, decel, f"quick stop deceleration, axis {a + 1}")
            self._ensure(ax(M.ABORT_CONNECTION_OPTION), 0, M.ABORT_FAULT, f"abort connection option, axis {a + 1}")
        maps = {p: self._configure_pdo(p) for p in M.PACKED_LAYOUT}
        net = self._net
        self._rpdo_msgs, self._rpdo_structs = {}, {}
        import can

        for p, m in maps.items():
            if p.direction == "rx":
                try:
                    net.unsubscribe(m.cob_id, m.on_message)  # our own RPDOs come back on a multicast bus
                except (KeyError, ValueError):
                    pass
                self._rpdo_msgs[p.number] = can.Message(arbitration_id=m.cob_id, data=m.data, is_extended_id=False)
                self._rpdo_structs[p.number] = (pdo_struct(m), m.data)
            else:
                m.callbacks = [self._on_positions(p.number - 1, pdo_struct(m)) if p.cyclic else self._on_statuswords(p, pdo_struct(m))]
        # the current statuswords, by SDO (the TPDOs of type 0 only come on change)
        for a in range(M.N_AXES):
            _, sw = self._sdo_get(M.axis_index(M.STATUSWORD, a))
            self._axis_state[a] = X.decode_statusword(sw) or S.NOT_READY_TO_SWITCH_ON
        self._state = X.least_enabled(self._axis_state)
        node.nmt.state = "OPERATIONAL"
        self._operational = True

    # ================================================================ notifier-thread callbacks
    def _answered_seq(self, now_ns: int) -> int:
        """The SYNC the set whose first TPDO arrives at ``now_ns`` answers: the oldest not answered yet.

        The node answers every SYNC, in order, with TPDO1-3, so the sets answer the SYNCs in the
        order they were sent; one that arrives after the next SYNC went out belongs to the one
        before (taking the newest SYNC stamped it a period too late). A SYNC left unanswered for
        ``ANSWER_TIMEOUT_NS`` is taken as lost, so that one lost answer does not shift the rest.
        """
        seq = self._answer_next
        newest = self._sync_seq
        while seq < newest and now_ns - self._sync_t[seq % _SYNC_RING] > ANSWER_TIMEOUT_NS:
            seq += 1
            self.counters["unanswered_syncs"] += 1
        return min(max(seq, 1), newest)

    def _on_positions(self, k: int, st: struct.Struct):
        def cb(m):
            now = time.monotonic_ns()
            if k == 0:
                self._set_seq = self._answered_seq(now)
            seq = self._set_seq
            a, b = st.unpack_from(m.data)
            self._pend[2 * k] = a
            self._pend[2 * k + 1] = b
            self._tp_seq[k] = seq
            if k == 2 and self._tp_seq[0] == seq and self._tp_seq[1] == seq and seq > self._done_seq:
                self._done[seq & 1] = self._pend
                self._done_seq = seq
                self._answer_next = seq + 1
                n = self.counters["sets"]
                self.tpdo_back_ns[n % len(self.tpdo_back_ns)] = now - self._sync_t[seq % _SYNC_RING]
                self.counters["sets"] = n + 1
        return cb

    def _on_statuswords(self, p: M.Pdo, st: struct.Struct):
        axes = [(i - 0x6000) // M.AXIS_OFFSET for i, _, _ in p.objects]

        def cb(m):
            for a, sw in zip(axes, st.unpack_from(m.data)):
                self._axis_state[a] = X.decode_statusword(sw) or S.NOT_READY_TO_SWITCH_ON
            self._state = X.least_enabled(self._axis_state)
        return cb

    def _on_emcy(self, entry) -> None:
        if entry.code & 0xFF00 == 0:
            return  # error reset: the latched code is cleared by a successful FAULT_RESET
        self.emcy_log.append((time.monotonic_ns(), int(entry.code), int(entry.register)))
        if self._fault_code == FaultCode.NONE:
            self._fault_code = X.fault_from_code(entry.code)

    def _on_heartbeat(self, state: int) -> None:
        self._last_hb_ns = time.monotonic_ns()
        self._node_nmt = state
        if self.cfg.rx_priority and self._rx_priority_applied is None:
            # this runs on canopen's receive thread: raise that thread (only) to SCHED_FIFO; it blocks in
            # select between frames, so it cannot starve the machine
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.cfg.rx_priority))
                self._rx_priority_applied = True
            except (OSError, AttributeError):
                self._rx_priority_applied = False

    # ================================================================ the contract
    def open(self, now_ns: int) -> Status:
        """Connect (first time), configure by SDO (verified), NMT operational, first sample; SWITCH_ON_DISABLED."""
        try:
            if self._net is None:
                self._connect()
                self._switch_interval = sys.getswitchinterval()
                sys.setswitchinterval(min(self._switch_interval, GIL_SWITCH_INTERVAL_S))
            elif self._operational and self.state not in (S.SWITCH_ON_DISABLED, S.FAULT, S.FAULT_REACTION_ACTIVE):
                self._send_controlword(X.controlword(C.DISABLE_VOLTAGE))
                self._wait_for((S.SWITCH_ON_DISABLED,))
            self._operational = False
            self._configure()
        except TransportSetupError:
            raise
        except DriveSetupError:
            self._disconnect()
            raise
        except Exception as e:  # noqa: BLE001 -- canopen's SDO, NMT and bus errors, as one line
            self._disconnect()
            raise DriveSetupError(f"drive node {self.cfg.node_id} on {self.cfg.transport.describe()} did not "
                                  f"configure: {type(e).__name__}: {e}") from None
        self._comm_lost = False
        self._last_hb_ns = time.monotonic_ns()  # the consumer starts now (its first heartbeat is due within one period)
        self._last_watch_ns = None
        self._rpdo_pending = False
        self._sync_deadline = -1
        self._returned_seq = self._done_seq
        self._have_counts = False
        if self.state not in (S.SWITCH_ON_DISABLED, S.FAULT, S.FAULT_REACTION_ACTIVE):
            self._send_controlword(X.controlword(C.DISABLE_VOLTAGE))
            self._wait_for((S.SWITCH_ON_DISABLED,))
        self._cw = X.controlword(C.DISABLE_VOLTAGE)
        if self.state == S.SWITCH_ON_DISABLED:
            self._fault_code = FaultCode.NONE
        # the first sample, so that the read after open has one
        self._send_sync()
        deadline = time.monotonic_ns() + 2_000_000_000
        while self._done_seq < self._sync_seq and time.monotonic_ns() < deadline:
            time.sleep(0.0002)
        if self._done_seq < self._sync_seq:
            raise DriveSetupError(f"drive node {self.cfg.node_id}: no TPDOs within 2 s of a SYNC after configuring")
        return Status(_STATE_BITS[self.state])

    def _disconnect(self) -> None:
        net, self._net, self._node, self._master = self._net, None, None, None
        self._operational = False
        if self._switch_interval is not None:
            sys.setswitchinterval(self._switch_interval)
            self._switch_interval = None
        if net is None:
            return
        try:
            from canopen.nmt import NmtSlave

            for n in list(net.nodes.values()):
                if isinstance(n.nmt, NmtSlave):  # the master's own LocalNode produces a heartbeat
                    n.nmt.stop_heartbeat()
            net.disconnect()
        except Exception:  # noqa: BLE001 -- closing a broken bus must not raise
            try:
                net.bus.shutdown()
            except Exception:  # noqa: BLE001
                pass

    def close(self, now_ns: int) -> None:
        """Disable (brakes on), NMT pre-operational (so that the node does not react to the master leaving), release."""
        if self._net is None:
            return
        try:
            if self._operational and not self._comm_lost and self.state not in (
                    S.SWITCH_ON_DISABLED, S.FAULT, S.FAULT_REACTION_ACTIVE, S.NOT_READY_TO_SWITCH_ON):
                self._send_controlword(X.controlword(C.DISABLE_VOLTAGE))
                # longer than a command may take: an axis still enabled when the node goes pre-operational
                # takes its fault reaction (the master left), and the next open would find it in FAULT
                self._wait_for((S.SWITCH_ON_DISABLED,), max(CLOSE_TIMEOUT_MS, self.cfg.command_timeout_ms))
            if self._node is not None:
                self._node.nmt.state = "PRE-OPERATIONAL"
        except Exception:  # noqa: BLE001
            self.counters["errors"] += 1
        finally:
            self._disconnect()
            if self.cfg.run_dir:
                self.write_report(self.cfg.run_dir)

    def _send_sync(self) -> int:
        """The torques written since the last SYNC (RPDO1, RPDO2), then the SYNC; returns its send time (ns)."""
        net = self._net
        with net.send_lock:
            if self._rpdo_pending:
                self._rpdo_pending = False
                net.bus.send(self._rpdo_msgs[1])
                net.bus.send(self._rpdo_msgs[2])
            t_ns = time.monotonic_ns()
            seq = self._sync_seq + 1
            self._sync_t[seq % _SYNC_RING] = t_ns
            self._sync_seq = seq
            net.bus.send(self._sync_msg)
        n = self.counters["syncs"]
        self.sync_sent_ns[n % DIAG_N] = t_ns
        self.counters["syncs"] = n + 1
        return t_ns

    def prepare(self, sample_ns: int) -> None:
        """Send the SYNC of the sample at ``sample_ns`` now (once per deadline; never two within a quarter period)."""
        try:
            self._reads_since_prepare = 0
            if not self._operational or sample_ns <= self._sync_deadline:
                return
            # deadlines a whole number of periods apart: a loop on absolute deadlines (ServoLoop's t0 + k P),
            # whose next deadline a late write can tell (see write)
            last = self._sync_deadline
            self._on_grid = last > 0 and (sample_ns - last) % self.period_ns == 0
            now = time.monotonic_ns()
            if now - self._sync_t[self._sync_seq % _SYNC_RING] < self.period_ns // 4:
                return
            self._sync_deadline = sample_ns
            self._send_sync()
        except Exception:  # noqa: BLE001 -- never raise in the loop
            self.counters["errors"] += 1

    def read(self, now_ns: int, sample: EncoderSample) -> int:
        try:
            if not self._operational:
                return _STALE | _COMM | _STATE_BITS[self.state]
            mono = time.monotonic_ns()
            last = self._last_watch_ns
            self._last_watch_ns = mono
            hb = self._last_hb_ns
            if hb is not None and last is not None and mono - last > WATCH_GAP_NS:
                # the servo itself did not run (a stall): the consumer's timer stood still meanwhile
                hb = self._last_hb_ns = min(mono, hb + (mono - last))
            if not self._comm_lost and hb is not None and mono - hb > self.cfg.consumer_ms * 1_000_000:
                self._comm_lost = True
                self.heartbeat_lost += 1
                self.heartbeat_lost_at_ns = mono
                self.heartbeat_silent_ms = (mono - hb) * 1e-6
                if self._fault_code == FaultCode.NONE:
                    self._fault_code = FaultCode.COMMUNICATION
            self.counters["reads"] += 1
            st = _STATE_BITS[self.state] | (_COMM | _FAULT if self._comm_lost else 0)
            seq = self._done_seq
            if seq <= self._returned_seq:
                st |= _STALE
                self.counters["stale_reads"] += 1
                if self._sync_seq != self._seq_at_last_read:
                    self.counters["stale_awaiting_answer"] += 1  # a SYNC went out for it; its TPDOs were not back
            else:
                raw = self._raw
                raw[:] = self._done[seq & 1]
                if self._done_seq != seq:  # a newer set landed while copying: take that one
                    seq = self._done_seq
                    raw[:] = self._done[seq & 1]
                if self._have_counts:
                    d = self._dwrap
                    np.subtract(raw, self._last_raw, out=d)
                    np.add(d, 0x80000000, out=d)
                    np.remainder(d, 0x100000000, out=d)
                    np.subtract(d, 0x80000000, out=d)
                    np.add(self._counts, d, out=self._counts)
                else:
                    self._counts[:] = raw
                    self._have_counts = True
                self._last_raw[:] = raw
                sample.counts[:] = self._counts
                np.multiply(self._counts, self.metres_per_count, out=sample.position_m)
                sample.position_m += self.counts_offset_m
                t = int(self._sync_t[seq % _SYNC_RING])
                sample.sample_time_ns = t
                self.last_sample_sync_ns = t
                self._returned_seq = seq
                self.sample_age_ns[self._n_age % DIAG_N] = mono - t
                self._n_age += 1
            self._reads_since_prepare += 1
            if self._sync_seq == self._seq_at_last_read and self._reads_since_prepare > FALLBACK_AFTER_READS:
                # no SYNC since the last read, from a caller that does not prepare: one now, for the next read
                if mono - self._sync_t[self._sync_seq % _SYNC_RING] >= self.period_ns // 4:
                    self._send_sync()
                    self.counters["fallback_syncs"] += 1
            self._seq_at_last_read = self._sync_seq
            return st
        except Exception:  # noqa: BLE001
            self.counters["errors"] += 1
            return _STALE | _COMM

    def write(self, force_n: np.ndarray, now_ns: int) -> int:
        try:
            st = _STATE_BITS[self.state]
            if self.state != S.OPERATION_ENABLED or self._comm_lost or not self._operational:
                return st | _NOT_ENABLED
            if not isinstance(force_n, np.ndarray) or force_n.shape != (6,) or force_n.dtype != np.float64:
                return st | _BAD
            pm = self._permille
            r = clip_to_permille(force_n, self.peak_force_n, self._per_newton, pm)
            if r < 0:
                return st | _NON_FINITE
            s1, d1 = self._rpdo_structs[1]
            s2, d2 = self._rpdo_structs[2]
            net = self._net
            with net.send_lock:
                s1.pack_into(d1, 0, int(pm[0]), int(pm[1]), int(pm[2]))
                s2.pack_into(d2, 0, int(pm[3]), int(pm[4]), int(pm[5]))
                if self._reads_since_prepare > FALLBACK_AFTER_READS:  # a caller that never prepares: now
                    net.bus.send(self._rpdo_msgs[1])
                    net.bus.send(self._rpdo_msgs[2])
                else:  # they act at the next SYNC, and go out just before it (prepare), off the tick's path
                    self._rpdo_pending = True
            t_write = time.monotonic_ns()
            self.write_ns[self._n_write % DIAG_N] = t_write
            if self._rpdo_pending and self._on_grid and t_write > self._sync_deadline:
                # a late tick: the loop will not prepare the next deadline (it is less than its margin away by
                # then), so the torques and the SYNC go out now, for the next read
                ahead = self._sync_deadline + -(-(t_write - self._sync_deadline) // self.period_ns) * self.period_ns
                if ahead - t_write < LATE_SYNC_NS:
                    self._sync_deadline = ahead
                    self._send_sync()
                    self.counters["late_syncs"] += 1
            self._n_write += 1
            self.counters["writes"] = self._n_write
            return st | _LIMITED if r else st
        except Exception:  # noqa: BLE001
            self.counters["errors"] += 1
            return _COMM | _STATE_BITS[self.state]

    # ------------------------------------------------------------------ the state machine
    def _send_controlword(self, cw: int) -> None:
        self._cw = cw
        for p in M.pdos(direction="rx", cyclic=False):
            m = self._node.rpdo[p.number]
            for v in m.map:
                v.raw = cw
            m.transmit()

    def _wait_for(self, targets, timeout_ms: int | None = None) -> bool:
        """Cycle SYNCs until the statuswords show one of ``targets`` (bounded); True when they do."""
        timeout = (timeout_ms or self.cfg.command_timeout_ms) * 1_000_000
        t0 = time.monotonic_ns()
        next_sync = t0
        while True:
            now = time.monotonic_ns()
            if self._state in targets:
                return True
            if now - t0 > timeout:
                return False
            if now >= next_sync:
                self._send_sync()
                next_sync = now + self.period_ns
            time.sleep(0.0001)

    def command(self, cmd: DriveCommand, now_ns: int) -> Status:
        try:
            cmd = DriveCommand(cmd)
        except ValueError:
            return Status(_REFUSED | _STATE_BITS[self.state])
        if not self._operational:
            return Status(_REFUSED | _COMM)
        if self._comm_lost:
            fresh = self._last_hb_ns is not None and \
                time.monotonic_ns() - self._last_hb_ns < self.cfg.consumer_ms * 1_000_000
            if cmd != C.FAULT_RESET or not fresh:
                return Status(_REFUSED | _FAULT | _COMM)
            self._comm_lost = False  # the node answers again: clear our side, then reset the node's fault
            if self._state != S.FAULT:
                self._fault_code = FaultCode.NONE
                return Status(_STATE_BITS[self.state])
        shadow = Cia402StateMachine()
        shadow.state = self._state
        if shadow.apply(cmd) & Status.REFUSED:
            return Status(_REFUSED | _STATE_BITS[self.state])
        target = shadow.state
        try:
            self._send_controlword(X.controlword(cmd))
            if target == self._state and cmd != C.FAULT_RESET:
                return Status(_STATE_BITS[self.state])
            targets = (S.QUICK_STOP_ACTIVE, S.SWITCH_ON_DISABLED) if cmd == C.QUICK_STOP else (target,)
            ok = self._wait_for(targets)
            if cmd == C.FAULT_RESET:
                self._send_controlword(0x0000)  # bit 7 low again: the next reset is a new rising edge
                if ok:
                    self._fault_code = FaultCode.NONE
            if not ok:
                return Status(_COMM | _STATE_BITS[self.state] | (_REFUSED if self._state != target else 0))
            return Status(_STATE_BITS[self.state])
        except Exception:  # noqa: BLE001
            self.counters["errors"] += 1
            return Status(_COMM | _STATE_BITS[self.state])

    @property
    def state(self) -> DriveState:
        return S.FAULT if self._comm_lost else self._state

    @property
    def fault_code(self) -> FaultCode:
        if self._fault_code != FaultCode.NONE:
            return self._fault_code
        return FaultCode.INTERNAL if self.state in (S.FAULT, S.FAULT_REACTION_ACTIVE) else FaultCode.NONE

    def truth(self) -> PlantTruth | None:
        return self._truth

    def warm_up(self) -> None:
        """Load (or compile) the per-tick kernel; no bus, no node."""
        clip_to_permille(np.zeros(6), 1.0, 1.0, np.zeros(6, dtype=np.int64))

    # ------------------------------------------------------------------ the record
    def report(self) -> dict:
        """What the master measured: counts, EMCYs, heartbeat loss, sample ages (us); JSON-ready."""
        n_age = min(self._n_age, DIAG_N)
        n_sync = min(self.counters["syncs"], DIAG_N)
        n_sets = min(self.counters["sets"], DIAG_N)
        b = self.budget
        return {
            "name": self.name, "node_id": self.cfg.node_id, "master_id": self.cfg.master_id,
            "interface": self.cfg.transport.interface, "channel": self.cfg.transport.channel,
            "netns": self.cfg.transport.netns, "bitrate_bps": self.cfg.transport.bitrate_bps,
            "cycle_us": self.period_ns / 1000, "frames_per_cycle": b.frames_per_cycle,
            "bits_per_cycle": round(b.bits_per_cycle, 1), "bus_load": round(b.load, 4),
            "peak_cycle_load": round(b.peak_cycle_load, 4),
            "heartbeat_ms": self.cfg.heartbeat_ms, "heartbeat_consumer_ms": self.cfg.consumer_ms,
            "master_timeout_ms": self.cfg.master_timeout_ms, "sync_loss_cycles": self.cfg.sync_loss_cycles,
            "heartbeat_lost": self.heartbeat_lost > 0, "heartbeat_lost_at_ns": self.heartbeat_lost_at_ns,
            "heartbeat_silent_ms": self.heartbeat_silent_ms,
            "emcy": [{"t_ns": t, "code": f"0x{c:04X}", "register": f"0x{r:02X}", "fault": X.fault_from_code(c).name,
                      "text": X.emcy_text(c)} for t, c, r in self.emcy_log],
            "fault_code": self.fault_code.name, "state": self.state.name,
            "counters": dict(self.counters),
            "sample_age_us": _dist_us(self.sample_age_ns[:n_age]),
            "sync_period_us": _dist_us(np.diff(np.sort(self.sync_sent_ns[:n_sync]))),
            "tpdo_back_us": _dist_us(self.tpdo_back_ns[:n_sets]),
        }

    def write_report(self, run_dir) -> None:
        """``drive_canopen.json`` (:meth:`report`) and ``drive_canopen_times.npz`` (SYNC and write times) in ``run_dir``."""
        import json
        from pathlib import Path

        d = Path(run_dir)
        try:
            d.mkdir(parents=True, exist_ok=True)
            n_sync = min(self.counters["syncs"], DIAG_N)
            n_write = min(self._n_write, DIAG_N)
            np.savez(d / TIMES_NAME, sync_sent_ns=np.sort(self.sync_sent_ns[:n_sync]),
                     write_ns=np.sort(self.write_ns[:n_write]))
            (d / REPORT_NAME).write_text(json.dumps(self.report(), indent=1) + "\n")
        except OSError:
            self.counters["errors"] += 1

    # ------------------------------------------------------------------ tools and tests
    def sdo_write(self, index: int, subindex: int, value: int) -> None:
        """Write an object of the device by SDO (commissioning tools; the simulated node's test port 0x2000)."""
        self._sdo_var(index, subindex).raw = value

    def sdo_read(self, index: int, subindex: int = 0):
        return self._sdo_get(index, subindex)[1]


def _dist_us(ns) -> dict:
    a = np.asarray(ns, dtype=float) * 1e-3
    if a.size == 0:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    return {"n": int(a.size), "p50": round(float(np.percentile(a, 50)), 1),
            "p99": round(float(np.percentile(a, 99)), 1), "max": round(float(a.max()), 1)}


def make_drive(request: DriveRequest) -> Cia402CanopenDrive:
    """``--drive canopen``: the CiA 402 master for a six-axis device on the bus (``spm launch`` starts the node).

    Validates the ``--drive-option`` settings (:data:`OPTIONS`) and the bus load of the mapping
    at that bit rate and the servo's period (refused above 80%); touches no bus (``open`` does).
    Virtual time is refused: the twin of this drive for ``spm simulate`` is ``--drive canopen-sim``.
    """
    if not request.realtime:
        raise OptionError("--drive", "canopen", "runs on the real clock against a drive node (spm launch); "
                                                "in virtual time (spm simulate) use --drive canopen-sim, its twin")
    return Cia402CanopenDrive(request.params, CanopenDriveConfig.from_options(
        dict(request.options), period_ns=request.period_ns, run_dir=request.run_dir))
