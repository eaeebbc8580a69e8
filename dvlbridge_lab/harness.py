"""The process harness: firmware-sim, the bridge and a MAVLink peer as real processes and sockets.

:class:`SimProcess` runs ``firmware-sim`` on a pseudo-terminal and reads its
report; :class:`BridgeProcess` runs ``dvlbridge`` on that port with a JSON log
it parses (:class:`BridgeLog`); :class:`MavlinkListener` is the autopilot's
side of the MAVLink link. The demo, the soak, the benchmark and the
hardware-in-the-loop tests all drive the bridge through these.
"""

from __future__ import annotations

import json
import os
import re
import select
import signal
import socket
import struct
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from dvlbridge.repair.base import HISTORY

#: Recorded time per ensemble (the Navigator pings at 1 Hz).

#: SIGTERM must end the bridge within this (the service asks for 1 s; the margin is for load).
STOP_TIMEOUT_S = 5.0
#: Warnings the harness itself causes: the bridge starts before the simulator's
#: pty exists, and the simulator hangs up at the end.
EXPECTED_WARNINGS = frozenset({"serial.open_failed", "serial.lost"})

_KV = re.compile(r"(\w+)=('(?:[^'\\]|\\.)*'|\S+)")


def _kv_line(line: str) -> dict[str, str]:
    """One simulator log line (structlog key=value) as a dict of strings."""
    return {k: v.strip("'") for k, v in _KV.findall(line)}


def _parse_time(text: str) -> float:
    """An ISO timestamp (``...Z``) as a Unix time."""
    return datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()


# -- the simulator -----------------------------------------------------------


@dataclass
class SimReport:
    """What the simulator says it did (from its log)."""

    sent: int = 0
    faults: int = 0
    lost: set[int] = field(default_factory=set)  # ensemble numbers destroyed by a fault
    writes_unplugged: int = 0
    writes_short: int = 0
    bytes_dropped: int = 0
    random_dropouts: int = 0
    pty_opened: list[float] = field(default_factory=list)  # Unix times
    pty_closed: list[float] = field(default_factory=list)
    stopped: bool = False
    #: with ``--log-writes``: ensemble number -> CLOCK_MONOTONIC ns before and after its write
    write_ns: dict[int, tuple[int, int]] = field(default_factory=dict)
    written_bytes: list[int] = field(default_factory=list)


