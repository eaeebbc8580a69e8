"""End-to-end latency: the last byte of an ensemble on the pty to its MAVLink datagram.

``firmware-sim`` replays at :data:`RATE_HZ` ensembles/s on a pty with random
two-beam dropouts (about 30 % of the time) and logs, per ensemble, the
CLOCK_MONOTONIC times just before and just after the one ``write`` of its
bytes (``--log-writes``). The time before is the reference: a pty takes the
bytes at once, but the simulator may be preempted after the write and read
the clock late (on a busy machine, after the daemon has already answered).
The spread between the two is reported.
The daemon reads the pty and sends VISION_SPEED_ESTIMATE over UDP to a
listener in this process. CLOCK_MONOTONIC is one clock for every process of
the machine.

The moment of receipt is the kernel's: the listener's socket stamps each
datagram as it arrives (SO_TIMESTAMPNS), so the figure is the daemon's and
not the time this process, competing with the load like any other, takes to
be scheduled and read it. That stamp is on CLOCK_REALTIME; it is moved to
CLOCK_MONOTONIC by the offset between the two clocks, read at the start and
the end of the run (the two readings and their spread are reported). The
time at which the listener process read the datagram (CLOCK_MONOTONIC
directly) is reported too, as ``read_by_listener_ms``.

Each message is matched to its ensemble exactly: the daemon's debug log
gives, for every ``velocity.sent``, the ensemble number and the message's
``time_usec``, which the listener reads from the message. A message that does
not match, or an ensemble matched twice, stops the benchmark.

The run is repeated with :data:`LOAD_PROCESSES` CPU-bound processes at
normal priority. The daemon is started through :mod:`dvlbridge_lab.scheduled`,
which applies the unit's scheduling settings (``Nice=``,
``CPUSchedulingPolicy=``, ...) before exec as systemd does; without root it
cannot raise priority and the run says so.
"""

from __future__ import annotations

import contextlib
import os
import pty
import select
import statistics
import subprocess
import sys
import threading
import time
import tty
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dvlbridge.repair.registry import STAGE_NAMES
from dvlbridge_lab import scheduled
from dvlbridge_lab.bench import BenchError, percentiles, replay
from dvlbridge_lab.harness import (
    Arrival,
    BridgeLog,
    BridgeProcess,
    MavlinkListener,
    SimReport,
)
from dvlbridge_lab.unitfile import UNIT_PATH, ServiceUnit

#: Ensembles per second: the recorded 1 Hz stream replayed ten times faster.
RATE_HZ = 10.0
#: Seconds of stream per measured run (quick: a smoke run).
SECONDS, QUICK_SECONDS = 60.0, 10.0
#: firmware-sim --drop-random: a dropout lasts 2-10 ensembles (6 on average), so starting one
#: with probability p per ensemble outside a dropout keeps 6 / (6 + 1/p) of them in one: 30 %.
DROP_RANDOM = 0.07
#: CPU-bound processes of the loaded runs (the machine has two cores).
LOAD_PROCESSES = 2
#: The DVL's serial line: 115200 baud, 8N1 (ten bit times per byte).
BAUD = 115_200
BITS_PER_BYTE = 10
#: The process a loaded run competes with, given the process id of the one that starts it: it
#: ends when that process is gone (a benchmark killed outright leaves no loop behind).
CPU_HOG = "import os, sys\nparent = int(sys.argv[1])\nwhile os.getppid() == parent:\n    pass\n"
#: The kernel's share: writes of one ensemble's size to a bare pty, and the time between them.
PTY_WRITES, PTY_INTERVAL_S = 300, 0.02


def wire_ms(nbytes: int, baud: int = BAUD) -> float:
    """Time one ensemble of ``nbytes`` takes on the serial line."""
    return nbytes * BITS_PER_BYTE / baud * 1e3


def ms(samples_s: list[float]) -> dict[str, float]:
    """p50, p99 and max in milliseconds."""
    return {k: round(v / 1e3, 3) for k, v in percentiles(samples_s).items()}


