"""``models/manifest.json``: what each shipped model is, how it was made, and how good it is.

:class:`Manifest` is the typed form, with one parser (:meth:`Manifest.from_json`)
and one writer (:meth:`Manifest.to_json`). Layout (written by ``dvlbridge train``)::

    {"format": 2, "history": 3, "pairs": [[0, 1], ...],
     "geometry": {"layout": "paper", "beam_angle_deg": 20.0, "matrix": [[...], ...]},
     "training": {...}, "provenance": {"seed": 0, "torch_version": ..., "wall_time_s": ...},
     "stages": {"missbeamnet": {"file": "missbeamnet.onnx", "sha256": "...",
                                "inputs": [{"name": "history", "shape": ["batch", 3, 4]}, ...],
                                "outputs": [{"name": "missing", "shape": ["batch", 2]}],
                                "normalisation": {...}, "beam_sigma": ..., "validation": {...},
                                "age_beam_rmse": {"1": ..., "2-5": ..., "6-10": ..., "11-30": ...},
                                "details": {"parameters": ..., ...},
                                "split": {"history_part": {"file": "missbeamnet_history.onnx",
                                                           "sha256": "..."},
                                          "rest": {"file": "missbeamnet_rest.onnx",
                                                   "sha256": "..."}}},
                "missbeamnet_projected": {"base": "missbeamnet", ...},
                "missbeamnet_damped": {"base": "missbeamnet", ...},
                "blend": {"members": ["missbeamnet", ...], "weights": [...], ...},
                "average": {"beam_sigma": ..., "validation": {...}, "age_beam_rmse": {...}},
                ...}}

``age_beam_rmse`` (optional, any stage) is the stage's validation beam RMSE in each
outage-age bucket of shadow scoring (:data:`~dvlbridge.repair.shadow.BUCKET_LABELS`):
the shadow scorer's priors. ``age_beam_rmse_by_interval`` (optional) holds the same
per sampling interval of the validation recordings, keyed by the interval in seconds
(``{"0.5": {"1": ..., ...}, "1": {...}, "2": {...}}``). ``age_scaled_rmse`` and
``age_scaled_rmse_by_interval`` (optional) hold the same per unit of agitation, the
priors of the shadow sigma (:class:`~dvlbridge.repair.shadow.ShadowPriors`), measured
with the agitation floor of the top-level ``agitation_floor_m_s`` and per unit of the
agitation the top-level ``agitation`` names (tables without it, or of another, are not
scaled). All were added
within format 2: a reader that does not know them ignores them, and a manifest without
them still parses.

``split`` (optional, a network) names the same graph cut in two at the tensors that read
only the history (:class:`SplitEntry`): the bridge runs the history part ahead of the
repair that needs it, off the critical path, and loads the two parts instead of
``file``, which stays the network of record (the same results, bit for bit).

The whole file must parse for any stage to load. One stage's entry that does
not (a missing or invalid field) disables that stage only: :meth:`Manifest.stage`
raises :class:`~dvlbridge.errors.ModelError` with the reason.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from dvlbridge.errors import ModelError
from dvlbridge.geometry import Array
from dvlbridge.repair.shadow import BUCKET_LABELS, ShadowPriors
from dvlbridge.repair.stages.constrained import convex_weights

MANIFEST = "manifest.json"
FORMAT = 2


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


@dataclass(frozen=True)
class TensorSpec:
    """One input or output of an exported network; symbolic dimensions are strings."""

    name: str
    shape: tuple[int | str, ...]
    dtype: str = "float32"


@dataclass(frozen=True)
class Normalisation:
    """A network's input scaling (inside its graph; recorded here): beam mean (4,), beam std
    and one-step beam-change std (m/s), from the training windows."""

    beam_mean: tuple[float, ...]
    beam_std: float
    step_std: float

    @classmethod
    def fit(cls, history: Array, current: Array) -> Normalisation:
        """From training windows: history (K, N, 4) and current beams (K, 4)."""
        beams = np.concatenate([history.reshape(-1, 4), current])
        steps = current - history[:, -1, :]
        return cls(
            beam_mean=tuple(float(x) for x in beams.mean(axis=0)),
            beam_std=float(beams.std()),
            step_std=float(steps.std()),
        )


@dataclass(frozen=True)
class ModelFile:
    """One ONNX file of a stage and its sha256."""

    file: str
    sha256: str

    def to_json(self) -> dict[str, str]:
        return {"file": self.file, "sha256": self.sha256}

    @classmethod
    def from_json(cls, data: object, what: str) -> ModelFile:
        if not isinstance(data, dict):
            raise ModelError(f"{what} is not a table")
        return cls(
            _str(data.get("file"), f"{what} file"), _str(data.get("sha256"), f"{what} sha256")
        )


@dataclass(frozen=True)
class SplitEntry:
    """A network cut in two: ``history_part`` maps ``history`` to the tensors that read only
    the history, ``rest`` maps those, ``current`` and ``pair`` to ``missing``."""

    history_part: ModelFile
    rest: ModelFile

    def to_json(self) -> dict[str, Any]:
        return {"history_part": self.history_part.to_json(), "rest": self.rest.to_json()}

    @classmethod
    def from_json(cls, data: object) -> SplitEntry:
        if not isinstance(data, dict):
            raise ModelError("split is not a table")
        return cls(
            ModelFile.from_json(data.get("history_part"), "split history_part"),
            ModelFile.from_json(data.get("rest"), "split rest"),
        )


@dataclass(frozen=True)
class StageEntry:
    """One stage: its validated error, and its model file or the networks it is built from.

    ``details`` holds what training reports about the stage (parameter count,
    best epoch, steps, time, selection): recorded, never read by the bridge.
    ``age_beam_rmse`` is its validation beam RMSE per outage-age bucket (empty: unknown).
    """

    beam_sigma: float
    validation: Mapping[str, Any] = field(default_factory=dict)
    file: str | None = None
    sha256: str | None = None
    inputs: tuple[TensorSpec, ...] = ()
    outputs: tuple[TensorSpec, ...] = ()
    normalisation: Normalisation | None = None
    base: str | None = None  # the network a projected or damped stage is built from
    members: tuple[str, ...] = ()  # a blend's networks ...
    weights: tuple[float, ...] = ()  # ... and their weights (each >= 0, at most 1 in total)
    details: Mapping[str, Any] = field(default_factory=dict)
    age_beam_rmse: Mapping[str, float] = field(default_factory=dict)
    age_beam_rmse_by_interval: Mapping[str, Mapping[str, float]] = field(default_factory=dict)
    age_scaled_rmse: Mapping[str, float] = field(default_factory=dict)
    age_scaled_rmse_by_interval: Mapping[str, Mapping[str, float]] = field(default_factory=dict)
    split: SplitEntry | None = None

    #: The tables of age buckets, each with its per-interval twin.
    AGE_TABLES: ClassVar[tuple[str, ...]] = ("age_beam_rmse", "age_scaled_rmse")

    def __post_init__(self) -> None:
        if not (isinstance(self.beam_sigma, int | float) and self.beam_sigma > 0):
            raise ModelError(f"invalid beam_sigma {self.beam_sigma!r}")
        for name in self.AGE_TABLES:
            _check_ages(name, getattr(self, name))
            for interval, ages in getattr(self, f"{name}_by_interval").items():
                if not _positive(_seconds(interval)) or not ages:
                    raise ModelError(f"invalid {name}_by_interval key {interval!r}")
                _check_ages(f"{name}_by_interval[{interval}]", ages)
        members, weights = list(self.members), list(self.weights)
        if (weights and not members) or len(set(members)) != len(members):
            raise ModelError(f"invalid blend members {members}")
        if len(weights) != len(members) or (members and not convex_weights(weights)):
            raise ModelError(f"invalid blend weights {weights} for members {members}")

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        if self.file is not None:
            out |= {"file": self.file, "sha256": self.sha256}
            out["inputs"] = [_tensor_json(t) for t in self.inputs]
            out["outputs"] = [_tensor_json(t) for t in self.outputs]
        if self.normalisation is not None:
            n = self.normalisation
            out["normalisation"] = {
                "beam_mean": list(n.beam_mean),
                "beam_std": n.beam_std,
                "step_std": n.step_std,
            }
        if self.base is not None:
            out["base"] = self.base
        if self.members:
            out |= {"members": list(self.members), "weights": list(self.weights)}
        out |= {"beam_sigma": self.beam_sigma, "validation": dict(self.validation)}
        for name in self.AGE_TABLES:
            ages, by_interval = getattr(self, name), getattr(self, f"{name}_by_interval")
            if ages:
                out[name] = {b: ages[b] for b in BUCKET_LABELS}
            if by_interval:
                out[f"{name}_by_interval"] = {
                    interval: {b: table[b] for b in BUCKET_LABELS}
                    for interval, table in sorted(
                        by_interval.items(), key=lambda kv: _seconds(kv[0])
                    )
                }
        if self.details:
            out["details"] = dict(self.details)
        if self.split is not None:
            out["split"] = self.split.to_json()
        return out

    @classmethod
    def from_json(cls, data: object) -> StageEntry:
        """Parse one entry; :class:`ModelError` says what is wrong with it."""
        if not isinstance(data, dict):
            raise ModelError("not a table")
        try:
            norm = data.get("normalisation")
            return cls(
                beam_sigma=data["beam_sigma"],
                validation=_mapping(data.get("validation", {}), "validation"),
                file=_optional_str(data.get("file"), "file"),
                sha256=_optional_str(data.get("sha256"), "sha256"),
                inputs=tuple(_tensor(t) for t in data.get("inputs", ())),
                outputs=tuple(_tensor(t) for t in data.get("outputs", ())),
                normalisation=None
                if norm is None
                else Normalisation(
                    tuple(float(x) for x in norm["beam_mean"]),
                    float(norm["beam_std"]),
                    float(norm["step_std"]),
                ),
                base=_optional_str(data.get("base"), "base"),
                members=_strings(data.get("members", []), "blend members"),
                weights=_numbers(data.get("weights", []), "blend weights"),
                details=_mapping(data.get("details", {}), "details"),
                **_age_tables(data, cls.AGE_TABLES),
                split=None if data.get("split") is None else SplitEntry.from_json(data["split"]),
            )
        except KeyError as err:
            raise ModelError(f"no {err.args[0]}") from err
        except (TypeError, ValueError) as err:
            raise ModelError(str(err)) from err


@dataclass(frozen=True)
class ManifestGeometry:
    """The beam layout the networks were trained on."""

    layout: str
    beam_angle_deg: float
    matrix: tuple[tuple[float, ...], ...]


@dataclass(frozen=True)
class Manifest:
    """The parsed manifest. Stage entries that did not parse are kept as their reason."""

    history: int
    pairs: tuple[tuple[int, int], ...]
    geometry: ManifestGeometry | None
    stages: Mapping[str, StageEntry | ModelError]
    training: Mapping[str, Any] = field(default_factory=dict)
    provenance: Mapping[str, Any] = field(default_factory=dict)
    agitation_floor_m_s: float | None = None  # the floor of the age_scaled_rmse tables
    agitation: str | None = None  # the agitation they are per unit of

    def stage(self, name: str) -> StageEntry:
        """Stage ``name``'s entry; :class:`ModelError` if it is absent or did not parse."""
        entry = self.stages.get(name)
        if entry is None:
            raise ModelError(f"the manifest has no entry for {name}")
        if isinstance(entry, ModelError):
            raise ModelError(f"the manifest's entry for {name}: {entry}")
        return entry

    def shadow_priors(self) -> ShadowPriors:
        """Every stage's ``age_beam_rmse`` and ``age_scaled_rmse`` tables, pooled and by
        interval, in bucket order (stages without them left out)."""
        entries = [(n, e) for n, e in self.stages.items() if isinstance(e, StageEntry)]

        def pooled(name: str) -> dict[str, tuple[float, ...]]:
            return {n: _by_bucket(getattr(e, name)) for n, e in entries if getattr(e, name)}

        def by_interval(name: str) -> dict[float, dict[str, tuple[float, ...]]]:
            tables = [(n, getattr(e, f"{name}_by_interval")) for n, e in entries]
            intervals = sorted({i for _, t in tables for i in t}, key=_seconds)
            return {
                _seconds(i): {n: _by_bucket(t[i]) for n, t in tables if i in t} for i in intervals
            }

        return ShadowPriors(
            pooled=pooled("age_beam_rmse"),
            by_interval=by_interval("age_beam_rmse"),
            scaled=pooled("age_scaled_rmse"),
            scaled_by_interval=by_interval("age_scaled_rmse"),
            floor_m_s=self.agitation_floor_m_s,
            agitation=self.agitation,
        )

    def to_json(self) -> dict[str, Any]:
        broken = [name for name, e in self.stages.items() if isinstance(e, ModelError)]
        if broken:
            raise ModelError(f"cannot write stage entries that did not parse: {broken}")
        out: dict[str, Any] = {
            "format": FORMAT,
            "history": self.history,
            "pairs": [list(p) for p in self.pairs],
        }
        if self.geometry is not None:
            g = self.geometry
            out["geometry"] = {
                "layout": g.layout,
                "beam_angle_deg": g.beam_angle_deg,
                "matrix": [list(row) for row in g.matrix],
            }
        if self.agitation_floor_m_s is not None:
            out["agitation_floor_m_s"] = self.agitation_floor_m_s
        if self.agitation is not None:
            out["agitation"] = self.agitation
        out |= {"training": dict(self.training), "provenance": dict(self.provenance)}
        out["stages"] = {
            name: e.to_json() for name, e in self.stages.items() if isinstance(e, StageEntry)
        }
        return out

    @classmethod
    def from_json(cls, data: object, where: str = MANIFEST) -> Manifest:
        """Parse a whole manifest; :class:`ModelError` if it is not one of this format."""
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise ModelError(f"{where}: not a format-{FORMAT} model manifest")
        stages = data.get("stages")
        if not isinstance(stages, dict):
            raise ModelError(f"{where}: no stages table")
        history = data.get("history")
        if not isinstance(history, int) or isinstance(history, bool) or history < 1:
            raise ModelError(f"{where}: invalid history {history!r}")
        try:
            pairs = tuple((int(a), int(b)) for a, b in data.get("pairs", ()))
            geometry = _geometry(data.get("geometry"))
            training = _mapping(data.get("training", {}), "training")
            provenance = _mapping(data.get("provenance", {}), "provenance")
            floor = data.get("agitation_floor_m_s")
            if floor is not None and not _positive(floor):
                raise ValueError(f"invalid agitation_floor_m_s {floor!r}")
            agitation = data.get("agitation")
            if agitation is not None and not isinstance(agitation, str):
                raise ValueError(f"invalid agitation {agitation!r}")
        except (TypeError, ValueError, KeyError) as err:
            raise ModelError(f"{where}: {err}") from err
        return cls(
            history=history,
            pairs=pairs,
            geometry=geometry,
            stages={str(name): _entry(entry) for name, entry in stages.items()},
            training=training,
            provenance=provenance,
            agitation_floor_m_s=floor,
            agitation=agitation,
        )


