"""Velocity estimates -> MAVLink 2 bytes, and autopilot bytes -> trusted messages (pure).

pymavlink is used sans-IO: a ``MAVLink(None, ...)`` object from the
explicitly chosen v2.0 dialect packs messages into bytes (so the
VISION_SPEED_ESTIMATE extensions, covariance and reset_counter, are always
on the wire) and parses what the autopilot sends. With a
:class:`~dvlbridge.signing.Signing` every outgoing message is signed and
every incoming one must be. Nothing here opens a socket or reads a clock:
times are arguments, and the signing clock is injected.
"""

from __future__ import annotations

import enum
import math
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from dvlbridge.signing import Signing, Verdict, load_key
from dvlbridge.velocity import Attitude, VelocityEstimate

if TYPE_CHECKING:
    from dvlbridge.config import MavlinkConfig

#: A velocity sigma (m/s, RMS per axis) at which VISION_POSITION_DELTA confidence reaches 0 %.
CONFIDENCE_ZERO_SIGMA = 0.1
#: VISION_POSITION_DELTA is only sent between estimates closer than this (s).
MAX_DELTA_GAP_S = 2.0
#: STATUSTEXT text field length.
STATUSTEXT_LEN = 50
#: NAMED_VALUE_FLOAT / NAMED_VALUE_INT name field length.
NAMED_VALUE_LEN = 10
#: DISTANCE_SENSOR limits (cm): what a bottom-tracking DVL can range.
DISTANCE_MIN_CM = 20
DISTANCE_MAX_CM = 20_000

MSG_ID_ATTITUDE = mavlink2.MAVLINK_MSG_ID_ATTITUDE
MSG_ID_GPS_GLOBAL_ORIGIN = mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN
SEVERITY_WARNING = mavlink2.MAV_SEVERITY_WARNING
SEVERITY_INFO = mavlink2.MAV_SEVERITY_INFO


def sigma_confidence(sigma: float) -> float:
    """0-100 % from a velocity sigma: linear from 100 % at 0 to 0 % at CONFIDENCE_ZERO_SIGMA.

    A sigma that is not finite gives 0 %.
    """
    if not math.isfinite(sigma):
        return 0.0
    return float(np.clip(100.0 * (1.0 - sigma / CONFIDENCE_ZERO_SIGMA), 0.0, 100.0))


def confidence(estimate: VelocityEstimate) -> float:
    """VISION_POSITION_DELTA ``confidence``: :func:`sigma_confidence` of the estimate's sigma."""
    return sigma_confidence(estimate.sigma)


def sigma_quality(sigma: float) -> int:
    """ODOMETRY ``quality``: the confidence as 1-100, or -1 (invalid) when it is 0 %.

    ODOMETRY reserves 0 for "unknown"; the bridge always knows its sigma, so a
    trustworthy velocity is at least 1 and one whose sigma reaches
    CONFIDENCE_ZERO_SIGMA (or is not finite) is marked invalid rather than sent as 0.
    """
    value = sigma_confidence(sigma)
    return -1 if value <= 0.0 else max(1, round(value))


def _name(name: str) -> bytes:
    raw = name.encode("ascii")
    if len(raw) > NAMED_VALUE_LEN:
        raise ValueError(f"NAMED_VALUE name {name!r} is longer than {NAMED_VALUE_LEN}")
    return raw


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def odometry_velocity_covariance(covariance: np.ndarray) -> list[float]:
    """ODOMETRY's 21-element upper triangle of the 6x6 (vx, vy, vz, rates) covariance.

    The velocity block is filled; the unknown angular-rate variances are NaN.
    """
    full = np.zeros((6, 6))
    full[:3, :3] = covariance
    full[3:, 3:] = np.nan * np.eye(3)
    return [float(full[i, j]) for i in range(6) for j in range(i, 6)]


