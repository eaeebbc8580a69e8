"""Faults the bridge must survive: lost port, absent peer, broken models, hung stage, signals.

The process tests run the real daemon (``python -m dvlbridge.cli``) on the
simulator's pseudo-terminal and listen for its MAVLink like an autopilot
would (helpers from :mod:`dvlbridge_lab.commands.soak`).
"""

from __future__ import annotations

import json
import signal
import socket
import threading
import time
import tracemalloc
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2
from structlog.testing import capture_logs
from support.sockets import free_port
from support.stages import HungStage

from dvlbridge.repair.base import PAIRS, Array, Outcome, RepairRequest
from dvlbridge.repair.chain import RepairChain, RepairResult, load_stages
from dvlbridge.repair.manifest import FORMAT, Manifest, sha256_file, write_manifest
from dvlbridge.repair.registry import DEFAULT_ORDER, REGISTRY, Kind
from dvlbridge.repair.stages.average import AverageEstimator
from dvlbridge.runtime.threads import ThreadedStageRunner
from dvlbridge.transport.mavlink_endpoints import open_endpoint
from dvlbridge_lab.harness import BridgeProcess, MavlinkListener, SimProcess

#: The product's real-time bounds, asserted here with the margins README.md gives from
#: measurement: recovery about 1.0 s; SIGTERM 0.11 s quiet, 0.48-0.54 s at load average 7-10.
RECOVERY_S = 2.0
SIGTERM_EXIT_S = 1.0
#: Budget given to the chain in the hang tests.
BUDGET_S = 0.010
#: RSS growth allowed while the MAVLink peer is missing (the bridge buffers at most 64 kB).
RSS_GROWTH_KB = 5 * 1024


@dataclass
class Rig:
    sim: SimProcess
    bridge: BridgeProcess
    listener: MavlinkListener | None


@contextmanager
def rig(
    tmp_path: Path,
    sim_args: Sequence[str],
    bridge_args: Sequence[str] = (),
    *,
    listener: MavlinkListener | None = None,
    mavlink: str | None = None,
    env: dict[str, str] | None = None,
) -> Iterator[Rig]:
    """The simulator on a pty behind ``tmp_path/dvl`` and the bridge reading it.

    The bridge sends to ``listener``, or to the ``mavlink`` URL.
    """
    link = tmp_path / "dvl"
    url = mavlink or (listener.url if listener is not None else "")
    assert url, "give a listener or a MAVLink URL"
    bridge = BridgeProcess(
        link, url, tmp_path / "bridge.log", ["--attitude", "dvl", *bridge_args], env=env
    )
    sim = SimProcess(link, sim_args, tmp_path / "sim.log")
    try:
        sim.wait_for_link()
        yield Rig(sim, bridge, listener)
    finally:
        sim.stop()
        bridge.terminate()
        if listener is not None:
            listener.close()


def _events(bridge: BridgeProcess, name: str) -> list[dict[str, Any]]:
    return [e for e in bridge.log_lines() if isinstance(e, dict) and e.get("event") == name]


# -- the serial port ------------------------------------------------------------


@pytest.mark.hil
@pytest.mark.slow
def test_serial_port_unplugged_and_back(tmp_path: Path) -> None:
    # Real time (1 Hz), two outages of different lengths: the bridge must keep
    # running and deliver again within 2 s of each return, with default settings.
    listener = MavlinkListener(keep_times=True)
    with rig(
        tmp_path,
        ["--speed", "1", "--count", "22", "--unplug", "4:4", "--unplug", "11:5"],
        listener=listener,
    ) as r:
        listener.wait(lambda: not r.sim.running(), timeout=60)
        listener.drain_quiet(1.5, timeout=10)
        assert r.bridge.running()
    report = r.sim.report()
    assert report.writes_unplugged > 0
    returns = report.pty_opened[1:]
    assert len(returns) == 2
    delays = []
    for back in returns:
        after = [t for t in listener.speed_times if t > back]
        assert after, f"no message after the port returned at {back}"
        delays.append(after[0] - back)
    final = _events(r.bridge, "stats.final")[0]
    assert final["reconnects"] == 2
    assert max(delays) <= RECOVERY_S, f"recovery delays {delays}"


