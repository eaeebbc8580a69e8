"""The service's sandbox without systemd: the unit's restrictions applied to one process.

:func:`enter` turns the calling process (started as root) into what systemd
would start from ``systemd/dvlbridge.service``, and the caller then execs the
daemon. Everything is taken from the unit file (:class:`ServiceUnit`):

* the file-system view, in a private mount namespace: ``ProtectSystem=strict``
  (every mount read-only but ``/dev``, ``/proc`` and ``/sys``), writable
  ``ReadWritePaths=`` and ``StateDirectory=``, a fresh ``/tmp`` and
  ``/var/tmp`` (``PrivateTmp=``), an empty ``/home``, ``/root`` and
  ``/run/user`` (``ProtectHome=``) and ``ConfigurationDirectory=``;
* ``User=``, ``Group=``, ``SupplementaryGroups=`` and ``UMask=``; the
  capability bounding set emptied (``CapabilityBoundingSet=``);
* ``NoNewPrivileges=`` (``PR_SET_NO_NEW_PRIVS``) and
  ``MemoryDenyWriteExecute=`` (``PR_SET_MDWE``);
* ``SystemCallFilter=`` expanded by ``systemd-analyze syscall-filter`` and
  ``RestrictAddressFamilies=``, as seccomp filters built with libseccomp
  (:mod:`pyseccomp`), failing calls with ``SystemCallErrorNumber=``;
* the unit's ``Environment=`` and scheduling settings.

What cannot be had without systemd as PID 1 (the device cgroup of
``DevicePolicy=``, ``ProtectKernel*=``, ``ProtectProc=``, ``RestrictNamespaces=``
and the other seccomp-based settings not listed) is listed in docs/sandbox.md.
"""

from __future__ import annotations

import ctypes
import errno
import grp
import os
import pwd
import shutil
import socket
import subprocess
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

from dvlbridge_lab.unitfile import ServiceUnit

# -- system calls ------------------------------------------------------------------------------

#: prctl(2) options (linux/prctl.h).
PR_CAPBSET_DROP = 24
PR_SET_NO_NEW_PRIVS = 38
PR_GET_NO_NEW_PRIVS = 39
PR_SET_MDWE = 65
PR_GET_MDWE = 66
PR_MDWE_REFUSE_EXEC_GAIN = 1

#: mount(2) flags (linux/mount.h).
MS_RDONLY = 1
MS_NOSUID = 2
MS_NODEV = 4
MS_NOEXEC = 8
MS_REMOUNT = 32
MS_NOATIME = 1024
MS_NODIRATIME = 2048
MS_BIND = 4096
MS_REC = 16384
MS_PRIVATE = 1 << 18
MS_RELATIME = 1 << 21
CLONE_NEWNS = 0x00020000
#: statvfs flags kept when a mount is made read-only (os.ST_* -> MS_*).
_KEPT_FLAGS = {
    os.ST_NOSUID: MS_NOSUID,
    os.ST_NODEV: MS_NODEV,
    os.ST_NOEXEC: MS_NOEXEC,
    os.ST_NOATIME: MS_NOATIME,
    os.ST_NODIRATIME: MS_NODIRATIME,
    os.ST_RELATIME: MS_RELATIME,
}
#: ProtectSystem=strict leaves these API file systems as they are.
API_FILE_SYSTEMS = ("/dev", "/proc", "/sys")
HOME_PATHS = ("/home", "/root", "/run/user")
PRIVATE_TMP_PATHS = ("/tmp", "/var/tmp")


class SandboxError(RuntimeError):
    """The sandbox cannot be set up on this machine (the message says which part)."""


@cache
def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(None, use_errno=True)


def _check(result: int, what: str) -> int:
    if result < 0:
        err = ctypes.get_errno()
        raise OSError(err, f"{what}: {os.strerror(err)}")
    return result


def prctl(option: int, arg: int = 0) -> int:
    return _check(_libc().prctl(option, arg, 0, 0, 0), f"prctl({option})")


def mount(source: str | None, target: str, fstype: str | None, flags: int, data: str = "") -> None:
    enc = [None if s is None else s.encode() for s in (source, target, fstype)]
    what = f"mount {source} on {target}"
    _check(_libc().mount(enc[0], enc[1], enc[2], flags, data.encode() or None), what)


