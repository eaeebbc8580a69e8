"""The bridge's behaviour over in-memory transports: one message per ensemble, outages,
stale-ensemble dropping, reconnects, attitude source and fallback, reload, systemd notify,
and MAVLink peers that are absent or refuse."""

from __future__ import annotations

import asyncio
import os
import pty
import signal
import socket
import threading
import time
import tty
from collections import Counter
from collections.abc import Awaitable, Callable
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from support.loopback import LoopbackEndpoint, LoopbackSource
from support.mavlink_wire import decode, judged
from support.sockets import free_port
from support.waiting import until

from dvlbridge import config as config_module
from dvlbridge.config import Config
from dvlbridge.frames import BottomTrack, Ensemble, FixedLeader, VariableLeader
from dvlbridge.geometry import BeamGeometry, body_to_ned
from dvlbridge.pd0 import decode_all, encode
from dvlbridge.repair.base import Outcome
from dvlbridge.repair.chain import RepairFailure, RepairResult
from dvlbridge.runtime import dvl_port, processor
from dvlbridge.runtime.bridge import Bridge, Sources
from dvlbridge.runtime.processor import MAX_AGE_US, QUEUE_SIZE
from dvlbridge.signing import ticks
from dvlbridge.transport.mavlink_endpoints import open_endpoint
from dvlbridge.transport.serial_source import SerialSource

T0 = datetime(2022, 6, 8, 12, 0, tzinfo=UTC)
V = np.array([1.5, 0.2, 0.05])
PAPER = BeamGeometry.create("paper", 20.0)


def pd0(n: int, drop: tuple[int, ...] = (), heading_cdeg: int = 4500) -> bytes:
    beams = np.round(PAPER.beams(V), 3)
    beams[list(drop)] = np.nan
    return encode(
        Ensemble(
            FixedLeader(beam_angle_byte=20),
            VariableLeader(
                ensemble_number=n, time=T0 + timedelta(seconds=n), heading_cdeg=heading_cdeg
            ),
            BottomTrack.from_si(beams, (10.0,) * 4),
        )
    )


def make_config(tmp_path: Path, **env: str) -> Config:
    values = {
        "DVLBRIDGE_REPAIR_ORDER": "average",
        "DVLBRIDGE_REPAIR_MODELS_DIR": str(tmp_path),
        "DVLBRIDGE_REPAIR_BUDGET_MS": "500",
    }
    values.update(env)
    return config_module.load({"port": "loop", "attitude": "dvl"}, env=values)


class PtySource(SerialSource):
    """The DVL on a pty: a serial device with a descriptor, which the bridge reads in its loop.
    Reads through :meth:`read`, the reader thread's way, are counted."""

    def __init__(self) -> None:
        self.master, self.slave = pty.openpty()
        tty.setraw(self.slave)
        super().__init__(os.ttyname(self.slave), 115_200)
        self.opens = self.thread_reads = 0

    @property
    def is_open(self) -> bool:
        return self.fileno() is not None

    def open(self) -> None:
        super().open()
        self.opens += 1

    def read(self) -> bytes:
        self.thread_reads += 1
        return super().read()

    def push(self, data: bytes) -> None:
        os.write(self.master, data)

    def unplug(self) -> None:
        """The device's other side goes away: reading the port fails."""
        os.close(self.master)


