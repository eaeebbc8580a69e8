"""``firmware-sim``: replay a Snapir trajectory as a Navigator's PD0 stream, or a recorded PD0 file.

A simulated trajectory answers the command interface on its pty and TCP
connections (:mod:`firmware_sim.commands`); a replayed file sends its bytes
unchanged and ignores what it receives. Stdout carries only pseudo-terminal
paths, one line per pty opened (the first line is the first pty); everything
else is logged on stderr.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import logging
import signal
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from dvlbridge.frames import CoordinateSystem, Ensemble
from dvlbridge.pd0 import encode
from dvlbridge.snapir import TRAJECTORIES, load_trajectory
from firmware_sim.commands import COORDINATE_BITS, CommandInterpreter, Settings
from firmware_sim.faults import Corruptor, Dropouts, DropSpec, Window
from firmware_sim.outputs import FileOutput, PtyOutput, TcpOutput
from firmware_sim.replay import pieces, timeline
from firmware_sim.synth import (
    DEFAULT_ALTITUDE_M,
    START_TIME,
    Generators,
    Sample,
    in_coordinates,
    stream,
)

log = structlog.get_logger("firmware_sim")

DEFAULT_TRAJECTORY = 12
#: At the end of a finite run, wait at most this long (wall seconds) for the
#: reader to take what is still in the pty before hanging up.
DRAIN_TIMEOUT_S = 2.0
_DRAIN_POLL_S = 0.02


def _probability(text: str) -> float:
    p = float(text)
    if not 0.0 <= p <= 1.0:
        raise argparse.ArgumentTypeError(f"probability {text} outside [0, 1]")
    return p


def _speed(text: str) -> float | None:
    """A positive factor, or ``max`` (returned as None) for no pacing."""
    if text == "max":
        return None
    factor = float(text)
    if not factor > 0.0:
        raise argparse.ArgumentTypeError(f"speed {text} must be > 0 or 'max'")
    return factor


def _positive_int(text: str) -> int:
    n = int(text)
    if n < 1:
        raise argparse.ArgumentTypeError(f"{text} must be >= 1")
    return n


def _trajectory(text: str) -> int:
    n = int(text)
    if n not in TRAJECTORIES:
        raise argparse.ArgumentTypeError(f"trajectory {text} not in 1-13")
    return n


def _coordinates(text: str) -> CoordinateSystem:
    try:
        return CoordinateSystem[text.upper()]
    except KeyError:
        raise argparse.ArgumentTypeError(
            f"coordinates {text!r} not one of beam, instrument, ship, earth"
        ) from None


def _host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or int(port) > 65_535:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host.strip("[]") or "127.0.0.1", int(port)


def _argument(parse: Any) -> Any:
    """Wrap a ``ValueError``-raising parser for argparse's error message."""

    def wrapped(text: str) -> Any:
        try:
            return parse(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from err

    wrapped.__name__ = getattr(parse, "__name__", "value")
    return wrapped


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="firmware-sim",
        description="Replay a Snapir AUV trajectory as the PD0 bottom-track stream of a "
        "Teledyne RDI Navigator, with beam dropouts and byte faults on demand, answering "
        "TRDI-style commands (===, CR, EX, BP, TE, TP, TS, CS) on its pty and TCP "
        "connections; or replay a recorded PD0 file unchanged (--replay).",
    )
    _source_arguments(parser)
    _output_arguments(parser)
    _pace_arguments(parser)
    _fault_arguments(parser)
    return parser


def _source_arguments(parser: argparse.ArgumentParser) -> None:
    """What is streamed: a trajectory (and how the head sees it) or a file."""
    src = parser.add_argument_group("source")
    src.add_argument(
        "--trajectory",
        type=_trajectory,
        default=DEFAULT_TRAJECTORY,
        help=f"Snapir trajectory 1-13 (default {DEFAULT_TRAJECTORY})",
    )
    src.add_argument(
        "--replay",
        type=Path,
        metavar="FILE",
        help="send this PD0 file unchanged (junk included), paced by its ensembles' clock, "
        "instead of a trajectory",
    )
    src.add_argument("--seed", type=int, default=0, help="seed of beam noise and faults")
    src.add_argument(
        "--layout",
        choices=("paper", "janus"),
        default="paper",
        help="beam layout: the paper's (identity mounting) or an RDI Janus head mounted "
        "down, beam 3 forward (mounting roll 180, pitch 0, yaw 90)",
    )
    src.add_argument(
        "--coordinates",
        type=_coordinates,
        default=CoordinateSystem.BEAM,
        metavar="{beam,instrument,ship,earth}",
        help="coordinate system of the bottom-track velocities at start (TRDI EX; the "
        "command interface can change it); anything but beam needs --layout janus",
    )
    src.add_argument(
        "--altitude",
        type=float,
        default=DEFAULT_ALTITUDE_M,
        help=f"altitude over the bottom for the beam ranges, m (default {DEFAULT_ALTITUDE_M})",
    )


