"""Cutting an exported network at the tensors that read only the history."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dvlbridge.repair.base import PAIRS, RepairRequest
from dvlbridge.repair.manifest import sha256_file
from dvlbridge.repair.stages.onnx import HistoryPart, OnnxEstimator, open_session

onnx = pytest.importorskip("onnx")
split_module = pytest.importorskip("dvlbridge_lab.training.split")


def _network(path: Path, hidden: int, *, rest_reads_history: bool) -> None:
    """history -> two dense layers of ``hidden`` -> concat with current and pair -> missing;
    with ``rest_reads_history`` a node after the cut reads the history itself (it adds the
    mean over time of history + current, first two beams)."""
    helper, tensor = onnx.helper, onnx.TensorProto
    rng = np.random.default_rng(0)

    def weight(name: str, rows: int, cols: int) -> Any:
        values = rng.normal(0, 0.1, (rows, cols)).astype(np.float32)
        return onnx.numpy_helper.from_array(values, name)

    nodes = [
        helper.make_node("Flatten", ["history"], ["flat"], axis=1),
        helper.make_node("MatMul", ["flat", "w1"], ["h1"]),
        helper.make_node("Relu", ["h1"], ["r1"]),
        helper.make_node("MatMul", ["r1", "w2"], ["h2"]),
        helper.make_node("Relu", ["h2"], ["features"]),
        helper.make_node("Concat", ["features", "current", "pair"], ["joined"], axis=1),
        helper.make_node("MatMul", ["joined", "w3"], ["delta"]),
    ]
    if rest_reads_history:
        nodes += [
            helper.make_node("Unsqueeze", ["current", "axis1"], ["current3"]),
            helper.make_node("Add", ["history", "current3"], ["both"]),  # (batch, 3, 4)
            helper.make_node("ReduceMean", ["both"], ["mean"], axes=[1], keepdims=0),
            helper.make_node("MatMul", ["mean", "pick"], ["picked"]),
            helper.make_node("Add", ["delta", "picked"], ["missing"]),
        ]
    else:
        nodes[-1] = helper.make_node("MatMul", ["joined", "w3"], ["missing"])
    extra = [
        onnx.numpy_helper.from_array(np.eye(4, 2, dtype=np.float32), "pick"),
        onnx.numpy_helper.from_array(np.array([1], dtype=np.int64), "axis1"),
    ]
    graph = helper.make_graph(
        nodes,
        "tiny",
        [
            helper.make_tensor_value_info("history", tensor.FLOAT, ["batch", 3, 4]),
            helper.make_tensor_value_info("current", tensor.FLOAT, ["batch", 4]),
            helper.make_tensor_value_info("pair", tensor.FLOAT, ["batch", 6]),
        ],
        [helper.make_tensor_value_info("missing", tensor.FLOAT, ["batch", 2])],
        [weight("w1", 12, hidden), weight("w2", hidden, hidden), weight("w3", hidden + 10, 2)]
        + (extra if rest_reads_history else []),
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.save(model, str(path))


@pytest.mark.parametrize("rest_reads_history", [False, True])
def test_a_network_heavy_in_history_is_cut_and_answers_as_before(
    tmp_path: Path, rest_reads_history: bool
) -> None:
    path = tmp_path / "tiny.onnx"
    _network(path, hidden=64, rest_reads_history=rest_reads_history)  # 97 % in the history
    split = split_module.split_network(path)
    assert split is not None
    assert (split.history_part.file, split.rest.file) == ("tiny_history.onnx", "tiny_rest.onnx")
    for part in (split.history_part, split.rest):
        assert part.sha256 == sha256_file(tmp_path / part.file)
    part_session = open_session(tmp_path / split.history_part.file)
    rest_session = open_session(tmp_path / split.rest.file)
    assert [a.name for a in part_session.get_inputs()] == ["history"]
    assert ("history" in {a.name for a in rest_session.get_inputs()}) is rest_reads_history

    whole = OnnxEstimator("tiny", 1.0, 3, open_session(path))
    cut = OnnxEstimator("tiny", 1.0, 3, rest_session, HistoryPart(part_session, rest_session))
    rng = np.random.default_rng(1)
    for pair in PAIRS:
        request = RepairRequest.masking(rng.normal(0, 1, (3, 4)), rng.normal(0, 1, 4), pair)
        np.testing.assert_array_equal(cut.estimate(request), whole.estimate(request))
        cut.prepare(request.history)
        np.testing.assert_array_equal(cut.estimate(request), whole.estimate(request))


def test_a_network_light_in_history_is_left_whole(tmp_path: Path) -> None:
    path = tmp_path / "light.onnx"
    _network(path, hidden=4, rest_reads_history=False)  # 64 of 92 weights: 70 %
    assert split_module.split_network(path) is None
    assert sorted(p.name for p in tmp_path.iterdir()) == ["light.onnx"]
