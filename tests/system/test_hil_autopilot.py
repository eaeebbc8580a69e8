"""Hardware-in-the-loop: firmware-sim on a pty -> ``dvlbridge`` -> UDP -> the stand-in autopilot.

The bridge runs as a user runs it, with a configuration file; the stand-in
(dvlbridge_lab.standin) answers parameters, the origin and TIMESYNC as a flight
stack does, and records what the bridge sends.
"""

from __future__ import annotations

import json
import random
import socket
import time
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from support.browser import start_render
from support.sockets import free_port

from dvlbridge.autopilot.params import Autopilot
from dvlbridge_lab.harness import BridgeProcess, SimProcess
from dvlbridge_lab.standin import Clock, StandinAutopilot

pytestmark = pytest.mark.hil

ORIGIN = (32.8201, 34.9551, -12.5)
#: Looped: the simulator streams until the test stops it.
SIM = ["--trajectory", "13", "--speed", "10", "--loop"]


@contextmanager
def running(
    tmp_path: Path, autopilot: StandinAutopilot, config: str, sim: list[str] = SIM
) -> Iterator[BridgeProcess]:
    link = tmp_path / "dvl"
    path = tmp_path / "dvlbridge.toml"
    path.write_text(config)
    bridge = BridgeProcess(
        link,
        autopilot.url,
        tmp_path / "bridge.log",
        args=["--attitude", "dvl", "--config", str(path)],
        env={"DVLBRIDGE_SERIAL_RECONNECT_MAX_S": "0.1"},
    )
    simulator = SimProcess(link, sim, tmp_path / "sim.log")
    try:
        yield bridge
    finally:
        simulator.stop()
        bridge.terminate()
        autopilot.close()


def logged(bridge: BridgeProcess, event: str) -> list[dict[str, Any]]:
    return [e for e in bridge.log_lines() if isinstance(e, dict) and e.get("event") == event]


def wait_logged(
    autopilot: StandinAutopilot, bridge: BridgeProcess, event: str, timeout: float
) -> dict[str, Any]:
    """Answer as the autopilot until the bridge logs ``event``; its first occurrence."""
    autopilot.wait(lambda: bool(logged(bridge, event)) or not bridge.running(), timeout)
    found = logged(bridge, event)
    assert found, f"{event} not logged; bridge running: {bridge.running()}"
    return found[0]


def test_a_mismatched_parameter_gives_its_warning(tmp_path: Path) -> None:
    autopilot = StandinAutopilot()  # EK3_SRC1_POSXY = 3
    with running(tmp_path, autopilot, "[mavlink]\nvision_position_delta = true\n") as bridge:
        event = wait_logged(autopilot, bridge, "autopilot.param_mismatch", 30)
        autopilot.wait(
            lambda: any("EK3_SRC1_POSXY" in text for _, text in autopilot.statustexts), 10
        )
        wait_logged(autopilot, bridge, "autopilot.params_checked", 10)
        mismatches = logged(bridge, "autopilot.param_mismatch")
    assert (4, "DVL: EK3_SRC1_POSXY=3, needs 6") in autopilot.statustexts  # MAV_SEVERITY_WARNING
    assert event["value"] == 3 and event["needed"] == "6"
    assert [e["name"] for e in mismatches] == ["EK3_SRC1_POSXY"]
    assert autopilot.received["PARAM_SET"] == 0  # the bridge never sets a parameter


def test_a_silent_autopilot_gives_bounded_retries(tmp_path: Path) -> None:
    autopilot = StandinAutopilot(silent=True)
    config = f"[autopilot]\norigin = {list(ORIGIN)}\norigin_tries = 3\n"
    with running(tmp_path, autopilot, config) as bridge:
        wait_logged(autopilot, bridge, "autopilot.origin_failed", 40)
        wait_logged(autopilot, bridge, "autopilot.params_checked", 10)
        autopilot.wait(lambda: any("origin" in t for _, t in autopilot.statustexts), 10)
        autopilot.wait(lambda: False, 3.0)  # any further request would come now
    assert autopilot.received["PARAM_REQUEST_READ"] == 8 * 3
    assert autopilot.received["SET_GPS_GLOBAL_ORIGIN"] == 3
    texts = [text for _, text in autopilot.statustexts]
    assert "DVL: EKF origin unconfirmed, 3 tries" in texts
    assert "DVL: 8 parameters unanswered" in texts


