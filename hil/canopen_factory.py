"""The CANopen drive against the drive node in its own process: the rig (namespace + node) and the conformance factory.

:class:`Rig` creates the project's CAN namespace (udp_multicast, the default here), starts
``python -m hil.drive_node --control`` on it and stops both; ``reset()`` gives a fresh rig
(the plant at home, the drive at power-up) between tests, as re-seating a test bench would.
``conformance_node()`` is the ``SPM_DRIVE_FACTORY`` entry::

    SPM_DRIVE_FACTORY=hil.canopen_factory:conformance_node .venv/bin/python -m pytest \\
        tests/unit/test_drive_conformance.py -k conformance_node

It shares one rig per process (started on first use, stopped at exit) and returns a new,
unopened :class:`servo_loop.fieldbus.canopen_drive.Cia402CanopenDrive` on the real clock. The
clock names each coming deadline to the drive while it waits, as ``ServoLoop`` does
(``Drive.prepare``: the SYNC goes out there), so the suite sees the drive's timing as the
servo does: a sample is at most about one period old when read.

Timeouts are this VM's: it stalls for 20-300 ms now and then, so the conformance factory
gives the master 50 missed heartbeats of 10 ms, and the node 500 ms for the master's heartbeat
and 500 SYNC cycles, against the defaults a run uses (3 x 10 ms, 250 ms, 250 cycles): the suite
checks the contract, not how this VM schedules. A stall still makes a read stale.
"""

from __future__ import annotations

import atexit
import dataclasses
import json
import os
import secrets
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

from servo_loop.fieldbus import mapping as M
from servo_loop.fieldbus import transport as T
from servo_loop.fieldbus.canopen_drive import CanopenDriveConfig, Cia402CanopenDrive
from servo_loop.fieldbus.truth_ring import FILE_NAME as RING_FILE
from spm_model import default_params

NS_PREFIX = T.RUN_NS_PREFIX
# SCHED_FIFO priority of the conformance rig's node and of the master's receive thread: both block between
# frames. This VM is shared (load averages of 2-5 on 2 cores were seen while measuring); at normal priority
# the node's SYNC waited 3 ms p50 for a CPU and most reads were stale. 0 turns it off.
RT_PRIORITY = int(os.environ.get("SPM_CANOPEN_RT_PRIORITY", "20"))



class Rig:
    """A CAN namespace of its own and a drive node process on it; ``close()`` leaves nothing behind.

    The plant has no disturbance unless asked (the conformance suite expects the static load to
    hold the platform still).
    """

    def __init__(self, node_id: int = 2, run_dir: str | None = None, disturbance: str = "none",
                 rt_priority: int = 0, extra_args: tuple = ()):
        T.remove_stale_namespaces()
        self.netns = f"{NS_PREFIX}{os.getpid()}-{secrets.token_hex(2)}"
        self.spec = T.TransportSpec(netns=self.netns, port=40000 + secrets.randbelow(20000))
        self.node_id = node_id
        self._tmp = None
        if run_dir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="spm-drive-node-")
            run_dir = self._tmp.name
        self.run_dir = Path(run_dir)
        self.ring = str(self.run_dir / RING_FILE)
        self.proc = None
        self._lock = threading.Lock()
        T.create_namespace(self.netns)
        try:
            opts = self.spec.to_options()
            argv = [sys.executable, "-m", "hil.drive_node", "--interface", opts["interface"], "--channel",
                    opts["channel"], "--netns", opts["netns"], "--port", opts["port"], "--node-id", str(node_id), "--run-dir", str(run_dir),
                    "--disturbance", disturbance, "--rt-priority", str(rt_priority), "--control", *extra_args]
            env = {**os.environ, "PYTHONPATH": os.pathsep.join(
                [str(Path(__file__).resolve().parents[1]), os.environ.get("PYTHONPATH", "")])}
            self.proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env,
                                         start_new_session=True)
            line = self._line(60.0)
            if not line.get("ready"):
                raise T.TransportSetupError(f"the drive node did not start: {line}")
        except BaseException:
            self.close()
            raise

    def _line(self, timeout_s: float) -> dict:
        out = {}

        def rd():
            out["line"] = self.proc.stdout.readline()

        t = threading.Thread(target=rd, daemon=True)
        t.start()
        t.join(timeout_s)
        text = out.get("line", "")
        if not text:
            return {"error": f"no answer from the drive node within {timeout_s:g} s (exit {self.proc.poll()})"}
        return json.loads(text)

    def reset(self) -> None:
        """A fresh rig: the plant at home, the drive at power-up (NMT boot-up), the EDS defaults."""
        with self._lock:
            self.proc.stdin.write("reset\n")
            self.proc.stdin.flush()
            ans = self._line(10.0)
            if not ans.get("reset"):
                raise RuntimeError(f"the drive node did not reset: {ans}")

    def close(self) -> None:
        p, self.proc = self.proc, None
        if p is not None:
            try:
                p.stdin.write("quit\n")
                p.stdin.flush()
            except (OSError, ValueError):
                pass
            T.stop_process_group(p, 3.0)
        T.remove_namespace(self.netns)
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None


_RIG: Rig | None = None


