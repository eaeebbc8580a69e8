"""Signing timestamps across restarts: the rules (pure, injected clocks), the state file
(missing, unreadable, corrupt, unwritable, atomic) and a bridge that restarts."""

from __future__ import annotations

import asyncio
import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from structlog.testing import capture_logs
from support.loopback import LoopbackEndpoint, LoopbackSource
from support.mavlink_wire import judged
from support.waiting import until

from dvlbridge import config as config_module
from dvlbridge.config import Config
from dvlbridge.errors import ConfigError
from dvlbridge.runtime import signing_state
from dvlbridge.runtime.bridge import Bridge, Sources
from dvlbridge.runtime.signing_state import SigningStateFile, read_state, state_path
from dvlbridge.signing import (
    MAX_TIMESTAMP,
    NEW_STREAM_WINDOW_TICKS,
    RESERVE_TICKS,
    TICKS_PER_S,
    Signing,
    SigningState,
    Verdict,
    signature_fields,
    ticks,
)

KEY = bytes(range(64, 96))
NOW = 1_765_000_000.0  # Unix seconds, December 2025


class Clock:
    def __init__(self, t: float = NOW) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def signed(timestamp: int, system: int = 1, component: int = 1, link: int = 0) -> bytes:
    """An ATTITUDE signed with KEY at ``timestamp`` by (system, component) on ``link``."""
    mav = mavlink2.MAVLink(None, srcSystem=system, srcComponent=component)
    mav.signing.secret_key = KEY
    mav.signing.link_id = link
    mav.signing.timestamp = timestamp
    mav.signing.sign_outgoing = True
    frame = bytes(mavlink2.MAVLink_attitude_message(0, 0.1, -0.1, 1.0, 0, 0, 0).pack(mav))
    assert signature_fields(frame) == (link, timestamp, frame[-6:])
    return frame


# -- the rules -----------------------------------------------------------------------------------


