"""MAVLink 2 encoding of estimates, checked by parsing with an independent pymavlink parser."""

from __future__ import annotations

import math
from datetime import UTC, datetime
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from dvlbridge.mavlink_out import (
    MSG_ID_ATTITUDE,
    MavlinkEncoder,
    MavlinkParser,
    confidence,
    odometry_velocity_covariance,
    quaternion,
)
from dvlbridge.velocity import Attitude, BodyVelocity, VelocityEstimate, to_ned


def body(
    v: tuple[float, float, float], sigma: float = 0.01, altitude: float | None = 9.5
) -> BodyVelocity:
    return BodyVelocity(
        ensemble_number=1,
        time=datetime(2022, 6, 8, tzinfo=UTC),
        velocity=np.array(v),
        covariance=np.diag([sigma**2, 2 * sigma**2, 3 * sigma**2]) + 1e-6,
        beams=np.zeros(4),
        stage="measured",
        n_valid=4,
        beam_sigma=sigma,
        altitude_m=altitude,
        dvl_attitude=Attitude(0.0, 0.0, 0.0, "dvl"),
    )


def estimate(usec: int = 1_000_000, yaw: float = 0.3, sigma: float = 0.01) -> VelocityEstimate:
    return to_ned(body((1.0, 0.2, -0.1), sigma), Attitude(0.05, -0.02, yaw, "autopilot"), usec)


def parse(data: bytes) -> list[Any]:
    return list(mavlink2.MAVLink(None).parse_buffer(data) or [])


def one(data: bytes | None) -> Any:
    assert data is not None
    assert data[0] == 0xFD  # MAVLink 2 start byte
    (msg,) = parse(data)
    return msg


def test_vision_speed_estimate_fields() -> None:
    enc = MavlinkEncoder(3, 197)
    est = estimate(usec=1_712_345_678_901_234)
    msg = one(enc.vision_speed_estimate(est, reset_counter=258))
    assert msg.get_type() == "VISION_SPEED_ESTIMATE"
    assert (msg.get_srcSystem(), msg.get_srcComponent()) == (3, 197)
    assert msg.usec == 1_712_345_678_901_234
    np.testing.assert_allclose([msg.x, msg.y, msg.z], est.velocity_ned, rtol=1e-6)
    np.testing.assert_allclose(msg.covariance, est.covariance_ned.reshape(9), rtol=1e-6)
    assert msg.reset_counter == 2  # wraps at 256


def test_sequence_numbers_increase() -> None:
    enc = MavlinkEncoder(1, 197)
    seqs = [one(enc.heartbeat(active=True)).get_seq() for _ in range(3)]
    assert seqs == [0, 1, 2]


def test_heartbeat_identity_and_state() -> None:
    enc = MavlinkEncoder(1, 197)
    hb = one(enc.heartbeat(active=True))
    assert hb.type == mavlink2.MAV_TYPE_ONBOARD_CONTROLLER
    assert hb.autopilot == mavlink2.MAV_AUTOPILOT_INVALID
    assert hb.system_status == mavlink2.MAV_STATE_ACTIVE
    assert one(enc.heartbeat(active=False)).system_status == mavlink2.MAV_STATE_STANDBY


def test_statustext_and_interval_request() -> None:
    enc = MavlinkEncoder(1, 197)
    st = one(enc.statustext(mavlink2.MAV_SEVERITY_WARNING, "DVL: no velocity " + "x" * 80))
    assert st.severity == mavlink2.MAV_SEVERITY_WARNING
    assert st.text.startswith("DVL: no velocity") and len(st.text) == 50
    cmd = one(enc.request_interval(1, 1, MSG_ID_ATTITUDE, 20.0))
    assert cmd.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL
    assert (cmd.target_system, cmd.target_component) == (1, 1)
    assert cmd.param1 == MSG_ID_ATTITUDE and cmd.param2 == pytest.approx(50_000)


