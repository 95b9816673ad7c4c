"""Shared fixtures, the hypothesis profile, and the split of the suite; every test is seeded and deterministic.

``tests/unit``: deterministic tests (virtual time; in-process zenoh sessions and short-lived CLI
subprocesses at most). ``tests/system``: the real-time tests that start the servo, the dynamics
server or a launch, marked ``realtime`` here. ``make test-fast`` runs the first, ``make test``
both. Support code lives in ``tests.support``.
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
