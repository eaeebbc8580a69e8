"""The soak harness: its accounting, and a short soak through the real daemon."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest

from dvlbridge.resources import models_dir
from dvlbridge_lab import harness
from dvlbridge_lab.commands import soak
from dvlbridge_lab.commands.soak import account
from dvlbridge_lab.harness import BridgeLog, SimReport

#: Warnings a checkout without trained models adds (its network stages are disabled).
NO_MODEL_WARNINGS = frozenset({"repair.stage_disabled", "repair.sigma_default"})
MAX_STALE = 4


def expected_warnings() -> frozenset[str]:
    if (models_dir() / "manifest.json").exists():
        return harness.EXPECTED_WARNINGS
    return harness.EXPECTED_WARNINGS | NO_MODEL_WARNINGS


def test_account_counts_from_the_first_traced_ensemble() -> None:
    sim = SimReport(sent=10, lost={2, 6})
    log = BridgeLog(sent=[3, 4, 5, 7, 9], none={8: "repair_failed"})
    valid, missing, reasons = account(sim, log)
    assert valid == 7  # 3, 4, 5, 7, 8, 9, 10 (1 and 2 came before the bridge connected)
    assert missing == [10]
    assert reasons == Counter({"repair_failed": 1})


def test_account_separates_start_up_repairs_without_history() -> None:
    sim = SimReport(sent=14)
    # 2, 3 and 6 fail before three velocities were sent (start-up), 12 long after.
    log = BridgeLog(
        sent=[4, 5, 7, 8, 9, 10, 11, 13, 14],
        none={2: "repair_failed", 3: "repair_failed", 6: "repair_failed", 12: "repair_failed"},
        no_history={2, 3, 6, 12},
    )
    valid, missing, reasons = account(sim, log)
    assert (valid, missing) == (13, [])
    assert reasons == Counter({soak.START_UP: 3, "repair_failed": 1})


def test_account_without_any_trace() -> None:
    assert account(SimReport(sent=5), BridgeLog()) == (0, [], Counter())


def test_sim_log_parsing(tmp_path: Path) -> None:
    log = tmp_path / "sim.log"
    log.write_text(
        "timestamp='2026-01-01T00:00:00.5Z' level='info' event='pty.opened' path='/dev/pts/3'\n"
        "timestamp='2026-01-01T00:00:01Z' level='info' event='fault.injected' index=4 "
        "ensemble=5 kind='flip' lost=True\n"
        "timestamp='2026-01-01T00:00:01Z' level='info' event='fault.injected' index=6 "
        "ensemble=7 kind='garbage' lost=False\n"
        "timestamp='2026-01-01T00:00:02Z' level='info' event='sim.stopped' ensembles=9 "
        "faults=2 random_dropouts=1 pty_bytes_written=10 pty_bytes_dropped=0 "
        "pty_writes_short=0 pty_writes_unplugged=3\n"
    )
    sim = harness.SimProcess.__new__(harness.SimProcess)
    sim.log_path = log
    report = sim.report()
    assert report.stopped and report.sent == 9 and report.faults == 2
    assert report.lost == {5}
    assert report.writes_unplugged == 3
    assert report.pty_opened == [1767225600.5]


@pytest.mark.hil
@pytest.mark.slow
def test_short_soak(tmp_path: Path) -> None:
    result = soak.soak(
        400,
        40.0,
        tmp_path,
        sim_args=["--drop-random", "0.05", "--corrupt", "0.05", "--seed", "4"],
    )
    # a scheduling stall on a loaded machine may make the bridge drop a stale burst
    assert result.problems(expected_warnings(), max_stale=MAX_STALE) == []
    assert result.sim.sent == 400
    assert result.sim.lost, "the run should include destroyed ensembles"
    assert result.sim.random_dropouts > 0
    unexplained = result.valid - result.messages - result.stale_dropped
    assert unexplained == sum(result.no_velocity.values())  # start-up repairs only
    assert result.messages > 350
    assert result.bridge.final["checksum_errors"] > 0
