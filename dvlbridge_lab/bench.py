"""Benchmarks of the bridge on the machine it runs on (``dvlbridge bench``).

Every figure is checked to come from work actually done: the chain must
answer with the stage it is meant to, decoders must return every ensemble
unchanged, the PyTorch networks must give the ONNX networks' numbers, and the
end-to-end runs account for every ensemble by number.

What is measured:

* ``chain_latency_us``: one ensemble at a time, PD0 bytes -> decoder ->
  :class:`~dvlbridge.velocity.VelocitySolver` -> the daemon's repair chain
  (default order, two beams missing, stages on the daemon's
  :class:`~dvlbridge.runtime.threads.ThreadedStageRunner`) -> NED -> MAVLink bytes.
  The asyncio hand-offs of the daemon are not in it (the end-to-end run is).
  As in the daemon, after each ensemble's messages the chain prepares the
  next repair (:meth:`~dvlbridge.repair.chain.RepairChain.prepare`: the split
  MissBeamNet's LSTM on the history the next repair will have; its CPU time is
  ``details.chain.prepare_cpu_us`` and how often a repair found its history
  prepared ``details.chain.prepared``), and shadow scoring runs: the
  chain's :class:`~dvlbridge.repair.shadow.ShadowScorer` observes the
  simulator's complete beams of that ensemble and its round runs to the end,
  on the same thread, before the next ensemble; the chain's repairs consult
  its trust rule and shadow sigma.
* ``shadow_core_share_at_10hz``: the CPU time (every thread) of those shadow
  rounds, mean per ensemble, times 10 ensembles/s: the share of one core
  shadow scoring takes at 10 ensembles/s.
* ``stage_latency_us``: each estimator's ``estimate`` alone, on the requests
  of the chain run; the stages are timed in turn on each request, so a burst
  of load on the machine hits all of them alike and their ratios hold. A split
  network runs both its parts here; ``details.stages.prepared_us`` times it
  with its history part prepared beforehand, as the chain runs it.
* ``torch_eager_us``: MissBeamNet and LiBeamsNet built from the training code
  (:mod:`dvlbridge_lab.training.networks`) with the weights read from the shipped
  ONNX files' initializers (the training code saves no state dict), run in
  PyTorch eager mode on one thread with the same input preparation as the
  ONNX stage, interleaved with it.
* ``decode_ensembles_per_s``: the decoder on ``vmdas02_os.ENR`` and on
  simulator ensembles encoded in memory, fed in port-sized chunks with every
  event taken and let go (as the daemon uses it); the best of several repeats
  (the least disturbed by other processes).
* ``e2e_ensembles_per_s`` / ``e2e_lost``: ``firmware-sim`` on a pty, the
  daemon as a subprocess, a UDP listener (the soak harness of
  :mod:`dvlbridge_lab.commands.soak`, whose per-ensemble accounting needs the
  daemon's debug log; the daemon starts before the simulator). One run at
  the simulator's maximum speed shows what is lost when the daemon cannot
  keep up; paced runs then double the rate from 100/s until one loses an
  ensemble and bisect below it: the highest lossless rate found.
* ``e2e_latency_ms`` / ``e2e_latency_loaded_ms``: the last byte of an ensemble
  written to the pty to the kernel's receipt of its VISION_SPEED_ESTIMATE at
  the listener, at 10 ensembles/s with two-beam dropouts, without and with two
  CPU-bound processes, the daemon under the unit's scheduling; beside them
  ``ensemble_wire_ms_115200``, the ensemble's time on a 115200-baud line
  (:mod:`dvlbridge_lab.latency`).
* ``rss_mb`` / ``first_message_s``: the daemon's peak resident memory
  (VmHWM) once it has repaired ensembles with its networks, and the time
  from starting its process to the first VISION_SPEED_ESTIMATE received.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import os
import re
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from dvlbridge.config import Config, RepairConfig
from dvlbridge.frames import BottomTrack, Ensemble
from dvlbridge.mavlink_out import MavlinkEncoder
from dvlbridge.pd0 import Pd0Decoder, decode_all, encode
from dvlbridge.pipeline import Pipeline, configured_chain, ensemble_time_s
from dvlbridge.repair.base import (
    HISTORY,
    PAIRS,
    Array,
    Estimator,
    Outcome,
    Preparing,
    RepairRequest,
)
from dvlbridge.repair.chain import RepairResult, UnavailableStage
from dvlbridge.repair.chain import load_stages as load_chain_stages
from dvlbridge.repair.manifest import Manifest, read_manifest
from dvlbridge.repair.registry import DEFAULT_ORDER, STAGE_NAMES
from dvlbridge.repair.stages.onnx import network_inputs, with_missing
from dvlbridge.resources import data_dir
from dvlbridge.resources import models_dir as shipped_models_dir
from dvlbridge.runtime.threads import ThreadedStageRunner
from dvlbridge.snapir import load_trajectory
from dvlbridge_lab.commands.soak import QUIET_S, account
from dvlbridge_lab.harness import BridgeLog, BridgeProcess, MavlinkListener, SimProcess, SimReport
from firmware_sim.cli import DEFAULT_TRAJECTORY
from firmware_sim.synth import Generators, stream

#: Networks compared with PyTorch eager mode.
TORCH_NETWORKS = ("missbeamnet", "libeamsnet")
#: In the chain run, at least this share of the repairs must come from the first stage the
#: trust rule left (a fall-back past a stage that failed, under load, is an outcome to report
#: up to the rest, not an error) ...
MIN_TRUSTED_SHARE = 0.9
#: ... and the first stage of the order must answer at least this share, so that the
#: figure times that stage and not only the stages the trust rule prefers on this data (``level``
#: answered about half of the benchmark's stream, 1,503 of 3,000, as OutageNet did before it).
MIN_FIRST_STAGE_SHARE = 0.15
VMDAS = "vmdas02_os"
#: The ensemble rate at which the shadow rounds' CPU share is stated: 0.1 s per ensemble.
SHADOW_INTERVAL_S = 0.1
#: PyTorch and onnxruntime outputs of the same weights agree within this (m/s, float32).
TORCH_TOLERANCE = 1e-5

#: The paced end-to-end runs start at this rate (ensembles/s) and double ...
E2E_START_RATE = 100.0
#: ... at most this many times.
E2E_MAX_DOUBLINGS = 7
E2E_MIN_ENSEMBLES = 200

TARGETS: dict[str, tuple[str, float]] = {
    "chain_p99_us": ("<=", 1000.0),
    "shadow_core_share_at_10hz": ("<=", 0.10),
    "onnx_speedup_missbeamnet": (">=", 2.0),
    "onnx_speedup_libeamsnet": (">=", 2.0),
    "decode_vmdas02_os_per_s": (">=", 25_000.0),
    "decode_sim_per_s": (">=", 50_000.0),
    "rss_mb": ("<=", 120.0),
    "first_message_s": ("<=", 2.0),
    "e2e_latency_p99_ms": ("<=", 2.0),
    "e2e_latency_loaded_p99_ms": ("<=", 3.0),
}


class BenchError(Exception):
    """A measurement did not do the work it is meant to measure."""


@dataclass(frozen=True)
class Sizes:
    """How much work each measurement does."""

    chain: int
    warmup: int
    decode_repeats: int
    sim_ensembles: int
    e2e_unpaced: int  # ensembles of the unpaced run
    e2e_seconds: float  # length of each paced run
    e2e_bisections: int
    rss_messages: int

    @classmethod
    def for_run(cls, quick: bool) -> Sizes:
        if quick:
            return cls(200, 30, 3, 2000, 5000, 1.0, 0, 40)
        return cls(3000, 300, 15, 20_000, 40_000, 5.0, 3, 200)


# -- statistics --------------------------------------------------------------------------------


def percentiles(samples_s: Sequence[float]) -> dict[str, float]:
    """p50, p99 and max of durations given in seconds, in microseconds."""
    us = np.asarray(samples_s, dtype=np.float64) * 1e6
    p50, p99 = np.percentile(us, [50.0, 99.0])
    return {
        "p50": round(float(p50), 1),
        "p99": round(float(p99), 1),
        "max": round(float(us.max()), 1),
    }


def _p50_p99(samples_s: Sequence[float]) -> dict[str, float]:
    out = percentiles(samples_s)
    return {"p50": out["p50"], "p99": out["p99"]}


# -- inputs ------------------------------------------------------------------------------------


def sim_ensembles(n: int, seed: int = 0) -> list[Ensemble]:
    """``n`` ensembles as firmware-sim synthesises them (default trajectory, looped)."""
    samples = stream(
        load_trajectory(DEFAULT_TRAJECTORY), Generators.from_seed(seed).beams, loop=True
    )
    return [s.ensemble for s in itertools.islice(samples, n)]


def drop_pair(ensemble: Ensemble, pair: tuple[int, int]) -> Ensemble:
    """The ensemble with two beams reported missing (bad velocity, no range, 0 % good)."""
    bt = ensemble.bottom_track
    if bt is None:
        raise BenchError("simulator ensemble without bottom track")
    velocity, ranges = bt.velocity_m_s(), bt.range_m()
    velocity[list(pair)] = np.nan
    ranges[list(pair)] = np.nan
    return dataclasses.replace(ensemble, bottom_track=BottomTrack.from_si(velocity, ranges))


def two_beam_stream(n: int) -> tuple[list[bytes], list[Array]]:
    """PD0: ``HISTORY`` complete ensembles, then ``n`` with a pair missing (all six in turn);
    and every ensemble's complete beams."""
    ensembles = sim_ensembles(n + HISTORY)
    frames = [
        encode(e if i < HISTORY else drop_pair(e, PAIRS[i % len(PAIRS)]))
        for i, e in enumerate(ensembles)
    ]
    return frames, [_beams(e) for e in ensembles]