def _output_arguments(parser: argparse.ArgumentParser) -> None:
    """Where the stream goes."""
    out = parser.add_argument_group("outputs (at least one)")
    out.add_argument(
        "--pty", action="store_true", help="stream on a pseudo-terminal; its path is printed"
    )
    out.add_argument("--link", type=Path, help="with --pty: keep a symlink to the pty here")
    out.add_argument(
        "--tcp", type=_host_port, metavar="HOST:PORT", help="serve the stream to TCP clients"
    )
    out.add_argument("--output", type=Path, metavar="FILE", help="write a PD0 file")


def _pace_arguments(parser: argparse.ArgumentParser) -> None:
    """How fast and how long."""
    pace = parser.add_argument_group("pace")
    pace.add_argument(
        "--speed",
        type=_speed,
        default=1.0,
        help="replay speed factor on the recorded timestamps, or 'max' for no pacing "
        "(default 1 = real time); a run with only --output is never paced",
    )
    pace.add_argument("--loop", action="store_true", help="repeat the trajectory forever")
    pace.add_argument("--count", type=_positive_int, help="stop after N ensembles")


def _fault_arguments(parser: argparse.ArgumentParser) -> None:
    """Beam dropouts, byte faults and hang-ups."""
    faults = parser.add_argument_group("faults")
    faults.add_argument(
        "--drop",
        type=_argument(DropSpec.parse),
        action="append",
        default=[],
        metavar="BEAMS@START:DURATION",
        help="drop 1-3 beams (1-based) from START for DURATION seconds into the trajectory, "
        "e.g. 1,2@100:30; repeatable; recurs on every --loop pass",
    )
    faults.add_argument(
        "--drop-random",
        type=_probability,
        default=0.0,
        metavar="P",
        help="per ensemble without a random dropout under way, the probability of starting "
        "one: a uniformly drawn pair of beams for 2-10 s",
    )
    faults.add_argument(
        "--corrupt",
        type=_probability,
        default=0.0,
        metavar="P",
        help="per ensemble, the probability of a fault: flipped bytes, truncation, or "
        "garbage before it (kind drawn uniformly)",
    )
    faults.add_argument(
        "--unplug",
        type=_argument(Window.parse),
        action="append",
        default=[],
        metavar="START:DURATION",
        help="with --pty: hang up the pty and remove --link at START seconds of stream time, "
        "open a fresh pty DURATION later; repeatable",
    )


def _configure_logging() -> None:
    structlog.configure(
        processors=[
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            structlog.processors.KeyValueRenderer(key_order=["timestamp", "level", "event"]),
        ],
        wrapper_class=structlog.make_filtering_bound_logger(logging.INFO),
        logger_factory=structlog.PrintLoggerFactory(sys.stderr),
        cache_logger_on_first_use=True,
    )


def _announce(path: str) -> None:
    sys.stdout.write(path + "\n")
    sys.stdout.flush()


async def _sleep_until(stop: asyncio.Event, deadline: float) -> bool:
    """Wait until the loop clock reaches ``deadline``; False if stopped first."""
    delay = deadline - asyncio.get_running_loop().time()
    if delay <= 0:
        await asyncio.sleep(0)  # let clients and signal handlers run
        return not stop.is_set()
    try:
        await asyncio.wait_for(stop.wait(), delay)
    except TimeoutError:
        return True
    return False


def _beam_list(mask: np.ndarray) -> list[int]:
    return [int(i) + 1 for i in np.flatnonzero(mask)]


