"""A repair network run by onnxruntime (MissBeamNet, LiBeamsNet, the constrained net).

Every exported network has the interface described in the manifest:
inputs ``history`` (batch, N, 4), ``current`` (batch, 4, 0 at the missing
beams), ``pair`` (batch, 6, one-hot) and output ``missing`` (batch, 2). The
session is created once, single-threaded on the CPU provider; the file's
sha256 and the graph's inputs and outputs are checked against the manifest
at load time.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import onnxruntime as ort

from dvlbridge.errors import ModelError
from dvlbridge.repair.base import PAIRS, Array, NotEnoughHistoryError, RepairRequest
from dvlbridge.repair.manifest import Manifest, sha256_file

INPUTS = ("history", "current", "pair")
OUTPUT = "missing"


def expected_shapes(history: int) -> dict[str, list[int | str]]:
    return {
        "history": ["batch", history, 4],
        "current": ["batch", 4],
        "pair": ["batch", len(PAIRS)],
        OUTPUT: ["batch", 2],
    }


def _fixed(shape: Any) -> list[int | None]:
    """Shape with symbolic dimensions as None (onnxruntime gives str or None for them)."""
    return [d if isinstance(d, int) else None for d in shape]


def _check_graph(session: ort.InferenceSession, history: int) -> None:
    wanted = expected_shapes(history)
    found = {a.name: a.shape for a in (*session.get_inputs(), *session.get_outputs())}
    names = sorted(found)
    if names != sorted(wanted):
        raise ModelError(f"graph has inputs/outputs {names}, expected {sorted(wanted)}")
    for name, shape in wanted.items():
        if _fixed(found[name]) != _fixed(shape):
            raise ModelError(f"{name} has shape {found[name]}, expected {shape}")


def open_session(path: Path) -> ort.InferenceSession:
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.log_severity_level = 3
    try:
        return ort.InferenceSession(
            str(path), sess_options=options, providers=["CPUExecutionProvider"]
        )
    except Exception as err:  # onnxruntime raises its own untyped failures
        raise ModelError(f"{path}: onnxruntime cannot load it: {err}") from err


@dataclass(frozen=True, eq=False)
class OnnxEstimator:
    """One exported network; build with :meth:`load`."""

    name: str
    beam_sigma: float
    history: int
    session: ort.InferenceSession

    @property
    def inline(self) -> bool:
        """A network: it runs through the chain's runner, under its deadline."""
        return False

    @classmethod
    def load(cls, name: str, models_dir: Path, manifest: Manifest) -> OnnxEstimator:
        """Load stage ``name``; :class:`ModelError` says why it cannot be used."""
        entry = manifest.stage(name)
        if entry.file is None:
            raise ModelError(f"no model file named for {name}")
        path = models_dir / entry.file
        try:
            digest = sha256_file(path)
        except OSError as err:
            raise ModelError(f"{path}: {err.strerror or err}") from err
        if digest != entry.sha256:
            raise ModelError(f"{path}: sha256 {digest} does not match the manifest")
        session = open_session(path)
        _check_graph(session, manifest.history)
        return cls(
            name=name, beam_sigma=entry.beam_sigma, history=manifest.history, session=session
        )

    def estimate(self, request: RepairRequest) -> Array:
        if len(request.history) < self.history:
            raise NotEnoughHistoryError(self.name, self.history, len(request.history))
        (result,) = self.session.run([OUTPUT], network_inputs(request, self.history))
        return with_missing(request, result)


def network_inputs(request: RepairRequest, history: int) -> dict[str, npt.NDArray[np.float32]]:
    """The networks' inputs: the last ``history`` rows, the measured beams (0 where missing)
    and the one-hot of the missing pair, each with a batch axis of 1."""
    current = request.beams.astype(np.float32)
    current[list(request.missing)] = 0.0
    pair = np.zeros((1, len(PAIRS)), dtype=np.float32)
    pair[0, PAIRS.index(request.missing)] = 1.0
    return {
        "history": request.history[None, -history:].astype(np.float32),
        "current": current[None],
        "pair": pair,
    }


def with_missing(request: RepairRequest, result: object) -> Array:
    """The request's beams with the missing ones taken from a network's (1, 2) output."""
    out = request.beams.copy()
    out[list(request.missing)] = np.asarray(result, dtype=np.float64).reshape(-1)[:2]
    return out
