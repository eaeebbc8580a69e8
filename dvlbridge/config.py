"""The bridge's configuration: frozen dataclasses, one validation pass.

Precedence, highest first: command line, ``DVLBRIDGE_<SECTION>_<KEY>``
environment variables (e.g. ``DVLBRIDGE_SERIAL_PORT``,
``DVLBRIDGE_REPAIR_ORDER=average,libeamsnet``), the TOML file, the defaults
below. ``systemd/dvlbridge.toml`` documents every key with its default.

Every source is merged into one table of raw values first; :func:`load`
then converts and checks all of them and raises a single
:class:`~dvlbridge.errors.ConfigError` listing every problem.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_type_hints

from dvlbridge.autopilot.origin import TRIES as ORIGIN_TRIES
from dvlbridge.autopilot.origin import origin_problem
from dvlbridge.dvl_setup import DEFAULT_COMMANDS, DEFAULT_TIMEOUT_S, check_commands
from dvlbridge.errors import ConfigError
from dvlbridge.repair.registry import DEFAULT_ORDER, order_problems
from dvlbridge.signing import key_file_problem
from dvlbridge.transport.mavlink_endpoints import parse_url

ENV_PREFIX = "DVLBRIDGE_"
#: Environment variable naming the config file when ``--config`` is not given.
ENV_CONFIG_FILE = "DVLBRIDGE_CONFIG"
#: The sentinel string for values taken from the instrument (beam angle, convex).
AUTO = "auto"

Check = Callable[[Any], str | None]


def _between(lo: float, hi: float) -> Check:
    def check(value: Any) -> str | None:
        return None if lo <= value <= hi else f"must be between {lo:g} and {hi:g}"

    return check


def _one_of(*choices: str) -> Check:
    def check(value: Any) -> str | None:
        return None if value in choices else f"must be one of {', '.join(choices)}"

    return check


def _not_empty(value: Any) -> str | None:
    return None if value else "must not be empty"


def _origin(value: Any) -> str | None:
    return origin_problem(value) if value else None


def parse_listen(text: str) -> tuple[str, int]:
    """(host, port) of ``HOST:PORT``, port 0 meaning any free one; ValueError says why not."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) < 65_536:
        raise ValueError(f"{text!r}: expected HOST:PORT")
    return host, int(port)


def _listen(value: Any) -> str | None:
    if not value:
        return None
    try:
        parse_listen(value)
    except ValueError as err:
        return str(err)
    return None


def _opt(default: Any, check: Check | None = None, doc: str = "") -> Any:
    return field(default=default, metadata={"check": check, "doc": doc})


@dataclass(frozen=True)
class SerialConfig:
    port: str = _opt("", doc="device path or pyserial URL of the DVL")
    baud: int = _opt(115_200, _between(300, 4_000_000))
    reconnect_max_s: float = _opt(1.0, _between(0.05, 60.0), "cap of the reconnect backoff")


@dataclass(frozen=True)
class MavlinkConfig:
    url: str = _opt("udpout:127.0.0.1:14550", _not_empty)
    system_id: int = _opt(1, _between(1, 255))
    component_id: int = _opt(197, _between(1, 255))
    heartbeat_hz: float = _opt(1.0, _between(0.1, 10.0))
    target_system: int = _opt(1, _between(1, 255), "the autopilot (ATTITUDE requests)")
    target_component: int = _opt(1, _between(0, 255))
    autopilot_sysid: int = _opt(0, _between(0, 255), "0: the target_system's HEARTBEAT")
    autopilot_compid: int = _opt(0, _between(0, 255), "0: learned from its HEARTBEAT")
    signing_key_file: str = _opt("", doc="empty: no MAVLink 2 signing")
    signing_state_file: str = _opt(
        AUTO, doc='"auto": signing-state.json in $STATE_DIRECTORY (systemd); "": not kept'
    )
    vision_position_delta: bool = _opt(False)
    odometry: bool = _opt(False)
    distance_sensor: bool = _opt(False)


@dataclass(frozen=True)
class AttitudeConfig:
    source: Literal["autopilot", "dvl"] = _opt("autopilot", _one_of("autopilot", "dvl"))
    stale_s: float = _opt(0.5, _between(0.01, 10.0))
    request_hz: float = _opt(20.0, _between(1.0, 100.0))


