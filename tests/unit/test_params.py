"""The parameter set: validation with clear errors, serialisation, plausibility."""

import dataclasses
import math

import numpy as np
import pytest

from spm_model import (Actuator, HexapodGeometry, LegBody, ParameterError, PlatformParams, RigidBody,
                       default_params)


@pytest.mark.parametrize("field,value,needle", [
    ("base_radius_m", -0.1, "base_radius_m"),
    ("base_radius_m", float("nan"), "finite"),
    ("platform_radius_m", 0.0, "> 0"),
    ("stroke_min_m", 0.95, "stroke_max_m"),
    ("home_height_m", 0.5, "inside the stroke"),
    ("base_pair_separation_deg", 130.0, "(0, 120)"),
])
def test_invalid_geometry_is_rejected_naming_the_parameter(field, value, needle):
    with pytest.raises(ParameterError) as e:
        HexapodGeometry(**{field: value})
    msg = str(e.value)
    assert f"geometry.{field}" in msg and needle in msg
    assert repr(value) in msg or str(value) in msg


def test_stroke_min_equal_max_rejected():
    with pytest.raises(ParameterError, match="stroke_min_m"):
        HexapodGeometry(stroke_min_m=0.85, stroke_max_m=0.85)


@pytest.mark.parametrize("kwargs,needle", [
    ({"mass_kg": 0.0}, "mass_kg"),
    ({"mass_kg": -3.0}, "mass_kg"),
    ({"mass_kg": 1.0, "inertia_kgm2": ((1, 0, 0), (0, -1, 0), (0, 0, 1))}, "positive definite"),
    ({"mass_kg": 1.0, "inertia_kgm2": ((1, 0.5, 0), (0, 1, 0), (0, 0, 1))}, "symmetric"),
    ({"mass_kg": 1.0, "inertia_kgm2": ((0.1, 0, 0), (0, 0.1, 0), (0, 0, 1))}, "I1 + I2"),
    ({"mass_kg": 1.0, "com_m": (0, float("inf"), 0)}, "com_m"),
])
def test_invalid_rigid_body_rejected(kwargs, needle):
    with pytest.raises(ParameterError, match=needle.replace("+", r"\+")):
        RigidBody(**kwargs)


def test_invalid_actuator_and_legs_rejected():
    with pytest.raises(ParameterError, match="peak_force_n"):
        Actuator(peak_force_n=100.0)
    with pytest.raises(ParameterError, match="encoder_pulses_per_rev"):
        Actuator(encoder_pulses_per_rev=0)
    with pytest.raises(ParameterError, match="encoder_pulses_per_rev"):
        Actuator(encoder_pulses_per_rev=2.5)
    with pytest.raises(ParameterError, match="viscous_friction_nspm"):
        Actuator(viscous_friction_nspm=-1.0)
    with pytest.raises(ParameterError, match="cylinder.mass_kg"):
        LegBody(0.0, 0.1, 0.01, name="cylinder")
    with pytest.raises(ParameterError, match="piston.com_from_joint_m"):
        PlatformParams(piston=LegBody(1.0, 2.0, 0.01, name="piston"))


def test_parameters_are_frozen():
    p = default_params()
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.gravity_mps2 = 1.0  # type: ignore[misc]


def test_paper_values_and_derived_actuator_quantities():
    a = default_params().actuator
    assert a.screw_lead_m == 0.025 and a.rated_force_n == 240.0 and a.peak_force_n == 720.0
    assert a.encoder_pulses_per_rev == 3000
    assert a.metres_per_count == pytest.approx(0.025 / 12000)
    assert a.reflected_mass_kg == pytest.approx(0.39e-4 * (2 * math.pi / 0.025) ** 2)
    assert default_params().payload.mass_kg == 64.0


def test_upper_body_combines_plate_and_payload_by_parallel_axis():
    p = default_params()
    ub = p.upper_body()
    assert ub.mass_kg == pytest.approx(p.plate.mass_kg + p.payload.mass_kg)
    # inertia about the combined COM is smaller than the sum about the origin (Steiner)
    about_origin = sum(b.inertia + b.mass_kg * (b.com @ b.com * np.eye(3) - np.outer(b.com, b.com))
                       for b in (p.plate, p.payload))
    c = ub.com
    assert np.allclose(ub.inertia + ub.mass_kg * (c @ c * np.eye(3) - np.outer(c, c)), about_origin)


def test_payload_scale():
    p = default_params().with_payload_scale(0.1)
    assert p.payload.mass_kg == pytest.approx(70.4)
    with pytest.raises(ParameterError, match="payload_error"):
        default_params().with_payload_scale(-1.5)


def test_static_load_is_plausible_for_the_actuators(model):
    # holding the 64 kg payload at home must sit well inside the 240 N rated force
    f = model.static_forces(model.home)
    assert np.all(f > 100.0) and np.all(f < 240.0)


def test_to_dict_has_the_documented_keys():
    d = default_params().to_dict()
    for k in ("base_joints_m", "platform_joints_m", "home_pose", "stroke_m", "euler_convention", "bodies", "actuator"):
        assert k in d
    assert np.array(d["base_joints_m"]).shape == (6, 3)
    for b in d["bodies"].values():
        assert {"mass_kg", "com_m", "inertia_kgm2"} <= set(b)
