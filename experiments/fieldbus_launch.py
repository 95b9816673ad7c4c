"""``spm launch --drive canopen``: the CAN bus, the drive node as the third process, and the summary's ``drive`` keys.

:func:`plan` (before anything starts) validates the master's ``--drive-option`` settings and
the bus load (refused above 80%), checks that the transport can be set up here (root for the
namespace) and prints the load; it gives the run a CAN namespace and a UDP port of its own
(``spmcan-<pid>-<hex>``, unless the options name them), so that parallel runs never share a
bus. :meth:`FieldbusPlan.bus` creates that namespace for the run and removes it afterwards;
:meth:`FieldbusPlan.node_argv` is the drive node's command line (``python -m hil.drive_node``,
the plant with the run's disturbance and payload error, writing its truth ring and record to
the run directory). :func:`drive_summary` reads what the master (``drive_canopen.json``,
``drive_canopen_times.npz``) and the node (``drive_node_truth.f64``, ``drive_node_bus.json``,
``drive_node_events.jsonl``) recorded.

Every process stays in the root network namespace (zenoh's loopback is there, where the launcher
and ``spm monitor`` reach the servo and the server); only the CAN sockets are created inside the
run's namespace, by the thread that opens them (``servo_loop.fieldbus.transport``): the kernel
keeps a socket in the namespace it was made in, so the CAN-over-IP traffic never leaves it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import secrets
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from servo_loop.fieldbus import transport as T
from servo_loop.fieldbus.canopen_drive import REPORT_NAME, TIMES_NAME, CanopenDriveConfig

NS_PREFIX = T.RUN_NS_PREFIX
#: What spm launch sets unless the options say otherwise: the drive node stands in for drive hardware, and
#: it and the master's receive thread run at SCHED_FIFO 20 (both block between frames, so they cannot
#: starve the machine). At normal priority on this shared 2-core VM the node handled its SYNCs 17 ms
#: late at p50 (2026-12-16) and the loop, fed that old, went unstable within 0.1 s. And the node gets a
#: CPU of its own (node_cpu=auto: the last): at SCHED_FIFO anywhere it woke on each of the master's frames
#: and preempted the sending loop, whose prepare (two RPDOs and the SYNC) then took 555 us at p50 instead
#: of 66 (6.5% of the reads stale instead of 0.9%). The servo loop is left free (servo_cpu=none): pinned
#: to CPU 0 it shared it with another user's process that kept CPU 0 busy, 29-34% of its reads were
#: stale and the supervisor stopped both runs; free, 5-19% and both runs completed (2026-12-16).
LAUNCH_DEFAULTS = {"node_rt_priority": "20", "rx_priority": "20", "node_cpu": "auto"}
NODE_RECORD = "drive_node_truth.f64"
NODE_RECORD_META = "drive_node_truth.json"
NODE_EVENTS = "drive_node_events.jsonl"
NODE_BUS = "drive_node_bus.json"


@dataclass(frozen=True)
class FieldbusPlan:
    """What ``spm launch`` does for a CANopen run: the bus, the node, the options the servo's master gets."""

    cfg: CanopenDriveConfig
    drive_options: dict  # the --drive-option settings of the run, with the namespace and port filled in
    create_netns: bool  # the namespace is the run's own: created and removed by the launcher

    @property
    def spec(self) -> T.TransportSpec:
        return self.cfg.transport

    @property
    def reaction_s(self) -> float:
        """How long the node's own reaction to a lost master can take: its watchdog's time and the ramp, plus 1 s."""
        watch_ns = min([t for t in (self.cfg.sync_loss_cycles * self.cfg.period_ns, self.cfg.consumer_ms * 1_000_000)
                        if t > 0] or [0])
        return watch_ns * 1e-9 + 1.0

    @contextlib.contextmanager
    def bus(self):
        """The run's CAN bus: its namespace created (udp_multicast) for the run, removed after it."""
        made = False
        if self.spec.interface == "udp_multicast" and self.create_netns:
            T.remove_stale_namespaces()
            made = T.create_namespace(self.spec.netns)
        try:
            yield self.spec
        finally:
            if made:
                T.remove_namespace(self.spec.netns)

    def node_argv(self, run_dir: Path, disturbance: str, payload_error: float) -> list[str]:
        o = self.spec.to_options()
        argv = [sys.executable, "-m", "hil.drive_node", "--interface", o["interface"], "--channel", o["channel"],
                "--bitrate", o["bitrate"], "--port", o["port"], "--node-id", str(self.cfg.node_id),
                "--run-dir", str(run_dir), "--disturbance", disturbance, "--payload-error", repr(float(payload_error)),
                "--rt-priority", str(self.cfg.node_rt_priority)]
        if self.spec.netns:
            argv += ["--netns", self.spec.netns]
        if self.cfg.node_cpu is not None:
            argv += ["--cpu", str(self.cfg.node_cpu)]
        if self.cfg.node_inject_at_s is not None:
            argv += ["--inject-at", repr(self.cfg.node_inject_at_s), "--inject-code", hex(self.cfg.node_inject_code)]
        return argv


    def servo_env(self) -> dict | None:
        """The servo's environment: its loop on ``servo_cpu`` (``SPM_SERVO_MAIN_CPU``), or None (inherit)."""
        if self.cfg.servo_cpu is None:
            return None
        return {**os.environ, "SPM_SERVO_MAIN_CPU": str(self.cfg.servo_cpu)}