class MavlinkEncoder:
    """Packs the bridge's messages as one MAVLink 2 system/component, signed with ``signing``."""

    def __init__(self, system_id: int, component_id: int, signing: Signing | None = None) -> None:
        self._mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.system_id = system_id
        self.component_id = component_id
        self.signing = signing
        if signing is not None:
            self._mav.signing.secret_key = signing.key
            self._mav.signing.link_id = signing.link_id
            self._mav.signing.sign_outgoing = True
        self._previous: VelocityEstimate | None = None

    def _pack(self, msg: Any) -> bytes:
        if self.signing is not None:
            self._mav.signing.timestamp = self.signing.next_timestamp()
        data: bytes = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        return data

    def heartbeat(self, active: bool) -> bytes:
        return self._pack(
            mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                mavlink2.MAV_AUTOPILOT_INVALID,
                0,
                0,
                mavlink2.MAV_STATE_ACTIVE if active else mavlink2.MAV_STATE_STANDBY,
                3,
            )
        )

    def statustext(self, severity: int, text: str) -> bytes:
        raw = text.encode("ascii", "replace")[:STATUSTEXT_LEN]
        return self._pack(mavlink2.MAVLink_statustext_message(severity, raw))

    def request_interval(
        self, target_system: int, target_component: int, msg_id: int, rate_hz: float
    ) -> bytes:
        """MAV_CMD_SET_MESSAGE_INTERVAL asking the autopilot to stream ``msg_id``."""
        return self._pack(
            mavlink2.MAVLink_command_long_message(
                target_system,
                target_component,
                mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
                0,
                float(msg_id),
                1e6 / rate_hz,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
            )
        )

    def param_request_read(self, target_system: int, target_component: int, name: str) -> bytes:
        return self._pack(
            mavlink2.MAVLink_param_request_read_message(
                target_system, target_component, name.encode("ascii"), -1
            )
        )

    def param_set(
        self, target_system: int, target_component: int, name: str, wire: float, kind: int
    ) -> bytes:
        """PARAM_SET with the value already encoded for the wire (see autopilot.params)."""
        return self._pack(
            mavlink2.MAVLink_param_set_message(
                target_system, target_component, name.encode("ascii"), wire, kind
            )
        )

    def set_gps_global_origin(
        self, target_system: int, lat_e7: int, lon_e7: int, alt_mm: int, time_usec: int
    ) -> bytes:
        return self._pack(
            mavlink2.MAVLink_set_gps_global_origin_message(
                target_system, lat_e7, lon_e7, alt_mm, time_usec
            )
        )

    def request_message(self, target_system: int, target_component: int, msg_id: int) -> bytes:
        """MAV_CMD_REQUEST_MESSAGE: ask for one ``msg_id`` now."""
        return self._pack(
            mavlink2.MAVLink_command_long_message(
                target_system,
                target_component,
                mavlink2.MAV_CMD_REQUEST_MESSAGE,
                0,
                float(msg_id),
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
            )
        )

    def timesync(self, tc1: int, ts1: int) -> bytes:
        return self._pack(mavlink2.MAVLink_timesync_message(tc1, ts1))

    def named_value_float(self, time_boot_ms: int, name: str, value: float) -> bytes:
        return self._pack(
            mavlink2.MAVLink_named_value_float_message(
                time_boot_ms % 2**32, _name(name), float(value)
            )
        )

    def named_value_int(self, time_boot_ms: int, name: str, value: int) -> bytes:
        return self._pack(
            mavlink2.MAVLink_named_value_int_message(time_boot_ms % 2**32, _name(name), int(value))
        )

    def vision_speed_estimate(self, estimate: VelocityEstimate, reset_counter: int) -> bytes:
        north, east, down = estimate.velocity_ned.tolist()
        cov = estimate.covariance_ned.ravel().tolist()
        return self._pack(
            mavlink2.MAVLink_vision_speed_estimate_message(
                estimate.usec, north, east, down, cov, reset_counter % 256
            )
        )

    def vision_position_delta(self, estimate: VelocityEstimate) -> bytes | None:
        """Body-frame position and angle change since the previous estimate (ArduSub's input).

        None for the first estimate after a gap: there is no delta to report.
        Call :meth:`forget` at discontinuities.
        """
        previous, self._previous = self._previous, estimate
        if previous is None:
            return None
        dt_us = estimate.usec - previous.usec
        if not 0 < dt_us <= MAX_DELTA_GAP_S * 1e6:
            return None
        dt = dt_us / 1e6
        # trapezoid over the interval, in the current body frame
        position = (estimate.body.velocity + previous.body.velocity) * 0.5 * dt
        a, b = estimate.attitude, previous.attitude
        angles = [_wrap(a.roll - b.roll), _wrap(a.pitch - b.pitch), _wrap(a.yaw - b.yaw)]
        return self._pack(
            mavlink2.MAVLink_vision_position_delta_message(
                estimate.usec, dt_us, angles, [float(p) for p in position], confidence(estimate)
            )
        )

    def forget(self) -> None:
        """A discontinuity: the next position delta has no predecessor."""
        self._previous = None

    def odometry(
        self, estimate: VelocityEstimate, reset_counter: int, time_usec: int | None = None
    ) -> bytes:
        """PX4's input: body-frame (FRD) velocity, position unknown (NaN).

        ``time_usec`` is the measurement time in the autopilot's clock once time sync
        has converged; without it the bridge's own ``estimate.usec`` is sent.
        """
        v = estimate.body.velocity
        nan = math.nan
        return self._pack(
            mavlink2.MAVLink_odometry_message(
                estimate.usec if time_usec is None else time_usec,
                mavlink2.MAV_FRAME_LOCAL_FRD,
                mavlink2.MAV_FRAME_BODY_FRD,
                nan,
                nan,
                nan,
                quaternion(estimate.attitude),
                float(v[0]),
                float(v[1]),
                float(v[2]),
                nan,
                nan,
                nan,
                [nan] * 21,
                odometry_velocity_covariance(estimate.body.covariance),
                reset_counter % 256,
                mavlink2.MAV_ESTIMATOR_TYPE_VISION,
                sigma_quality(estimate.sigma),
            )
        )

    def distance_sensor(self, estimate: VelocityEstimate, time_boot_ms: int) -> bytes | None:
        """Downward range from the bottom-track ranges; None without one."""
        altitude = estimate.body.altitude_m
        if altitude is None:
            return None
        cm = int(np.clip(round(altitude * 100.0), DISTANCE_MIN_CM, DISTANCE_MAX_CM))
        return self._pack(
            mavlink2.MAVLink_distance_sensor_message(
                time_boot_ms % 2**32,
                DISTANCE_MIN_CM,
                DISTANCE_MAX_CM,
                cm,
                mavlink2.MAV_DISTANCE_SENSOR_ULTRASOUND,
                0,
                mavlink2.MAV_SENSOR_ROTATION_PITCH_270,
                255,
            )
        )


