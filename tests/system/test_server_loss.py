"""Losing the dynamics server in the middle of a run: the servo keeps control, falls back, picks a new one up."""

import json
import os
import signal
import time

import numpy as np
import pytest

from experiments import metrics
from experiments.simulate import RunOptions, simulate
from tests.support.processes import retry_spoiled, server, servo
from servo_loop.active_dynamics import FALLBACK, FRESH, STALE
from servo_loop.record import load_record
from spm_model import default_params


@pytest.fixture(scope="module")
def killed_and_restarted(tmp_path_factory):
    return retry_spoiled(lambda: _kill_and_restart(tmp_path_factory))


# The servo's run (s). The new server comes up 4.5 s after the servo is ready plus its own start-up
# (1-2 s on a loaded machine): with 6 s, a CI run had only the last 0.3 s left to take it up.
RUN_S = 8.0


def _kill_and_restart(tmp_path_factory):
    ns = f"spmtest/loss{os.getpid()}{time.monotonic_ns() % 10 ** 6}"
    run = tmp_path_factory.mktemp("loss") / "run"
    s1 = server(ns)
    sv = s2 = None
    try:
        ep = s1.event("ready")["endpoints"]
        sv = servo(run, ns, ep, duration_s=RUN_S)
        ready = sv.event("ready")
        time.sleep(3.0)  # the servo starts (warm-up) and runs ~2 s with the server
        kill_ns = time.monotonic_ns()
        s1.kill(signal.SIGKILL)
        s1.p.wait(10)
        time.sleep(1.5)
        s2 = server(ns, "--connect", ready["endpoints"][0])
        s2.event("ready")
        done = sv.event("done", timeout_s=60)
        rc = sv.p.wait(30)
    finally:
        for p in (sv, s2, s1):
            if p is not None:
                p.close()
    return (run, rc, done, kill_ns), json.loads((run / "servo.json").read_text())


def test_the_run_completes_with_exit_0(killed_and_restarted):
    run, rc, done, _ = killed_and_restarted
    assert rc == 0 and done["ran"] and done["reason"] == "end of run"
    s = json.loads((run / "servo.json").read_text())
    assert s["supervisor"]["reason"] == "ok"
    assert s["link"]["server_losses"] >= 1


def test_the_loop_kept_its_period_through_the_loss(killed_and_restarted):
    run, _, _, kill_ns = killed_and_restarted
    c = load_record(run)
    near = np.abs(c["wake_ns"] - kill_ns) < 1e9  # the second around the kill
    assert near.sum() > 500
    assert np.median(c["dt_us"][near]) == pytest.approx(1000.0, abs=5.0)


def test_fallback_then_the_restarted_server_is_used(killed_and_restarted):
    run, _, _, kill_ns = killed_and_restarted
    c = load_record(run)
    after = c["wake_ns"] > kill_ns
    st = c["dyn_status"]
    fb = np.flatnonzero(after & (st == FALLBACK))
    assert fb.size > 100  # ~1.5 s without a server
    # detected by the liveliness token well before the 250 ms age limit. The servo cannot know of
    # the death before the dead server's last snapshot reached it: on a loaded machine zenoh's
    # threads may deliver buffered ones (and the token's end) late, so the clock starts at the
    # later of the kill and that last delivery.
    got = np.flatnonzero((c["snap_new"] > 0) & (np.arange(st.size) < fb[0]))
    last_ns = max(kill_ns, c["wake_ns"][got[-1]] if got.size else kill_ns)
    late = (c["wake_ns"] > kill_ns - 50e6) & (c["wake_ns"] < c["wake_ns"][fb[0]] + 1e6) & (c["wake_late_us"] > 5e3)
    assert c["wake_ns"][fb[0]] - last_ns < 250e6, \
        (f"fallback {(c['wake_ns'][fb[0]] - kill_ns) * 1e-6:.0f} ms after the kill, "
         f"{(c['wake_ns'][fb[0]] - last_ns) * 1e-6:.0f} ms after the dead server's last delivery; snapshot age "
         f"then {c['staleness_ms'][fb[0]]:.0f} ms; stalls since (t_s, ms): "
         f"{list(zip(c['t_s'][late].round(3), (c['wake_late_us'][late] * 1e-3).round(1)))}")
    assert c["wake_ns"][fb[0]] - kill_ns < 1e9  # and within a second of the kill whatever happened
    assert c["staleness_ms"][fb[0]] < 200.0  # the token did it: the age limit (250 ms) was not reached
    # the new server's snapshots in use again (newer than the dead one's), from the first on to the end
    new = np.flatnonzero(after & (c["snap_seq"] > c["snap_seq"][fb[0] - 1]) & np.isin(st, (FRESH, STALE)))
    assert new.size > 0
    back = np.arange(new[0], st.size)
    assert np.all(np.isin(st[back], (FRESH, STALE)))
    assert c["t_s"][-1] - c["t_s"][new[0]] > 0.5  # and for long enough to tell


def test_platform_stays_in_the_stroke_and_tracking_within_3x_of_a_normal_run(killed_and_restarted):
    run, *_ = killed_and_restarted
    c = load_record(run)
    g = default_params().geometry
    legs = np.column_stack([c[f"l_true{j + 1}"] for j in range(6)])
    assert legs.min() >= g.stroke_min_m and legs.max() <= g.stroke_max_m
    normal, nc = simulate(RunOptions(duration_s=RUN_S))
    # The loss is what is judged here, not this VM's stalls: each holds the force for its length,
    # and z (0.17 mm RMS in simulation) takes them hardest. Measured over 6 runs: z 0.17-0.62 mm
    # on the whole run (0.62 with 63 stalls), 0.20-0.28 away from stalls and fallback. So the
    # ticks within 100 ms after a stall over 5 ms are left out (experiments.metrics).
    away = metrics.rms_away_from_stalls(c)
    assert away["fraction_of_ticks"] > 0.2, away
    st = json.loads((run / "servo.json").read_text())["stalls"]
    why = (f"away from stalls {away}; stalls {st['count']}, longest {st['longest_ms']:.0f} ms, the five "
           f"longest {sorted(st['list'], key=lambda x: -x[1])[:5]}")
    for ax in ("x", "y", "z"):
        assert away[f"{ax}_mm"] <= 3 * normal["rms_error"][f"{ax}_mm"], (ax, why)