def plan(drive: str, options: dict, period_ns: int, log=None) -> FieldbusPlan | None:
    """The fieldbus part of a launch (None unless ``--drive canopen``); validated, nothing started.

    Raises ``OptionError`` for a bad setting or a bus load above 80%, ``SetupError`` when the
    transport cannot be set up on this machine (not root for the namespace, no ``ip``).
    """
    if drive != "canopen":
        return None
    opts = dict(options)
    for key, value in LAUNCH_DEFAULTS.items():
        opts.setdefault(key, value)
    own_ns = "netns" not in opts and opts.get("interface", T.DEFAULT_INTERFACE) == "udp_multicast"
    if own_ns:
        opts["netns"] = f"{NS_PREFIX}{os.getpid()}-{secrets.token_hex(2)}"
        opts.setdefault("port", str(40000 + secrets.randbelow(20000)))
    cfg = CanopenDriveConfig.from_options(opts, period_ns=period_ns)
    if cfg.transport.interface == "virtual":
        from spm_model import OptionError

        raise OptionError("--drive-option interface", "virtual", "is one process's bus: spm launch runs the node "
                                                                 "in a process of its own (udp_multicast, socketcan)")
    if cfg.transport.interface == "udp_multicast":
        T.require_namespace_tools(f"create the run's CAN namespace {cfg.transport.netns}")
        if not own_ns and not T.namespace_exists(cfg.transport.netns):
            raise T.TransportSetupError(f"network namespace {cfg.transport.netns} (--drive-option netns) does not "
                                        "exist; leave netns out and spm launch makes one for the run")
    if log is not None:
        log(f"spm launch: CAN bus ({cfg.transport.describe()}): {cfg.budget().describe()}")
    return FieldbusPlan(cfg, opts, own_ns)


# ====================================================================== the summary
def _pct(a) -> dict:
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"p50": None, "p99": None, "max": None}
    return {"p50": round(float(np.percentile(a, 50)), 1), "p99": round(float(np.percentile(a, 99)), 1),
            "max": round(float(a.max()), 1)}


def load_node_record(run_dir: Path) -> dict[str, np.ndarray]:
    """The node's per-SYNC record as columns (``drive_node_truth.json`` names them); empty when absent."""
    meta_p, rec_p = Path(run_dir) / NODE_RECORD_META, Path(run_dir) / NODE_RECORD
    if not meta_p.exists() or not rec_p.exists():
        return {}
    meta = json.loads(meta_p.read_text())
    raw = np.fromfile(rec_p, dtype=np.float64)
    n = raw.size // meta["row"]
    rows = raw[:n * meta["row"]].reshape(n, meta["row"])
    return {c: rows[:, i] for i, c in enumerate(meta["columns"])}


def node_events(run_dir: Path) -> list[dict]:
    p = Path(run_dir) / NODE_EVENTS
    if not p.exists():
        return []
    out = []
    for line in p.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            continue
    return out


def command_delays_ns(write_ns: np.ndarray, node_sync_ns: np.ndarray) -> np.ndarray:
    """For each write, the time to the node's next SYNC (where the torques act): the command-to-effect time."""
    w = np.sort(np.asarray(write_ns, dtype=np.int64))
    t = np.sort(np.asarray(node_sync_ns, dtype=np.int64))
    if not w.size or not t.size:
        return np.zeros(0, dtype=np.int64)
    j = np.searchsorted(t, w, side="right")
    ok = j < t.size
    return t[j[ok]] - w[ok]


