"""The autopilot parameter check (sans-IO): what the bridge's configuration needs, read and fixed.

:func:`needs` turns the configuration into the parameter values the autopilot
must hold for the EKF to use the DVL. :class:`ParamCheck` reads them with
PARAM_REQUEST_READ (each request retried every ``retry_s``, at most ``tries``
times, then reported unanswered) and, only when built with ``fix=True``, sets
each mismatch with PARAM_SET and takes the autopilot's PARAM_VALUE echo as the
read-back. It is fed decoded PARAM_VALUE messages and the time; it sends
nothing itself: :meth:`ParamCheck.poll` returns what to send.
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from dvlbridge.config import AutopilotConfig, Config
from dvlbridge.geometry import PAPER_BEAM_ANGLE_DEG, Array, BeamGeometry
from dvlbridge.mavlink_out import sigma_quality

#: Larger delays describe no sample the bridge sends: it drops ensembles older than
#: 300 ms before sending (ArduPilot itself refuses samples older than 500 ms).
MAX_DELAY_MS = 300.0
#: EKF2_EV_CTRL bit 2: fuse external-vision velocity.
EV_CTRL_VELOCITY = 1 << 2
#: ArduPilot's source value "ExternalNav" for EK3_SRCn_*.
EXTERNAL_NAV = 6
#: The configuration's defaults (``[autopilot] param_retry_s``, ``param_tries``).
RETRY_S = AutopilotConfig.param_retry_s
TRIES = AutopilotConfig.param_tries
_INT_TYPES = {
    mavlink2.MAV_PARAM_TYPE_UINT8: "<B",
    mavlink2.MAV_PARAM_TYPE_INT8: "<b",
    mavlink2.MAV_PARAM_TYPE_UINT16: "<H",
    mavlink2.MAV_PARAM_TYPE_INT16: "<h",
    mavlink2.MAV_PARAM_TYPE_UINT32: "<I",
    mavlink2.MAV_PARAM_TYPE_INT32: "<i",
}


class Autopilot(enum.Enum):
    ARDUPILOT = "ardupilot"
    PX4 = "px4"

    @classmethod
    def of(cls, heartbeat_autopilot: int) -> Autopilot | None:
        """The flight stack a HEARTBEAT's ``autopilot`` field names; None for any other."""
        return {
            mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA: cls.ARDUPILOT,
            mavlink2.MAV_AUTOPILOT_PX4: cls.PX4,
        }.get(heartbeat_autopilot)

    @property
    def bytewise(self) -> bool:
        """PX4 puts an integer parameter's bytes in the float field; ArduPilot casts it."""
        return self is Autopilot.PX4


def decode_value(wire: float, kind: int, bytewise: bool) -> float:
    """The value a PARAM_VALUE's float field stands for."""
    fmt = _INT_TYPES.get(kind)
    if not bytewise or fmt is None:
        return float(wire)
    raw = struct.pack("<f", wire)[: struct.calcsize(fmt)]
    return float(struct.unpack(fmt, raw)[0])


def encode_value(value: float, kind: int, bytewise: bool) -> float:
    """The float field carrying ``value`` of type ``kind`` (inverse of :func:`decode_value`)."""
    fmt = _INT_TYPES.get(kind)
    if not bytewise or fmt is None:
        return float(value)
    raw = struct.pack(fmt, int(value)).ljust(4, b"\0")
    return float(struct.unpack("<f", raw)[0])


@dataclass(frozen=True)
class Need:
    """What one parameter must be: within [low, high], with ``bits`` set (a bitmask)."""

    name: str
    low: float = -math.inf
    high: float = math.inf
    bits: int = 0
    why: str = ""

    def accepts(self, value: float) -> bool:
        if self.bits:
            return int(value) & self.bits == self.bits
        return self.low <= value <= self.high

    def fixed(self, value: float) -> float | None:
        """The value ``--fix`` sets in place of ``value``; None when any value is accepted."""
        if self.bits:
            return float(int(value) | self.bits)
        if math.isinf(self.low) and math.isinf(self.high):
            return None
        return float(np.clip(value, self.low, self.high))

    def describe(self) -> str:
        if self.bits:
            return f"bit {self.bits.bit_length() - 1} set"
        if math.isinf(self.low) and math.isinf(self.high):
            return "any"
        if self.low == self.high:
            return f"{self.low:g}"
        return f"{self.low:g}..{self.high:g}"


