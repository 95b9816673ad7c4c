"""The deterministic simulation reproduces the paper's claims (issue: controllers and simulation)."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from experiments.simulate import RunOptions, SimulationSetup, simulate
from hil.disturbance import Disturbance
from servo_loop.trajectory import CallableTrajectory, sample_legs
from spm_model import OptionError

CASES = [dict(seed=0, payload_error=0.0), dict(seed=3, payload_error=0.0), dict(seed=0, payload_error=0.1)]


@pytest.fixture(scope="module", params=range(len(CASES)), ids=["default", "seed3", "payload+10%"])
def pair(request):
    case = CASES[request.param]
    e, _ = simulate(RunOptions(controller="enhanced", **case))
    c, _ = simulate(RunOptions(controller="conventional", **case), warm=False)
    return e, c


def test_enhanced_stays_inside_the_boundary_layer(pair):
    e, _ = pair
    assert e["max_abs_s"] <= 0.06  # Fig. 5b
    assert e["frac_outside_boundary"] == 0.0


def test_conventional_leaves_the_boundary_layer(pair):
    _, c = pair
    assert c["max_abs_s"] > 0.06  # Fig. 5a


def test_enhanced_tracks_x_and_y_five_times_better(pair):
    e, c = pair
    assert e["rms_error"]["x_mm"] <= c["rms_error"]["x_mm"] / 5  # Fig. 4
    assert e["rms_error"]["y_mm"] <= c["rms_error"]["y_mm"] / 5


def test_estimated_disturbance_tracks_the_applied_one(pair):
    d = pair[0]["disturbance_estimate"]
    assert d["x_corr"] >= 0.95 and d["y_corr"] >= 0.95  # Fig. 7
    assert d["x_rel_rms"] <= 0.3 and d["y_rel_rms"] <= 0.3


def test_no_saturation_beyond_the_start_and_no_chattering(pair):
    for s in pair:
        assert s["saturated_frac"] <= 0.001
        # a force flipping at the sampling rate would put ~k = 160 N above 50 Hz
        assert s["chattering_index_steady_n"] < 0.1 * 160.0
        assert s["chattering_index_n"] < 0.2 * 160.0
        assert s["over_travel_events"] == 0


def _hold_home(duration):
    z = lambda t: np.zeros((np.size(t), 6))  # noqa: E731
    return CallableTrajectory(lambda t: (z(t), z(t), z(t)), duration, name="hold")


def test_a_constant_force_at_the_centroid_is_recovered_by_the_estimator():
    # w_hat = J^T M Phi_hat must converge to a known constant wrench (the sign convention of Fig. 7)
    opts = RunOptions(controller="enhanced", disturbance="none", staleness="none", duration_s=3.0)
    setup = SimulationSetup(opts)
    setup.legs = sample_legs(_hold_home(3.0), setup.model, 1e-3, 3.0)
    setup.disturbance = Disturbance("constant", [[0, 40.0, 0.0, math.pi / 2], [1, -30.0, 0.0, math.pi / 2]])
    _, cols = simulate(opts, setup)
    late = cols["t_s"] > 2.0
    assert np.mean(cols["w_hat_fx"][late]) == pytest.approx(40.0, rel=0.02)
    assert np.mean(cols["w_hat_fy"][late]) == pytest.approx(-30.0, rel=0.02)
    assert abs(np.mean(cols["w_hat_fz"][late])) < 2.0


def test_runs_are_deterministic_and_the_seed_only_moves_the_timing():
    a, ca = simulate(RunOptions(duration_s=1.0, seed=5))
    b, cb = simulate(RunOptions(duration_s=1.0, seed=5), warm=False)
    c, cc = simulate(RunOptions(duration_s=1.0, seed=6), warm=False)
    for k in ("l_meas1", "u_cmd3", "staleness_ms", "pose_true_x"):
        assert np.array_equal(ca[k], cb[k])
    assert not np.array_equal(ca["staleness_ms"], cc["staleness_ms"])


def test_a_command_that_leaves_the_stroke_is_refused_with_time_and_leg(tmp_path):
    f = tmp_path / "big.csv"
    f.write_text("t,x,y,z,alpha,beta,gamma\n0,0,0,0,0,0,0\n1,0,0,0.02,0,0,0\n2,0,0,0.09,0,0,0\n")
    with pytest.raises(OptionError) as e:
        SimulationSetup(RunOptions(trajectory=str(f), duration_s=2.0))
    msg = str(e.value)
    assert "leaves the stroke" in msg and " at t = " in msg and "leg " in msg and "--trajectory" in msg


def test_a_csv_shorter_than_the_run_is_refused_naming_both_lengths(tmp_path):
    f = tmp_path / "short.csv"
    f.write_text("t,x,y,z,alpha,beta,gamma\n0,0,0,0,0,0,0\n1,0,0,0.001,0,0,0\n2.5,0,0,0,0,0,0\n")
    with pytest.raises(OptionError) as e:
        SimulationSetup(RunOptions(trajectory=str(f), duration_s=4.0))
    msg = str(e.value)
    assert msg.startswith(f"parameter --trajectory = {str(f)!r}: ")
    assert "--duration 4 s" in msg and "lasts 2.5 s" in msg  # both lengths
    assert len(msg.splitlines()) == 1
    s = SimulationSetup(RunOptions(trajectory=str(f), duration_s=2.5))  # as long as the run: accepted
    assert s.duration_s == 2.5
    s = SimulationSetup(RunOptions(trajectory=str(f), duration_s=1.0))  # longer than the run: its first second
    assert s.duration_s == 1.0


def test_spm_simulate_json_has_the_promised_keys(tmp_path):
    p = subprocess.run([sys.executable, "-m", "spm_cli.main", "simulate", "--duration", "1", "--json", "--out",
                        str(tmp_path / "run")], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    for k in ("controller", "duration_s", "rms_error", "max_error", "max_abs_s", "frac_outside_boundary",
              "peak_force_n", "saturated_frac", "chattering_index_n", "disturbance_estimate", "staleness_ms",
              "wall_s", "realtime_factor"):
        assert k in s, k
    for k in ("x_mm", "y_mm", "z_mm", "alpha_deg", "beta_deg", "gamma_deg"):
        assert k in s["rms_error"] and k in s["max_error"]
    assert set(s["staleness_ms"]) == {"p50", "p99", "max"}
    assert set(s["disturbance_estimate"]) == {"x_corr", "y_corr", "x_rel_rms", "y_rel_rms"}
    # the run directory: summary and a record numpy and pandas-style CSV readers open directly
    run = tmp_path / "run"
    assert json.loads((run / "summary.json").read_text())["controller"] == "enhanced"
    rec = np.load(run / "record.npy")
    header = (run / "record.csv").read_text().splitlines()[0].split(",")
    csv = np.genfromtxt(run / "record.csv", delimiter=",", skip_header=1)
    assert rec.shape == csv.shape and rec.shape[1] == len(header) and rec.shape[0] == s["ticks"]


def test_the_summary_gives_the_start_offset_the_steady_max_and_both_peak_forces():
    s, cols = simulate(RunOptions(duration_s=1.0))
    # trajectory (21) starts 2.61 mm above home, where the platform stands: the whole run's max z error
    assert s["start_error"]["z_mm"] == pytest.approx(-2.611, abs=0.001)
    assert s["max_error"]["z_mm"] == pytest.approx(2.611, abs=0.001)
    assert s["max_error_steady"]["z_mm"] < 0.5 < s["max_error"]["z_mm"]  # after 0.1 s it is the controller's
    assert all(s["max_error_steady"][k] <= s["max_error"][k] for k in s["max_error"])
    # commanded (the start transient asks more than the drive has) and applied (limited to its peak)
    assert s["drive_peak_force_n"] == 720.0
    assert s["peak_force_n"] > 720.0 >= s["peak_force_applied_n"] > 600.0


def test_a_supervisor_stop_exits_3_and_is_the_first_thing_said(tmp_path):
    p = subprocess.run([sys.executable, "-m", "spm_cli.main", "simulate", "--controller", "pid", "--disturbance",
                        "base-motion"], capture_output=True, text=True, timeout=600)
    assert p.returncode == 3, p.stderr  # experiments.exit_codes.EXIT_SUPERVISOR_STOP
    lines = p.stdout.splitlines()
    assert lines[0].startswith("STOPPED by the supervisor at t = 3.929 s: leg soft limit (leg 4"), lines[:3]
    assert lines[1] == "  dynamics in use: snapshot seq 1566 of server sim, 4.00 ms old (fresh)"
    j = subprocess.run([sys.executable, "-m", "spm_cli.main", "simulate", "--controller", "pid", "--disturbance",
                        "base-motion", "--json"], capture_output=True, text=True, timeout=600)
    assert j.returncode == 3 and json.loads(j.stdout)["supervisor_stop_s"] == pytest.approx(3.929, abs=1e-3)
    ok = subprocess.run([sys.executable, "-m", "spm_cli.main", "simulate", "--duration", "0.5"], capture_output=True,
                        text=True, timeout=600)
    assert ok.returncode == 0 and "STOPPED" not in ok.stdout