# -- SystemCallFilter= and RestrictAddressFamilies= --------------------------------------------


def syscall_group(name: str) -> list[str]:
    """The members of ``@name`` as ``systemd-analyze syscall-filter`` prints them (not expanded)."""
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        raise SandboxError("systemd-analyze is not installed (Debian package systemd)")
    out = subprocess.run(
        [analyze, "syscall-filter", "--no-pager", name],
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    ).stdout
    members = [line.strip() for line in out.splitlines()[1:]]
    return [m for m in members if m and not m.startswith("#")]


def expand(names: Iterable[str], seen: frozenset[str] = frozenset()) -> set[str]:
    """System call names, with every ``@group`` replaced by its members (recursively)."""
    out: set[str] = set()
    for name in names:
        if not name.startswith("@"):
            out.add(name)
        elif name not in seen:
            out |= expand(syscall_group(name), seen | {name})
    return out


def allowed_syscalls(lines: Iterable[str]) -> set[str]:
    """The allow-list systemd builds from the unit's ``SystemCallFilter=`` lines.

    The first line sets the mode: an allow-list, as the unit's is (systemd
    then adds ``@default``); a ``~`` line removes its calls from the list, a
    plain one adds them.
    """
    allowed: set[str] | None = None
    for line in lines:
        deny = line.startswith("~")
        names = expand(line.lstrip("~").split())
        if allowed is None:
            if deny:
                raise SandboxError("a deny-list SystemCallFilter= is not an allow-list")
            allowed = names | expand(["@default"])
        elif deny:
            allowed -= names
        else:
            allowed |= names
    if allowed is None:
        raise SandboxError("the unit has no SystemCallFilter=")
    return allowed


@dataclass
class FilterReport:
    allowed: int = 0  # rules added
    unknown: list[str] = field(default_factory=list)  # names libseccomp does not know here


def syscall_filter(allowed: Iterable[str], error: int) -> tuple[object, FilterReport]:
    """A seccomp filter failing every call but ``allowed`` with ``error``; native ABI only."""
    import pyseccomp  # noqa: PLC0415  (the test extra)

    flt = pyseccomp.SyscallFilter(defaction=pyseccomp.ERRNO(error))
    flt.set_attr(pyseccomp.Attr.CTL_NNP, 0)  # NoNewPrivileges= is applied on its own
    flt.set_attr(pyseccomp.Attr.API_SYSRAWRC, 1)  # the kernel's error, not ECANCELED
    report = FilterReport()
    for name in sorted(allowed):
        if pyseccomp.resolve_syscall(pyseccomp.Arch.NATIVE, name) == -1:
            report.unknown.append(name)
            continue
        flt.add_rule(pyseccomp.ALLOW, name)
        report.allowed += 1
    return flt, report


def family_filter(families: Iterable[str]) -> object:
    """``socket()`` fails with EAFNOSUPPORT for every address family not listed.

    As systemd builds it: below the lowest and above the highest allowed
    family, and every family in between that is not allowed.
    """
    import pyseccomp  # noqa: PLC0415

    numbers = sorted(int(getattr(socket, name)) for name in families)
    flt = pyseccomp.SyscallFilter(defaction=pyseccomp.ALLOW)
    flt.set_attr(pyseccomp.Attr.CTL_NNP, 0)
    refuse = pyseccomp.ERRNO(errno.EAFNOSUPPORT)
    flt.add_rule(refuse, "socket", pyseccomp.Arg(0, pyseccomp.LT, numbers[0]))
    flt.add_rule(refuse, "socket", pyseccomp.Arg(0, pyseccomp.GT, numbers[-1]))
    for family in range(numbers[0] + 1, numbers[-1]):
        if family not in numbers:
            flt.add_rule(refuse, "socket", pyseccomp.Arg(0, pyseccomp.EQ, family))
    return flt


# -- the file-system view ----------------------------------------------------------------------


def _unescape(field_text: str) -> str:
    """A mountinfo path field (spaces and the like are octal escapes)."""
    return field_text.encode().decode("unicode_escape")


def mount_points() -> list[str]:
    lines = Path("/proc/self/mountinfo").read_text().splitlines()
    return [_unescape(line.split()[4]) for line in lines]


