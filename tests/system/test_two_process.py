"""End to end: the dynamics server and the servo as two real processes over zenoh (issue: two processes)."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.support.processes import retry_spoiled
from servo_loop.record import load_record


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie still answers kill(0); look at its state
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


@pytest.fixture(scope="module")
def launched(tmp_path_factory):
    return retry_spoiled(lambda: _launch(tmp_path_factory))


def _launch(tmp_path_factory):
    run = tmp_path_factory.mktemp("launch") / "run"
    p = subprocess.Popen([sys.executable, "-m", "spm_cli.main", "launch", "--duration", "3", "--json", "--out",
                          str(run), "--no-plots"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # while it runs, a monitor must see the servo's telemetry
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (run / "launch.json").exists():
        time.sleep(0.1)
    mon = subprocess.run([sys.executable, "-m", "spm_cli.main", "monitor", "--run-dir", str(run), "--duration", "1.5",
                          "--json"], capture_output=True, text=True, timeout=120)
    out, err = p.communicate(timeout=300)
    sj = json.loads((run / "servo.json").read_text()) if (run / "servo.json").exists() else {}
    return (p.returncode, out, err, run, mon), sj


def test_launch_exits_cleanly_and_leaves_nothing_running(launched):
    rc, out, err, run, _ = launched
    assert rc == 0, err
    s = json.loads(out)
    assert s["exit_codes"] == {"servo": 0, "dynamics_server": 0}
    assert s["left_running"] == []
    pids = json.loads((run / "launch.json").read_text())["pids"]
    assert not any(_alive(pid) for pid in pids.values())


def test_snapshots_flowed_and_the_servo_used_them(launched):
    _, out, _, run, _ = launched
    s = json.loads(out)
    cols = load_record(run)
    new = cols["snap_new"] > 0
    # 3 s at one snapshot every 2-3 ms: about 1200 published; the servo took most of them
    assert s["snapshots"]["published"] > 300
    assert new.sum() > 0.5 * s["snapshots"]["published"]
    assert s["snapshots"]["rejected"] == {}
    # the dynamics in use came from the server (status fresh or stale), not the start-up model
    assert np.mean(np.isin(cols["dyn_status"][cols["t_s"] > 0.5], (2, 3))) > 0.99
    assert s["staleness_ms"]["p50"] < 20.0
    assert s["loop"]["ticks"] > 1000


def test_the_summary_has_the_promised_keys(launched):
    s = json.loads(launched[1])
    for k in ("controller", "rms_error", "max_abs_s", "staleness_ms", "loop", "transport_us", "dynamics_compute_us",
              "stalls", "run_dir"):
        assert k in s, k
    assert set(s["loop"]) >= {"period_us", "wake_latency_us", "deadline_misses", "ticks"}
    for k in ("period_us", "wake_latency_us"):
        assert set(s["loop"][k]) == {"p50", "p99", "max"}
    assert set(s["transport_us"]) >= {"p50", "p99"} and set(s["dynamics_compute_us"]) >= {"p50", "p99"}
    assert set(s["stalls"]) == {"count", "longest_ms"}


def test_run_directory_holds_record_and_summaries(launched):
    run = launched[3]
    for f in ("launch.json", "servo_config.json", "servo.json", "dynamics_server.json", "summary.json", "record.bin",
              "record.npy", "record.json"):
        assert (run / f).exists(), f
    assert np.load(run / "record.npy").shape[0] == load_record(run)["t_s"].size


def test_monitor_saw_live_telemetry(launched):
    mon = launched[4]
    assert mon.returncode == 0, mon.stderr
    m = json.loads(mon.stdout)
    assert m["messages"] > 20 and m["undecodable"] == 0
    assert m["drive_state"] in ("OPERATION_ENABLED", "SWITCH_ON_DISABLED")
