"""The six-axis CiA 402 device's process data: object indices, the packed PDO mapping, the bus budget, scaling; pure.

One CANopen node carries all six axes, each axis's CiA 402 objects offset by 0x800 (axis 1
at 0x6000.., axis 6 at 0x8800..), because six nodes cannot fit the bus: every node needs at
least one TPDO of its own each cycle, and six position TPDOs plus the torque RPDOs and SYNC
are above 80% of 1 Mbit/s at 1 kHz (:func:`six_node_layout`). One device can pack:

* RPDO1, RPDO2 (synchronous, every cycle): the target torques of axes 1-3 and 4-6, 6 bytes each;
* TPDO1-3 (transmission type 1, every SYNC): the positions of axes 1-2, 3-4, 5-6, 8 bytes each;
* RPDO3, RPDO4 (sent on change): the controlwords of axes 1-4 and 5-6;
* TPDO4, TPDO5 (transmission type 0, at a SYNC only when one changed): the statuswords 1-4, 5-6.

Bits on the wire (classic CAN, base frame, worst-case stuffing): SOF to CRC is ``34 + 8 n``
bits, stuffed at worst every 4 bits after the first (``floor((34 + 8 n - 1) / 4)``), then 13
bits of CRC delimiter, ACK slot and delimiter, EOF and intermission. The load is bits per
cycle over ``bitrate * cycle``; :func:`check_budget` refuses more than 80%.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from spm_model import OptionError

N_AXES = 6
AXIS_OFFSET = 0x800
MAX_BUS_LOAD = 0.80

# ---------------------------------------------------------------------------------- CiA 402 objects (axis 1)
ABORT_CONNECTION_OPTION = 0x6007  # INT16: what the axis does when the link to the master is lost
ERROR_CODE = 0x603F  # UNSIGNED16
CONTROLWORD = 0x6040  # UNSIGNED16
STATUSWORD = 0x6041  # UNSIGNED16
QUICK_STOP_OPTION = 0x605A  # INT16
MODES_OF_OPERATION = 0x6060  # INT8
MODES_DISPLAY = 0x6061  # INT8
POSITION_ACTUAL = 0x6064  # INT32, counts
TARGET_TORQUE = 0x6071  # INT16, per mille of the rated torque (here: rated force)
MAX_TORQUE = 0x6072  # UNSIGNED16, per mille
RATED_TORQUE = 0x6076  # UNSIGNED32, mNm (for a linear actuator: mN of rated force)
TORQUE_ACTUAL = 0x6077  # INT16, per mille
QUICK_STOP_DECELERATION = 0x6085  # UNSIGNED32, counts/s^2
MODE_CST = 10  # cyclic synchronous torque
QUICK_STOP_RAMP_THEN_DISABLED = 2  # 0x605A: slow down on the quick-stop ramp, then SWITCH_ON_DISABLED
ABORT_FAULT = 1  # 0x6007: connection loss -> fault (reaction: quick-stop ramp, brakes)

# ---------------------------------------------------------------------------------- CiA 301 objects
SYNC_COB_ID = 0x1005
CYCLE_PERIOD = 0x1006  # UNSIGNED32, us
HEARTBEAT_CONSUMER = 0x1016  # ARRAY of UNSIGNED32: node id << 16 | time (ms)
HEARTBEAT_PRODUCER = 0x1017  # UNSIGNED16, ms
RPDO_COMM, RPDO_MAP, TPDO_COMM, TPDO_MAP = 0x1400, 0x1600, 0x1800, 0x1A00

# ---------------------------------------------------------------------------------- manufacturer objects
SIM_CONTROL = 0x2000  # the simulated node's test port (record)
SIM_INJECT_CODE = 1  # UNSIGNED16: write an EMCY code; the node faults with it at the next SYNC
SIM_SYNC_LOSS_CYCLES = 2  # UNSIGNED16: missed SYNC cycles before the node's own fault reaction (0: off)
SIM_SYNC_COUNT = 3  # UNSIGNED32, ro: SYNCs the node has answered


def axis_index(base: int, axis: int) -> int:
    """Object index of ``base`` (an axis-1 CiA 402 index, 0x6000-0x67FF) for ``axis`` 0..5."""
    if not (0 <= axis < N_AXES) or not (0x6000 <= base < 0x6800):
        raise ValueError(f"axis {axis} / index 0x{base:04X} outside the six-axis device profile area")
    return base + axis * AXIS_OFFSET


# ---------------------------------------------------------------------------------- the PDO layout
@dataclass(frozen=True)
class Pdo:
    """One PDO: which direction, its number (1-based), COB-ID base, transmission type, mapped objects."""

    direction: str  # "rx" (master -> drive) or "tx" (drive -> master)
    number: int  # 1-based: RPDOn at 0x1400 + n - 1, TPDOn at 0x1800 + n - 1
    cob_base: int  # COB-ID = cob_base + node id
    trans_type: int  # TPDO: 1 every SYNC, 0 at a SYNC when changed; RPDO: 1 = acts at the next SYNC
    objects: tuple  # ((index, subindex, bits), ...)
    cyclic: bool  # on the bus every cycle (True) or only on change (False)

    @property
    def dlc(self) -> int:
        return sum(b for _, _, b in self.objects) // 8

    @property
    def comm_index(self) -> int:
        return (RPDO_COMM if self.direction == "rx" else TPDO_COMM) + self.number - 1

    @property
    def map_index(self) -> int:
        return (RPDO_MAP if self.direction == "rx" else TPDO_MAP) + self.number - 1

    def cob_id(self, node_id: int) -> int:
        return self.cob_base + node_id


def _axes(base: int, bits: int, axes) -> tuple:
    return tuple((axis_index(base, a), 0, bits) for a in axes)


PACKED_LAYOUT = (
    Pdo("rx", 1, 0x200, 1, _axes(TARGET_TORQUE, 16, (0, 1, 2)), True),
    Pdo("rx", 2, 0x300, 1, _axes(TARGET_TORQUE, 16, (3, 4, 5)), True),
    Pdo("rx", 3, 0x400, 1, _axes(CONTROLWORD, 16, (0, 1, 2, 3)), False),
    Pdo("rx", 4, 0x500, 1, _axes(CONTROLWORD, 16, (4, 5)), False),
    Pdo("tx", 1, 0x180, 1, _axes(POSITION_ACTUAL, 32, (0, 1)), True),
    Pdo("tx", 2, 0x280, 1, _axes(POSITION_ACTUAL, 32, (2, 3)), True),
    Pdo("tx", 3, 0x380, 1, _axes(POSITION_ACTUAL, 32, (4, 5)), True),
    Pdo("tx", 4, 0x480, 0, _axes(STATUSWORD, 16, (0, 1, 2, 3)), False),
    # outside the predefined connection set (which has TPDO1-4): a free identifier on this bus
    Pdo("tx", 5, 0x4C0, 0, _axes(STATUSWORD, 16, (4, 5)), False),
)


def pdos(layout=PACKED_LAYOUT, direction: str | None = None, cyclic: bool | None = None) -> tuple:
    return tuple(p for p in layout if (direction is None or p.direction == direction)
                 and (cyclic is None or p.cyclic == cyclic))


def where_is(index: int, layout=PACKED_LAYOUT) -> tuple[Pdo, int]:
    """The PDO that carries object ``index`` and its byte offset in it."""
    for p in layout:
        off = 0
        for i, _, bits in p.objects:
            if i == index:
                return p, off
            off += bits // 8
    raise KeyError(f"0x{index:04X} is not mapped")


# ---------------------------------------------------------------------------------- the bus budget
SOF_TO_CRC_FIXED_BITS = 34  # SOF 1, identifier 11, RTR 1, IDE 1, r0 1, DLC 4, CRC 15
TRAILER_BITS = 13  # CRC delimiter 1, ACK slot 1, ACK delimiter 1, EOF 7, intermission 3


def frame_bits(dlc: int) -> int:
    """Bits of a classic CAN base frame with ``dlc`` data bytes, worst-case bit stuffing, plus intermission."""
    if not (isinstance(dlc, int) and 0 <= dlc <= 8):
        raise ValueError(f"a classic CAN frame carries 0..8 bytes, not {dlc!r}")
    stuffed = SOF_TO_CRC_FIXED_BITS + 8 * dlc
    return stuffed + (stuffed - 1) // 4 + TRAILER_BITS


@dataclass(frozen=True)
class BusBudget:
    """The bus load of a mapping: every-cycle frames, periodic ones averaged, and the worst cycle.

    ``load`` (a fraction) is what :func:`check_budget` limits: the cyclic frames (SYNC, the
    cyclic PDOs) plus the periodic ones (heartbeats) averaged over their period.
    ``peak_cycle_load`` adds the larger group of on-change frames (the controlwords of a
    command, or the statuswords of the answer: never in the same cycle, since a command waits
    for its answer) and every periodic frame at once: the cycle where they all coincide.
    """

    bitrate_bps: int
    cycle_s: float
    cyclic_frames: tuple  # dlc of each frame sent every cycle
    periodic_frames: tuple  # (dlc, period_s)
    event_groups: tuple  # tuples of dlc that go out together on change

    @property
    def frames_per_cycle(self) -> int:
        return len(self.cyclic_frames)

    @property
    def cyclic_bits(self) -> int:
        return sum(frame_bits(d) for d in self.cyclic_frames)

    @property
    def bits_per_cycle(self) -> float:
        periodic = sum(frame_bits(d) * self.cycle_s / p for d, p in self.periodic_frames)
        return self.cyclic_bits + periodic

    @property
    def capacity_bits(self) -> float:
        return self.bitrate_bps * self.cycle_s

    @property
    def load(self) -> float:
        return self.bits_per_cycle / self.capacity_bits

    @property
    def peak_cycle_load(self) -> float:
        events = max((sum(frame_bits(d) for d in g) for g in self.event_groups), default=0)
        periodic = sum(frame_bits(d) for d, _ in self.periodic_frames)
        return (self.cyclic_bits + events + periodic) / self.capacity_bits

    def as_dict(self) -> dict:
        return {"bitrate_bps": self.bitrate_bps, "cycle_us": round(self.cycle_s * 1e6, 3),
                "frames_per_cycle": self.frames_per_cycle, "bits_per_cycle": round(self.bits_per_cycle, 1),
                "bus_load": round(self.load, 4), "peak_cycle_load": round(self.peak_cycle_load, 4)}

    def describe(self) -> str:
        return (f"{self.frames_per_cycle} frames and {self.bits_per_cycle:.0f} bits per {self.cycle_s * 1e6:g} us cycle "
                f"at {self.bitrate_bps / 1e6:g} Mbit/s: bus load {self.load:.1%} (worst cycle "
                f"{self.peak_cycle_load:.1%})")


def layout_budget(bitrate_bps: int, cycle_s: float, layout=PACKED_LAYOUT, heartbeat_s: float = 0.01,
                  n_heartbeats: int = 2, sync_dlc: int = 0) -> BusBudget:
    """The budget of ``layout``: SYNC and the cyclic PDOs every cycle, the heartbeats of node and master."""
    cyclic = (sync_dlc,) + tuple(p.dlc for p in layout if p.cyclic)
    periodic = tuple((1, heartbeat_s) for _ in range(n_heartbeats)) if heartbeat_s > 0 else ()
    groups = tuple(tuple(p.dlc for p in layout if not p.cyclic and p.direction == d) for d in ("rx", "tx"))
    return BusBudget(bitrate_bps, cycle_s, cyclic, periodic, tuple(g for g in groups if g))


def per_axis_layout() -> BusBudget:
    """The naive mapping, for comparison: per axis one RPDO (controlword + torque, 4 bytes) and one TPDO
    (statusword + position, 6 bytes) every cycle, plus SYNC, at 1 Mbit/s and 1 ms."""
    return BusBudget(1_000_000, 1e-3, (0,) + (4,) * N_AXES + (6,) * N_AXES, (), ())


def six_node_layout() -> BusBudget:
    """Six single-axis nodes, packed as far as they can be: the torques in two RPDOs that every node
    reads (dummy entries for the others'), but a position TPDO (4 bytes) of each node's own."""
    return BusBudget(1_000_000, 1e-3, (0, 6, 6) + (4,) * N_AXES, (), ())


def check_budget(budget: BusBudget, limit: float = MAX_BUS_LOAD, name: str = "bus load", value=None) -> BusBudget:
    """``budget`` if its load is at most ``limit``; else a one-line OptionError.

    ``name`` and ``value``: the setting the error names (the caller's option and the value
    given, ``--drive-option`` ``bitrate=500000``); by default the load itself.
    """
    if budget.load > limit:
        raise OptionError(name, f"{budget.load:.1%}" if value is None else value,
                          f"gives a bus load of {budget.load:.1%}, above the {limit:.0%} allowed: {budget.describe()}; "
                          "raise the bit rate or the cycle time")
    return budget


# ---------------------------------------------------------------------------------- scaling
INT16_MIN, INT16_MAX = -32768, 32767


def permille(force_n: float, rated_force_n: float) -> int:
    """Target torque 0x6071 for ``force_n``: per mille of the rated force, rounded, clamped to INT16."""
    v = int(math.floor(1000.0 * force_n / rated_force_n + 0.5))
    return INT16_MIN if v < INT16_MIN else INT16_MAX if v > INT16_MAX else v


def force_from_permille(value: int, rated_force_n: float) -> float:
    """The force (N) a target torque of ``value`` per mille commands."""
    return value * rated_force_n / 1000.0


def unwrap_int32(raw: int, last_raw: int, accumulated: int) -> int:
    """Extend a 32-bit position to int64 by accumulating its wrapped difference from ``last_raw``."""
    d = (raw - last_raw + 0x80000000) % 0x100000000 - 0x80000000
    return accumulated + d
