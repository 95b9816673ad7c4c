"""Bad messages live, and no data lost: a rogue flood changes nothing; killed processes leave their records."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.support.processes import Proc, retry_spoiled_in, send_control, server, servo
from servo_loop.record import load_record

SUPPORT = Path(__file__).parents[1] / "support"


@pytest.fixture(scope="module")
def rogue_run(tmp_path_factory):
    ns = f"spmtest/rogue{os.getpid()}"
    run = tmp_path_factory.mktemp("rogue") / "run"
    s = server(ns)
    sv = rogue = None
    try:
        ep = s.event("ready")["endpoints"]
        sv = servo(run, ns, ep, duration_s=4.0, autostart=False)  # waits for our start
        ready = sv.event("ready")
        rogue = subprocess.Popen([sys.executable, str(SUPPORT / "rogue_publisher.py"),
                                  json.dumps(ready["endpoints"] + ep), ns, str(ready["run_id"]), "6.0", "600"],
                                 stdout=subprocess.PIPE, text=True, start_new_session=True)
        time.sleep(1.5)  # the rogue is connected and flooding before the run starts
        send_control(ready["endpoints"], ns, ready["run_id"], "start")
        sv.event("done", timeout_s=90)
        sv.p.wait(30)
        sent = json.loads(rogue.communicate(timeout=60)[0])
    finally:
        for p in (sv, s):
            if p is not None:
                p.close()
        if rogue is not None and rogue.poll() is None:
            os.killpg(rogue.pid, signal.SIGKILL)
    return run, sent, json.loads((run / "servo.json").read_text())


def test_rogue_messages_are_rejected_and_counted(rogue_run):
    run, sent, s = rogue_run
    link = s["link"]
    assert sent["garbage"] > 200 and sent["replayed"] > 200 and sent["foreign_run"] > 200
    decode = ("malformed", "wrong_schema", "too_large", "wrong_type", "missing_field", "unknown_field",
              "wrong_shape", "wrong_version", "bad_value", "non_finite", "not_spd")
    gate = ("foreign_run", "replayed", "from_future", "fk_not_converged", "internal")
    rejected = sum(link[k] for k in decode + gate)
    # every payload the gate saw is accepted or rejected with a reason
    assert link["offered"] == link["accepted"] + rejected
    # the run lasted ~4 s of the rogue's 6 s: it saw the flood, and each kind was refused for its reason
    assert sum(link[k] for k in decode) > 0.5 * sent["garbage"] * 4 / 6
    assert link["replayed"] > 0.5 * sent["replayed"] * 4 / 6
    assert link["foreign_run"] > 0.5 * sent["foreign_run"] * 4 / 6
    # every arrival is accounted for: offered to the gate, or superseded in the ring (before the start)
    assert link["arrived"] == link["offered"] + link["superseded"]
    assert link["arrived"] >= sent["garbage"] + sent["replayed"] + sent["foreign_run"]
    assert link["superseded"] < 0.5 * link["arrived"]


def test_the_servo_used_only_the_servers_snapshots(rogue_run):
    run, _, s = rogue_run
    c = load_record(run)
    used = c["snap_seq"][c["snap_new"] > 0]
    assert used.size > 500
    assert used.max() < 2 ** 62  # none of the rogue's sequence numbers
    assert np.all(np.diff(used) > 0)  # strictly increasing: no replay got through


def test_sigkill_of_the_servo_leaves_everything_up_to_the_last_flush(tmp_path):
    ns = f"spmtest/kill{os.getpid()}"
    run = tmp_path / "run"
    s = server(ns)
    sv = None
    try:
        sv = servo(run, ns, s.event("ready")["endpoints"], duration_s=10.0)
        sv.event("ready")
        time.sleep(3.0)
        kill_ns = time.monotonic_ns()
        sv.kill(signal.SIGKILL)
        sv.p.wait(10)
    finally:
        for p in (sv, s):
            if p is not None:
                p.close()
    c = load_record(run)  # opens: whole rows only
    assert c["t_s"].size > 500
    # flushed at least every 100 ms: the last row is at most ~100 ms (plus a tick) before the kill
    assert kill_ns - c["wake_ns"][-1] < 150e6
    assert np.all(np.diff(c["tick"]) >= 1)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_to_the_launcher_stops_everything_cleanly(tmp_path, sig):
    def once(d):
        run = d / "run"
        p = Proc([sys.executable, "-m", "spm_cli.main", "launch", "--duration", "10", "--json", "--no-plots", "--out",
                  str(run)])
        try:
            deadline = time.monotonic() + 120
            while not (run / "launch.json").exists() and time.monotonic() < deadline:
                time.sleep(0.1)
            time.sleep(2.0)
            pids = json.loads((run / "launch.json").read_text())["pids"]
            os.kill(p.p.pid, sig)  # to the launcher only, as Ctrl-C in a terminal would
            out, err = p.p.communicate(timeout=60)
        finally:
            p.close()
        sj = json.loads((run / "servo.json").read_text()) if (run / "servo.json").exists() else {}
        return (run, p.p.returncode, out, err, pids, sj), sj

    # a stop this VM's stalls caused can end the run before the signal comes (measured: a stall
    # at the start, the supervisor's stop at 0.11 s): such a run is repeated (process_support)
    run, rc, out, err, pids, sj = retry_spoiled_in(tmp_path, once)
    assert rc == 130, (err.decode()[-1500:], {k: sj.get(k) for k in ("exit_reason", "ticks", "supervisor", "stalls")})
    s = json.loads(out)
    assert s["exit_codes"] == {"servo": 0, "dynamics_server": 0}
    assert s["left_running"] == []
    assert sj["drive_state"] == "SWITCH_ON_DISABLED"  # drive disabled, brakes on
    assert (run / "record.npy").exists()  # the record was closed (written in full)
    assert sj["ticks"] < 9000  # stopped early, not at the planned end
    for pid in pids.values():
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