async def _drain(pty: PtyOutput, stop: asyncio.Event) -> None:
    """Give the reader time to take the last bytes before hanging up.

    The kernel moves written bytes to the reader's queue asynchronously, so a
    single empty reading right after a write proves nothing: wait for two.
    """
    loop = asyncio.get_running_loop()
    deadline = loop.time() + DRAIN_TIMEOUT_S
    empty = 0
    while empty < 2 and loop.time() < deadline:
        if not await _sleep_until(stop, loop.time() + _DRAIN_POLL_S):
            return
        empty = empty + 1 if pty.unread() == 0 else 0


class _Station:
    """The outputs, the command interface between them and the host, and the counters."""

    def __init__(self, args: argparse.Namespace, interpreter: CommandInterpreter | None) -> None:
        self.args = args
        self.interpreter = interpreter
        self.pty: PtyOutput | None = None
        self.tcp = TcpOutput(self._on_input) if args.tcp else None
        self.file: FileOutput | None = None
        self.sent = 0
        self.pinging = asyncio.Event()
        self.pinging.set()

    async def open(self) -> None:
        if self.args.output:
            self.file = FileOutput(self.args.output)
        if self.args.pty:
            self.pty = PtyOutput(self.args.link, _announce, self._on_input)
            self.pty.open()
        if self.tcp is not None:
            await self.tcp.start(*self.args.tcp)

    @property
    def paced(self) -> bool:
        return self.args.speed is not None and (self.pty is not None or self.tcp is not None)

    def _on_input(self, data: bytes) -> None:
        if self.interpreter is None:
            return
        reply = self.interpreter.feed(data)
        if self.interpreter.pinging != self.pinging.is_set():
            log.info("sim.pinging", pinging=self.interpreter.pinging)
            if self.interpreter.pinging:
                self.pinging.set()
            else:
                self.pinging.clear()
        for output in (self.pty, self.tcp):
            if output is not None and reply:
                output.write(reply)

    def unplug_at(self, stream_time: float) -> None:
        """Hang up or reopen the pty for the ``--unplug`` windows."""
        if self.pty is None:
            return
        unplugged = any(w.contains(stream_time) for w in self.args.unplug)
        if unplugged and self.pty.plugged:
            log.info("pty.unplugged", stream_time=round(stream_time, 2))
            self.pty.close()
        elif not unplugged and not self.pty.plugged:
            self.pty.open()

    async def wait_pinging(self, stop: asyncio.Event) -> float | None:
        """Wait while the command interface has stopped pinging: the time waited, None if stopped.

        The stream (its clock, the trajectory and the fault windows) stands still meanwhile.
        """
        if self.pinging.is_set():
            return 0.0
        loop = asyncio.get_running_loop()
        since = loop.time()
        stopping = asyncio.ensure_future(stop.wait())
        resumed = asyncio.ensure_future(self.pinging.wait())
        await asyncio.wait((stopping, resumed), return_when=asyncio.FIRST_COMPLETED)
        for task in (stopping, resumed):
            task.cancel()
        return None if stop.is_set() else loop.time() - since

    def send(self, data: bytes) -> None:
        for output in (self.pty, self.tcp, self.file):
            if output is not None:
                output.write(data)
        self.sent += 1

    async def close(self, stop: asyncio.Event) -> dict[str, int]:
        stats: dict[str, int] = {"ensembles": self.sent}
        if self.pty is not None:
            if not stop.is_set():
                await _drain(self.pty, stop)
            self.pty.close()
            stats |= self.pty.stats.prefixed("pty")
        if self.tcp is not None:
            await self.tcp.close()
            stats |= self.tcp.stats.prefixed("tcp")
        if self.file is not None:
            self.file.close()
            stats |= self.file.stats.prefixed("file")
        if self.interpreter is not None:
            stats |= {"breaks": self.interpreter.breaks, "commands": self.interpreter.commands}
        return stats


async def _wait_turn(station: _Station, stop: asyncio.Event, start: float, t: float) -> bool:
    """Wait until stream time ``t`` is due (only yield when unpaced); False if stopped."""
    if station.paced:
        return await _sleep_until(stop, start + t / station.args.speed)
    return await _sleep_until(stop, 0.0)


@dataclass
class _StreamClock:
    """Stream time of the ensemble being sent: the command interface's clock."""

    now: float = 0.0

    def __call__(self) -> float:
        return self.now


