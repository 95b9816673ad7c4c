"""The drive node: the six-axis plant behind one CANopen CiA 402 device, in its own process (``spm drive-node``).

A ``canopen.LocalNode`` built from the shipped EDS (``servo_loop/fieldbus/data/spm_hexapod.eds``)
fronts :class:`hil.sim_drive.SimulatedDrive` (the plant, its disturbance, the encoder
quantisation, the force limit, the end stops), run on this process's own clock:

* at each SYNC (only in NMT OPERATIONAL): the controlwords received since the last SYNC take
  effect, the encoders are latched (the plant integrated to the SYNC's arrival), the target
  torques received since the last SYNC are applied (as a synchronised drive does), TPDO1-3
  carry the positions and TPDO4-5 the statuswords when one changed;
* each SYNC integrates the plant up to the frame's arrival; when SYNCs stop (3 ms), the plant
  runs on this clock by itself, so a quick stop or a fault reaction ends;
* heartbeats are produced (0x1017, canopen's NmtSlave) and the master's consumed (0x1016);
* faults (over-travel at the end stops, an injected following error) raise an EMCY with the
  CiA 402 code, and 0x603F holds it;
* the master lost (no SYNC for ``0x2000:2`` cycles, or no heartbeat within 0x1016's time)
  takes the axes' own reaction (0x6007; default: fault, i.e. quick-stop ramp, then brakes);
* the true pose, legs and disturbance per SYNC go to the run directory
  (``drive_node_truth.f64`` + ``.json``) and into a shared-memory ring the master reads
  (:mod:`servo_loop.fieldbus.truth_ring`); events (NMT, EMCY, master loss) to
  ``drive_node_events.jsonl`` with their times.

Everything runs in one thread (the loop receives and dispatches frames itself, no
``can.Notifier``), so the plant needs no lock. Test hooks: ``--inject-at S --inject-code C``,
the SDO-writable ``0x2000:1`` (an EMCY code raised at the next SYNC), and with ``--control``
the lines ``reset`` (a fresh rig: the plant at home, power-up state, EDS defaults) and
``quit`` on standard input.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from servo_loop.drive import DriveCommand, DriveState, EncoderSample, FaultCode
from servo_loop.fieldbus import cia402 as X
from servo_loop.fieldbus import mapping as M
from servo_loop.fieldbus import transport as T
from servo_loop.fieldbus.eds import EDS_PATH
from servo_loop.fieldbus.pdo_struct import pdo_struct
from servo_loop.fieldbus.truth_ring import FILE_NAME as RING_FILE, ROW as RING_ROW, TruthRingWriter
from spm_model import OptionError, SetupError, ValidationError, default_params

from .disturbance import disturbance_from_option
from .drive_node_cli import add_arguments
from .plant import Plant, PlantConfig
from .sim_drive import SimulatedDrive

S, C = DriveState, DriveCommand
OPERATIONAL, PRE_OPERATIONAL = 5, 127
PLANT_LEAD_NS = 500_000  # without SYNCs, keep the plant integrated to within this of now
PLANT_IDLE_NS = 3_000_000  # the plant runs by itself once it is this far behind now (no SYNC for 3 cycles)
MAX_QUEUE_NS = 100_000_000  # a SYNC's kernel timestamp older than this is not believed (a clock step)
WATCH_GAP_NS = 5_000_000  # the loop not running this long is a stall of this process: watchdogs pause
RECV_TIMEOUT_S = 0.0005
RECORD_COLUMNS = (["sync_count", "t_ns"] + [f"pose_true_{k}" for k in ("x", "y", "z", "alpha", "beta", "gamma")]
                  + [f"l_true{j}" for j in range(1, 7)] + [f"dist_{j}" for j in range(9)]
                  + [f"counts{j}" for j in range(1, 7)] + [f"force_n{j}" for j in range(1, 7)] + ["state"]
                  + ["queue_us", "answer_us"])  # SYNC: kernel receipt to handling; handling to the last TPDO sent


@dataclass(frozen=True)
class NodeConfig:
    """The node's options (validated): its bus, id, plant and test hooks."""

    transport: T.TransportSpec = field(default_factory=T.TransportSpec)
    node_id: int = 2
    run_dir: str | None = None
    disturbance: str = "forces"
    payload_error: float = 0.0
    amplifier_tau_s: float = 0.0
    inject_at_s: float | None = None  # seconds after the first SYNC: raise ``inject_code``
    inject_code: int = X.EMCY_FOLLOWING_ERROR
    control: bool = False  # rig commands on standard input (tests)
    duration_s: float | None = None  # stop by itself after this long (None: until SIGTERM or quit)
    rt_priority: int = 0  # SCHED_FIFO priority of the node's one thread (0: normal)
    cpu: int | None = None  # the CPU the node runs on (None: any)

    def __post_init__(self):
        if isinstance(self.node_id, bool) or not (isinstance(self.node_id, int) and 1 <= self.node_id <= 127):
            raise OptionError("--node-id", self.node_id, "must be a CANopen node id in [1, 127]")
        if not (isinstance(self.inject_code, int) and 0x1000 <= self.inject_code <= 0xFFFF):
            raise OptionError("--inject-code", self.inject_code, "must be an EMCY error code in [0x1000, 0xFFFF]")
        if self.inject_at_s is not None and not (0 <= self.inject_at_s <= 86400):
            raise OptionError("--inject-at", self.inject_at_s, "must be seconds in [0, 86400]")
        if self.duration_s is not None and not (0 < self.duration_s <= 86400):
            raise OptionError("--duration", self.duration_s, "must be seconds in (0, 86400]")
        n_cpu = os.cpu_count() or 1
        if self.cpu is not None and (isinstance(self.cpu, bool) or not (isinstance(self.cpu, int)
                                                                        and 0 <= self.cpu < n_cpu)):
            raise OptionError("--cpu", self.cpu, f"must be a CPU number in [0, {n_cpu - 1}]")
        if isinstance(self.rt_priority, bool) or not (isinstance(self.rt_priority, int) and 0 <= self.rt_priority <= 99):
            raise OptionError("--rt-priority", self.rt_priority, "must be a SCHED_FIFO priority in [0, 99] (0: normal)")
        if not (-0.5 <= self.payload_error <= 1.0):
            raise OptionError("--payload-error", self.payload_error, "must be a fraction in [-0.5, 1.0]")
        disturbance_from_option(self.disturbance)  # validates
        PlantConfig(payload_error=self.payload_error, amplifier_tau_s=self.amplifier_tau_s)


