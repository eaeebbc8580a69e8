"""An exported network cut in two: the part that reads only the history, and the rest.

The history is known as soon as an ensemble's messages are sent; the current
beams and the pair only when the next ensemble arrives. The bridge runs the
history part in between (:meth:`~dvlbridge.repair.stages.onnx.OnnxEstimator.prepare`)
and only the rest on the repair's path. The cut is made where it pays: when the
history part holds at least :data:`HISTORY_SHARE` of the network's weights
(MissBeamNet's LSTM), not for networks whose history part is a few
normalisations.
"""

from __future__ import annotations

import math
from pathlib import Path

import onnx
import onnx.utils

from dvlbridge.repair.manifest import ModelFile, SplitEntry, sha256_file
from dvlbridge.repair.stages.onnx import INPUTS, OUTPUT

#: The least share of a network's weights its history part must hold to be cut out.
HISTORY_SHARE = 0.9

HISTORY = INPUTS[0]
LATER_INPUTS = INPUTS[1:]


def _cut(graph: onnx.GraphProto) -> tuple[list[str], bool, float]:
    """(the tensors computed from the history alone that later nodes read, whether a later
    node reads the history itself, the history part's share of the weights). A graph's
    nodes are in topological order."""
    later = set(LATER_INPUTS)  # tensors that depend on the current beams or the pair
    early = {HISTORY}  # tensors that depend on the history alone
    early_nodes = []
    frontier: list[str] = []
    for node in graph.node:
        inputs = [i for i in node.input if i]
        if any(i in later for i in inputs):
            later.update(node.output)
            frontier += [i for i in inputs if i in early and i not in frontier]
        elif any(i in early for i in inputs):
            early.update(node.output)
            early_nodes.append(node)
    sizes = {t.name: math.prod(t.dims) for t in graph.initializer}
    early_weights = sum(sizes.get(i, 0) for node in early_nodes for i in node.input)
    cut = [t for t in frontier if t != HISTORY]
    return cut, HISTORY in frontier, early_weights / max(1, sum(sizes.values()))


def split_network(path: Path) -> SplitEntry | None:
    """Cut the network exported at ``path`` in two, beside it (``<stem>_history.onnx`` and
    ``<stem>_rest.onnx``), when its history part holds enough of its weights; ``None``
    (and no files) otherwise."""
    model = onnx.shape_inference.infer_shapes(onnx.load(str(path)))
    cut, reads_history, share = _cut(model.graph)
    if share < HISTORY_SHARE or not cut:
        return None
    extractor = onnx.utils.Extractor(model)
    parts = {
        "history": extractor.extract_model([HISTORY], cut),
        "rest": extractor.extract_model(
            [*cut, *LATER_INPUTS, *([HISTORY] if reads_history else [])], [OUTPUT]
        ),
    }
    files = {}
    for label, part in parts.items():
        onnx.checker.check_model(part)
        out = path.with_name(f"{path.stem}_{label}.onnx")
        onnx.save(part, str(out))
        files[label] = ModelFile(out.name, sha256_file(out))
    return SplitEntry(history_part=files["history"], rest=files["rest"])