def _beams(ensemble: Ensemble) -> Array:
    if ensemble.bottom_track is None:
        raise BenchError("simulator ensemble without bottom track")
    return ensemble.bottom_track.velocity_m_s()


# -- chain and stages ----------------------------------------------------------------------------


@dataclass
class ChainRun:
    latency_s: list[float]
    cpu_s: list[float]  # CPU time of the process (every thread) for the same ensembles
    stages: Counter[str]
    requests: list[RepairRequest]
    shadow_cpu_s: list[float]  # CPU time of each ensemble's shadow round, after its messages
    prepare_cpu_s: list[float]  # CPU time of each ensemble's prepare of the next repair, before
    outcomes: Counter[str]  # "stage:outcome" of every attempt
    by_stage_s: dict[str, list[float]]  # latency_s by the stage that answered
    #: Repairs answered past a stage that failed (not one the trust rule skipped).
    fallbacks: int = 0
    #: :attr:`RepairChain.prepared` at the end of the run.
    prepared: dict[str, dict[str, int]] = field(default_factory=dict)


def bench_chain(
    config: Config, frames: Sequence[bytes], complete: Sequence[Array], warmup: int
) -> ChainRun:
    """Time each ensemble from PD0 bytes to MAVLink bytes through the bridge's own pipeline;
    after each, as the daemon does, its debug lines are written, the chain prepares the next
    repair, then a shadow round runs on its ``complete`` beams."""
    runner = ThreadedStageRunner()
    try:
        mav = config.mavlink
        pipeline = Pipeline(
            config,
            configured_chain(config, runner),
            MavlinkEncoder(mav.system_id, mav.component_id),
            boot_s=time.monotonic(),
        )
        parser = mavlink2.MAVLink(None)
        decoder = Pd0Decoder()
        shadow = pipeline.chain.shadow
        if shadow is None:
            raise BenchError("the configured chain has no shadow scoring")
        run = ChainRun([], [], Counter(), [], [], [], Counter(), {})
        for i, data in enumerate(frames):
            began, began_cpu = time.perf_counter(), time.process_time()
            decoder.feed(data)
            event = decoder.next_event()
            if not isinstance(event, Ensemble):
                raise BenchError(f"frame {i} did not decode: {event!r}")
            outputs = pipeline.process(event, time.time_ns() // 1000, time.monotonic())
            elapsed, cpu = time.perf_counter() - began, time.process_time() - began_cpu
            pipeline.flush_log()  # as the daemon does, once the messages are sent
            # the repair's own round (the next verdict) is taken as the daemon takes it; the
            # round recorded on the complete beams below replaces its verdict
            pipeline.shadow_round()
            prepare_began = time.process_time()
            if (ahead := pipeline.ahead()) is not None:
                pipeline.chain.prepare(ahead)
            prepare_cpu = time.process_time() - prepare_began
            shadow_began = time.process_time()
            shadow.observe(
                ensemble_time_s(event), complete[i], pipeline.solver.geometry(event)
            ).run()
            shadow_cpu = time.process_time() - shadow_began
            if i < HISTORY:  # complete ensembles that fill the history
                continue
            result, request = outputs.repair, outputs.request
            if not isinstance(result, RepairResult) or request is None:
                raise BenchError(f"frame {i}: expected a repaired two-beam ensemble, got {outputs}")
            _check_sent(i, parser, outputs.messages)
            if i >= HISTORY + warmup:
                run.latency_s.append(elapsed)
                run.cpu_s.append(cpu)
                run.stages[result.stage] += 1
                run.requests.append(request)
                run.shadow_cpu_s.append(shadow_cpu)
                run.prepare_cpu_s.append(prepare_cpu)
                run.outcomes.update(f"{a.stage}:{a.outcome}" for a in result.attempts)
                run.by_stage_s.setdefault(result.stage, []).append(elapsed)
                skipped = result.attempts[:-1]
                run.fallbacks += any(a.outcome is not Outcome.UNTRUSTED for a in skipped)
        run.prepared = pipeline.chain.prepared
        return run
    finally:
        runner.close()


def _check_sent(i: int, parser: Any, messages: Sequence[bytes]) -> None:
    """The frames of one ensemble hold one finite VISION_SPEED_ESTIMATE."""
    decoded = [parser.parse_char(m) for m in messages]
    vse = [m for m in decoded if m is not None and m.get_type() == "VISION_SPEED_ESTIMATE"]
    if len(vse) != 1:
        raise BenchError(f"frame {i}: the pipeline produced {len(vse)} VISION_SPEED_ESTIMATE")
    if not np.all(np.isfinite([vse[0].x, vse[0].y, vse[0].z])):
        raise BenchError(f"frame {i}: non-finite velocity sent")


def load_stages(models: Path) -> tuple[dict[str, Estimator], dict[str, str]]:
    """Every estimator that loads from ``models``, and why the others do not."""
    loaded = load_chain_stages(STAGE_NAMES, models)
    return (
        {s.name: s for s in loaded if not isinstance(s, UnavailableStage)},
        {s.name: s.reason for s in loaded if isinstance(s, UnavailableStage)},
    )


def _check_output(name: str, request: RepairRequest, out: Array) -> None:
    measured = list(request.measured)
    if out.shape != (4,) or not np.all(np.isfinite(out)):
        raise BenchError(f"{name} returned {out!r}")
    if not np.array_equal(out[measured], request.beams[measured]):
        raise BenchError(f"{name} changed the measured beams")


def time_interleaved(
    calls: dict[str, Callable[[RepairRequest], Array]], requests: Sequence[RepairRequest]
) -> dict[str, list[float]]:
    """Per request, each call in turn; its duration and a check of its output."""
    out: dict[str, list[float]] = {name: [] for name in calls}
    clock = time.perf_counter
    for request in requests:
        for name, call in calls.items():
            began = clock()
            result = call(request)
            out[name].append(clock() - began)
            _check_output(name, request, result)
    return out


def time_prepared(stage: Preparing, requests: Sequence[RepairRequest]) -> list[float]:
    """``estimate`` of a split network, or of a stage built on one, once its history part
    was prepared (untimed) for the request, as the bridge has it after the previous ensemble;
    each output checked."""
    out: list[float] = []
    clock = time.perf_counter
    for request in requests:
        stage.prepare(request.history)
        began = clock()
        result = stage.estimate(request)
        out.append(clock() - began)
        _check_output(stage.name, request, result)
    return out


# -- PyTorch eager mode --------------------------------------------------------------------------


class TorchStage:
    """A repair network in PyTorch eager mode, fed exactly as :class:`OnnxEstimator` feeds ORT."""

    def __init__(self, name: str, net: Any, history: int) -> None:
        import torch  # noqa: PLC0415  (the train extra)

        self.name = name
        self.net = net
        self.history = history
        self._torch = torch

    def estimate(self, request: RepairRequest) -> Array:
        torch = self._torch
        feeds = network_inputs((request,), self.history)
        with torch.inference_mode():
            result = self.net(*(torch.from_numpy(feeds[k]) for k in ("history", "current", "pair")))
        out: Array = with_missing((request,), result.numpy())[0]
        return out


#: PyTorch LSTM gates (input, forget, cell, output) as rows of ONNX's (input, output, forget, cell).
_ONNX_TO_TORCH_GATES = (0, 2, 3, 1)


def _lstm_weights(model: Any, prefix: str) -> dict[str, Array]:
    """State-dict entries of the one-layer LSTM ``prefix`` from the ONNX LSTM node's W, R, B."""
    from onnx import numpy_helper  # noqa: PLC0415  (the train extra)

    initializers = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    nodes = [n for n in model.graph.node if n.op_type == "LSTM"]
    if len(nodes) != 1:
        raise BenchError(f"expected one LSTM node, found {len(nodes)}")
    w, r, b = (initializers[name] for name in nodes[0].input[1:4])

    def gates(a: Array) -> Array:
        blocks = np.split(a, 4)
        return np.concatenate([blocks[g] for g in _ONNX_TO_TORCH_GATES])

    bias_ih, bias_hh = np.split(b[0], 2)
    return {
        f"{prefix}.weight_ih_l0": gates(w[0]),
        f"{prefix}.weight_hh_l0": gates(r[0]),
        f"{prefix}.bias_ih_l0": gates(bias_ih),
        f"{prefix}.bias_hh_l0": gates(bias_hh),
    }


def torch_stage(name: str, models: Path, manifest: Manifest) -> TorchStage:
    """Build network ``name`` from the training code with the weights of its shipped ONNX file."""
    import onnx  # noqa: PLC0415  (the train extra)
    import torch  # noqa: PLC0415
    from onnx import numpy_helper  # noqa: PLC0415

    from dvlbridge_lab.training.networks import libeamsnet, missbeamnet  # noqa: PLC0415

    entry = manifest.stage(name)
    history = manifest.history
    if entry.normalisation is None or entry.file is None:
        raise BenchError(f"{name}: the manifest records no normalisation or file")
    net = (missbeamnet if name == "missbeamnet" else libeamsnet)(entry.normalisation, history)
    model = onnx.load(str(models / entry.file))
    weights = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    lstm = [k.rsplit(".", 1)[0] for k in net.state_dict() if k.endswith("weight_ih_l0")]
    for prefix in lstm:
        weights |= _lstm_weights(model, prefix)
    state = net.state_dict()
    absent = [k for k in state if k not in weights]
    if absent:
        raise BenchError(f"{name}: no ONNX initializer for {absent}")
    net.load_state_dict({k: torch.from_numpy(np.array(weights[k])) for k in state})
    net.eval()
    return TorchStage(name, net, history)


def torch_available() -> bool:
    try:
        import onnx  # noqa: F401, PLC0415
        import torch  # noqa: F401, PLC0415
    except ImportError:
        return False
    return True


# -- decoding ----------------------------------------------------------------------------------


#: Bytes per ``feed`` in the decoder benchmark: what one read of a serial port returns at most.
READ_CHUNK = 4096


def _stream_decode(data: bytes) -> int:
    """Feed ``data`` in port-sized chunks and take every event, as the daemon does; ensembles."""
    decoder = Pd0Decoder()
    count = 0
    for start in range(0, len(data), READ_CHUNK):
        decoder.feed(data[start : start + READ_CHUNK])
        for event in decoder.events():
            if not isinstance(event, Ensemble):
                raise BenchError(f"decode error on a clean stream: {event}")
            count += 1
    if decoder.close() is not None:
        raise BenchError("the stream ended inside an ensemble")
    return count


def decode_rate(data: bytes, expected: Sequence[Ensemble] | int, repeats: int) -> dict[str, float]:
    """Ensembles per second of the streaming decoder on ``data``: best and median of ``repeats``.

    ``expected`` is the ensembles the data must decode to (checked once,
    untimed, with :func:`decode_all`), or just their count.
    """
    count = expected if isinstance(expected, int) else len(expected)
    if not isinstance(expected, int) and decode_all(data)[0] != list(expected):
        raise BenchError("decoded ensembles differ from the encoded ones")
    times = []
    for _ in range(repeats):
        began = time.perf_counter()
        decoded = _stream_decode(data)
        times.append(time.perf_counter() - began)
        if decoded != count:
            raise BenchError(f"decoded {decoded} ensembles of {count}")
    return {"best": round(count / min(times)), "median": round(count / float(np.median(times)))}


# -- the daemon ----------------------------------------------------------------------------------


_TIMESTAMP = re.compile(r'"timestamp":\s*"([^"]+)"')


def _sent_span_s(log_path: Path) -> float | None:
    """Seconds from the daemon's first to its last ``velocity.sent`` (from its debug log)."""
    first = last = None
    with log_path.open(errors="replace") as f:
        for line in f:
            if '"velocity.sent"' not in line:
                continue
            match = _TIMESTAMP.search(line)
            if match:
                stamp = datetime.fromisoformat(match.group(1).replace("Z", "+00:00")).timestamp()
                first = stamp if first is None else first
                last = stamp
    if first is None or last is None or last <= first:
        return None
    return last - first


@dataclass(frozen=True)
class E2eRun:
    speed: str  # ensembles per second asked of the simulator, or "max"
    offered: int  # valid ensembles sent while the daemon was connected
    messages: int
    lost: int
    rate: float | None  # messages per second while the daemon was sending
    pty_short_writes: int  # ensembles the pty could not take whole (the daemon read too slowly)
    queue_dropped: int  # ensembles the daemon dropped as stale (it processed too slowly)

    def as_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _wait_for_event(bridge: BridgeProcess, event: str, timeout: float) -> None:
    """Until the daemon logged ``event``; BenchError if it exits or the time runs out."""
    if not bridge.wait_for_event(event, timeout):
        raise BenchError(f"the daemon did not log {event}: see {bridge.log_path}")


def _bridge(
    link: Path, listener: MavlinkListener, workdir: Path, args: Sequence[str]
) -> BridgeProcess:
    return BridgeProcess(
        link,
        listener.url,
        workdir / "bridge.log",
        ["--attitude", "dvl", *args],
        env={"DVLBRIDGE_SERIAL_RECONNECT_MAX_S": "0.05"},
    )


def replay(
    bridge: BridgeProcess,
    listener: MavlinkListener,
    sim_args: Sequence[str],
    workdir: Path,
    *,
    drain_timeout: float,
) -> tuple[SimReport, BridgeLog]:
    """Once the daemon is up, run the simulator on its port until it ends; then stop both.

    The listener receives until the simulator ends and the messages stop
    (``drain_timeout`` at most), and is closed. A daemon that does not exit
    with 0 on SIGTERM is an error.
    """
    sim: SimProcess | None = None
    try:
        _wait_for_event(bridge, "bridge.starting", timeout=60.0)
        sim = SimProcess(Path(bridge.port), sim_args, workdir / "sim.log")
        sim.wait_for_link()
        while sim.running() and bridge.running():
            listener.poll(0.1)
        listener.drain_quiet(QUIET_S, timeout=drain_timeout)
    finally:
        if sim is not None:
            sim.stop()
        code, _ = bridge.terminate()
        listener.close()
    if code != 0:
        raise BenchError(f"the daemon exited with {code}: see {workdir}")
    return sim.report(), bridge.digest()


def e2e_run(ensembles: int, speed: float | None, workdir: Path, config_file: Path) -> E2eRun:
    """Simulator -> daemon -> listener at ``speed`` ensembles/s (None: unpaced).

    The daemon starts first and the simulator only once it is up, so the
    run measures the stream, not the daemon's start-up; ensembles are
    accounted by number with the soak's :func:`account`.
    """
    workdir.mkdir(parents=True, exist_ok=True)
    listener = MavlinkListener()
    link = workdir / "dvl"
    bridge = _bridge(
        link, listener, workdir, ["--log-level", "debug", "--config", str(config_file)]
    )
    pace = "max" if speed is None else f"{speed:g}"
    sim_args = ["--loop", "--count", str(ensembles), "--speed", pace]
    sim_report, digest = replay(bridge, listener, sim_args, workdir, drain_timeout=60.0)
    offered, _, _ = account(sim_report, digest)
    if offered == 0 and speed is not None:
        raise BenchError(f"the daemon traced no ensemble: see {workdir}")
    span = _sent_span_s(workdir / "bridge.log")
    return E2eRun(
        speed=pace,
        offered=offered,
        messages=listener.speeds,
        lost=max(0, offered - listener.speeds),
        rate=round(listener.speeds / span, 1) if span else None,
        pty_short_writes=sim_report.writes_short,
        queue_dropped=int(digest.final.get("queue_dropped", 0)),
    )


def e2e_sweep(sizes: Sizes, workdir: Path, config_file: Path) -> tuple[E2eRun, list[E2eRun]]:
    """The unpaced run, then the highest lossless paced rate.

    Paced runs of ``sizes.e2e_seconds`` each double the rate from
    :data:`E2E_START_RATE` until one loses an ensemble, then bisect between
    the last lossless and the first lossy rate ``sizes.e2e_bisections``
    times. Returns the unpaced run and every paced one, in order.
    """

    def paced(rate: float, k: int) -> E2eRun:
        n = max(E2E_MIN_ENSEMBLES, round(rate * sizes.e2e_seconds))
        return e2e_run(n, rate, workdir / f"paced-{k}", config_file)

    unpaced = e2e_run(sizes.e2e_unpaced, None, workdir / "max", config_file)
    if unpaced.offered == 0:  # the burst ended before the daemon opened the pty: a longer one
        unpaced = e2e_run(4 * sizes.e2e_unpaced, None, workdir / "max-long", config_file)
    runs: list[E2eRun] = []
    good: float | None = None
    bad: float | None = None
    rate = E2E_START_RATE
    while bad is None and len(runs) < E2E_MAX_DOUBLINGS:
        runs.append(paced(rate, len(runs)))
        if runs[-1].lost == 0:
            good, rate = rate, rate * 2.0
        else:
            bad = rate
    for _ in range(sizes.e2e_bisections):
        if bad is None:
            break
        low = good if good is not None else 0.0
        rate = float(round((low + bad) / 2.0))
        if rate <= low or rate >= bad:
            break
        runs.append(paced(rate, len(runs)))
        if runs[-1].lost == 0:
            good = rate
        else:
            bad = rate
    return unpaced, runs


def highest_lossless(runs: Sequence[E2eRun]) -> E2eRun | None:
    lossless = [r for r in runs if r.lost == 0]
    return max(lossless, key=lambda r: float(r.speed)) if lossless else None


@dataclass(frozen=True)
class StartupRun:
    first_message_s: float
    rss_mb: float
    stages: dict[str, int]


def startup_run(messages: int, workdir: Path, config_file: Path, first_stage: str) -> StartupRun:
    """Start the daemon on a running simulator that drops two beams; time its first message.

    Peak RSS is read once ``messages`` velocities arrived, after the daemon
    repaired ensembles with its first stage (checked in its final stats).
    """
    workdir.mkdir(parents=True, exist_ok=True)
    listener = MavlinkListener()
    link = workdir / "dvl"
    # random two-beam dropouts of 2-10 s between complete stretches: history, then repairs
    sim_args = ["--loop", "--speed", "50", "--drop-random", "0.2"]
    sim = SimProcess(link, sim_args, workdir / "sim.log")
    bridge: BridgeProcess | None = None
    try:
        sim.wait_for_link()
        started = time.monotonic()
        bridge = _bridge(link, listener, workdir, ["--config", str(config_file)])
        if not listener.wait(lambda: listener.speeds >= 1, timeout=60.0):
            raise BenchError(f"no VISION_SPEED_ESTIMATE within 60 s: see {workdir}")
        assert listener.last_speed_at is not None
        first = listener.last_speed_at - started
        if not listener.wait(lambda: listener.speeds >= messages, timeout=120.0):
            raise BenchError(f"fewer than {messages} messages: see {workdir}")
        hwm = bridge.peak_rss_kb()
        if hwm is None:
            raise BenchError("the daemon's /proc status is unreadable")
    finally:
        sim.stop()
        if bridge is not None:
            bridge.terminate()
        listener.close()
    stages = {str(k): int(v) for k, v in bridge.digest().final.get("stages", {}).items()}
    if not stages.get(first_stage):
        raise BenchError(f"the daemon never answered with {first_stage}: stages {stages}")
    return StartupRun(round(first, 3), round(hwm / 1024.0, 1), stages)


# -- the whole run -------------------------------------------------------------------------------


def _daemon_config(repair: RepairConfig, workdir: Path) -> Path:
    """The daemon's configuration file: the benchmark's models folder and repair order."""
    path = workdir / "bench.toml"
    path.write_text(
        f"[repair]\nmodels_dir = {json.dumps(repair.models_dir)}\n"
        f"order = {json.dumps(list(repair.order))}\n",
        encoding="utf-8",
    )
    return path


def _verdicts(result: dict[str, Any]) -> dict[str, dict[str, Any]]:
    values: dict[str, float | None] = {
        "chain_p99_us": result["chain_latency_us"]["p99"],
        "shadow_core_share_at_10hz": result["shadow_core_share_at_10hz"],
        "decode_vmdas02_os_per_s": result["decode_ensembles_per_s"][VMDAS],
        "decode_sim_per_s": result["decode_ensembles_per_s"]["sim"],
        "rss_mb": result["rss_mb"],
        "first_message_s": result["first_message_s"],
        "e2e_latency_p99_ms": result["e2e_latency_ms"]["p99"],
        "e2e_latency_loaded_p99_ms": result["e2e_latency_loaded_ms"]["p99"],
    }
    speedup = result["details"].get("onnx_speedup_p50") or {}
    for name in TORCH_NETWORKS:
        values[f"onnx_speedup_{name}"] = speedup.get(name)
    out = {}
    for key, (op, target) in TARGETS.items():
        value = values[key]
        met = None if value is None else (value <= target if op == "<=" else value >= target)
        out[key] = {"value": value, "target": f"{op} {target:g}", "met": met}
    return out


def _bench_decoder(sizes: Sizes, details: dict[str, Any]) -> dict[str, float]:
    """Decoder rates on the real recording and on simulator ensembles (best of the repeats)."""
    real = (data_dir() / "pd0" / f"{VMDAS}.ENR").read_bytes()
    real_count = sum(isinstance(e, Ensemble) for e in decode_all(real)[0])
    sim = sim_ensembles(sizes.sim_ensembles)
    sim_rates = decode_rate(b"".join(encode(e) for e in sim), sim, sizes.decode_repeats)
    real_rates = decode_rate(real, real_count, sizes.decode_repeats)
    details["decode"] = {
        VMDAS: {"ensembles": real_count, "bytes": len(real), **real_rates},
        "sim": {"ensembles": len(sim), "bytes_each": len(encode(sim[0])), **sim_rates},
        "repeats": sizes.decode_repeats,
    }
    return {VMDAS: real_rates["best"], "sim": sim_rates["best"]}


def _bench_pipeline(config: Config, sizes: Sizes, details: dict[str, Any]) -> ChainRun:
    """The product's pipeline on two-beam ensembles. Each must be answered by the first stage
    the trust rule left, up to ``1 - MIN_TRUSTED_SHARE`` fall-backs, and the first stage of
    the order must answer at least ``MIN_FIRST_STAGE_SHARE`` of them."""
    frames, complete = two_beam_stream(sizes.warmup + sizes.chain)
    chain = bench_chain(config, frames, complete, sizes.warmup)
    details["chain"] = {
        "ensembles": len(chain.latency_s),
        "warmup": sizes.warmup,
        "runner": "ThreadedStageRunner",
        "cpu_us": percentiles(chain.cpu_s),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "answered_by": dict(chain.stages),
        "latency_by_stage_us": {k: percentiles(v) for k, v in sorted(chain.by_stage_s.items())},
        "fallbacks": chain.fallbacks,
        "attempts": dict(chain.outcomes),
        "shadow_cpu_us": percentiles(chain.shadow_cpu_s),
        "prepare_cpu_us": percentiles(chain.prepare_cpu_s),
        "prepared": chain.prepared,
    }
    if max(chain.shadow_cpu_s) <= 0.0:
        raise BenchError("the shadow rounds did no measurable work")
    n = len(chain.latency_s)
    if chain.fallbacks > (1.0 - MIN_TRUSTED_SHARE) * n:
        raise BenchError(f"{chain.fallbacks} of {n} repairs fell back: {dict(chain.outcomes)}")
    first = config.repair.order[0]
    if chain.stages[first] < MIN_FIRST_STAGE_SHARE * n:
        raise BenchError(f"the chain answered with {dict(chain.stages)}, too seldom {first}")
    return chain


def _torch_calls(
    models: Path, stages: dict[str, Estimator]
) -> tuple[dict[str, Callable[[RepairRequest], Array]], str]:
    """The PyTorch-eager twins of the networks that loaded, and a note on what was used."""
    if not torch_available():
        return {}, "torch or onnx not importable (install the train extra)"
    import torch  # noqa: PLC0415

    torch.set_num_threads(1)
    manifest = read_manifest(models)
    calls: dict[str, Callable[[RepairRequest], Array]] = {
        f"torch:{name}": torch_stage(name, models, manifest).estimate
        for name in TORCH_NETWORKS
        if name in stages
    }
    return calls, f"torch {torch.__version__}, 1 thread, weights from the ONNX initializers"


def _bench_stages(
    models: Path, requests: Sequence[RepairRequest], sizes: Sizes, details: dict[str, Any]
) -> tuple[dict[str, dict[str, float]], dict[str, dict[str, float]] | None]:
    """Each stage alone, interleaved with its PyTorch twin; (stage latency, torch latency)."""
    stages, unavailable = load_stages(models)
    torch_calls, torch_note = _torch_calls(models, stages)
    calls: dict[str, Callable[[RepairRequest], Array]] = {n: s.estimate for n, s in stages.items()}
    calls |= torch_calls
    for call in calls.values():  # warm-up
        for request in requests[: sizes.warmup]:
            call(request)
    timings = time_interleaved(calls, requests)
    stage_latency = {n: _p50_p99(timings[n]) for n in stages}
    torch_latency: dict[str, dict[str, float]] = {}
    diff: dict[str, float] = {}
    speedup: dict[str, float] = {}
    for key in torch_calls:
        name = key.removeprefix("torch:")
        torch_latency[name] = _p50_p99(timings[key])
        diff[name] = max(
            float(np.max(np.abs(calls[key](r) - calls[name](r)))) for r in requests[:200]
        )
        if diff[name] > TORCH_TOLERANCE:
            raise BenchError(f"{name}: PyTorch and onnxruntime differ by {diff[name]:.2e} m/s")
        speedup[name] = round(torch_latency[name]["p50"] / stage_latency[name]["p50"], 2)
    details["stages"] = {
        "requests": len(requests),
        "unavailable": unavailable,
        "prepared_us": {
            n: _p50_p99(time_prepared(s, requests))
            for n, s in stages.items()
            if isinstance(s, Preparing) and s.prepares
        },
        "torch": torch_note,
        "torch_vs_onnx_max_abs_diff_m_s": diff,
    }
    details["onnx_speedup_p50"] = speedup or None
    return stage_latency, torch_latency or None


def _bench_processes(
    repair: RepairConfig, sizes: Sizes, details: dict[str, Any], progress: Callable[[str], None]
) -> tuple[E2eRun, StartupRun]:
    """The daemon as a process: the end-to-end sweep, then start-up and memory."""
    with contextlib.ExitStack() as stack:
        workdir = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="dvlbench-")))
        config_file = _daemon_config(repair, workdir)
        saturated, steps = e2e_sweep(sizes, workdir, config_file)
        progress("start-up and memory")
        startup = startup_run(sizes.rss_messages, workdir / "startup", config_file, repair.order[0])
    best = highest_lossless(steps)
    details["e2e"] = {
        "method": "paced runs doubling from 100/s until one loses an ensemble, then bisection; "
        "the highest lossless rate is e2e_ensembles_per_s",
        "seconds_per_run": sizes.e2e_seconds,
        "daemon_log_level": "debug (per-ensemble accounting)",
        "max_speed": saturated.as_json(),
        "sweep": [s.as_json() for s in steps],
        "lossless_found": best is not None,
    }
    details["startup"] = {"messages": sizes.rss_messages, "stages": startup.stages}
    return (best if best is not None else steps[0]), startup


