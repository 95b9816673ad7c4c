"""Shared fixtures and hypothesis strategies; every test is seeded and deterministic."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

from spm_model import PlatformModel

settings.register_profile("project", derandomize=True, database=None, deadline=None, max_examples=60,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
settings.load_profile("project")

_MODEL = PlatformModel()
# a box of pose offsets (m, rad) that mostly stays inside the stroke; strategies filter the rest
POSE_SPAN = np.array([0.07, 0.07, 0.035, np.radians(6), np.radians(6), np.radians(12)])


@pytest.fixture(scope="session")
def model() -> PlatformModel:
    return _MODEL


@st.composite
def poses(draw, span=POSE_SPAN):
    """Absolute poses inside the workspace (every leg inside the stroke)."""
    f = np.array([draw(st.floats(-1.0, 1.0)) for _ in range(6)])
    pose = _MODEL.home + f * span
    if _MODEL.ik(pose).violations:
        # scale back towards home until inside; keeps the draw useful instead of rejecting it
        for s in (0.7, 0.5, 0.3, 0.1):
            pose = _MODEL.home + s * f * span
            if not _MODEL.ik(pose).violations:
                break
    return pose


@st.composite
def twists(draw, lin=0.4, ang=1.5):
    """Twists [v, omega] up to 0.4 m/s and 1.5 rad/s per component."""
    return np.array([draw(st.floats(-lin, lin)) for _ in range(3)] + [draw(st.floats(-ang, ang)) for _ in range(3)])


@pytest.fixture(scope="session")
def quick_reference(tmp_path_factory):
    """The quick sweep on the local process pool (in this process, before any Dask): ``(out_dir, result)``."""
    from experiments.sweep import quick_config, sweep

    out = tmp_path_factory.mktemp("quick-reference") / "pool"
    return out, sweep(quick_config(), out, workers=2, progress=False)
