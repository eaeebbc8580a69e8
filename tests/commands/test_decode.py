"""``dvlbridge decode``: JSON lines on stdout, one summary line on stderr."""

from __future__ import annotations

import json
import subprocess
import sys
from datetime import datetime
from pathlib import Path
from typing import Any

import pytest
from conftest import REAL_PD0, TEST_DATA

KEYS = {
    "ensemble",
    "time",
    "bt_velocity",
    "bt_valid",
    "bt_range",
    "bt_correlation",
    "bt_percent_good",
    "heading",
    "pitch",
    "roll",
    "beam_angle",
    "coord",
}


def decode(path: str, stdin: bytes | None = None) -> subprocess.CompletedProcess[bytes]:
    return subprocess.run(
        [sys.executable, "-m", "dvlbridge.cli", "decode", path],
        input=stdin,
        capture_output=True,
        timeout=60,
        check=False,
    )


def summary(stderr: bytes) -> dict[str, int]:
    lines = stderr.decode().strip().splitlines()
    assert len(lines) == 1, lines
    return {k: int(v) for k, v in (item.split("=") for item in lines[0].split())}


@pytest.fixture(scope="module")
def real_run() -> subprocess.CompletedProcess[bytes]:
    return decode(str(REAL_PD0))


@pytest.fixture(scope="module")
def real_objects(real_run: subprocess.CompletedProcess[bytes]) -> list[dict[str, Any]]:
    return [json.loads(line) for line in real_run.stdout.decode().splitlines()]


def test_real_file_has_690_ensembles_and_no_checksum_error(
    real_run: subprocess.CompletedProcess[bytes], real_objects: list[dict[str, Any]]
) -> None:
    assert real_run.returncode == 0
    assert len(real_objects) == 690
    assert [o["ensemble"] for o in real_objects] == list(range(1, 691))
    s = summary(real_run.stderr)
    assert s["ensembles"] == 690 and s["checksum_errors"] == 0 and s["bytes_skipped"] == 0


def test_real_file_ensemble_206_has_beams_3_and_4_null(real_objects: list[dict[str, Any]]) -> None:
    e = real_objects[205]
    assert e["ensemble"] == 206
    assert e["bt_velocity"] == [-0.078, 0.071, None, None]
    assert e["bt_valid"] == [True, True, False, False]
    others = [o["ensemble"] for o in real_objects if None in o["bt_velocity"]]
    assert others == [206]
    assert [o["ensemble"] for o in real_objects if not all(o["bt_valid"])] == [206]


def test_json_fields(real_objects: list[dict[str, Any]]) -> None:
    for o in real_objects:
        assert set(o) == KEYS
        assert datetime.fromisoformat(o["time"]).utcoffset() is not None
        assert len(o["bt_velocity"]) == 4 and len(o["bt_range"]) == 4
        assert o["beam_angle"] == 30.0 and o["coord"] == "beam"
        assert 0.0 <= o["heading"] < 360.0
    times = [datetime.fromisoformat(o["time"]) for o in real_objects]
    assert times == sorted(times)
    assert all(isinstance(r, float) and r > 0 for r in real_objects[0]["bt_range"])


def test_dash_reads_stdin(real_run: subprocess.CompletedProcess[bytes]) -> None:
    piped = decode("-", stdin=REAL_PD0.read_bytes())
    assert piped.returncode == 0
    assert piped.stdout == real_run.stdout
    assert summary(piped.stderr)["ensembles"] == 690


def test_damaged_capture_is_counted() -> None:
    run = decode(str(TEST_DATA / "vmdas02_bad_checksum.pd0"))
    assert run.returncode == 0
    assert [json.loads(line)["ensemble"] for line in run.stdout.decode().splitlines()] == [205, 207]
    s = summary(run.stderr)
    assert s["ensembles"] == 2 and s["checksum_errors"] == 1 and s["bytes_skipped"] == 1921


def test_missing_file_fails_cleanly(tmp_path: Path) -> None:
    run = decode(str(tmp_path / "absent.pd0"))
    assert run.returncode == 1
    assert run.stdout == b""
    assert b"absent.pd0" in run.stderr and b"Traceback" not in run.stderr
