"""``dvlbridge demo``: the whole product on a recording, with nothing else running.

It starts the bridge exactly as a user would (``dvlbridge --port ...
--attitude dvl --mavlink udpout:127.0.0.1:PORT``, a subprocess), then the
frame simulator on a pseudo-terminal replaying a held-out Snapir trajectory
with two-beam dropouts, and listens on the MAVLink side itself. Once a
second it prints the stage that produced the latest VISION_SPEED_ESTIMATE
and that velocity against the recording's truth (the INS NED velocity); at
the end a summary: messages, counts and RMSE per stage.

Which stage answered is not in the MAVLink message: the demo reads it from
the bridge's own per-ensemble debug log (``velocity.sent``, JSON), joined
to the messages by ``usec``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import selectors
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from dvlbridge.geometry import body_to_ned
from dvlbridge.snapir import TEST_TRAJECTORIES, Trajectory, load_trajectory

#: Two-beam dropouts (beams 1-based, START:DURATION in recording seconds), one single-beam loss.
DROPOUTS = ("1,2@30:10", "2,3@90:20", "1,4@170:30", "3,4@250:15", "2@300:5", "1,3@330:12")
#: The bridge must announce itself within this time (s): a first start imports onnxruntime.
START_TIMEOUT_S = 60.0
#: After the simulator ends, wait this long for the last messages (s).
DRAIN_S = 1.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--duration",
        type=float,
        default=20.0,
        help="seconds to run (default 20; the recording ends first at 20x)",
    )
    parser.add_argument(
        "--speed",
        type=float,
        default=20.0,
        help="replay speed factor (default 20: one ensemble every 50 ms)",
    )
    parser.add_argument(
        "--trajectory",
        type=int,
        choices=TEST_TRAJECTORIES,
        default=12,
        help="held-out Snapir trajectory (default 12)",
    )
    parser.add_argument("--seed", type=int, default=1, help="simulator noise seed")


@dataclass
class Sent:
    """One VISION_SPEED_ESTIMATE joined with the bridge's log line for it."""

    ensemble: int
    stage: str
    ned: np.ndarray
    sigma: float


@dataclass
class Listener:
    """Collects MAVLink messages and the bridge's JSON log lines."""

    trajectory: Trajectory
    parser: Any = field(default_factory=lambda: mavlink2.MAVLink(None))
    messages: dict[int, Any] = field(default_factory=dict)  # usec -> VISION_SPEED_ESTIMATE
    logged: dict[int, tuple[int, str]] = field(default_factory=dict)  # usec -> (ensemble, stage)
    counts: Counter[str] = field(default_factory=Counter)
    no_velocity: int = 0
    usec_in_order: bool = True
    last_usec: int = 0
    log_tail: bytes = b""
    errors: list[str] = field(default_factory=list)

    def datagram(self, data: bytes) -> None:
        for msg in self.parser.parse_buffer(data) or ():
            kind = msg.get_type()
            self.counts[kind] += 1
            if kind == "VISION_SPEED_ESTIMATE":
                self.usec_in_order &= msg.usec > self.last_usec
                self.last_usec = msg.usec
                self.messages[msg.usec] = msg

    def log_bytes(self, data: bytes) -> None:
        *lines, self.log_tail = (self.log_tail + data).split(b"\n")
        for line in lines:
            try:
                event = json.loads(line)
            except ValueError:
                continue
            name = event.get("event")
            if name == "velocity.sent":
                self.logged[int(event["usec"])] = (int(event["ensemble"]), str(event["stage"]))
            elif name == "velocity.none":
                self.no_velocity += 1
            elif event.get("level") in ("error", "critical"):
                self.errors.append(line.decode(errors="replace"))

    def joined(self) -> list[Sent]:
        out = []
        for usec in sorted(self.messages.keys() & self.logged.keys()):
            msg = self.messages[usec]
            ensemble, stage = self.logged[usec]
            sigma = math.sqrt(
                max(0.0, msg.covariance[0] + msg.covariance[4] + msg.covariance[8]) / 3
            )
            out.append(Sent(ensemble, stage, np.array([msg.x, msg.y, msg.z]), sigma))
        return out

    def truth(self, ensemble: int) -> tuple[np.ndarray, np.ndarray]:
        """(INS NED velocity, recorded DVL velocity rotated by the recorded attitude)."""
        t, k = self.trajectory, (ensemble - 1) % len(self.trajectory.time)
        reference = body_to_ned(t.velocity[k], t.roll[k], t.pitch[k], t.yaw[k])
        return t.velocity_ned[k], reference


