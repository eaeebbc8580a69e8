"""The parameter check, sans-IO: needs from the configuration, reads, retries, fixes."""

from __future__ import annotations

import dataclasses

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from support.mavlink_wire import param_value

from dvlbridge import config as config_module
from dvlbridge.autopilot.params import (
    Autopilot,
    Need,
    ParamCheck,
    ParamRead,
    ParamWrite,
    Status,
    decode_value,
    encode_value,
    format_table,
    four_beam_sigma,
    needs,
)
from dvlbridge.config import Config
from dvlbridge.mavlink_out import sigma_quality

INT8 = mavlink2.MAV_PARAM_TYPE_INT8
INT32 = mavlink2.MAV_PARAM_TYPE_INT32


def cfg(vision_position_delta: bool = False) -> Config:
    base = config_module.load({"port": "/dev/x"}, env={})
    mav = dataclasses.replace(base.mavlink, vision_position_delta=vision_position_delta)
    return dataclasses.replace(base, mavlink=mav)


def by_name(wanted: tuple[Need, ...]) -> dict[str, Need]:
    return {n.name: n for n in wanted}


def test_ardupilot_needs_follow_the_configuration() -> None:
    off = by_name(needs(cfg(False), Autopilot.ARDUPILOT))
    on = by_name(needs(cfg(True), Autopilot.ARDUPILOT))
    assert set(off) == {
        "AHRS_EKF_TYPE",
        "EK3_ENABLE",
        "VISO_TYPE",
        "EK3_SRC1_VELXY",
        "EK3_SRC1_VELZ",
        "EK3_SRC1_POSXY",
        "VISO_QUAL_MIN",
        "VISO_DELAY_MS",
    }
    assert off["EK3_SRC1_POSXY"].accepts(3) and off["EK3_SRC1_POSXY"].describe() == "any"
    assert not on["EK3_SRC1_POSXY"].accepts(3) and on["EK3_SRC1_POSXY"].accepts(6)
    assert not off["VISO_QUAL_MIN"].accepts(1)
    assert off["VISO_DELAY_MS"].accepts(10) and not off["VISO_DELAY_MS"].accepts(400)


def test_px4_needs_the_velocity_bit_and_a_reachable_quality_floor() -> None:
    wanted = by_name(needs(cfg(), Autopilot.PX4))
    assert set(wanted) == {"EKF2_EV_CTRL", "EKF2_EV_DELAY", "EKF2_EV_QMIN"}
    ctrl = wanted["EKF2_EV_CTRL"]
    assert ctrl.accepts(5) and not ctrl.accepts(1) and ctrl.fixed(1) == 5
    best = sigma_quality(four_beam_sigma(cfg()))
    assert 1 <= best <= 100
    assert wanted["EKF2_EV_QMIN"].accepts(best) and not wanted["EKF2_EV_QMIN"].accepts(best + 1)


@pytest.mark.parametrize("kind", [INT8, INT32, mavlink2.MAV_PARAM_TYPE_UINT16])
def test_px4_integers_travel_bytewise(kind: int) -> None:
    wire = encode_value(6, kind, bytewise=True)
    assert wire != 6.0  # the bits of 6, not the float 6
    assert decode_value(wire, kind, bytewise=True) == 6
    assert encode_value(6, kind, bytewise=False) == 6.0


def test_a_mismatch_is_reported_with_its_value_and_need() -> None:
    check = ParamCheck(needs(cfg(True), Autopilot.ARDUPILOT), Autopilot.ARDUPILOT)
    requests = check.poll(0.0)
    assert {r.name for r in requests} == {n.name for n in check.wanted}
    assert all(isinstance(r, ParamRead) for r in requests)
    good = {"AHRS_EKF_TYPE": 3, "EK3_ENABLE": 1, "VISO_TYPE": 1, "EK3_SRC1_VELXY": 6}
    good |= {"EK3_SRC1_VELZ": 6, "VISO_QUAL_MIN": 0, "VISO_DELAY_MS": 10}
    for name, value in good.items():
        check.handle(param_value(name, value, INT8))
    check.handle(param_value("EK3_SRC1_POSXY", 3, INT8))
    check.handle(param_value("SOMETHING_ELSE", 1, INT8))  # not ours: ignored
    assert check.done
    [bad] = check.mismatches
    assert bad.status is Status.MISMATCH and bad.value == 3
    assert bad.text() == "DVL: EK3_SRC1_POSXY=3, needs 6"
    assert len(check.take_finished()) == len(check.wanted)
    assert "mismatch" in format_table(check)


def test_a_silent_autopilot_costs_bounded_retries() -> None:
    check = ParamCheck(needs(cfg(), Autopilot.ARDUPILOT), Autopilot.ARDUPILOT, tries=3)
    sent = []
    t = 0.0
    while not check.done:
        sent += check.poll(t)
        t += 0.25
        assert t < 60, "the check must end by itself"
    per_name = {n.name: sum(r.name == n.name for r in sent) for n in check.wanted}
    assert set(per_name.values()) == {3}
    assert t == pytest.approx(3 * 1.0 + 0.25, abs=0.26)  # three tries a second apart, then a wait
    assert all(r.status is Status.NO_ANSWER for r in check.results)
    assert check.results[0].text() == "DVL: AHRS_EKF_TYPE unanswered"


def test_a_retry_goes_only_to_the_unanswered() -> None:
    check = ParamCheck(needs(cfg(), Autopilot.PX4), Autopilot.PX4)
    check.poll(0.0)
    check.handle(param_value("EKF2_EV_DELAY", 0.0))
    assert {r.name for r in check.poll(1.0)} == {"EKF2_EV_CTRL", "EKF2_EV_QMIN"}


def test_nothing_is_set_without_fix() -> None:
    check = ParamCheck(needs(cfg(), Autopilot.PX4), Autopilot.PX4, fix=False)
    check.poll(0.0)
    check.handle(param_value("EKF2_EV_CTRL", encode_value(1, INT32, True), INT32))
    assert not any(isinstance(r, ParamWrite) for r in check.poll(5.0))
    assert check.results[0].status is Status.MISMATCH


def test_fix_sets_then_reads_back() -> None:
    check = ParamCheck(needs(cfg(), Autopilot.PX4), Autopilot.PX4, fix=True)
    check.poll(0.0)
    check.handle(param_value("EKF2_EV_CTRL", encode_value(1, INT32, True), INT32))
    writes = [r for r in check.poll(0.1) if isinstance(r, ParamWrite)]
    assert writes == [ParamWrite("EKF2_EV_CTRL", encode_value(5, INT32, True), INT32)]
    check.handle(param_value("EKF2_EV_CTRL", writes[0].wire, INT32))  # the echo
    result = check.results[0]
    assert result.status is Status.FIXED and (result.value, result.readback) == (1, 5)


def test_a_fix_the_autopilot_refuses_fails() -> None:
    check = ParamCheck(needs(cfg(), Autopilot.PX4), Autopilot.PX4, fix=True)
    check.poll(0.0)
    check.handle(param_value("EKF2_EV_CTRL", encode_value(1, INT32, True), INT32))
    check.poll(0.1)
    check.handle(param_value("EKF2_EV_CTRL", encode_value(1, INT32, True), INT32))
    assert check.results[0].status is Status.FIX_FAILED
    assert check.results[0] in check.mismatches