def pty_wakeup_s(nbytes: int, writes: int = PTY_WRITES) -> list[float]:
    """From just before ``write()`` of ``nbytes`` to a bare pty to the moment a thread blocked
    in ``select`` on its other side has them: what the kernel alone adds, on this machine."""
    master, slave = pty.openpty()
    tty.setraw(slave)
    woke: list[int] = []
    done = threading.Event()

    def reader() -> None:
        got = 0
        while len(woke) < writes:
            select.select([slave], [], [])
            now = time.monotonic_ns()
            got += len(os.read(slave, 65536))
            if got >= nbytes:
                woke.append(now)
                got = 0
        done.set()

    thread = threading.Thread(target=reader, name="pty-reader", daemon=True)
    thread.start()
    wrote = []
    try:
        for _ in range(writes):
            time.sleep(PTY_INTERVAL_S)
            wrote.append(time.monotonic_ns())
            os.write(master, b"\x7f" * nbytes)
        if not done.wait(10.0):
            raise BenchError(f"the pty reader woke for {len(woke)} of {writes} writes")
    finally:
        os.close(master)
        os.close(slave)
    return [(w - s) / 1e9 for s, w in zip(wrote, woke, strict=True)]


@contextlib.contextmanager
def cpu_load(processes: int) -> Iterator[None]:
    """``processes`` busy loops at normal priority for the duration of the block."""
    command = [sys.executable, "-c", CPU_HOG, str(os.getpid())]
    hogs = [subprocess.Popen(command) for _ in range(processes)]
    try:
        yield
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()


@dataclass(frozen=True)
class LatencyRun:
    latency_s: list[float]
    written: int  # ensembles the simulator wrote
    write_s: list[float]  # time the simulator took to write each (its two clock readings)
    read_s: list[float]  # write to the listener process reading the datagram
    clock_offsets: list[ClockOffset]  # at the start and the end of the run
    messages: int  # VISION_SPEED_ESTIMATE received
    stages: Counter[str]  # stage that answered, per matched message
    bytes_per_ensemble: int  # median
    load: int
    scheduling: str
    load_average: list[float]
    #: per matched ensemble: the stage, its steps through the daemon's processor (µs, the
    #: daemon's log) and its latency (s)
    daemon_steps: list[tuple[str, dict[str, float | None], float]]

    def summary(self) -> dict[str, Any]:
        repaired = sum(n for stage, n in self.stages.items() if stage in STAGE_NAMES)
        return {
            "latency_ms": ms(self.latency_s),
            "written": self.written,
            "sim_write_ms": ms(self.write_s),
            "read_by_listener_ms": ms(self.read_s),
            "realtime_offset_drift_us": round(
                (self.clock_offsets[1].offset_ns - self.clock_offsets[0].offset_ns) / 1e3, 3
            ),
            "realtime_offset_uncertainty_us": round(
                max(o.uncertainty_ns for o in self.clock_offsets) / 1e3, 3
            ),
            "messages": self.messages,
            "matched": len(self.latency_s),
            "repaired_share": round(repaired / max(1, len(self.latency_s)), 3),
            "stages": dict(self.stages),
            "daemon_us": daemon_us(self.daemon_steps),
            "load_processes": self.load,
            "scheduling": self.scheduling,
            "load_average_end": self.load_average,
        }


