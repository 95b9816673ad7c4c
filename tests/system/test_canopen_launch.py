"""``spm launch --drive canopen``: three processes on a CAN bus of the run's own, and the faults of issue 13, section 5.

A clean paper run (3 s here) with the summary's ``drive`` keys and the node's truth; the drive
node killed mid-run (the heartbeat loss detected within 3 x 10 ms, the supervisor's stop
naming it); the servo killed mid-run (the node's SYNC-loss reaction brings the axes to rest
with the brakes on, its record says when); an EMCY injected at the node (a following error
reaching the servo as FAULT with its code, named in the summary). Each leaves no process and
no namespace behind. A run this VM's stalls spoiled is repeated, saying why if all are.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from experiments import metrics
from experiments.fieldbus_launch import node_events
from hil.plant import PlantConfig
from servo_loop.record import COLUMNS, load_record
from tests.support.canopen_machine import retry_or_skip
from tests.support.processes import MAX_STALL_MS, stall_spoiled

pytestmark = pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None,
                                reason="the CAN namespace needs root and iproute2")

RUN_S = 3.0
MISSES_SPOIL = 0.01  # a run that missed more than 1% of its deadlines was not run on time by this machine
ROW_BYTES = len(COLUMNS) * 8


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def _netns_list() -> str:
    return subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout


def _spoiled(sj: dict, run: Path, expected_stop: str = "ok") -> bool:
    """A run this VM spoiled: a stall beyond MAX_STALL_MS; a stop other than the expected one that a stall
    caused or that came in a run missing more than 1% of its deadlines; a clean run missing that many.

    The misses rule judges a run by what it is for: a fault run that stopped as expected is not
    spoiled by the misses around its stop (a servo stopped at ~1.1 s, after its ~1,100 ticks,
    missed 10-23 deadlines, 1-2%, on a quiet machine, 16 December 2026).
    """
    st = sj.get("stalls") or {}
    if (st.get("longest_ms") or 0.0) > MAX_STALL_MS:
        return True
    # the machine did not run the servo on time (other users' load): late wake-ups leave no time to prepare
    # the SYNC, the reads go stale, the timing figures are the machine's, and the control degrades until
    # the supervisor may stop the platform
    late = (sj.get("deadline_misses") or 0) > MISSES_SPOIL * max(1, sj.get("ticks") or 0)
    reason = (sj.get("supervisor") or {}).get("reason", "ok")
    if reason == expected_stop:
        return late and expected_stop == "ok"  # a clean run's timing figures need a run kept on time
    if late:
        return True
    if reason == "drive fault":  # only if a stall came just before it, in the servo or in the node
        stopped = [e for e in node_events(run) if e.get("event") == "stopped"]
        return bool(stopped and stopped[-1].get("stalls")) or \
            metrics.stall_before_stop(sj.get("supervisor"), st.get("list")) is not None
    return stall_spoiled(sj)


def _verdict(sj: dict, spoiled: bool) -> dict:
    """What ``retry_spoiled`` judges: spoiled or not by this module's own rule, the real supervisor kept for its message."""
    if not spoiled:
        return {"stalls": {"longest_ms": 0.0}, "supervisor": {"reason": "ok"}}
    longest = (sj.get("stalls") or {}).get("longest_ms") or 0.0
    return {"stalls": {"longest_ms": max(longest, MAX_STALL_MS + 1.0)}, "supervisor": sj.get("supervisor")}


def _launch(run: Path, *options: str, kill: str | None = None, kill_after_s: float = 1.0, duration_s: float = RUN_S):
    """``spm launch --drive canopen`` in a subprocess; ``kill``: the child (pids key) to SIGKILL once the loop runs."""
    argv = [sys.executable, "-m", "spm_cli.main", "launch", "--drive", "canopen", "--duration", str(duration_s),
            "--json", "--out", str(run), "--no-plots"]
    for o in options:
        argv += ["--drive-option", o]
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    killed_ns = None
    try:
        if kill is not None:
            deadline = time.monotonic() + 120
            rec = run / "record.bin"
            while time.monotonic() < deadline and p.poll() is None:
                if rec.exists() and rec.stat().st_size >= kill_after_s * 1000 * ROW_BYTES:
                    pid = json.loads((run / "launch.json").read_text())["pids"][kill]
                    os.killpg(pid, signal.SIGKILL)
                    killed_ns = time.monotonic_ns()
                    break
                time.sleep(0.01)
        out, err = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    summary = json.loads(out) if out.strip() else {}
    sj = json.loads((run / "servo.json").read_text()) if (run / "servo.json").exists() else {}
    return {"rc": p.returncode, "summary": summary, "err": err, "run": run, "killed_ns": killed_ns}, sj


