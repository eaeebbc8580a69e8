"""``dvlbridge soak``: replay hours of data through the real daemon and account for every ensemble.

``firmware-sim --loop`` sends the Snapir trajectory as PD0 on a
pseudo-terminal (1 Hz of recorded time, replayed ``--speed`` times faster,
with random two-beam dropouts and byte corruption); a ``dvlbridge`` process
reads it as its serial port and sends MAVLink to a UDP socket this command
listens on. At the end it prints:

* ensembles sent, and the valid ones among them (not destroyed by an
  injected fault, not dropped by the pty because the bridge read too slowly);
* messages received (VISION_SPEED_ESTIMATE), and every valid ensemble
  without its message;
* the bridge's RSS after warm-up and at the end, and its peak;
* warning and error log lines, beyond the injected faults.

Each ensemble is traced by number through the bridge's ``velocity.sent``,
``velocity.none`` and ``ensemble.dropped_stale`` events, so the bridge runs at
log level debug. The bridge flushes its input when it opens the port, so
ensembles sent before it first connected are not counted as sent to it.

Every valid ensemble must come to its message or to an outcome the bridge
counts, logs and bounds (:data:`ACCOUNTED`): a stale drop after a scheduling
stall (at most ``max_stale``), or a repair that failed for want of history
because the ensembles before it never reached the solver (the start, or a gap
of destroyed and stale-dropped ensembles longer than ``[dvl]
max_history_gap_s``, after which the history is too old to use). Anything else
without a message (a valid ensemble with no trace, a repair that failed with
history) fails the run.

The processes and the listener come from :mod:`dvlbridge_lab.harness`.
"""

from __future__ import annotations

import argparse
import bisect
import contextlib
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from dvlbridge.config import DvlConfig
from dvlbridge.repair.base import HISTORY
from dvlbridge.velocity import NoVelocity

#: Recorded time per ensemble (the Navigator pings at 1 Hz).
from dvlbridge_lab.harness import (
    EXPECTED_WARNINGS,
    BridgeLog,
    BridgeProcess,
    MavlinkListener,
    SimProcess,
    SimReport,
)

ENSEMBLE_PERIOD_S = 1.0
#: Messages after which the bridge counts as warmed up (models loaded, first repairs done).
WARMUP_MESSAGES = 1000
#: The run is over when no message has arrived for this long after the simulator ended.
QUIET_S = 2.0
RSS_SAMPLE_S = 1.0
#: Allowed RSS growth between warm-up and the end.
MAX_RSS_GROWTH_KB = 5 * 1024
#: A two-beam ensemble among the first ones the bridge sees cannot be repaired:
#: the estimators need HISTORY complete beam vectors first. Counted apart.
START_UP = "no_history_at_start"
#: The same after a gap in what reached the solver (ensembles destroyed by the simulator or
#: dropped as stale): a history older than max_history_gap_s is forgotten.
AFTER_GAP = "no_history_after_gap"
#: Ensembles the bridge dropped as stale (``ensemble.dropped_stale``), by reason.
STALE = "dropped_stale"
#: Outcomes without a message that the bridge counts, logs and bounds.
ACCOUNTED = frozenset({START_UP, AFTER_GAP, STALE})
#: The solver forgets its history across a gap of more ensembles than this (the default
#: ``[dvl] max_history_gap_s`` at one ensemble per ENSEMBLE_PERIOD_S).
HISTORY_GAP = round(DvlConfig().max_history_gap_s / ENSEMBLE_PERIOD_S)


# -- accounting ------------------------------------------------------------------


