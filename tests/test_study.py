"""Monte Carlo studies (``spm study``) and what they need of a run: the disturbance's amplitude scale."""

from __future__ import annotations

import numpy as np

from experiments.sweep import WALL_CLOCK_FIELDS, Point, run_point
from hil.disturbance import disturbance_from_option


def test_disturbance_scale_multiplies_every_amplitude_and_one_is_the_same_object():
    d = disturbance_from_option("forces")
    assert d.scaled(1.0) is d  # the default runs are untouched, bit for bit
    h = d.scaled(0.5)
    t = np.linspace(0, 10, 101)
    assert np.array_equal(h.evaluate(t), 0.5 * d.evaluate(t))
    assert np.array_equal(d.evaluate(t), disturbance_from_option("forces").evaluate(t))  # the original is unchanged


def test_point_keys_without_a_scale_are_those_of_earlier_sweeps():
    p = Point("enhanced", "paper", "none")
    assert "disturbance_scale" not in p.key  # points.jsonl of sweeps before the scale still resume
    assert '"disturbance_scale": 0.5' in Point("enhanced", "paper", "none", disturbance_scale=0.5).key


def test_a_zero_scaled_disturbance_runs_as_no_disturbance():
    a = run_point(Point("enhanced", "paper", "none", disturbance="forces", duration_s=1.0, disturbance_scale=0.0))
    b = run_point(Point("enhanced", "paper", "none", disturbance="none", duration_s=1.0))
    c = run_point(Point("enhanced", "paper", "none", disturbance="forces", duration_s=1.0))
    skip = {*WALL_CLOCK_FIELDS, "key", "disturbance", "disturbance_scale"}
    assert {k: v for k, v in a.items() if k not in skip} == {k: v for k, v in b.items() if k not in skip}
    assert c["rms_x_mm"] > 1.2 * a["rms_x_mm"]  # the unscaled disturbance does act
    assert a["disturbance_scale"] == 0.0 and "disturbance_scale" not in c
