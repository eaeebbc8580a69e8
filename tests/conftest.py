"""Shared fixtures and hypothesis profiles.

Profiles: ``default`` keeps the suite quick; ``ci`` and ``deep`` search
harder. Pick one with ``HYPOTHESIS_PROFILE=deep pytest ...``.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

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


def split_ensembles(data: bytes) -> list[bytes]:
    """Cut a clean PD0 file into its ensembles by their length fields (no validation)."""
    out = []
    pos = 0
    while pos < len(data):
        (length,) = struct.unpack_from("<H", data, pos + 2)
        out.append(data[pos : pos + length + 2])
        pos += length + 2
    return out


@pytest.fixture(scope="session")
def real_pd0() -> bytes:
    return REAL_PD0.read_bytes()


@pytest.fixture(scope="session")
def real_ensembles(real_pd0: bytes) -> list[bytes]:
    return split_ensembles(real_pd0)
