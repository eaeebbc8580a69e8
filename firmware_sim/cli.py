"""``firmware-sim``: replay a Snapir trajectory as a Navigator's PD0 stream.

Stdout carries only pseudo-terminal paths, one line per pty opened (the first
line is the first pty); everything else is logged on stderr.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from dvlbridge.pd0 import encode
from dvlbridge.snapir import TRAJECTORIES, load_trajectory
from firmware_sim.faults import Corruptor, Dropouts, DropSpec, Window
from firmware_sim.outputs import FileOutput, PtyOutput, TcpOutput
from firmware_sim.synth import DEFAULT_ALTITUDE_M, Generators, stream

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
        "Teledyne RDI Navigator, with beam dropouts and byte faults on demand.",
    )
    src = parser.add_argument_group("source")
    src.add_argument(
        "--trajectory",
        type=_trajectory,
        default=DEFAULT_TRAJECTORY,
        help=f"Snapir trajectory 1-13 (default {DEFAULT_TRAJECTORY})",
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
        "--altitude",
        type=float,
        default=DEFAULT_ALTITUDE_M,
        help=f"altitude over the bottom for the beam ranges, m (default {DEFAULT_ALTITUDE_M})",
    )
    out = parser.add_argument_group("outputs (at least one)")
    out.add_argument(
        "--pty", action="store_true", help="stream on a pseudo-terminal; its path is printed"
    )
    out.add_argument("--link", type=Path, help="with --pty: keep a symlink to the pty here")
    out.add_argument(
        "--tcp", type=_host_port, metavar="HOST:PORT", help="serve the stream to TCP clients"
    )
    out.add_argument("--output", type=Path, metavar="FILE", help="write a PD0 file")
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
    pace.add_argument(
        "--log-writes",
        action="store_true",
        help="log each ensemble's number and the CLOCK_MONOTONIC times (ns) just before and "
        "just after the write of its bytes (event ensemble.written), to measure latency "
        "downstream",
    )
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
    return parser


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


def _write(
    data: bytes, pty: PtyOutput | None, tcp: TcpOutput | None, file_out: FileOutput | None
) -> tuple[int, int]:
    """Write ``data`` to every output, the pty first.

    Returns CLOCK_MONOTONIC (ns) just before and just after the pty took the
    bytes (without a pty: around every write). The process can be preempted
    between the write and the second reading, so only the first is sure to
    come before the reader has the bytes.
    """
    began = written = time.monotonic_ns()
    for output in (pty, tcp, file_out):
        if output is not None:
            output.write(data)
            if output is pty:
                written = time.monotonic_ns()
    return began, written if pty is not None else time.monotonic_ns()


async def _run(args: argparse.Namespace) -> int:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)

    rngs = Generators.from_seed(args.seed)
    trajectory = load_trajectory(args.trajectory)
    dropouts = Dropouts(args.drop, args.drop_random, rngs.dropouts)
    corruptor = Corruptor(args.corrupt, rngs.corruption)

    pty: PtyOutput | None = None
    tcp = TcpOutput() if args.tcp else None
    file_out: FileOutput | None = None
    paced = args.speed is not None and (args.pty or tcp is not None)
    sent = faults = 0
    missing = np.zeros(4, dtype=bool)
    try:
        if args.output:
            file_out = FileOutput(args.output)
        if args.pty:
            pty = PtyOutput(args.link, _announce)
            pty.open()
        if tcp is not None:
            await tcp.start(*args.tcp)
        log.info(
            "sim.started",
            trajectory=args.trajectory,
            layout=args.layout,
            seed=args.seed,
            speed=args.speed or "max",
        )
        start = loop.time()
        samples = stream(
            trajectory,
            rngs.beams,
            layout=args.layout,
            dropouts=dropouts,
            altitude_m=args.altitude,
            loop=args.loop,
        )
        for sample in samples:
            if args.count is not None and sample.index >= args.count:
                break
            if paced:
                if not await _sleep_until(stop, start + sample.stream_time / args.speed):
                    break
            elif not await _sleep_until(stop, 0.0):  # unpaced: only yield to the loop
                break
            now_missing = ~np.isfinite(sample.beams)
            if (now_missing != missing).any():
                log.info(
                    "beams.missing_changed",
                    index=sample.index,
                    stream_time=round(sample.stream_time, 2),
                    missing=_beam_list(now_missing),
                )
                missing = now_missing
            if pty is not None:
                unplugged = any(w.contains(sample.stream_time) for w in args.unplug)
                if unplugged and pty.plugged:
                    log.info("pty.unplugged", stream_time=round(sample.stream_time, 2))
                    pty.close()
                elif not unplugged and not pty.plugged:
                    pty.open()
            data, fault = corruptor.apply(sample.index, encode(sample.ensemble))
            if fault is not None:
                faults += 1
                log.info(
                    "fault.injected",
                    index=fault.index,
                    ensemble=sample.ensemble.variable.ensemble_number,
                    kind=fault.kind.value,
                    lost=fault.lost,
                )
            began_ns, written_ns = _write(data, pty, tcp, file_out)
            if args.log_writes:
                log.info(
                    "ensemble.written",
                    ensemble=sample.ensemble.variable.ensemble_number,
                    began_ns=began_ns,
                    written_ns=written_ns,
                    bytes=len(data),
                )
            sent += 1
        if pty is not None and not stop.is_set():
            await _drain(pty, stop)
    except OSError as err:
        log.error("sim.failed", error=str(err))
        return 2
    finally:
        stats: dict[str, int] = {}
        if pty is not None:
            pty.close()
            stats |= pty.stats.prefixed("pty")
        if tcp is not None:
            await tcp.close()
            stats |= tcp.stats.prefixed("tcp")
        if file_out is not None:
            file_out.close()
            stats |= file_out.stats.prefixed("file")
        log.info(
            "sim.stopped",
            ensembles=sent,
            faults=faults,
            random_dropouts=dropouts.random_started,
            **stats,
        )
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
    _configure_logging()
    return asyncio.run(_run(args))


if __name__ == "__main__":
    sys.exit(main())