@dataclass(frozen=True)
class DvlConfig:
    layout: Literal["paper", "janus"] = _opt("paper", _one_of("paper", "janus"))
    beam_angle_deg: float | None = _opt(None, _between(1.0, 60.0), "None: from the fixed leader")
    convex: bool | None = _opt(None, doc="None: from the fixed leader")
    mounting_roll_deg: float = _opt(0.0, _between(-180.0, 180.0))
    mounting_pitch_deg: float = _opt(0.0, _between(-90.0, 90.0))
    mounting_yaw_deg: float = _opt(0.0, _between(-360.0, 360.0))
    beam_sigma_m_s: float = _opt(0.002, _between(1e-5, 1.0), "1-sigma noise of a measured beam")
    max_history_gap_s: float = _opt(3.0, _between(0.1, 600.0), "older beam history is dropped")
    configure: bool = _opt(False, doc="send the command set at start-up and after each reconnect")
    commands: tuple[str, ...] = _opt(DEFAULT_COMMANDS, check_commands)
    command_timeout_s: float = _opt(DEFAULT_TIMEOUT_S, _between(0.1, 60.0), "per command")


@dataclass(frozen=True)
class RecordConfig:
    dir: str = _opt("", doc="empty: no recording")
    file_bytes: int = _opt(16 * 1024 * 1024, _between(4096, 2**40), "rotate at this size")
    file_age_s: float = _opt(3600.0, _between(1.0, 7 * 86_400.0), "rotate at this age")
    budget_bytes: int = _opt(1024**3, _between(8192, 2**50), "oldest files deleted beyond")


@dataclass(frozen=True)
class RepairConfig:
    order: tuple[str, ...] = _opt(DEFAULT_ORDER)
    budget_ms: float = _opt(10.0, _between(0.1, 1000.0))
    models_dir: str = _opt("", doc="empty: the models shipped with dvlbridge")
    shadow: bool = _opt(
        True, doc="score the stages on measured ensembles; skip those shown worse (untrusted)"
    )


@dataclass(frozen=True)
class LogConfig:
    format: Literal["auto", "json", "console"] = _opt("auto", _one_of("auto", "json", "console"))
    level: str = _opt("info", _one_of("debug", "info", "warning", "error"))
    stats_interval_s: float = _opt(10.0, _between(0.1, 3600.0))


@dataclass(frozen=True)
class AutopilotConfig:
    origin: tuple[float, ...] = _opt((), _origin, "[lat_deg, lon_deg, alt_m]; empty: none sent")
    origin_tries: int = _opt(ORIGIN_TRIES, _between(1, 100))
    check_parameters: bool = _opt(True, doc="read and compare the EKF's parameters")
    param_retry_s: float = _opt(1.0, _between(0.05, 60.0))
    param_tries: int = _opt(3, _between(1, 20))
    timesync: bool = _opt(True, doc="answer TIMESYNC and estimate the autopilot's clock")
    health: bool = _opt(True, doc="NAMED_VALUE_* at 1 Hz and STATUSTEXT on state changes")


@dataclass(frozen=True)
class StatusConfig:
    listen: str = _opt("", _listen, 'HOST:PORT of the status page ("127.0.0.1:8088"); "": off')


@dataclass(frozen=True)
class Config:
    serial: SerialConfig = field(default_factory=SerialConfig)
    mavlink: MavlinkConfig = field(default_factory=MavlinkConfig)
    attitude: AttitudeConfig = field(default_factory=AttitudeConfig)
    dvl: DvlConfig = field(default_factory=DvlConfig)
    repair: RepairConfig = field(default_factory=RepairConfig)
    log: LogConfig = field(default_factory=LogConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)
    status: StatusConfig = field(default_factory=StatusConfig)
    #: The file the configuration came from (kept for SIGHUP reloads).
    source_file: Path | None = None

    @property
    def budget_s(self) -> float:
        return self.repair.budget_ms / 1000.0

    @property
    def models_path(self) -> Path | None:
        return Path(self.repair.models_dir) if self.repair.models_dir else None