# -- the MAVLink peer -------------------------------------------------------------


@pytest.mark.hil
@pytest.mark.slow
def test_udp_peer_absent_then_appears(tmp_path: Path) -> None:
    port = free_port()
    url = f"udpout:127.0.0.1:{port}"
    with rig(tmp_path, ["--speed", "10", "--count", "120"], mavlink=url) as r:
        time.sleep(3.0)  # nobody listens: every datagram is refused by the kernel
        assert r.bridge.running()
        rss_absent = r.bridge.rss_kb()
        listener = MavlinkListener(port=port)
        try:
            assert listener.wait(lambda: listener.speeds >= 5, timeout=RECOVERY_S + 1.0)
            listener.wait(lambda: not r.sim.running(), timeout=30)
            rss_end = r.bridge.rss_kb()
        finally:
            listener.close()
    assert rss_absent is not None and rss_end is not None
    assert rss_end - rss_absent < RSS_GROWTH_KB
    final = _events(r.bridge, "stats.final")[0]
    assert final["internal_errors"] == 0


class _TcpPeer:
    """A TCP server standing in for an autopilot: counts the speed estimates it receives."""

    def __init__(self, port: int) -> None:
        self.server = socket.create_server(("127.0.0.1", port))
        self.speeds = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        self.server.settimeout(0.1)
        conn = None
        while conn is None and not self._stop.is_set():
            try:
                conn, _ = self.server.accept()
            except TimeoutError:
                continue
        if conn is None:
            return
        mav = mavlink2.MAVLink(None)
        mav.robust_parsing = True
        conn.settimeout(0.1)
        with conn:
            while not self._stop.is_set():
                try:
                    data = conn.recv(65_536)
                except TimeoutError:
                    continue
                if not data:
                    return
                for msg in mav.parse_buffer(data) or []:
                    if msg.get_type() == "VISION_SPEED_ESTIMATE":
                        self.speeds += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.server.close()


@pytest.mark.hil
@pytest.mark.slow
def test_tcp_peer_refusing_then_accepting(tmp_path: Path) -> None:
    port = free_port(socket.SOCK_STREAM)
    with rig(tmp_path, ["--speed", "10", "--count", "100"], mavlink=f"tcp:127.0.0.1:{port}") as r:
        time.sleep(2.5)  # connection refused on every attempt
        assert r.bridge.running()
        peer = _TcpPeer(port)
        try:
            deadline = time.monotonic() + RECOVERY_S + 1.5
            while peer.speeds < 5 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert peer.speeds >= 5
        finally:
            peer.close()
    final = _events(r.bridge, "stats.final")[0]
    assert final["mavlink_dropped"] > 0  # what was due while refused was counted, not queued
    assert final["internal_errors"] == 0


def test_tcp_peer_that_never_reads_costs_bounded_memory() -> None:
    # On loopback the kernel alone absorbs megabytes for a peer that never reads
    # (far more than a short daemon run produces), so the endpoint is driven directly
    # with 14 MB of messages: past the kernel's buffers, the bridge must drop and count.
    server = socket.create_server(("127.0.0.1", 0))
    endpoint = open_endpoint(f"tcp:127.0.0.1:{server.getsockname()[1]}")
    try:
        deadline = time.monotonic() + 5.0
        while endpoint.fileno() is None and time.monotonic() < deadline:
            endpoint.maintain()
            time.sleep(0.01)
        assert endpoint.fileno() is not None
        conn, _ = server.accept()  # accepted, never read
        message = bytes(70)  # the size of a VISION_SPEED_ESTIMATE
        tracemalloc.start()
        try:
            base, _ = tracemalloc.get_traced_memory()
            for _ in range(200_000):
                endpoint.send(message)
                endpoint.maintain()
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        conn.close()
    finally:
        endpoint.close()
        server.close()
    assert endpoint.stats.dropped > 0
    assert endpoint.stats.sent + endpoint.stats.dropped == 200_000
    assert peak - base < 1024 * 1024  # the bridge holds at most its 64 kB buffer


