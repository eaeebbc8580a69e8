"""The systemd unit's sandbox, exercised without systemd (``dvlbridge sandbox-run``).

Everything the sandbox applies is read from ``systemd/dvlbridge.service``.
The probe shows what a process inside may and may not do; the
hardware-in-the-loop run puts the real daemon inside, on a pty that is
accessible as a serial port is (root:dialout 0660), and checks that it
repairs two-beam dropouts with its network, records the raw stream ([record]
dir) under its state directory and reports to systemd.

These need root (as CI has) and a kernel with seccomp and mount namespaces;
they skip, saying why, where the machine lacks one.
"""

from __future__ import annotations

import grp
import json
import os
import shutil
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from dvlbridge.repair.registry import network_names
from dvlbridge.resources import models_dir
from dvlbridge_lab import sandbox
from dvlbridge_lab.harness import EXPECTED_WARNINGS, BridgeProcess, MavlinkListener, SimProcess
from dvlbridge_lab.unitfile import ServiceUnit

UNIT = ServiceUnit.read()
HAVE_MODELS = (models_dir() / "missbeamnet.onnx").exists()

needs_analyze = pytest.mark.skipif(
    shutil.which("systemd-analyze") is None,
    reason="systemd-analyze (Debian package systemd) expands SystemCallFilter=",
)
needs_root = pytest.mark.skipif(
    os.geteuid() != 0, reason="the sandbox is set up as root, as systemd does"
)


def test_the_unit_is_read_as_systemd_reads_it() -> None:
    assert UNIT.user == "dvlbridge" and UNIT.supplementary_groups == ("dialout",)
    assert UNIT.capability_bounding_set == ()
    assert UNIT.exec_start[1:] == ("--config", "/etc/dvlbridge/dvlbridge.toml")
    assert UNIT.umask == 0o077
    later = ServiceUnit.parse("[Service]\nNice=3\nNice=-5\nCPUSchedulingPolicy=rr\n")
    assert later.scheduling.nice == -5 and later.scheduling.cpu_policy == "rr"
    assert later.capability_bounding_set is None


@needs_analyze
def test_the_allow_list_expands_groups_and_takes_out_the_denied_ones() -> None:
    allowed = sandbox.allowed_syscalls(UNIT.syscall_filter)
    assert {"read", "write", "ioctl", "epoll_wait", "sendto", "execve", "futex"} <= allowed
    assert not {"mount", "reboot", "setpriority", "sched_setscheduler"} & allowed
    assert not any(name.startswith("@") for name in allowed)
    added = sandbox.allowed_syscalls([*UNIT.syscall_filter, "setpriority"])
    assert added - allowed == {"setpriority"}


def _sandbox_run(args: list[str], **kwargs: Any) -> subprocess.CompletedProcess[str]:
    command = [sys.executable, "-m", "dvlbridge.cli", "sandbox-run", *args]
    return subprocess.run(
        command, capture_output=True, text=True, timeout=120, check=False, **kwargs
    )


def _entered(stderr: str) -> dict[str, Any]:
    """The sandbox.entered record; skip when the machine lacks a kernel feature."""
    for line in stderr.splitlines():
        if "sandbox.entered" in line:
            record: dict[str, Any] = json.loads(line)
            if record["mdwe"] != "on":
                pytest.skip(f"MemoryDenyWriteExecute: {record['mdwe']}")
            return record
    if "no private mount namespace" in stderr:  # a kernel feature; a missing module is a failure
        pytest.skip(stderr.strip().splitlines()[-1])
    raise AssertionError(f"the sandbox was not entered: {stderr}")


@dataclass
class Dirs:
    config: Path  # shown inside as /etc/dvlbridge
    state: Path  # shown inside as /var/lib/dvlbridge

    def args(self) -> list[str]:
        return ["--config-dir", str(self.config), "--state-dir", str(self.state)]


@pytest.fixture
def dirs(tmp_path: Path) -> Dirs:
    """A configuration as the README installs it (root:dvlbridge 0640) and a state directory."""
    config = tmp_path / "etc"
    config.mkdir()
    config.chmod(0o755)
    out = Dirs(config, tmp_path / "state")
    (config / "dvlbridge.toml").write_text(
        f"[repair]\nmodels_dir = {json.dumps(str(models_dir()))}\n", encoding="utf-8"
    )
    return out