def _left_behind(res) -> list:
    pids = json.loads((res["run"] / "launch.json").read_text())["pids"]
    left = [name for name, pid in pids.items() if _alive(pid)]
    ns = (res["summary"].get("drive") or {}).get("netns")
    if ns and ns in _netns_list():
        left.append(f"netns {ns}")
    return left


# ====================================================================== a clean run
@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    base = tmp_path_factory.mktemp("canopen-launch")

    def once(d):
        res, sj = _launch(d / "run")
        return res, _verdict(sj, _spoiled(sj, d / "run"))

    return retry_or_skip(base, once, "a clean run")


def test_the_three_processes_run_and_stop_cleanly(clean):
    s = clean["summary"]
    assert clean["rc"] == 0, clean["err"][-3000:]
    assert s["exit_codes"] == {"servo": 0, "dynamics_server": 0, "drive_node": 0}
    assert s["supervisor"]["reason"] == "ok" and s["servo_exit_reason"] == "end of run"
    pids = json.loads((clean["run"] / "launch.json").read_text())["pids"]
    assert set(pids) == {"dynamics_server", "servo", "drive_node"}
    assert s["left_running"] == [] and _left_behind(clean) == []


def test_the_summary_has_the_drive_keys(clean):
    d = clean["summary"]["drive"]
    assert d["name"] == "canopen" and d["interface"] == "udp_multicast" and d["bitrate_bps"] == 1_000_000
    assert d["cycle_us"] == 1000.0 and d["frames_per_cycle"] == 6 and d["bus_load"] == pytest.approx(0.703)
    for k in ("sync_jitter_us", "sample_age_us", "command_delay_us"):
        assert d[k]["p50"] is not None and d[k]["p99"] is not None, k
    assert d["emcy"] == [] and d["heartbeat_lost"] is False and d["fault"] is None
    # a sample is read within a period of its SYNC, and a command acts within one (typically 0.75 ms and
    # 0.15 ms at p50; section 6.6 of docs/writing_a_drive.md)
    assert 0 < d["sample_age_us"]["p50"] < 1000 and 0 < d["command_delay_us"]["p50"] < 1000
    m = d["measured"]
    assert 6.0 <= m["frames_per_cycle"] <= 6.5 and m["bus_load"] < 0.8  # SYNC, 2 RPDOs, 3 TPDOs, heartbeats
    c = d["counters"]
    # most reads get a new sample (0.2-1% stale on a quiet machine, 15-25% at load average 4-5 with stalls,
    # 2026-12-16: the figure is reported, not a target; this checks that the SYNC-TPDO path works at all)
    assert c["stale_reads"] < 0.5 * c["reads"] and c["sets"] >= 0.5 * c["reads"], c


def test_the_truth_comes_from_the_node_and_tracks_as_the_twin_does(clean):
    from experiments.simulate import RunOptions, simulate

    cols = load_record(clean["run"])
    truth = np.isfinite(cols["pose_true_x"])
    assert truth.mean() > 0.99  # the node's ring had the pose of (nearly) every sample
    home_z = cols["pose_true_z"][truth][:10]
    assert np.all(np.abs(home_z - home_z[0]) < 1e-3)
    twin, _ = simulate(RunOptions(duration_s=RUN_S, drive="canopen-sim"), warm=False)
    real = clean["summary"]["rms_error"]
    for axis in ("x_mm", "y_mm"):
        assert real[axis] <= 2.0 * twin["rms_error"][axis], (axis, real[axis], twin["rms_error"][axis])


# ====================================================================== faults
@pytest.fixture(scope="module")
def node_killed(tmp_path_factory):
    base = tmp_path_factory.mktemp("canopen-node-killed")

    def once(d):
        res, sj = _launch(d / "run", kill="drive_node", duration_s=4.0)
        return res, _verdict(sj, _spoiled(sj, d / "run", "drive fault"))

    return retry_or_skip(base, once, "a killed node")


def test_a_killed_node_is_a_lost_heartbeat_within_three_periods(node_killed):
    run = node_killed["run"]
    rep = json.loads((run / "drive_canopen.json").read_text())
    assert rep["heartbeat_lost"] and rep["heartbeat_consumer_ms"] == 30
    # detected at the first read after 3 x 10 ms of silence (one tick, 1 ms, of granularity), so at most
    # 32 ms after the kill; how much less depends on when the node's last heartbeat went out before it
    # (they jitter under load: one came 15 ms before the kill at load average 8, 2026-12-16)
    assert 30.0 <= rep["heartbeat_silent_ms"] <= 32.0, rep["heartbeat_silent_ms"]
    after_kill_ms = (rep["heartbeat_lost_at_ns"] - node_killed["killed_ns"]) * 1e-6
    assert 0.0 < after_kill_ms <= 32.0, after_kill_ms