@dataclass
class SoakResult:
    sim: SimReport
    bridge: BridgeLog
    messages: int
    valid: int  # valid ensembles sent while the bridge was connected
    missing: list[int]  # valid ensembles with no trace at all
    no_velocity: Counter[str]  # valid ensembles without a message, by outcome
    rss_start_kb: int | None
    rss_end_kb: int | None
    rss_peak_kb: int | None
    cpu_ms_per_message: float | None  # the bridge's CPU time per message after warm-up
    seconds: float
    exit_code: int | None
    stop_seconds: float

    @property
    def rss_growth_kb(self) -> int | None:
        if self.rss_start_kb is None or self.rss_end_kb is None:
            return None
        return self.rss_end_kb - self.rss_start_kb

    @property
    def stale_dropped(self) -> int:
        """Ensembles the bridge's input queue dropped as stale (its own count)."""
        return int(self.bridge.final.get("queue_dropped", 0))

    def problems(
        self, expected_warnings: frozenset[str] = EXPECTED_WARNINGS, max_stale: int = 0
    ) -> list[str]:
        """Every way this run falls short of the soak criteria.

        ``max_stale``: how many stale drops to accept. The bridge keeps at most
        two ensembles waiting and drops the oldest when a read brings more (a
        stale velocity is worse than none); replayed many times faster than
        real time, a scheduling stall of a fraction of a second is such a burst.
        """
        out = []
        if not self.sim.stopped:
            out.append("the simulator did not finish")
        if self.sim.writes_short or self.sim.writes_unplugged:
            out.append(
                f"the pty dropped {self.sim.writes_short + self.sim.writes_unplugged} ensembles "
                "(the bridge did not keep up: lower --speed)"
            )
        if self.missing:
            out.append(
                f"{len(self.missing)} valid ensembles produced neither a message nor a reason: "
                f"{self.missing[:10]}"
            )
        stale = self.stale_dropped
        if stale > max_stale:
            out.append(f"the bridge dropped {stale} ensembles as stale (allowed {max_stale})")
        if len(self.bridge.dropped) != stale:
            out.append(f"{stale} stale drops counted but {len(self.bridge.dropped)} logged")
        if self.messages != len(self.bridge.sent):
            out.append(
                f"{len(self.bridge.sent)} velocities sent but {self.messages} messages received"
            )
        failures = {k: n for k, n in self.no_velocity.items() if k not in ACCOUNTED}
        if failures:
            out.append(f"valid ensembles without a velocity: {failures}")
        else:  # repairs without history lose the velocity, and say so
            expected_warnings |= {"velocity.lost", "repair.stage_failed", "repair.prepare_failed"}
        growth = self.rss_growth_kb
        if growth is None or growth > MAX_RSS_GROWTH_KB:
            out.append(f"RSS growth {growth} kB (limit {MAX_RSS_GROWTH_KB} kB)")
        if self.bridge.errors:
            out.append(f"{self.bridge.errors} error log lines")
        if unexpected := self.bridge.unexpected(expected_warnings):
            out.append(f"unexpected warnings: {dict(unexpected)}")
        if self.exit_code != 0:
            out.append(f"the bridge exited with {self.exit_code}")
        return out


def account(sim: SimReport, bridge: BridgeLog) -> tuple[int, list[int], Counter[str]]:
    """(valid ensembles offered, valid ones with no trace, outcomes of valid ones without a
    message).

    The bridge saw the stream from the first ensemble it traced on; before
    that it was not connected (its port flushes on open). A stale drop counts
    as :data:`STALE`; a repair that failed for want of history while the
    solver cannot have had HISTORY velocities (:func:`history_short`) counts as
    :data:`START_UP` or :data:`AFTER_GAP`; any other reason is the bridge's.
    """
    processed = sorted(set(bridge.sent) | set(bridge.none))
    traced = set(processed) | set(bridge.dropped)
    if not traced:
        return 0, [], Counter()
    first = min(traced)
    expected = [n for n in range(first, sim.sent + 1) if n not in sim.lost]
    missing = [n for n in expected if n not in traced]
    reasons: Counter[str] = Counter()
    for n in expected:
        if n in bridge.dropped:
            reasons[STALE] += 1
        elif n in bridge.none and n not in bridge.sent:
            short = history_short(n, processed, bridge) if n in bridge.no_history else None
            reasons[short or bridge.none[n]] += 1
    return len(expected), missing, reasons


