"""Ground-station health, sans-IO: the named values and the STATUSTEXT rate limiter."""

from __future__ import annotations

import math

from support.estimates import estimate

from dvlbridge.autopilot.health import (
    NAMED_VALUES,
    STAGE_CODES,
    HealthMonitor,
    StatusLimiter,
    stage_code,
)
from dvlbridge.mavlink_out import (
    NAMED_VALUE_LEN,
    SEVERITY_INFO,
    SEVERITY_WARNING,
    STATUSTEXT_LEN,
)
from dvlbridge.repair.base import Outcome
from dvlbridge.repair.registry import STAGE_NAMES
from dvlbridge.velocity import MEASURED, THREE_BEAM, NoVelocity


def test_every_stage_has_a_documented_code() -> None:
    for name in (*STAGE_NAMES, MEASURED, THREE_BEAM):
        assert name in STAGE_CODES, name
    assert len(set(STAGE_CODES.values())) == len(STAGE_CODES)
    assert stage_code("a_future_stage") == 99


def test_named_value_names_fit_the_field() -> None:
    monitor = HealthMonitor(started=0.0)
    values = monitor.named_values(0.0)
    assert set(values) == set(NAMED_VALUES)
    assert all(len(name) <= NAMED_VALUE_LEN for name in values)


def test_values_follow_the_velocity_and_the_outage() -> None:
    monitor = HealthMonitor(started=0.0)
    monitor.velocity(10.0, estimate(sigma=0.01, stage="libeamsnet", n_valid=2))
    values = monitor.named_values(10.5)
    assert values["DVL_BEAMS"] == 2 and values["DVL_STAGE"] == STAGE_CODES["libeamsnet"]
    assert 0.0 < values["DVL_SIGH"] < 0.1 and values["DVL_RANGE"] == 9.5
    assert values["DVL_OUTAGE"] == 0.0
    monitor.no_velocity(11.0, NoVelocity.TOO_FEW_BEAMS, 1, None)
    values = monitor.named_values(14.0)
    assert values["DVL_STAGE"] == 0 and values["DVL_BEAMS"] == 1
    assert math.isnan(values["DVL_SIGH"]) and math.isnan(values["DVL_RANGE"])
    assert values["DVL_OUTAGE"] == 4.0  # since the last velocity at 10 s


def test_each_state_change_gives_its_text() -> None:
    monitor = HealthMonitor(started=0.0)
    monitor.velocity(0.0, estimate())
    monitor.velocity(1.0, estimate(stage="missbeamnet", n_valid=2))
    monitor.no_velocity(2.0, NoVelocity.TOO_FEW_BEAMS, 1, 9.0)
    monitor.port(up=False)
    monitor.port(up=True)  # folds into the port slot: the latest state, counted
    monitor.stage_state("libeamsnet", "disabled")
    texts = monitor.texts(3.0)
    assert (SEVERITY_INFO, "DVL: repair starting, stage missbeamnet") in texts
    assert (SEVERITY_WARNING, "DVL: too few beams, 1 valid") in texts
    assert (SEVERITY_WARNING, "DVL: bottom lock lost (too_few_beams)") in texts
    assert (SEVERITY_INFO, "DVL: port back (x2)") in texts
    monitor.velocity(20.0, estimate())
    monitor.stage_state("libeamsnet", "disabled")  # no change: no text
    monitor.attempts([("missbeamnet", Outcome.NONFINITE), ("average", Outcome.OK)])
    monitor.attempts([("missbeamnet", Outcome.UNTRUSTED)])  # still untrusted: no new text
    texts = monitor.texts(20.0)
    assert texts == [
        (SEVERITY_INFO, "DVL: bottom lock regained"),
        (SEVERITY_WARNING, "DVL: stage missbeamnet untrusted"),
    ]


def test_lost_and_regained_both_go_out_at_once() -> None:
    monitor = HealthMonitor(started=0.0)
    monitor.velocity(0.0, estimate())
    monitor.no_velocity(0.1, NoVelocity.NO_BOTTOM_TRACK, 0, None)
    first = monitor.texts(0.1)
    monitor.velocity(0.2, estimate())
    assert first + monitor.texts(0.2) == [
        (SEVERITY_WARNING, "DVL: bottom lock lost (no_bottom_track)"),
        (SEVERITY_INFO, "DVL: bottom lock regained"),
    ]


def test_a_flapping_lock_is_never_a_flood() -> None:
    monitor = HealthMonitor(started=0.0)
    sent: list[tuple[int, str]] = []
    t = 0.0
    for i in range(1000):  # 10 Hz flapping for 100 s
        if i % 2:
            monitor.velocity(t, estimate())
        else:
            monitor.no_velocity(t, NoVelocity.NO_BOTTOM_TRACK, 0, None)
        sent += monitor.texts(t)
        t += 0.1
    sent += monitor.texts(t + 5.0)  # what was still waiting
    assert len(sent) <= 2 + 100 / 5 + 1  # two at once, then one per 5 s for the one kind
    assert all(len(text) <= STATUSTEXT_LEN for _, text in sent)
    counted = sum(int(text.rsplit("(x", 1)[1].rstrip(")")) for _, text in sent if "(x" in text)
    assert counted + sum("(x" not in text for _, text in sent) == 1000  # every change counted


def test_the_overall_budget_holds_across_kinds() -> None:
    limiter = StatusLimiter(min_interval_s=0.0, rate_hz=0.5, burst=5)
    for k in range(50):
        limiter.submit(f"kind{k}", SEVERITY_WARNING, f"text {k}")
    assert len(limiter.poll(0.0)) == 5
    assert len(limiter.poll(1.0)) == 0
    assert len(limiter.poll(2.0)) == 1  # 0.5 per second
    assert limiter.suppressed == 0  # distinct kinds wait, none is folded


def test_long_texts_keep_their_count() -> None:
    limiter = StatusLimiter()
    for _ in range(3):
        limiter.submit("k", SEVERITY_WARNING, "x" * 80)
    [(_, text)] = limiter.poll(0.0)
    assert len(text) == STATUSTEXT_LEN and text.endswith(" (x3)")