class Harness:
    """A bridge on a loopback source and endpoint; the test is the DVL and the autopilot."""

    def __init__(
        self,
        config: Config,
        source: LoopbackSource | PtySource | None = None,
        endpoint: LoopbackEndpoint | None = None,
        **kwargs: Any,
    ) -> None:
        self.source = LoopbackSource() if source is None else source
        self.endpoint = LoopbackEndpoint() if endpoint is None else endpoint
        self.bridge = Bridge(
            config,
            sources=Sources(lambda c: self.source, lambda c: self.endpoint),
            **kwargs,
        )
        self.parser = mavlink2.MAVLink(None)
        self.messages: list[Any] = []
        self.autopilot = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.pushed = 0
        self.frames_sent = 0

    def collect(self) -> list[Any]:
        self.endpoint.peer.setblocking(False)
        while True:
            try:
                data = self.endpoint.peer.recv(65_536)
            except BlockingIOError:
                return self.messages
            self.messages += self.parser.parse_buffer(data) or []

    def of_type(self, name: str) -> list[Any]:
        return [m for m in self.collect() if m.get_type() == name]

    def send_heartbeat(self, sender: Any = None) -> None:
        """An ArduSub HEARTBEAT, from the autopilot unless another ``sender`` is given."""
        msg = mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_SUBMARINE, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3
        )
        self.send(msg.pack(sender or self.autopilot))

    def send_attitude(self, roll: float, pitch: float, yaw: float, sender: Any = None) -> None:
        msg = mavlink2.MAVLink_attitude_message(0, roll, pitch, yaw, 0, 0, 0)
        self.send(msg.pack(sender or self.autopilot))

    def send(self, frame: bytes) -> None:
        """One MAVLink frame to the bridge, as the autopilot's side of the link."""
        self.endpoint.peer.send(frame)
        self.frames_sent += 1

    async def judged(self) -> None:
        """Wait until the bridge's parser has judged every frame sent with :meth:`send`."""
        await until(lambda: judged(self.bridge.autopilot.link.parser.stats) >= self.frames_sent)

    async def feed(self, *chunks: bytes, gap: float | None = None) -> None:
        """Push each chunk and wait until the bridge has dealt with it; with ``gap``, push
        them ``gap`` seconds apart whether or not the bridge keeps up, then wait."""
        for chunk in chunks:
            self.source.push(chunk)
            self.pushed += len(chunk)
            if gap is None:
                await self.settle()
            else:
                await asyncio.sleep(gap)
        await self.settle()

    def idle(self) -> bool:
        """Every byte pushed was read and decoded, and every ensemble came to an outcome."""
        b, p = self.bridge, self.bridge.pipeline.stats
        done = p.velocities_sent + sum(p.no_velocity.values()) + b.processor.stats.internal_errors
        return (
            b.port.decoder.stats.bytes_in >= self.pushed
            and not b.processor.waiting
            and done == p.ensembles
        )

    async def settle(self) -> None:
        await until(self.idle)


def run_with(harness: Harness, script: Callable[[Harness], Awaitable[None]]) -> None:
    async def main() -> None:
        task = asyncio.create_task(harness.bridge.run())
        await until(lambda: harness.source.is_open)
        try:
            await script(harness)
        finally:
            harness.bridge.stop()
            await asyncio.wait_for(task, 5)

    asyncio.run(main())


def test_one_message_per_ensemble_outage_and_repair(tmp_path: Path) -> None:
    h = Harness(make_config(tmp_path))

    async def script(h: Harness) -> None:
        await h.feed(
            *(pd0(n) for n in range(1, 5)),
            pd0(5, drop=(0, 1)),  # repaired by the average stage
            pd0(6, drop=(2,)),  # 3-beam solution
            pd0(7, drop=(0, 1, 2)),  # no velocity
            pd0(8, drop=(0, 1, 2, 3)),  # no velocity
            pd0(9),
        )

    run_with(h, script)
    vse = h.of_type("VISION_SPEED_ESTIMATE")
    assert len(vse) == 7  # nine ensembles, two without velocity
    usecs = [m.usec for m in vse]
    assert usecs == sorted(usecs) and len(set(usecs)) == 7
    truth = body_to_ned(V, 0.0, 0.0, np.radians(45.0))
    for m in vse:
        np.testing.assert_allclose([m.x, m.y, m.z], truth, atol=0.01)
        assert not all(c == 0.0 for c in m.covariance)
    var = [m.covariance[0] + m.covariance[4] + m.covariance[8] for m in vse]
    assert var[4] > 10 * var[3]  # repaired: its stage's error, much larger than measured
    assert var[3] < var[5] < var[4]  # 3 beams: a little larger than 4
    assert [m.reset_counter for m in vse] == [0] * 6 + [1]  # the outage is a discontinuity
    texts = [m.text for m in h.of_type("STATUSTEXT")]
    assert texts == [
        "DVL: repair starting, stage average",
        "DVL: too few beams, 1 valid",
        "DVL: bottom lock lost (too_few_beams)",
        "DVL: bottom lock regained",
    ]
    assert h.of_type("HEARTBEAT")
    assert {m.name for m in h.of_type("NAMED_VALUE_INT")} == {"DVL_BEAMS", "DVL_STAGE"}
    stats = h.bridge.pipeline.stats
    assert stats.ensembles == 9 and stats.velocities_sent == 7
    assert stats.stages == {"measured": 5, "average": 1, "three_beam": 1}
    assert stats.no_velocity == {"too_few_beams": 2}


