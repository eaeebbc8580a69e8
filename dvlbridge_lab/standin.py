"""A stand-in autopilot on a UDP socket, built on pymavlink, for tests without a flight stack.

It follows the MAVLink services the bridge uses as a flight stack answers them:

* HEARTBEAT once a second as ArduPilot (MAV_AUTOPILOT_ARDUPILOTMEGA) or PX4,
  from system/component (1, 1) by default;
* parameters: PARAM_REQUEST_READ by name or index answered with PARAM_VALUE
  (``param_count``, ``param_index``; PX4 integers byte-wise in the float,
  ArduPilot's cast), PARAM_SET applied and echoed with PARAM_VALUE, unknown
  names ignored;
* the origin: SET_GPS_GLOBAL_ORIGIN for its system id sets it once per boot
  (as ArduPilot does) and is answered with GPS_GLOBAL_ORIGIN;
  MAV_CMD_REQUEST_MESSAGE(GPS_GLOBAL_ORIGIN) answers with it when set, and
  every COMMAND_LONG gets a COMMAND_ACK;
* TIMESYNC: requests answered with its own clock, which is the host's monotonic
  clock plus ``clock_offset_ns`` running ``1 + drift`` times as fast.

``silent`` makes it answer nothing but send its heartbeat (an autopilot that
ignores parameter and origin requests). ``delay`` draws a delay (seconds) for
each answer, from a seeded generator in tests, to put jitter on the link.
Everything the bridge sends is counted in :attr:`received`; STATUSTEXT, the
named values and ODOMETRY are kept.
"""

from __future__ import annotations

import heapq
import select
import socket
import time
from collections import Counter, defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from dvlbridge.autopilot.params import Autopilot, decode_value, encode_value
from dvlbridge.autopilot.timesync import answer
from dvlbridge_lab.harness import poll_until

HEARTBEAT_S = 1.0
ARDUPILOT_PARAMS: dict[str, tuple[float, int]] = {
    "AHRS_EKF_TYPE": (3, mavlink2.MAV_PARAM_TYPE_INT8),
    "EK3_ENABLE": (1, mavlink2.MAV_PARAM_TYPE_INT8),
    "VISO_TYPE": (1, mavlink2.MAV_PARAM_TYPE_INT8),
    "EK3_SRC1_VELXY": (6, mavlink2.MAV_PARAM_TYPE_INT8),
    "EK3_SRC1_VELZ": (6, mavlink2.MAV_PARAM_TYPE_INT8),
    "EK3_SRC1_POSXY": (3, mavlink2.MAV_PARAM_TYPE_INT8),
    "VISO_QUAL_MIN": (0, mavlink2.MAV_PARAM_TYPE_INT8),
    "VISO_DELAY_MS": (10, mavlink2.MAV_PARAM_TYPE_INT16),
    "VISO_VEL_M_NSE": (0.1, mavlink2.MAV_PARAM_TYPE_REAL32),
}
PX4_PARAMS: dict[str, tuple[float, int]] = {
    "EKF2_EV_CTRL": (4, mavlink2.MAV_PARAM_TYPE_INT32),
    "EKF2_EV_DELAY": (0.0, mavlink2.MAV_PARAM_TYPE_REAL32),
    "EKF2_EV_QMIN": (0, mavlink2.MAV_PARAM_TYPE_INT32),
}


@dataclass(frozen=True)
class Clock:
    """The stand-in's own time: ``offset_ns + monotonic * (1 + drift)``."""

    offset_ns: int = 0
    drift: float = 0.0

    def now_ns(self) -> int:
        return self.offset_ns + round(time.monotonic_ns() * (1.0 + self.drift))