def shared_rig(node_id: int = 2, rt_priority: int = RT_PRIORITY, cpu: int | None = None) -> Rig:
    """The process's one conformance rig (started on first use, stopped at exit); ``cpu``: the node's CPU."""
    global _RIG
    if _RIG is None:
        _RIG = Rig(node_id=node_id, rt_priority=rt_priority, extra_args=() if cpu is None else ("--cpu", str(cpu)))
        atexit.register(_close_shared)
    return _RIG


def _close_shared() -> None:
    global _RIG
    rig, _RIG = _RIG, None
    if rig is not None:
        rig.close()


#: What the conformance rig sets unless the options say otherwise: this VM's stalls (20-300 ms) must not
#: look like a lost node or master to the suite's checks, which are about the contract, not the VM.
RIG_DEFAULTS = {"heartbeat_misses": "50", "master_timeout_ms": "500", "sync_loss_cycles": "500",
                # the node on a CPU of its own (the last), as spm launch runs it: at SCHED_FIFO on the harness's CPU
                # it preempts the harness's prepare at every frame (stale reads in 3,000 ticks: 1-10 against 19-29,
                # 2026-12-16, load average 2.4)
                "node_cpu": "auto"}
#: The harness thread's SCHED_FIFO priority during a conformance test against the rig (0: none), and its spin.
HARNESS_PRIORITY = int(os.environ.get("SPM_CANOPEN_HARNESS_PRIORITY", "10"))
HARNESS_SPIN_US = 300.0
#: Where the conformance factory appends each test's timing evidence (stale reads, late wake-ups, slow TPDOs).
TIMING_ENV = "SPM_CONFORMANCE_TIMING"
#: Options naming a bus: with any of them the check runs against the device already on that bus (no rig).
BUS_OPTIONS = ("interface", "channel", "netns", "port")


def conformance_node(options: dict | None = None):
    """``SPM_DRIVE_FACTORY`` entry: a fresh rig and a new, unopened CANopen master drive on it.

    ``options``: ``--drive-option`` settings of the master (``spm drive-check --drive canopen``);
    with a bus among them (:data:`BUS_OPTIONS`, e.g. ``interface=socketcan channel=can0``) the
    master is checked against the device on that bus, without a rig (and without the fault
    tests, which need the simulated node's test port).
    """
    from .conformance import DriveUnderTest, PreparingClock

    opts = {**RIG_DEFAULTS, "rx_priority": str(RT_PRIORITY), **dict(options or {})}
    own_bus = any(k in opts for k in BUS_OPTIONS)
    cfg = CanopenDriveConfig.from_options(opts)
    if not own_bus:
        rig = shared_rig(cfg.node_id, int(opts.get("node_rt_priority", RT_PRIORITY)), cfg.node_cpu)
        rig.reset()
        cfg = dataclasses.replace(cfg, transport=rig.spec, truth_ring=rig.ring)
    drive = Cia402CanopenDrive(default_params(), cfg)

    def inject_following_error(now_ns: int) -> None:
        drive.sdo_write(M.SIM_CONTROL, M.SIM_INJECT_CODE, 0x8611)  # a following error, raised at the next SYNC

    inject = None if own_bus else inject_following_error
    # The harness stands in for the servo loop, and on this shared VM the other users' processes kept its
    # spinning thread off the CPU for 1.5-5 ms in most 40-tick checks (2026-12-16, load average 2-5):
    # at SCHED_FIFO (below the node's and the receive thread's) it sleeps to 0.3 ms before each
    # deadline, then spins, as the servo's --rt does. The priority is the test thread's for this test only.
    prio = HARNESS_PRIORITY if os.geteuid() == 0 else 0
    before = None
    if prio:
        try:
            before = os.sched_getscheduler(0), os.sched_getparam(0)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        except OSError:
            before = None
    clock = PreparingClock(drive, spin_us=HARNESS_SPIN_US if before is not None else None)

    def timing_record() -> None:
        """With ``SPM_CONFORMANCE_TIMING=FILE``: how this test's bus and clock behaved, one JSON line (after close)."""
        if before is not None:
            os.sched_setscheduler(0, before[0], before[1])  # the test thread back to its own scheduling
        path = os.environ.get(TIMING_ENV)
        if not path:
            return
        n = min(drive.counters["sets"], len(drive.tpdo_back_ns))
        back = drive.tpdo_back_ns[:n]
        line = {"test": os.environ.get("PYTEST_CURRENT_TEST", "").rsplit(" (", 1)[0], "reads": drive.counters["reads"],
                "stale_reads": drive.counters["stale_reads"], "max_late_us": round(clock.max_late_ns * 1e-3, 1),
                "tpdo_back_max_us": round(float(back.max()) * 1e-3, 1) if n else None,
                "tpdo_back_over_700us": int((back > 700_000).sum()),
                "unanswered_syncs": drive.counters["unanswered_syncs"],  # no answer within 3 ms
                "stale_awaiting_answer": drive.counters["stale_awaiting_answer"]}  # stale, its SYNC sent
        with open(path, "a") as f:
            f.write(json.dumps(line) + "\n")

    return DriveUnderTest(drive=drive, clock=clock, inject_fault=inject, still_tolerance_counts=1,
                          max_sample_age_ns=2 * cfg.period_ns, teardown=timing_record)


conformance_node.conformance_name = "conformance_node"
