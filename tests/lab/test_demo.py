"""``dvlbridge demo`` runs by itself, end to end, and reports honest numbers."""

from __future__ import annotations

import re
import subprocess
import sys

import pytest


@pytest.mark.hil
def test_demo_runs_and_summarises() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "dvlbridge.cli", "demo", "--duration", "4", "--speed", "20"],
        check=False,
        capture_output=True,
        text=True,
        timeout=90,
    )
    out = proc.stdout
    assert proc.returncode == 0, proc.stdout + proc.stderr
    lines = [line for line in out.splitlines() if re.match(r"\[\s*\d+ s\] ensemble", line)]
    assert len(lines) >= 3  # one a second
    sent = int(re.search(r"VISION_SPEED_ESTIMATE (\d+)", out).group(1))  # type: ignore[union-attr]
    decoded = int(re.search(r"(\d+) decoded by the bridge", out).group(1))  # type: ignore[union-attr]
    assert "usec increasing: yes" in out
    assert sent == decoded > 60  # 80 ensembles, no 3-beam outage in the first 80 s
    rows = {
        m.group(1): m.groups()[1:]
        for m in re.finditer(
            r"^\s+(\w+)\s+(\d+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)$", out, re.MULTILINE
        )
    }
    assert "measured" in rows and "all" in rows
    assert float(rows["measured"][2]) < 0.01  # four beams: within noise of the recording
    repaired = [stage for stage in rows if stage not in ("measured", "three_beam", "all")]
    assert repaired, out  # the dropout at 30 s was repaired by some stage
    for stage in repaired:
        assert float(rows[stage][3]) > float(rows["measured"][3])  # and its sigma is larger