class NotingEndpoint(LoopbackEndpoint):
    """A loopback endpoint that counts the VISION_SPEED_ESTIMATE frames sent through it."""

    def __init__(self) -> None:
        super().__init__()
        self.speed_estimates = 0

    def send(self, data: bytes) -> bool:
        sent = super().send(data)
        if sent and [m.get_type() for m in decode(data)] == ["VISION_SPEED_ESTIMATE"]:
            self.speed_estimates += 1
        return sent


class NotingSource(LoopbackSource):
    """A port that notes, as each read begins, how many VISION_SPEED_ESTIMATE the bridge has
    sent by then, and how many bytes the read brought."""

    def __init__(self, endpoint: NotingEndpoint) -> None:
        super().__init__()
        self._endpoint = endpoint
        self.reads: list[tuple[int, int]] = []  # (estimates sent as it began, bytes read)

    def read(self) -> bytes:
        sent = self._endpoint.speed_estimates
        data = super().read()
        self.reads.append((sent, len(data)))
        return data


def test_the_port_reads_again_only_once_the_ensembles_message_is_out(tmp_path: Path) -> None:
    """The next read wakes the reader thread, which would compete with the ensemble's
    processing for the interpreter: it is asked for once the ensemble's message is sent."""
    endpoint = NotingEndpoint()
    source = NotingSource(endpoint)
    h = Harness(make_config(tmp_path), source, endpoint)

    async def script(h: Harness) -> None:
        await h.feed(pd0(1) + pd0(2) + pd0(3))  # three ensembles in one read
        await until(lambda: source.reads[-1][1] == 0)  # and a read after it

    run_with(h, script)
    brought = [i for i, (_, nbytes) in enumerate(source.reads) if nbytes]
    assert len(brought) == 1
    assert source.reads[brought[0] + 1][0] == 3


REAL_PD0 = Path(__file__).resolve().parents[2] / "data" / "pd0" / "vmdas02_os.ENR"


def test_real_capture_janus_head_and_its_bad_ensemble(tmp_path: Path) -> None:
    """Ocean Surveyor PD0 (beam coordinates, 30 degrees, 4 s ensembles); 206 lacks beams 3, 4."""
    events, _ = decode_all(REAL_PD0.read_bytes())
    ensembles = {e.variable.ensemble_number: e for e in events if isinstance(e, Ensemble)}
    config = make_config(
        tmp_path, DVLBRIDGE_DVL_LAYOUT="janus", DVLBRIDGE_DVL_MAX_HISTORY_GAP_S="10"
    )
    h = Harness(config)
    janus = BeamGeometry.create("janus", 30.0, convex=True)

    async def script(h: Harness) -> None:
        await h.feed(*(encode(ensembles[n]) for n in range(200, 210)))

    run_with(h, script)
    vse = h.of_type("VISION_SPEED_ESTIMATE")
    assert len(vse) == 10
    assert h.bridge.pipeline.stats.stages == {"measured": 9, "average": 1}
    for n, m in zip(range(200, 210), vse, strict=True):
        if n == 206:
            continue
        bt = ensembles[n].bottom_track
        assert bt is not None
        expected = janus.least_squares(bt.velocity_m_s())  # heading 0: instrument = NED here
        np.testing.assert_allclose([m.x, m.y, m.z], expected, atol=1e-6)
    repaired = vse[6]
    neighbours = np.mean([[m.x, m.y, m.z] for m in (vse[5], vse[7])], axis=0)
    assert np.linalg.norm([repaired.x - neighbours[0], repaired.y - neighbours[1]]) < 0.2
    # beams 3 and 4 (fore-aft in the instrument frame) were estimated: the y variance grows,
    # the x variance, which beams 1 and 2 alone determine, does not
    assert repaired.covariance[4] > 100 * vse[5].covariance[4]
    assert repaired.covariance[0] == pytest.approx(vse[5].covariance[0])


def test_dropped_and_corrupt_bytes_are_counted_not_fatal(tmp_path: Path) -> None:
    h = Harness(make_config(tmp_path))
    bad = bytearray(pd0(2))
    bad[40] ^= 0xFF

    async def script(h: Harness) -> None:
        await h.feed(pd0(1), b"\x7f\x7fnoise", bytes(bad), pd0(3)[:50], pd0(3)[50:], pd0(4))

    run_with(h, script)
    assert [m.usec > 0 for m in h.of_type("VISION_SPEED_ESTIMATE")] == [True] * 3
    assert h.bridge.port.decoder.stats.checksum_errors >= 1


