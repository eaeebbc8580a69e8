"""``dvlbridge fuzz``: property-based fuzzing of the PD0 decoder (``--target mavlink``: of
the MAVLink input, see :mod:`dvlbridge_lab.mavlink_fuzz`).

The decoder's contract: any bytes, cut into chunks anywhere, yield
:class:`~dvlbridge.frames.Ensemble` and :class:`~dvlbridge.pd0.DecodeError`
values and nothing else. The inputs are random bytes, and runs of real
ensembles (``data/pd0/vmdas02_os.ENR``) or of encoder output (the bytes the
frame simulator sends) damaged by mutations: bit flips, byte writes,
deletions, insertions, duplicated spans, truncations, stray sync markers,
rewritten offset tables. Some damaged ensembles get their length and checksum
repaired, so that the damage reaches the block parser instead of stopping at
the checksum. Garbage may sit between ensembles.

:func:`check_case` runs one input and returns the broken invariants:

* the events are ensembles and decode errors only;
* chunking changes nothing: the ensembles and the bytes skipped are those of
  the whole input fed at once (this holds for streams in which no
  checksum-valid ensemble lies inside another; the mutations here cannot
  build one);
* the errors are ordered, non-empty and do not overlap;
* after ``close()`` nothing is left buffered and every byte was counted;
* every decoded ensemble encodes and decodes back to itself.

Anything raised on the way is an *unexpected exception*. hypothesis is a
``test`` extra; this command needs it installed.
"""

from __future__ import annotations

import argparse
import importlib.util
import itertools
import struct
import sys
import time
import traceback
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dvlbridge.frames import (
    Ensemble,
)
from dvlbridge.pd0 import (
    CHECKSUM_BYTES,
    DecodeError,
    Pd0Decoder,
    checksum,
    decode_all,
    encode,
    split_ensembles,
)
from dvlbridge.resources import data_dir
from dvlbridge.snapir import load_trajectory
from dvlbridge_lab import mavlink_fuzz
from dvlbridge_lab.mavlink_fuzz import LinkCase
from firmware_sim.faults import Dropouts
from firmware_sim.synth import stream

if TYPE_CHECKING:
    from hypothesis.strategies import DrawFn, SearchStrategy

#: A recording whose every ensemble is valid (data/README.md).
REAL_RECORDING = ("pd0", "vmdas02_os.ENR")
#: The encoder writes at most this much more than the decoder reads (full-size
#: leaders and bottom track), so re-encoding a decoded ensemble may exceed the
#: decoder's default length cap; the round trip uses the PD0 field's limit.
ROUND_TRIP_MAX_LENGTH = 0xFFFF
SIMULATOR_SEED = 5


@dataclass(frozen=True)
class FuzzCase:
    """One input: the bytes, where they are cut into chunks, and what they were made from."""

    data: bytes
    cuts: tuple[int, ...]
    source: str

    def chunks(self) -> list[bytes]:
        bounds = [0, *sorted(c for c in self.cuts if 0 < c < len(self.data)), len(self.data)]
        return [self.data[a:b] for a, b in itertools.pairwise(bounds)]


@dataclass(frozen=True)
class Outcome:
    """What the decoder made of one feeding of a case."""

    ensembles: list[Ensemble]
    errors: list[DecodeError]
    others: list[object]
    bytes_in: int
    bytes_skipped: int
    buffered: int


def feed(chunks: Sequence[bytes]) -> Outcome:
    """Feed ``chunks`` one by one, draining events after each, then close."""
    decoder = Pd0Decoder()
    events: list[object] = []
    for chunk in chunks:
        decoder.feed(chunk)
        events.extend(decoder.events())
    tail = decoder.close()
    if tail is not None:
        events.append(tail)
    return Outcome(
        ensembles=[e for e in events if isinstance(e, Ensemble)],
        errors=[e for e in events if isinstance(e, DecodeError)],
        others=[e for e in events if not isinstance(e, Ensemble | DecodeError)],
        bytes_in=decoder.stats.bytes_in,
        bytes_skipped=decoder.stats.bytes_skipped,
        buffered=decoder.buffered,
    )


