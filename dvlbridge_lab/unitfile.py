"""The systemd unit as data: its ``[Service]`` settings, read from ``systemd/dvlbridge.service``.

The sandbox command and the benchmark take the service's restrictions and
scheduling from here, so a change to the unit is what they exercise.
"""

from __future__ import annotations

import os
import shlex
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

#: The unit in the repository (a wheel does not carry it: pass the installed one).
UNIT_PATH = Path(__file__).resolve().parent.parent / "systemd" / "dvlbridge.service"

Sections = dict[str, dict[str, list[str]]]


class UnitError(ValueError):
    """The unit file cannot be read as systemd would."""


def parse_unit(text: str) -> Sections:
    """Sections -> key -> every value assigned (systemd keys may repeat)."""
    sections: Sections = {}
    current: dict[str, list[str]] | None = None
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], {})
            continue
        key, sep, value = line.partition("=")
        if current is None or not sep:
            raise UnitError(f"not an assignment inside a section: {line!r}")
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


def _bool(value: str) -> bool:
    return value.lower() in ("1", "yes", "true", "on")


@dataclass(frozen=True)
class Scheduling:
    """``Nice=``, ``CPUSchedulingPolicy=``/``Priority=``, ``IOSchedulingClass=``/``Priority=``."""

    nice: int | None = None
    cpu_policy: str | None = None  # "other", "batch", "idle", "fifo", "rr"
    cpu_priority: int = 0
    io_class: str | None = None  # "realtime", "best-effort", "idle"
    io_priority: int = 4
    reset_on_fork: bool = False

    def apply(self, pid: int = 0) -> None:
        """Set these on process ``pid`` (0: this one) before it starts its threads.

        Linux keeps priorities per thread and a new thread inherits its
        creator's, so applied before ``exec`` (as systemd does) they hold for
        every thread of the daemon.
        """
        if self.nice is not None:
            os.setpriority(os.PRIO_PROCESS, pid, self.nice)
        if self.cpu_policy is not None:
            policy = getattr(os, f"SCHED_{self.cpu_policy.upper()}")
            if self.reset_on_fork:
                policy |= os.SCHED_RESET_ON_FORK
            os.sched_setscheduler(pid, policy, os.sched_param(self.cpu_priority))
        if self.io_class is not None:
            _ioprio_set(pid, self.io_class, self.io_priority)


#: ioprio_set(2): classes and the syscall (x86-64 and arm64 numbers).
_IOPRIO_CLASSES = {"realtime": 1, "best-effort": 2, "idle": 3}
_IOPRIO_WHO_PROCESS = 1
_IOPRIO_CLASS_SHIFT = 13
_NR_IOPRIO_SET = {"x86_64": 251, "aarch64": 30}


def _ioprio_set(pid: int, io_class: str, level: int) -> None:
    import ctypes  # noqa: PLC0415
    import platform  # noqa: PLC0415

    libc = ctypes.CDLL(None, use_errno=True)
    value = (_IOPRIO_CLASSES[io_class] << _IOPRIO_CLASS_SHIFT) | level
    number = _NR_IOPRIO_SET[platform.machine()]
    if libc.syscall(number, _IOPRIO_WHO_PROCESS, pid, value) != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"ioprio_set: {os.strerror(err)}")


@dataclass(frozen=True)
class ServiceUnit:
    """The ``[Service]`` settings the sandbox and the benchmark apply."""

    exec_start: tuple[str, ...]
    environment: dict[str, str]
    user: str
    group: str
    supplementary_groups: tuple[str, ...]
    umask: int
    no_new_privileges: bool
    memory_deny_write_execute: bool
    capability_bounding_set: tuple[str, ...] | None  # None: not set
    protect_system: str
    protect_home: str
    private_tmp: bool
    read_write_paths: tuple[str, ...]
    state_directories: tuple[str, ...]
    configuration_directories: tuple[str, ...]
    address_families: tuple[str, ...]
    syscall_filter: tuple[str, ...]  # every SystemCallFilter= line, in order
    syscall_error: str | None
    scheduling: Scheduling

    @classmethod
    def read(cls, path: Path = UNIT_PATH) -> ServiceUnit:
        return cls.parse(path.read_text(encoding="utf-8"))

    @classmethod
    def parse(cls, text: str) -> ServiceUnit:
        service = parse_unit(text).get("Service")
        if service is None:
            raise UnitError("no [Service] section")

        def last(key: str, default: str = "") -> str:
            return service.get(key, [default])[-1]

        def words(key: str) -> tuple[str, ...]:
            return tuple(w for value in service.get(key, []) for w in shlex.split(value))

        environment = dict(w.split("=", 1) for w in words("Environment"))
        user = last("User", "root")
        return cls(
            exec_start=tuple(shlex.split(last("ExecStart"))),
            environment=environment,
            user=user,
            group=last("Group", user),
            supplementary_groups=words("SupplementaryGroups"),
            umask=int(last("UMask", "0022"), 8),
            no_new_privileges=_bool(last("NoNewPrivileges", "no")),
            memory_deny_write_execute=_bool(last("MemoryDenyWriteExecute", "no")),
            capability_bounding_set=(
                words("CapabilityBoundingSet") if "CapabilityBoundingSet" in service else None
            ),
            protect_system=last("ProtectSystem", "no"),
            protect_home=last("ProtectHome", "no"),
            private_tmp=_bool(last("PrivateTmp", "no")),
            read_write_paths=words("ReadWritePaths"),
            state_directories=words("StateDirectory"),
            configuration_directories=words("ConfigurationDirectory"),
            address_families=words("RestrictAddressFamilies"),
            syscall_filter=tuple(service.get("SystemCallFilter", [])),
            syscall_error=service.get("SystemCallErrorNumber", [None])[-1],
            scheduling=_scheduling(last),
        )


def _scheduling(last: Callable[[str, str], str]) -> Scheduling:
    nice, policy, io_class = (
        last("Nice", ""),
        last("CPUSchedulingPolicy", ""),
        last("IOSchedulingClass", ""),
    )
    return Scheduling(
        nice=int(nice) if nice else None,
        cpu_policy=policy or None,
        cpu_priority=int(last("CPUSchedulingPriority", "0")),
        io_class=io_class or None,
        io_priority=int(last("IOSchedulingPriority", "4")),
        reset_on_fork=_bool(last("CPUSchedulingResetOnFork", "no")),
    )