def quaternion(attitude: Attitude) -> list[float]:
    """(w, x, y, z) of the Z-Y-X attitude."""
    cr, sr = math.cos(attitude.roll / 2), math.sin(attitude.roll / 2)
    cp, sp = math.cos(attitude.pitch / 2), math.sin(attitude.pitch / 2)
    cy, sy = math.cos(attitude.yaw / 2), math.sin(attitude.yaw / 2)
    return [
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ]


@dataclass(frozen=True)
class AutopilotAttitude:
    """An ATTITUDE message from the autopilot."""

    system_id: int
    attitude: Attitude


#: The messages the bridge acts on: accepted from the identified autopilot only.
ACTED_ON = frozenset({"ATTITUDE", "PARAM_VALUE", "GPS_GLOBAL_ORIGIN", "TIMESYNC", "COMMAND_ACK"})


class Rejection(enum.Enum):
    """Why an incoming message was not accepted (the ``mavlink_rejected`` counters)."""

    BAD_FRAME = "bad_frame"
    UNKNOWN_MESSAGE = "unknown_message"
    UNSIGNED = Verdict.UNSIGNED.value
    BAD_SIGNATURE = Verdict.BAD_SIGNATURE.value
    REPLAYED = Verdict.REPLAYED.value
    STALE_STREAM = Verdict.STALE_STREAM.value
    NO_AUTOPILOT = "no_autopilot"
    OTHER_SYSTEM = "other_system"
    OTHER_COMPONENT = "other_component"
    NOT_FINITE = "not_finite"


@dataclass
class InputStats:
    """Counts of what the parser made of the autopilot's bytes."""

    accepted: int = 0
    ignored: int = 0
    rejected: Counter[str] = field(default_factory=Counter)


def autopilot_attitude(msg: Any) -> AutopilotAttitude | None:
    """The attitude an accepted ATTITUDE message carries; None for any other message."""
    if msg.get_type() != "ATTITUDE":
        return None
    return AutopilotAttitude(
        msg.get_srcSystem(), Attitude(msg.roll, msg.pitch, msg.yaw, "autopilot")
    )


