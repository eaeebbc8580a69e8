"""Shared fixtures and hypothesis profiles.

Profiles: ``default`` keeps the suite quick; ``ci`` and ``deep`` search
harder. Pick one with ``HYPOTHESIS_PROFILE=deep pytest ...``.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import structlog
from hypothesis import HealthCheck, settings

from dvlbridge.pd0 import split_ensembles

settings.register_profile(
    "default", max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile(
    "ci", max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile(
    "deep", max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))

REPO = Path(__file__).resolve().parent.parent
TEST_DATA = Path(__file__).resolve().parent / "data"
REAL_PD0 = REPO / "data" / "pd0" / "vmdas02_os.ENR"


@pytest.fixture(autouse=True)
def _fresh_logging() -> None:
    """Each test starts from structlog's defaults: a command run by an earlier test
    (``main([...])``) configures logging, at its level, for the whole process."""
    structlog.reset_defaults()


@pytest.fixture(scope="session")
def real_pd0() -> bytes:
    return REAL_PD0.read_bytes()


@pytest.fixture(scope="session")
def real_ensembles(real_pd0: bytes) -> list[bytes]:
    return split_ensembles(real_pd0)