@pytest.mark.hil
@pytest.mark.slow
def test_udp_peer_unreachable(tmp_path: Path) -> None:
    # 192.0.2.1 (TEST-NET-1) is never routed to anyone: sends fail or vanish.
    url = "udpout:192.0.2.1:14550"
    with rig(tmp_path, ["--speed", "10", "--count", "40"], mavlink=url) as r:
        while r.sim.running():
            time.sleep(0.2)
        assert r.bridge.running()
    final = _events(r.bridge, "stats.final")[0]
    assert final["velocities_sent"] > 20  # computed and handed to the endpoint
    assert final["internal_errors"] == 0
    assert final["mavlink_sent"] + final["mavlink_dropped"] + final["mavlink_errors"] > 0


# -- models ---------------------------------------------------------------------------


def _tiny_network(path: Path, history: int = 3) -> None:
    """A valid repair network: missing = current @ W (W averages the measured beams)."""
    onnx = pytest.importorskip("onnx")  # a train extra
    from onnx import TensorProto, helper  # noqa: PLC0415

    weights = np.full((4, 2), 0.5, dtype=np.float32)
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["current", "w"], ["missing"])],
        "tiny",
        [
            helper.make_tensor_value_info("history", TensorProto.FLOAT, ["batch", history, 4]),
            helper.make_tensor_value_info("current", TensorProto.FLOAT, ["batch", 4]),
            helper.make_tensor_value_info("pair", TensorProto.FLOAT, ["batch", len(PAIRS)]),
        ],
        [helper.make_tensor_value_info("missing", TensorProto.FLOAT, ["batch", 2])],
        [helper.make_tensor("w", TensorProto.FLOAT, [4, 2], weights.ravel().tolist())],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))


def _models(tmp_path: Path, broken: dict[str, str]) -> Path:
    """A models directory: each network valid, or broken as ``broken[name]`` says."""
    directory = tmp_path / "models"
    directory.mkdir()
    stages: dict[str, Any] = {"average": {"beam_sigma": 0.05}}
    for name in ("missbeamnet", "libeamsnet"):
        path = directory / f"{name}.onnx"
        how = broken.get(name)
        if how == "wrong_shape":
            _tiny_network(path, history=5)
        elif how == "corrupt":
            path.write_bytes(b"\x08\x07not an onnx model" * 10)
        elif how != "missing":
            _tiny_network(path)
        digest = sha256_file(path) if path.exists() else "0" * 64
        stages[name] = {"file": path.name, "sha256": digest, "beam_sigma": 0.03}
    write_manifest(
        directory, Manifest.from_json({"format": FORMAT, "history": 3, "stages": stages})
    )
    return directory


def _request() -> RepairRequest:
    history = np.array([[0.5, -0.5, 0.4, -0.4]] * 3)
    return RepairRequest(history, np.array([np.nan, np.nan, 0.4, -0.4]), (0, 1))


@pytest.mark.parametrize("how", ["missing", "corrupt", "wrong_shape"])
def test_broken_model_disables_its_stage_with_one_log_line(tmp_path: Path, how: str) -> None:
    directory = _models(tmp_path, {"missbeamnet": how})
    with capture_logs() as logs:
        stages = load_stages(("missbeamnet", "libeamsnet", "average"), directory)
    disabled = [e for e in logs if e["event"] == "repair.stage_disabled"]
    assert len(disabled) == 1
    assert disabled[0]["stage"] == "missbeamnet" and disabled[0]["log_level"] == "warning"
    assert disabled[0]["reason"]
    chain = RepairChain(stages, 1.0, ThreadedStageRunner())
    assert chain.unavailable == ("missbeamnet",)
    result = chain.repair(_request())
    assert isinstance(result, RepairResult) and result.stage == "libeamsnet"
    np.testing.assert_allclose(result.beams, [0.0, 0.0, 0.4, -0.4], atol=1e-6)


