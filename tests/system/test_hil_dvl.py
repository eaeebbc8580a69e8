"""Hardware-in-the-loop over a pty with a DVL that talks: the command interface and
configuration, transformed coordinates, and real PD0 files replayed through the bridge.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from support.sim_log import log_events
from test_hil import (
    LOCK_REGAINED,
    MEASURED_TOLERANCE,
    NO_VELOCITY,
    TRAJECTORY,
    TWO_BEAM,
    Run,
    check_stream,
    clean_env,
    run_bridge,
    run_bridge_and_sim,
    window,
)

from dvlbridge.dvl_setup import DEFAULT_COMMANDS
from dvlbridge.frames import BAD_VELOCITY, CoordinateSystem, Ensemble
from dvlbridge.geometry import BeamGeometry, body_to_ned
from dvlbridge.pd0 import decode_all, split_ensembles
from dvlbridge.snapir import load_trajectory

pytestmark = pytest.mark.hil
__all__ = ["clean_env"]  # the fixture, imported for the tests here

REPO = Path(__file__).resolve().parents[2]
REAL_FILES = sorted(
    [REPO / "data" / "pd0" / "vmdas02_os.ENR", *(REPO / "data" / "pd0-corpus").glob("*")]
)
#: DROPS's windows for a Janus head: beams 1 and 3 (port and forward) are neighbours there,
#: as beams 1 and 2 are in the paper's layout (Janus 1 and 2 face each other).
JANUS_DROPS = ["--drop", "1,3@20:10", "--drop", "1,2,3@40:3", "--drop", "2@50:3"]
#: Replay pace: the files run at 1.3-3 s per ensemble.
REPLAY_SPEED = "100"
#: Speed from the bridge against the speed the file records (m/s): PD0 carries 1 mm/s.
SPEED_TOLERANCE = 0.004


def janus_config(tmp_path: Path) -> Path:
    """An RDI Janus head mounted down, beam 3 forward, described in a TOML file."""
    config = tmp_path / "dvlbridge.toml"
    config.write_text(
        '[dvl]\nlayout = "janus"\nmounting_roll_deg = 180.0\nmounting_yaw_deg = 90.0\n'
    )
    return config


def run_earth_janus_head(tmp_path: Path, env: dict[str, str]) -> Run:
    """The bridge on a simulated Janus head started in earth coordinates, with the dropouts."""
    link = tmp_path / "dvl"
    return run_bridge_and_sim(
        tmp_path,
        env,
        str(link),
        ["--pty", "--link", str(link), "--layout", "janus", "--coordinates", "earth", *JANUS_DROPS],
        extra=["--config", str(janus_config(tmp_path))],
        last_text=LOCK_REGAINED,
    )


def test_the_bridge_configures_an_earth_coordinate_dvl_to_beam_and_repairs(
    tmp_path: Path, clean_env: dict[str, str]
) -> None:
    """The simulator starts in earth coordinates; the bridge with ``configure = true``
    switches it to beam coordinates when it connects; messages flow and the dropout is
    repaired. The shipped networks learnt the paper's layout, so the Janus head is
    repaired by the model-based stage that knows its geometry."""
    env = {
        **clean_env,
        "DVLBRIDGE_REPAIR_ORDER": "constrained,average",
        "DVLBRIDGE_DVL_CONFIGURE": "true",
    }
    run = run_earth_janus_head(tmp_path, env)
    commands = [(e["command"][:2], e["outcome"]) for e in run.logged("dvl.command")]
    assert commands == [(c[:2], "ok") for c in DEFAULT_COMMANDS], commands
    assert len(run.logged("dvl.configured")) == 1 and not run.logged("dvl.setup_failed")
    check_stream(run, load_trajectory(TRAJECTORY), with_faults=True)


def test_a_failed_setup_is_reported_and_the_bridge_runs_on(
    tmp_path: Path, clean_env: dict[str, str]
) -> None:
    """A command the DVL refuses: a log event and a STATUSTEXT, the rest skipped but
    pinging restarted, and the bridge goes on with what the DVL sends (beam coordinates).
    The recording holds every byte read, the DVL's answers included."""
    env = {**clean_env, "DVLBRIDGE_DVL_CONFIGURE": "true"}
    env["DVLBRIDGE_DVL_COMMANDS"] = "===,EX00000,WZ9,BP001,CS"
    link, sent, recordings = tmp_path / "dvl", tmp_path / "sent.pd0", tmp_path / "rec"
    run = run_bridge_and_sim(
        tmp_path,
        env,
        str(link),
        ["--pty", "--link", str(link), "--output", str(sent)],
        extra=["--record", str(recordings)],
    )
    commands = [(e["command"], e["outcome"]) for e in run.logged("dvl.command")]
    assert commands == [("===", "ok"), ("EX00000", "ok"), ("WZ9", "error"), ("CS", "ok")]
    (failed,) = run.logged("dvl.setup_failed")
    assert failed["level"] == "warning" and "WZ9" in failed["reason"]
    texts = [m.text for m in run.of_type("STATUSTEXT")]
    assert texts[0] == "DVL: setup failed at WZ9 (error)"
    check_stream(run, load_trajectory(TRAJECTORY), with_faults=False)
    recorded = b"".join(p.read_bytes() for p in sorted(recordings.glob("dvl-*.pd0")))
    assert b"WZ9\r\nERR " in recorded
    # every ensemble the simulator sent, once, from the first one after the bridge opened
    # the port (opening a serial port discards what was waiting in it)
    ensembles = split_ensembles(sent.read_bytes())
    first = next(k for k, e in enumerate(ensembles) if e in recorded)
    assert first < 10
    assert [recorded.count(e) for e in ensembles[first:]] == [1] * (len(ensembles) - first)
    after_start = recorded[recorded.rindex(b"CS\r\n") + 4 :]  # pinging again: PD0 only
    assert after_start == b"".join(ensembles[-len(split_ensembles(after_start)) :])


