"""The model subcommands' contracts: JSON keys, values, errors."""

import json
import subprocess
import sys

import numpy as np
import pytest

from spm_model.workspace import TABLE_1, TOLERANCE


def spm(*args, check=True):
    p = subprocess.run([sys.executable, "-m", "spm_cli.main", *args], capture_output=True, text=True, timeout=300)
    if check:
        assert p.returncode == 0, p.stderr
    return p


def test_workspace_json_within_table_1():
    out = json.loads(spm("workspace", "--json").stdout)
    for k, (lo, hi) in TABLE_1.items():
        got = out["single_dof"][k]
        assert abs(got[0] - lo) <= TOLERANCE[k] and abs(got[1] - hi) <= TOLERANCE[k]


def test_geometry_json_holds_the_whole_parameter_set():
    out = json.loads(spm("geometry", "--json").stdout)
    assert np.array(out["base_joints_m"]).shape == (6, 3)
    assert np.array(out["platform_joints_m"]).shape == (6, 3)
    assert out["stroke_m"][0] < out["stroke_m"][1]
    assert set(out["home_pose"]) == {"x_m", "y_m", "z_m", "alpha_deg", "beta_deg", "gamma_deg"}
    assert "Rz(gamma)" in out["euler_convention"]
    for b in ("plate", "payload", "cylinder", "piston"):
        assert out["bodies"][b]["mass_kg"] > 0
    assert out["actuator"]["screw_lead_m"] == 0.025


def test_model_json_is_consistent(model):
    out = json.loads(spm("model", "--pose", "0.01,-0.02,0.005,1,2,-3", "--twist", "0.1,0,0,0,0.2,0", "--json").stdout)
    M = np.array(out["M"])
    assert np.allclose(M, M.T) and np.linalg.eigvalsh(M).min() > 0
    assert np.array(out["jacobian"]).shape == (6, 6)
    assert len(out["legs_m"]) == 6 and len(out["static_forces_n"]) == 6
    # holding still: the static forces are the gravity term at that pose
    pose = model.home + np.array([0.01, -0.02, 0.005, *np.radians([1, 2, -3])])
    assert np.allclose(out["static_forces_n"], model.joint_dynamics(pose).G, atol=1e-9)


@pytest.mark.parametrize("args,needle", [
    (["model", "--pose", "1,2,3"], "--pose"),
    (["model", "--pose", "a,b,c,d,e,f"], "--pose"),
    (["model", "--twist", "0,0,0,0,0,nan"], "--twist"),
])
def test_bad_input_one_line_exit_2(args, needle):
    p = spm(*args, check=False)
    assert p.returncode == 2
    assert needle in p.stderr and len(p.stderr.strip().splitlines()) == 1
