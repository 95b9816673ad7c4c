"""Replay of measured timing: a real run's snapshot timing and stalls, replayed in virtual time."""

import json
import subprocess
import sys

import numpy as np
import pytest

from experiments.metrics import away_from_stalls
from tests.support.processes import retry_spoiled
from servo_loop.record import load_record


STALL_MS = 5.0  # the "a run without stalls longer than 5 ms"
AFTER_S = 0.1  # how long a stall's aftermath lasts (the loop's time constants are ~23 ms)
AXES = ("x", "y", "z", "alpha", "beta", "gamma")


@pytest.fixture(scope="module")
def real_and_replay(tmp_path_factory):
    # The claim is for runs without stalls longer than 5 ms. This VM gives none: a 3 s run
    # meets 3-20 stalls of 5-100 ms. The replay re-plays them (late wake-ups and late writes), but
    # a stall amplifies differences the replay cannot reproduce (encoder quantization makes each
    # command differ by a few N; held over a 60 ms stall that is ~0.5 mm of drift), so the small
    # angular errors (0.015 deg RMS) of the 100 ms after a stall differ by up to +-50% (measured
    # over 20 runs), while x, y, z stayed within 6% (19% once, after a 101 ms stall). The claim is
    # therefore checked on the part of the run that is without stalls: every tick except the
    # 100 ms after each stall over 5 ms (the six ratios: 0.95-1.11 in 6 runs), and x, y, z on
    # the whole run.
    def once():
        run = tmp_path_factory.mktemp("replay") / "run"
        p = subprocess.run([sys.executable, "-m", "spm_cli.main", "launch", "--duration", "3", "--json", "--no-plots",
                            "--out", str(run)], capture_output=True, text=True, timeout=300)
        assert p.returncode == 0, p.stderr
        return (run, json.loads(p.stdout)), json.loads((run / "servo.json").read_text())

    run, real = retry_spoiled(once, attempts=5)
    out = tmp_path_factory.mktemp("replayed")
    q = subprocess.run([sys.executable, "-m", "spm_cli.main", "simulate", "--duration", "3", "--staleness",
                        f"trace:{run}", "--json", "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert q.returncode == 0, q.stderr
    return real, json.loads(q.stdout), load_record(run), load_record(out)


def _rms_without_stalls(c, stall_t_s):
    keep = away_from_stalls(c, after_s=AFTER_S, stall_t_s=stall_t_s)
    return {a: float(np.sqrt(np.mean((c[f"pose_true_{a}"][keep] - c[f"pose_des_{a}"][keep]) ** 2))) for a in AXES}, \
        keep.mean()


def test_replay_reproduces_the_real_runs_tracking_within_20_percent(real_and_replay):
    real, replay, c_real, c_replay = real_and_replay
    stalls = c_real["t_s"][c_real["wake_late_us"] > STALL_MS * 1e3]
    a, frac = _rms_without_stalls(c_real, stalls)
    b, _ = _rms_without_stalls(c_replay, stalls)
    assert frac > 0.2  # enough of the run is without stalls to compare
    for ax in AXES:
        assert b[ax] == pytest.approx(a[ax], rel=0.2), ax
    # and over the whole run, stalls included, the translations
    for k in ("x_mm", "y_mm", "z_mm"):
        assert replay["rms_error"][k] == pytest.approx(real["rms_error"][k], rel=0.2), k


def test_replay_reproduces_the_timing(real_and_replay):
    real, replay, *_ = real_and_replay
    assert replay["deadline_misses"] == real["loop"]["deadline_misses"]
    assert replay["staleness_ms"]["p50"] == pytest.approx(real["staleness_ms"]["p50"], abs=1.0)


def test_the_replay_skips_the_same_deadlines_as_the_recorded_run(tmp_path):
    # a "real" run (virtual here: deterministic) with a stall mid-run and one that outlasts the
    # run; the replay of its directory must tick on exactly the same deadlines
    from experiments.simulate import RunOptions, SimulationSetup, write_run_dir
    from servo_loop.clock import VirtualClock

    opts = RunOptions(duration_s=0.3, staleness="pc:2:3")
    clock = VirtualClock()
    clock.add_stalls([(100_000_000, 20_400_000), (290_000_000, 30_000_000)])
    loop, _ = SimulationSetup(opts).build(clock=clock)
    st = loop.run()
    cols = loop.record.columns()
    write_run_dir(tmp_path, {}, cols, opts)
    (tmp_path / "servo.json").write_text(json.dumps({"deadline_misses": st.deadline_misses,
                                                     "end_wake_late_us": st.end_late_ns * 1e-3}))
    rloop, _ = SimulationSetup(RunOptions(duration_s=0.3, staleness=f"trace:{tmp_path}")).build()
    rst = rloop.run()
    assert st.deadline_misses == 20 + 12  # 20 mid-run; deadlines 289-300 at the end (t0 is one period in)
    assert rst.deadline_misses == st.deadline_misses
    assert np.array_equal(rloop.record.columns()["tick"], cols["tick"])
