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
#: Ensembles of the short soak (400 at 40x: one every 25 ms of wall time).
ENSEMBLES = 400
#: Stale drops accepted in the short soak. They are the bridge's counted and logged answer to a
#: scheduling stall, not a loss: a 0.4 s stall (the bridge stopped with SIGSTOP) drops 6 to 9,
#: three runs beside two busy loops dropped none. A tenth of the run is about a second of
#: stalls in ten, far beyond a busy machine, and a bridge too slow to keep up exceeds it.
MAX_STALE = ENSEMBLES // 10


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


def test_account_names_stale_drops_and_repairs_after_a_gap() -> None:
    sim = SimReport(sent=20, lost={9})
    # 5-8 sent, 9 destroyed, 10-12 dropped as stale: a gap of five ensembles (> HISTORY_GAP),
    # so 13 fails for want of history; 17 fails with the history of 14-16 (a real failure)
    log = BridgeLog(
        sent=[1, 2, 3, 4, 5, 6, 7, 8, 14, 15, 16, 18, 19, 20],
        none={13: "repair_failed", 17: "repair_failed"},
        no_history={13, 17},
        dropped={10: "too_old", 11: "too_old", 12: "queue_full"},
    )
    valid, missing, reasons = account(sim, log)
    assert (valid, missing) == (19, [])
    assert reasons == Counter({soak.STALE: 3, soak.AFTER_GAP: 1, "repair_failed": 1})
    # a gap no longer than HISTORY_GAP keeps the history: 13 had 7, 8 and 10
    log.dropped = {11: "too_old", 12: "too_old"}
    log.sent.append(10)
    assert account(sim, log)[2] == Counter({soak.STALE: 2, "repair_failed": 2})


def test_a_valid_ensemble_without_any_trace_fails_the_run() -> None:
    sim = SimReport(sent=6, stopped=True)
    log = BridgeLog(sent=[1, 2, 3, 5, 6], dropped={}, final={"queue_dropped": 1})
    valid, missing, reasons = account(sim, log)
    result = soak.SoakResult(sim, log, 5, valid, missing, reasons, 1, 1, 1, None, 1.0, 0, 0.1)
    problems = result.problems(max_stale=4)
    assert missing == [4]
    assert any("neither a message nor a reason: [4]" in p for p in problems)
    assert any("1 stale drops counted but 0 logged" in p for p in problems)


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
        ENSEMBLES,
        40.0,
        tmp_path,
        sim_args=["--drop-random", "0.05", "--corrupt", "0.05", "--seed", "4"],
    )
    # a scheduling stall on a loaded machine may make the bridge drop a stale burst, and the
    # two-beam ensembles right after a long one cannot be repaired: both counted and logged
    assert result.problems(expected_warnings(), max_stale=MAX_STALE) == []
    assert result.sim.sent == ENSEMBLES
    assert result.sim.lost, "the run should include destroyed ensembles"
    assert result.sim.random_dropouts > 0
    assert result.missing == []
    assert result.valid == result.messages + sum(result.no_velocity.values())
    assert set(result.no_velocity) <= soak.ACCOUNTED
    final = result.bridge.final
    assert result.no_velocity[soak.STALE] == final["queue_dropped"] <= MAX_STALE
    repairs_failed = result.no_velocity[soak.START_UP] + result.no_velocity[soak.AFTER_GAP]
    assert repairs_failed <= final["no_velocity"].get("repair_failed", 0)
    assert result.messages > 0.8 * result.valid
    assert final["checksum_errors"] > 0
