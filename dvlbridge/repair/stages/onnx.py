"""A repair network run by onnxruntime (MissBeamNet, LiBeamsNet, the constrained net).

Every exported network has the interface described in the manifest:
inputs ``history`` (batch, N, 4), ``current`` (batch, 4, 0 at the missing
beams), ``pair`` (batch, 6, one-hot) and output ``missing`` (batch, 2). The
session is created once, single-threaded on the CPU provider; the file's
sha256 and the graph's inputs and outputs are checked against the manifest
at load time.

A network whose manifest entry has a ``split`` (MissBeamNet: its LSTM holds
nearly all of its weights and reads only the history) is loaded as its two
parts: :class:`HistoryPart` maps the history to the tensors the rest of the
graph reads from it, and :meth:`OnnxEstimator.prepare` runs it ahead, with the
history the next repair will have. A repair whose history is the prepared one
then runs only the rest; any other runs both. The results are the same either
way, bit for bit.

Every call can be given a :class:`~dvlbridge.repair.base.Stop` (an
onnxruntime ``RunOptions``): setting its ``terminate`` from another thread
stops the run before its next node, so the runner keeps a network's deadline
without moving the call to another thread.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

# onnxruntime (>= 1.2x) starts telemetry when it is imported: it writes a device id under
# $HOME/.cache and may upload over HTTPS. The service has no writable home (ProtectSystem=
# strict), where it fails with a non-JSON warning on stderr; a vehicle has no use for it.
os.environ.setdefault("ORT_DISABLE_TELEMETRY", "1")

import numpy as np
import numpy.typing as npt
import onnxruntime as ort

from dvlbridge.errors import ModelError
from dvlbridge.repair.base import (
    PAIRS,
    Array,
    NotEnoughHistoryError,
    RepairRequest,
    Stop,
    pair_one_hot,
)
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


def _check_split(part: ort.InferenceSession, rest: ort.InferenceSession, history: int) -> None:
    """The history part reads ``history`` alone; the rest reads what it gives, ``current`` and
    ``pair`` (and ``history`` if it wants) and gives ``missing``."""
    wanted = expected_shapes(history)
    given = {a.name for a in part.get_outputs()}
    inputs = {a.name: a.shape for a in part.get_inputs()}
    if list(inputs) != ["history"] or _fixed(inputs["history"]) != _fixed(wanted["history"]):
        raise ModelError(f"the history part reads {inputs}, expected history only")
    rest_inputs = {a.name: a.shape for a in rest.get_inputs()}
    if unknown := set(rest_inputs) - given - set(INPUTS):
        raise ModelError(f"the rest reads {sorted(unknown)}, which nothing gives")
    for name in ("current", "pair"):
        if name not in rest_inputs or _fixed(rest_inputs[name]) != _fixed(wanted[name]):
            raise ModelError(f"the rest does not read {name} {wanted[name]}")
    outputs = {a.name: a.shape for a in rest.get_outputs()}
    if list(outputs) != [OUTPUT] or _fixed(outputs[OUTPUT]) != _fixed(wanted[OUTPUT]):
        raise ModelError(f"the rest gives {outputs}, expected {OUTPUT} {wanted[OUTPUT]}")


def _checked_session(path: Path, sha256: str) -> ort.InferenceSession:
    try:
        digest = sha256_file(path)
    except OSError as err:
        raise ModelError(f"{path}: {err.strerror or err}") from err
    if digest != sha256:
        raise ModelError(f"{path}: sha256 {digest} does not match the manifest")
    return open_session(path)


def history_rows(history: Array, rows: int) -> npt.NDArray[np.float32]:
    """The networks' ``history`` input: the last ``rows`` rows, with a batch axis of 1."""
    return np.ascontiguousarray(history[None, -rows:], dtype=np.float32)


#: Prepared histories a network keeps: the next repair's, and the one before it, which the
#: shadow round of a measured ensemble asks for after the next repair's was prepared.
READY_KEPT = 2


class HistoryPart:
    """The part of a network that reads only the history, and its results for the last
    :data:`READY_KEPT` histories prepared.

    Only the stage's own calls use it, one at a time: the daemon never uses the chain from
    two threads at once.
    ``ready_used`` and ``computed`` count the calls that found their history
    prepared and those that ran the part themselves.
    """

    def __init__(self, session: ort.InferenceSession, rest: ort.InferenceSession) -> None:
        self.session = session
        self.names = tuple(a.name for a in session.get_outputs())
        #: What the rest of the graph reads.
        self.rest_inputs = tuple(a.name for a in rest.get_inputs())
        self._ready: dict[bytes, dict[str, npt.NDArray[np.float32]]] = {}
        self.ready_used = 0
        self.computed = 0

    def _run(
        self, rows: npt.NDArray[np.float32], stop: Stop | None
    ) -> dict[str, npt.NDArray[np.float32]]:
        outputs = self.session.run(list(self.names), {"history": rows}, stop)
        return dict(zip(self.names, outputs, strict=True))

    def prepare(self, rows: npt.NDArray[np.float32], stop: Stop | None) -> None:
        key = rows.tobytes()
        if key not in self._ready:
            self._ready[key] = self._run(rows, stop)
            while len(self._ready) > READY_KEPT:
                del self._ready[next(iter(self._ready))]  # the oldest

    def counts(self) -> dict[str, int]:
        return {"ready": self.ready_used, "computed": self.computed}

    def values(
        self, rows: npt.NDArray[np.float32], stop: Stop | None
    ) -> dict[str, npt.NDArray[np.float32]]:
        """What the rest reads of each history in ``rows`` (batch, N, 4): the prepared
        results where there are some, the others computed in one run."""
        found = [self._ready.get(row.tobytes()) for row in rows]
        todo = [i for i, ready in enumerate(found) if ready is None]
        self.ready_used += len(rows) - len(todo)
        self.computed += len(todo)
        if len(todo) == len(rows):
            return self._run(rows, stop)
        if len(rows) == 1 and found[0] is not None:
            return found[0]
        computed = self._run(rows[todo], stop) if todo else {}
        for k, i in enumerate(todo):
            found[i] = {name: computed[name][k : k + 1] for name in self.names}
        rows_out = [f for f in found if f is not None]  # every row now
        return {name: np.concatenate([f[name] for f in rows_out]) for name in self.names}


