"""Hardware-in-the-loop style: firmware-sim on a pty (or TCP) -> ``dvlbridge`` started as a
user starts it -> UDP -> a pymavlink listener here.

Which stage answered an ensemble is not in the MAVLink message, so the test reads the
bridge's JSON debug log (``velocity.sent`` per ensemble, with the ensemble number, stage,
beam count and ``usec``) and joins it to the messages by ``usec``.
"""

from __future__ import annotations

import itertools
import re
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from support.sockets import free_port

from dvlbridge.config import DvlConfig
from dvlbridge.geometry import body_to_ned, paper_geometry
from dvlbridge.snapir import Trajectory, load_trajectory
from dvlbridge_lab.harness import BridgeProcess, MavlinkListener, SimProcess

pytestmark = pytest.mark.hil

TRAJECTORY = 13
SPEED = "20"
COUNT = 70
TWO_BEAM = (20.0, 10.0)  # beams 1,2 from 20 s for 10 s
NO_VELOCITY = (40.0, 3.0)  # beams 1,2,3
ONE_BEAM = (50.0, 3.0)  # beam 2
DROPS = ["--drop", "1,2@20:10", "--drop", "1,2,3@40:3", "--drop", "2@50:3"]
#: The last STATUSTEXT of a stream with DROPS: the lock regained after the 1,2,3 dropout.
LOCK_REGAINED = "DVL: bottom lock regained"
#: Four measured beams against the recording rotated by its attitude (m/s, per axis):
#: the simulator's beam noise and bias are 1 mm/s each, PD0 quantizes to 1 mm/s.
MEASURED_TOLERANCE = 0.012
MEASURED_BEAM_SIGMA = DvlConfig().beam_sigma_m_s  # the bridge runs with the default


def window(trajectory: Trajectory, span: tuple[float, float]) -> set[int]:
    """Ensemble numbers (from 1) whose recording time falls in [start, start + duration)."""
    t = trajectory.time - trajectory.time[0]
    start, duration = span
    return {k + 1 for k in range(COUNT) if start <= t[k] < start + duration}


@dataclass
class Run:
    messages: list[Any] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    exit_code: int | None = None
    stop_s: float = 0.0

    def of_type(self, name: str) -> list[Any]:
        return [m for m in self.messages if m.get_type() == name]

    def logged(self, name: str) -> list[dict[str, Any]]:
        return [e for e in self.events if e.get("event") == name]


@pytest.fixture
def clean_env() -> dict[str, str]:
    """The bridge's settings for these tests (the harness drops the caller's DVLBRIDGE_*)."""
    return {"DVLBRIDGE_SERIAL_RECONNECT_MAX_S": "0.1"}  # the test starts the bridge first


def run_bridge_and_sim(
    tmp_path: Path,
    env: dict[str, str],
    port_arg: str,
    sim_args: list[str],
    extra: list[str] | None = None,
    *,
    last_text: str | None = None,
) -> Run:
    """Start the bridge, then the simulator on the test trajectory; listen; SIGTERM."""
    stream = ["--trajectory", str(TRAJECTORY), "--speed", SPEED, "--count", str(COUNT)]
    sim = [*stream, "--seed", "3", *sim_args]
    return run_bridge(tmp_path, env, port_arg, sim, extra, last_text=last_text)


def run_bridge(
    tmp_path: Path,
    env: dict[str, str],
    port_arg: str,
    sim_args: list[str],
    extra: list[str] | None = None,
    *,
    timeout: float = 30.0,
    last_text: str | None = None,
) -> Run:
    """Start the bridge, then ``firmware-sim SIM_ARGS``; listen until the simulator is done.

    The status limiter holds texts that come faster than it lets through and sends them
    on its later ticks, so with ``last_text`` the listener also waits (on the messages,
    up to 30 s) until a STATUSTEXT beginning with it has arrived.
    """
    listener = MavlinkListener(keep_messages=True)
    args = ["--attitude", "dvl", "--budget-ms", "200", "--log-level", "debug", *(extra or [])]
    bridge = BridgeProcess(port_arg, listener.url, tmp_path / "bridge.log", args, env=env)
    sim: SimProcess | None = None
    run = Run()
    try:
        assert bridge.wait_for_event("bridge.starting", timeout=60), bridge.log_path.read_text()
        sim = SimProcess(None, sim_args, tmp_path / "sim.log")
        deadline = time.monotonic() + timeout
        while sim.running():
            assert time.monotonic() < deadline, "the simulator did not finish"
            listener.poll(0.1)
        listener.drain_quiet(1.0, timeout=30)
        if last_text is not None:
            assert listener.wait(lambda: _said(listener, last_text), timeout=30), "no " + last_text
    finally:
        if sim is not None:
            sim.stop()
        run.exit_code, run.stop_s = bridge.terminate()
        listener.close()
    assert listener.messages is not None
    run.messages = listener.messages
    run.events = [e for e in bridge.log_lines() if isinstance(e, dict)]
    return run


