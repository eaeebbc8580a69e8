"""Seeded, pure fault injection: beam dropouts and byte-level corruption.

Nothing here touches a clock or a port. Each object takes its own
``numpy.random.Generator``, so a fault stream depends only on the seed and on
the order of calls, and adding one kind of fault never changes another.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dvlbridge.frames import N_BEAMS
from dvlbridge.pd0 import CHECKSUM_BYTES
from dvlbridge.repair.base import PAIRS

#: ``--drop-random``: a random dropout silences one of these beam pairs (0-based) ...
RANDOM_DROP_PAIRS = PAIRS
#: ... for a duration drawn uniformly from this range (seconds of stream time).
RANDOM_DROP_SECONDS = (2.0, 10.0)

#: ``--corrupt``: bytes changed by one "flip" fault (drawn uniformly, inclusive).
FLIP_BYTES = (1, 3)
#: ``--corrupt``: length of the garbage inserted before an ensemble (inclusive).
GARBAGE_BYTES = (1, 64)


@dataclass(frozen=True, slots=True)
class Window:
    """A span of time, ``start <= t < start + duration`` (seconds)."""

    start: float
    duration: float

    def __post_init__(self) -> None:
        if not (self.start >= 0.0 and self.duration > 0.0):
            raise ValueError(f"window needs START >= 0 and DURATION > 0, got {self}")

    @classmethod
    def parse(cls, text: str) -> Window:
        """``"START:DURATION"`` in seconds, e.g. ``"100:30"``."""
        start, sep, duration = text.partition(":")
        if not sep:
            raise ValueError(f"expected START:DURATION, got {text!r}")
        return cls(float(start), float(duration))

    def contains(self, t: float) -> bool:
        return self.start <= t < self.end

    @property
    def end(self) -> float:
        return self.start + self.duration


@dataclass(frozen=True, slots=True)
class DropSpec:
    """``--drop BEAMS@START:DURATION``: beams (0-based) silenced during a window."""

    beams: frozenset[int]
    window: Window

    def __post_init__(self) -> None:
        if not 1 <= len(self.beams) <= N_BEAMS - 1:
            raise ValueError(f"a dropout silences 1-{N_BEAMS - 1} beams, got {len(self.beams)}")
        if not all(0 <= b < N_BEAMS for b in self.beams):
            raise ValueError(f"beam numbers are 1-{N_BEAMS}")

    @classmethod
    def parse(cls, text: str) -> DropSpec:
        """``"1,2@100:30"``: beams 1 and 2 (1-based) from 100 s for 30 s."""
        beams, sep, window = text.partition("@")
        if not sep:
            raise ValueError(f"expected BEAMS@START:DURATION, got {text!r}")
        numbers = [int(b) for b in beams.split(",")]
        if len(set(numbers)) != len(numbers):
            raise ValueError(f"beam listed twice in {beams!r}")
        if not all(1 <= n <= N_BEAMS for n in numbers):
            raise ValueError(f"beam numbers are 1-{N_BEAMS}, got {beams!r}")
        return cls(frozenset(n - 1 for n in numbers), Window.parse(window))


class Dropouts:
    """Which beams are silenced at each ensemble: fixed windows plus random two-beam dropouts.

    Fixed windows (``specs``) are in seconds into the trajectory, so with
    ``--loop`` they recur on every pass. Random dropouts run on stream time:
    at each ensemble with no random dropout under way, one starts with
    probability ``random_p``, on a pair drawn uniformly from
    :data:`RANDOM_DROP_PAIRS`, lasting a duration drawn uniformly from
    :data:`RANDOM_DROP_SECONDS`.

    :meth:`step` must be called once per ensemble, in stream order.
    """

    def __init__(
        self,
        specs: Sequence[DropSpec] = (),
        random_p: float = 0.0,
        rng: np.random.Generator | None = None,
    ) -> None:
        if not 0.0 <= random_p <= 1.0:
            raise ValueError(f"random dropout probability {random_p} outside [0, 1]")
        if random_p > 0.0 and rng is None:
            raise ValueError("random dropouts need a generator")
        self.specs = tuple(specs)
        self.random_p = random_p
        self._rng = rng
        self._random_beams: frozenset[int] = frozenset()
        self._random_until = -np.inf
        self.random_started = 0

    def step(self, trajectory_time: float, stream_time: float) -> frozenset[int]:
        """The beams (0-based) missing from the ensemble at these times."""
        dropped: set[int] = set()
        for spec in self.specs:
            if spec.window.contains(trajectory_time):
                dropped |= spec.beams
        if stream_time >= self._random_until:
            self._random_beams = frozenset()
            if self._rng is not None and self.random_p > 0.0 and self._rng.random() < self.random_p:
                pair = RANDOM_DROP_PAIRS[int(self._rng.integers(len(RANDOM_DROP_PAIRS)))]
                self._random_beams = frozenset(pair)
                self._random_until = stream_time + float(self._rng.uniform(*RANDOM_DROP_SECONDS))
                self.random_started += 1
        return frozenset(dropped | self._random_beams)


class FaultKind(enum.Enum):
    FLIP = "flip"  # bytes of the ensemble changed: it must fail its checksum or header check
    TRUNCATE = "truncate"  # the ensemble cut short, the next one follows at once
    GARBAGE = "garbage"  # random bytes before the ensemble, which itself is intact


@dataclass(frozen=True, slots=True)
class Fault:
    """One injected fault. ``lost``: the ensemble it hit cannot be decoded."""

    index: int  # 0-based position of the ensemble in the stream
    kind: FaultKind

    @property
    def lost(self) -> bool:
        return self.kind is not FaultKind.GARBAGE


def flip_bytes(data: bytes, rng: np.random.Generator) -> bytes:
    """Set clear bits in 1-3 bytes before the checksum.

    Only 0 -> 1 flips: every changed byte grows, so the byte sum changes by
    1..765 and can never match the stored checksum again (mixed-direction
    flips could cancel out and leave a wrong ensemble that passes).
    """
    out = bytearray(data)
    body = len(out) - CHECKSUM_BYTES
    candidates = [i for i in range(body) if out[i] != 0xFF]
    k = min(len(candidates), int(rng.integers(FLIP_BYTES[0], FLIP_BYTES[1] + 1)))
    for i in rng.choice(candidates, size=k, replace=False):
        clear = [1 << b for b in range(8) if not out[i] & (1 << b)]
        subset = int(rng.integers(1, 1 << len(clear)))  # a non-empty subset of the clear bits
        out[i] |= sum(bit for j, bit in enumerate(clear) if subset >> j & 1)
    return bytes(out)


def truncate(data: bytes, rng: np.random.Generator) -> bytes:
    """The first 1 .. len-1 bytes of ``data``."""
    return data[: int(rng.integers(1, len(data)))]


def garbage(rng: np.random.Generator) -> bytes:
    """Random bytes, as line noise between two ensembles."""
    n = int(rng.integers(GARBAGE_BYTES[0], GARBAGE_BYTES[1] + 1))
    return rng.integers(0, 256, size=n, dtype=np.uint8).tobytes()


class Corruptor:
    """``--corrupt P``: with probability P per ensemble, one fault of a kind drawn uniformly."""

    KINDS = tuple(FaultKind)

    def __init__(self, p: float, rng: np.random.Generator) -> None:
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"corruption probability {p} outside [0, 1]")
        self.p = p
        self._rng = rng

    def apply(self, index: int, data: bytes) -> tuple[bytes, Fault | None]:
        """The bytes to send for ensemble ``index`` and the fault injected, if any."""
        if self.p == 0.0 or self._rng.random() >= self.p:
            return data, None
        kind = self.KINDS[int(self._rng.integers(len(self.KINDS)))]
        if kind is FaultKind.FLIP:
            out = flip_bytes(data, self._rng)
        elif kind is FaultKind.TRUNCATE:
            out = truncate(data, self._rng)
        else:
            out = garbage(self._rng) + data
        return out, Fault(index, kind)