def test_a_clean_state_continues_the_timestamps_and_the_streams() -> None:
    before = Signing(KEY, Clock())
    first = signed(ticks(NOW) + 5)
    assert before.verify(first, 1, 1) is Verdict.ACCEPTED
    last_sent = max(before.next_timestamp() for _ in range(3))
    state = before.final_state()
    assert state.clean and state.timestamp == last_sent
    after = Signing(KEY, Clock(NOW - 86_400.0))  # restarted with its clock a day behind
    after.restore(state)
    assert after.next_timestamp() == last_sent + 1
    assert after.verify(first, 1, 1) is Verdict.REPLAYED
    assert after.verify(signed(ticks(NOW) + 6), 1, 1) is Verdict.ACCEPTED
    # a stream never seen before still has the specification's one-minute window
    assert after.verify(signed(ticks(NOW) - NEW_STREAM_WINDOW_TICKS // 2, 2, 1), 2, 1) is (
        Verdict.ACCEPTED
    )


def test_the_clock_wins_when_it_is_later_than_the_state() -> None:
    signing = Signing(KEY, Clock(NOW + 3600.0))
    signing.restore(SigningState(ticks(NOW), clean=True))
    assert signing.next_timestamp() == ticks(NOW + 3600.0) + 1  # as without a state


def test_a_checkpoint_reserves_ahead_and_is_renewed_before_it_is_reached() -> None:
    clock = Clock()
    signing = Signing(KEY, clock)
    kept: list[SigningState] = []
    signing.persist = kept.append
    kept.append(signing.checkpoint())
    assert kept[-1].timestamp == ticks(NOW) + RESERVE_TICKS and not kept[-1].clean
    for _ in range(100):
        signing.next_timestamp()
    assert len(kept) == 1  # within the reservation: no write
    clock.t += RESERVE_TICKS / TICKS_PER_S + 1.0  # nobody saved for longer than the reservation
    sent = signing.next_timestamp()
    assert len(kept) == 2 and kept[-1].timestamp == sent + RESERVE_TICKS
    ahead = ticks(NOW) + 1000 * TICKS_PER_S  # the autopilot's clock is far ahead
    assert signing.verify(signed(ahead), 1, 1) is Verdict.ACCEPTED
    assert len(kept) == 3 and kept[-1].timestamp == ahead + RESERVE_TICKS


def test_after_a_crash_nothing_accepted_before_it_is_accepted_again() -> None:
    clock = Clock()
    before = Signing(KEY, clock)
    checkpoint = before.checkpoint()  # what the file holds when the process dies
    accepted_after = [signed(ticks(NOW) + i) for i in (10, 20)]
    for frame in accepted_after:
        assert before.verify(frame, 1, 1) is Verdict.ACCEPTED
    assert before.verify(signed(ticks(NOW) + 5, 1, 1, link=1), 1, 1) is Verdict.ACCEPTED
    after = Signing(KEY, Clock(NOW - 86_400.0))
    after.restore(checkpoint)
    assert after.next_timestamp() > checkpoint.timestamp
    for frame in accepted_after:  # not in the checkpoint's streams, refused by its floor
        assert after.verify(frame, 1, 1) is Verdict.REPLAYED
    assert after.verify(signed(ticks(NOW) + 5, 1, 1, link=1), 1, 1) is Verdict.REPLAYED
    # the autopilot took the bridge's first message and moved its timestamp past it
    assert after.verify(signed(checkpoint.timestamp + 2), 1, 1) is Verdict.ACCEPTED
    # a clean stop later keeps the floor
    again = Signing(KEY, Clock())
    again.restore(after.final_state())
    assert again.verify(signed(ticks(NOW) + 15, 1, 1, link=2), 1, 1) is Verdict.REPLAYED


#: One step of a run: send, accept a message (stream, ticks ahead of the local time), move the
#: clock (seconds), or save a checkpoint.
Step = tuple[str, int, int]
steps = st.lists(
    st.one_of(
        st.tuples(st.just("send"), st.just(0), st.just(0)),
        st.tuples(
            st.just("accept"),
            st.integers(0, 2),
            st.integers(-NEW_STREAM_WINDOW_TICKS, 100 * TICKS_PER_S),
        ),
        st.tuples(st.just("clock"), st.just(0), st.integers(-120, 120)),
        st.tuples(st.just("checkpoint"), st.just(0), st.just(0)),
    ),
    max_size=40,
)


@given(steps, st.booleans(), st.floats(-1e6, 1e6))
def test_no_timestamp_is_reused_and_nothing_accepted_is_replayed_after_a_restart(
    run: list[Step], crash: bool, clock_offset_s: float
) -> None:
    clock = Clock()
    signing = Signing(KEY, clock)
    kept = [signing.checkpoint()]  # the runtime saves one at start
    signing.persist = kept.append
    used: list[int] = []
    accepted: list[tuple[bytes, int]] = []
    last = {stream: 0 for stream in range(3)}
    for kind, stream, value in run:
        if kind == "send":
            used.append(signing.next_timestamp())
        elif kind == "accept":
            timestamp = max(last[stream] + 1, signing.timestamp + value)
            frame = signed(min(MAX_TIMESTAMP, timestamp), 1, 1, link=stream)
            if signing.verify(frame, 1, 1) is Verdict.ACCEPTED:
                last[stream] = timestamp
                accepted.append((frame, timestamp))
        elif kind == "clock":
            clock.t += value
        else:
            kept.append(signing.checkpoint())
    state = kept[-1] if crash else signing.final_state()
    restarted = Signing(KEY, Clock(NOW + clock_offset_s))
    restarted.restore(SigningState.loads(state.dumps()))
    assert restarted.next_timestamp() > max(used + [t for _, t in accepted], default=0)
    for frame, _ in accepted:
        assert restarted.verify(frame, 1, 1) is Verdict.REPLAYED


def test_state_round_trip_and_every_kind_of_damage_is_refused() -> None:
    state = SigningState(123_456, {(1, 1, 0): 100, (255, 190, 3): 99}, floor=7, clean=True)
    text = state.dumps()
    assert SigningState.loads(text) == state
    for cut in range(len(text.strip())):  # every truncation
        with pytest.raises(ValueError):
            SigningState.loads(text[:cut])
    body = json.loads(text)
    damaged: list[dict[str, Any]] = [
        {**body, "version": 2},
        {**body, "timestamp": -1},
        {**body, "timestamp": MAX_TIMESTAMP + 1},
        {**body, "timestamp": 1.5},
        {**body, "timestamp": True},
        {**body, "floor": None},
        {**body, "clean": "yes"},
        {**body, "streams": {"1": 2}},
        {**body, "streams": [[1, 1, 0]]},
        {**body, "streams": [[256, 1, 0, 5]]},
        {**body, "streams": [[1, 1, 0, "5"]]},
    ]
    for bad in damaged:
        with pytest.raises(ValueError):
            SigningState.loads(json.dumps(bad))
    for text in ("[]", "null", "", "\x00" * 10):
        with pytest.raises(ValueError):
            SigningState.loads(text)


# -- the file --------------------------------------------------------------------------------


def test_where_the_state_is_kept(tmp_path: Path) -> None:
    key = tmp_path / "key"
    key.write_bytes(KEY)
    key.chmod(0o600)
    signed_env = {"DVLBRIDGE_MAVLINK_SIGNING_KEY_FILE": str(key)}

    def mavlink(**env: str) -> Any:
        return config_module.load({"port": "x"}, env={**signed_env, **env}).mavlink

    unit = {"STATE_DIRECTORY": "/var/lib/dvlbridge:/var/lib/other"}
    assert state_path(mavlink(), unit) == Path("/var/lib/dvlbridge/signing-state.json")
    assert state_path(mavlink(), {}) is None  # "auto" outside a unit
    explicit = str(tmp_path / "state.json")
    assert state_path(mavlink(DVLBRIDGE_MAVLINK_SIGNING_STATE_FILE=explicit), unit) == Path(
        explicit
    )
    assert state_path(mavlink(DVLBRIDGE_MAVLINK_SIGNING_STATE_FILE=""), unit) is None
    unsigned = config_module.load({"port": "x"}, env={}).mavlink
    assert state_path(unsigned, unit) is None
    for where, why in ((tmp_path / "no" / "s.json", "does not exist"), (tmp_path, "directory")):
        env = {**signed_env, "DVLBRIDGE_MAVLINK_SIGNING_STATE_FILE": str(where)}
        with pytest.raises(ConfigError, match=why):
            config_module.load({"port": "x"}, env=env)


def started(path: Path, clock: Clock | None = None) -> tuple[SigningStateFile, Signing]:
    signing = Signing(KEY, clock or Clock())
    keeper = SigningStateFile(path, signing)
    keeper.start()
    return keeper, signing


def test_missing_unreadable_and_corrupt_files_fall_back_to_the_clock(tmp_path: Path) -> None:
    path = tmp_path / "signing-state.json"
    good = SigningState(ticks(NOW) + 10**9, {(1, 1, 0): 5}, clean=True).dumps()
    cases: list[tuple[str, Callable[[], object]]] = [
        ("missing", lambda: None),
        ("unreadable", path.mkdir),
        ("corrupt", lambda: path.write_bytes(b"\xff\xfe garbage")),
        ("corrupt", lambda: path.write_text(good[: len(good) // 2])),  # truncated
        ("corrupt", lambda: path.write_text("")),
        ("corrupt", lambda: path.write_text(" " * (signing_state.MAX_STATE_BYTES + 1))),
    ]
    for outcome, damage in cases:
        if path.is_dir():
            path.rmdir()
        path.unlink(missing_ok=True)
        damage()
        with capture_logs() as logs:
            keeper, signing = started(path)
        assert keeper.counts[outcome] == 1, outcome
        assert signing.next_timestamp() == ticks(NOW) + 1  # the clock's
        assert f"signing.state_{outcome}" in [e["event"] for e in logs]
    path.unlink()
    keeper, _ = started(path)
    assert keeper.counts == {"missing": 1, "saved": 1}  # and the checkpoint replaced it
    assert not SigningState.loads(path.read_text()).clean


def test_an_unwritable_file_is_counted_logged_once_and_retried(tmp_path: Path) -> None:
    directory = tmp_path / "gone"
    with capture_logs() as logs:
        keeper, signing = started(directory / "signing-state.json")
        keeper.save()
        keeper.close()
    assert keeper.counts == {"missing": 1, "save_failed": 3}
    assert [e["event"] for e in logs].count("signing.state_save_failed") == 1
    directory.mkdir()
    with capture_logs() as logs:
        keeper.save()
    assert keeper.counts["saved"] == 1
    assert [e["event"] for e in logs] == ["signing.state_saved_again"]
    signing.next_timestamp()  # the signing carries on either way


def test_a_failed_write_leaves_the_old_file_whole(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "signing-state.json"
    signing_state.write_atomically(path, "old")

    def refuse(*_: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", refuse)
    with pytest.raises(OSError, match="No space"):
        signing_state.write_atomically(path, "new")
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary file left


def test_the_clean_stop_writes_the_exact_state(tmp_path: Path) -> None:
    path = tmp_path / "signing-state.json"
    keeper, signing = started(path)
    assert signing.verify(signed(ticks(NOW) + 3), 1, 1) is Verdict.ACCEPTED
    sent = signing.next_timestamp()
    keeper.close()
    state, outcome, _ = read_state(path)
    assert outcome == "restored" and state is not None
    assert state == SigningState(sent, {(1, 1, 0): ticks(NOW) + 3}, clean=True)


# -- a bridge that restarts ---------------------------------------------------------------------


class Autopilot:
    """The autopilot's end of a loopback link: signs with KEY, and takes the bridge's messages
    (moving its timestamp forward to theirs, as the specification has it)."""

    def __init__(self, clock_ahead_s: float) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.mav.signing.secret_key = KEY
        self.mav.signing.timestamp = ticks(time.time() + clock_ahead_s)
        self.mav.signing.sign_outgoing = True
        self.mav.robust_parsing = True
        self.timestamps: list[int] = []  # of the bridge's messages, in order

    def take(self, endpoint: LoopbackEndpoint) -> None:
        endpoint.peer.setblocking(False)
        while True:
            try:
                data = endpoint.peer.recv(65_536)
            except BlockingIOError:
                return
            fields = signature_fields(data)  # one message per datagram
            assert fields is not None, "the bridge sent an unsigned message"
            self.timestamps.append(fields[1])
            # (it refuses those more than a minute behind its own timestamp, as the bridge does)
            self.mav.parse_buffer(data)

    def heartbeat(self) -> bytes:
        msg = mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_SUBMARINE, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3
        )
        return bytes(msg.pack(self.mav))

    def attitude(self) -> bytes:
        return bytes(mavlink2.MAVLink_attitude_message(0, 0.0, 0.0, 1.0, 0, 0, 0).pack(self.mav))


Script = Callable[[Bridge, LoopbackEndpoint], Any]


def run_bridge(config: Config, autopilot: Autopilot, script: Script) -> Bridge:
    """Start a bridge on loopbacks, run ``script`` against it, stop it (a clean stop)."""
    source, endpoint = LoopbackSource(), LoopbackEndpoint()
    bridge = Bridge(config, sources=Sources(lambda c: source, lambda c: endpoint))

    async def main() -> None:
        task = asyncio.create_task(bridge.run())
        await until(lambda: bridge.autopilot.link.endpoint.stats.sent > 0)  # its first HEARTBEAT
        try:
            await script(bridge, endpoint)
        finally:
            bridge.stop()
            await asyncio.wait_for(task, 5)
            autopilot.take(endpoint)

    asyncio.run(main())
    return bridge


async def deliver(bridge: Bridge, endpoint: LoopbackEndpoint, *frames: bytes) -> None:
    """Send frames to the bridge and wait until its parser has judged each of them."""
    stats = bridge.autopilot.link.parser.stats
    before = judged(stats)
    for frame in frames:
        endpoint.peer.send(frame)
    await until(lambda: judged(stats) >= before + len(frames))


def signed_config(tmp_path: Path, **extra: str) -> Config:
    """Signing with KEY, the state in tmp_path; ``extra``: more environment settings."""
    key = tmp_path / "signing.key"
    key.write_bytes(KEY)
    key.chmod(0o600)
    env = {
        "DVLBRIDGE_REPAIR_ORDER": "average",
        "DVLBRIDGE_REPAIR_MODELS_DIR": str(tmp_path),
        "DVLBRIDGE_MAVLINK_SIGNING_KEY_FILE": str(key),
        "DVLBRIDGE_MAVLINK_SIGNING_STATE_FILE": str(tmp_path / "signing-state.json"),
        "DVLBRIDGE_MAVLINK_HEARTBEAT_HZ": "10",
        **extra,
    }
    return config_module.load({"port": "loop", "attitude": "autopilot"}, env=env)


@pytest.mark.parametrize("crash", [False, True])
def test_a_restarted_bridge_reuses_no_timestamp_and_refuses_replays(
    tmp_path: Path, crash: bool
) -> None:
    config = signed_config(tmp_path)
    state_file = tmp_path / "signing-state.json"
    # The autopilot's clock is 1000 s ahead: the bridge moves its own timestamps up to it, so
    # after a restart its clock alone would reuse them.
    autopilot = Autopilot(clock_ahead_s=1000.0)
    recorded: list[bytes] = []
    on_disk: list[bytes] = []

    async def first_run(bridge: Bridge, endpoint: LoopbackEndpoint) -> None:
        recorded.extend([autopilot.heartbeat(), autopilot.attitude()])
        await deliver(bridge, endpoint, *recorded)
        recorded.append(autopilot.attitude())  # accepted after the last checkpoint
        await deliver(bridge, endpoint, recorded[-1])
        link = bridge.autopilot.link
        assert link.parser.stats.accepted == 2  # the attitudes (the HEARTBEAT: ignored)
        sent = link.endpoint.stats.sent
        await until(lambda: link.endpoint.stats.sent > sent)  # one at the new timestamps
        on_disk.append(state_file.read_bytes())  # what a crash here would leave

    first = run_bridge(config, autopilot, first_run)
    # saved at start, when the autopilot's timestamp passed the reservation, and at the stop
    assert first.signing_state.counts == {"missing": 1, "saved": 3}
    if crash:
        state_file.write_bytes(on_disk[0])
    assert SigningState.loads(state_file.read_text()).clean is not crash
    sent_before = list(autopilot.timestamps)
    assert min(sent_before) < ticks(time.time() + 1000.0)
    autopilot.timestamps.clear()

    async def second_run(bridge: Bridge, endpoint: LoopbackEndpoint) -> None:
        await deliver(bridge, endpoint, *recorded)  # every message of the first run, replayed
        assert bridge.autopilot.link.parser.stats.rejected == {"replayed": 3}
        assert bridge.autopilot.link.parser.stats.accepted == 0
        autopilot.take(endpoint)  # the autopilot takes the bridge's HEARTBEAT ...
        await deliver(bridge, endpoint, autopilot.heartbeat(), autopilot.attitude())
        assert bridge.autopilot.link.parser.stats.accepted == 1  # ... and is heard again

    second = run_bridge(config, autopilot, second_run)
    assert second.signing_state.counts["restored"] == 1
    assert min(autopilot.timestamps) > max(sent_before)  # no timestamp reused
    assert autopilot.timestamps == sorted(set(autopilot.timestamps))
    assert SigningState.loads(state_file.read_text()).clean


def test_the_bridge_keeps_no_state_without_a_file(tmp_path: Path) -> None:
    config = signed_config(tmp_path, DVLBRIDGE_MAVLINK_SIGNING_STATE_FILE="")

    async def nothing(bridge: Bridge, endpoint: LoopbackEndpoint) -> None:
        assert bridge.signing_state.path is None

    bridge = run_bridge(config, Autopilot(0.0), nothing)
    assert bridge.signing_state.counts == {}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["signing.key"]


def test_a_reload_carries_the_signing_state_over(tmp_path: Path) -> None:
    base = signed_config(tmp_path)
    # a [mavlink] change: the link gets a new signing state
    reloaded = signed_config(tmp_path, DVLBRIDGE_MAVLINK_AUTOPILOT_SYSID="1")
    autopilot = Autopilot(clock_ahead_s=1000.0)
    source, endpoint = LoopbackSource(), LoopbackEndpoint()
    bridge = Bridge(
        base, sources=Sources(lambda c: source, lambda c: endpoint), reload=lambda: reloaded
    )

    async def main() -> None:
        task = asyncio.create_task(bridge.run())
        old = bridge.autopilot.link.parser
        try:
            recorded = [autopilot.heartbeat(), autopilot.attitude()]
            await deliver(bridge, endpoint, *recorded)
            assert old.stats.accepted == 1
            bridge._on_sighup()
            await until(lambda: bridge.autopilot.link.parser is not old)
            await deliver(bridge, endpoint, *recorded)
            assert bridge.autopilot.link.parser.stats.rejected == {"replayed": 2}
            new, before = bridge.autopilot.link.parser.signing, old.signing
            assert new is not None and before is not None and new.timestamp >= before.timestamp
        finally:
            bridge.stop()
            await asyncio.wait_for(task, 5)

    asyncio.run(main())