SECTIONS: dict[str, type[Any]] = {
    f.name: f.default_factory  # type: ignore[misc]
    for f in dataclasses.fields(Config)
    if f.name != "source_file"
}

#: Command-line destinations (argparse ``dest``) -> (section, key).
CLI_KEYS: dict[str, tuple[str, str]] = {
    "port": ("serial", "port"),
    "baud": ("serial", "baud"),
    "mavlink": ("mavlink", "url"),
    "budget_ms": ("repair", "budget_ms"),
    "attitude": ("attitude", "source"),
    "log_format": ("log", "format"),
    "log_level": ("log", "level"),
    "record": ("record", "dir"),
}

#: section -> key -> (value, where it came from, whether it is text to parse)
Raw = dict[str, dict[str, tuple[Any, str, bool]]]


def _to_bool(value: Any, from_text: bool, optional: bool) -> bool:
    if isinstance(value, bool):
        return value
    if from_text and isinstance(value, str) and value.lower() in ("1", "true", "yes", "on"):
        return True
    if from_text and isinstance(value, str) and value.lower() in ("0", "false", "no", "off"):
        return False
    raise ValueError("must be true or false" + (" or auto" if optional else ""))


def _to_strings(value: Any, from_text: bool, optional: bool) -> tuple[str, ...]:
    if from_text and isinstance(value, str):
        value = [v.strip() for v in value.split(",") if v.strip()]
    if not isinstance(value, list | tuple) or not all(isinstance(v, str) for v in value):
        raise ValueError("must be a list of strings")
    return tuple(value)


def _to_floats(value: Any, from_text: bool, optional: bool) -> tuple[float, ...]:
    if from_text and isinstance(value, str):
        try:
            value = [float(v) for v in value.split(",") if v.strip()]
        except ValueError:
            raise ValueError("must be a list of numbers") from None
    if not isinstance(value, list | tuple) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in value
    ):
        raise ValueError("must be a list of numbers")
    return tuple(float(v) for v in value)


def _to_float(value: Any, from_text: bool, optional: bool) -> float:
    auto = " or auto" if optional else ""
    if isinstance(value, bool):
        raise ValueError("must be a number")
    if from_text and isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            raise ValueError(f"must be a number{auto}") from None
    if not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"must be a finite number{auto}")
    return float(value)


def _to_int(value: Any, from_text: bool, optional: bool) -> int:
    if from_text and isinstance(value, str):
        try:
            value = int(value, 0)
        except ValueError:
            raise ValueError("must be an integer") from None
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError("must be an integer")
    return value


def _to_str(value: Any, from_text: bool, optional: bool) -> str:
    if not isinstance(value, str):
        raise ValueError("must be a string")
    return value


#: Converters by the first type named in a field's annotation (checked in this order).
_CONVERTERS: tuple[tuple[str, Callable[[Any, bool, bool], Any]], ...] = (
    ("bool", _to_bool),
    ("tuple[float", _to_floats),
    ("tuple", _to_strings),
    ("float", _to_float),
    ("int", _to_int),
)


def _convert(value: Any, hint: Any, from_text: bool) -> Any:
    """Convert one raw value to the field's type; raises ValueError with a reason."""
    text = hint if isinstance(hint, str) else repr(hint)
    optional = "None" in text
    if optional and (value is None or (isinstance(value, str) and value.lower() == AUTO)):
        return None
    convert = next((c for name, c in _CONVERTERS if name in text), _to_str)
    return convert(value, from_text, optional)


def _from_toml(path: Path, raw: Raw, problems: list[str]) -> None:
    try:
        with path.open("rb") as f:
            table = tomllib.load(f)
    except OSError as err:
        problems.append(f"config file {path}: {err.strerror or err}")
        return
    except tomllib.TOMLDecodeError as err:
        problems.append(f"config file {path}: {err}")
        return
    for section, body in table.items():
        if section not in SECTIONS:
            problems.append(f"{path}: unknown section [{section}]")
            continue
        if not isinstance(body, dict):
            problems.append(f"{path}: {section} must be a table [{section}]")
            continue
        for key, value in body.items():
            raw[section][key] = (value, str(path), False)