class WallClock:
    """The bridge's wall clock (arrival times, staleness), moved only by the test."""

    def __init__(self) -> None:
        self.us = 1_700_000_000_000_000

    def __call__(self) -> int:
        return self.us


class SlowChain:
    """A chain whose every repair takes a third of MAX_AGE_US on the bridge's wall clock."""

    names = ("slow",)
    unavailable = ()
    shadow = None

    def __init__(self, wall: WallClock) -> None:
        self.counts: Counter[tuple[str, Outcome]] = Counter()
        self.prepared: dict[str, dict[str, int]] = {}
        self.wall = wall

    def repair(self, request: Any, time_s: float | None = None) -> RepairResult | RepairFailure:
        self.wall.us += MAX_AGE_US // 3
        beams = request.beams.copy()
        beams[list(request.missing)] = PAPER.beams(V)[list(request.missing)]
        return RepairResult(beams, "slow", MAX_AGE_US / 3e6, 0.01, ())

    def prepare(self, history: Any) -> None:
        pass


def test_stale_ensembles_are_dropped_oldest_first(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    wall = WallClock()
    monkeypatch.setattr(processor, "wall_us", wall)
    monkeypatch.setattr(dvl_port, "wall_us", wall)
    h = Harness(make_config(tmp_path))
    h.bridge.pipeline.chain = SlowChain(wall)  # type: ignore[assignment]
    burst = QUEUE_SIZE + 4

    async def script(h: Harness) -> None:
        await h.feed(*(pd0(n) for n in range(1, 4)))
        # one read brings a burst of two-beam ensembles: the queue keeps the newest QUEUE_SIZE
        await h.feed(b"".join(pd0(n, drop=(0, 3)) for n in range(4, 4 + burst)))

    run_with(h, script)
    # the 4 oldest pushed out of the full queue; of the rest, each repair ages the next by a
    # third of MAX_AGE_US: three more are processed in time (the third exactly at the limit),
    # and the four after them are older than MAX_AGE_US when their turn comes
    assert h.bridge.processor.stats.queue_dropped == 4 + 4
    assert len(h.of_type("VISION_SPEED_ESTIMATE")) == 3 + 4
    assert h.bridge.pipeline.stats.stages == {"measured": 3, "slow": 4}


def test_port_vanishes_and_returns(tmp_path: Path) -> None:
    source = LoopbackSource()
    h = Harness(make_config(tmp_path), source=source)

    async def script(h: Harness) -> None:
        await h.feed(pd0(1), pd0(2))
        source.unplug()
        await until(lambda: not source.is_open)  # the read failed: the port is gone
        source.replug()
        await until(lambda: source.opens == 2)  # reopened after the backoff
        await h.feed(pd0(3), pd0(4))

    run_with(h, script)
    vse = h.of_type("VISION_SPEED_ESTIMATE")
    assert len(vse) == 4
    assert [m.reset_counter for m in vse] == [0, 0, 1, 1]
    assert h.bridge.port.stats.reconnects == 1 and source.opens == 2


def test_a_serial_device_is_read_in_the_loop_and_its_hangup_is_a_lost_port(
    tmp_path: Path,
) -> None:
    source = PtySource()
    h = Harness(make_config(tmp_path), source=source)

    async def script(h: Harness) -> None:
        await h.feed(*(pd0(n) for n in range(1, 4)), pd0(4, drop=(0, 1)) + pd0(5))
        source.unplug()
        await until(lambda: "DVL: port lost" in [m.text for m in h.of_type("STATUSTEXT")])

    try:
        run_with(h, script)
    finally:
        os.close(source.slave)
    assert len(h.of_type("VISION_SPEED_ESTIMATE")) == 5
    assert h.bridge.pipeline.stats.stages == {"measured": 4, "average": 1}
    assert source.thread_reads == 0  # every byte was read in the loop


def test_autopilot_attitude_used_and_fallback_when_stale(tmp_path: Path) -> None:
    config = config_module.load(
        {"port": "loop", "attitude": "autopilot"},
        env={**_env(tmp_path), "DVLBRIDGE_ATTITUDE_STALE_S": "0.3"},
    )
    h = Harness(config)
    yaw = np.radians(120.0)

    async def script(h: Harness) -> None:
        await h.feed(pd0(1))  # no ATTITUDE yet: the DVL's heading (45)
        h.send_heartbeat()
        h.send_attitude(0.0, 0.0, yaw)
        await until(lambda: h.bridge.pipeline.attitude_fresh(time.monotonic()))
        await h.feed(pd0(2))  # fresh autopilot attitude (120)
        await until(lambda: not h.bridge.pipeline.attitude_fresh(time.monotonic()))
        await h.feed(pd0(3))  # stale: back to the DVL's

    run_with(h, script)
    vse = h.of_type("VISION_SPEED_ESTIMATE")
    got = [np.array([m.x, m.y, m.z]) for m in vse]
    np.testing.assert_allclose(got[0], body_to_ned(V, 0, 0, np.radians(45.0)), atol=0.01)
    np.testing.assert_allclose(got[1], body_to_ned(V, 0, 0, yaw), atol=0.01)
    np.testing.assert_allclose(got[2], body_to_ned(V, 0, 0, np.radians(45.0)), atol=0.01)
    assert h.bridge.pipeline.stats.attitude_fallbacks == 2
    requests = h.of_type("COMMAND_LONG")
    assert requests and requests[0].command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL
    assert requests[0].param1 == mavlink2.MAVLINK_MSG_ID_ATTITUDE


def test_attitude_from_another_component_does_not_rotate_the_output(tmp_path: Path) -> None:
    config = config_module.load({"port": "loop", "attitude": "autopilot"}, env=_env(tmp_path))
    h = Harness(config)
    stranger = mavlink2.MAVLink(None, srcSystem=1, srcComponent=50)  # the vehicle's id, spoofed
    other_system = mavlink2.MAVLink(None, srcSystem=2, srcComponent=1)
    spoofed = np.radians(-60.0)

    async def script(h: Harness) -> None:
        h.send_heartbeat()
        h.send_heartbeat(stranger)
        h.send_attitude(0.0, 0.0, spoofed, stranger)
        h.send_attitude(0.0, 0.0, spoofed, other_system)
        await h.judged()
        await h.feed(pd0(1))  # only strangers' attitudes: the DVL's heading (45)
        h.send_attitude(0.0, 0.0, np.radians(120.0))
        h.send_attitude(0.0, 0.0, spoofed, stranger)
        await h.judged()
        await h.feed(pd0(2))  # the autopilot's (120), not the later spoofed one

    run_with(h, script)
    got = [np.array([m.x, m.y, m.z]) for m in h.of_type("VISION_SPEED_ESTIMATE")]
    np.testing.assert_allclose(got[0], body_to_ned(V, 0, 0, np.radians(45.0)), atol=0.01)
    np.testing.assert_allclose(got[1], body_to_ned(V, 0, 0, np.radians(120.0)), atol=0.01)
    stats = h.bridge.autopilot.link.parser.stats
    assert h.bridge.autopilot.link.parser.autopilot == (1, 1)
    assert stats.rejected == {"other_component": 3, "other_system": 1}
    assert stats.accepted == 1


def test_signed_link_rejects_unsigned_wrongly_signed_and_replayed_attitude(
    tmp_path: Path,
) -> None:
    key = bytes(range(100, 132))
    key_file = tmp_path / "signing.key"
    key_file.write_bytes(key)
    key_file.chmod(0o600)
    env = {
        **_env(tmp_path),
        "DVLBRIDGE_MAVLINK_SIGNING_KEY_FILE": str(key_file),
        "DVLBRIDGE_ATTITUDE_STALE_S": "10",
    }
    h = Harness(config_module.load({"port": "loop", "attitude": "autopilot"}, env=env))
    h.autopilot.signing.secret_key = key
    h.autopilot.signing.timestamp = ticks(time.time())
    h.autopilot.signing.sign_outgoing = True
    h.parser.signing.secret_key = key  # the test's parser checks the bridge's signatures
    unsigned = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)  # the autopilot's ids
    wrong_key = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    wrong_key.signing.secret_key = bytes(32)
    wrong_key.signing.timestamp = ticks(time.time()) + 10**6
    wrong_key.signing.sign_outgoing = True
    spoofed = np.radians(-60.0)

    async def script(h: Harness) -> None:
        h.send_heartbeat(unsigned)  # cannot identify the autopilot
        h.send_attitude(0.0, 0.0, spoofed, unsigned)
        await h.judged()
        await h.feed(pd0(1))  # no trusted attitude: the DVL's heading (45)
        h.send_heartbeat()
        genuine = mavlink2.MAVLink_attitude_message(0, 0.0, 0.0, np.radians(120.0), 0, 0, 0)
        recorded = genuine.pack(h.autopilot)
        h.send(recorded)
        await h.judged()
        await h.feed(pd0(2))  # the autopilot's (120)
        h.send_attitude(0.0, 0.0, spoofed, wrong_key)
        h.send_attitude(0.0, 0.0, spoofed, unsigned)
        h.send_attitude(0.0, 0.0, np.radians(30.0))  # genuine, newer
        h.send(recorded)  # an old genuine one, replayed
        await h.judged()
        await h.feed(pd0(3))  # the newest genuine one (30), not the replayed 120

    run_with(h, script)
    got = [np.array([m.x, m.y, m.z]) for m in h.of_type("VISION_SPEED_ESTIMATE")]
    for vse, yaw in zip(got, (45.0, 120.0, 30.0), strict=True):
        np.testing.assert_allclose(vse, body_to_ned(V, 0, 0, np.radians(yaw)), atol=0.01)
    assert h.messages and all(m.get_signed() for m in h.messages)
    assert h.parser.signing.goodsig_count == len(h.messages)
    rejected = h.bridge.autopilot.link.parser.stats.rejected
    assert rejected == {"unsigned": 3, "bad_signature": 1, "replayed": 1}