def _said(listener: MavlinkListener, text: str) -> bool:
    assert listener.messages is not None
    return any(m.get_type() == "STATUSTEXT" and m.text.startswith(text) for m in listener.messages)


def check_stream(run: Run, trajectory: Trajectory, *, with_faults: bool) -> None:
    """Everything the bridge must deliver for the stream it decoded."""
    assert run.exit_code == 0 and run.stop_s < 1.0, (run.exit_code, run.stop_s)
    sent = {e["usec"]: e for e in run.logged("velocity.sent")}
    none = run.logged("velocity.none")
    vse = run.of_type("VISION_SPEED_ESTIMATE")
    # one message per ensemble with a velocity, none for the others
    assert len(vse) == len(sent) and {m.usec for m in vse} == set(sent)
    decoded = sorted([e["ensemble"] for e in sent.values()] + [e["ensemble"] for e in none])
    assert decoded == list(range(decoded[0], COUNT + 1)), "an ensemble was lost or repeated"
    assert decoded[0] <= 10, decoded[:3]  # the bridge found the port within 0.5 s of stream
    usecs = [m.usec for m in vse]
    assert all(b > a for a, b in itertools.pairwise(usecs))
    assert len(run.of_type("HEARTBEAT")) >= 2
    for m in run.of_type("HEARTBEAT"):
        assert m.type == mavlink2.MAV_TYPE_ONBOARD_CONTROLLER and m.get_srcComponent() == 197

    measured_var = []  # trace of the covariance: the same in every frame
    for m in vse:
        e = sent[m.usec]
        k = e["ensemble"] - 1
        ref = body_to_ned(
            trajectory.velocity[k], trajectory.roll[k], trajectory.pitch[k], trajectory.yaw[k]
        )
        got = np.array([m.x, m.y, m.z])
        var = m.covariance[0] + m.covariance[4] + m.covariance[8]
        if e["stage"] == "measured":
            assert e["n_valid"] == 4
            np.testing.assert_allclose(got, ref, atol=MEASURED_TOLERANCE, err_msg=str(e))
            measured_var.append(var)
    if not with_faults:
        assert {e["stage"] for e in sent.values()} == {"measured"}
        return
    check_dropouts(run, trajectory, sent, max(measured_var))