def _exactly(name: str, value: float, why: str) -> Need:
    return Need(name, value, value, why=why)


def four_beam_covariance(config: Config) -> Array:
    """Body-frame covariance (m^2/s^2) of a four-beam velocity with the configured beam noise."""
    dvl = config.dvl
    geometry = BeamGeometry.create(
        dvl.layout, dvl.beam_angle_deg or PAPER_BEAM_ANGLE_DEG, dvl.convex is not False
    )
    return geometry.covariance(np.full(4, dvl.beam_sigma_m_s))


def four_beam_sigma(config: Config) -> float:
    """The per-axis RMS 1-sigma (m/s) of a four-beam velocity with the configured beam noise."""
    return math.sqrt(float(np.trace(four_beam_covariance(config))) / 3.0)


def needs(config: Config, autopilot: Autopilot) -> tuple[Need, ...]:
    """The parameters the bridge checks, and what its configuration needs of each."""
    if autopilot is Autopilot.PX4:
        best = sigma_quality(four_beam_sigma(config))
        return (
            Need("EKF2_EV_CTRL", bits=EV_CTRL_VELOCITY, why="fuse ODOMETRY velocity"),
            Need("EKF2_EV_DELAY", 0.0, MAX_DELAY_MS, why="stamps are measurement times"),
            Need("EKF2_EV_QMIN", 0.0, float(best), why=f"a four-beam velocity has quality {best}"),
        )
    position = (
        _exactly("EK3_SRC1_POSXY", EXTERNAL_NAV, "VISION_POSITION_DELTA is on")
        if config.mavlink.vision_position_delta
        else Need("EK3_SRC1_POSXY", why="VISION_POSITION_DELTA is off")
    )
    return (
        _exactly("AHRS_EKF_TYPE", 3, "EKF3 fuses external navigation"),
        _exactly("EK3_ENABLE", 1, "EKF3 must run"),
        _exactly("VISO_TYPE", 1, "VISION_* messages over MAVLink"),
        _exactly("EK3_SRC1_VELXY", EXTERNAL_NAV, "horizontal velocity from the DVL"),
        _exactly("EK3_SRC1_VELZ", EXTERNAL_NAV, "vertical velocity from the DVL"),
        position,
        _exactly("VISO_QUAL_MIN", 0, "VISION_SPEED_ESTIMATE counts as quality 0"),
        Need("VISO_DELAY_MS", 0.0, MAX_DELAY_MS, why="stamps are measurement times"),
    )


class Status(enum.Enum):
    OK = "ok"
    MISMATCH = "mismatch"
    NO_ANSWER = "no_answer"
    FIXED = "fixed"
    FIX_FAILED = "fix_failed"


@dataclass
class ParamResult:
    need: Need
    value: float | None = None  # as read first; None until answered
    kind: int = mavlink2.MAV_PARAM_TYPE_REAL32
    readback: float | None = None  # after a PARAM_SET
    status: Status | None = None  # None while pending

    def text(self) -> str:
        """The STATUSTEXT (at most 50 characters) for a result that is not OK."""
        name, needed = self.need.name, self.need.describe()
        if self.status is Status.NO_ANSWER:
            return f"DVL: {name} unanswered"
        got = "?" if self.value is None else f"{self.value:g}"
        if self.status is Status.FIXED:
            return f"DVL: {name} set {got} -> {self.readback:g}"
        return f"DVL: {name}={got}, needs {needed}"


@dataclass(frozen=True)
class ParamRead:
    name: str


@dataclass(frozen=True)
class ParamWrite:
    name: str
    wire: float
    kind: int


