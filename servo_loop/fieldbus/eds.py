"""The shipped EDS of the six-axis drive node (``data/spm_hexapod.eds``): rendered from the mapping, parsed by canopen.

``render_eds()`` writes the CiA 306 electronic data sheet from :mod:`.mapping` (the objects of
each axis at 0x800 offsets, the PDO parameters with the packed mapping as defaults, the
heartbeat and SYNC objects, the simulated node's test port 0x2000); the file in ``data/`` is
its output, and a test keeps the two identical. ``python -m servo_loop.fieldbus.eds`` rewrites
it. ``EDS_PATH`` is what a ``canopen.LocalNode`` (the drive node) and a ``canopen.RemoteNode``
(the master) are built from.
"""

from __future__ import annotations

import sys
from pathlib import Path

from spm_model import default_params

from . import mapping as M

EDS_PATH = Path(__file__).with_name("data") / "spm_hexapod.eds"

UNSIGNED8, UNSIGNED16, UNSIGNED32, INTEGER8, INTEGER16, INTEGER32 = 0x0005, 0x0006, 0x0007, 0x0002, 0x0003, 0x0004
VAR, ARRAY, RECORD = 0x7, 0x8, 0x9


def _hex(v: int) -> str:
    return f"0x{v:X}" if v >= 0 else str(v)


class _Writer:
    def __init__(self):
        self.lines: list[str] = []
        self.indices: list[int] = []

    def section(self, name: str, **items) -> None:
        self.lines.append(f"[{name}]")
        for k, v in items.items():
            self.lines.append(f"{k}={v}")
        self.lines.append("")

    def var(self, index: int, name: str, dtype: int, access: str, default=None, pdo: bool = False,
            sub: int | None = None) -> None:
        items = {"ParameterName": name, "ObjectType": _hex(VAR), "DataType": f"0x{dtype:04X}", "AccessType": access}
        if default is not None:
            items["DefaultValue"] = default if isinstance(default, str) else _hex(default)
        items["PDOMapping"] = "1" if pdo else "0"
        self.section(f"{index:04X}" if sub is None else f"{index:04X}sub{sub:X}", **items)
        if sub is None:
            self.indices.append(index)

    def record(self, index: int, name: str, subs: list, kind: int = RECORD) -> None:
        """``subs``: (sub, name, dtype, access, default); sub 0 is the number of entries, added here."""
        self.section(f"{index:04X}", ParameterName=name, ObjectType=_hex(kind), SubNumber=str(len(subs) + 1))
        self.var(index, "Highest sub-index supported", UNSIGNED8, "ro", max(s[0] for s in subs), sub=0)
        for sub, sname, dtype, access, default in subs:
            self.var(index, sname, dtype, access, default, sub=sub)
        self.indices.append(index)