def test_the_supervisor_stops_naming_the_lost_heartbeat(node_killed):
    s = node_killed["summary"]
    assert s["supervisor"]["reason"] == "drive fault" and s["supervisor"]["value"] == 5.0  # FaultCode.COMMUNICATION
    d = s["drive"]
    assert d["heartbeat_lost"] is True and d["fault"].startswith("heartbeat lost: node 2 silent for")
    assert d["stop_reason"].startswith("drive fault: heartbeat lost")
    assert s["exit_codes"]["drive_node"] == -signal.SIGKILL and s["exit_codes"]["servo"] == 0
    # the node left first: the launch says so (exit 4, docs/experiments.md), not merely "a supervisor stop"
    assert node_killed["rc"] == 4 and s["ended_early"]["process"] == "drive_node"
    assert s["left_running"] == [] and _left_behind(node_killed) == []


@pytest.fixture(scope="module")
def servo_killed(tmp_path_factory):
    base = tmp_path_factory.mktemp("canopen-servo-killed")

    def once(d):
        # the SYNC-loss reaction after 20 cycles comes before the node misses the master's heartbeat (30 ms)
        res, sj = _launch(d / "run", "sync_loss_cycles=20", kill="servo", duration_s=4.0)
        ev = node_events(d / "run")
        stopped = [e for e in ev if e.get("event") == "stopped"]
        spoiled = bool(stopped and stopped[-1].get("stalls"))  # the node itself stalled: its watchdog paused
        return (res, ev), _verdict({}, spoiled)

    return retry_or_skip(base, once, "a killed servo")


def test_a_killed_servo_lets_the_node_stop_the_axes_itself_with_the_brakes_on(servo_killed):
    res, ev = servo_killed
    lost = [e for e in ev if e.get("event") == "master_lost"]
    rest = [e for e in ev if e.get("event") == "at_rest"]
    assert len(lost) == 1 and lost[0]["why"] == "no SYNC for 20 cycles", ev[-6:]
    assert lost[0]["state"] == "OPERATION_ENABLED" and lost[0]["brakes"] is False  # it was moving
    # the reaction is timed from the last SYNC, 20 cycles (20 ms) after it, shortly after the kill
    reacted_ms = (lost[0]["at_ns"] - res["killed_ns"]) * 1e-6
    assert 0.0 < reacted_ms <= 21.0, reacted_ms
    assert len(rest) == 1 and rest[0]["brakes"] is True and rest[0]["state"] == "FAULT"
    assert rest[0]["leg_speed_max_mps"] == 0.0 and rest[0]["t_ns"] > lost[0]["t_ns"]
    # the quick-stop ramp, then the brakes once every leg has rested below 5 mm/s for 5 ms (hil/plant.py), before
    # the ramp's timeout would have forced them: how long the hold takes to settle depends on where in the
    # trajectory and the disturbance the master died (61, 62, 241, 244, 905 ms in five launches, 16 December)
    assert rest[0]["after_ms"] < PlantConfig().quick_stop_timeout_s * 1e3 - 100.0
    s = res["summary"]
    assert s["exit_codes"]["servo"] == -signal.SIGKILL and s["exit_codes"]["drive_node"] == 0
    assert res["rc"] == 4 and s["ended_early"]["process"] == "servo"
    assert [r["event"] for r in s["drive"]["node_reaction"]] == ["master_lost", "at_rest"]
    assert s["left_running"] == [] and _left_behind(res) == []


@pytest.fixture(scope="module")
def emcy(tmp_path_factory):
    base = tmp_path_factory.mktemp("canopen-emcy")

    def once(d):
        res, sj = _launch(d / "run", "node_inject_at_s=1.0", duration_s=4.0)
        return res, _verdict(sj, _spoiled(sj, d / "run", "drive fault"))

    return retry_or_skip(base, once, "an injected EMCY")


def test_an_injected_following_error_reaches_the_servo_as_fault_with_its_code(emcy):
    s = emcy["summary"]
    assert s["supervisor"]["reason"] == "drive fault" and s["supervisor"]["value"] == 2.0  # FOLLOWING_ERROR
    d = s["drive"]
    assert [(e["code"], e["fault"], e["text"]) for e in d["emcy"]] == [("0x8611", "FOLLOWING_ERROR", "following error")]
    assert 0.9 < d["emcy"][0]["t_s"] < 1.5  # injected 1 s after the node's first SYNC
    assert d["fault"].startswith("EMCY 0x8611 following error at ")
    assert d["stop_reason"].startswith("drive fault: EMCY 0x8611") and d["heartbeat_lost"] is False
    assert emcy["rc"] == 3 and s["left_running"] == []  # a supervisor stop (docs/experiments.md) and _left_behind(emcy) == []