class MavlinkParser:
    """Bytes from the MAVLink peer -> the messages of the autopilot the bridge acts on.

    The autopilot is one (system, component). With ``autopilot_system`` and
    ``autopilot_component`` both given it is that pair; otherwise it is the
    sender of the first HEARTBEAT from ``autopilot_system`` (or, when that is 0,
    from ``target_system``) whose autopilot type is not MAV_AUTOPILOT_INVALID,
    and it stays that sender. Messages of the :data:`ACTED_ON` types are
    accepted from it alone; with ``signing``, only when correctly signed and
    not replayed. Everything rejected is counted by :class:`Rejection`; valid
    messages the bridge has no use for are counted as ignored.
    """

    def __init__(
        self,
        target_system: int,
        *,
        autopilot_system: int = 0,
        autopilot_component: int = 0,
        signing: Signing | None = None,
    ) -> None:
        self._mav = mavlink2.MAVLink(None)
        self._mav.robust_parsing = True
        self.target_system = target_system
        self.autopilot_system = autopilot_system or target_system
        self.autopilot_component = autopilot_component
        self.signing = signing
        self.autopilot: tuple[int, int] | None = None
        #: The HEARTBEAT ``autopilot`` field (MAV_AUTOPILOT_*) of the autopilot, once heard.
        self.autopilot_type: int | None = None
        if autopilot_system and autopilot_component:
            self.autopilot = (autopilot_system, autopilot_component)
        self.stats = InputStats()

    @property
    def bad_frames(self) -> int:
        return self.stats.rejected[Rejection.BAD_FRAME.value]

    def receive(self, data: bytes) -> list[Any]:
        """The messages in ``data`` the bridge may act on, in order (pymavlink messages)."""
        messages: Sequence[Any] = self._mav.parse_buffer(data) or ()
        accepted = []
        for msg in messages:
            reason = self._check(msg)
            if reason is None:
                if msg.get_type() in ACTED_ON:
                    self.stats.accepted += 1
                    accepted.append(msg)
                else:
                    self.stats.ignored += 1
            else:
                self.stats.rejected[reason.value] += 1
        return accepted

    def feed(self, data: bytes) -> list[AutopilotAttitude]:
        """The autopilot's attitudes in ``data``; everything else is counted and dropped."""
        return [a for msg in self.receive(data) if (a := autopilot_attitude(msg)) is not None]

    def _check(self, msg: Any) -> Rejection | None:
        """Why ``msg`` is rejected, or None when it is trusted (or harmlessly ignored)."""
        if isinstance(msg, mavlink2.MAVLink_bad_data):
            return Rejection.BAD_FRAME
        if isinstance(msg, mavlink2.MAVLink_unknown):
            return Rejection.UNKNOWN_MESSAGE
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        if self.signing is not None:
            verdict = self.signing.verify(bytes(msg.get_msgbuf()), *source)
            if verdict is not Verdict.ACCEPTED:
                return Rejection(verdict.value)
        kind = msg.get_type()
        if kind == "HEARTBEAT" and msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID:
            self._identify(source)
            if source == self.autopilot and self.autopilot_type is None:
                self.autopilot_type = msg.autopilot
        elif kind not in ACTED_ON:
            return None
        if self.autopilot is None:
            return Rejection.NO_AUTOPILOT
        if source[0] != self.autopilot[0]:
            return Rejection.OTHER_SYSTEM
        if source[1] != self.autopilot[1]:
            return Rejection.OTHER_COMPONENT
        if kind == "ATTITUDE" and not all(math.isfinite(x) for x in (msg.roll, msg.pitch, msg.yaw)):
            return Rejection.NOT_FINITE
        return None

    def _identify(self, source: tuple[int, int]) -> None:
        """Take the first autopilot HEARTBEAT from the expected system as the autopilot."""
        if self.autopilot is not None or source[0] != self.autopilot_system:
            return
        if self.autopilot_component in (0, source[1]):
            self.autopilot = source


def build_link(
    config: MavlinkConfig, clock: Callable[[], float]
) -> tuple[MavlinkEncoder, MavlinkParser]:
    """The encoder and parser of one configured link, sharing its signing state.

    ``clock`` gives Unix time in seconds (the signing timestamps start from it).
    Raises :class:`~dvlbridge.errors.ConfigError` for an unfit key file.
    """
    signing = None
    if config.signing_key_file:
        signing = Signing(load_key(Path(config.signing_key_file)), clock)
    encoder = MavlinkEncoder(config.system_id, config.component_id, signing)
    parser = MavlinkParser(
        config.target_system,
        autopilot_system=config.autopilot_sysid,
        autopilot_component=config.autopilot_compid,
        signing=signing,
    )
    return encoder, parser