def drive_summary(run_dir: Path, t0_ns: int | None = None, supervisor: dict | None = None) -> dict:
    """The summary's ``drive`` keys from the master's and the node's records (``spm launch --drive canopen``).

    ``name``, ``interface``, ``bitrate_bps``, ``cycle_us``, ``frames_per_cycle`` and ``bus_load``
    of the mapping (worst-case stuffing), and as measured on the bus by the node
    (``measured``); ``sync_jitter_us`` (the SYNC period's deviation from the cycle, at the
    node), ``sample_age_us`` (SYNC to the read that uses it), ``command_delay_us`` (a write to
    the node's SYNC where it acts), ``tpdo_back_us``; ``emcy`` (each with its run time, code
    and meaning), ``heartbeat_lost``, ``fault`` (what stopped the drive, in words); the node's
    own reaction to a lost master, if it took one.
    """
    run_dir = Path(run_dir)
    rep_p = run_dir / REPORT_NAME
    rep = json.loads(rep_p.read_text()) if rep_p.exists() else {}
    out = {k: rep.get(k) for k in ("name", "interface", "channel", "netns", "bitrate_bps", "cycle_us",
                                   "frames_per_cycle", "bits_per_cycle", "bus_load", "peak_cycle_load", "node_id",
                                   "heartbeat_ms", "heartbeat_consumer_ms")}
    if not rep:
        out["error"] = f"the master wrote no {REPORT_NAME}"
    node = load_node_record(run_dir)
    t_sync = node.get("t_ns", np.zeros(0)).astype(np.int64)
    cycle_ns = int(round((rep.get("cycle_us") or 1000.0) * 1000))
    period = np.diff(t_sync)
    period = period[period < 20 * cycle_ns]  # a stall of the machine is not the SYNC's jitter (counted apart)
    out["sync_jitter_us"] = _pct(np.abs(period - cycle_ns) * 1e-3)
    out["sample_age_us"] = {k: (rep.get("sample_age_us") or {}).get(k) for k in ("p50", "p99", "max")}
    times_p = run_dir / TIMES_NAME
    twin = {}
    if times_p.exists() and t_sync.size:
        with np.load(times_p) as z:
            writes, sent = z["write_ns"], z["sync_sent_ns"]
        out["command_delay_us"] = _pct(command_delays_ns(writes, t_sync) * 1e-3)
        # the delays --drive canopen-sim models, as measured here: the write to its SYNC's send, the send to
        # the node's SYNC (where it latches and applies)
        twin["sync_after_write_us"] = _pct(command_delays_ns(writes, sent) * 1e-3)
        j = np.searchsorted(sent, t_sync, side="right") - 1
        ok = j >= 0
        twin["sync_to_node_us"] = _pct((t_sync[ok] - sent[j[ok]]) * 1e-3)
    else:
        out["command_delay_us"] = _pct([])
    out["tpdo_back_us"] = {k: (rep.get("tpdo_back_us") or {}).get(k) for k in ("p50", "p99", "max")}
    if twin:
        twin["tpdo_back_us"] = out["tpdo_back_us"]
        out["twin_timing_us"] = twin  # the p50s are --drive-option settings of --drive canopen-sim
    out["node_sync_queue_us"] = _pct(node.get("queue_us", np.zeros(0)))
    out["node_answer_us"] = _pct(node.get("answer_us", np.zeros(0)) * 1.0)
    bus_p = run_dir / NODE_BUS
    if bus_p.exists():
        bus = json.loads(bus_p.read_text())
        out["measured"] = {k: bus.get(k) for k in ("cycles", "frames_per_cycle", "bits_per_cycle", "bus_load",
                                                   "by_frame")}
    emcy = []
    for e in rep.get("emcy") or []:
        emcy.append({"t_s": None if t0_ns is None else round((e["t_ns"] - t0_ns) * 1e-9, 4), "code": e["code"],
                     "text": e["text"], "fault": e["fault"]})
    out["emcy"] = emcy
    out["heartbeat_lost"] = bool(rep.get("heartbeat_lost"))
    if rep.get("heartbeat_lost"):
        out["heartbeat_lost_t_s"] = None if t0_ns is None or rep.get("heartbeat_lost_at_ns") is None else \
            round((rep["heartbeat_lost_at_ns"] - t0_ns) * 1e-9, 4)
        out["heartbeat_silent_ms"] = rep.get("heartbeat_silent_ms")
    out["fault"] = _fault_text(rep, emcy)
    out["counters"] = rep.get("counters")
    lost = [e for e in node_events(run_dir) if e.get("event") in ("master_lost", "at_rest")]
    out["node_reaction"] = [{k: v for k, v in e.items() if k != "t_ns"} | (
        {"t_s": round((e["t_ns"] - t0_ns) * 1e-9, 4)} if t0_ns is not None else {}) for e in lost] or None
    if supervisor and supervisor.get("reason") == "drive fault" and out["fault"]:
        out["stop_reason"] = f"drive fault: {out['fault']}"
    return out


def _fault_text(rep: dict, emcy: list) -> str | None:
    """What faulted the drive, in words: the heartbeat loss, or the first EMCY."""
    if rep.get("heartbeat_lost"):
        silent, hb, cons = rep.get("heartbeat_silent_ms"), rep.get("heartbeat_ms"), rep.get("heartbeat_consumer_ms")
        if silent is None or not hb or not cons:
            return "heartbeat lost"
        return (f"heartbeat lost: node {rep.get('node_id')} silent for {silent:.1f} ms (consumer time {cons} ms: "
                f"{cons // hb} heartbeats of {hb} ms)")
    if emcy:
        e = emcy[0]
        at = f" at {e['t_s']:.3f} s" if e.get("t_s") is not None else ""
        return f"EMCY {e['code']} {e['text']}{at}"
    return None


def with_fieldbus_options(opts, plan_: FieldbusPlan):
    """``opts`` (a ``RunConfig``) with the run's drive options (its namespace and port filled in)."""
    return dataclasses.replace(opts, drive_options=dict(plan_.drive_options))


__all__ = ["FieldbusPlan", "plan", "drive_summary", "command_delays_ns", "load_node_record", "node_events",
           "with_fieldbus_options"]