def check_case(case: FuzzCase) -> tuple[Outcome, list[str]]:
    """Run one case: the outcome of feeding it whole, and the invariants it breaks."""
    whole = feed([case.data])
    chunked = feed(case.chunks())
    problems: list[str] = []
    for name, outcome in (("whole", whole), ("chunked", chunked)):
        if outcome.others:
            problems.append(f"{name}: events of type {type(outcome.others[0]).__name__}")
        if outcome.buffered or outcome.bytes_in != len(case.data):
            problems.append(f"{name}: {outcome.buffered} bytes left, {outcome.bytes_in} counted")
        if sum(e.skipped for e in outcome.errors) != outcome.bytes_skipped:
            problems.append(f"{name}: skipped bytes differ from the errors' total")
        end = 0
        for err in outcome.errors:
            if err.skipped < 1 or err.offset < end:
                problems.append(f"{name}: error {err} overlaps or is empty")
                break
            end = err.offset + err.skipped
    if chunked.ensembles != whole.ensembles:
        problems.append(
            f"chunking changed the ensembles: {len(whole.ensembles)} whole, "
            f"{len(chunked.ensembles)} chunked"
        )
    if chunked.bytes_skipped != whole.bytes_skipped:
        problems.append(
            f"chunking changed the bytes skipped: {whole.bytes_skipped} -> {chunked.bytes_skipped}"
        )
    for ensemble in whole.ensembles:
        events, _ = decode_all(encode(ensemble), max_length=ROUND_TRIP_MAX_LENGTH)
        if events != [ensemble]:
            problems.append(f"ensemble {ensemble.variable.ensemble_number} does not round-trip")
            break
    return whole, problems


# -- seeds ------------------------------------------------------------------


@cache
def real_ensembles() -> tuple[bytes, ...]:
    path: Path = data_dir().joinpath(*REAL_RECORDING)
    return tuple(split_ensembles(path.read_bytes()))


@cache
def simulator_ensembles() -> tuple[bytes, ...]:
    """What ``firmware-sim`` sends for Snapir trajectory 1, with random two-beam dropouts."""
    rng = np.random.default_rng(SIMULATOR_SEED)
    dropouts = Dropouts(random_p=0.2, rng=rng)
    samples = stream(load_trajectory(1), rng, layout="janus", dropouts=dropouts)
    return tuple(encode(sample.ensemble) for sample in samples)


# -- mutations --------------------------------------------------------------

#: (operation, position, size, value bytes); position and size are reduced modulo the buffer.
Mutation = tuple[str, int, int, bytes]


def _flip(buf: bytearray, pos: int, size: int, value: bytes) -> None:
    buf[pos] ^= 1 << (size % 8)


def _write(buf: bytearray, pos: int, size: int, value: bytes) -> None:
    buf[pos : pos + len(value)] = value[: len(buf) - pos]


def _delete(buf: bytearray, pos: int, size: int, value: bytes) -> None:
    del buf[pos : pos + 1 + size % 64]


def _insert(buf: bytearray, pos: int, size: int, value: bytes) -> None:
    buf[pos:pos] = value


def _duplicate(buf: bytearray, pos: int, size: int, value: bytes) -> None:
    span = buf[pos : pos + 1 + size % 256]
    buf[pos:pos] = span


def _truncate(buf: bytearray, pos: int, size: int, value: bytes) -> None:
    del buf[pos:]


def _sync(buf: bytearray, pos: int, size: int, value: bytes) -> None:
    buf[pos:pos] = b"\x7f\x7f" + value[:4]


def _data_types(buf: bytearray, pos: int, size: int, value: bytes) -> None:
    if len(buf) > 5:
        buf[5] = size % 40


def _offset(buf: bytearray, pos: int, size: int, value: bytes) -> None:
    """Rewrite one entry of the offset table: anywhere, or next to another entry.

    Offsets a few bytes apart make blocks of odd lengths, down to one byte.
    """
    n_types = buf[5] if len(buf) > 5 else 0
    if not n_types or 6 + 2 * n_types > len(buf):
        return
    table = list(struct.unpack_from(f"<{n_types}H", buf, 6))
    target = size % len(buf) if size % 2 else table[(size >> 1) % n_types] + (size >> 4) % 7 - 3
    table[pos % n_types] = target % 0x10000
    struct.pack_into(f"<{n_types}H", buf, 6, *table)