def _bench_latency(repair: RepairConfig, quick: bool) -> dict[str, Any]:
    """End-to-end latency, quiet and loaded (:mod:`dvlbridge_lab.latency`)."""
    from dvlbridge_lab.latency import latency_runs  # noqa: PLC0415  (it imports this module)

    with tempfile.TemporaryDirectory(prefix="dvllatency-") as tmp:
        workdir = Path(tmp)
        return latency_runs(quick, workdir, _daemon_config(repair, workdir))


def run_bench(
    quick: bool = False,
    models: Path | None = None,
    progress: Callable[[str], None] = lambda line: None,
    *,
    budget_ms: float | None = None,
    order: Sequence[str] = DEFAULT_ORDER,
) -> dict[str, Any]:
    """Every measurement, in one run; the JSON document of ``dvlbridge bench --json``.
    ``budget_ms`` replaces the in-process chain's configured repair budget; ``order`` is the
    repair order of the chain and of the daemon."""
    sizes = Sizes.for_run(quick)
    models = shipped_models_dir() if models is None else models
    repair = dataclasses.replace(Config().repair, models_dir=str(models), order=tuple(order))
    if budget_ms is not None:
        repair = dataclasses.replace(repair, budget_ms=budget_ms)
    config = Config(repair=repair)
    details: dict[str, Any] = {
        "quick": quick,
        "cpus": os.cpu_count(),
        "load_average_start": [round(x, 2) for x in os.getloadavg()],
        "models": str(models),
        "chain_budget_ms": config.repair.budget_ms,
        "order": list(config.repair.order),
    }
    progress("decoder")
    decode = _bench_decoder(sizes, details)
    progress("repair chain")
    chain = _bench_pipeline(config, sizes, details)
    progress("stages")
    stage_latency, torch_latency = _bench_stages(models, chain.requests, sizes, details)
    progress("end to end")
    e2e, startup = _bench_processes(repair, sizes, details, progress)
    progress("end-to-end latency, quiet and loaded")
    latency = _bench_latency(repair, quick)
    details["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
    result: dict[str, Any] = {
        "chain_latency_us": percentiles(chain.latency_s),
        "shadow_core_share_at_10hz": float(np.mean(chain.shadow_cpu_s)) / SHADOW_INTERVAL_S,
        "stage_latency_us": stage_latency,
        "torch_eager_us": torch_latency,
        "decode_ensembles_per_s": decode,
        "e2e_ensembles_per_s": float(e2e.speed),
        "e2e_lost": e2e.lost,
        "rss_mb": startup.rss_mb,
        "first_message_s": startup.first_message_s,
        "e2e_latency_ms": latency["e2e_latency_ms"],
        "e2e_latency_loaded_ms": latency["e2e_latency_loaded_ms"],
        "ensemble_wire_ms_115200": latency["ensemble_wire_ms_115200"],
        "details": details,
    }
    details["e2e_latency"] = latency["details"]
    details["targets"] = _verdicts(result)
    return result


def targets_table(result: dict[str, Any]) -> Iterator[str]:
    """One line per target: value, target, met or missed."""
    for key, verdict in result["details"]["targets"].items():
        state = {True: "met", False: "MISSED", None: "not measured"}[verdict["met"]]
        yield f"{key:28s} {verdict['value']!s:>12s}  target {verdict['target']:>10s}  {state}"