def history_short(n: int, processed: Sequence[int], bridge: BridgeLog) -> str | None:
    """Why the solver had fewer than HISTORY velocities at ensemble ``n`` for a reason the
    bridge accounts for (START_UP, or AFTER_GAP), or None.

    The history is the velocities solved since the solver last forgot it: at the start,
    across a gap of more than HISTORY_GAP ensembles that never reached it, or at an ensemble
    without a velocity for another reason than a failed repair (a failed repair keeps it).
    """
    solved, later = 0, n
    for m in reversed(processed[: bisect.bisect_left(processed, n)]):
        if later - m > HISTORY_GAP:
            return AFTER_GAP
        if m in bridge.sent:
            solved += 1
        elif bridge.none.get(m) != NoVelocity.REPAIR_FAILED.value:
            return None  # forgotten at an ensemble without a velocity: that one is the failure
        if solved >= HISTORY:
            return None
        later = m
    return START_UP


def soak(
    ensembles: int,
    speed: float,
    workdir: Path,
    *,
    sim_args: Sequence[str] = (),
    bridge_args: Sequence[str] = (),
    progress: Callable[[str], None] | None = None,
) -> SoakResult:
    """Run the simulator into the bridge for ``ensembles`` ensembles at ``speed``."""
    listener = MavlinkListener()
    link = workdir / "dvl"
    bridge = BridgeProcess(
        link,
        listener.url,
        workdir / "bridge.log",
        ["--attitude", "dvl", "--log-level", "debug", *bridge_args],
        env={"DVLBRIDGE_SERIAL_RECONNECT_MAX_S": "0.05"},
    )
    start = time.monotonic()
    sim = SimProcess(
        link,
        ["--loop", "--count", str(ensembles), "--speed", str(speed), *sim_args],
        workdir / "sim.log",
    )
    rss_start = rss_end = rss_peak = None
    cpu_start: tuple[float, int] | None = None  # (CPU seconds, messages) at warm-up
    cpu_per = None
    warmup = min(WARMUP_MESSAGES, ensembles // 20)
    next_sample = next_report = time.monotonic()
    try:
        sim.wait_for_link()
        while sim.running():
            listener.poll(0.1)
            now = time.monotonic()
            if now >= next_sample:
                next_sample = now + RSS_SAMPLE_S
                rss = bridge.rss_kb()
                if rss is not None:
                    rss_peak = max(rss_peak or 0, rss)
                    if rss_start is None and listener.speeds >= warmup:
                        rss_start = rss
                        cpu = bridge.cpu_seconds()
                        cpu_start = None if cpu is None else (cpu, listener.speeds)
            if progress is not None and now >= next_report:
                next_report = now + 60.0
                progress(
                    f"{now - start:7.0f} s  messages={listener.speeds}  rss_kb={bridge.rss_kb()}"
                )
            if not bridge.running():
                break
        listener.drain_quiet(QUIET_S, timeout=60.0)
        rss_end = bridge.rss_kb()
        cpu_end = bridge.cpu_seconds()
        if cpu_start is not None and cpu_end is not None and listener.speeds > cpu_start[1]:
            cpu_per = (cpu_end - cpu_start[0]) / (listener.speeds - cpu_start[1]) * 1e3
    finally:
        sim.stop()
        code, stop_s = bridge.terminate()
        listener.close()
    seconds = time.monotonic() - start
    sim_report, log = sim.report(), bridge.digest()
    valid, missing, reasons = account(sim_report, log)
    return SoakResult(
        sim=sim_report,
        bridge=log,
        messages=listener.speeds,
        valid=valid,
        missing=missing,
        no_velocity=reasons,
        rss_start_kb=rss_start,
        rss_end_kb=rss_end,
        rss_peak_kb=rss_peak,
        cpu_ms_per_message=cpu_per,
        seconds=seconds,
        exit_code=code,
        stop_seconds=stop_s,
    )


# -- the command ---------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--hours", type=float, default=24.0, help="hours of recorded data to replay (default 24)"
    )
    parser.add_argument(
        "--speed",
        type=float,
        default=100.0,
        help="replay speed factor: ensembles per second of wall time (default 100)",
    )
    parser.add_argument(
        "--drop-random",
        type=float,
        default=0.02,
        metavar="P",
        help="firmware-sim --drop-random: random two-beam dropouts (default 0.02)",
    )
    parser.add_argument(
        "--corrupt",
        type=float,
        default=0.01,
        metavar="P",
        help="firmware-sim --corrupt: corrupted ensembles (default 0.01)",
    )
    parser.add_argument("--seed", type=int, default=1, help="simulator seed (default 1)")
    parser.add_argument(
        "--max-stale",
        type=int,
        default=0,
        help="stale drops by the bridge's input queue to accept (default 0)",
    )
    parser.add_argument(
        "--allow-warning",
        action="append",
        default=[],
        metavar="EVENT",
        help="a warning event to report without failing (e.g. repair.stage_disabled when "
        "the models are not trained yet); repeatable",
    )
    parser.add_argument(
        "--workdir", type=Path, default=None, help="keep the logs here (default: a temp dir)"
    )