@dataclass(frozen=True)
class ClockOffset:
    """CLOCK_REALTIME minus CLOCK_MONOTONIC, from the closest of many back-to-back readings."""

    offset_ns: int
    uncertainty_ns: int  # the narrowest monotonic bracket around a realtime reading

    @classmethod
    def read(cls, tries: int = 2000) -> ClockOffset:
        best: ClockOffset | None = None
        for _ in range(tries):
            before = time.monotonic_ns()
            real = time.clock_gettime_ns(time.CLOCK_REALTIME)
            after = time.monotonic_ns()
            if best is None or after - before < best.uncertainty_ns:
                best = cls(real - (before + after) // 2, after - before)
        assert best is not None
        return best


def daemon_us(
    steps: list[tuple[str, dict[str, float | None], float]],
) -> dict[str, dict[str, Any]]:
    """p50 / p99 / max (µs) of each step through the daemon's processor, for the measured and
    the repaired (two-beam) ensembles apart (a step an ensemble did not take is left out);
    with ``e2e_us``, their latency, and ``outside_us``, what of it the processor's steps do
    not account for: the pty, the reader thread, the decoding, and the datagram's way to the
    listener's socket."""
    kinds = {"measured": {"measured"}, "repaired": set(STAGE_NAMES)}
    out: dict[str, dict[str, Any]] = {}
    for kind, stages in kinds.items():
        rows = [(s, latency) for stage, s, latency in steps if stage in stages]
        names = dict.fromkeys(k for row, _ in rows for k in row)
        values = {k: [v / 1e6 for row, _ in rows if (v := row.get(k)) is not None] for k in names}
        values["e2e_us"] = [latency for _, latency in rows]
        values["outside_us"] = [
            latency - sum(v for v in row.values() if v is not None) / 1e6 for row, latency in rows
        ]
        out[kind] = {"ensembles": len(rows)} | {k: percentiles(v) for k, v in values.items() if v}
    return out


def match(
    arrivals: list[tuple[int, int]], sent_usec: dict[int, int], written_ns: dict[int, int]
) -> tuple[list[float], list[int]]:
    """Seconds from write to receipt per message, and the ensemble of each, matched exactly.

    ``arrivals``: (time_usec, CLOCK_MONOTONIC ns received) per message;
    ``sent_usec``: the daemon's time_usec -> ensemble number; ``written_ns``:
    ensemble number -> CLOCK_MONOTONIC ns of its write.
    """
    latency, ensembles = [], []
    for usec, received_ns in arrivals:
        ensemble = sent_usec.get(usec)
        if ensemble is None or ensemble not in written_ns:
            raise BenchError(f"message time_usec={usec} matches no ensemble written")
        delay_ns = received_ns - written_ns[ensemble]
        if delay_ns <= 0:
            raise BenchError(f"ensemble {ensemble} received before it was written")
        latency.append(delay_ns / 1e9)
        ensembles.append(ensemble)
    if len(set(ensembles)) != len(ensembles):
        raise BenchError("an ensemble was matched to two messages")
    return latency, ensembles


def _scheduling(unit: Path) -> tuple[list[str], str]:
    """The launcher applying the unit's scheduling, and what it applies."""
    settings = ServiceUnit.read(unit).scheduling
    if os.geteuid() != 0:
        return [], f"not applied (raising priority needs root): {settings}"
    return scheduled.command(unit), f"as the unit: {settings}"


@dataclass
class _Stream:
    """What one run recorded, before matching."""

    sim: SimReport
    bridge: BridgeLog
    arrivals: list[Arrival]
    offsets: list[ClockOffset]  # at the start and the end
    load_average: list[float]


def _stream(
    seconds: float, workdir: Path, config_file: Path, *, load: int, launcher: list[str], seed: int
) -> _Stream:
    """Run the simulator into the daemon (started first) with ``load`` busy processes."""
    workdir.mkdir(parents=True, exist_ok=True)
    listener = MavlinkListener(keep_times=True)
    link = workdir / "dvl"
    bridge = BridgeProcess(
        link,
        listener.url,
        workdir / "bridge.log",
        ["--attitude", "dvl", "--log-level", "debug", "--config", str(config_file)],
        env={"DVLBRIDGE_SERIAL_RECONNECT_MAX_S": "0.05"},
        launcher=launcher,
    )
    sim_args = [
        "--loop", "--count", str(round(seconds * RATE_HZ)), "--speed", f"{RATE_HZ:g}",
        "--drop-random", str(DROP_RANDOM), "--seed", str(seed), "--log-writes",
    ]  # fmt: skip
    offsets = [ClockOffset.read()]
    with cpu_load(load):
        sim, digest = replay(bridge, listener, sim_args, workdir, drain_timeout=30.0)
        load_average = [round(x, 2) for x in os.getloadavg()]
    offsets.append(ClockOffset.read())
    return _Stream(sim, digest, listener.speed_arrivals, offsets, load_average)


def latency_run(
    seconds: float,
    workdir: Path,
    config_file: Path,
    *,
    load: int = 0,
    unit: Path | None = UNIT_PATH,
    seed: int = 0,
) -> LatencyRun:
    """One run: simulator -> daemon (with the unit's scheduling, unless ``unit`` is None)."""
    launcher, how = _scheduling(unit) if unit is not None else ([], "default (none applied)")
    run = _stream(seconds, workdir, config_file, load=load, launcher=launcher, seed=seed)
    began = {n: times[0] for n, times in run.sim.write_ns.items()}
    if any(a.kernel_ns is None for a in run.arrivals):
        raise BenchError("a datagram came without the kernel's receive time")
    offset = (run.offsets[0].offset_ns + run.offsets[1].offset_ns) // 2
    kernel = [(a.usec, (a.kernel_ns or 0) - offset) for a in run.arrivals]
    latency, ensembles = match(kernel, run.bridge.sent_usec, began)
    read, _ = match([(a.usec, a.received_ns) for a in run.arrivals], run.bridge.sent_usec, began)
    stages = Counter(run.bridge.sent_stage[e] for e in ensembles)
    # Which stage answers is the trust rule's verdict on a few dozen shadow rounds here (ten
    # seconds in a quick run): the chain run times the default's first stage on 3,000 repairs.
    if not latency or not any(stages[name] for name in STAGE_NAMES):
        raise BenchError(f"no message repaired: {dict(stages)}; see {workdir}")
    return LatencyRun(
        latency_s=latency,
        written=len(run.sim.write_ns),
        write_s=[(after - before) / 1e9 for before, after in run.sim.write_ns.values()],
        read_s=read,
        clock_offsets=run.offsets,
        messages=len(run.arrivals),
        stages=stages,
        bytes_per_ensemble=round(statistics.median(run.sim.written_bytes)),
        load=load,
        scheduling=how,
        load_average=run.load_average,
        daemon_steps=[
            (run.bridge.sent_stage[e], run.bridge.timing[e], delay)
            for e, delay in zip(ensembles, latency, strict=True)
            if e in run.bridge.timing
        ],
    )


def latency_runs(quick: bool, workdir: Path, config_file: Path) -> dict[str, Any]:
    """The quiet and the loaded run with the unit's scheduling, and a loaded one without it."""
    seconds = QUICK_SECONDS if quick else SECONDS
    started = time.monotonic()
    quiet = latency_run(seconds, workdir / "quiet", config_file)
    loaded = latency_run(seconds, workdir / "loaded", config_file, load=LOAD_PROCESSES)
    default = latency_run(
        seconds, workdir / "loaded-default", config_file, load=LOAD_PROCESSES, unit=None
    )
    nbytes = quiet.bytes_per_ensemble
    kernel = pty_wakeup_s(nbytes)
    return {
        "e2e_latency_ms": ms(quiet.latency_s),
        "e2e_latency_loaded_ms": ms(loaded.latency_s),
        "ensemble_wire_ms_115200": round(wire_ms(nbytes), 3),
        "details": {
            "method": "firmware-sim --log-writes (CLOCK_MONOTONIC just before the one write of "
            "the ensemble's bytes to the pty) to the kernel's receive time of the datagram at "
            "the listener (SO_TIMESTAMPNS, moved to CLOCK_MONOTONIC); matched by time_usec "
            "through the daemon's velocity.sent log lines",
            "rate_hz": RATE_HZ,
            "seconds_per_run": seconds,
            "drop_random": DROP_RANDOM,
            "bytes_per_ensemble": nbytes,
            "pty_wakeup_ms": ms(kernel),
            "quiet": quiet.summary(),
            "loaded": loaded.summary(),
            "loaded_default_scheduling": default.summary(),
            "wall_s": round(time.monotonic() - started, 1),
        },
    }