MUTATIONS: dict[str, Callable[[bytearray, int, int, bytes], None]] = {
    "flip": _flip,
    "write": _write,
    "delete": _delete,
    "insert": _insert,
    "duplicate": _duplicate,
    "truncate": _truncate,
    "sync": _sync,
    "data_types": _data_types,
    "offset": _offset,
}


def mutate(raw: bytes, mutations: Sequence[Mutation]) -> bytearray:
    buf = bytearray(raw)
    for op, pos, size, value in mutations:
        if buf:
            MUTATIONS[op](buf, pos % len(buf), size, value)
    return buf


def repair(buf: bytearray) -> bytes:
    """Make a damaged ensemble's length field and checksum match its bytes again."""
    body = bytes(buf[:-CHECKSUM_BYTES]) if len(buf) > CHECKSUM_BYTES + 4 else bytes(buf)
    if len(body) < 4:
        return body
    body = body[:2] + struct.pack("<H", len(body)) + body[4:]
    return body + struct.pack("<H", checksum(body))


# -- hypothesis strategies ----------------------------------------------------


def cases() -> SearchStrategy[FuzzCase]:
    """The hypothesis strategy of fuzz inputs (hypothesis is imported here: a test extra)."""
    from hypothesis import strategies as st  # noqa: PLC0415 (a test extra)
    from support.strategies import ensembles  # noqa: PLC0415 (needs hypothesis)

    mutation = st.tuples(
        st.sampled_from(sorted(MUTATIONS)),
        st.integers(0, 1 << 16),
        st.integers(0, 1 << 16),
        st.binary(min_size=1, max_size=8),
    )

    @st.composite
    def encoded_ensemble(draw: DrawFn) -> bytes:
        """What the frame simulator sends: any valid ensemble, through the one encoder."""
        return encode(draw(ensembles()))

    def draw_cuts(draw: DrawFn, size: int) -> tuple[int, ...]:
        return tuple(draw(st.lists(st.integers(0, size), max_size=24)))

    @st.composite
    def run_of(draw: DrawFn, seeds: Sequence[bytes]) -> list[bytes]:
        start = draw(st.integers(0, len(seeds) - 1))
        count = draw(st.integers(1, 3))
        return list(seeds[start : start + count])

    @st.composite
    def damaged_stream(draw: DrawFn, frames: SearchStrategy[list[bytes]], source: str) -> FuzzCase:
        parts: list[bytes] = []
        for raw in draw(frames):
            buf = mutate(raw, draw(st.lists(mutation, max_size=3)))
            parts.append(repair(buf) if draw(st.booleans()) else bytes(buf))
            if draw(st.integers(0, 3)) == 0:
                parts.append(draw(st.binary(min_size=1, max_size=64)))
        data = bytes(mutate(b"".join(parts), draw(st.lists(mutation, max_size=2))))
        return FuzzCase(data, draw_cuts(draw, len(data)), source)

    @st.composite
    def random_bytes(draw: DrawFn) -> FuzzCase:
        data = draw(st.binary(max_size=2048))
        return FuzzCase(data, draw_cuts(draw, len(data)), "random")

    return st.one_of(
        random_bytes(),
        damaged_stream(run_of(real_ensembles()), "real"),
        damaged_stream(run_of(simulator_ensembles()), "simulator"),
        damaged_stream(st.lists(encoded_ensemble(), min_size=1, max_size=4), "encoded"),
    )


# -- the command ----------------------------------------------------------------


CaseCheck = Callable[[Any], tuple[dict[str, int], list[str]]]


def check_pd0(case: FuzzCase) -> tuple[dict[str, int], list[str]]:
    """:func:`check_case` as counts (ensembles, decode errors) and problems."""
    outcome, problems = check_case(case)
    return {"ensembles": len(outcome.ensembles), "decode_errors": len(outcome.errors)}, problems


@dataclass(frozen=True)
class Target:
    """What ``--target`` fuzzes: its cases, the check of one, and the saved inputs' suffix."""

    cases: Callable[[], SearchStrategy[Any]]
    check: CaseCheck
    suffix: str


TARGETS = {
    "pd0": Target(cases, check_pd0, ".pd0"),
    "mavlink": Target(mavlink_fuzz.link_cases, mavlink_fuzz.check_link_case, ".mavlink"),
}