class StandinAutopilot:
    """Single-threaded: call :meth:`poll` from the test's loop."""

    def __init__(
        self,
        kind: Autopilot = Autopilot.ARDUPILOT,
        params: dict[str, tuple[float, int]] | None = None,
        *,
        system_id: int = 1,
        component_id: int = 1,
        silent: bool = False,
        clock: Clock | None = None,
        delay: Callable[[], float] | None = None,
    ) -> None:
        self.kind = kind
        default = PX4_PARAMS if kind is Autopilot.PX4 else ARDUPILOT_PARAMS
        self.params = dict(default if params is None else params)
        self.silent = silent
        self.clock = clock or Clock()
        self.delay = delay
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.port: int = self.sock.getsockname()[1]
        self._mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._mav.robust_parsing = True
        self._peer: tuple[str, int] | None = None
        self._next_heartbeat = 0.0
        self._queue: list[tuple[float, int, bytes]] = []
        self._sequence = 0
        self.origin: tuple[int, int, int] | None = None
        self.received: Counter[str] = Counter()
        self.param_reads: Counter[str] = Counter()
        self.origin_sets = 0
        self.statustexts: list[tuple[int, str]] = []
        self.named_values: defaultdict[str, list[float]] = defaultdict(list)
        self.odometry: list[Any] = []

    @property
    def url(self) -> str:
        """Where the bridge sends: ``udpout:127.0.0.1:PORT``."""
        return f"udpout:127.0.0.1:{self.port}"

    @property
    def bytewise(self) -> bool:
        return self.kind.bytewise

    def _send(self, msg: Any, delayed: bool = True) -> None:
        data: bytes = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        due = time.monotonic() + (self.delay() if delayed and self.delay else 0.0)
        self._sequence += 1
        heapq.heappush(self._queue, (due, self._sequence, data))

    def _flush(self) -> None:
        now = time.monotonic()
        while self._queue and self._queue[0][0] <= now and self._peer is not None:
            _, _, data = heapq.heappop(self._queue)
            self.sock.sendto(data, self._peer)

    def poll(self, timeout: float) -> None:
        """Receive and answer for up to ``timeout`` seconds (sends the heartbeat when due)."""
        now = time.monotonic()
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + HEARTBEAT_S
            autopilot = (
                mavlink2.MAV_AUTOPILOT_PX4
                if self.kind is Autopilot.PX4
                else mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA
            )
            heartbeat = mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_SUBMARINE, autopilot, 0, 0, mavlink2.MAV_STATE_STANDBY, 3
            )
            self._send(heartbeat, delayed=False)
        wait = min(timeout, max(0.0, self._queue[0][0] - now)) if self._queue else timeout
        ready, _, _ = select.select([self.sock], [], [], wait)
        if ready:
            self._receive()
        self._flush()

    def _receive(self) -> None:
        while True:
            try:
                data, self._peer = self.sock.recvfrom(65_536)
            except BlockingIOError:
                return
            for msg in self._mav.parse_buffer(data) or []:
                self._handle(msg)

    def _handle(self, msg: Any) -> None:
        name = msg.get_type()
        self.received[name] += 1
        if name == "STATUSTEXT":
            self.statustexts.append((msg.severity, msg.text))
        elif name in ("NAMED_VALUE_FLOAT", "NAMED_VALUE_INT"):
            self.named_values[msg.name].append(msg.value)
        elif name == "ODOMETRY":
            self.odometry.append(msg)
        if self.silent:
            return
        handler = getattr(self, f"_on_{name.lower()}", None)
        if handler is not None:
            handler(msg)

    def _param_value(self, name: str) -> None:
        value, kind = self.params[name]
        index = list(self.params).index(name)
        wire = encode_value(value, kind, self.bytewise)
        self._send(
            mavlink2.MAVLink_param_value_message(name.encode(), wire, kind, len(self.params), index)
        )

    def _on_param_request_read(self, msg: Any) -> None:
        names = list(self.params)
        name = msg.param_id if msg.param_index < 0 else None
        if name is None and 0 <= msg.param_index < len(names):
            name = names[msg.param_index]
        if name in self.params:
            self.param_reads[name] += 1
            self._param_value(name)

    def _on_param_set(self, msg: Any) -> None:
        if msg.param_id in self.params:
            _, kind = self.params[msg.param_id]
            self.params[msg.param_id] = (decode_value(msg.param_value, kind, self.bytewise), kind)
            self._param_value(msg.param_id)

    def _origin_message(self) -> None:
        if self.origin is not None:
            lat, lon, alt = self.origin
            now_us = self.clock.now_ns() // 1000
            self._send(mavlink2.MAVLink_gps_global_origin_message(lat, lon, alt, now_us))

    def _on_set_gps_global_origin(self, msg: Any) -> None:
        if msg.target_system != self._mav.srcSystem:
            return
        self.origin_sets += 1
        if self.origin is None:  # once per boot
            self.origin = (msg.latitude, msg.longitude, msg.altitude)
            self._origin_message()

    def _on_command_long(self, msg: Any) -> None:
        result = mavlink2.MAV_RESULT_ACCEPTED
        if msg.command == mavlink2.MAV_CMD_REQUEST_MESSAGE:
            if int(msg.param1) == mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN and self.origin:
                self._origin_message()
            else:
                result = mavlink2.MAV_RESULT_FAILED
        self._send(mavlink2.MAVLink_command_ack_message(msg.command, result))

    def _on_timesync(self, msg: Any) -> None:
        reply = answer(msg, self.clock.now_ns())
        if reply is not None:
            self._send(mavlink2.MAVLink_timesync_message(*reply))

    def wait(self, condition: Callable[[], bool], timeout: float) -> bool:
        """Poll until ``condition()`` holds; False on timeout."""
        return poll_until(self.poll, condition, timeout)

    def close(self) -> None:
        self.sock.close()