def test_the_origin_is_confirmed(tmp_path: Path) -> None:
    autopilot = StandinAutopilot()
    config = f"[autopilot]\norigin = {list(ORIGIN)}\n"
    with running(tmp_path, autopilot, config) as bridge:
        event = wait_logged(autopilot, bridge, "autopilot.origin_confirmed", 30)
        autopilot.wait(lambda: any("origin" in t for _, t in autopilot.statustexts), 10)
    lat, lon, alt = round(ORIGIN[0] * 1e7), round(ORIGIN[1] * 1e7), round(ORIGIN[2] * 1e3)
    assert autopilot.origin == (lat, lon, alt)
    assert event["reported"] == [lat, lon, alt]
    assert (6, "DVL: EKF origin set") in autopilot.statustexts  # MAV_SEVERITY_INFO


def test_no_origin_is_sent_when_none_is_configured(tmp_path: Path) -> None:
    autopilot = StandinAutopilot()
    with running(tmp_path, autopilot, "") as bridge:
        wait_logged(autopilot, bridge, "autopilot.params_checked", 30)
    assert autopilot.received["SET_GPS_GLOBAL_ORIGIN"] == 0


def test_the_timesync_offset_is_recovered(tmp_path: Path) -> None:
    rng = random.Random(7)
    clock = Clock(offset_ns=-time.monotonic_ns() + 42 * 10**9)  # "booted" 42 s ago
    autopilot = StandinAutopilot(Autopilot.PX4, clock=clock, delay=lambda: rng.uniform(0.0, 0.020))
    with running(tmp_path, autopilot, "[mavlink]\nodometry = true\n") as bridge:
        event = wait_logged(autopilot, bridge, "timesync.converged", 90)
        truth = clock.now_ns() - time.time_ns()
        before = len(autopilot.odometry) + 2  # one may have left before the estimate was used
        autopilot.wait(lambda: len(autopilot.odometry) >= before + 5, 30)
        received_at = clock.now_ns() // 1000
    assert abs(event["offset_ns"] - truth) < 1_000_000, (event, truth)
    after = autopilot.odometry[before:]
    assert len(after) >= 5
    # in the autopilot's clock (42 s since its boot), measured less than 2 s ago
    assert all(0 < received_at - m.time_usec < 2_000_000 for m in after)
    assert autopilot.received["TIMESYNC"] > 0


def test_health_reaches_the_ground_station(tmp_path: Path) -> None:
    autopilot = StandinAutopilot()
    sim = [*SIM, "--drop", "1,2,3@10:3"]
    with running(tmp_path, autopilot, "", sim):
        lost = autopilot.wait(
            lambda: any("bottom lock lost" in t for _, t in autopilot.statustexts), 60
        )
        autopilot.wait(lambda: any("regained" in t for _, t in autopilot.statustexts), 30)
        values = autopilot.named_values
        # a whole set (the floats follow the ints) after four beams were seen again
        autopilot.wait(
            lambda: (
                4 in values["DVL_BEAMS"]
                and len(values["DVL_OUTAGE"]) == len(values["DVL_BEAMS"])
                and any(0 < r < 20 for r in values["DVL_RANGE"])
            ),
            30,
        )
    assert lost, autopilot.statustexts
    assert (6, "DVL: bottom lock regained") in autopilot.statustexts  # MAV_SEVERITY_INFO
    assert 4 in values["DVL_BEAMS"] and 1 in values["DVL_STAGE"]  # four beams, measured
    assert set(values) == {"DVL_BEAMS", "DVL_STAGE", "DVL_SIGH", "DVL_RANGE", "DVL_OUTAGE"}
    assert any(0 < r < 20 for r in values["DVL_RANGE"]), dict(values)  # 10 m altitude
    assert any(0 < s < 0.1 for s in values["DVL_SIGH"])
    assert len(autopilot.statustexts) < 20


def test_the_status_page_renders(tmp_path: Path) -> None:
    port = free_port(socket.SOCK_STREAM)
    autopilot = StandinAutopilot()
    config = f'[status]\nlisten = "127.0.0.1:{port}"\n'
    with running(tmp_path, autopilot, config) as bridge:
        wait_logged(autopilot, bridge, "autopilot.params_checked", 30)
        autopilot.wait(lambda: autopilot.received["VISION_SPEED_ESTIMATE"] > 20, 30)
        # the browser runs while the stand-in goes on answering
        browser = start_render(f"http://127.0.0.1:{port}/", tmp_path / "profile")
        autopilot.wait(lambda: browser.poll() is not None, 120)
        dom, _ = browser.communicate()
        status = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/status.json").read())
    assert '<b id="stage">measured</b>' in dom
    assert "beam 1: valid" in dom
    assert "parameter check: ok" in dom
    assert status["stats"]["velocities_sent"] > 20
    line = dom.split('id="line-north" points="', 1)[1].split('"', 1)[0]
    assert len(line.split()) > 20