def _env(tmp_path: Path) -> dict[str, str]:
    return {
        "DVLBRIDGE_REPAIR_ORDER": "average",
        "DVLBRIDGE_REPAIR_MODELS_DIR": str(tmp_path),
        "DVLBRIDGE_REPAIR_BUDGET_MS": "500",
    }


def test_optional_messages(tmp_path: Path) -> None:
    config = make_config(
        tmp_path,
        DVLBRIDGE_MAVLINK_VISION_POSITION_DELTA="true",
        DVLBRIDGE_MAVLINK_ODOMETRY="true",
        DVLBRIDGE_MAVLINK_DISTANCE_SENSOR="true",
    )
    h = Harness(config)

    async def script(h: Harness) -> None:
        await h.feed(pd0(1), pd0(2), pd0(3))

    run_with(h, script)
    assert len(h.of_type("VISION_POSITION_DELTA")) == 2  # none for the first
    assert len(h.of_type("ODOMETRY")) == 3
    assert [m.current_distance for m in h.of_type("DISTANCE_SENSOR")] == [1000] * 3


def test_optional_messages_off_by_default(tmp_path: Path) -> None:
    h = Harness(make_config(tmp_path))

    async def script(h: Harness) -> None:
        await h.feed(pd0(1), pd0(2))

    run_with(h, script)
    types = {m.get_type() for m in h.collect()}
    assert types == {"HEARTBEAT", "VISION_SPEED_ESTIMATE", "NAMED_VALUE_INT", "NAMED_VALUE_FLOAT"}