def warm_up(params) -> None:
    """Run every plant kernel once (numba loads or compiles them), so that no SYNC waits for a compiler."""
    from spm_model import PlatformModel

    sim = SimulatedDrive(Plant(params, PlantConfig(watchdog_s=0.0)))
    model = PlatformModel(params)
    hold = model.static_forces(model.home)
    sample = EncoderSample()
    t = 1_000_000_000
    sim.open(t)
    sim.enable(t)
    for k in range(1, 4):
        sim.read(t + k * 1_000_000, sample)
        sim.write(hold + 10.0, t + k * 1_000_000 + 100_000)
        sim.prepare(t + (k + 1) * 1_000_000)
    sim.quick_stop(t + 5_000_000)
    sim.read(t + 6_000_000, sample)
    sim.fault_reaction(t + 7_000_000)
    sim.read(t + 8_000_000, sample)


class DriveNode:
    """One six-axis CiA 402 device over ``bus`` (built from the shipped EDS), the plant behind it."""

    def __init__(self, cfg: NodeConfig, bus):
        import canopen

        self.cfg = cfg
        self.bus = bus
        self._abort_option = M.ABORT_FAULT  # 0x6007 until the object dictionary is read (_configure)
        self.params = default_params()
        self.q = self.params.actuator.metres_per_count
        self.network = canopen.Network(bus)  # no notifier: this loop receives and dispatches
        self.node = self.network.create_node(cfg.node_id, str(EDS_PATH))
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        self.network.subscribe(0, self._on_nmt)  # after the LocalNode's own NMT handler
        self.network.subscribe(0x080, self._on_sync)  # the default COB-ID of SYNC (0x1005)
        self._hb_cob = None
        self.run_dir = Path(cfg.run_dir) if cfg.run_dir else None
        self._events = open(self.run_dir / "drive_node_events.jsonl", "a") if self.run_dir else None
        self._ring = TruthRingWriter(self.run_dir / RING_FILE) if self.run_dir else None
        self._rec = open(self.run_dir / "drive_node_truth.f64", "ab") if self.run_dir else None
        if self.run_dir:
            (self.run_dir / "drive_node_truth.json").write_text(json.dumps(
                {"columns": RECORD_COLUMNS, "dtype": "float64", "row": len(RECORD_COLUMNS)}))
        self._rows = np.zeros((100, len(RECORD_COLUMNS)))
        self._n_rows = 0
        self._ring_row = np.zeros(RING_ROW)
        self.commands: queue.Queue = queue.Queue()
        self.stop = False
        self.sample = EncoderSample()
        warm_up(self.params)
        self._reset_rig(boot=False)

    # ------------------------------------------------------------------ rig and power-up
    def _reset_rig(self, boot: bool = True) -> None:
        """A fresh rig: a new plant at home, the drive at power-up, the EDS defaults, NMT boot-up."""
        cfg = self.cfg
        pc = PlantConfig(payload_error=cfg.payload_error, amplifier_tau_s=cfg.amplifier_tau_s, watchdog_s=0.0)
        self.sim = SimulatedDrive(Plant(self.params, pc, disturbance_from_option(cfg.disturbance)))
        now = time.monotonic_ns()
        self.sim.open(now)
        self.node.data_store.clear()
        self.cw = np.zeros(M.N_AXES, dtype=np.int64)
        self._cw_prev = 0
        self._cw_changed = False
        self.torque_permille = np.zeros(M.N_AXES, dtype=np.int64)
        self.force_n = np.zeros(M.N_AXES)
        self._rx_fresh = [False, False]
        self._mode = np.zeros(M.N_AXES, dtype=np.int64)
        self.sync_count = 0
        self._t_first_sync = None
        self._last_sync_ns = None
        self._last_hb_ns = None
        self._hb_lost = False
        self._sync_lost = False
        self._inject_code = 0
        self._injected_at_start = False
        self._sw_sent = None
        self._state = self.sim.state
        self._fault = FaultCode.NONE
        self.error_code = 0
        self._emcy_override = 0
        self.period_ns = 1_000_000
        self._pdo_ready = False
        self._last_house_ns = None
        self._frames: dict[tuple[int, int], int] = {}  # (COB-ID, DLC) -> frames heard since the first SYNC
        self._sent_at_first_sync: dict[tuple[int, int], int] = {}
        self._reacting = False
        self._reaction_t = 0
        self.stalls = 0
        if self._hb_cob is not None:
            self.network.unsubscribe(self._hb_cob, self._on_master_heartbeat)
            self._hb_cob = None
        self._hb_limit_ns = 0
        self.node.nmt.stop_heartbeat()
        self._event("power_up" if not boot else "rig_reset")
        self.node.nmt.send_command(0x81)  # reset: state INITIALISING, the boot-up message
        self.node.nmt.send_command(0x80)  # to PRE-OPERATIONAL (heartbeat per 0x1017)

    def _event(self, kind: str, **info) -> None:
        if self._events is not None:
            self._events.write(json.dumps({"t_ns": time.monotonic_ns(), "event": kind, **info}) + "\n")
            self._events.flush()

    # ------------------------------------------------------------------ object dictionary hooks
    def _axis_of(self, index: int, base: int) -> int | None:
        off = index - base
        if 0 <= off < M.N_AXES * M.AXIS_OFFSET and off % M.AXIS_OFFSET == 0:
            return off // M.AXIS_OFFSET
        return None

    def _on_read(self, index, subindex, od):
        for base, value in ((M.STATUSWORD, lambda a: X.statusword(self.sim.state)),
                            (M.POSITION_ACTUAL, lambda a: int(self.sample.counts[a])),
                            (M.ERROR_CODE, lambda a: self.error_code),
                            (M.MODES_DISPLAY, lambda a: int(self._mode[a])),
                            (M.TORQUE_ACTUAL, lambda a: int(self.torque_permille[a]) if self.sim.state == S.OPERATION_ENABLED else 0)):
            a = self._axis_of(index, base)
            if a is not None:
                return value(a)
        if index == 0x1001:
            return X.error_register(self.error_code)
        if index == M.SIM_CONTROL and subindex == M.SIM_SYNC_COUNT:
            return self.sync_count
        return None

    def _on_write(self, index, subindex, od, data):
        from canopen.sdo import SdoAbortedError

        value = od.decode_raw(data)
        a = self._axis_of(index, M.MODES_OF_OPERATION)
        if a is not None:
            if value not in (0, M.MODE_CST):
                raise SdoAbortedError(0x06090030)  # value range: this drive has CST only
            self._mode[a] = value
            return
        if self._axis_of(index, M.RATED_TORQUE) is not None and value <= 0:
            raise SdoAbortedError(0x06090032)
        a = self._axis_of(index, M.QUICK_STOP_DECELERATION)
        if a is not None:
            if value <= 0:
                raise SdoAbortedError(0x06090032)
            self.sim.plant.qs[0] = value * self.q  # the plant's quick-stop ramp (m/s^2), one for all legs
            return
        if index == M.CYCLE_PERIOD:
            if value and not 100 <= value <= 100_000:
                raise SdoAbortedError(0x06090030)
            self.period_ns = int(value) * 1000 if value else 1_000_000
        elif index == M.HEARTBEAT_CONSUMER and subindex == 1:
            if self._hb_cob is not None:
                self.network.unsubscribe(self._hb_cob, self._on_master_heartbeat)
                self._hb_cob = None
            master = (value >> 16) & 0x7F
            self._hb_limit_ns = (value & 0xFFFF) * 1_000_000
            if value & 0xFFFF and master:
                self._hb_cob = 0x700 + master
                self.network.subscribe(self._hb_cob, self._on_master_heartbeat)
            self._last_hb_ns = None
            self._hb_lost = False
        elif index == M.SIM_CONTROL and subindex == M.SIM_INJECT_CODE:
            if value and not 0x1000 <= value <= 0xFFFF:
                raise SdoAbortedError(0x06090030)
            self._inject_code = int(value)

    def _value(self, index: int, subindex: int = 0) -> int:
        from canopen.objectdictionary import ODVariable

        od = self.node.object_dictionary[index]
        if subindex or not isinstance(od, ODVariable):
            od = od[subindex]
        return od.decode_raw(self.node.get_data(index, subindex))

    # ------------------------------------------------------------------ NMT
    def _on_nmt(self, can_id, data, timestamp):
        if len(data) < 2 or data[1] not in (0, self.cfg.node_id):
            return
        cmd = data[0]
        if cmd in (0x81, 0x82):  # reset node / communication: power up again (the plant stays where it is)
            self._event("nmt_reset", command=cmd)
            self._leave_operational("nmt reset")
            if cmd == 0x81:
                self.node.data_store.clear()
            self.node.nmt.stop_heartbeat()
            self.node.nmt.send_command(0x81)
            self.node.nmt.send_command(0x80)
            return
        state = self.node.nmt._state
        self._event("nmt", state=state)
        if state == OPERATIONAL:
            self._enter_operational()
        else:
            self._leave_operational("nmt state")

    def _enter_operational(self) -> None:
        node = self.node
        node.tpdo.read()
        node.rpdo.read()
        for m in node.tpdo.map.values():  # our own TPDOs, should a bus give them back: ignore them
            if m.enabled and m.cob_id in self.network.subscribers:
                try:
                    self.network.unsubscribe(m.cob_id, m.on_message)
                except (KeyError, ValueError):
                    pass
        import can

        self._tpdos = [node.tpdo[p.number] for p in M.pdos(direction="tx")]
        # the per-SYNC encoders: a struct per TPDO from the mapping canopen read back, and its frame
        self._tp_frames = [(pdo_struct(m), m.data, can.Message(arbitration_id=m.cob_id, data=m.data,
                                                                is_extended_id=False)) for m in self._tpdos]
        self._rpdos = {}
        for p in M.pdos(direction="rx"):
            m = node.rpdo[p.number]
            axes, kinds = [], []
            for v in m.map:
                a, base = divmod(v.index - 0x6000, M.AXIS_OFFSET)
                axes.append(a)
                kinds.append(base + 0x6000)
            self._rpdos[m.cob_id] = (p, pdo_struct(m), axes, kinds[0])
            m.callbacks = [self._on_rpdo]
        self.period_ns = (self._value(M.CYCLE_PERIOD) or 1000) * 1000
        self._sync_loss_cycles = self._value(M.SIM_CONTROL, M.SIM_SYNC_LOSS_CYCLES)
        self._abort_option = self._value(M.ABORT_CONNECTION_OPTION)
        self._rated_n = self._value(M.RATED_TORQUE) / 1000.0
        self._max_permille = self._value(M.MAX_TORQUE)
        self._sw_sent = None  # the statuswords go out at the first SYNC
        self._last_sync_ns = None
        self._sync_lost = False
        self._pdo_ready = True

    def _leave_operational(self, why: str) -> None:
        if self._pdo_ready and self.sim.state in (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE):
            self._master_lost(time.monotonic_ns(), f"left NMT OPERATIONAL ({why})", X.EMCY_COMMUNICATION)
        self._pdo_ready = False

    # ------------------------------------------------------------------ the master's frames
    def _on_rpdo(self, m) -> None:
        p, st, axes, kind = self._rpdos[m.cob_id]
        vals = st.unpack_from(m.data)
        if kind == M.TARGET_TORQUE:
            for a, v in zip(axes, vals):
                self.torque_permille[a] = v
            if self.sim.state == S.OPERATION_ENABLED and p.number <= 2:
                self._rx_fresh[p.number - 1] = True
        elif kind == M.CONTROLWORD:
            for a, v in zip(axes, vals):
                self.cw[a] = v
            self._cw_changed = True

    def _on_master_heartbeat(self, can_id, data, timestamp):
        self._last_hb_ns = time.monotonic_ns()
        if self._hb_lost:
            self._hb_lost = False
            self._event("master_heartbeat_back")

    # ------------------------------------------------------------------ SYNC
    def _on_sync(self, can_id, data, timestamp):
        if not self._pdo_ready or self.node.nmt._state != OPERATIONAL:
            return
        # The SYNC's arrival, on this clock: the kernel's receive timestamp (python-can's, on the wall clock),
        # so that the encoders are latched and the torques applied where a drive's hardware would, at the
        # frame, not whenever this process got the CPU to handle it (the wait is recorded as queue_us).
        handled = time.monotonic_ns()
        wait = int((time.time() - timestamp) * 1e9) if timestamp else 0
        wait = min(max(wait, 0), MAX_QUEUE_NS)
        t = handled - wait
        if self._last_sync_ns is not None and t <= self._last_sync_ns:
            t = self._last_sync_ns + 1  # in order, whatever the timestamps say
        self._queue_us = wait * 1e-3 if timestamp else np.nan
        self.sync_count += 1
        self._last_sync_ns = t
        if self._t_first_sync is None:
            self._t_first_sync = t
            self._sent_at_first_sync = dict(getattr(self.bus, "sent_frames", {}))
        if self._sync_lost:
            self._sync_lost = False
            self._event("sync_back", sync_count=self.sync_count)
        sim = self.sim
        if self._cw_changed:
            self._cw_changed = False
            self._apply_controlword(t)
        if self._inject_code:
            code, self._inject_code = self._inject_code, 0
            self._emcy_override = code
            sim.inject_fault(t, X.fault_from_code(code) if X.fault_from_code(code) != FaultCode.NONE
                             else FaultCode.INTERNAL)
            self._event("injected_fault", code=code)
        sim.read(t, self.sample)
        if sim.state == S.OPERATION_ENABLED and all(self._rx_fresh):
            np.clip(self.torque_permille, -self._max_permille, self._max_permille, out=self.torque_permille)
            np.multiply(self.torque_permille, self._rated_n / 1000.0, out=self.force_n)
            sim.write(self.force_n, t)
        self._check_faults()
        frames = self._tp_frames
        c = self.sample.counts
        bus, lock = self.bus, self.network.send_lock
        with lock:
            for k in range(3):
                st, data, msg = frames[k]
                st.pack_into(data, 0, int(c[2 * k]), int(c[2 * k + 1]))
                bus.send(msg)
            sw = X.statusword(sim.state)
            if sw != self._sw_sent:
                for st, data, msg in frames[3:]:
                    st.pack_into(data, 0, *([sw] * (len(data) // 2)))
                    bus.send(msg)
                self._sw_sent = sw
        self._record(t)

    def _apply_controlword(self, t: int) -> None:
        sim = self.sim
        cmds = [X.command_from_controlword(int(w), self._cw_prev, sim.state) for w in self.cw]
        self._cw_prev = int(self.cw[0])
        # one power stage for the six axes: the most restrictive command wins
        order = (C.FAULT_RESET, C.QUICK_STOP, C.DISABLE_VOLTAGE, C.SHUTDOWN, C.DISABLE_OPERATION, C.SWITCH_ON,
                 C.ENABLE_OPERATION)
        present = [c for c in cmds if c is not None]
        if not present:
            return
        cmd = min(present, key=order.index)
        before = sim.state
        if cmd == C.ENABLE_OPERATION and before == S.READY_TO_SWITCH_ON:
            sim.command(C.SWITCH_ON, t)  # 0x000F from READY_TO_SWITCH_ON: transitions 3 + 4
        if cmd == C.ENABLE_OPERATION and any(self._mode != M.MODE_CST):
            return  # no mode of operation set: the drive does not enable (check 0x6061 before enabling)
        sim.command(cmd, t)
        if sim.state == S.OPERATION_ENABLED and before != S.OPERATION_ENABLED:
            self._rx_fresh = [False, False]  # the brakes hold until the first torques after enabling
        if cmd == C.FAULT_RESET and sim.state == S.SWITCH_ON_DISABLED and before == S.FAULT:
            self._emcy_override = 0
            self._hb_lost = self._sync_lost = False

    def _check_faults(self) -> None:
        sim = self.sim
        st, code = sim.state, sim.fault_code
        if st in (S.FAULT, S.FAULT_REACTION_ACTIVE) and self._fault == FaultCode.NONE:
            self._fault = code
            self.error_code = self._emcy_override or X.emcy_code(code)
            self.node.emcy.send(self.error_code, X.error_register(self.error_code), bytes([0]))
            self._event("emcy", code=self.error_code, fault=code.name, state=st.name)
        elif st not in (S.FAULT, S.FAULT_REACTION_ACTIVE) and self._fault != FaultCode.NONE:
            self._fault = FaultCode.NONE
            self.error_code = 0
            self.node.emcy.reset()
            self._event("emcy_reset")
        if st != self._state:
            self._event("state", state=st.name)
            self._state = st

    def _master_lost(self, t: int, why: str, code: int) -> None:
        """The axes' own reaction to a lost master (0x6007): 1 fault (quick-stop ramp, brakes), 2 disable
        voltage, 3 quick stop, 0 nothing."""
        opt = self._abort_option
        self._sync_lost = self._hb_lost = True  # one master, one reaction: the other watchdog does not repeat it
        self._event("master_lost", why=why, at_ns=int(t), reaction=opt, state=self.sim.state.name,
                    brakes=self.sim.brakes_engaged, sync_count=self.sync_count)
        self._reacting = True
        self._reaction_t = time.monotonic_ns()
        if opt == 1:
            self._emcy_override = code
            self.sim.fault_reaction(t, FaultCode.COMMUNICATION)
        elif opt == 2:
            self.sim.command(C.DISABLE_VOLTAGE, t)
        elif opt == 3:
            self.sim.command(C.QUICK_STOP, t)
        self._check_faults()

    # ------------------------------------------------------------------ records
    def _record(self, t: int) -> None:
        sim = self.sim
        plant = sim.plant
        if self._ring is not None:
            self._ring.write(self.sync_count, t, plant.pose, sim.true_lengths, plant.dist)
        if self._rec is None:
            return
        r = self._rows[self._n_rows]
        r[0], r[1] = self.sync_count, t
        r[2:8] = plant.pose
        r[8:14] = sim.true_lengths
        r[14:23] = plant.dist
        r[23:29] = self.sample.counts
        r[29:35] = plant.u_app
        r[35] = int(sim.state)
        r[36] = self._queue_us
        r[37] = (time.monotonic_ns() - t) * 1e-3
        self._n_rows += 1
        if self._n_rows == len(self._rows):
            self._flush()

    def _flush(self) -> None:
        if self._rec is not None and self._n_rows:
            self._rec.write(self._rows[:self._n_rows].tobytes())
            self._rec.flush()
        self._n_rows = 0

    # ------------------------------------------------------------------ the loop
    def housekeeping(self, now: int) -> None:
        sim = self.sim
        last, self._last_house_ns = self._last_house_ns, now
        if last is not None and now - last > WATCH_GAP_NS:
            # this process did not run (a stall of the machine): the watchdogs' timers stood still meanwhile,
            # since no SYNC or heartbeat could have been taken in (they wait in the socket, handled next)
            gap = now - last
            if self._last_sync_ns is not None:
                self._last_sync_ns = min(now, self._last_sync_ns + gap)
            if self._last_hb_ns is not None:
                self._last_hb_ns = min(now, self._last_hb_ns + gap)
            self.stalls += 1
        if self._reacting and sim.brakes_engaged:
            self._reacting = False
            self._event("at_rest", state=sim.state.name, brakes=True, sync_count=self.sync_count,
                        after_ms=round((now - self._reaction_t) * 1e-6, 3),
                        leg_speed_max_mps=float(np.abs(sim.plant.state[6:12]).max()))
        if self._pdo_ready and self.node.nmt._state == OPERATIONAL:
            if (self._last_sync_ns is not None and self._sync_loss_cycles and not self._sync_lost
                    and now - self._last_sync_ns > self._sync_loss_cycles * self.period_ns):
                self._sync_lost = True
                self._master_lost(self._last_sync_ns + self._sync_loss_cycles * self.period_ns,
                                  f"no SYNC for {self._sync_loss_cycles} cycles", X.EMCY_COMMUNICATION)
            if self._hb_cob is not None and self._last_hb_ns is not None and not self._hb_lost:
                limit = self._hb_limit_ns
                if limit and now - self._last_hb_ns > limit:
                    self._hb_lost = True
                    self._master_lost(self._last_hb_ns + limit, "master heartbeat lost", X.EMCY_HEARTBEAT)
        if self.cfg.inject_at_s is not None and not self._injected_at_start and self._t_first_sync is not None \
                and now - self._t_first_sync >= self.cfg.inject_at_s * 1e9:
            self._injected_at_start = True
            self._inject_code = self.cfg.inject_code
        t_plant = sim.time_ns
        if t_plant is not None and now - t_plant > PLANT_IDLE_NS:
            # no SYNC for a while (none yet, a lost master, a stopped one): the plant runs on this clock by
            # itself, so that a quick stop or a fault reaction ends; while SYNCs come, each one integrates
            # it up to the frame's arrival, exactly, where the encoders latch and the torques change
            sim.prepare(now - PLANT_LEAD_NS // 2)
            self._check_faults()

    def run(self) -> int:
        bus, net = self.bus, self.network
        t_end = None if self.cfg.duration_s is None else time.monotonic_ns() + int(self.cfg.duration_s * 1e9)
        while not self.stop:
            try:
                msg = bus.recv(RECV_TIMEOUT_S)
            except Exception as e:  # noqa: BLE001 -- a broken bus ends the node, with a reason
                self._event("bus_error", error=str(e))
                sys.stderr.write(f"spm drive-node: bus error: {e}\n")
                return 1
            if msg is not None and not msg.is_error_frame and not msg.is_remote_frame:
                if self._t_first_sync is not None:  # the bus as it carries the run (every frame, the node's too)
                    key = (msg.arbitration_id, msg.dlc)
                    self._frames[key] = self._frames.get(key, 0) + 1
                net.notify(msg.arbitration_id, msg.data, msg.timestamp)
            now = time.monotonic_ns()
            self.housekeeping(now)
            while not self.commands.empty():
                cmd = self.commands.get_nowait()
                if cmd == "reset":
                    self._reset_rig()
                    sys.stdout.write(json.dumps({"reset": True}) + "\n")
                    sys.stdout.flush()
                elif cmd == "quit":
                    self.stop = True
            if t_end is not None and now >= t_end:
                break
        return 0

    def bus_report(self) -> dict:
        """The frames this node heard on the bus from its first SYNC on, per cycle, and the load they make.

        The frames heard (the master's) and, on the duplex udp_multicast bus, the node's own as its
        bus counts them sent: the whole bus. Bits per frame are worst-case stuffed
        (``mapping.frame_bits``).
        """
        cycles = self.sync_count
        span_ns = (self._last_sync_ns - self._t_first_sync) if self._t_first_sync is not None and \
            self._last_sync_ns is not None else 0
        heard = dict(self._frames)
        sent = getattr(self.bus, "sent_frames", None)  # a duplex bus: the node's own frames are not heard back
        if sent is not None:
            for key, n in sent.items():
                heard[key] = heard.get(key, 0) + n - self._sent_at_first_sync.get(key, 0)
        frames = sum(heard.values())
        bits = sum(M.frame_bits(dlc) * n for (cob, dlc), n in heard.items())
        names = {0x080: "SYNC", 0x700: "heartbeat", 0x080 + self.cfg.node_id: "EMCY", 0x580: "SDO tx", 0x600: "SDO rx",
                 0x000: "NMT"}
        by = {}
        for (cob, dlc), n in sorted(heard.items()):
            name = names.get(cob) or names.get(cob & 0x780) or ("PDO" if 0x180 <= cob < 0x580 else "other")
            by[f"0x{cob:03X} {name} ({dlc} B)"] = n
        rate = self.cfg.transport.bitrate_bps
        return {"cycles": cycles, "span_s": round(span_ns * 1e-9, 3), "frames": frames,
                "frames_per_cycle": round(frames / cycles, 3) if cycles else None,
                "bits_per_cycle": round(bits / cycles, 1) if cycles else None,
                "bus_load": round(bits / (rate * span_ns * 1e-9), 4) if span_ns > 0 else None,
                "bitrate_bps": rate, "by_frame": by}

    def close(self) -> None:
        if self.run_dir is not None:
            (self.run_dir / "drive_node_bus.json").write_text(json.dumps(self.bus_report(), indent=1) + "\n")
        self._flush()
        self.node.nmt.stop_heartbeat()
        self._event("stopped", sync_count=self.sync_count, stalls=self.stalls)
        for f in (self._rec, self._events):
            if f is not None:
                f.close()
        if self._ring is not None:
            self._ring.close()


# ====================================================================== command line
def _number(option: str, text, cast=float):
    try:
        return cast(text, 0) if cast is int else cast(text)
    except (TypeError, ValueError):
        raise OptionError(option, text, f"must be {'an integer' if cast is int else 'a number'}") from None


def config_from_args(a) -> NodeConfig:
    opts = {"interface": a.interface, "bitrate": a.bitrate, "port": a.port}
    if a.channel is not None:
        opts["channel"] = a.channel
    if a.netns is not None:
        opts["netns"] = a.netns
    if a.run_dir is not None:
        from servo_loop.run_setup import check_dir_option

        check_dir_option("--run-dir", a.run_dir)
    code = _number("--inject-code", a.inject_code, int)
    if not 0x1000 <= code <= 0xFFFF:
        raise OptionError("--inject-code", a.inject_code, "must be an EMCY error code in [0x1000, 0xFFFF]")
    prio = _number("--rt-priority", a.rt_priority, int)
    if not 0 <= prio <= 99:
        raise OptionError("--rt-priority", a.rt_priority, "must be a SCHED_FIFO priority in [0, 99] (0: normal)")
    try:
        transport = T.TransportSpec.from_options(opts)
    except OptionError as e:  # named by the key; here the key is a command-line option
        raise e.renamed(f"--{e.name.replace('_', '-')}") from None
    return NodeConfig(transport=transport, node_id=_number("--node-id", a.node_id, int),
                      run_dir=a.run_dir, disturbance=a.disturbance,
                      payload_error=_number("--payload-error", a.payload_error),
                      inject_at_s=None if a.inject_at is None else _number("--inject-at", a.inject_at),
                      inject_code=code, control=a.control,
                      duration_s=None if a.duration is None else _number("--duration", a.duration), rt_priority=prio,
                      cpu=None if a.cpu is None else _number("--cpu", a.cpu, int))


def serve(cfg: NodeConfig) -> int:
    """Run a node until SIGTERM/SIGINT, ``quit`` or ``--duration``; prints one JSON ready line first."""
    if cfg.cpu is not None:
        os.sched_setaffinity(0, {cfg.cpu})
    rt_priority = cfg.rt_priority
    if rt_priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
        except OSError as e:
            raise T.TransportSetupError(f"cannot run the drive node at SCHED_FIFO {rt_priority}: {e.strerror}") from None
    if cfg.run_dir:
        Path(cfg.run_dir).mkdir(parents=True, exist_ok=True)
    bus = T.open_bus(cfg.transport, side="node")
    node = None
    try:
        node = DriveNode(cfg, bus)

        def _stop(signum, frame):
            node.stop = True

        signal.signal(signal.SIGTERM, _stop)
        signal.signal(signal.SIGINT, _stop)
        if cfg.control:
            def _stdin():
                for line in sys.stdin:
                    node.commands.put(line.strip())
                node.commands.put("quit")

            threading.Thread(target=_stdin, daemon=True).start()
        sys.stdout.write(json.dumps({"event": "ready", "role": "drive_node", "ready": True, "node_id": cfg.node_id,
                                     "pid": os.getpid(),
                                     "transport": cfg.transport.describe(),
                                     "ring": str(node._ring.path) if node._ring else None}) + "\n")
        sys.stdout.flush()
        return node.run()
    finally:
        if node is not None:
            node.close()
        bus.shutdown()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m hil.drive_node", description=__doc__.splitlines()[0])
    add_arguments(p)
    a = p.parse_args(argv)
    try:
        return serve(config_from_args(a))
    except (ValidationError, SetupError) as e:
        sys.stderr.write(f"spm drive-node: error: {e}\n")
        return 2


if __name__ == "__main__":
    sys.exit(main())