def _from_env(env: Mapping[str, str], raw: Raw, problems: list[str]) -> None:
    names = {
        f"{ENV_PREFIX}{section}_{f.name}".upper(): (section, f.name)
        for section, cls in SECTIONS.items()
        for f in dataclasses.fields(cls)
    }
    for name, value in env.items():
        if not name.startswith(ENV_PREFIX) or name == ENV_CONFIG_FILE:
            continue
        if name not in names:
            problems.append(f"unknown environment variable {name}")
            continue
        section, key = names[name]
        raw[section][key] = (value, f"env {name}", True)


def load(
    cli: Mapping[str, Any] | None = None,
    env: Mapping[str, str] | None = None,
    config_file: Path | None = None,
    require_port: bool = True,
) -> Config:
    """Merge defaults, the file, the environment and the command line; validate once.

    ``cli`` maps argparse destinations (see :data:`CLI_KEYS`) to values, None
    meaning "not given". ``env`` defaults to :data:`os.environ`. The file is
    ``config_file``, else ``$DVLBRIDGE_CONFIG``, else none. Tools that never open
    the DVL pass ``require_port=False``.
    """
    env = os.environ if env is None else env
    cli = cli or {}
    problems: list[str] = []
    raw: Raw = {section: {} for section in SECTIONS}
    if config_file is None and env.get(ENV_CONFIG_FILE):
        config_file = Path(env[ENV_CONFIG_FILE])
    if config_file is not None:
        _from_toml(config_file, raw, problems)
    _from_env(env, raw, problems)
    for dest, (section, key) in CLI_KEYS.items():
        if cli.get(dest) is not None:
            raw[section][key] = (cli[dest], f"--{dest.replace('_', '-')}", False)

    sections = {s: _section(s, cls, raw[s], problems) for s, cls in SECTIONS.items()}
    config = Config(**sections, source_file=config_file)
    problems += _cross_checks(config, require_port)
    if problems:
        raise ConfigError(problems)
    return config


def _section(
    section: str, cls: type[Any], raw: dict[str, tuple[Any, str, bool]], problems: list[str]
) -> Any:
    """One section's dataclass from its raw values; each bad value is a problem, not a field."""
    hints = get_type_hints(cls)
    known = {f.name: f for f in dataclasses.fields(cls)}
    values: dict[str, Any] = {}
    for key, (value, origin, from_text) in raw.items():
        where = f"{section}.{key} ({origin})"
        if key not in known:
            problems.append(f"unknown key {section}.{key} ({origin})")
            continue
        try:
            converted = _convert(value, hints[key], from_text)
        except ValueError as err:
            problems.append(f"{where}: {err}, got {value!r}")
            continue
        check = known[key].metadata.get("check")
        reason = check(converted) if check is not None and converted is not None else None
        if reason:
            problems.append(f"{where}: {reason}, got {value!r}")
            continue
        values[key] = converted
    return cls(**values)


def _cross_checks(config: Config, require_port: bool) -> list[str]:
    problems = []
    if require_port and not config.serial.port:
        problems.append("serial.port is required (--port, DVLBRIDGE_SERIAL_PORT or [serial] port)")
    problems += [f"repair.order: {p}" for p in order_problems(config.repair.order)]
    if config.record.budget_bytes < 2 * config.record.file_bytes:
        problems.append("record.budget_bytes must hold at least two files of record.file_bytes")
    try:
        parse_url(config.mavlink.url)
    except ValueError as err:
        problems.append(f"mavlink.url {err}")
    if config.mavlink.signing_key_file:
        problem = key_file_problem(Path(config.mavlink.signing_key_file))
        if problem is not None:
            problems.append(problem)
        problem = _state_file_problem(config.mavlink.signing_state_file)
        if problem is not None:
            problems.append(problem)
    return problems


def _state_file_problem(value: str) -> str | None:
    """Why an explicit ``signing_state_file`` cannot be kept where it says, or None."""
    if value in ("", AUTO):
        return None
    path = Path(value)
    if path.is_dir():
        return f"mavlink.signing_state_file {path}: is a directory; name a file in it"
    if not path.parent.is_dir():
        return f"mavlink.signing_state_file {path}: the directory {path.parent} does not exist"
    return None