def _fmt(v: np.ndarray) -> str:
    return " ".join(f"{x:+6.3f}" for x in v)


def _clean_env() -> dict[str, str]:
    """The user's environment without DVLBRIDGE_* settings: the demo is reproducible."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("DVLBRIDGE_")}
    env["DVLBRIDGE_SERIAL_RECONNECT_MAX_S"] = "0.1"  # find the simulator's pty quickly
    return env


def _print_line(elapsed: float, listener: Listener) -> None:
    sent = listener.joined()
    if not sent:
        print(f"[{elapsed:4.0f} s] waiting for messages", flush=True)
        return
    last = sent[-1]
    ins, _ = listener.truth(last.ensemble)
    err = float(np.linalg.norm(last.ned - ins))
    print(
        f"[{elapsed:4.0f} s] ensemble {last.ensemble:4d} {last.stage:<12} "
        f"NED {_fmt(last.ned)}  truth {_fmt(ins)}  |err| {err:.3f}  sigma {last.sigma:.4f}",
        flush=True,
    )


def _summary(
    listener: Listener, sim_code: int | None, count: int, args: argparse.Namespace
) -> None:
    sent = listener.joined()
    print()
    print(f"summary: trajectory {args.trajectory} at {args.speed:g}x")
    c = listener.counts
    print(
        f"  MAVLink received: VISION_SPEED_ESTIMATE {c['VISION_SPEED_ESTIMATE']}, "
        f"HEARTBEAT {c['HEARTBEAT']}, STATUSTEXT {c['STATUSTEXT']}; "
        f"usec increasing: {'yes' if listener.usec_in_order else 'NO'}"
    )
    decoded = len(listener.logged) + listener.no_velocity
    print(
        f"  ensembles: {count} sent by the simulator, {decoded} decoded by the bridge "
        f"(it opens the port while the first go by); "
        f"{listener.no_velocity} without velocity (fewer than 2 beams)"
    )
    if not sent:
        print("  no velocity was received")
        return
    print(
        f"  {'stage':<12} {'count':>6} {'RMSE vs INS':>12} {'RMSE vs DVL':>12} {'mean sigma':>11}"
    )
    groups: dict[str, list[Sent]] = {}
    for s in sent:
        groups.setdefault(s.stage, []).append(s)
    groups["all"] = sent
    for stage, items in groups.items():
        truths = [listener.truth(s.ensemble) for s in items]
        e_ins = np.array([s.ned - t[0] for s, t in zip(items, truths, strict=True)])
        e_dvl = np.array([s.ned - t[1] for s, t in zip(items, truths, strict=True)])
        rmse_ins = math.sqrt(float(np.mean(np.sum(e_ins**2, axis=1))))
        rmse_dvl = math.sqrt(float(np.mean(np.sum(e_dvl**2, axis=1))))
        sigma = float(np.mean([s.sigma for s in items]))
        print(f"  {stage:<12} {len(items):>6} {rmse_ins:>12.4f} {rmse_dvl:>12.4f} {sigma:>11.4f}")
    print("  RMSE: norm of the NED velocity error (m/s); 'DVL' is the recording's own four-beam")
    print("  velocity rotated by its attitude, 'INS' the navigation-grade truth.")
    if sim_code not in (0, None):
        print(f"  the simulator exited with status {sim_code}")
    for line in listener.errors:
        print(f"  bridge error: {line}")


def run(args: argparse.Namespace) -> int:
    if args.duration <= 0 or args.speed <= 0:
        print("dvlbridge demo: --duration and --speed must be positive", file=sys.stderr)
        return 2
    trajectory = load_trajectory(args.trajectory)
    count = min(len(trajectory.time), math.ceil(args.duration * args.speed))
    listener = Listener(trajectory)
    with (
        tempfile.TemporaryDirectory(prefix="dvlbridge-demo-") as tmp,
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp,
    ):
        udp.bind(("127.0.0.1", 0))
        udp.setblocking(False)
        link = Path(tmp) / "dvl"
        bridge_cmd = [
            sys.executable,
            "-m",
            "dvlbridge.cli",
            "--port",
            str(link),
            "--attitude",
            "dvl",
            "--mavlink",
            f"udpout:127.0.0.1:{udp.getsockname()[1]}",
            "--log-format",
            "json",
            "--log-level",
            "debug",
        ]
        sim_cmd = [
            sys.executable,
            "-m",
            "firmware_sim",
            "--trajectory",
            str(args.trajectory),
            "--pty",
            "--link",
            str(link),
            "--speed",
            f"{args.speed:g}",
            "--count",
            str(count),
            "--seed",
            str(args.seed),
        ]
        for drop in DROPOUTS:
            sim_cmd += ["--drop", drop]
        print(f"bridge:    {' '.join(bridge_cmd[2:])}")
        print(f"simulator: {' '.join(sim_cmd[2:])}", flush=True)
        bridge = subprocess.Popen(bridge_cmd, stderr=subprocess.PIPE, env=_clean_env())
        sim: subprocess.Popen[bytes] | None = None
        try:
            sim = _run_session(args, bridge, sim_cmd, udp, listener)
        finally:
            for proc in (sim, bridge):
                if proc is not None and proc.poll() is None:
                    proc.terminate()
            for proc in (sim, bridge):
                if proc is not None:
                    try:
                        proc.wait(timeout=5)
                    except subprocess.TimeoutExpired:
                        proc.kill()
                        proc.wait()
        if sim is None:
            print("dvlbridge demo: the bridge did not start", file=sys.stderr)
            return 1
        _summary(listener, sim.returncode, count, args)
    return 0 if listener.messages else 1


def _run_session(
    args: argparse.Namespace,
    bridge: subprocess.Popen[bytes],
    sim_cmd: list[str],
    udp: socket.socket,
    listener: Listener,
) -> subprocess.Popen[bytes] | None:
    """Wait for the bridge, start the simulator, print once a second; returns the simulator."""
    assert bridge.stderr is not None
    selector = selectors.DefaultSelector()
    selector.register(udp, selectors.EVENT_READ, "udp")
    selector.register(bridge.stderr, selectors.EVENT_READ, "log")
    started = time.monotonic()
    sim: subprocess.Popen[bytes] | None = None
    sim_done_at: float | None = None
    next_line = 0.0
    try:
        while True:
            for key, _ in selector.select(timeout=0.1):
                if key.data == "udp":
                    listener.datagram(udp.recv(65_536))
                    continue
                data = os.read(bridge.stderr.fileno(), 65_536)
                if not data:
                    selector.unregister(bridge.stderr)
                listener.log_bytes(data)
                if sim is None and b'"bridge.starting"' in data:
                    sim = subprocess.Popen(
                        sim_cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
                    )
                    started = time.monotonic()
            now = time.monotonic()
            if bridge.poll() is not None:
                print(
                    f"dvlbridge demo: the bridge exited with status {bridge.returncode}",
                    file=sys.stderr,
                )
                sys.stderr.write(listener.log_tail.decode(errors="replace"))
                return sim
            if sim is None:
                if now - started > START_TIMEOUT_S:
                    return None
                continue
            elapsed = now - started
            if elapsed >= next_line:
                _print_line(elapsed, listener)
                next_line += 1.0
            if sim_done_at is None and sim.poll() is not None:
                sim_done_at = now
            if (sim_done_at is not None and now - sim_done_at > DRAIN_S) or (
                elapsed > args.duration + DRAIN_S
            ):
                return sim
    finally:
        selector.close()
