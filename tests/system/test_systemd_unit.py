"""The systemd unit: it verifies, its hardening scores, and it says what the daemon needs.

``systemd-analyze verify`` checks that ExecStart= names an executable. The
unit's ExecStart= points at the installed location (/opt/dvlbridge/venv),
which does not exist on a development machine, so the unit is verified twice:
as shipped, where the missing binary must be the *only* complaint, and as a
copy whose ExecStart= names this environment's ``dvlbridge`` entry point (the
same program, the same arguments), which must verify cleanly.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from dvlbridge_lab.unitfile import parse_unit

ROOT = Path(__file__).resolve().parents[2]
UNIT = ROOT / "systemd" / "dvlbridge.service"
SYSUSERS = ROOT / "systemd" / "dvlbridge.sysusers"
INSTALLED_BINARY = "/opt/dvlbridge/venv/bin/dvlbridge"
CONFIG = "/etc/dvlbridge/dvlbridge.toml"
MAX_EXPOSURE = 2.0

needs_analyze = pytest.mark.skipif(
    shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed"
)


@pytest.fixture(scope="module")
def service() -> dict[str, list[str]]:
    return parse_unit(UNIT.read_text())["Service"]


def _dev_entry_point() -> Path:
    entry = Path(sys.executable).parent / "dvlbridge"
    if not entry.exists():
        pytest.skip(f"no dvlbridge entry point next to {sys.executable}")
    return entry


def _verify(path: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["systemd-analyze", "verify", "--man=no", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


@needs_analyze
def test_unit_verifies_with_an_existing_binary(tmp_path: Path) -> None:
    text = UNIT.read_text()
    assert INSTALLED_BINARY in text
    copy = tmp_path / "dvlbridge.service"
    copy.write_text(text.replace(INSTALLED_BINARY, str(_dev_entry_point())))
    result = _verify(copy)
    assert result.returncode == 0, result.stderr
    assert result.stderr.strip() == ""


@needs_analyze
def test_shipped_unit_only_lacks_the_installed_binary() -> None:
    result = _verify(UNIT)
    if Path(INSTALLED_BINARY).exists():
        assert result.returncode == 0, result.stderr
        return
    complaints = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode != 0
    assert len(complaints) == 1, complaints
    assert INSTALLED_BINARY in complaints[0]
    assert "not executable" in complaints[0]


@needs_analyze
def test_security_exposure_at_most_two() -> None:
    result = subprocess.run(
        ["systemd-analyze", "security", "--offline=true", "--no-pager", str(UNIT)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    match = re.search(r"Overall exposure level for \S+: (\d+(?:\.\d+)?)", result.stdout)
    assert match, result.stdout + result.stderr
    exposure = float(match.group(1))
    assert exposure <= MAX_EXPOSURE, result.stdout


def test_notify_watchdog_restart(service: dict[str, list[str]]) -> None:
    assert service["Type"] == ["notify"]
    assert service["NotifyAccess"] == ["main"]
    watchdog = service["WatchdogSec"][0]
    assert re.fullmatch(r"\d+s", watchdog)
    assert int(watchdog[:-1]) >= 2  # the daemon pings every WatchdogSec/2
    assert service["Restart"] == ["on-failure"]
    assert service["RestartPreventExitStatus"] == ["2"]  # dvlbridge's configuration-error exit
    assert service["ExecReload"] == ["/bin/kill -HUP $MAINPID"]


def test_runs_the_bridge_with_the_etc_config(service: dict[str, list[str]]) -> None:
    (exec_start,) = service["ExecStart"]
    assert exec_start.split() == [INSTALLED_BINARY, "--config", CONFIG]
    assert service["ConfigurationDirectory"] == ["dvlbridge"]


def test_unprivileged_identity_with_dialout(service: dict[str, list[str]], tmp_path: Path) -> None:
    (user,) = service["User"]
    assert user not in ("root", "0")
    assert "DynamicUser" not in service
    assert service["SupplementaryGroups"] == ["dialout"]
    if shutil.which("systemd-sysusers") is None:
        pytest.skip("systemd-sysusers is not installed")
    (tmp_path / "etc").mkdir()
    subprocess.run(
        ["systemd-sysusers", f"--root={tmp_path}", str(SYSUSERS)],
        capture_output=True,
        check=True,
        timeout=60,
    )
    entries = [line.split(":") for line in (tmp_path / "etc" / "passwd").read_text().splitlines()]
    (entry,) = [e for e in entries if e[0] == user]
    assert 0 < int(entry[2]) < 1000  # a system user
    assert entry[6] == "/usr/sbin/nologin"


def test_hardening_directives(service: dict[str, list[str]]) -> None:
    for key in (
        "NoNewPrivileges",
        "ProtectHome",
        "PrivateTmp",
        "RestrictSUIDSGID",
        "LockPersonality",
        "ProtectKernelTunables",
        "ProtectKernelModules",
        "ProtectControlGroups",
    ):
        assert service[key] == ["yes"], key
    assert service["ProtectSystem"] == ["strict"]
    assert service["CapabilityBoundingSet"] == [""]
    assert service["RestrictAddressFamilies"] == ["AF_UNIX AF_INET AF_INET6"]
    assert service["SystemCallFilter"][0] == "@system-service"
    assert service["SystemCallArchitectures"] == ["native"]


def test_serial_devices_reachable(service: dict[str, list[str]]) -> None:
    # PrivateDevices=yes hides hot-plugged serial adapters; the device cgroup restricts instead.
    assert service.get("PrivateDevices", ["no"]) == ["no"]
    assert service["DevicePolicy"] == ["closed"]
    allowed = {entry.split()[0] for entry in service["DeviceAllow"]}
    assert {"char-ttyUSB", "char-ttyACM", "char-ttyS"} <= allowed