def render_eds(node_id_default: int = 2) -> str:
    """The EDS text (CiA 306), deterministic; defaults from the paper's actuator."""
    act = default_params().actuator
    q = act.metres_per_count
    rated_mn = int(round(act.rated_force_n * 1000))
    max_permille = int(round(1000 * act.peak_force_n / act.rated_force_n))
    qs_decel_counts = int(round(8.0 / q))  # hil.plant.PlantConfig.quick_stop_decel_mps2, in counts/s^2
    w = _Writer()
    w.section("FileInfo", FileName=EDS_PATH.name, FileVersion="1", FileRevision="0", EDSVersion="4.0",
              Description="stewart-rt six-axis CiA 402 drive node (the simulated plant behind CANopen)",
              CreationTime="12:00PM", CreationDate="12-16-2026", CreatedBy="stewart-rt",
              ModificationTime="12:00PM", ModificationDate="12-16-2026", ModifiedBy="stewart-rt")
    rates = {f"BaudRate_{r}": "1" if r in (125, 250, 500, 1000) else "0" for r in (10, 20, 50, 125, 250, 500, 800, 1000)}
    w.section("DeviceInfo", VendorName="stewart-rt", VendorNumber="0x0", ProductName="SPM hexapod drive (6 axes)",
              ProductNumber="0x1", RevisionNumber="0x1", OrderCode="spm-hexapod", **rates,
              SimpleBootUpMaster="0", SimpleBootUpSlave="1", Granularity="8", DynamicChannelsSupported="0",
              CompactPDO="0", GroupMessaging="0", NrOfRXPDO=str(len(M.pdos(direction="rx"))),
              NrOfTXPDO=str(len(M.pdos(direction="tx"))), LSS_Supported="0")
    w.section("DummyUsage", **{f"Dummy000{i}": "0" for i in range(1, 8)})
    w.section("Comments", Lines="3",
              Line1="Axis n (1..6) has its CiA 402 objects at 0x6000 + (n - 1) * 0x800.",
              Line2="Target torque 0x6071 is per mille of the rated force 0x6076 (mN): a linear actuator.",
              Line3="0x2000 is the simulated node's test port (fault injection, SYNC-loss reaction).")
    body = _Writer()
    body.var(0x1000, "Device type", UNSIGNED32, "ro", 0x00020192)  # CiA 402, servo drive
    body.var(0x1001, "Error register", UNSIGNED8, "ro", 0, pdo=True)
    body.var(M.SYNC_COB_ID, "COB-ID SYNC", UNSIGNED32, "rw", 0x80)
    body.var(M.CYCLE_PERIOD, "Communication cycle period", UNSIGNED32, "rw", 0)
    body.var(0x1014, "COB-ID EMCY", UNSIGNED32, "rw", "$NODEID+0x80")
    body.record(M.HEARTBEAT_CONSUMER, "Consumer heartbeat time", [(1, "Consumer heartbeat time 1", UNSIGNED32, "rw", 0)],
                kind=ARRAY)
    body.var(M.HEARTBEAT_PRODUCER, "Producer heartbeat time", UNSIGNED16, "rw", 0)
    body.record(0x1018, "Identity object", [(1, "Vendor-ID", UNSIGNED32, "ro", 0), (2, "Product code", UNSIGNED32, "ro", 1),
                                            (3, "Revision number", UNSIGNED32, "ro", 1),
                                            (4, "Serial number", UNSIGNED32, "ro", 0)])
    for p in M.PACKED_LAYOUT:
        kind = "RPDO" if p.direction == "rx" else "TPDO"
        comm = [(1, "COB-ID used by PDO", UNSIGNED32, "rw", f"$NODEID+0x{p.cob_base:X}"),
                (2, "Transmission type", UNSIGNED8, "rw", p.trans_type)]
        if p.direction == "tx":
            comm += [(3, "Inhibit time", UNSIGNED16, "rw", 0), (5, "Event timer", UNSIGNED16, "rw", 0)]
        body.record(p.comm_index, f"{kind} communication parameter {p.number}", comm)
    for p in M.PACKED_LAYOUT:
        kind = "RPDO" if p.direction == "rx" else "TPDO"
        entries = [(k + 1, f"Mapping entry {k + 1}", UNSIGNED32, "rw",
                    (p.objects[k][0] << 16 | p.objects[k][1] << 8 | p.objects[k][2]) if k < len(p.objects) else 0)
                   for k in range(8)]
        body.section(f"{p.map_index:04X}", ParameterName=f"{kind} mapping parameter {p.number}",
                     ObjectType=_hex(RECORD), SubNumber="9")
        body.var(p.map_index, "Number of mapped objects", UNSIGNED8, "rw", len(p.objects), sub=0)
        for sub, sname, dtype, access, default in entries:
            body.var(p.map_index, sname, dtype, access, default, sub=sub)
        body.indices.append(p.map_index)
    body.record(M.SIM_CONTROL, "Simulation test port", [
        (M.SIM_INJECT_CODE, "Inject fault (EMCY code)", UNSIGNED16, "rw", 0),
        (M.SIM_SYNC_LOSS_CYCLES, "SYNC-loss reaction after cycles", UNSIGNED16, "rw", 250),
        (M.SIM_SYNC_COUNT, "SYNCs answered", UNSIGNED32, "ro", 0)])
    for a in range(M.N_AXES):
        n = a + 1

        def ax(base):
            return M.axis_index(base, a)

        body.var(ax(M.ABORT_CONNECTION_OPTION), f"Abort connection option code axis {n}", INTEGER16, "rw", M.ABORT_FAULT)
        body.var(ax(M.ERROR_CODE), f"Error code axis {n}", UNSIGNED16, "ro", 0, pdo=True)
        body.var(ax(M.CONTROLWORD), f"Controlword axis {n}", UNSIGNED16, "rw", 0, pdo=True)
        body.var(ax(M.STATUSWORD), f"Statusword axis {n}", UNSIGNED16, "ro", 0, pdo=True)
        body.var(ax(M.QUICK_STOP_OPTION), f"Quick stop option code axis {n}", INTEGER16, "rw",
                 M.QUICK_STOP_RAMP_THEN_DISABLED)
        body.var(ax(M.MODES_OF_OPERATION), f"Modes of operation axis {n}", INTEGER8, "rw", 0, pdo=True)
        body.var(ax(M.MODES_DISPLAY), f"Modes of operation display axis {n}", INTEGER8, "ro", 0, pdo=True)
        body.var(ax(M.POSITION_ACTUAL), f"Position actual value axis {n}", INTEGER32, "ro", 0, pdo=True)
        body.var(ax(M.TARGET_TORQUE), f"Target torque axis {n}", INTEGER16, "rw", 0, pdo=True)
        body.var(ax(M.MAX_TORQUE), f"Max torque axis {n}", UNSIGNED16, "rw", max_permille)
        body.var(ax(M.RATED_TORQUE), f"Motor rated torque axis {n}", UNSIGNED32, "rw", rated_mn)
        body.var(ax(M.TORQUE_ACTUAL), f"Torque actual value axis {n}", INTEGER16, "ro", 0, pdo=True)
        body.var(ax(M.QUICK_STOP_DECELERATION), f"Quick stop deceleration axis {n}", UNSIGNED32, "rw",
                 qs_decel_counts)
    mandatory = [0x1000, 0x1001, 0x1018]
    optional = sorted(i for i in body.indices if i < 0x2000 and i not in mandatory) + \
        sorted(i for i in body.indices if i >= 0x6000)
    manufacturer = sorted(i for i in body.indices if 0x2000 <= i < 0x6000)
    for title, idx in (("MandatoryObjects", mandatory), ("OptionalObjects", optional),
                       ("ManufacturerObjects", manufacturer)):
        w.section(title, SupportedObjects=str(len(idx)), **{str(k + 1): f"0x{i:04X}" for k, i in enumerate(idx)})
    return "\n".join(w.lines + body.lines)


def load_object_dictionary(node_id: int, path: str | Path | None = None):
    """The object dictionary of ``path`` (default: the shipped EDS) for ``node_id``, parsed by canopen."""
    from canopen.objectdictionary import import_od

    return import_od(str(path or EDS_PATH), node_id)


def main() -> int:
    EDS_PATH.parent.mkdir(parents=True, exist_ok=True)
    EDS_PATH.write_text(render_eds())
    sys.stdout.write(f"wrote {EDS_PATH}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