def _own_config(dirs: Dirs, repair: str) -> None:
    """The configuration, ``repair`` added to its ``[repair]`` table (its last), owned as the
    README installs it."""
    group = grp.getgrnam(UNIT.group).gr_gid
    path = dirs.config / "dvlbridge.toml"
    path.write_text(path.read_text(encoding="utf-8") + repair, encoding="utf-8")
    os.chown(path, 0, group)
    path.chmod(0o640)


@needs_root
@needs_analyze
def test_probe_sees_the_units_restrictions(dirs: Dirs) -> None:
    state = f"/var/lib/{UNIT.state_directories[0]}"
    readonly = ["/etc", "/usr", "/var", str(Path(sys.prefix)), str(Path(__file__).parent)]
    proc = _sandbox_run([*dirs.args(), "--probe", "--", state, "/tmp", "/var/tmp", *readonly])
    entered = _entered(proc.stderr)
    assert proc.returncode == 0, proc.stderr
    probe = json.loads(proc.stdout)
    # identity: the unit's user, with dialout, and no capability left
    ids = sandbox.Identity.of(UNIT)
    assert (probe["uid"], probe["gid"]) == (ids.uid, ids.gid) and ids.uid != 0
    assert probe["groups"] == [grp.getgrnam("dialout").gr_gid]
    assert probe["status"]["CapEff"] == probe["status"]["CapBnd"] == "0000000000000000"
    assert probe["umask"] == oct(UNIT.umask)
    # NoNewPrivileges, MemoryDenyWriteExecute, two seccomp filters
    assert probe["no_new_privs"] == 1 and probe["status"]["NoNewPrivs"] == "1"
    assert probe["mdwe"] == sandbox.PR_MDWE_REFUSE_EXEC_GAIN
    assert probe["write_execute_mapping"] == "EACCES"
    assert probe["status"]["Seccomp"] == "2" and probe["status"]["Seccomp_filters"] == "2"
    assert entered["syscalls"]["allowed"] > 200
    assert probe["setpriority"] == UNIT.syscall_error  # @resources is taken out of the list
    # RestrictAddressFamilies=
    allowed = set(UNIT.address_families)
    for family, outcome in probe["socket"].items():
        assert outcome == ("ok" if family in allowed else "EAFNOSUPPORT"), family
    # the file-system view: only the state directory and the private /tmp are writable
    assert probe["write"] == {state: "ok", "/tmp": "ok", "/var/tmp": "ok"} | dict.fromkeys(
        readonly, "EROFS"
    )
    assert dirs.state.stat().st_uid == ids.uid
    assert probe["environment"]["STATE_DIRECTORY"] == state  # where the signing state goes
    # the unit's scheduling, set before the privileges were dropped, as systemd does
    sched = UNIT.scheduling
    policy = getattr(os, f"SCHED_{(sched.cpu_policy or 'other').upper()}")
    assert probe["scheduler"]["policy"] == policy
    assert probe["scheduler"]["priority"] == sched.cpu_priority
    assert probe["scheduler"]["reset_on_fork"] == sched.reset_on_fork
    assert (
        probe["environment"]["PYTHONDONTWRITEBYTECODE"]
        == UNIT.environment["PYTHONDONTWRITEBYTECODE"]
    )


@pytest.fixture
def notify_socket() -> Iterator[tuple[socket.socket, str]]:
    """An abstract AF_UNIX datagram socket standing in for systemd's notify socket."""
    name = f"dvlbridge-sandbox-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(60.0)
    yield sock, "@" + name
    sock.close()


def _ready(sock: socket.socket, bridge: BridgeProcess) -> str:
    """The first notification of the sandboxed daemon; its log if it exits before one."""
    sock.settimeout(0.5)
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        try:
            return sock.recv(4096).decode()
        except TimeoutError:
            assert bridge.running(), bridge.log_path.read_text(errors="replace")
    raise AssertionError(f"no READY=1 in 60 s: {bridge.log_path.read_text(errors='replace')}")


def _pty_as_serial_port(link: Path) -> str:
    """The simulator's pty, owned and moded as udev leaves a USB serial adapter."""
    path = os.path.realpath(link)
    os.chown(path, 0, grp.getgrnam("dialout").gr_gid)
    os.chmod(path, 0o660)
    return path


