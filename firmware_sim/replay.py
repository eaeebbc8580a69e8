"""A recorded PD0 file cut into the pieces a replay sends, each at its recorded time (pure).

The bytes go out exactly as recorded, junk included: the decoder is used only
to find where each ensemble ends and what its real-time clock says. Junk and
broken ensembles travel with the next good ensemble (or, at the end of the
file, with the last one); a file without one good ensemble is a single piece
at time 0.

Times are seconds since the first ensemble's clock. A clock that steps back
sends its ensemble at once, and a gap longer than :data:`MAX_GAP_S` (a
recording paused and resumed) is shortened to it, so a replay never stalls.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime

import numpy as np

from dvlbridge.frames import Ensemble
from dvlbridge.pd0 import CHECKSUM_BYTES, Pd0Decoder

#: Longest pause (recorded seconds) kept between two ensembles.
MAX_GAP_S = 10.0


@dataclass(frozen=True)
class Piece:
    """Bytes sent together, ``time`` recorded seconds after the first ensemble."""

    time: float
    data: bytes
    ensembles: int  # good ensembles in it (0 or 1)


def _boundaries(data: bytes) -> Iterator[tuple[int, datetime | None]]:
    """(end offset, RTC) of every decoder event; RTC None for an error's bytes."""
    decoder = Pd0Decoder()
    decoder.feed(data)
    start = 0
    for event in decoder.events():
        if isinstance(event, Ensemble):
            (length,) = struct.unpack_from("<H", data, start + 2)
            start += length + CHECKSUM_BYTES
            yield start, event.variable.time
        else:
            start = event.offset + event.skipped
            yield start, None


def pieces(data: bytes) -> list[Piece]:
    """The whole file as timed pieces; their bytes joined give ``data`` back exactly."""
    out: list[Piece] = []
    first: datetime | None = None
    elapsed = 0.0
    previous: datetime | None = None
    cut = 0
    for end, rtc in _boundaries(data):
        if rtc is None:
            continue
        if first is None:
            first = previous = rtc
        assert previous is not None
        step = (rtc - previous).total_seconds()
        elapsed += min(max(step, 0.0), MAX_GAP_S)
        previous = rtc
        out.append(Piece(elapsed, data[cut:end], 1))
        cut = end
    if cut < len(data):
        out.append(Piece(elapsed, data[cut:], 0))
    return out


def loop_period(schedule: list[Piece]) -> float:
    """Recorded time between two passes of ``--loop``: the file plus one median step."""
    times = np.array([p.time for p in schedule if p.ensembles])
    step = float(np.median(np.diff(times))) if len(times) > 1 else 1.0
    return (float(times[-1]) if len(times) else 0.0) + max(step, 0.0)


def timeline(schedule: list[Piece], *, loop: bool = False) -> Iterator[Piece]:
    """The pieces with their stream times, passes repeated forever with ``loop``."""
    period = loop_period(schedule)
    rep = 0
    while True:
        for piece in schedule:
            yield Piece(rep * period + piece.time, piece.data, piece.ensembles)
        if not loop or not schedule:
            return
        rep += 1