@dataclass
class _Pending:
    result: ParamResult
    target: float | None = None  # the value being set; None while reading
    sent: int = 0
    last_sent: float = -math.inf


@dataclass
class ParamCheck:
    """Reads the needed parameters (and, with ``fix``, sets the mismatched ones)."""

    wanted: tuple[Need, ...]
    autopilot: Autopilot
    fix: bool = False
    retry_s: float = RETRY_S
    tries: int = TRIES
    results: list[ParamResult] = field(init=False)
    _pending: dict[str, _Pending] = field(init=False)
    _finished: list[ParamResult] = field(init=False, default_factory=list)

    def __post_init__(self) -> None:
        self.results = [ParamResult(need) for need in self.wanted]
        self._pending = {r.need.name: _Pending(r) for r in self.results}

    def take_finished(self) -> list[ParamResult]:
        """The results completed (answered or given up) since the last call."""
        out, self._finished = self._finished, []
        return out

    def _finish(self, name: str) -> None:
        self._finished.append(self._pending.pop(name).result)

    @property
    def done(self) -> bool:
        return not self._pending

    @property
    def mismatches(self) -> list[ParamResult]:
        bad = (Status.MISMATCH, Status.NO_ANSWER, Status.FIX_FAILED)
        return [r for r in self.results if r.status in bad]

    def poll(self, now: float) -> list[ParamRead | ParamWrite]:
        """What to (re)send now; items that used up their tries are given up."""
        out: list[ParamRead | ParamWrite] = []
        for name, pending in list(self._pending.items()):
            if now - pending.last_sent < self.retry_s:
                continue
            if pending.sent >= self.tries:
                result = pending.result
                result.status = Status.NO_ANSWER if pending.target is None else Status.FIX_FAILED
                self._finish(name)
                continue
            pending.sent += 1
            pending.last_sent = now
            out.append(self._request(pending))
        return out

    def _request(self, pending: _Pending) -> ParamRead | ParamWrite:
        result = pending.result
        if pending.target is None:
            return ParamRead(result.need.name)
        wire = encode_value(pending.target, result.kind, self.autopilot.bytewise)
        return ParamWrite(result.need.name, wire, result.kind)

    def handle(self, msg: Any) -> None:
        """A PARAM_VALUE (others' parameters and repeats are ignored)."""
        name = msg.param_id.rstrip("\0") if isinstance(msg.param_id, str) else ""
        pending = self._pending.get(name)
        if pending is None:
            return
        result = pending.result
        value = decode_value(msg.param_value, msg.param_type, self.autopilot.bytewise)
        if pending.target is not None:
            result.readback = value
            ok = result.need.accepts(value)
            result.status = Status.FIXED if ok else Status.FIX_FAILED
        else:
            result.value, result.kind = value, msg.param_type
            if result.need.accepts(value):
                result.status = Status.OK
            elif self.fix and (target := result.need.fixed(value)) is not None:
                self._pending[name] = _Pending(result, target)
                return
            else:
                result.status = Status.MISMATCH
        self._finish(name)

    def summary(self) -> list[dict[str, Any]]:
        """The results as JSON-ready rows (status page, logs)."""
        return [
            {
                "name": r.need.name,
                "value": r.value,
                "needed": r.need.describe(),
                "readback": r.readback,
                "status": r.status.value if r.status else "pending",
                "why": r.need.why,
            }
            for r in self.results
        ]


def format_table(check: ParamCheck) -> str:
    """The check as a text table, one parameter a line."""
    rows = [("parameter", "value", "needed", "status", "why")]
    for row in check.summary():
        value = "-" if row["value"] is None else f"{row['value']:g}"
        if row["readback"] is not None:
            value += f" -> {row['readback']:g}"
        rows.append((row["name"], value, row["needed"], row["status"], row["why"]))
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    return "\n".join(
        "  ".join(cell.ljust(w) for cell, w in zip(r[:4], widths, strict=True)) + "  " + r[4]
        for r in rows
    )