@dataclass
class Findings:
    """Counts over a fuzz run, and the shortest input per distinct failure."""

    check: CaseCheck = check_pd0
    tried: int = 0
    by_source: dict[str, int] = field(default_factory=dict)
    counts: Counter[str] = field(default_factory=Counter)
    exceptions: dict[str, Any] = field(default_factory=dict)
    violations: dict[str, Any] = field(default_factory=dict)

    def record(self, case: FuzzCase | LinkCase) -> None:
        self.tried += 1
        self.by_source[case.source] = self.by_source.get(case.source, 0) + 1
        try:
            counts, problems = self.check(case)
        except Exception as err:  # the finding this command exists for
            frame = traceback.extract_tb(err.__traceback__)[-1]
            key = f"{type(err).__name__}: {err} at {Path(frame.filename).name}:{frame.lineno}"
            self._keep(self.exceptions, key, case)
            return
        self.counts.update(counts)
        for problem in problems:
            self._keep(self.violations, problem.split(":")[0], case)

    @staticmethod
    def _keep(table: dict[str, Any], key: str, case: FuzzCase | LinkCase) -> None:
        if key not in table or len(case.data) < len(table[key].data):
            table[key] = case


def fuzz(
    examples: int,
    seconds: float | None,
    seed: int | None,
    batch: int = 500,
    target: Target = TARGETS["pd0"],
) -> Findings:
    """Run hypothesis-generated cases until ``examples`` are tried or ``seconds`` pass."""
    from hypothesis import HealthCheck, Phase, given, settings  # noqa: PLC0415 (a test extra)
    from hypothesis import seed as hypothesis_seed  # noqa: PLC0415

    strategy = target.cases()
    findings = Findings(target.check)
    deadline = None if seconds is None else time.monotonic() + seconds
    round_number = 0
    while findings.tried < examples and (deadline is None or time.monotonic() < deadline):
        n = min(batch, examples - findings.tried)

        @settings(
            max_examples=n,
            database=None,
            deadline=None,
            phases=[Phase.generate],
            suppress_health_check=list(HealthCheck),
        )
        @given(strategy)
        def one(case: FuzzCase | LinkCase) -> None:
            if deadline is None or time.monotonic() < deadline:
                findings.record(case)

        if seed is not None:
            one = hypothesis_seed(seed + round_number)(one)
        one()
        round_number += 1
    return findings


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--examples", type=int, default=100_000, help="inputs to try (default 100000)"
    )
    parser.add_argument("--seconds", type=float, default=None, help="stop after this long")
    parser.add_argument("--seed", type=int, default=None, help="seed, for a repeatable run")
    parser.add_argument(
        "--save", type=Path, default=None, help="directory to write failing inputs to"
    )
    parser.add_argument(
        "--target",
        choices=sorted(TARGETS),
        default="pd0",
        help="pd0: the PD0 decoder (default); mavlink: the MAVLink input (trust and signing)",
    )


def _report(findings: Findings, elapsed: float, save: Path | None, suffix: str) -> None:
    sources = " ".join(f"{k}={v}" for k, v in sorted(findings.by_source.items()))
    counts = " ".join(f"{k}={v}" for k, v in sorted(findings.counts.items()))
    print(f"inputs={findings.tried} ({sources}) {counts} seconds={elapsed:.1f}")
    print(f"unexpected_exceptions={len(findings.exceptions)}")
    print(f"invariant_violations={len(findings.violations)}")
    failures = [("exception", findings.exceptions), ("violation", findings.violations)]
    for n, (kind, key, case) in enumerate(
        (kind, key, case) for kind, table in failures for key, case in table.items()
    ):
        print(f"  {kind}: {key} ({case.source}, {len(case.data)} bytes, cuts {list(case.cuts)})")
        if len(case.data) <= 128:
            print(f"    input: {case.data.hex()}")
        if save is not None:
            save.mkdir(parents=True, exist_ok=True)
            (save / f"{kind}-{n}{suffix}").write_bytes(case.data)


def run(args: argparse.Namespace) -> int:
    if importlib.util.find_spec("hypothesis") is None:
        print("dvlbridge fuzz needs hypothesis: pip install 'dvlbridge[test]'", file=sys.stderr)
        return 2
    start = time.monotonic()
    target = TARGETS[args.target]
    findings = fuzz(args.examples, args.seconds, args.seed, target=target)
    _report(findings, time.monotonic() - start, args.save, target.suffix)
    return 1 if findings.exceptions or findings.violations else 0