def test_health_off_sends_neither_named_values_nor_texts(tmp_path: Path) -> None:
    h = Harness(make_config(tmp_path, DVLBRIDGE_AUTOPILOT_HEALTH="false"))

    async def script(h: Harness) -> None:
        await h.feed(pd0(1), pd0(2, drop=(0, 1, 2)), pd0(3))

    run_with(h, script)
    types = {m.get_type() for m in h.collect()}
    assert types == {"HEARTBEAT", "VISION_SPEED_ESTIMATE"}


def test_sighup_reloads_and_bad_reload_keeps_running(tmp_path: Path) -> None:
    orders = ["average,constrained", "nonsense"]
    reloads: list[str] = []

    def reload() -> Config:
        reloads.append(orders[len(reloads)])
        return make_config(tmp_path, DVLBRIDGE_REPAIR_ORDER=reloads[-1])

    def reloading() -> bool:
        return any(task.get_name() == "reload" for task in h.bridge._tasks)

    h = Harness(make_config(tmp_path), reload=reload)

    async def script(h: Harness) -> None:
        await h.feed(pd0(1))
        os.kill(os.getpid(), signal.SIGHUP)
        await until(lambda: h.bridge.pipeline.chain.names == ("average", "constrained"))
        os.kill(os.getpid(), signal.SIGHUP)  # an invalid file: the running config stays
        await until(lambda: len(reloads) == 2 and not reloading())
        assert h.bridge.pipeline.chain.names == ("average", "constrained")
        await h.feed(pd0(2))

    run_with(h, script)
    vse = h.of_type("VISION_SPEED_ESTIMATE")
    assert [m.reset_counter for m in vse] == [0, 1]


