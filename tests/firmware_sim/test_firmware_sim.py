"""The firmware simulator: what it synthesizes, its faults, and its pty, TCP and file outputs."""

from __future__ import annotations

import itertools
import math
import os
import signal
import socket
import subprocess
import sys
import termios
import time
from collections.abc import Iterator
from datetime import timedelta
from pathlib import Path

import numpy as np
import pytest
import serial
from support.sim_log import log_events

from dvlbridge.frames import BAD_VELOCITY, CoordinateSystem, Ensemble
from dvlbridge.geometry import BeamGeometry, rotation_rpy_deg
from dvlbridge.pd0 import Pd0Decoder, checksum, decode_all, encode
from dvlbridge.snapir import load_trajectory
from firmware_sim import cli
from firmware_sim.faults import (
    RANDOM_DROP_PAIRS,
    Corruptor,
    Dropouts,
    DropSpec,
    FaultKind,
    Window,
    flip_bytes,
)
from firmware_sim.synth import (
    JANUS_MOUNTING_DEG,
    START_TIME,
    Generators,
    Sample,
    stream,
)

ENSEMBLE_BYTES = 237  # header 14 + fixed 59 + variable 65 + velocity 10 + BT 85 + 4
SLANT_CM = round(1000 / math.cos(math.radians(20)))