def proc_status_kb(pid: int, key: str) -> int | None:
    """A ``kB`` field of ``/proc/PID/status`` (``VmRSS``, ``VmHWM``); None once it is gone."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    match = re.search(rf"^{key}:\s+(\d+) kB", status, re.MULTILINE)
    return int(match.group(1)) if match else None


class SimProcess:
    """``firmware-sim`` as a subprocess, logging to a file.

    With ``link``, it serves a pty behind that path (``--pty --link LINK``);
    without, ``args`` name the output (``--tcp HOST:PORT``, ``--output FILE``).
    """

    def __init__(
        self,
        link: Path | None,
        args: Sequence[str],
        log_path: Path,
        env: dict[str, str] | None = None,
    ) -> None:
        self.link = link
        self.log_path = log_path
        self._log = log_path.open("wb")
        output = [] if link is None else ["--pty", "--link", str(link)]
        self.command = [sys.executable, "-m", "firmware_sim", *output, *args]
        self.proc = subprocess.Popen(
            self.command,
            stdout=subprocess.DEVNULL,
            stderr=self._log,
            env=env,
            start_new_session=True,
        )

    def wait_for_link(self, timeout: float = 20.0) -> None:
        if self.link is None:
            raise ValueError("the simulator was started without --link")
        deadline = time.monotonic() + timeout
        while not self.link.exists():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"firmware-sim did not open its pty: see {self.log_path}")
            time.sleep(0.01)

    def running(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            code = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            code = self.proc.wait()
        self._log.close()
        return code

    def report(self) -> SimReport:
        out = SimReport()
        for line in self.log_path.read_text(errors="replace").splitlines():
            kv = _kv_line(line)
            event = kv.get("event")
            if event == "fault.injected" and kv.get("lost") == "True":
                out.lost.add(int(kv["ensemble"]))
            elif event == "ensemble.written":
                out.write_ns[int(kv["ensemble"])] = (int(kv["began_ns"]), int(kv["written_ns"]))
                out.written_bytes.append(int(kv["bytes"]))
            elif event == "pty.opened":
                out.pty_opened.append(_parse_time(kv["timestamp"]))
            elif event == "pty.closed":
                out.pty_closed.append(_parse_time(kv["timestamp"]))
            elif event == "sim.stopped":
                out.stopped = True
                out.sent = int(kv["ensembles"])
                out.faults = int(kv["faults"])
                out.random_dropouts = int(kv.get("random_dropouts", 0))
                out.writes_unplugged = int(kv.get("pty_writes_unplugged", 0))
                out.writes_short = int(kv.get("pty_writes_short", 0))
                out.bytes_dropped = int(kv.get("pty_bytes_dropped", 0))
        return out


# -- the bridge --------------------------------------------------------------


@dataclass
class BridgeLog:
    """The bridge's JSON log, digested."""

    sent: list[int] = field(default_factory=list)  # ensemble numbers with a velocity sent
    sent_usec: dict[int, int] = field(default_factory=dict)  # message time_usec -> ensemble
    sent_stage: dict[int, str] = field(default_factory=dict)  # ensemble -> stage that answered
    #: ensemble -> its steps through the daemon's processor, µs (the ensemble.timing event)
    timing: dict[int, dict[str, float | None]] = field(default_factory=dict)
    none: dict[int, str] = field(default_factory=dict)  # ensemble number -> reason
    no_history: set[int] = field(default_factory=set)  # repairs failed with a short history
    dropped: dict[int, str] = field(default_factory=dict)  # dropped as stale -> why
    levels: Counter[str] = field(default_factory=Counter)
    events: Counter[tuple[str, str]] = field(default_factory=Counter)  # (level, event)
    unparsed: list[str] = field(default_factory=list)  # lines that are not JSON events
    final: dict[str, Any] = field(default_factory=dict)  # the stats.final event
    connected: list[float] = field(default_factory=list)  # Unix times of serial.connected
    first_lines: dict[str, dict[str, Any]] = field(default_factory=dict)  # first per event

    def unexpected(self, expected: frozenset[str] = EXPECTED_WARNINGS) -> Counter[tuple[str, str]]:
        """Warning-or-worse events not explained by the injected faults."""
        return Counter(
            {
                (level, event): n
                for (level, event), n in self.events.items()
                if level in ("warning", "error", "critical") and event not in expected
            }
        )

    @property
    def errors(self) -> int:
        return self.levels["error"] + self.levels["critical"] + len(self.unparsed)


