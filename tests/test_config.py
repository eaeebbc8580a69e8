"""Configuration: precedence, conversion, one message listing every problem, the sample file."""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys
from pathlib import Path

import pytest

from dvlbridge import config
from dvlbridge.errors import ConfigError
from dvlbridge.repair.registry import DEFAULT_ORDER

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "systemd" / "dvlbridge.toml"


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "dvlbridge.toml"
    path.write_text(text)
    return path


def test_defaults_need_only_a_port() -> None:
    c = config.load({"port": "/dev/ttyUSB0"}, env={})
    assert c.serial.port == "/dev/ttyUSB0"
    assert c.serial.baud == 115_200
    assert c.mavlink.url == "udpout:127.0.0.1:14550"
    assert c.repair.order == DEFAULT_ORDER
    assert c.budget_s == pytest.approx(0.010)
    assert c.dvl.beam_angle_deg is None and c.dvl.convex is None
    assert c.models_path is None


def test_precedence_cli_env_file_default(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        '[serial]\nport = "/dev/file"\nbaud = 9600\n[repair]\nbudget_ms = 5.0\n'
        "[mavlink]\nsystem_id = 7\n",
    )
    env = {"DVLBRIDGE_SERIAL_BAUD": "19200", "DVLBRIDGE_REPAIR_BUDGET_MS": "7.5"}
    c = config.load({"budget_ms": 3.0}, env=env, config_file=path)
    assert c.serial.port == "/dev/file"  # file only
    assert c.serial.baud == 19_200  # env beats file
    assert c.budget_s == pytest.approx(0.003)  # command line beats env
    assert c.mavlink.system_id == 7
    assert c.mavlink.component_id == 197  # default
    assert c.source_file == path


def test_config_file_from_environment(tmp_path: Path) -> None:
    path = write(tmp_path, '[serial]\nport = "socket://127.0.0.1:9"\n')
    c = config.load({}, env={"DVLBRIDGE_CONFIG": str(path)})
    assert c.serial.port == "socket://127.0.0.1:9"


def test_environment_text_conversion() -> None:
    env = {
        "DVLBRIDGE_SERIAL_PORT": "/dev/x",
        "DVLBRIDGE_REPAIR_ORDER": "average, libeamsnet",
        "DVLBRIDGE_MAVLINK_ODOMETRY": "yes",
        "DVLBRIDGE_DVL_BEAM_ANGLE_DEG": "30",
        "DVLBRIDGE_DVL_CONVEX": "false",
        "DVLBRIDGE_MAVLINK_SYSTEM_ID": "0x10",
    }
    c = config.load({}, env=env)
    assert c.repair.order == ("average", "libeamsnet")
    assert c.mavlink.odometry is True
    assert c.dvl.beam_angle_deg == 30.0
    assert c.dvl.convex is False
    assert c.mavlink.system_id == 16


def test_auto_values_in_file(tmp_path: Path) -> None:
    path = write(tmp_path, '[dvl]\nbeam_angle_deg = "auto"\nconvex = true\nlayout = "janus"\n')
    c = config.load({"port": "/dev/x"}, env={}, config_file=path)
    assert c.dvl.beam_angle_deg is None and c.dvl.convex is True and c.dvl.layout == "janus"


def test_every_problem_in_one_error(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        '[serial]\nbaud = "fast"\n[dvl]\nlayout = "x"\nmounting_pitch_deg = 95\ncolour = 1\n'
        "[nonsense]\na = 1\n[repair]\norder = []\n",
    )
    env = {"DVLBRIDGE_MAVLINK_HEARTBEAT_HZ": "often", "DVLBRIDGE_TYPO": "1"}
    with pytest.raises(ConfigError) as info:
        config.load({"mavlink": "ftp:x"}, env=env, config_file=path)
    text = "\n".join(info.value.problems)
    for needle in (
        "serial.baud",
        "dvl.layout",
        "dvl.mounting_pitch_deg",
        "unknown key dvl.colour",
        "unknown section [nonsense]",
        "repair.order: the repair order names no stage",
        "mavlink.heartbeat_hz",
        "DVLBRIDGE_TYPO",
        "serial.port is required",
        "mavlink.url 'ftp:x'",
    ):
        assert needle in text, needle
    assert len(info.value.problems) == 10


def test_unknown_and_repeated_stages() -> None:
    env = {"DVLBRIDGE_REPAIR_ORDER": "average,magic,average"}
    with pytest.raises(ConfigError) as info:
        config.load({"port": "/dev/x"}, env=env)
    assert len(info.value.problems) == 2
    assert "'magic'" in info.value.problems[0] and "twice" in info.value.problems[1]


def test_toml_types_are_not_coerced(tmp_path: Path) -> None:
    """In TOML a string is not a number: "9600" for baud is a mistake worth reporting."""
    path = write(tmp_path, '[serial]\nport = "/dev/x"\nbaud = "9600"\n[mavlink]\nodometry = 1\n')
    with pytest.raises(ConfigError) as info:
        config.load({}, env={}, config_file=path)
    assert len(info.value.problems) == 2


def test_unreadable_and_malformed_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="config file"):
        config.load({"port": "/dev/x"}, env={}, config_file=tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match="config file"):
        config.load({"port": "/dev/x"}, env={}, config_file=write(tmp_path, "[serial\n"))


def test_sample_documents_every_key_with_its_default(tmp_path: Path) -> None:
    text = SAMPLE.read_text()
    documented: dict[str, set[str]] = {}
    section = ""
    uncommented = []
    for line in text.splitlines():
        if m := re.fullmatch(r"\[(\w+)\]", line):
            section = m.group(1)
            uncommented.append(line)
        elif m := re.fullmatch(r"# (\w+) = (.+)", line):
            documented.setdefault(section, set()).add(m.group(1))
            if m.group(1) != "port":
                uncommented.append(line[2:])
    for name, cls in config.SECTIONS.items():
        assert documented.get(name) == {f.name for f in dataclasses.fields(cls)}, name
    # the values shown are the defaults
    path = write(tmp_path, "\n".join(uncommented) + "\n")
    assert config.load({"port": "/dev/x"}, env={}, config_file=path) == dataclasses.replace(
        config.load({"port": "/dev/x"}, env={}), source_file=path
    )


def test_invalid_config_exits_2_with_one_message(tmp_path: Path) -> None:
    path = write(tmp_path, "[dvl]\nlayout = 3\n")
    proc = subprocess.run(
        [sys.executable, "-m", "dvlbridge.cli", "--config", str(path), "--baud", "12"],
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
        env={"PATH": "/usr/bin:/bin"},
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.count("invalid configuration") == 1
    assert "dvl.layout" in proc.stderr and "serial.baud" in proc.stderr
    assert "serial.port is required" in proc.stderr