@dataclass(frozen=True, eq=False)
class OnnxEstimator:
    """One exported network; build with :meth:`load`.

    ``session`` is the whole graph, or with ``part`` the rest of a split one.
    """

    name: str
    beam_sigma: float
    history: int
    session: ort.InferenceSession
    part: HistoryPart | None = None

    @property
    def inline(self) -> bool:
        """A network: it runs through the chain's runner, under its deadline."""
        return False

    @property
    def stops(self) -> bool:
        """onnxruntime stops a run between two nodes when told (:meth:`stop_token`)."""
        return True

    def stop_token(self) -> ort.RunOptions:
        """A fresh :class:`~dvlbridge.repair.base.Stop` for one call: onnxruntime checks its
        ``terminate`` before each node of the graph."""
        return ort.RunOptions()

    @property
    def prepares(self) -> bool:
        """Whether the network is split, so that :meth:`prepare` has work to do."""
        return self.part is not None

    @property
    def prepare_counts(self) -> dict[str, int]:
        part = self.part
        return {"ready": 0, "computed": 0} if part is None else part.counts()

    def prepare(self, history: Array, stop: Stop | None = None) -> None:
        """Run the history part on ``history``, the rows the next repair will have."""
        if self.part is not None and len(history) >= self.history:
            self.part.prepare(history_rows(history, self.history), stop)

    @classmethod
    def load(cls, name: str, models_dir: Path, manifest: Manifest) -> OnnxEstimator:
        """Load stage ``name``; :class:`ModelError` says why it cannot be used."""
        entry = manifest.stage(name)
        if entry.file is None:
            raise ModelError(f"no model file named for {name}")
        if entry.sha256 is None:
            raise ModelError(f"no sha256 for {entry.file}")
        part = None
        if entry.split is None:
            session = _checked_session(models_dir / entry.file, entry.sha256)
            _check_graph(session, manifest.history)
        else:
            split = entry.split
            part_session = _checked_session(
                models_dir / split.history_part.file, split.history_part.sha256
            )
            session = _checked_session(models_dir / split.rest.file, split.rest.sha256)
            _check_split(part_session, session, manifest.history)
            part = HistoryPart(part_session, session)
        return cls(
            name=name,
            beam_sigma=entry.beam_sigma,
            history=manifest.history,
            session=session,
            part=part,
        )

    def estimate(self, request: RepairRequest) -> Array:
        out: Array = self.estimate_many((request,))[0]
        return out

    def estimate_many(self, requests: Sequence[RepairRequest], stop: Stop | None = None) -> Array:
        """One session run for every request (the history part's too, where not prepared);
        ``stop`` stops it between two nodes."""
        for request in requests:
            if len(request.history) < self.history:
                raise NotEnoughHistoryError(self.name, self.history, len(request.history))
        feeds: dict[str, npt.NDArray[np.float32]] = network_inputs(requests, self.history)
        if self.part is not None:
            feeds |= self.part.values(feeds["history"], stop)
            feeds = {n: feeds[n] for n in self.part.rest_inputs}
        (result,) = self.session.run([OUTPUT], feeds, stop)
        return with_missing(requests, result)


def network_inputs(
    requests: Sequence[RepairRequest], history: int
) -> dict[str, npt.NDArray[np.float32]]:
    """The networks' inputs, one row of the batch axis per request: the last ``history``
    rows, the measured beams (0 where missing) and the one-hot of the missing pair.
    Built as lists, one array each: on the repair's path a request is one row, where
    numpy's per-call cost is most of the work."""
    current = [
        [0.0 if i in r.missing else v for i, v in enumerate(r.beams.tolist())] for r in requests
    ]
    pair = [pair_one_hot(r.missing) for r in requests]
    rows = [r.history[-history:] for r in requests]
    return {
        "history": np.array(rows, dtype=np.float32),
        "current": np.array(current, dtype=np.float32),
        "pair": np.array(pair, dtype=np.float32),
    }


def with_missing(requests: Sequence[RepairRequest], result: object) -> Array:
    """(n, 4): each request's beams with the missing ones from a network's (n, 2) output."""
    values = np.asarray(result, dtype=np.float64).reshape(len(requests), -1).tolist()
    out = []
    for request, (x, y) in zip(requests, (v[:2] for v in values), strict=True):
        beams = request.beams.tolist()
        a, b = request.missing
        beams[a], beams[b] = x, y
        out.append(beams)
    return np.array(out, dtype=np.float64).reshape(len(requests), 4)