def read_manifest(models_dir: Path) -> Manifest:
    """The parsed manifest of ``models_dir``; :class:`ModelError` if missing or unreadable."""
    path = models_dir / MANIFEST
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ModelError(f"{path}: {err}") from err
    return Manifest.from_json(data, str(path))


def write_manifest(models_dir: Path, manifest: Manifest) -> Path:
    path = models_dir / MANIFEST
    path.write_text(json.dumps(manifest.to_json(), indent=2) + "\n", encoding="utf-8")
    return path


# -- field parsers ---------------------------------------------------------------------------


def _entry(data: object) -> StageEntry | ModelError:
    try:
        return StageEntry.from_json(data)
    except ModelError as err:
        return err


def _age_tables(data: Mapping[str, Any], names: tuple[str, ...]) -> dict[str, Mapping[str, Any]]:
    """Each age table of a stage entry and its per-interval twin, as tables (empty: absent)."""
    out: dict[str, Mapping[str, Any]] = {}
    for name in names:
        out[name] = _mapping(data.get(name, {}), name)
        key = f"{name}_by_interval"
        out[key] = {i: _mapping(a, key) for i, a in _mapping(data.get(key, {}), key).items()}
    return out


def _geometry(data: object) -> ManifestGeometry | None:
    if data is None:
        return None
    if not isinstance(data, dict):
        raise TypeError("geometry is not a table")
    matrix = tuple(tuple(float(x) for x in row) for row in data.get("matrix", ()))
    return ManifestGeometry(str(data["layout"]), float(data["beam_angle_deg"]), matrix)