def test_valid_models_all_load(tmp_path: Path) -> None:
    with capture_logs() as logs:
        stages = load_stages(("missbeamnet", "libeamsnet", "average"), _models(tmp_path, {}))
    assert [e for e in logs if e["event"] == "repair.stage_disabled"] == []
    result = RepairChain(stages, 1.0, ThreadedStageRunner()).repair(_request())
    assert isinstance(result, RepairResult) and result.stage == "missbeamnet"


@pytest.mark.hil
@pytest.mark.slow
def test_daemon_runs_on_with_broken_models(tmp_path: Path) -> None:
    directory = _models(tmp_path, {"missbeamnet": "corrupt", "libeamsnet": "wrong_shape"})
    listener = MavlinkListener()
    with rig(
        tmp_path,
        ["--speed", "20", "--count", "120", "--drop", "1,2@20:30"],
        listener=listener,
        env={"DVLBRIDGE_REPAIR_MODELS_DIR": str(directory)},
    ) as r:
        listener.wait(lambda: not r.sim.running(), timeout=30)
        listener.drain_quiet(1.0, timeout=10)
    disabled = _events(r.bridge, "repair.stage_disabled")
    # broken or absent: every network of the default order
    networks = [n for n in DEFAULT_ORDER if REGISTRY[n].kind is Kind.NETWORK]
    assert sorted(e["stage"] for e in disabled) == sorted(networks)
    final = _events(r.bridge, "stats.final")[0]
    # the dropout was repaired by the model-based stages of the default order, whichever of
    # them the shadow scores trusted (the rounds that make those scores are given up when an
    # ensemble waits, so how far they got depends on the machine's load)
    model_based = [n for n in DEFAULT_ORDER if REGISTRY[n].kind is Kind.MODEL]
    assert sum(final["stages"].get(n, 0) for n in model_based) >= 20
    assert not set(final["stages"]) & set(networks)
    assert listener.speeds == final["velocities_sent"]


# -- a hung or slow stage ---------------------------------------------------------------


class _Slow:
    """A stage that always takes three budgets."""

    name = "slow"
    beam_sigma = 0.01
    inline = False

    def estimate(self, request: RepairRequest) -> Array:
        time.sleep(3 * BUDGET_S)
        return AverageEstimator(0.01).estimate(request)


#: Far beyond any budget: a chain that took this long would have waited for a hung stage.
NEVER_S = 30.0


def test_hung_stage_is_abandoned_and_the_fallback_answers() -> None:
    hung = HungStage()
    runner = ThreadedStageRunner()
    chain = RepairChain([hung, AverageEstimator(beam_sigma=0.05)], BUDGET_S, runner)
    try:
        outcomes = []
        for _ in range(6):  # abandoned, not waited for again: the fallback answers every time
            result = chain.repair(_request())
            assert isinstance(result, RepairResult) and result.stage == "average"
            assert result.latency_s < NEVER_S
            outcomes.append(result.attempts[0].outcome)
        assert outcomes == [Outcome.TIMEOUT] + [Outcome.BUSY] * 5
    finally:
        hung.release.set()
        runner.close()


def test_slow_stage_times_out_or_is_busy_and_the_fallback_answers() -> None:
    runner = ThreadedStageRunner()
    chain = RepairChain([_Slow(), AverageEstimator(beam_sigma=0.05)], BUDGET_S, runner)
    try:
        for _ in range(20):
            result = chain.repair(_request())
            assert isinstance(result, RepairResult) and result.stage == "average"
            assert result.attempts[0].outcome in (Outcome.TIMEOUT, Outcome.BUSY)
            assert result.latency_s < NEVER_S
    finally:
        runner.close()


