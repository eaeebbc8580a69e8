"""The typed model manifest: one parser, one writer, and a bad entry costing only its stage."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from dvlbridge.errors import ModelError
from dvlbridge.repair.manifest import (
    FORMAT,
    MANIFEST,
    Manifest,
    StageEntry,
    read_manifest,
    write_manifest,
)
from dvlbridge.repair.registry import DEFAULT_ORDER, STAGE_NAMES, order_problems
from dvlbridge.resources import models_dir


def shipped() -> dict[str, Any]:
    data: dict[str, Any] = json.loads((models_dir() / MANIFEST).read_text())
    return data


def test_the_shipped_manifest_parses_whole_and_writes_back_the_same(tmp_path: Path) -> None:
    manifest = read_manifest(models_dir())
    assert all(isinstance(e, StageEntry) for e in manifest.stages.values())
    assert set(manifest.stages) <= set(STAGE_NAMES)
    write_manifest(tmp_path, manifest)
    assert read_manifest(tmp_path) == manifest
    assert json.loads((tmp_path / MANIFEST).read_text()) == shipped()


@pytest.mark.parametrize(
    ("entry", "reason"),
    [
        ({}, "no beam_sigma"),
        ({"beam_sigma": 0}, "invalid beam_sigma"),
        ({"beam_sigma": "0.1"}, "invalid beam_sigma"),
        ({"beam_sigma": 0.1, "file": 7}, "file 7 is not a string"),
        ({"beam_sigma": 0.1, "inputs": [{"shape": [1]}]}, "no name"),
        ({"beam_sigma": 0.1, "normalisation": {"beam_std": 1}}, "no beam_mean"),
        ({"beam_sigma": 0.1, "validation": []}, "validation is not a table"),
        ({"beam_sigma": 0.1, "age_beam_rmse": []}, "age_beam_rmse is not a table"),
        ({"beam_sigma": 0.1, "age_beam_rmse": {"1": 0.1}}, "invalid age_beam_rmse"),
        (
            {"beam_sigma": 0.1, "age_beam_rmse": {"1": 0.1, "2-5": 0.1, "6-10": 0.1, "11-30": 0}},
            "invalid age_beam_rmse",
        ),
    ],
)
def test_a_bad_entry_disables_only_its_stage(entry: dict[str, Any], reason: str) -> None:
    data = shipped()
    data["stages"]["libeamsnet"] = entry
    manifest = Manifest.from_json(data)
    with pytest.raises(ModelError, match=reason):
        manifest.stage("libeamsnet")
    assert manifest.stage("missbeamnet").beam_sigma > 0
    with pytest.raises(ModelError, match="did not parse"):
        manifest.to_json()  # what did not parse is never written back


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"format": 1}, "not a format-2"),
        ({"stages": []}, "no stages table"),
        ({"history": 0}, "invalid history"),
        ({"history": True}, "invalid history"),
        ({"geometry": {"layout": "paper"}}, "beam_angle_deg"),
    ],
)
def test_a_bad_manifest_is_one_model_error(change: dict[str, Any], reason: str) -> None:
    assert FORMAT == 2
    with pytest.raises(ModelError, match=reason):
        Manifest.from_json(shipped() | change)


def test_an_absent_stage_says_so() -> None:
    with pytest.raises(ModelError, match="no entry for nosuchstage"):
        read_manifest(models_dir()).stage("nosuchstage")


def test_the_default_order_is_valid_and_bad_orders_say_why() -> None:
    assert order_problems(DEFAULT_ORDER) == []
    paper = [n for n in DEFAULT_ORDER if n in ("missbeamnet", "libeamsnet", "average")]
    assert paper == ["missbeamnet", "libeamsnet", "average"]  # the paper's three, in its order
    problems = order_problems(["average", "magic", "average"])
    assert any("'magic'" in p for p in problems) and any("twice" in p for p in problems)
    assert order_problems([]) == ["the repair order names no stage"]


def test_age_priors_are_optional_within_format_2(tmp_path: Path) -> None:
    data = shipped()
    assert data["format"] == FORMAT == 2
    data["stages"]["average"].pop("age_beam_rmse", None)
    data["stages"]["constrained"]["age_beam_rmse"] = {
        "11-30": 0.4,
        "1": 0.1,
        "2-5": 0.2,
        "6-10": 0.3,
    }
    manifest = Manifest.from_json(data)
    assert manifest.stage("average").age_beam_rmse == {}
    priors = manifest.shadow_priors().pooled
    assert "average" not in priors
    assert priors["constrained"] == (0.1, 0.2, 0.3, 0.4)  # in bucket order, however written
    write_manifest(tmp_path, manifest)
    assert "age_beam_rmse" not in json.loads((tmp_path / MANIFEST).read_text())["stages"]["average"]


def test_age_priors_by_sampling_interval_round_trip_and_are_checked(tmp_path: Path) -> None:
    data = shipped()
    ages = {"1": 0.1, "2-5": 0.2, "6-10": 0.3, "11-30": 0.4}
    for entry in data["stages"].values():
        entry.pop("age_beam_rmse_by_interval", None)
    data["stages"]["constrained"]["age_beam_rmse_by_interval"] = {"2": ages, "0.5": ages}
    manifest = Manifest.from_json(data)
    priors = manifest.shadow_priors()
    assert list(priors.by_interval) == [0.5, 2.0]  # sorted, however written
    assert priors.by_interval[2.0]["constrained"] == (0.1, 0.2, 0.3, 0.4)
    write_manifest(tmp_path, manifest)
    assert read_manifest(tmp_path).shadow_priors() == priors
    for bad in ({"fast": ages}, {"-1": ages}, {"2": {"1": 0.1}}, {"2": {**ages, "1": -0.1}}):
        data["stages"]["constrained"]["age_beam_rmse_by_interval"] = bad
        with pytest.raises(ModelError, match="age_beam_rmse_by_interval"):
            Manifest.from_json(data).stage("constrained")


def test_age_priors_per_unit_of_agitation_round_trip_with_their_floor(tmp_path: Path) -> None:
    data = shipped()
    ages = {"1": 0.1, "2-5": 0.2, "6-10": 0.3, "11-30": 0.4}
    for entry in data["stages"].values():
        for key in ("age_beam_rmse_by_interval", "age_scaled_rmse", "age_scaled_rmse_by_interval"):
            entry.pop(key, None)
    data["stages"]["constrained"]["age_beam_rmse_by_interval"] = {"2": ages, "0.5": ages}
    data["stages"]["constrained"]["age_scaled_rmse"] = {**ages, "1": 5.0}
    data["stages"]["constrained"]["age_scaled_rmse_by_interval"] = {"2": ages, "0.5": ages}
    data["agitation_floor_m_s"] = 0.006
    data["agitation"] = "drift"
    manifest = Manifest.from_json(data)
    priors = manifest.shadow_priors()
    assert priors.scaled == {"constrained": (5.0, 0.2, 0.3, 0.4)}
    assert priors.scaled_by_interval == {
        0.5: {"constrained": (0.1, 0.2, 0.3, 0.4)},
        2.0: {"constrained": (0.1, 0.2, 0.3, 0.4)},
    }
    assert priors.floor_m_s == manifest.agitation_floor_m_s == 0.006
    assert priors.agitation == manifest.agitation == "drift"
    write_manifest(tmp_path, manifest)
    assert read_manifest(tmp_path).shadow_priors() == priors
    for bad in ({"fast": ages}, {"2": {"1": 0.1}}):
        data["stages"]["constrained"]["age_scaled_rmse_by_interval"] = bad
        with pytest.raises(ModelError, match="age_scaled_rmse_by_interval"):
            Manifest.from_json(data).stage("constrained")
    data["agitation"] = 1.0
    with pytest.raises(ModelError, match=r"invalid agitation 1\.0"):
        Manifest.from_json(data)
    data["agitation"] = "drift"
    data["agitation_floor_m_s"] = -1.0
    with pytest.raises(ModelError, match="agitation_floor_m_s"):
        Manifest.from_json(data)
