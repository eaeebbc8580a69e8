"""``dvlbridge check-autopilot`` as a user runs it, against the stand-in autopilot over UDP."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from dvlbridge.autopilot.params import Autopilot
from dvlbridge_lab.standin import ARDUPILOT_PARAMS, PX4_PARAMS, StandinAutopilot

pytestmark = pytest.mark.hil

INT32 = mavlink2.MAV_PARAM_TYPE_INT32


def clean_env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if not k.startswith("DVLBRIDGE_")}


def check(
    autopilot: StandinAutopilot, *args: str, config: Path | None = None, timeout: float = 20.0
) -> tuple[int, str]:
    command = [sys.executable, "-m", "dvlbridge.cli", "check-autopilot"]
    command += ["--mavlink", autopilot.url, "--timeout", str(timeout), *args]
    if config is not None:
        command += ["--config", str(config)]
    proc = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=clean_env()
    )
    assert autopilot.wait(lambda: proc.poll() is not None, timeout + 30)
    out, err = proc.communicate()
    assert "Traceback" not in err, err
    return proc.returncode, out


def vpd_config(tmp_path: Path) -> Path:
    path = tmp_path / "dvlbridge.toml"
    path.write_text("[mavlink]\nvision_position_delta = true\n")
    return path


def row(out: str, name: str) -> list[str]:
    return next(line.split() for line in out.splitlines() if line.startswith(name + " "))


def test_matching_parameters_pass() -> None:
    autopilot = StandinAutopilot()
    try:
        code, out = check(autopilot)
    finally:
        autopilot.close()
    assert code == 0, out
    assert out.startswith("ardupilot system 1 component 1")
    assert row(out, "EK3_SRC1_VELXY")[1:4] == ["6", "6", "ok"]
    assert set(autopilot.param_reads) == {n for n in ARDUPILOT_PARAMS if n != "VISO_VEL_M_NSE"}


def test_a_mismatch_fails_and_nothing_is_set_without_fix(tmp_path: Path) -> None:
    autopilot = StandinAutopilot()
    try:
        code, out = check(autopilot, config=vpd_config(tmp_path))
    finally:
        autopilot.close()
    assert code == 1, out
    assert row(out, "EK3_SRC1_POSXY")[1:4] == ["3", "6", "mismatch"]
    assert autopilot.received["PARAM_SET"] == 0
    assert autopilot.params["EK3_SRC1_POSXY"][0] == 3


def test_fix_sets_and_reads_back(tmp_path: Path) -> None:
    autopilot = StandinAutopilot()
    try:
        code, out = check(autopilot, "--fix", config=vpd_config(tmp_path))
    finally:
        autopilot.close()
    assert code == 0, out
    assert row(out, "EK3_SRC1_POSXY")[1:6] == ["3", "->", "6", "6", "fixed"]
    assert autopilot.params["EK3_SRC1_POSXY"][0] == 6
    assert autopilot.received["PARAM_SET"] == 1


def test_px4_integers_are_read_and_fixed_bytewise() -> None:
    params = dict(PX4_PARAMS, EKF2_EV_CTRL=(1.0, INT32))  # position only, no velocity
    autopilot = StandinAutopilot(Autopilot.PX4, params)
    try:
        code, out = check(autopilot, "--fix")
    finally:
        autopilot.close()
    assert code == 0, out
    assert row(out, "EKF2_EV_CTRL")[1:4] == ["1", "->", "5"]
    assert autopilot.params["EKF2_EV_CTRL"][0] == 5


def test_a_silent_autopilot_gives_bounded_retries() -> None:
    autopilot = StandinAutopilot(silent=True)
    try:
        code, out = check(autopilot)
    finally:
        autopilot.close()
    assert code == 1, out
    assert all(
        row(out, name)[1:4] == ["-", row(out, name)[2], "no_answer"] for name in ("VISO_TYPE",)
    )
    assert out.count("no_answer") == 8
    assert autopilot.received["PARAM_REQUEST_READ"] == 8 * 3  # three tries each, no more


def test_no_autopilot_heard_exits_3() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as quiet:
        quiet.bind(("127.0.0.1", 0))
        url = f"udpout:127.0.0.1:{quiet.getsockname()[1]}"
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "dvlbridge.cli",
                "check-autopilot",
                "--mavlink",
                url,
                "--timeout",
                "2",
            ],
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
            env=clean_env(),
        )
    assert proc.returncode == 3 and "no ArduPilot or PX4 heartbeat" in proc.stdout
