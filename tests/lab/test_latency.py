"""The end-to-end latency measurement: exact matching, the simulator's write log, the clocks.

The timing itself is a benchmark (``dvlbridge bench``), not an assertion:
these check that each figure comes from the ensemble it claims.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dvlbridge.pd0 import decode_all
from dvlbridge_lab.bench import BenchError
from dvlbridge_lab.harness import _kv_line
from dvlbridge_lab.latency import (
    BAUD,
    CPU_HOG,
    ClockOffset,
    daemon_us,
    match,
    pty_wakeup_s,
    wire_ms,
)


def test_wire_time_of_an_ensemble() -> None:
    assert wire_ms(BAUD // 10) == pytest.approx(1000.0)  # 8N1: ten bit times per byte
    assert wire_ms(237) == pytest.approx(20.573, abs=1e-3)


def test_messages_are_matched_to_their_own_ensembles() -> None:
    written = {7: 1_000_000, 8: 101_000_000, 9: 201_000_000}
    sent_usec = {5_000: 7, 5_100: 9}  # ensemble 8 had no velocity
    latency, ensembles = match([(5_100, 202_500_000), (5_000, 1_700_000)], sent_usec, written)
    assert ensembles == [9, 7]
    assert latency == pytest.approx([1.5e-3, 0.7e-3])


@pytest.mark.parametrize(
    ("arrivals", "why"),
    [
        ([(4_999, 2_000_000)], "matches no ensemble"),  # a message the daemon did not log
        ([(5_000, 900_000)], "before it was written"),  # a clock or matching error
        ([(5_000, 2_000_000), (5_001, 2_100_000)], "two messages"),
    ],
)
def test_a_message_that_does_not_match_stops_the_benchmark(
    arrivals: list[tuple[int, int]], why: str
) -> None:
    with pytest.raises(BenchError, match=why):
        match(arrivals, {5_000: 7, 5_001: 7}, {7: 1_000_000})


def test_pty_wakeup_is_one_sample_per_write_and_never_negative() -> None:
    samples = pty_wakeup_s(237, writes=5)
    assert len(samples) == 5
    assert all(0.0 <= s < 10.0 for s in samples)  # a time, not a clock reading


def test_clock_offset_is_the_realtime_minus_monotonic_difference() -> None:
    offset = ClockOffset.read(200)
    direct = time.clock_gettime_ns(time.CLOCK_REALTIME) - time.monotonic_ns()
    assert offset.uncertainty_ns >= 0
    assert abs(direct - offset.offset_ns) < 1_000_000_000  # the same clocks, not a constant


def test_simulator_logs_each_write_with_its_ensemble_and_monotonic_times(tmp_path: Path) -> None:
    out = tmp_path / "sim.pd0"
    before = time.monotonic_ns()
    proc = subprocess.run(
        [sys.executable, "-m", "firmware_sim", "--output", str(out), "--count", "20",
         "--log-writes"],
        capture_output=True, text=True, timeout=60, check=True,
    )  # fmt: skip
    after = time.monotonic_ns()
    lines = [_kv_line(line) for line in proc.stderr.splitlines()]
    writes = [kv for kv in lines if kv.get("event") == "ensemble.written"]
    ensembles, _ = decode_all(out.read_bytes())
    numbers = [e.variable.ensemble_number for e in ensembles]  # type: ignore[union-attr]
    assert [int(kv["ensemble"]) for kv in writes] == numbers
    times = [(int(kv["began_ns"]), int(kv["written_ns"])) for kv in writes]
    assert all(before < began <= written < after for began, written in times)
    assert [b for b, _ in times] == sorted(b for b, _ in times)
    sizes = out.stat().st_size / len(writes)
    assert statistics.mean(int(kv["bytes"]) for kv in writes) == sizes


Steps = dict[str, float | None]


def test_daemon_steps_are_summarised_per_kind_of_ensemble() -> None:
    measured: Steps = {"queue_us": 50.0, "pipeline_us": 500.0, "repair_us": None}
    repaired: Steps = {"queue_us": 60.0, "pipeline_us": 150.0, "repair_us": 1500.0}
    steps = [("measured", measured, 0.001)] * 3 + [
        ("missbeamnet", repaired, 0.002),
        ("three_beam", measured, 0.003),
    ]
    out = daemon_us(steps)
    assert out["measured"]["ensembles"] == 3 and out["repaired"]["ensembles"] == 1
    assert "repair_us" not in out["measured"]  # a step no measured ensemble takes
    assert out["repaired"]["repair_us"] == {"p50": 1500.0, "p99": 1500.0, "max": 1500.0}
    assert out["measured"]["pipeline_us"]["p50"] == 500.0
    # the latency, and what of it lies outside the processor's steps
    assert out["measured"]["e2e_us"]["max"] == 1000.0
    assert out["measured"]["outside_us"]["p50"] == 450.0
    assert out["repaired"]["outside_us"]["p50"] == 290.0


#: Starts a process that starts a load process and exits at once, leaving it behind; being the
#: subreaper, it then waits for the load process to end and says so.
ORPHANED_LOAD = """
import ctypes, os, subprocess, sys
ctypes.CDLL(None, use_errno=True).prctl(36, 1, 0, 0, 0)  # PR_SET_CHILD_SUBREAPER
starter = (
    "import os, subprocess, sys; "
    "print(subprocess.Popen([sys.executable, '-c', sys.argv[1], str(os.getpid())]).pid)"
)
out = subprocess.run(
    [sys.executable, "-c", starter, sys.argv[1]], stdout=subprocess.PIPE, text=True, check=True
)
os.waitpid(int(out.stdout), 0)
print("ended")
"""


def test_a_load_process_ends_when_the_process_that_started_it_is_gone() -> None:
    done = subprocess.run(
        [sys.executable, "-c", ORPHANED_LOAD, CPU_HOG],
        check=False,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout == "ended\n"


def test_sigterm_ends_the_benchmark_through_its_clean_up() -> None:
    script = (
        "import os, signal\n"
        "from dvlbridge_lab.commands.bench import exit_on_sigterm\n"
        "exit_on_sigterm()\n"
        "try:\n"
        "    os.kill(os.getpid(), signal.SIGTERM)\n"
        "    signal.pause()\n"
        "finally:\n"
        "    print('stopped what it started')\n"
    )
    command = [sys.executable, "-c", script]
    done = subprocess.run(command, check=False, capture_output=True, text=True, timeout=120)
    assert done.returncode == 143, done.stderr
    assert done.stdout == "stopped what it started\n"