def _under(path: str, roots: Iterable[str]) -> bool:
    return any(path == r or path.startswith(r.rstrip("/") + "/") for r in roots)


def _remount_read_only(path: str) -> None:
    flags = os.statvfs(path).f_flag
    kept = sum(ms for st, ms in _KEPT_FLAGS.items() if flags & st)
    mount(None, path, None, MS_REMOUNT | MS_BIND | MS_RDONLY | kept)


def _bind(source: str | int, target: str, read_only: bool) -> None:
    """Bind ``source`` (a path, or an open directory descriptor) on ``target``."""
    path = f"/proc/self/fd/{source}" if isinstance(source, int) else source
    mount(path, target, None, MS_BIND | MS_REC)
    if read_only:
        _remount_read_only(target)


@dataclass(frozen=True)
class Paths:
    """Where the unit's directories come from (host paths bound over the unit's names)."""

    configuration: dict[str, Path] = field(default_factory=dict)  # /etc/NAME <- dir
    state: dict[str, Path] = field(default_factory=dict)  # /var/lib/NAME <- dir
    #: Read-only inside ProtectHome= and PrivateTmp= (the interpreter, its venv, the code).
    keep_visible: tuple[str, ...] = ()


def _cover(path: str, keep: Iterable[str], options: str) -> list[str]:
    """A fresh tmpfs over ``path``, with the ``keep`` directories under it bound back read-only."""
    inside = [k for k in keep if _under(k, [path])]
    fds = [os.open(k, os.O_PATH | os.O_DIRECTORY) for k in inside]
    mount("tmpfs", path, "tmpfs", MS_NOSUID | MS_NODEV, options)
    notes = []
    for kept, fd in zip(inside, fds, strict=True):
        os.makedirs(kept, exist_ok=True)
        _bind(fd, kept, read_only=True)
        os.close(fd)
        notes.append(f"{kept} bound back read-only inside {path}")
    return notes


def _mount_home(unit: ServiceUnit, keep: Iterable[str]) -> list[str]:
    """ProtectHome=yes: an empty, read-only directory over each home; ``keep`` bound back in."""
    if unit.protect_home in ("no", ""):
        return []
    notes = []
    for home in HOME_PATHS:
        if not os.path.isdir(home):
            continue
        visible = any(_under(k, [home]) for k in keep)
        notes += _cover(home, keep, "mode=0755" if visible else "mode=0")
        _remount_read_only(home)
    return notes


def _prepare_directory(path: Path, uid: int, gid: int, mode: int) -> None:
    path.mkdir(parents=True, exist_ok=True)
    os.chown(path, uid, gid)
    path.chmod(mode)


def file_system_view(unit: ServiceUnit, paths: Paths, ids: Identity) -> list[str]:
    """Enter a private mount namespace laid out as the unit's; notes on what was adapted."""
    if _libc().unshare(CLONE_NEWNS) != 0:
        err = ctypes.get_errno()
        raise SandboxError(f"no private mount namespace here: unshare: {os.strerror(err)}")
    mount(None, "/", None, MS_REC | MS_PRIVATE)
    writable = [*unit.read_write_paths]
    for name in unit.configuration_directories:
        target = f"/etc/{name}"
        os.makedirs(target, exist_ok=True)  # systemd creates it too (root, 0755)
        if name in paths.configuration:
            _bind(str(paths.configuration[name]), target, read_only=False)
    for name in unit.state_directories:
        target = f"/var/lib/{name}"
        source = paths.state.get(name, Path(target))
        _prepare_directory(source, ids.uid, ids.gid, 0o755)
        os.makedirs(target, exist_ok=True)
        _bind(str(source), target, read_only=False)
        writable.append(target)
    if unit.protect_system == "strict":
        for point in mount_points():
            if not _under(point, API_FILE_SYSTEMS) and not _under(point, writable):
                _remount_read_only(point)
    notes = _mount_home(unit, paths.keep_visible)
    if unit.private_tmp:  # a venv or checkout under /tmp stays readable, as under a home
        for tmp in PRIVATE_TMP_PATHS:
            notes += _cover(tmp, paths.keep_visible, "mode=1777")
    return notes


