"""Shared fixtures, the hypothesis profile, and the split of the suite; every test is seeded and deterministic.

``tests/unit``: deterministic tests (virtual time; in-process zenoh sessions and short-lived CLI
processes at most), run on both cores by ``make test-fast``. ``tests/system``: the tests that start
real processes and services in real time (the servo, the dynamics server, a launch, a Dask
cluster), marked ``realtime`` here, run one at a time. ``make test`` runs both. Support code
lives in ``tests.support``.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

from spm_model import PlatformModel

settings.register_profile("project", derandomize=True, database=None, deadline=None, max_examples=60,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
settings.load_profile("project")

_MODEL = PlatformModel()
_SYSTEM = Path(__file__).parent / "system"


def pytest_collection_modifyitems(config, items):
    for item in items:
        if _SYSTEM in Path(str(item.fspath)).parents:
            item.add_marker(pytest.mark.realtime)


@pytest.fixture(scope="session")
def model() -> PlatformModel:
    return _MODEL


@pytest.fixture(scope="session")
def quick_reference(tmp_path_factory):
    """The quick sweep on the local process pool (in this process, before any Dask): ``(out_dir, result)``."""
    from experiments.sweep import quick_config, sweep

    out = tmp_path_factory.mktemp("quick-reference") / "pool"
    return out, sweep(quick_config(), out, workers=2, progress=False)