def run_sim(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "firmware_sim", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


def start_sim(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "firmware_sim", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def expected_samples(trajectory: int, seed: int, count: int | None = None) -> list[Sample]:
    """What the simulator sends for these arguments (no dropouts), computed in-process."""
    rngs = Generators.from_seed(seed)
    samples = stream(load_trajectory(trajectory), rngs.beams, dropouts=Dropouts())
    return list(itertools.islice(samples, count))


def decoded(path: Path) -> list[Ensemble]:
    events, _ = decode_all(path.read_bytes())
    return [e for e in events if isinstance(e, Ensemble)]


def beams_of(e: Ensemble) -> np.ndarray:
    assert e.bottom_track is not None
    return e.bottom_track.velocity_m_s()


def read_ensembles(port: serial.Serial, want: int, seconds: float) -> tuple[list[int], bool]:
    """Read until ``want`` ensembles, a hang-up (True) or the time limit."""
    decoder = Pd0Decoder()
    got: list[int] = []
    deadline = time.monotonic() + seconds
    while len(got) < want and time.monotonic() < deadline:
        try:
            # small reads: pyserial drops what it has gathered if the port hangs up mid-read
            data = port.read(max(1, port.in_waiting))
        except serial.SerialException:
            return got, True
        decoder.feed(data)
        got += [e.variable.ensemble_number for e in decoder.events() if isinstance(e, Ensemble)]
    return got, False


# -- synthesis -------------------------------------------------------------------


@pytest.fixture(scope="module")
def trajectory_3(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[Ensemble], list[Sample]]:
    out = tmp_path_factory.mktemp("sim") / "t3.pd0"
    run = run_sim("--trajectory", "3", "--seed", "7", "--output", str(out))
    assert run.returncode == 0, run.stderr
    assert run.stdout == ""
    return decoded(out), expected_samples(3, 7)


def test_output_decodes_to_exactly_the_synthesized_ensembles(
    trajectory_3: tuple[list[Ensemble], list[Sample]],
) -> None:
    got, samples = trajectory_3
    assert len(got) == len(samples) == 400
    assert got == [s.ensemble for s in samples]
    for e, s in zip(got, samples, strict=True):
        assert e.bottom_track is not None
        beams = e.bottom_track.velocity_m_s()
        np.testing.assert_array_equal(np.isnan(beams), np.isnan(s.beams))
        # PD0 carries whole mm/s: the synthesized value rounded, nothing else
        np.testing.assert_allclose(beams, np.round(s.beams * 1000) / 1000, atol=1e-12)


def test_decoded_beams_give_back_the_recorded_velocity(
    trajectory_3: tuple[list[Ensemble], list[Sample]],
) -> None:
    got, _ = trajectory_3
    recorded = load_trajectory(3).velocity
    g = BeamGeometry.create("paper", 20.0)
    solved = np.array([g.least_squares(beams_of(e)) for e in got])
    err = solved - recorded
    # noise 1 mm/s per beam, bias 1 mm/s per beam (all along z: 1/cos 20 = 1.06 mm/s), 1 mm/s steps
    assert np.sqrt(np.mean(err[:, :2] ** 2, axis=0)).max() < 0.003
    assert np.abs(err[:, :2].mean(axis=0)).max() < 0.0005
    assert err[:, 2].mean() == pytest.approx(0.001 / math.cos(math.radians(20)), abs=0.0003)


def test_ensemble_fields_as_a_navigator_sends_them(
    trajectory_3: tuple[list[Ensemble], list[Sample]],
) -> None:
    got, _ = trajectory_3
    t = load_trajectory(3)
    for k, e in enumerate(got):
        f, v, bt = e.fixed, e.variable, e.bottom_track
        assert bt is not None and e.velocity is not None
        assert f.n_beams == 4 and f.n_cells == 1 and f.beam_angle_byte == 20
        assert f.beam_angle_deg == 20.0 and (f.system_config >> 8) & 0x03 == 0b01
        assert f.coordinates is CoordinateSystem.BEAM and f.serial_number > 0
        assert v.ensemble_number == k + 1
        assert v.time == START_TIME + timedelta(seconds=round(float(t.time[k]), 2))
        assert v.heading_deg == pytest.approx(math.degrees(t.yaw[k]) % 360, abs=0.006)
        assert v.pitch_deg == pytest.approx(math.degrees(t.pitch[k]), abs=0.006)
        assert v.roll_deg == pytest.approx(math.degrees(t.roll[k]), abs=0.006)
        assert bt.range_cm == (SLANT_CM,) * 4 and bt.percent_good == (100,) * 4
        assert (e.velocity.mm_s() == BAD_VELOCITY).all()


def test_janus_layout_gives_back_the_body_velocity(tmp_path: Path) -> None:
    out = tmp_path / "janus.pd0"
    assert run_sim("--layout", "janus", "--trajectory", "12", "--output", str(out)).returncode == 0
    g = BeamGeometry.create("janus", 20.0, convex=True)
    mounting = rotation_rpy_deg(*JANUS_MOUNTING_DEG)
    ensembles = decoded(out)
    body = np.array([mounting @ g.least_squares(beams_of(e)) for e in ensembles])
    err = body - load_trajectory(12).velocity
    assert np.sqrt(np.mean(err**2, axis=0)).max() < 0.003
    # the paper's geometry on the same bytes would be wrong by far more
    paper = BeamGeometry.create("paper", 20.0)
    wrong = np.array([paper.least_squares(beams_of(e)) for e in ensembles])
    assert np.sqrt(np.mean((wrong - load_trajectory(12).velocity) ** 2)) > 0.1


def test_loop_keeps_numbers_and_clock_increasing(tmp_path: Path) -> None:
    out = tmp_path / "loop.pd0"
    args = ["--trajectory", "1", "--loop", "--count", "850", "--output", str(out)]
    assert run_sim(*args).returncode == 0
    got = decoded(out)
    assert [e.variable.ensemble_number for e in got] == list(range(1, 851))
    times = [e.variable.time for e in got]
    assert all(b > a for a, b in itertools.pairwise(times))
    # each pass draws fresh noise
    first, second = got[0].bottom_track, got[400].bottom_track
    assert first is not None and second is not None
    assert first.velocity_mm_s != second.velocity_mm_s
    assert (times[400] - times[0]).total_seconds() == pytest.approx(401.0, abs=0.02)


# -- dropouts ----------------------------------------------------------------------


def test_drop_silences_the_named_beams_in_their_windows(tmp_path: Path) -> None:
    out = tmp_path / "drop.pd0"
    args = ["--trajectory", "2", "--drop", "1,2@100:30", "--drop", "3@200:5"]
    assert run_sim(*args, "--loop", "--count", "800", "--output", str(out)).returncode == 0
    got = decoded(out)
    assert len(got) == 800
    t = load_trajectory(2).time
    for k, e in enumerate(got):
        assert e.bottom_track is not None
        tt = t[k % 400]
        expected = (100 <= tt < 130, 100 <= tt < 130, 200 <= tt < 205, False)
        assert e.bt_valid == tuple(not x for x in expected), (k, tt)
        for i in np.flatnonzero(expected):
            assert e.bottom_track.velocity_mm_s[i] == BAD_VELOCITY
            assert e.bottom_track.percent_good[i] == 0 and e.bottom_track.range_cm[i] == 0
    assert sum(bool(np.isnan(beams_of(e))[0]) for e in got) == 2 * 30


def test_drop_random_makes_two_beam_dropouts_of_a_few_seconds(tmp_path: Path) -> None:
    out = tmp_path / "random.pd0"
    run = run_sim("--trajectory", "5", "--seed", "3", "--drop-random", "0.05", "--output", str(out))
    assert run.returncode == 0
    missing = [tuple(bool(x) for x in np.isnan(beams_of(e))) for e in decoded(out)]
    runs: list[tuple[tuple[bool, ...], int]] = []
    for m in missing:
        if runs and runs[-1][0] == m:
            runs[-1] = (m, runs[-1][1] + 1)
        else:
            runs.append((m, 1))
    dropouts = [(m, n) for m, n in runs if any(m)]
    assert len(dropouts) >= 3
    pairs = {tuple(np.flatnonzero(m)) for m, _ in dropouts}
    assert pairs <= set(RANDOM_DROP_PAIRS)
    # 2-10 s at 1.0025 s per ensemble; two back-to-back dropouts of the same pair merge
    assert all(2 <= n <= 22 for _, n in dropouts)
    started = log_events(run.stderr, "sim.stopped")[0]["random_dropouts"]
    assert int(started) >= len(dropouts)


def test_random_dropouts_follow_their_documented_law() -> None:
    d = Dropouts(random_p=0.3, rng=np.random.default_rng(0))
    step = 0.1
    durations: list[float] = []  # of each dropout: from its start to the next start or the end
    for k in range(20_000):
        started = d.random_started
        beams = d.step(k * step, k * step)
        assert len(beams) in (0, 2)
        if d.random_started > started:
            assert tuple(sorted(beams)) in RANDOM_DROP_PAIRS
            durations.append(step)
        elif beams:
            durations[-1] += step
    durations.pop()  # the last one is cut short by the end of the run
    assert len(durations) > 300  # 2000 s of 6 s dropouts, nearly back to back
    # 2-10 s, measured on a 0.1 s grid
    assert min(durations) >= 2.0 - 1e-9 and max(durations) <= 10.0 + step + 1e-9
    assert np.mean(durations) == pytest.approx(6.0, abs=0.3)


def test_drop_spec_parsing() -> None:
    spec = DropSpec.parse("1,2@100:30")
    assert spec.beams == {0, 1} and spec.window == Window(100.0, 30.0)
    assert DropSpec.parse("4@0:1.5").window.contains(1.4)
    for bad in ("1,2,3,4@1:1", "5@1:1", "1,1@1:1", "1@5", "1:5", "1@-1:2", "1@1:0", "@1:1"):
        with pytest.raises(ValueError):
            DropSpec.parse(bad)


# -- corruption --------------------------------------------------------------------


def test_corrupt_loses_exactly_the_ensembles_it_reports(tmp_path: Path) -> None:
    out = tmp_path / "corrupt.pd0"
    run = run_sim("--trajectory", "4", "--seed", "11", "--corrupt", "0.2", "--output", str(out))
    assert run.returncode == 0
    faults = log_events(run.stderr, "fault.injected")
    kinds = {f["kind"] for f in faults}
    assert kinds == {"flip", "truncate", "garbage"}
    assert 50 <= len(faults) <= 110
    lost = {int(f["ensemble"]) for f in faults if f["lost"] == "True"}
    got = decoded(out)
    assert [e.variable.ensemble_number for e in got] == [n for n in range(1, 401) if n not in lost]
    # faults never change what is synthesized
    expected = {s.ensemble.variable.ensemble_number: s.ensemble for s in expected_samples(4, 11)}
    assert all(e == expected[e.variable.ensemble_number] for e in got)


def test_flips_always_break_the_checksum() -> None:
    rng = np.random.default_rng(5)
    for sample in expected_samples(1, 0, count=50):
        data = encode(sample.ensemble)
        for _ in range(20):
            hit = flip_bytes(data, rng)
            assert hit != data and len(hit) == len(data)
            assert hit[-2:] == data[-2:]  # the stored checksum is left alone ...
            assert checksum(hit[:-2]) != checksum(data[:-2])  # ... and no longer matches


def test_corruptor_reports_each_fault() -> None:
    corruptor = Corruptor(1.0, np.random.default_rng(2))
    data = encode(expected_samples(1, 0, count=1)[0].ensemble)
    seen = set()
    for i in range(60):
        out, fault = corruptor.apply(i, data)
        assert fault is not None and fault.index == i
        seen.add(fault.kind)
        if fault.kind is FaultKind.GARBAGE:
            assert out.endswith(data) and len(out) > len(data) and not fault.lost
        elif fault.kind is FaultKind.TRUNCATE:
            assert data.startswith(out) and 0 < len(out) < len(data) and fault.lost
        else:
            assert len(out) == len(data) and out != data and fault.lost
    assert seen == set(FaultKind)
    assert Corruptor(0.0, np.random.default_rng(2)).apply(0, data) == (data, None)


# -- live outputs ------------------------------------------------------------------


@pytest.fixture
def sim_processes() -> Iterator[list[subprocess.Popen[str]]]:
    procs: list[subprocess.Popen[str]] = []
    yield procs
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.communicate(timeout=10)


@pytest.mark.hil
def test_pty_streams_to_a_serial_reader(sim_processes: list[subprocess.Popen[str]]) -> None:
    proc = start_sim("--trajectory", "6", "--pty", "--speed", "20", "--count", "15")
    sim_processes.append(proc)
    assert proc.stdout is not None
    path = proc.stdout.readline().strip()
    assert path.startswith("/dev/")
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
    try:
        lflag = termios.tcgetattr(fd)[3]
    finally:
        os.close(fd)
    assert not lflag & termios.ECHO and not lflag & termios.ICANON  # raw, no echo
    with serial.Serial(path, 115200, timeout=0.2) as port:
        port.write(b"CS\r")  # what the reader sends is swallowed, never echoed back
        got, _ = read_ensembles(port, 15, seconds=20)
    assert got[-1] == 15 and got == list(range(got[0], 16)) and len(got) >= 13
    assert proc.wait(timeout=20) == 0


@pytest.mark.hil
def test_pty_never_blocks_without_a_reader() -> None:
    run = run_sim("--pty", "--speed", "max", "--loop", "--count", "1500", timeout=60)
    assert run.returncode == 0
    (stopped,) = log_events(run.stderr, "sim.stopped")
    assert int(stopped["ensembles"]) == 1500
    written, dropped = int(stopped["pty_bytes_written"]), int(stopped["pty_bytes_dropped"])
    assert dropped > 0 and written + dropped == 1500 * ENSEMBLE_BYTES


@pytest.mark.hil
def test_tcp_serves_every_client(sim_processes: list[subprocess.Popen[str]]) -> None:
    proc = start_sim("--trajectory", "7", "--tcp", "127.0.0.1:0", "--speed", "20", "--count", "30")
    sim_processes.append(proc)
    assert proc.stderr is not None
    listening: list[dict[str, str]] = []
    while not listening:
        line = proc.stderr.readline()
        assert line, "simulator exited before listening"
        listening = log_events(line, "tcp.listening")
    port = int(listening[0]["port"])
    clients = [socket.create_connection(("127.0.0.1", port), timeout=20) for _ in range(2)]
    expected = {s.ensemble.variable.ensemble_number: s.ensemble for s in expected_samples(7, 0)}
    for c in clients:
        data = b""
        while chunk := c.recv(65536):
            data += chunk
        c.close()
        events, stats = decode_all(data)
        got = [e for e in events if isinstance(e, Ensemble)]
        numbers = [e.variable.ensemble_number for e in got]
        assert numbers[-1] == 30 and numbers == list(range(numbers[0], 31)) and len(numbers) >= 20
        assert stats.bytes_skipped == 0
        assert all(e == expected[e.variable.ensemble_number] for e in got)
    assert proc.wait(timeout=20) == 0


@pytest.mark.hil
def test_unplug_hangs_up_and_repoints_the_link(
    tmp_path: Path, sim_processes: list[subprocess.Popen[str]]
) -> None:
    link = tmp_path / "dvl0"
    # 4x: ensembles 1-2 go out, 3-6 (stream time 2-6 s) fall in the unplug, 7-12 follow.
    proc = start_sim(
        "--trajectory", "8", "--pty", "--link", str(link), "--speed", "4",
        "--count", "12", "--unplug", "2:4",
    )  # fmt: skip
    sim_processes.append(proc)
    assert proc.stdout is not None
    first = proc.stdout.readline().strip()
    assert os.readlink(link) == first
    with serial.Serial(str(link), 115200, timeout=0.1) as port:
        before, hung_up = read_ensembles(port, 100, seconds=20)
    assert hung_up and before and set(before) <= {1, 2}
    assert not link.is_symlink()  # removed before the hang-up
    deadline = time.monotonic() + 20
    while not link.is_symlink() and time.monotonic() < deadline:
        time.sleep(0.01)
    second = proc.stdout.readline().strip()
    assert second.startswith("/dev/") and os.readlink(link) == second
    with serial.Serial(str(link), 115200, timeout=0.1) as port:
        after, _ = read_ensembles(port, 100, seconds=20)
    assert after[-1] == 12 and after == list(range(after[0], 13)) and after[0] >= 7
    assert len(after) >= 3
    assert proc.wait(timeout=20) == 0
    assert not link.is_symlink()
    (stopped,) = log_events(proc.communicate(timeout=10)[1], "sim.stopped")
    assert int(stopped["pty_writes_unplugged"]) == 4


@pytest.mark.hil
def test_sigterm_exits_cleanly_and_removes_the_link(
    tmp_path: Path, sim_processes: list[subprocess.Popen[str]]
) -> None:
    link = tmp_path / "dvl0"
    proc = start_sim("--pty", "--link", str(link), "--loop")
    sim_processes.append(proc)
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == os.readlink(link)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=10) == 0
    assert not link.is_symlink()
    assert log_events(proc.communicate(timeout=10)[1], "sim.stopped")


@pytest.mark.parametrize(
    "argv",
    [
        ["--trajectory", "1"],  # no output
        ["--output", "x", "--trajectory", "14"],
        ["--output", "x", "--drop", "1,2,3,4@1:2"],
        ["--output", "x", "--corrupt", "1.5"],
        ["--output", "x", "--speed", "0"],
        ["--output", "x", "--unplug", "1:1"],  # needs --pty
        ["--tcp", "localhost"],
        ["--output", "x", "--coordinates", "earth"],  # transformed needs --layout janus
        ["--output", "x", "--coordinates", "sideways", "--layout", "janus"],
        ["--output", "x", "--replay", "f.pd0", "--drop", "1,2@1:2"],  # replay is unchanged
    ],
)
def test_bad_arguments_exit_2(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    assert "error" in capsys.readouterr().err


def test_link_never_replaces_a_regular_file(tmp_path: Path) -> None:
    precious = tmp_path / "notes.txt"
    precious.write_text("keep")
    run = run_sim("--pty", "--link", str(precious), "--count", "1")
    assert run.returncode == 2 and "not a symlink" in run.stderr
    assert precious.read_text() == "keep"
    assert run.stdout == ""