def test_reload_keeps_the_link_state_unless_the_mavlink_section_changes(tmp_path: Path) -> None:
    key_file = tmp_path / "signing.key"
    key_file.write_bytes(bytes(32))
    key_file.chmod(0o600)
    base = {**_env(tmp_path), "DVLBRIDGE_MAVLINK_SIGNING_KEY_FILE": str(key_file)}
    changes = iter(
        [
            {"DVLBRIDGE_REPAIR_ORDER": "average,constrained"},
            {"DVLBRIDGE_MAVLINK_AUTOPILOT_SYSID": "1"},
            {"DVLBRIDGE_MAVLINK_AUTOPILOT_SYSID": "1"},
        ]
    )

    def reload() -> Config:
        return config_module.load({"port": "loop"}, env={**base, **next(changes)})

    h = Harness(config_module.load({"port": "loop"}, env=base), reload=reload)

    async def script(h: Harness) -> None:
        link = h.bridge.autopilot.link
        first = link.parser
        await h.bridge._reload_config()  # the repair order only: same identification, streams
        assert link.parser is first
        key_file.chmod(0o644)
        await h.bridge._reload_config()  # an unfit key file: the running configuration stays
        assert link.parser is first and h.bridge.config.mavlink.autopilot_sysid == 0
        key_file.chmod(0o600)
        await h.bridge._reload_config()
        assert link.parser is not first
        assert link.parser.signing is h.bridge.pipeline.encoder.signing is not None

    run_with(h, script)


def test_sigterm_stops_quickly(tmp_path: Path) -> None:
    h = Harness(make_config(tmp_path))

    async def main() -> float:
        task = asyncio.create_task(h.bridge.run())
        await until(lambda: h.source.is_open)
        start = time.monotonic()
        os.kill(os.getpid(), signal.SIGTERM)
        await asyncio.wait_for(task, 2)
        return time.monotonic() - start

    assert asyncio.run(main()) < 1.0


class HangingSource(LoopbackSource):
    """A port whose open hangs (pyserial's socket:// to an unreachable host waits 5 s)."""

    def open(self) -> None:
        time.sleep(3.0)
        super().open()


def test_stop_while_the_port_open_hangs(tmp_path: Path) -> None:
    source = HangingSource()
    bridge = Bridge(
        make_config(tmp_path), sources=Sources(lambda c: source, lambda c: LoopbackEndpoint())
    )

    async def main() -> float:
        task = asyncio.create_task(bridge.run())
        await asyncio.sleep(0.2)
        start = time.monotonic()
        bridge.stop()
        await asyncio.wait_for(task, 5)
        return time.monotonic() - start

    assert asyncio.run(main()) < 1.0