def test_earth_coordinates_flow_as_the_dvls_own_velocity_without_configure(
    tmp_path: Path, clean_env: dict[str, str]
) -> None:
    """No configuration: the DVL's own earth velocity goes out as stage ``dvl``, and a
    two-beam dropout (every component bad) gives no velocity at all."""
    run = run_earth_janus_head(tmp_path, clean_env)
    trajectory = load_trajectory(TRAJECTORY)
    assert run.exit_code == 0
    sent = {e["usec"]: e for e in run.logged("velocity.sent")}
    vse = run.of_type("VISION_SPEED_ESTIMATE")
    assert len(vse) == len(sent) and {m.usec for m in vse} == set(sent)
    assert {e["stage"] for e in sent.values()} == {"dvl"}
    gone = window(trajectory, TWO_BEAM) | window(trajectory, NO_VELOCITY)
    by_ensemble = {sent[m.usec]["ensemble"]: m for m in vse}
    assert not gone & set(by_ensemble), "a velocity was sent for an ensemble with two beams"
    assert gone <= {e["ensemble"] for e in run.logged("velocity.none")}
    for n, m in by_ensemble.items():
        k = n - 1
        ref = body_to_ned(
            trajectory.velocity[k], trajectory.roll[k], trajectory.pitch[k], trajectory.yaw[k]
        )
        np.testing.assert_allclose([m.x, m.y, m.z], ref, atol=MEASURED_TOLERANCE, err_msg=str(n))


def file_order(path: Path) -> list[int]:
    """The ensemble numbers of a file in the order it holds them."""
    return [
        e.variable.ensemble_number
        for e in decode_all(path.read_bytes())[0]
        if isinstance(e, Ensemble)
    ]


def recorded_speeds(path: Path) -> dict[int, float | None]:
    """Per ensemble number, the speed over ground the file records (None: to be repaired).

    Ensembles that cannot give a velocity are left out. In transformed coordinates the
    speed is the norm of the three components (any rotation keeps it); in beam
    coordinates that of the least-squares solution of the valid beams.
    """
    out: dict[int, float | None] = {}
    for event in decode_all(path.read_bytes())[0]:
        if not isinstance(event, Ensemble) or event.bottom_track is None:
            continue
        v = np.array(event.bottom_track.velocity_mm_s, dtype=float)
        bad = v == BAD_VELOCITY
        number = event.variable.ensemble_number
        if event.fixed.coordinates is not CoordinateSystem.BEAM:
            if not bad[:3].any():
                out[number] = float(np.linalg.norm(v[:3])) / 1000.0
            continue
        angle = event.fixed.beam_angle_deg
        assert angle is not None
        geometry = BeamGeometry.create("janus", angle, event.fixed.convex)
        if bad.sum() <= 1:
            beams = np.where(bad, np.nan, v / 1000.0)
            out[number] = float(np.linalg.norm(geometry.least_squares(beams)))
        elif bad.sum() == 2:
            out[number] = None
    return out


@pytest.mark.parametrize("path", REAL_FILES, ids=lambda p: p.name)
def test_replayed_real_file_gives_one_message_per_usable_ensemble(
    path: Path, tmp_path: Path, clean_env: dict[str, str]
) -> None:
    link = tmp_path / "dvl"
    # RDI heads; the files ping every 1.3-3 s, so the repair history must span 3 s gaps
    env = {**clean_env, "DVLBRIDGE_DVL_LAYOUT": "janus", "DVLBRIDGE_DVL_MAX_HISTORY_GAP_S": "10"}
    replay = ["--replay", str(path), "--pty", "--link", str(link), "--speed", REPLAY_SPEED]
    run = run_bridge(tmp_path, env, str(link), replay, timeout=120.0)
    sent = {e["usec"]: e for e in run.logged("velocity.sent")}
    vse = run.of_type("VISION_SPEED_ESTIMATE")
    assert run.exit_code == 0
    assert len(vse) == len(sent) and {m.usec for m in vse} == set(sent)
    numbers = [e["ensemble"] for e in sent.values()]
    assert len(numbers) == len(set(numbers))
    # the bridge opens the pty a moment after the replay starts
    order = file_order(path)
    decoded = numbers + [e["ensemble"] for e in run.logged("velocity.none")]
    first = min(order.index(n) for n in decoded)
    assert first < 10, first
    expected = {n: v for n, v in recorded_speeds(path).items() if order.index(n) >= first}
    assert set(numbers) <= set(expected), sorted(set(numbers) - set(expected))[:10]
    # An ensemble the simulator could write only in part (the pty's buffer full while the
    # bridge was busy) is damaged on the line: the bridge must count it, and lose no other.
    (stopped,) = log_events((tmp_path / "sim.log").read_text(), "sim.stopped")
    (final,) = run.logged("stats.final")
    missing = sorted(set(expected) - set(numbers))
    assert len(missing) <= int(stopped["pty_writes_short"]), (missing[:10], stopped)
    assert len(missing) <= final["checksum_errors"] + final["decode_errors"], (missing, final)
    for m in vse:
        e = sent[m.usec]
        speed = expected[e["ensemble"]]
        got = math.sqrt(m.x**2 + m.y**2 + m.z**2)
        if speed is not None:
            assert got == pytest.approx(speed, abs=SPEED_TOLERANCE), e
