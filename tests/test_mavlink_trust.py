"""MAVLink input from the autopilot only: identification, rejection counters, signing with
pymavlink as the peer, replay protection and the key file."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from dvlbridge import config
from dvlbridge.errors import ConfigError
from dvlbridge.mavlink_out import MavlinkEncoder, MavlinkParser, build_link
from dvlbridge.signing import (
    EPOCH_UNIX_S,
    NEW_STREAM_WINDOW_TICKS,
    TICKS_PER_S,
    Signing,
    Verdict,
    key_file_problem,
    load_key,
    ticks,
)
from dvlbridge_lab.mavlink_fuzz import with_crc

KEY = bytes(range(32))
NOW = 1_765_000_000.0  # Unix seconds, December 2025


def sender(system: int = 1, component: int = 1, key: bytes | None = None, link: int = 0) -> Any:
    """A pymavlink peer; with ``key`` it signs, starting from the clock as the spec says."""
    mav = mavlink2.MAVLink(None, srcSystem=system, srcComponent=component)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.link_id = link
        mav.signing.timestamp = ticks(NOW)
        mav.signing.sign_outgoing = True
    return mav


def heartbeat(mav: Any, autopilot: int = mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA) -> bytes:
    msg = mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_SUBMARINE, autopilot, 0, 0, 4, 3)
    return bytes(msg.pack(mav))


def attitude(mav: Any, yaw: float = 1.0) -> bytes:
    return bytes(mavlink2.MAVLink_attitude_message(0, 0.1, -0.1, yaw, 0, 0, 0).pack(mav))


def yaws(parser: MavlinkParser, *frames: bytes) -> list[float]:
    return [a.attitude.yaw for frame in frames for a in parser.feed(frame)]


class Clock:
    def __init__(self, t: float = NOW) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


# -- identification ---------------------------------------------------------------------


def test_nothing_is_accepted_before_the_autopilot_is_identified() -> None:
    parser = MavlinkParser(target_system=1)
    autopilot, gcs = sender(1, 1), sender(255, 190)
    gcs_heartbeat = heartbeat(gcs, mavlink2.MAV_AUTOPILOT_INVALID)
    assert yaws(parser, attitude(autopilot), gcs_heartbeat) == []
    assert parser.autopilot is None
    assert parser.stats.rejected == {"no_autopilot": 1}
    assert parser.stats.ignored == 1  # the ground station's heartbeat: valid, of no use
    assert yaws(parser, heartbeat(autopilot), attitude(autopilot, 0.5)) == [0.5]
    assert parser.autopilot == (1, 1)


def test_only_the_identified_system_and_component_are_trusted() -> None:
    parser = MavlinkParser(target_system=1)
    autopilot, camera, other = sender(1, 1), sender(1, 100), sender(7, 1)
    frames = [
        heartbeat(other),  # another vehicle's autopilot: not target_system
        heartbeat(camera, mavlink2.MAV_AUTOPILOT_INVALID),  # a peripheral: not an autopilot
        heartbeat(autopilot),
        heartbeat(camera),  # a second "autopilot" on the vehicle: too late, and counted
        attitude(camera, 2.0),
        attitude(other, 3.0),
        attitude(autopilot, 0.25),
    ]
    assert yaws(parser, *frames) == [0.25]
    assert parser.autopilot == (1, 1)
    assert parser.stats.rejected == {"other_component": 2, "other_system": 1, "no_autopilot": 1}
    assert parser.stats.accepted == 1


def test_configured_autopilot_needs_no_heartbeat() -> None:
    parser = MavlinkParser(target_system=1, autopilot_system=3, autopilot_component=2)
    assert yaws(parser, attitude(sender(3, 1)), attitude(sender(3, 2), 0.5)) == [0.5]
    assert parser.stats.rejected == {"other_component": 1}


def test_configured_system_learns_its_component_from_a_heartbeat() -> None:
    parser = MavlinkParser(target_system=1, autopilot_system=3)
    frames = [heartbeat(sender(1, 1)), heartbeat(sender(3, 4)), attitude(sender(3, 4), 0.5)]
    assert yaws(parser, *frames) == [0.5]
    assert parser.autopilot == (3, 4)


def test_configured_component_of_the_target_system() -> None:
    parser = MavlinkParser(target_system=1, autopilot_component=2)
    frames = [heartbeat(sender(1, 1)), heartbeat(sender(1, 2)), attitude(sender(1, 2), 0.5)]
    assert yaws(parser, *frames) == [0.5]
    assert parser.autopilot == (1, 2)


def test_acted_on_messages_and_the_rest() -> None:
    parser = MavlinkParser(target_system=1)
    mav = sender()
    param = mavlink2.MAVLink_param_value_message(b"VISO_TYPE", 1.0, 2, 900, 5)
    sys_status = mavlink2.MAVLink_system_time_message(0, 0)
    nan = mavlink2.MAVLink_attitude_message(0, float("nan"), 0, 0, 0, 0, 0)
    data = heartbeat(mav) + param.pack(mav) + sys_status.pack(mav) + nan.pack(mav)
    got = parser.receive(data)
    assert [m.get_type() for m in got] == ["PARAM_VALUE"]
    assert parser.stats.ignored == 2  # its heartbeat and SYSTEM_TIME
    assert parser.stats.rejected == {"not_finite": 1}


def test_garbage_and_corrupt_frames_are_counted() -> None:
    parser = MavlinkParser(target_system=1)
    mav = sender()
    corrupt = bytearray(attitude(mav))
    corrupt[12] ^= 0xFF
    unknown = bytes([0xFD, 1, 0, 0, 0, 1, 1, 0x99, 0x99, 0x00, 0x00, 0x00, 0x00])
    data = heartbeat(mav) + b"noise" + bytes(corrupt) + unknown + attitude(mav, 0.5)
    assert yaws(parser, data[:7], data[7:40], data[40:]) == [0.5]
    assert parser.bad_frames == 2
    assert parser.stats.rejected == {"bad_frame": 2, "unknown_message": 1}


# -- signing ---------------------------------------------------------------------------------


def test_ticks_count_10_us_since_2015() -> None:
    assert ticks(EPOCH_UNIX_S) == 0
    assert ticks(EPOCH_UNIX_S + 1.5) == 150_000
    assert ticks(0.0) == 0  # a clock before 2015 (no RTC yet) does not go negative


def test_outgoing_timestamps_start_at_the_clock_and_always_increase() -> None:
    clock = Clock()
    signing = Signing(KEY, clock)
    first = signing.next_timestamp()
    assert first == ticks(NOW) + 1
    assert signing.next_timestamp() == first + 1  # the clock did not move
    clock.t -= 3600.0  # the clock steps back an hour
    assert signing.next_timestamp() == first + 2
    clock.t += 7200.0
    assert signing.next_timestamp() == ticks(clock.t)


def test_signed_output_is_accepted_by_pymavlink() -> None:
    encoder = MavlinkEncoder(1, 197, Signing(KEY, Clock()))
    frames = [encoder.heartbeat(active=True) for _ in range(3)]
    peer = mavlink2.MAVLink(None)
    peer.signing.secret_key = KEY
    peer.signing.timestamp = ticks(NOW)
    messages = [m for f in frames for m in peer.parse_buffer(f) or []]
    assert [m.get_type() for m in messages] == ["HEARTBEAT"] * 3
    assert all(m.get_signed() and m.get_link_id() == 0 for m in messages)
    assert peer.signing.goodsig_count == 3 and peer.signing.badsig_count == 0
    stamps = [int.from_bytes(f[-12:-6], "little") for f in frames]
    assert stamps[0] >= ticks(NOW) and stamps == sorted(set(stamps))
    stranger = mavlink2.MAVLink(None)
    stranger.robust_parsing = True
    stranger.signing.secret_key = bytes(32)
    assert all(m.get_type() == "BAD_DATA" for m in stranger.parse_buffer(frames[0]) or [])


def test_pymavlink_signed_input_is_accepted_and_the_rest_rejected() -> None:
    parser = MavlinkParser(target_system=1, signing=Signing(KEY, Clock()))
    genuine = sender(key=KEY)
    unsigned = sender()
    wrong_key = sender(key=bytes(32))
    frames = [
        heartbeat(unsigned),  # cannot identify the autopilot
        attitude(genuine, 9.0),  # signed, but the autopilot is not identified yet
        heartbeat(genuine),
        attitude(unsigned, 2.0),
        attitude(wrong_key, 3.0),
        attitude(genuine, 0.5),
    ]
    assert yaws(parser, *frames) == [0.5]
    assert parser.stats.rejected == {"unsigned": 2, "bad_signature": 1, "no_autopilot": 1}


def test_a_replayed_or_altered_packet_is_rejected() -> None:
    parser = MavlinkParser(target_system=1, signing=Signing(KEY, Clock()))
    genuine = sender(key=KEY)
    hb, first, second = heartbeat(genuine), attitude(genuine, 0.5), attitude(genuine, 0.75)
    altered = bytearray(second)
    altered[16] ^= 0x40  # the yaw, with the CRC made right: the signature is not
    assert yaws(parser, hb, first, first, second, hb, with_crc(bytes(altered))) == [0.5, 0.75]
    assert parser.stats.rejected == {"replayed": 2, "bad_signature": 1}


def test_replay_window_for_a_new_stream() -> None:
    signing = Signing(KEY, Clock())
    parser = MavlinkParser(1, autopilot_system=1, autopilot_component=1, signing=signing)
    old = sender(key=KEY)
    old.signing.timestamp = ticks(NOW) - NEW_STREAM_WINDOW_TICKS - TICKS_PER_S
    recent = sender(key=KEY, link=1)
    recent.signing.timestamp = ticks(NOW) - NEW_STREAM_WINDOW_TICKS + TICKS_PER_S
    assert yaws(parser, attitude(old, 0.125), attitude(recent, 0.25)) == [0.25]
    assert parser.stats.rejected == {"stale_stream": 1}


def test_streams_are_per_system_component_and_link() -> None:
    signing = Signing(KEY, Clock())
    a, b = sender(key=KEY, link=0), sender(key=KEY, link=1)
    b.signing.timestamp = a.signing.timestamp  # the same timestamps on another link
    for mav in (a, b):
        frame = attitude(mav)
        assert signing.verify(frame, 1, 1) is Verdict.ACCEPTED
        assert signing.verify(frame, 1, 1) is Verdict.REPLAYED


def test_a_forged_future_timestamp_cannot_lock_the_stream_out() -> None:
    """A packet with a wrong signature must not advance its stream (pymavlink's check does)."""
    signing = Signing(KEY, Clock())
    forger = sender(key=bytes(32))
    forger.signing.timestamp = (1 << 48) - 10
    assert signing.verify(attitude(forger), 1, 1) is Verdict.BAD_SIGNATURE
    assert signing.verify(attitude(sender(key=KEY)), 1, 1) is Verdict.ACCEPTED


def test_accepted_timestamps_move_the_local_one_forward() -> None:
    signing = Signing(KEY, Clock())
    ahead = sender(key=KEY)
    ahead.signing.timestamp = ticks(NOW) + 500 * TICKS_PER_S  # the autopilot's clock is ahead
    assert signing.verify(attitude(ahead), 1, 1) is Verdict.ACCEPTED
    assert signing.next_timestamp() > ticks(NOW) + 500 * TICKS_PER_S


# -- the key file ------------------------------------------------------------------------------


def key_file(tmp_path: Path, data: bytes = KEY, mode: int = 0o600) -> Path:
    path = tmp_path / "signing.key"
    path.write_bytes(data)
    path.chmod(mode)
    return path


def test_key_file_must_be_private_and_32_bytes(tmp_path: Path) -> None:
    assert load_key(key_file(tmp_path)) == KEY
    assert key_file_problem(key_file(tmp_path, mode=0o400)) is None
    for mode in (0o640, 0o604, 0o660):
        problem = key_file_problem(key_file(tmp_path, mode=mode))
        assert problem is not None and "group or others" in problem
    for data in (KEY[:31], KEY + b"\n", KEY.hex().encode()):
        problem = key_file_problem(key_file(tmp_path, data=data))
        assert problem is not None and "exactly 32 raw bytes" in problem
    assert "No such file" in str(key_file_problem(tmp_path / "missing"))
    assert "not a regular file" in str(key_file_problem(tmp_path))
    with pytest.raises(ConfigError, match="signing_key_file"):
        load_key(key_file(tmp_path, mode=0o644))


def test_config_refuses_an_unfit_key_file(tmp_path: Path) -> None:
    path = key_file(tmp_path, mode=0o644)
    env = {"DVLBRIDGE_MAVLINK_SIGNING_KEY_FILE": str(path)}
    with pytest.raises(ConfigError) as info:
        config.load({"port": "/dev/x"}, env=env)
    assert len(info.value.problems) == 1 and "0644" in info.value.problems[0]
    path.chmod(0o600)
    loaded = config.load({"port": "/dev/x"}, env=env)
    encoder, parser = build_link(loaded.mavlink, Clock())
    assert parser.signing is not None and parser.signing.key == KEY
    frame = encoder.heartbeat(active=True)
    assert parser.signing.verify(frame, 1, 197) is Verdict.ACCEPTED  # one shared state


def test_daemon_exits_2_on_a_readable_key_file(tmp_path: Path) -> None:
    path = key_file(tmp_path, mode=0o644)
    proc = subprocess.run(
        [sys.executable, "-m", "dvlbridge.cli", "--port", "/dev/null"],
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
        env={"PATH": os.environ["PATH"], "DVLBRIDGE_MAVLINK_SIGNING_KEY_FILE": str(path)},
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert "mavlink.signing_key_file" in proc.stderr and "group or others" in proc.stderr