class BridgeProcess:
    """``dvlbridge --port PORT --mavlink URL`` as a subprocess, JSON logs to a file."""

    def __init__(
        self,
        port: Path | str,
        mavlink_url: str,
        log_path: Path,
        args: Sequence[str] = (),
        env: dict[str, str] | None = None,
        *,
        wrapper: Sequence[str] = (),
        launcher: Sequence[str] = (),
    ) -> None:
        """``wrapper``: a subcommand that runs the bridge, e.g. ``sandbox-run ... --``;
        ``launcher``: a command that execs the rest, e.g. :mod:`dvlbridge_lab.scheduled`."""
        self.port = str(port)
        self.log_path = log_path
        self._log = log_path.open("wb")
        command = [
            *launcher,
            sys.executable,
            "-m",
            "dvlbridge.cli",
            *wrapper,
            "--port",
            str(port),
            "--mavlink",
            mavlink_url,
            "--log-format",
            "json",
            *args,
        ]
        full_env = {k: v for k, v in os.environ.items() if not k.startswith("DVLBRIDGE_")}
        full_env.update(env or {})
        self.command = command
        self.proc = subprocess.Popen(
            command,
            stdout=subprocess.DEVNULL,
            stderr=self._log,
            env=full_env,
            start_new_session=True,
        )

    @property
    def pid(self) -> int:
        return self.proc.pid

    def running(self) -> bool:
        return self.proc.poll() is None

    def rss_kb(self) -> int | None:
        """Resident set size, None once the process is gone."""
        return proc_status_kb(self.proc.pid, "VmRSS")

    def peak_rss_kb(self) -> int | None:
        """Peak resident set size so far, None once the process is gone."""
        return proc_status_kb(self.proc.pid, "VmHWM")

    def wait_for_event(self, event: str, timeout: float) -> bool:
        """Until the bridge logged ``event``; False if it exited or the time ran out first."""
        deadline = time.monotonic() + timeout
        marker = f'"event": "{event}"'
        while marker not in self.log_path.read_text(errors="replace"):
            if not self.running() or time.monotonic() > deadline:
                return False
            time.sleep(0.02)
        return True

    def cpu_seconds(self) -> float | None:
        """User plus system CPU time so far, None once the process is gone."""
        try:
            stat = Path(f"/proc/{self.proc.pid}/stat").read_text()
        except OSError:
            return None
        fields = stat[stat.rindex(")") + 2 :].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def signal(self, sig: int) -> None:
        self.proc.send_signal(sig)

    def terminate(self, timeout: float = STOP_TIMEOUT_S) -> tuple[int | None, float]:
        """SIGTERM; (exit code or None if it had to be killed, seconds until it exited)."""
        start = time.monotonic()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            code: int | None = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            code = None
        elapsed = time.monotonic() - start
        self._log.close()
        return code, elapsed

    def log_lines(self) -> Iterator[dict[str, Any] | str]:
        """Each log line as a JSON object, or as text when it is not one."""
        with self.log_path.open(errors="replace") as f:
            for line in f:
                text = line.rstrip("\n")
                if not text:
                    continue
                try:
                    obj = json.loads(text)
                except json.JSONDecodeError:
                    yield text
                    continue
                yield obj if isinstance(obj, dict) else text

    def digest(self) -> BridgeLog:
        out = BridgeLog()
        for item in self.log_lines():
            if isinstance(item, str):
                out.unparsed.append(item)
                continue
            event, level = str(item.get("event")), str(item.get("level"))
            out.levels[level] += 1
            out.events[(level, event)] += 1
            out.first_lines.setdefault(event, item)
            if event == "velocity.sent":
                ensemble = int(item["ensemble"])
                out.sent.append(ensemble)
                out.sent_usec[int(item["usec"])] = ensemble
                out.sent_stage[ensemble] = str(item["stage"])
            elif event == "ensemble.timing":
                out.timing[int(item["ensemble"])] = {
                    k: None if v is None else float(v) for k, v in item.items() if k.endswith("_us")
                }
            elif event == "velocity.none":
                out.none[int(item["ensemble"])] = str(item.get("reason"))
            elif event == "repair.failed":
                # with fewer rows than HISTORY, the last fallback (average) cannot answer
                if int(item.get("history", HISTORY)) < HISTORY:
                    out.no_history.add(int(item["ensemble"]))
            elif event == "ensemble.dropped_stale":
                out.dropped[int(item["ensemble"])] = str(item.get("why"))
            elif event == "stats.final":
                out.final = item
            elif event == "serial.connected":
                out.connected.append(_parse_time(str(item["timestamp"])))
        return out


# -- the MAVLink peer ----------------------------------------------------------


def poll_until(
    poll: Callable[[float], None], condition: Callable[[], bool], timeout: float
) -> bool:
    """Call ``poll(at most 50 ms)`` until ``condition()`` holds; False on timeout."""
    deadline = time.monotonic() + timeout
    while not condition():
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return False
        poll(min(0.05, remaining))
    return True