#: The simulator drops beams 1 and 2 from this stream time (s) for DROP_S seconds.
DROP_AT_S, DROP_S = 200, 30
#: The recording directory the daemon is given: inside the unit's StateDirectory=.
RECORD_DIR = f"/var/lib/{UNIT.state_directories[0]}/recordings"
#: Velocities repaired by the network to wait for.
REPAIRS = 20
#: Shadow scoring off and a network first: which stage answers is then the chain's order, not
#: the trust rule's evidence, which depends on how many shadow rounds the machine's load lets
#: finish (under load it handed all but 13 of 360 repairs of this stream to `constrained`), and
#: the repairs go through onnxruntime, which the sandbox must allow (the default order begins
#: with two model-based stages).
FIXED_ORDER = 'shadow = false\norder = ["missbeamnet", "constrained", "average"]\n'


def _network_repairs(log: Path) -> int:
    """Velocities repaired by a network stage (whichever shadow scoring trusted)."""
    lines = log.read_text(errors="replace").splitlines()
    stages = [f'"stage": "{name}"' for name in network_names()]
    return sum('"velocity.sent"' in line and any(s in line for s in stages) for line in lines)


@needs_root
@needs_analyze
@pytest.mark.hil
@pytest.mark.skipif(not HAVE_MODELS, reason="no trained models in models/")
def test_the_daemon_repairs_through_its_network_inside_the_sandbox(
    tmp_path: Path, dirs: Dirs, notify_socket: tuple[socket.socket, str]
) -> None:
    _own_config(dirs, FIXED_ORDER)
    sock, address = notify_socket
    listener = MavlinkListener()
    link = tmp_path / "dvl"
    # 200 s of complete ensembles (5 s at 40x: the daemon is up well before), then two beams out
    sim_args = ["--loop", "--speed", "40", "--drop", f"1,2@{DROP_AT_S}:{DROP_S}"]
    sim = SimProcess(link, sim_args, tmp_path / "sim.log")
    bridge: BridgeProcess | None = None
    try:
        sim.wait_for_link()
        port = _pty_as_serial_port(link)
        bridge = BridgeProcess(
            port,
            listener.url,
            tmp_path / "bridge.log",
            ["--attitude", "dvl", "--log-level", "debug", "--record", RECORD_DIR],
            env={"NOTIFY_SOCKET": address},
            wrapper=["sandbox-run", *dirs.args(), "--"],
        )
        ready = _ready(sock, bridge)
        log = bridge.log_path
        got = listener.wait(lambda: _network_repairs(log) >= REPAIRS, timeout=120.0)
        code, _ = bridge.terminate()
    finally:
        sim.stop()
        if bridge is not None and bridge.running():
            bridge.terminate()
        listener.close()
    digest = bridge.digest()
    _entered("\n".join(json.dumps(line) for line in bridge.log_lines() if isinstance(line, dict)))
    assert "READY=1" in ready
    assert got, f"messages {listener.speeds}; see {bridge.log_path}"
    assert code == 0
    assert min(digest.sent) < DROP_AT_S  # it had the history before the dropout began
    # [record] dir under the state directory: the raw stream, written by the service user
    recordings = list((dirs.state / Path(RECORD_DIR).name).glob("*.pd0"))
    assert recordings and sum(f.stat().st_size for f in recordings) > 0
    assert {f.stat().st_uid for f in recordings} == {sandbox.Identity.of(UNIT).uid}
    assert sum(digest.final["stages"].get(n, 0) for n in network_names()) >= REPAIRS
    assert digest.errors == 0, digest.unparsed[:5]
    # a stage, or its prepare of the next repair, over its budget on a busy machine is a
    # counted outcome, not a sandbox refusal (which would be an error, not a deadline)
    allowed = EXPECTED_WARNINGS | {"repair.stage_failed", "repair.prepare_failed"}
    assert not digest.unexpected(allowed), digest.unexpected(allowed)
    if (prepare := digest.first_lines.get("repair.prepare_failed")) is not None:
        assert prepare["error"].startswith(("StageTimeoutError", "StageBusyError")), prepare
