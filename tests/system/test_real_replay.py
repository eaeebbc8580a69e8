"""The real files' bytes through the whole sans-IO path: decoder -> pipeline -> MAVLink bytes.

One VISION_SPEED_ESTIMATE per usable ensemble, in beam, ship and earth coordinates,
with the RDI Janus layout set in the configuration file or the environment.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import structlog
from conftest import REPO
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from dvlbridge import config as config_module
from dvlbridge.config import Config
from dvlbridge.frames import Ensemble
from dvlbridge.geometry import ENU_TO_NED, BeamGeometry, rotation_rpy_deg
from dvlbridge.mavlink_out import MavlinkEncoder
from dvlbridge.pd0 import Pd0Decoder
from dvlbridge.pipeline import Outputs, Pipeline, configured_chain
from dvlbridge.repair.chain import InlineStageRunner
from dvlbridge.velocity import DVL, MEASURED, dvl_attitude
from firmware_sim.synth import JANUS_MOUNTING_DEG

DATA = REPO / "data"
CHUNK = 1000  # the serial port hands over bytes in pieces that do not follow ensembles
LATENCY_US = 40_000  # arrival after the ensemble's RTC


def janus_config(tmp_path: Path, *, via: str, gap_s: float = 3.0) -> Config:
    """Layout janus with the head-down, beam-3-forward mounting, from a TOML file or the env."""
    env = {
        "DVLBRIDGE_REPAIR_ORDER": "average",
        "DVLBRIDGE_REPAIR_MODELS_DIR": str(tmp_path),
        "DVLBRIDGE_DVL_MAX_HISTORY_GAP_S": str(gap_s),
    }
    roll, pitch, yaw = JANUS_MOUNTING_DEG
    if via == "env":
        env |= {
            "DVLBRIDGE_DVL_LAYOUT": "janus",
            "DVLBRIDGE_DVL_MOUNTING_ROLL_DEG": str(roll),
            "DVLBRIDGE_DVL_MOUNTING_PITCH_DEG": str(pitch),
            "DVLBRIDGE_DVL_MOUNTING_YAW_DEG": str(yaw),
        }
        return config_module.load({"port": "loop", "attitude": "dvl"}, env=env)
    path = tmp_path / "dvlbridge.toml"
    path.write_text(
        f'[dvl]\nlayout = "janus"\nmounting_roll_deg = {roll}\n'
        f"mounting_pitch_deg = {pitch}\nmounting_yaw_deg = {yaw}\n"
    )
    return config_module.load({"port": "loop", "attitude": "dvl"}, env=env, config_file=path)


def replay(path: Path, config: Config) -> Iterator[tuple[Ensemble, Outputs]]:
    """Every ensemble of the file through the pipeline, its clocks injected from the RTC."""
    mav = config.mavlink
    pipeline = Pipeline(
        config,
        configured_chain(config, InlineStageRunner()),
        MavlinkEncoder(mav.system_id, mav.component_id),
    )
    decoder = Pd0Decoder()
    data = path.read_bytes()
    for start in range(0, len(data), CHUNK):
        decoder.feed(data[start : start + CHUNK])
        for event in decoder.events():
            if isinstance(event, Ensemble):
                rtc_us = round(event.variable.time.timestamp() * 1e6)
                yield event, pipeline.handle(event, rtc_us + LATENCY_US, rtc_us / 1e6)


def speed_estimates(outputs: Outputs) -> list[Any]:
    parser = mavlink2.MAVLink(None)
    messages = [m for data in outputs.messages for m in parser.parse_buffer(data) or []]
    return [m for m in messages if m.get_type() == "VISION_SPEED_ESTIMATE"]


@pytest.mark.parametrize("via", ["toml", "env"])
def test_beam_file_gives_one_message_per_ensemble(tmp_path: Path, via: str) -> None:
    """vmdas02_os.ENR: 690 ensembles 4 s apart, one a two-beam dropout the chain repairs."""
    config = janus_config(tmp_path, via=via, gap_s=10.0)
    assert config.dvl.layout == "janus"
    janus = BeamGeometry.create("janus", 30.0, convex=True)
    mounting = rotation_rpy_deg(*JANUS_MOUNTING_DEG)
    stages: list[str] = []
    for e, out in replay(DATA / "pd0" / "vmdas02_os.ENR", config):
        (vse,) = speed_estimates(out)
        assert out.estimate is not None
        stages.append(out.estimate.body.stage)
        if out.estimate.body.stage == MEASURED:
            assert e.bottom_track is not None
            body = mounting @ janus.least_squares(e.bottom_track.velocity_m_s())
            expected = dvl_attitude(e).matrix() @ body
            np.testing.assert_allclose([vse.x, vse.y, vse.z], expected, atol=1e-6)
    assert len(stages) == 690
    assert stages.count(MEASURED) == 689 and stages[205] == "average"


@pytest.mark.parametrize("via", ["toml", "env"])
def test_earth_file_sends_the_recorded_velocity(tmp_path: Path, via: str) -> None:
    """RDI_withBT.000: 901 usable ensembles (898 4-beam, 3 3-beam), 820 without bottom."""
    sent = 0
    with structlog.testing.capture_logs() as logs:
        for e, out in replay(
            DATA / "pd0-corpus" / "RDI_withBT.000", janus_config(tmp_path, via=via)
        ):
            assert e.bottom_track is not None
            usable = e.bt_valid[:3] == (True, True, True)
            estimates = speed_estimates(out)
            assert len(estimates) == int(usable)
            if usable:
                (vse,) = estimates
                assert out.estimate is not None and out.estimate.body.stage == DVL
                recorded = np.array(e.bottom_track.velocity_mm_s[:3]) / 1000.0
                np.testing.assert_allclose([vse.x, vse.y, vse.z], ENU_TO_NED @ -recorded, atol=1e-6)
                sent += 1
            else:
                assert out.reason is not None and out.reason.value == "too_few_beams"
    assert sent == 901
    lost = [entry for entry in logs if entry["event"] == "velocity.lost"]
    assert lost and all(entry["message"] for entry in lost)


@pytest.mark.parametrize("via", ["toml", "env"])
def test_ship_file_sends_every_ensemble_at_the_recorded_speed(tmp_path: Path, via: str) -> None:
    """winriver01.PD0: 262 ensembles in ship coordinates, all with bottom track."""
    count = 0
    for e, out in replay(DATA / "pd0-corpus" / "winriver01.PD0", janus_config(tmp_path, via=via)):
        (vse,) = speed_estimates(out)
        assert e.bottom_track is not None and out.estimate is not None
        assert out.estimate.body.stage == DVL
        recorded = np.array(e.bottom_track.velocity_mm_s[:3]) / 1000.0
        # rotations keep the speed: the message carries the recorded one
        assert np.linalg.norm([vse.x, vse.y, vse.z]) == pytest.approx(
            np.linalg.norm(recorded), abs=1e-6
        )
        count += 1
    assert count == 262
