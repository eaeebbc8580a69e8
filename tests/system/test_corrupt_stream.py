"""A stream with 10 % of its ensembles corrupted loses those ensembles and nothing else.

Corruption is the simulator's own (``firmware_sim.faults.Corruptor``, what
``firmware-sim --corrupt 0.1`` sends): flipped bytes, a truncation followed
at once by the next ensemble, or garbage before an intact ensemble. The
decoder is fed the way a serial port delivers bytes: in chunks of random
size. The end-to-end test sends the same through the daemon to a MAVLink
listener.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from dvlbridge.frames import Ensemble
from dvlbridge.pd0 import Pd0Decoder, decode_all, encode
from dvlbridge.snapir import load_trajectory
from dvlbridge_lab.commands.fuzz import real_ensembles
from dvlbridge_lab.commands.soak import soak
from firmware_sim.faults import Corruptor, Dropouts, FaultKind
from firmware_sim.synth import stream

CORRUPT_P = 0.1
MAX_CHUNK = 300


def _simulated(n: int, seed: int) -> list[bytes]:
    rng = np.random.default_rng(seed)
    samples = stream(
        load_trajectory(12),
        rng,
        layout="janus",
        dropouts=Dropouts(random_p=0.1, rng=rng),
        loop=True,
    )
    return [encode(next(samples).ensemble) for _ in range(n)]


def _chunks(data: bytes, rng: np.random.Generator) -> Iterator[bytes]:
    pos = 0
    while pos < len(data):
        n = int(rng.integers(1, MAX_CHUNK + 1))
        yield data[pos : pos + n]
        pos += n


def _decode_chunked(data: bytes, rng: np.random.Generator) -> tuple[list[Ensemble], Pd0Decoder]:
    decoder = Pd0Decoder()
    out: list[Ensemble] = []
    for chunk in _chunks(data, rng):
        decoder.feed(chunk)
        out.extend(e for e in decoder.events() if isinstance(e, Ensemble))
    decoder.close()
    return out, decoder


@pytest.mark.parametrize(("source", "seed"), [("simulator", 1), ("simulator", 2), ("real", 3)])
def test_only_corrupted_ensembles_are_lost(source: str, seed: int) -> None:
    frames = _simulated(3000, seed) if source == "simulator" else list(real_ensembles())
    expected_all = [e for f in frames for e in decode_all(f)[0] if isinstance(e, Ensemble)]
    corruptor = Corruptor(CORRUPT_P, np.random.default_rng(seed + 100))
    sent: list[bytes] = []
    kept: list[Ensemble] = []
    kept_bytes = 0
    kinds: dict[FaultKind, int] = {}
    for index, (raw, ensemble) in enumerate(zip(frames, expected_all, strict=True)):
        data, fault = corruptor.apply(index, raw)
        sent.append(data)
        if fault is not None:
            kinds[fault.kind] = kinds.get(fault.kind, 0) + 1
        if fault is None or not fault.lost:
            kept.append(ensemble)
            kept_bytes += len(raw)
    corrupted = sum(kinds.values())
    assert 0.07 * len(frames) < corrupted < 0.13 * len(frames)
    assert set(kinds) == set(FaultKind)

    got, decoder = _decode_chunked(b"".join(sent), np.random.default_rng(seed + 200))

    assert got == kept  # every good ensemble, in order, unchanged; no corrupted one
    lost = kinds[FaultKind.FLIP] + kinds[FaultKind.TRUNCATE]
    assert len(frames) - len(got) == lost
    # every byte that is not part of a good ensemble was skipped, and counted
    assert decoder.stats.bytes_skipped == len(b"".join(sent)) - kept_bytes
    assert decoder.stats.checksum_errors > 0


def test_whole_and_chunked_decoding_agree() -> None:
    frames = _simulated(500, 7)
    corruptor = Corruptor(CORRUPT_P, np.random.default_rng(8))
    data = b"".join(corruptor.apply(i, f)[0] for i, f in enumerate(frames))
    events, _ = decode_all(data)
    whole = [e for e in events if isinstance(e, Ensemble)]
    chunked, _ = _decode_chunked(data, np.random.default_rng(9))
    assert chunked == whole


@pytest.mark.hil
@pytest.mark.slow
def test_end_to_end_only_corrupted_ensembles_lose_their_message(tmp_path: Path) -> None:
    # firmware-sim --corrupt 0.1 -> pty -> dvlbridge -> UDP; each ensemble traced by number.
    result = soak(300, 20.0, tmp_path, sim_args=["--corrupt", str(CORRUPT_P), "--seed", "6"])
    assert result.sim.sent == 300
    lost = result.sim.lost
    assert 0.04 * 300 < len(lost) < 0.2 * 300  # flips and truncations among the 10 %
    sent = set(result.bridge.sent)
    assert not sent & lost  # no corrupted ensemble produced a velocity
    first = min(sent)
    good = set(range(first, 301)) - lost
    # every good one did, unless the bridge's queue dropped it as stale after a stall
    assert len(good - sent) <= result.stale_dropped
    assert result.messages == len(result.bridge.sent)  # and each message arrived
    assert result.bridge.final["checksum_errors"] > 0