# -- signals ------------------------------------------------------------------------------


@pytest.mark.hil
@pytest.mark.slow
def test_sigterm_exits_cleanly_within_one_second(tmp_path: Path) -> None:
    listener = MavlinkListener()
    with rig(tmp_path, ["--speed", "20", "--loop"], listener=listener) as r:
        assert listener.wait(lambda: listener.speeds >= 20, timeout=20)
        code, elapsed = r.bridge.terminate()
    assert code == 0
    assert elapsed < SIGTERM_EXIT_S, f"exit took {elapsed:.2f} s"
    events = [e["event"] for e in r.bridge.log_lines() if isinstance(e, dict)]
    assert events[-2:] == ["stats.final", "bridge.stopped"]


def _write_config(path: Path, order: str, stats_interval: float = 10.0) -> None:
    path.write_text(f"[repair]\norder = [{order}]\n\n[log]\nstats_interval_s = {stats_interval}\n")


@pytest.mark.hil
@pytest.mark.slow
def test_sighup_reloads_the_configuration(tmp_path: Path) -> None:
    config = tmp_path / "dvlbridge.toml"
    _write_config(config, '"average"')
    listener = MavlinkListener()
    with rig(
        tmp_path, ["--speed", "20", "--loop"], ["--config", str(config)], listener=listener
    ) as r:
        assert listener.wait(lambda: listener.speeds >= 10, timeout=20)
        _write_config(config, '"constrained", "average"')
        r.bridge.signal(signal.SIGHUP)
        assert listener.wait(lambda: bool(_events(r.bridge, "config.reloaded")), timeout=5)
        before = listener.speeds
        assert listener.wait(lambda: listener.speeds >= before + 10, timeout=5)
        # a broken file on SIGHUP: refused with the problems listed, the bridge runs on
        config.write_text("[repair]\nbudget_ms = -1\n")
        r.bridge.signal(signal.SIGHUP)
        assert listener.wait(lambda: bool(_events(r.bridge, "config.reload_failed")), timeout=5)
        before = listener.speeds
        assert listener.wait(lambda: listener.speeds >= before + 10, timeout=5)
        assert r.bridge.running()
    (reloaded,) = _events(r.bridge, "config.reloaded")
    assert reloaded["stages"] == ["constrained", "average"]
    (failed,) = _events(r.bridge, "config.reload_failed")
    assert any("budget_ms" in p for p in failed["problems"])


@pytest.mark.hil
def test_watchdog_pings_from_the_event_loop(tmp_path: Path) -> None:
    notify = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(notify))
    sock.settimeout(0.2)
    listener = MavlinkListener()
    env = {"NOTIFY_SOCKET": str(notify), "WATCHDOG_USEC": "1000000"}
    messages: list[tuple[float, str]] = []
    try:
        with rig(tmp_path, ["--speed", "5", "--loop"], listener=listener, env=env):
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline:
                try:
                    messages.append((time.monotonic(), sock.recv(256).decode()))
                except TimeoutError:
                    continue
    finally:
        sock.close()
    kinds = [m for _, m in messages]
    assert kinds[0] == "READY=1"
    pings = [t for t, m in messages if m == "WATCHDOG=1"]
    assert len(pings) >= 4  # every WATCHDOG_USEC/2 = 0.5 s
    assert max(np.diff(pings)) < 1.0  # never a full watchdog period without a ping


def test_bridge_log_is_json(tmp_path: Path) -> None:
    # The harness parses the bridge's log as JSON lines; guard the assumption cheaply.
    log = tmp_path / "bridge.log"
    log.write_text(json.dumps({"event": "x", "level": "info"}) + "\nnot json\n")
    bridge = BridgeProcess.__new__(BridgeProcess)
    bridge.log_path = log
    assert list(bridge.log_lines()) == [{"event": "x", "level": "info"}, "not json"]
