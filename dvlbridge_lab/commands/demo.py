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
to the messages by ``usec``. The processes and the listener are the lab's
harness (:mod:`dvlbridge_lab.harness`).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dvlbridge.geometry import body_to_ned
from dvlbridge.snapir import TEST_TRAJECTORIES, Trajectory, load_trajectory
from dvlbridge_lab.harness import BridgeProcess, MavlinkListener, SimProcess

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
class View:
    """The MAVLink messages received, joined with the bridge's log lines for them by ``usec``."""

    trajectory: Trajectory
    messages: list[Any]
    events: list[dict[str, Any]]

    @property
    def counts(self) -> Counter[str]:
        return Counter(m.get_type() for m in self.messages)

    @property
    def speeds(self) -> list[Any]:
        return [m for m in self.messages if m.get_type() == "VISION_SPEED_ESTIMATE"]

    @property
    def usec_in_order(self) -> bool:
        usec = [m.usec for m in self.speeds]
        return all(b > a for a, b in itertools.pairwise(usec))

    @property
    def logged(self) -> dict[int, tuple[int, str]]:
        """usec -> (ensemble, stage) of every ``velocity.sent`` event."""
        return {
            int(e["usec"]): (int(e["ensemble"]), str(e["stage"]))
            for e in self.events
            if e.get("event") == "velocity.sent"
        }

    @property
    def no_velocity(self) -> int:
        return sum(e.get("event") == "velocity.none" for e in self.events)

    @property
    def errors(self) -> list[dict[str, Any]]:
        return [e for e in self.events if e.get("level") in ("error", "critical")]

    def joined(self) -> list[Sent]:
        logged = self.logged
        out = []
        for msg in self.speeds:
            if msg.usec not in logged:
                continue
            ensemble, stage = logged[msg.usec]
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


def _print_line(elapsed: float, view: View) -> None:
    sent = view.joined()
    if not sent:
        print(f"[{elapsed:4.0f} s] waiting for messages", flush=True)
        return
    last = sent[-1]
    ins, _ = view.truth(last.ensemble)
    err = float(np.linalg.norm(last.ned - ins))
    print(
        f"[{elapsed:4.0f} s] ensemble {last.ensemble:4d} {last.stage:<12} "
        f"NED {_fmt(last.ned)}  truth {_fmt(ins)}  |err| {err:.3f}  sigma {last.sigma:.4f}",
        flush=True,
    )


def _summary(view: View, sim_code: int | None, count: int, args: argparse.Namespace) -> None:
    sent = view.joined()
    print()
    print(f"summary: trajectory {args.trajectory} at {args.speed:g}x")
    c = view.counts
    print(
        f"  MAVLink received: VISION_SPEED_ESTIMATE {c['VISION_SPEED_ESTIMATE']}, "
        f"HEARTBEAT {c['HEARTBEAT']}, STATUSTEXT {c['STATUSTEXT']}; "
        f"usec increasing: {'yes' if view.usec_in_order else 'NO'}"
    )
    decoded = len(view.logged) + view.no_velocity
    print(
        f"  ensembles: {count} sent by the simulator, {decoded} decoded by the bridge "
        f"(it opens the port while the first go by); "
        f"{view.no_velocity} without velocity (fewer than 2 beams)"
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
        truths = [view.truth(s.ensemble) for s in items]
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
    for event in view.errors:
        print(f"  bridge error: {json.dumps(event)}")


def run(args: argparse.Namespace) -> int:
    if args.duration <= 0 or args.speed <= 0:
        print("dvlbridge demo: --duration and --speed must be positive", file=sys.stderr)
        return 2
    trajectory = load_trajectory(args.trajectory)
    count = min(len(trajectory.time), math.ceil(args.duration * args.speed))
    sim_args = [
        *("--trajectory", str(args.trajectory), "--speed", f"{args.speed:g}"),
        *("--count", str(count), "--seed", str(args.seed)),
        *(arg for drop in DROPOUTS for arg in ("--drop", drop)),
    ]
    listener = MavlinkListener(keep_messages=True)
    with tempfile.TemporaryDirectory(prefix="dvlbridge-demo-") as tmp:
        link = Path(tmp) / "dvl"
        bridge = BridgeProcess(
            link,
            listener.url,
            Path(tmp) / "bridge.log",
            ["--attitude", "dvl", "--log-level", "debug"],
            env={"DVLBRIDGE_SERIAL_RECONNECT_MAX_S": "0.1"},  # find the simulator's pty quickly
        )
        print(f"bridge:    {' '.join(bridge.command[2:])}")
        sim: SimProcess | None = None
        try:
            if not bridge.wait_for_event("bridge.starting", START_TIMEOUT_S):
                print("dvlbridge demo: the bridge did not start", file=sys.stderr)
                sys.stderr.write(bridge.log_path.read_text(errors="replace"))
                return 1
            sim = SimProcess(link, sim_args, Path(tmp) / "sim.log")
            print(f"simulator: {' '.join(sim.command[2:])}", flush=True)
            _watch(args, bridge, sim, listener, trajectory)
        finally:
            sim_code = None if sim is None else sim.stop()
            bridge.terminate()
            listener.close()
        view = View(trajectory, listener.messages or [], _events(bridge))
        _summary(view, sim_code, count, args)
    return 0 if view.speeds else 1


def _events(bridge: BridgeProcess) -> list[dict[str, Any]]:
    return [e for e in bridge.log_lines() if isinstance(e, dict)]


def _watch(
    args: argparse.Namespace,
    bridge: BridgeProcess,
    sim: SimProcess,
    listener: MavlinkListener,
    trajectory: Trajectory,
) -> None:
    """Receive until the simulator is done (and a drain after it); print once a second."""
    started = time.monotonic()
    next_line = 0.0
    sim_done_at: float | None = None
    while bridge.running():
        listener.poll(0.1)
        now = time.monotonic()
        elapsed = now - started
        if elapsed >= next_line:
            _print_line(elapsed, View(trajectory, listener.messages or [], _events(bridge)))
            next_line += 1.0
        if sim_done_at is None and not sim.running():
            sim_done_at = now
        if (sim_done_at is not None and now - sim_done_at > DRAIN_S) or (
            elapsed > args.duration + DRAIN_S
        ):
            return
    print(
        f"dvlbridge demo: the bridge exited with status {bridge.proc.returncode}", file=sys.stderr
    )
