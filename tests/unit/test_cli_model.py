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


def _keys(d):
    for k, v in d.items():
        yield k
        if isinstance(v, dict):
            yield from _keys(v)


def spm_here(capsys, *args) -> str:
    """``spm ARGS`` in this process (no interpreter start-up): its stdout."""
    from spm_cli.main import main

    capsys.readouterr()
    assert main(list(args)) == 0
    return capsys.readouterr().out


def test_geometry_without_json_is_a_table_for_a_reader(capsys):
    text = spm_here(capsys, "geometry")
    with pytest.raises(json.JSONDecodeError):
        json.loads(text)  # not raw JSON any more
    full = json.loads(spm_here(capsys, "geometry", "--json"))
    assert "joint centres (m)" in text and "leg 6" in text
    assert max(len(x) for x in text.splitlines()) <= 170
    shown = {k for k in _keys(full) if k in text}
    # every parameter is named (the joint centres, com and inertia as columns)
    assert set(_keys(full)) - shown <= {"base_joints_m", "platform_joints_m", "inertia_kgm2", "com_m"}
    assert f"peak_force_n                     {full['actuator']['peak_force_n']:.7g}" in text
    b1 = full["base_joints_m"][0]
    assert f"leg 1             {b1[0]:+10.4f} {b1[1]:+10.4f}" in text


def test_model_takes_and_gives_degrees(model, capsys):
    out = json.loads(spm_here(capsys, "model", "--pose", "0.01,-0.02,0.005,1,2,-3", "--twist", "0.1,0,0,0,5,0",
                              "--json"))
    assert out["pose_offset"] == {"x_m": 0.01, "y_m": -0.02, "z_m": 0.005, "alpha_deg": 1.0, "beta_deg": 2.0,
                                  "gamma_deg": -3.0}
    ab = out["pose_absolute"]
    assert set(ab) == {"x_m", "y_m", "z_m", "alpha_deg", "beta_deg", "gamma_deg"}
    assert ab["alpha_deg"] == pytest.approx(1.0) and ab["gamma_deg"] == pytest.approx(-3.0)
    assert ab["z_m"] == pytest.approx(model.home[2] + 0.005)
    assert out["twist"]["wy_degps"] == 5.0
    # the twist's angular rates are degrees/s: the model gets them in rad/s
    pose = model.home + np.array([0.01, -0.02, 0.005, *np.radians([1, 2, -3])])
    twist = np.array([0.1, 0, 0, 0, np.radians(5.0), 0])
    assert np.allclose(out["V"], model.joint_dynamics(pose, twist).V, atol=1e-9)
    assert np.allclose(out["leg_rates_mps"], model.leg_rates(pose, twist)[0], atol=1e-12)
    first = spm_here(capsys, "model", "--pose", "0,0,0,0,0,2").splitlines()[0]
    assert first.startswith("pose (absolute): x_m 0, y_m 0, z_m ") and first.endswith("gamma_deg 2")
    from spm_cli.main import build_parser

    sub = dict(build_parser()._subparsers._group_actions[0].choices)["model"]
    helps = {a.dest: a.help for a in sub._actions}
    assert "degrees" in helps["pose"] and "degrees/s" in helps["twist"] and "degrees" in sub.description