def test_systemd_ready_and_watchdog(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "notify"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.setblocking(False)
    monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    monkeypatch.setenv("WATCHDOG_USEC", "200000")
    h = Harness(make_config(tmp_path))
    got: list[str] = []

    async def script(h: Harness) -> None:
        loop = asyncio.get_running_loop()
        while got.count("WATCHDOG=1") < 3:  # pinged again and again, every 0.1 s
            got.append((await asyncio.wait_for(loop.sock_recv(sock, 100), 30)).decode())

    run_with(h, script)
    while True:
        try:
            got.append(sock.recv(100).decode())
        except BlockingIOError:
            break
    sock.close()
    assert got[0] == "READY=1"
    assert got.count("WATCHDOG=1") >= 3
    assert got[-1] == "STOPPING=1"


# -- MAVLink peers that are absent, refuse, or come late ------------------------------


def test_daemon_keeps_running_while_peer_refuses(tmp_path: Path) -> None:
    """Real UDP endpoint pointed at a closed port, then a listener appears there."""
    port = free_port()
    config = config_module.load(
        {"port": "loop", "attitude": "dvl", "mavlink": f"udpout:127.0.0.1:{port}"},
        env=_env(tmp_path),
    )
    source = LoopbackSource()
    bridge = Bridge(
        config, sources=Sources(lambda c: source, lambda c: open_endpoint(c.mavlink.url))
    )
    received: list[Any] = []

    def sent(n: int) -> Callable[[], bool]:
        return lambda: bridge.pipeline.stats.velocities_sent == n

    async def main() -> None:
        task = asyncio.create_task(bridge.run())
        for n in range(1, 6):
            source.push(pd0(n))
        await until(sent(5))  # each to a port nobody listens on
        listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        listener.bind(("127.0.0.1", port))
        listener.setblocking(False)
        for n in range(6, 9):
            source.push(pd0(n))
        await until(sent(8))
        parser = mavlink2.MAVLink(None)
        while True:  # a datagram sent on loopback is queued at the listener when send returns
            try:
                received.extend(parser.parse_buffer(listener.recv(65_536)) or [])
            except BlockingIOError:
                break
        listener.close()
        bridge.stop()
        await asyncio.wait_for(task, 5)

    asyncio.run(main())
    assert bridge.pipeline.stats.velocities_sent == 8
    assert len([m for m in received if m.get_type() == "VISION_SPEED_ESTIMATE"]) == 3
    assert threading.active_count() < 20


def test_an_ensembles_steps_are_timed_in_microseconds() -> None:
    measured = processor.Timing(queued=0, dequeued=40_000, received=540_000, sent=640_000)
    assert measured.fields() == {
        "queue_us": 40.0,
        "pipeline_us": 500.0,
        "repair_us": None,
        "finish_us": None,
        "send_us": 100.0,
    }
    repaired = processor.Timing(0, 50_000, 200_000, 1_700_000, 2_200_000, 2_300_000)
    assert repaired.fields() == {
        "queue_us": 50.0,
        "pipeline_us": 150.0,
        "repair_us": 1500.0,
        "finish_us": 500.0,
        "send_us": 100.0,
    }


class PreparingChain:
    """The bridge's chain, recording each :meth:`prepare`: how many velocities the autopilot
    had received by then, and the history."""

    def __init__(self, h: Harness) -> None:
        self._chain = h.bridge.pipeline.chain
        self._h = h
        self.prepared: list[tuple[int, Any]] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self._chain, name)

    def prepare(self, history: Any) -> None:
        self.prepared.append((len(self._h.of_type("VISION_SPEED_ESTIMATE")), history.copy()))


def test_the_next_repair_is_prepared_after_the_messages_are_sent(tmp_path: Path) -> None:
    h = Harness(make_config(tmp_path))
    chain = PreparingChain(h)
    h.bridge.pipeline.chain = chain  # type: ignore[assignment]

    async def script(h: Harness) -> None:
        await h.feed(*(pd0(n) for n in range(1, 4)), pd0(4, drop=(0, 1)), pd0(5, drop=(0, 1, 2)))

    run_with(h, script)
    # one prepare per ensemble with a velocity, each once its message was out; none after the
    # ensemble without one (its history is gone)
    assert [sent for sent, _ in chain.prepared] == [1, 2, 3, 4]
    assert [len(history) for _, history in chain.prepared] == [1, 2, 3, 3]
    np.testing.assert_allclose(chain.prepared[-1][1][-1], PAPER.beams(V), atol=0.01)


def test_the_shadow_observes_an_ensemble_after_its_messages_are_sent(tmp_path: Path) -> None:
    h = Harness(make_config(tmp_path))
    shadow = h.bridge.pipeline.chain.shadow
    assert shadow is not None
    observed: list[int] = []
    observe = shadow.observe

    def recording(time_s: float, beams: Any, geometry: Any = None, heave_m_s: Any = None) -> Any:
        observed.append(len(h.of_type("VISION_SPEED_ESTIMATE")))
        return observe(time_s, beams, geometry, heave_m_s)

    shadow.observe = recording  # type: ignore[method-assign]

    async def script(h: Harness) -> None:
        await h.feed(*(pd0(n) for n in range(1, 4)), pd0(4, drop=(0, 1)), pd0(5))

    run_with(h, script)
    # each measured ensemble once its own message was out (the repaired one brings no observation)
    assert observed == [1, 2, 3, 5]