# -- identity and the rest ---------------------------------------------------------------------


@dataclass(frozen=True)
class Identity:
    user: str
    uid: int
    gid: int
    groups: tuple[int, ...]
    home: str
    shell: str

    @classmethod
    def of(cls, unit: ServiceUnit) -> Identity:
        try:
            entry = pwd.getpwnam(unit.user)
            groups = tuple(grp.getgrnam(g).gr_gid for g in unit.supplementary_groups)
            gid = grp.getgrnam(unit.group).gr_gid
        except KeyError as err:
            raise SandboxError(f"no such user or group: {err} (see ensure_user)") from err
        return cls(unit.user, entry.pw_uid, gid, groups, entry.pw_dir, entry.pw_shell)


def ensure_user(unit: ServiceUnit, sysusers: Path) -> None:
    """Create the unit's user with systemd-sysusers and its file, as installing does."""
    try:
        pwd.getpwnam(unit.user)
        return
    except KeyError:
        pass
    tool = shutil.which("systemd-sysusers")
    if tool is None:
        raise SandboxError(f"no user {unit.user} and no systemd-sysusers to create it")
    subprocess.run([tool, str(sysusers)], check=True, capture_output=True, timeout=60)


def drop_capabilities() -> None:
    """CapabilityBoundingSet= (empty): drop every capability from the bounding set."""
    last = int(Path("/proc/sys/kernel/cap_last_cap").read_text())
    for cap in range(last + 1):
        prctl(PR_CAPBSET_DROP, cap)


def environment(unit: ServiceUnit, ids: Identity, passed: dict[str, str]) -> dict[str, str]:
    """What systemd gives a service: a clean environment (with ``STATE_DIRECTORY`` for a
    ``StateDirectory=``), the unit's Environment=, ``passed``."""
    env = {
        "PATH": "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin",
        "HOME": ids.home,
        "USER": ids.user,
        "LOGNAME": ids.user,
        "SHELL": ids.shell,
        "LANG": os.environ.get("LANG", "C.UTF-8"),
    }
    if unit.state_directories:
        env["STATE_DIRECTORY"] = ":".join(f"/var/lib/{n}" for n in unit.state_directories)
    return env | unit.environment | passed


@dataclass
class Entered:
    """What :func:`enter` did, for the record."""

    syscalls: FilterReport
    mdwe: str  # "on" or why not
    notes: list[str]


def mdwe() -> str:
    """MemoryDenyWriteExecute=: refuse any mapping that is or becomes writable and executable."""
    try:
        prctl(PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN)
    except OSError as err:
        if err.errno == errno.EINVAL:
            return "kernel without PR_SET_MDWE (Linux >= 6.3)"
        raise
    return "on"


def enter(unit: ServiceUnit, paths: Paths) -> Entered:
    """Become the unit's service process (as root, before exec); irreversible."""
    if os.geteuid() != 0:
        raise SandboxError("the sandbox is set up as root, as systemd does")
    ids = Identity.of(unit)
    notes = file_system_view(unit, paths, ids)
    unit.scheduling.apply()
    if unit.capability_bounding_set is not None:
        if unit.capability_bounding_set:
            raise SandboxError("only an empty CapabilityBoundingSet= is emulated")
        drop_capabilities()
    os.setgroups(list(ids.groups))
    os.setgid(ids.gid)
    os.setuid(ids.uid)
    os.umask(unit.umask)
    if unit.no_new_privileges:
        prctl(PR_SET_NO_NEW_PRIVS, 1)
    state = mdwe() if unit.memory_deny_write_execute else "off (not in the unit)"
    error = getattr(errno, unit.syscall_error or "EPERM")
    flt, report = syscall_filter(allowed_syscalls(unit.syscall_filter), error)
    filters = [flt]
    if unit.address_families:  # first: the allow-list refuses seccomp(2) itself
        filters.insert(0, family_filter(unit.address_families))
    for f in filters:
        f.load()  # type: ignore[attr-defined]
    return Entered(report, state, notes)


def iter_status(keys: Iterable[str]) -> Iterator[tuple[str, str]]:
    """Lines of /proc/self/status for ``keys``."""
    wanted = set(keys)
    for line in Path("/proc/self/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in wanted:
            yield key, value.strip()