def check_dropouts(
    run: Run, trajectory: Trajectory, sent: dict[int, dict[str, Any]], measured_var: float
) -> None:
    """The two-beam dropout repaired, the one-beam loss solved, the outage said and counted."""
    none = run.logged("velocity.none")
    vse = run.of_type("VISION_SPEED_ESTIMATE")
    starting = run.logged("bridge.starting")[0]
    available = [s for s in starting["stages"] if s not in starting["unavailable"]]
    two = window(trajectory, TWO_BEAM)
    lost = window(trajectory, NO_VELOCITY)
    one = window(trajectory, ONE_BEAM)
    by_ensemble = {e["ensemble"]: (e, m) for m in vse for e in [sent[m.usec]]}
    done = {e["ensemble"]: e for e in run.logged("repair.done")}
    for n in two:
        e, m = by_ensemble[n]
        # the first available stage answers, unless shadow scoring showed it worse than a
        # later one for this pair and outage age: then it is skipped as untrusted, nothing else
        *skipped, (answered, outcome, _) = attempts = done[n]["attempts"]
        assert attempts[0][0] == available[0] and outcome == "ok", attempts
        assert all(o == "untrusted" for _, o, _ in skipped) and answered == e["stage"], attempts
        assert e["n_valid"] == 2, e
        # the covariance carries the answering stage's beam sigma (its shadow RMSE, which
        # depends on how many shadow rounds the machine had time for) on the two repaired
        # beams, never less than a measured beam's, so it is never less than measured
        sigma = np.full(4, MEASURED_BEAM_SIGMA)
        sigma[list(done[n]["missing"])] = beam_sigma = done[n]["beam_sigma"]
        assert beam_sigma >= MEASURED_BEAM_SIGMA, done[n]
        var = m.covariance[0] + m.covariance[4] + m.covariance[8]
        np.testing.assert_allclose(var, np.trace(paper_geometry().covariance(sigma)), rtol=1e-5)
        assert var >= measured_var * (1 - 1e-6)
        k = n - 1
        ref = body_to_ned(
            trajectory.velocity[k], trajectory.roll[k], trajectory.pitch[k], trajectory.yaw[k]
        )
        assert np.linalg.norm(np.array([m.x, m.y, m.z]) - ref) < 0.3  # repaired, not wild
    for n in one:
        assert by_ensemble[n][0]["stage"] == "three_beam"
    assert not lost & set(by_ensemble), "a message was sent for an ensemble with one beam"
    assert {e["ensemble"] for e in none} == lost
    assert {e["reason"] for e in none} == {"too_few_beams"}
    sent_texts = [re.sub(r" \(x\d+\)$", "", m.text) for m in run.of_type("STATUSTEXT")]
    # Which stage answers depends on the shadow rounds the machine had time for before the
    # dropout, and shadow scoring may hand the dropout on: the first answer is said, and
    # hand-overs after it, each naming a stage that answered. The status limiter lets five
    # texts through at once, then one per 2 s, and counts the changes of one kind that come
    # faster: a lost lock still held when it is regained is sent as "regained (x2)". The run
    # waited for the lock regained text, so every text is in.
    first = by_ensemble[min(two)][0]["stage"]
    answering = {e["stage"] for n in two for e in [by_ensemble[n][0]]}
    starts = [t for t in sent_texts if t.startswith("DVL: repair starting, stage ")]
    assert starts[0] == f"DVL: repair starting, stage {first}", sent_texts
    assert {t.removeprefix("DVL: repair starting, stage ") for t in starts} <= answering
    said = {f"DVL: stage {s} untrusted" for s in available} | set(starts) | {"DVL: port lost"}
    kept = sent_texts.index(starts[0])
    texts = [t for i, t in enumerate(sent_texts) if i == kept or t not in said]
    head = [f"DVL: stage {name} disabled" for name in starting["unavailable"]]
    head += [f"DVL: repair starting, stage {first}", "DVL: too few beams, 1 valid"]
    lost_text = "DVL: bottom lock lost (too_few_beams)"
    assert texts in ([*head, lost_text, LOCK_REGAINED], [*head, LOCK_REGAINED]), sent_texts
    after = by_ensemble[max(lost) + 1][1]
    assert after.reset_counter == vse[0].reset_counter + 1  # the outage is a discontinuity


def test_pty_with_dropouts(tmp_path: Path, clean_env: dict[str, str]) -> None:
    link = tmp_path / "dvl"
    run = run_bridge_and_sim(
        tmp_path,
        clean_env,
        str(link),
        ["--pty", "--link", str(link), *DROPS],
        last_text=LOCK_REGAINED,
    )
    check_stream(run, load_trajectory(TRAJECTORY), with_faults=True)


def test_tcp_socket_url(tmp_path: Path, clean_env: dict[str, str]) -> None:
    port = free_port(socket.SOCK_STREAM)
    run = run_bridge_and_sim(
        tmp_path,
        clean_env,
        f"socket://127.0.0.1:{port}",
        ["--tcp", f"127.0.0.1:{port}", *DROPS],
        last_text=LOCK_REGAINED,
    )
    check_stream(run, load_trajectory(TRAJECTORY), with_faults=True)


def test_janus_head_through_the_config_file(tmp_path: Path, clean_env: dict[str, str]) -> None:
    """An RDI Janus head mounted down, beam 3 forward, described in a TOML file."""
    config = tmp_path / "dvlbridge.toml"
    config.write_text(
        '[dvl]\nlayout = "janus"\nmounting_roll_deg = 180.0\nmounting_yaw_deg = 90.0\n'
    )
    link = tmp_path / "dvl"
    run = run_bridge_and_sim(
        tmp_path,
        clean_env,
        str(link),
        ["--pty", "--link", str(link), "--layout", "janus"],
        extra=["--config", str(config)],
    )
    check_stream(run, load_trajectory(TRAJECTORY), with_faults=False)


def test_blend_first_through_the_environment(tmp_path: Path, clean_env: dict[str, str]) -> None:
    """The validation-chosen blend answers every two-beam ensemble when it is put first."""
    link = tmp_path / "dvl"
    env = {**clean_env, "DVLBRIDGE_REPAIR_ORDER": "blend,constrained,average"}
    run = run_bridge_and_sim(
        tmp_path, env, str(link), ["--pty", "--link", str(link), *DROPS], last_text=LOCK_REGAINED
    )
    starting = run.logged("bridge.starting")[0]
    assert starting["stages"][0] == "blend" and "blend" not in starting["unavailable"]
    check_stream(run, load_trajectory(TRAJECTORY), with_faults=True)
