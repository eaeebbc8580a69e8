"""A few steps of training export models that the runtime then loads and runs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dvlbridge.cli import main
from dvlbridge.repair.base import RepairRequest
from dvlbridge.repair.chain import InlineStageRunner, RepairResult, build_chain
from dvlbridge.repair.manifest import read_manifest, sha256_file

pytest.importorskip("torch")
pytest.importorskip("onnx")


def test_smoke_training_exports_loadable_models(tmp_path: Path) -> None:
    out = tmp_path / "models"
    code = main(
        ["train", "--epochs", "1", "--max-steps", "3", "--trajectories", "1,2", "--out", str(out)]
    )
    assert code == 0
    manifest = read_manifest(out)
    assert manifest["training"]["trajectories"] == [1, 2]
    assert manifest["history"] == 3
    for name in ("missbeamnet", "libeamsnet", "constrainednet"):
        entry = manifest["stages"][name]
        assert entry["steps"] == 3
        assert entry["sha256"] == sha256_file(out / entry["file"])
        assert [i["name"] for i in entry["inputs"]] == ["history", "current", "pair"]
        assert entry["beam_sigma"] > 0
        assert set(entry["validation"]["mean"]) == {"rmse", "mae", "r2", "vaf", "vector_rmse"}
    for name in ("average", "constrained"):
        assert manifest["stages"][name]["beam_sigma"] > 0
    json.dumps(manifest)  # plain JSON all the way down

    chain = build_chain(
        ["missbeamnet", "libeamsnet", "constrainednet"], 0.01, InlineStageRunner(), out
    )
    assert chain.unavailable == ()
    request = RepairRequest(
        history=np.tile([0.5, 0.4, -0.3, -0.2], (3, 1)),
        beams=np.array([0.5, np.nan, np.nan, -0.2]),
        missing=(1, 2),
    )
    result = chain.repair(request)
    assert isinstance(result, RepairResult)
    assert result.stage == "missbeamnet"
    assert result.beam_sigma == manifest["stages"]["missbeamnet"]["beam_sigma"]
    assert np.all(np.isfinite(result.beams))


def test_bad_arguments_are_refused(tmp_path: Path) -> None:
    assert main(["train", "--networks", "nonsense", "--out", str(tmp_path)]) == 2
    assert main(["train", "--trajectories", "12,13", "--out", str(tmp_path)]) == 2
    assert not any(tmp_path.iterdir())
