"""MAVLink 2 encoding of estimates, checked by parsing with an independent pymavlink parser."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from support.estimates import body, estimate

from dvlbridge.autopilot.covariance import ardupilot_velocity_error
from dvlbridge.mavlink_out import (
    MSG_ID_ATTITUDE,
    MavlinkEncoder,
    MavlinkParser,
    confidence,
    odometry_velocity_covariance,
    quaternion,
    sigma_quality,
)
from dvlbridge.velocity import Attitude, to_ned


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


def test_odometry_quality_from_sigma_and_invalid_when_untrustworthy() -> None:
    enc = MavlinkEncoder(1, 197)
    good = one(enc.odometry(estimate(sigma=0.002), 0))
    poor = one(enc.odometry(estimate(sigma=0.04), 0))
    assert 1 <= poor.quality < good.quality <= 100
    assert good.quality == sigma_quality(estimate(sigma=0.002).sigma)
    assert one(enc.odometry(estimate(sigma=1.0), 0)).quality == -1
    assert sigma_quality(math.nan) == -1


def test_odometry_time_in_the_autopilots_clock_when_given() -> None:
    enc = MavlinkEncoder(1, 197)
    assert one(enc.odometry(estimate(usec=5), 0)).time_usec == 5
    assert one(enc.odometry(estimate(usec=5), 0, time_usec=77)).time_usec == 77


def test_autopilot_messages_round_trip() -> None:
    enc = MavlinkEncoder(1, 197)
    read = one(enc.param_request_read(1, 1, "EK3_SRC1_POSXY"))
    assert (read.param_id, read.param_index, read.target_system) == ("EK3_SRC1_POSXY", -1, 1)
    origin = one(enc.set_gps_global_origin(1, 328201000, 349551000, -12500, 7))
    assert (origin.latitude, origin.longitude, origin.altitude) == (328201000, 349551000, -12500)
    sync = one(enc.timesync(0, 123))
    assert (sync.tc1, sync.ts1) == (0, 123)
    named = one(enc.named_value_float(1000, "DVL_SIGH", 0.25))
    assert (named.name, named.value) == ("DVL_SIGH", 0.25)
    assert one(enc.named_value_int(1000, "DVL_BEAMS", 3)).value == 3
    with pytest.raises(ValueError, match="longer than 10"):
        enc.named_value_float(0, "ELEVEN_CHARS", 1.0)


def test_vision_speed_covariance_is_what_ardupilot_master_reads() -> None:
    """Row-major 3x3 NED variances (m^2/s^2): ArduPilot's velocity error is the root of the
    diagonal's sum, sqrt(3) times the bridge's per-axis RMS sigma."""
    est = estimate(sigma=0.01)
    msg = one(MavlinkEncoder(1, 197).vision_speed_estimate(est, 0))
    c = est.covariance_ned
    assert msg.covariance[0] == pytest.approx(c[0, 0]) and msg.covariance[4] == pytest.approx(
        c[1, 1]
    )
    assert msg.covariance[8] == pytest.approx(c[2, 2]) and msg.covariance[1] == pytest.approx(
        c[0, 1]
    )
    assert msg.covariance[3] == pytest.approx(c[1, 0]) and msg.covariance[5] == pytest.approx(
        c[1, 2]
    )
    error = ardupilot_velocity_error(msg.covariance)
    assert error == pytest.approx(math.sqrt(3.0) * est.sigma, rel=1e-5)
    assert ardupilot_velocity_error([math.nan] + [0.0] * 8) is None


def test_the_parser_keeps_the_autopilots_heartbeat_type() -> None:
    parser = MavlinkParser(1)
    ardupilot = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    companion = mavlink2.MAVLink(None, srcSystem=1, srcComponent=190)
    beat = mavlink2.MAVLink_heartbeat_message(
        mavlink2.MAV_TYPE_SUBMARINE, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0, 3
    )
    other = mavlink2.MAVLink_heartbeat_message(
        mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_PX4, 0, 0, 0, 3
    )
    parser.receive(beat.pack(ardupilot))
    parser.receive(other.pack(companion))  # a later one does not change the autopilot
    assert parser.autopilot == (1, 1)
    assert parser.autopilot_type == mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA
