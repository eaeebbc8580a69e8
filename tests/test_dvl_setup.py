"""The DVL command interface: the simulator's interpreter, the bridge's configurator between
them, the simulator's transformed coordinates and the instrument -> earth rotation."""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import pytest

from dvlbridge.dvl_setup import (
    BREAK_SETTLE_S,
    DEFAULT_COMMANDS,
    DvlSetup,
    Outcome,
    Send,
    trdi_clock,
)
from dvlbridge.frames import BAD_VELOCITY, CoordinateSystem, Ensemble
from dvlbridge.geometry import rdi_earth_rotation, rotation_rpy_deg
from dvlbridge.pd0 import decode_all, encode
from dvlbridge.snapir import load_trajectory
from firmware_sim.commands import COORDINATE_BITS, CommandInterpreter, Settings
from firmware_sim.synth import (
    JANUS_MOUNTING_DEG,
    START_TIME,
    beam_matrix,
    in_coordinates,
    make_ensemble,
)

#: NED -> ENU.
NED_TO_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def interpreter(
    clock: FakeClock, system: CoordinateSystem = CoordinateSystem.EARTH, janus: bool = True
) -> CommandInterpreter:
    settings = Settings(coord_transform=COORDINATE_BITS[system])
    return CommandInterpreter(settings, clock, START_TIME, transformed_ok=janus)


# -- the simulator's interpreter ------------------------------------------------------------


def test_soft_break_stops_pinging_with_banner_and_prompt_even_split() -> None:
    dvl = interpreter(FakeClock())
    assert dvl.pinging
    assert dvl.feed(b"EX00000\r") == b""  # while pinging, commands are not taken
    assert dvl.feed(b"xx=") == b"" and dvl.feed(b"=") == b""
    reply = dvl.feed(b"=")
    assert not dvl.pinging and reply.endswith(b"\r\n>") and b"command mode" in reply
    assert dvl.breaks == 1 and dvl.commands == 0


def test_commands_are_echoed_and_prompted_errors_answered_with_err() -> None:
    dvl = interpreter(FakeClock())
    dvl.feed(b"===")
    assert dvl.feed(b"ex00000\r") == b"ex00000\r\n>"
    assert dvl.settings.coordinates is CoordinateSystem.BEAM
    assert dvl.feed(b"BP001\r\nTE00:00:02.50\rTP00:00.10\n") == (
        b"BP001\r\n>TE00:00:02.50\r\n>TP00:00.10\r\n>"
    )
    assert dvl.settings.bottom_pings == 1
    assert dvl.settings.time_per_ensemble_s == 2.5 and dvl.settings.time_between_pings_s == 0.1
    for bad in (b"XX1", b"EX2", b"EX0000", b"BP-1", b"TE1:2:3", b"TS26/13/01,00:00:00", b"CS1"):
        reply = dvl.feed(bad + b"\r")
        lines = reply.split(b"\r\n")
        assert lines[0] == bad and lines[1].startswith(b"ERR ") and lines[2] == b">", reply
    assert dvl.errors == 7 and dvl.commands == 11
    assert dvl.feed(b"\r") == b"\r\n>"  # an empty line: just the prompt


def test_transformed_coordinates_are_refused_by_a_head_that_cannot_make_them() -> None:
    dvl = interpreter(FakeClock(), CoordinateSystem.BEAM, janus=False)
    dvl.feed(b"===")
    assert b"ERR" in dvl.feed(b"EX11110\r")
    assert dvl.settings.coordinates is CoordinateSystem.BEAM
    assert b"ERR" not in dvl.feed(b"EX00000\r")


def test_clock_set_by_ts_runs_on_the_injected_clock_and_cr_restores_settings() -> None:
    clock = FakeClock()
    dvl = interpreter(clock)
    clock.now = 12.344
    assert dvl.rtc() == START_TIME + timedelta(seconds=12.34)
    dvl.feed(b"===EX00000\rTS26/12/16,14:05:09\r")
    clock.now = 13.5
    assert dvl.rtc() == datetime(2026, 12, 16, 14, 5, 10, 160_000, tzinfo=UTC)
    dvl.feed(b"CR1\r")
    assert dvl.settings == dvl.defaults
    assert dvl.feed(b"CS\r") == b"CS\r\n" and dvl.pinging  # echo, no prompt: pinging


# -- the configurator against the interpreter ---------------------------------------------


def converse(
    setup: DvlSetup, dvl: CommandInterpreter, clock: FakeClock, *, answer: bool = True
) -> list[Send]:
    """Run the configurator against the simulated DVL, 0.1 s per exchange."""
    sent: list[Send] = []
    for _ in range(200):
        if setup.done:
            break
        out = setup.outgoing()
        sent += out
        clock.now += 0.1
        reply = b"".join(dvl.feed(s.data) for s in out) if answer else b""
        setup.receive(reply, clock.now)
        setup.poll(clock.now)
    assert setup.done
    return sent


def test_default_set_configures_the_simulated_dvl() -> None:
    clock = FakeClock()
    dvl = interpreter(clock)
    vehicle = datetime(2026, 12, 16, 14, 0, 0, tzinfo=UTC)
    setup = DvlSetup(DEFAULT_COMMANDS, vehicle, clock.now)
    sent = converse(setup, dvl, clock)
    assert [r.outcome for r in setup.results] == [Outcome.OK] * len(DEFAULT_COMMANDS)
    assert setup.failed is None
    assert sent[0] == Send(b"===", hard_break=True)
    assert all(s.data.endswith(b"\r") and not s.hard_break for s in sent[1:])
    ts = next(r.command for r in setup.results if r.command.startswith("TS"))
    # sent after 5 exchanges of 0.1 s: the vehicle clock then, in TRDI's form
    assert ts == "TS" + trdi_clock(vehicle + timedelta(seconds=0.5)) == "TS26/12/16,14:00:00"
    assert dvl.pinging and dvl.settings.coordinates is CoordinateSystem.BEAM
    assert dvl.settings.time_per_ensemble_s == 1.0 and dvl.breaks == 1
    assert abs((dvl.rtc() - vehicle).total_seconds()) < 1.0


def test_an_err_skips_the_rest_but_still_starts_pinging() -> None:
    clock = FakeClock()
    dvl = interpreter(clock)
    setup = DvlSetup(["===", "EX00000", "WX7", "BP001", "CS"], START_TIME, clock.now)
    converse(setup, dvl, clock)
    outcomes = [(r.command, r.outcome) for r in setup.results]
    assert outcomes == [
        ("===", Outcome.OK),
        ("EX00000", Outcome.OK),
        ("WX7", Outcome.ERROR),
        ("CS", Outcome.OK),
    ]
    assert setup.failed is not None and setup.failed.command == "WX7"
    assert "ERR" in setup.failed.response
    assert dvl.pinging and dvl.settings.bottom_pings == Settings().bottom_pings


def test_a_silent_dvl_times_out() -> None:
    clock = FakeClock()
    setup = DvlSetup(["===", "EX00000", "CS"], START_TIME, clock.now, timeout_s=1.0)
    converse(setup, interpreter(clock), clock, answer=False)
    assert [(r.command, r.outcome) for r in setup.results] == [
        ("===", Outcome.TIMEOUT),
        ("CS", Outcome.TIMEOUT),
    ]
    exact = DvlSetup(["===", "CS"], START_TIME, 10.0, timeout_s=1.0)
    assert exact.poll(10.99) == []
    (result,) = exact.poll(11.0)
    assert result.outcome is Outcome.TIMEOUT and result.elapsed_s == 1.0


def test_start_is_acknowledged_by_ensemble_bytes_without_an_echo() -> None:
    setup = DvlSetup(["CS"], START_TIME, 0.0)
    assert setup.outgoing() == [Send(b"CS\r")]
    assert setup.receive(b"\x00\x7f", 0.2) == []
    (result,) = setup.receive(b"\x7f\x12", 0.3)
    assert result.ok and setup.done


def test_the_break_is_answered_once_the_dvl_is_quiet_after_its_prompt() -> None:
    setup = DvlSetup(["===", "CS"], START_TIME, 0.0)
    assert setup.outgoing() == [Send(b"===", hard_break=True)]
    # a ">" after a CR that ends one read of binary data still in flight
    assert setup.receive(b"\x7f\x7f\x10\r>", 0.1) == []
    assert setup.receive(b"\x01\x02", 0.2) == [] and setup.poll(0.6) == []
    # the hard break's banner, then the soft break's within the settling time
    assert setup.receive(b"\r\nbanner\r\n>", 0.7) == [] and setup.poll(0.9) == []
    assert setup.receive(b"\r\nbanner\r\n>", 0.9) == [] and setup.poll(1.1) == []
    assert setup.outgoing() == []  # nothing sent into the second banner
    (result,) = setup.poll(1.0 + BREAK_SETTLE_S)
    assert result.ok and setup.outgoing() == [Send(b"CS\r")]


def test_command_lists_are_checked() -> None:
    for bad in ([], ["EX00000", ""], ["EX\r00000"], ["TS\u00e9"]):
        with pytest.raises(ValueError):
            DvlSetup(bad, START_TIME, 0.0)


# -- transformed coordinates ---------------------------------------------------------------


def test_rdi_earth_rotation_is_the_attitude_for_a_janus_head_mounted_beam_3_forward() -> None:
    """With the pitch its sensor records corrected to the gimbal pitch."""
    rng = np.random.default_rng(4)
    mounting = rotation_rpy_deg(*JANUS_MOUNTING_DEG)
    for _ in range(20):
        h, p, r = rng.uniform(0, 360), rng.uniform(-40, 40), rng.uniform(-40, 40)
        gimbal = math.degrees(math.atan(math.tan(math.radians(p)) * math.cos(math.radians(r))))
        expected = NED_TO_ENU @ rotation_rpy_deg(r, gimbal, h) @ mounting
        np.testing.assert_allclose(rdi_earth_rotation(h, p, r), expected, atol=1e-12)
    np.testing.assert_allclose(rdi_earth_rotation(90, 0, 0) @ [0, 1, 0], [1, 0, 0], atol=1e-12)


def janus_ensemble(v_body: np.ndarray, attitude_deg: tuple[float, float, float]) -> Ensemble:
    beams = beam_matrix("janus") @ v_body
    roll, pitch, yaw = (math.radians(a) for a in attitude_deg)
    return make_ensemble(1, 0.0, beams, (roll, pitch, yaw))


@pytest.mark.parametrize("system", list(CoordinateSystem))
def test_transformed_bottom_track_is_minus_the_vehicle_velocity(system: CoordinateSystem) -> None:
    v_body = np.array([1.2, -0.3, 0.1])
    attitude = (5.0, -3.0, 120.0)  # roll, pitch, yaw (deg)
    ensemble = janus_ensemble(v_body, attitude)
    bits = COORDINATE_BITS[system]
    out = decode_all(encode(in_coordinates(ensemble, bits)))[0][0]
    assert isinstance(out, Ensemble) and out.fixed.coord_transform == bits
    assert out.fixed.coordinates is system
    assert out.bottom_track is not None and ensemble.bottom_track is not None
    got = np.array(out.bottom_track.velocity_mm_s, dtype=float) / 1000.0
    if system is CoordinateSystem.BEAM:
        assert out.bottom_track == ensemble.bottom_track
        return
    mounting = rotation_rpy_deg(*JANUS_MOUNTING_DEG)
    v_inst = mounting.T @ v_body
    expected = {
        CoordinateSystem.INSTRUMENT: v_inst,
        CoordinateSystem.SHIP: rdi_earth_rotation(0.0, attitude[1], attitude[0]) @ v_inst,
        CoordinateSystem.EARTH: NED_TO_ENU @ rotation_rpy_deg(*attitude) @ v_body,
    }[system]
    # the bottom's velocity; beams quantized to 1 mm/s (x 1/(2 sin 20 deg) in X and Y), the
    # components rounded again
    np.testing.assert_allclose(got[:3], -expected, atol=0.0025)
    assert abs(got[3]) <= 0.001  # four consistent beams: no error velocity
    assert out.bottom_track.percent_good == (0, 0, 0, 100)
    assert out.bottom_track.range_cm == ensemble.bottom_track.range_cm


def test_one_bad_beam_is_a_three_beam_solution_two_make_every_component_bad() -> None:
    v_body = np.array([0.8, 0.2, 0.0])
    bits = COORDINATE_BITS[CoordinateSystem.EARTH]
    full = in_coordinates(janus_ensemble(v_body, (0.0, 0.0, 30.0)), bits).bottom_track
    assert full is not None
    for missing, expect_bad in (([1], [3]), ([0, 2], [0, 1, 2, 3]), ([0, 1, 3], [0, 1, 2, 3])):
        beams = beam_matrix("janus") @ v_body
        beams[missing] = np.nan
        ensemble = make_ensemble(1, 0.0, beams, (0.0, 0.0, math.radians(30.0)))
        bt = in_coordinates(ensemble, bits).bottom_track
        assert bt is not None
        bad = [i for i, v in enumerate(bt.velocity_mm_s) if v == BAD_VELOCITY]
        assert bad == expect_bad, missing
        if len(missing) == 1:
            np.testing.assert_allclose(bt.velocity_mm_s[:3], full.velocity_mm_s[:3], atol=2)
            assert bt.percent_good == (100, 0, 0, 0)
        else:
            assert bt.percent_good == (0, 0, 100, 0)
    beams = beam_matrix("janus") @ v_body
    beams[2] = np.nan
    one_bad = make_ensemble(1, 0.0, beams, (0.0, 0.0, 0.0))
    no_three_beam = in_coordinates(one_bad, bits & ~0b10).bottom_track  # 3-beam not allowed
    assert no_three_beam is not None and set(no_three_beam.velocity_mm_s) == {BAD_VELOCITY}


def test_simulator_streams_the_coordinates_it_was_started_in(tmp_path: Path) -> None:
    out = tmp_path / "inst.pd0"
    args = ["--trajectory", "3", "--layout", "janus", "--coordinates", "instrument"]
    run = subprocess.run(
        [sys.executable, "-m", "firmware_sim", *args, "--count", "20", "--output", str(out)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert run.returncode == 0, run.stderr
    ensembles = [e for e in decode_all(out.read_bytes())[0] if isinstance(e, Ensemble)]
    assert len(ensembles) == 20
    trajectory = load_trajectory(3)
    mounting = rotation_rpy_deg(*JANUS_MOUNTING_DEG)
    for k, e in enumerate(ensembles):
        assert e.fixed.coord_transform == COORDINATE_BITS[CoordinateSystem.INSTRUMENT]
        assert e.bottom_track is not None
        xyz = np.array(e.bottom_track.velocity_mm_s[:3]) / 1000.0
        # beam noise and bias of 1 mm/s each through the transform, and PD0's 1 mm/s
        np.testing.assert_allclose(xyz, -(mounting.T @ trajectory.velocity[k]), atol=0.01)


def read_until(sock: socket.socket, marker: bytes, got: bytearray, seconds: float = 20.0) -> None:
    deadline = time.monotonic() + seconds
    while marker not in got:
        assert time.monotonic() < deadline, bytes(got[-200:])
        got += sock.recv(65_536)


def test_tcp_clients_talk_to_the_command_interface() -> None:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    args = ["--layout", "janus", "--tcp", f"127.0.0.1:{port}", "--loop", "--speed", "20"]
    sim = subprocess.Popen(
        [sys.executable, "-m", "firmware_sim", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                sock = socket.create_connection(("127.0.0.1", port), timeout=5)
                break
            except OSError:
                assert time.monotonic() < deadline and sim.poll() is None
                time.sleep(0.05)
        with sock:
            got = bytearray()
            read_until(sock, b"\x7f\x7f", got)  # pinging
            sock.sendall(b"===")
            read_until(sock, b"command mode\r\n>", got)
            got.clear()
            sock.sendall(b"EX11110\rXY\r")
            read_until(sock, b"XY\r\nERR", got)
            assert got.startswith(b"EX11110\r\n>XY\r\nERR ")
            got.clear()
            sock.sendall(b"CS\r")
            while len([e for e in decode_all(bytes(got))[0] if isinstance(e, Ensemble)]) < 3:
                got += sock.recv(65_536)
    finally:
        sim.terminate()
        sim.wait(10)
    assert got.startswith(b"CS\r\n\x7f\x7f")
    ensembles = [e for e in decode_all(bytes(got))[0] if isinstance(e, Ensemble)]
    assert {e.fixed.coordinates for e in ensembles} == {CoordinateSystem.EARTH}