def _tensor(data: object) -> TensorSpec:
    if not isinstance(data, dict):
        raise TypeError(f"tensor {data!r} is not a table")
    shape = tuple(d if isinstance(d, int | str) else str(d) for d in data["shape"])
    return TensorSpec(_str(data["name"], "tensor name"), shape, str(data.get("dtype", "float32")))


def _tensor_json(t: TensorSpec) -> dict[str, Any]:
    return {"name": t.name, "shape": list(t.shape), "dtype": t.dtype}


def _mapping(value: object, what: str) -> Mapping[str, Any]:
    if not isinstance(value, dict):
        raise TypeError(f"{what} is not a table")
    return value


def _check_ages(what: str, ages: Mapping[str, float]) -> None:
    """An empty table (unknown), or one positive RMSE per age bucket."""
    if ages and (set(ages) != set(BUCKET_LABELS) or not all(_positive(v) for v in ages.values())):
        raise ModelError(f"invalid {what} {dict(ages)!r} (buckets {BUCKET_LABELS})")


def _by_bucket(ages: Mapping[str, float]) -> tuple[float, ...]:
    return tuple(ages[b] for b in BUCKET_LABELS)


def _seconds(interval: str) -> float:
    """A sampling interval key of ``age_beam_rmse_by_interval`` ("0.5", "1", ...), NaN if
    it is not a number."""
    try:
        return float(interval)
    except ValueError:
        return float("nan")


def _positive(value: object) -> bool:
    return (
        isinstance(value, int | float)
        and not isinstance(value, bool)
        and bool(np.isfinite(value))
        and value > 0
    )


def _str(value: object, what: str) -> str:
    if not isinstance(value, str):
        raise TypeError(f"{what} {value!r} is not a string")
    return value


def _optional_str(value: object, what: str) -> str | None:
    return None if value is None else _str(value, what)


def _strings(values: object, what: str) -> tuple[str, ...]:
    if not isinstance(values, list) or not all(isinstance(v, str) for v in values):
        raise TypeError(f"invalid {what} {values!r}")
    return tuple(values)


def _numbers(values: object, what: str) -> tuple[float, ...]:
    if not isinstance(values, list) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in values
    ):
        raise TypeError(f"invalid {what} {values!r}")
    return tuple(float(v) for v in values)