def test_vision_position_delta_needs_a_predecessor() -> None:
    enc = MavlinkEncoder(1, 197)
    assert enc.vision_position_delta(estimate(1_000_000, yaw=math.pi - 0.01)) is None
    msg = one(enc.vision_position_delta(estimate(1_500_000, yaw=-math.pi + 0.01)))
    assert msg.time_delta_usec == 500_000
    np.testing.assert_allclose(msg.position_delta, [0.5, 0.1, -0.05], rtol=1e-6)
    assert msg.angle_delta[2] == pytest.approx(0.02, abs=1e-6)  # wrapped through +-pi
    assert 0 < msg.confidence < 100
    enc.forget()
    assert enc.vision_position_delta(estimate(2_000_000)) is None
    assert enc.vision_position_delta(estimate(9_000_000)) is None  # 7 s gap: no delta


def test_confidence_falls_with_sigma() -> None:
    assert confidence(estimate(sigma=0.001)) > confidence(estimate(sigma=0.02)) > 0
    assert confidence(estimate(sigma=1.0)) == 0.0


def test_odometry_body_velocity_and_covariance_layout() -> None:
    enc = MavlinkEncoder(1, 197)
    est = estimate()
    msg = one(enc.odometry(est, reset_counter=4))
    assert (msg.frame_id, msg.child_frame_id) == (
        mavlink2.MAV_FRAME_LOCAL_FRD,
        mavlink2.MAV_FRAME_BODY_FRD,
    )
    np.testing.assert_allclose([msg.vx, msg.vy, msg.vz], [1.0, 0.2, -0.1], rtol=1e-6)
    assert math.isnan(msg.x) and math.isnan(msg.pose_covariance[0])
    c = est.body.covariance
    for index, (i, j) in {
        0: (0, 0),
        1: (0, 1),
        2: (0, 2),
        6: (1, 1),
        7: (1, 2),
        11: (2, 2),
    }.items():
        assert msg.velocity_covariance[index] == pytest.approx(c[i, j], rel=1e-6)
    assert math.isnan(msg.velocity_covariance[15])  # roll-rate variance unknown
    assert msg.reset_counter == 4
    np.testing.assert_allclose(msg.q, quaternion(est.attitude), rtol=1e-6)


def test_quaternion_matches_rotation() -> None:
    w, x, y, z = quaternion(Attitude(0.1, -0.2, 2.5, "dvl"))
    r = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    np.testing.assert_allclose(r, Attitude(0.1, -0.2, 2.5, "dvl").matrix(), atol=1e-12)


def test_distance_sensor_from_bottom_range() -> None:
    enc = MavlinkEncoder(1, 197)
    msg = one(enc.distance_sensor(estimate(), time_boot_ms=1234))
    assert msg.current_distance == 950
    assert msg.orientation == mavlink2.MAV_SENSOR_ROTATION_PITCH_270
    no_range = to_ned(body((1.0, 0.0, 0.0), altitude=None), Attitude(0, 0, 0, "dvl"), 1)
    assert enc.distance_sensor(no_range, 1) is None


def test_odometry_covariance_triangle_size() -> None:
    assert len(odometry_velocity_covariance(np.eye(3))) == 21


def test_parser_keeps_target_attitude_only_and_counts_garbage() -> None:
    autopilot = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    other = mavlink2.MAVLink(None, srcSystem=2, srcComponent=1)
    att = mavlink2.MAVLink_attitude_message(10, 0.1, -0.2, 1.5, 0, 0, 0)
    hb = mavlink2.MAVLink_heartbeat_message(12, 3, 0, 0, 4, 3)
    parser = MavlinkParser(target_system=1)
    corrupt = bytearray(att.pack(autopilot))
    corrupt[12] ^= 0xFF
    data = att.pack(other) + hb.pack(autopilot) + b"garbage" + bytes(corrupt) + att.pack(autopilot)
    got = parser.feed(data[:-7]) + parser.feed(data[-7:])  # split inside the last frame
    assert len(got) == 1
    assert got[0].attitude.roll == pytest.approx(0.1) and got[0].attitude.source == "autopilot"
    assert parser.bad_frames == 2