def _print_result(r: SoakResult, hours: float, speed: float, allowed: frozenset[str]) -> None:
    final = r.bridge.final
    print(f"replayed: {hours:g} h of data at {speed:g}x in {r.seconds:.0f} s")
    print(
        f"ensembles sent: {r.sim.sent} (faults injected {r.sim.faults}, "
        f"destroyed {len(r.sim.lost)}; random dropouts {r.sim.random_dropouts}; pty drops "
        f"{r.sim.writes_short + r.sim.writes_unplugged})"
    )
    print(f"valid ensembles offered to the bridge: {r.valid}")
    print(
        f"messages received: {r.messages} (velocities sent {len(r.bridge.sent)}; "
        f"stages {final.get('stages', {})})"
    )
    print(
        f"valid ensembles without a message: {len(r.missing) + sum(r.no_velocity.values())} "
        f"(untraced {len(r.missing)}, no velocity {dict(r.no_velocity)})"
    )
    print(
        f"bridge counters: checksum_errors={final.get('checksum_errors')} "
        f"decode_errors={final.get('decode_errors')} queue_dropped={final.get('queue_dropped')} "
        f"budget_misses={final.get('budget_misses')} internal_errors={final.get('internal_errors')}"
    )
    print(
        f"RSS: start {r.rss_start_kb} kB, end {r.rss_end_kb} kB, growth {r.rss_growth_kb} kB, "
        f"peak {r.rss_peak_kb} kB"
    )
    warnings = {f"{lvl}:{ev}": n for (lvl, ev), n in r.bridge.events.items() if lvl == "warning"}
    print(f"error log lines: {r.bridge.errors}; warnings: {warnings}")
    print(f"unexpected warnings: {dict(r.bridge.unexpected(allowed))}")
    if r.cpu_ms_per_message is not None:
        print(f"bridge CPU after warm-up: {r.cpu_ms_per_message:.2f} ms per message")
    print(f"SIGTERM: exit {r.exit_code} in {r.stop_seconds:.2f} s")


def run(args: argparse.Namespace) -> int:
    ensembles = round(args.hours * 3600.0 / ENSEMBLE_PERIOD_S)
    sim_args = [
        "--drop-random", str(args.drop_random),
        "--corrupt", str(args.corrupt),
        "--seed", str(args.seed),
    ]  # fmt: skip
    with contextlib.ExitStack() as stack:
        workdir = args.workdir
        if workdir is None:
            workdir = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="dvlsoak-")))
        workdir.mkdir(parents=True, exist_ok=True)
        result = soak(
            ensembles,
            args.speed,
            workdir,
            sim_args=sim_args,
            progress=lambda line: print(line, file=sys.stderr, flush=True),
        )
        allowed = EXPECTED_WARNINGS | frozenset(args.allow_warning)
        _print_result(result, args.hours, args.speed, allowed)
        if args.allow_warning:
            print(f"allowed warnings: {sorted(args.allow_warning)}")
        problems = result.problems(allowed, max_stale=args.max_stale)
        for problem in problems:
            print(f"FAIL: {problem}")
        print("soak: " + ("FAILED" if problems else "passed"))
        return 1 if problems else 0