#: setsockopt(SOL_SOCKET, SO_TIMESTAMPNS, 1): the kernel stamps each datagram as it arrives,
#: on CLOCK_REALTIME (asm-generic/socket.h; Python does not name it); a struct timespec.
SO_TIMESTAMPNS = 35
_TIMESPEC = struct.Struct("@qq")


def _kernel_time_ns(ancillary: list[tuple[int, int, bytes]]) -> int | None:
    for level, kind, data in ancillary:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
            seconds, nanoseconds = _TIMESPEC.unpack(data[: _TIMESPEC.size])
            return int(seconds) * 1_000_000_000 + int(nanoseconds)
    return None


@dataclass(frozen=True)
class Arrival:
    """One VISION_SPEED_ESTIMATE as received."""

    usec: int  # its time_usec field
    received_ns: int  # CLOCK_MONOTONIC when this process read the datagram
    kernel_ns: int | None  # CLOCK_REALTIME when the kernel received it (SO_TIMESTAMPNS)


class MavlinkListener:
    """A UDP socket on 127.0.0.1 that counts the MAVLink messages sent to it.

    Single-threaded: call :meth:`poll` (it waits up to ``timeout``) from the
    driving loop. Arrival times of VISION_SPEED_ESTIMATE are kept only with
    ``keep_times`` (tests), so a day-long soak holds counters, not lists.
    """

    def __init__(
        self, keep_times: bool = False, port: int = 0, keep_messages: bool = False
    ) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setblocking(False)
        self.port: int = self.sock.getsockname()[1]
        self._mav = mavlink2.MAVLink(None)
        self._mav.robust_parsing = True
        self.counts: Counter[str] = Counter()
        self.speed_times: list[float] = []
        #: with ``keep_times``: every VISION_SPEED_ESTIMATE, with the times of its datagram
        self.speed_arrivals: list[Arrival] = []
        if keep_times:
            self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        self.keep_times = keep_times
        #: Every decoded message, in arrival order, with ``keep_messages`` (tests, the demo).
        self.messages: list[Any] | None = [] if keep_messages else None
        self.last_speed_at: float | None = None  # monotonic
        self.bad = 0

    @property
    def url(self) -> str:
        """Where the bridge should send: ``udpout:127.0.0.1:PORT``."""
        return f"udpout:127.0.0.1:{self.port}"

    @property
    def speeds(self) -> int:
        return self.counts["VISION_SPEED_ESTIMATE"]

    def poll(self, timeout: float) -> None:
        ready, _, _ = select.select([self.sock], [], [], timeout)
        if not ready:
            return
        while True:
            try:
                data, ancillary, _, _ = self.sock.recvmsg(65_536, socket.CMSG_SPACE(_TIMESPEC.size))
            except BlockingIOError:
                return
            received_ns = time.monotonic_ns()
            kernel_ns = _kernel_time_ns(ancillary)
            for msg in self._mav.parse_buffer(data) or []:
                name = msg.get_type()
                if name == "BAD_DATA":
                    self.bad += 1
                    continue
                self.counts[name] += 1
                if self.messages is not None:
                    self.messages.append(msg)
                if name == "VISION_SPEED_ESTIMATE":
                    self.last_speed_at = time.monotonic()
                    if self.keep_times:
                        self.speed_times.append(time.time())
                        self.speed_arrivals.append(Arrival(int(msg.usec), received_ns, kernel_ns))

    def wait(self, condition: Callable[[], bool], timeout: float) -> bool:
        """Poll until ``condition()`` holds; False on timeout."""
        return poll_until(self.poll, condition, timeout)

    def drain_quiet(self, quiet_s: float, timeout: float) -> None:
        """Receive until no VISION_SPEED_ESTIMATE arrived for ``quiet_s`` (or ``timeout``)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            last = self.last_speed_at or 0.0
            if time.monotonic() - last >= quiet_s:
                return
            self.poll(0.05)

    def close(self) -> None:
        self.sock.close()