async def _simulate(
    args: argparse.Namespace, station: _Station, clock: _StreamClock, stop: asyncio.Event
) -> dict[str, int]:
    """Stream the trajectory; returns the fault counters."""
    rngs = Generators.from_seed(args.seed)
    dropouts = Dropouts(args.drop, args.drop_random, rngs.dropouts)
    corruptor = Corruptor(args.corrupt, rngs.corruption)
    samples = stream(
        load_trajectory(args.trajectory),
        rngs.beams,
        layout=args.layout,
        dropouts=dropouts,
        altitude_m=args.altitude,
        loop=args.loop,
    )
    start = asyncio.get_running_loop().time()
    faults = 0
    missing = np.zeros(4, dtype=bool)
    for sample in samples:
        if args.count is not None and sample.index >= args.count:
            break
        if not await _wait_turn(station, stop, start, sample.stream_time):
            break
        paused = await station.wait_pinging(stop)
        if paused is None:
            break
        start += paused
        clock.now = sample.stream_time
        now_missing = ~np.isfinite(sample.beams)
        if (now_missing != missing).any():
            log.info(
                "beams.missing_changed",
                index=sample.index,
                stream_time=round(sample.stream_time, 2),
                missing=_beam_list(now_missing),
            )
            missing = now_missing
        station.unplug_at(sample.stream_time)
        data, fault = corruptor.apply(sample.index, encode(_as_configured(sample, station)))
        if fault is not None:
            faults += 1
            log.info(
                "fault.injected",
                index=fault.index,
                ensemble=sample.ensemble.variable.ensemble_number,
                kind=fault.kind.value,
                lost=fault.lost,
            )
        station.send(data)
    return {"faults": faults, "random_dropouts": dropouts.random_started}


def _as_configured(sample: Sample, station: _Station) -> Ensemble:
    """The sample in the coordinates and with the clock the command interface has set."""
    interpreter = station.interpreter
    assert interpreter is not None
    ensemble = sample.ensemble
    variable = dataclasses.replace(ensemble.variable, time=interpreter.rtc())
    ensemble = dataclasses.replace(ensemble, variable=variable)
    return in_coordinates(ensemble, interpreter.settings.coord_transform)


async def _replay(
    args: argparse.Namespace, station: _Station, stop: asyncio.Event
) -> dict[str, int]:
    """Stream the recorded file unchanged; returns how many pieces held no good ensemble."""
    schedule = pieces(args.replay.read_bytes())
    start = asyncio.get_running_loop().time()
    ensembles = junk = 0
    for piece in timeline(schedule, loop=args.loop):
        if args.count is not None and ensembles >= args.count:
            break
        if not await _wait_turn(station, stop, start, piece.time):
            break
        station.unplug_at(piece.time)
        station.send(piece.data)
        ensembles += piece.ensembles
        junk += 1 - piece.ensembles
    return {"faults": 0, "junk_pieces": junk}


async def _run(args: argparse.Namespace) -> int:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    interpreter = None
    clock = _StreamClock()
    if args.replay is None:
        interpreter = CommandInterpreter(
            Settings(coord_transform=COORDINATE_BITS[args.coordinates]),
            clock,
            START_TIME,
            transformed_ok=args.layout == "janus",
        )
    station = _Station(args, interpreter)
    stats: dict[str, int] = {}
    try:
        await station.open()
        log.info(
            "sim.started",
            source=str(args.replay) if args.replay else f"trajectory {args.trajectory}",
            layout=args.layout,
            coordinates=args.coordinates.name.lower(),
            seed=args.seed,
            speed=args.speed or "max",
        )
        if args.replay is None:
            stats |= await _simulate(args, station, clock, stop)
        else:
            stats |= await _replay(args, station, stop)
    except OSError as err:
        log.error("sim.failed", error=str(err))
        return 2
    finally:
        stats |= await station.close(stop)
        log.info("sim.stopped", **stats)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not (args.pty or args.tcp or args.output):
        parser.error("give at least one output: --pty, --tcp HOST:PORT or --output FILE")
    if args.link and not args.pty:
        parser.error("--link needs --pty")
    if args.unplug and not args.pty:
        parser.error("--unplug needs --pty")
    if args.coordinates is not CoordinateSystem.BEAM and args.layout != "janus":
        parser.error("--coordinates other than beam need --layout janus (an RDI head)")
    if args.replay is not None and (args.drop or args.drop_random or args.corrupt):
        parser.error("--replay sends the file unchanged: no --drop, --drop-random or --corrupt")
    _configure_logging()
    return asyncio.run(_run(args))


if __name__ == "__main__":
    sys.exit(main())
