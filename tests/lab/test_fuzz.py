"""Property-based fuzzing of the PD0 decoder and the MAVLink input, with modest examples
(`dvlbridge fuzz [--target mavlink]` runs more)."""

from __future__ import annotations

import argparse
import dataclasses
import struct
from collections.abc import Callable
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings

from dvlbridge import pd0
from dvlbridge.mavlink_out import MavlinkParser
from dvlbridge.pd0 import ErrorKind, Pd0Decoder, checksum
from dvlbridge.signing import Signing, SigningState, Verdict
from dvlbridge_lab import mavlink_fuzz
from dvlbridge_lab.commands import fuzz
from dvlbridge_lab.commands.fuzz import FuzzCase, check_case, mutate, repair
from dvlbridge_lab.mavlink_fuzz import SIGNED_MODES, LinkCase, check_link_case

CI_EXAMPLES = 300
ci = settings(
    max_examples=CI_EXAMPLES,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


@ci
@given(fuzz.cases())
def test_decoder_invariants(case: FuzzCase) -> None:
    _, problems = check_case(case)
    assert problems == []


@ci
@given(mavlink_fuzz.link_cases())
def test_no_stranger_changes_what_the_bridge_accepts(case: LinkCase) -> None:
    _, problems = check_link_case(case)
    assert problems == []


def _ensemble(offsets: list[int], length: int) -> bytes:
    body = bytearray(length)
    struct.pack_into("<BBHBB", body, 0, 0x7F, 0x7F, length, 0, len(offsets))
    struct.pack_into(f"<{len(offsets)}H", body, 6, *offsets)
    return bytes(body) + struct.pack("<H", checksum(bytes(body)))


def test_one_byte_block_is_malformed_not_a_crash() -> None:
    # Two offsets one byte apart: the first block cannot even hold its 2-byte id.
    data = _ensemble([10, 11], 24)
    whole, problems = check_case(FuzzCase(data, (1, 7, 12), "regression"))
    assert problems == []
    assert [e.kind for e in whole.errors] == [ErrorKind.MALFORMED]


def test_real_ensembles_are_the_whole_recording() -> None:
    seeds = fuzz.real_ensembles()
    assert len(seeds) == 690
    whole, problems = check_case(FuzzCase(b"".join(seeds[:5]), (100, 1921, 5000), "real"))
    assert problems == [] and len(whole.ensembles) == 5 and whole.errors == []


def test_repair_reaches_the_parser() -> None:
    raw = fuzz.real_ensembles()[0]
    fixed_leader = struct.unpack_from("<H", raw, 6)[0]
    damaged = mutate(raw, [("write", fixed_leader + 8, 0, b"\x00")])  # zero beams
    broken, _ = check_case(FuzzCase(bytes(damaged), (), "t"))
    assert broken.ensembles == [] and broken.errors[0].kind is ErrorKind.CHECKSUM
    repaired, problems = check_case(FuzzCase(repair(damaged), (), "t"))
    assert problems == []
    assert [e.kind for e in repaired.errors] == [ErrorKind.MALFORMED]


def test_chunking_difference_is_reported(monkeypatch: pytest.MonkeyPatch) -> None:
    # A decoder that drops the first byte of every later chunk must be caught.
    original = Pd0Decoder.feed

    def lossy(self: Pd0Decoder, data: bytes) -> None:
        original(self, data[1:] if self.stats.bytes_in else data)

    monkeypatch.setattr(Pd0Decoder, "feed", lossy)
    seeds = fuzz.real_ensembles()
    _, problems = check_case(FuzzCase(seeds[0] + seeds[1], (1925,), "t"))
    assert any(p.startswith("chunking changed the ensembles") for p in problems)


def test_round_trip_failure_is_reported(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(fuzz, "encode", lambda ensemble: b"")
    _, problems = check_case(FuzzCase(fuzz.real_ensembles()[0], (), "t"))
    assert any("does not round-trip" in p for p in problems)


def test_command_reports_counts(capsys: pytest.CaptureFixture[str]) -> None:
    args = argparse.Namespace(examples=60, seconds=None, seed=3, save=None, target="pd0")
    assert fuzz.run(args) == 0
    out = capsys.readouterr().out
    assert "inputs=60 " in out
    assert "unexpected_exceptions=0" in out
    assert "invariant_violations=0" in out


def test_command_finds_an_injected_crash(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    real_parse = pd0._parse

    def fragile(data: bytes) -> object:
        if data[5] > 3:
            raise IndexError("injected")
        return real_parse(data)

    monkeypatch.setattr(pd0, "_parse", fragile)
    args = argparse.Namespace(examples=80, seconds=None, seed=3, save=tmp_path, target="pd0")
    assert fuzz.run(args) == 1
    out = capsys.readouterr().out
    assert "unexpected_exceptions=1" in out
    assert "IndexError: injected" in out
    assert [p.name for p in tmp_path.iterdir()] == ["exception-0.pd0"]


# -- the MAVLink input ---------------------------------------------------------------


def test_command_fuzzes_the_mavlink_target(capsys: pytest.CaptureFixture[str]) -> None:
    args = argparse.Namespace(examples=60, seconds=None, seed=3, save=None, target="mavlink")
    assert fuzz.run(args) == 0
    out = capsys.readouterr().out
    assert "inputs=60 (" in out and " accepted=" in out and " bad_signature=" in out
    assert "unexpected_exceptions=0" in out and "invariant_violations=0" in out


def fuzz_until(found: Callable[[fuzz.Findings], bool], runs: int = 10) -> fuzz.Findings:
    """The MAVLink target fuzzed in seeded runs of 300 cases until ``found`` holds, at most
    ``runs``. Which cases a seed draws depends on the process, not on the seed alone
    (hypothesis also draws constants found in the modules imported so far), so a flaw that
    a few percent of the cases expose can slip through one seed's 300 in one process."""
    for seed in range(1, runs + 1):
        findings = fuzz.fuzz(300, None, seed=seed, target=fuzz.TARGETS["mavlink"])
        if found(findings):
            break
    return findings


def test_a_parser_that_trusts_any_signature_is_caught(monkeypatch: pytest.MonkeyPatch) -> None:
    real = Signing.verify

    def gullible(self: Signing, frame: bytes, system: int, component: int) -> Verdict:
        verdict = real(self, frame, system, component)
        return Verdict.ACCEPTED if verdict is Verdict.BAD_SIGNATURE else verdict

    monkeypatch.setattr(Signing, "verify", gullible)
    findings = fuzz_until(lambda f: "strangers changed the output" in f.violations)
    assert "strangers changed the output" in findings.violations
    assert findings.violations["strangers changed the output"].mode in SIGNED_MODES


def test_a_restored_signing_that_forgets_its_floor_is_caught(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    real = Signing.restore

    def forgetful(self: Signing, state: SigningState) -> None:
        real(self, dataclasses.replace(state, clean=True))  # as if the stop had been clean

    monkeypatch.setattr(Signing, "restore", forgetful)
    findings = fuzz_until(lambda f: "strangers changed the output" in f.violations)
    assert findings.violations["strangers changed the output"].mode == "restored"


def test_a_parser_that_follows_every_heartbeat_is_caught(monkeypatch: pytest.MonkeyPatch) -> None:
    def fickle(self: MavlinkParser, source: tuple[int, int]) -> None:
        if source[0] == self.autopilot_system:
            self.autopilot = source

    monkeypatch.setattr(MavlinkParser, "_identify", fickle)
    findings = fuzz_until(lambda f: bool(f.violations))
    assert findings.violations and not findings.exceptions


def test_a_crash_in_the_parser_is_an_exception(monkeypatch: pytest.MonkeyPatch) -> None:
    def fragile(self: MavlinkParser, data: bytes) -> list[object]:
        raise IndexError("injected")

    monkeypatch.setattr(MavlinkParser, "receive", fragile)
    findings = fuzz.fuzz(20, None, seed=1, target=fuzz.TARGETS["mavlink"])
    assert [key.split(" at ")[0] for key in findings.exceptions] == ["IndexError: injected"]
