"""``models/manifest.json``: what each shipped model is, how it was made, and how good it is.

Layout (written by ``dvlbridge train``)::

    {"format": 1, "history": 3, "pairs": [[0, 1], ...],
     "geometry": {"layout": "paper", "beam_angle_deg": 20.0},
     "training": {...}, "seed": ..., "torch_version": ..., "wall_time_s": ...,
     "stages": {"missbeamnet": {"file": "missbeamnet.onnx", "sha256": "...",
                                "inputs": [{"name": "history", "shape": ["batch", 3, 4]}, ...],
                                "outputs": [{"name": "missing", "shape": ["batch", 2]}],
                                "normalisation": {...}, "beam_sigma": ..., "validation": {...}},
                "blend": {"members": ["missbeamnet", ...], "weights": [...],
                          "beam_sigma": ..., "validation": {...}},
                "average": {"beam_sigma": ..., "validation": {...}}, ...}}
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from dvlbridge.errors import ModelError
from dvlbridge.repair.stages.constrained import convex_weights

MANIFEST = "manifest.json"
FORMAT = 1


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def read_manifest(models_dir: Path) -> dict[str, Any]:
    """The parsed manifest; :class:`ModelError` if missing, unreadable or of another format."""
    path = models_dir / MANIFEST
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ModelError(f"{path}: {err}") from err
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ModelError(f"{path}: not a format-{FORMAT} model manifest")
    if not isinstance(data.get("stages"), dict):
        raise ModelError(f"{path}: no stages table")
    return data


def stage_entry(manifest: dict[str, Any], name: str) -> dict[str, Any]:
    entry = manifest["stages"].get(name)
    if not isinstance(entry, dict):
        raise ModelError(f"the manifest has no entry for {name}")
    return entry


def beam_sigma(entry: dict[str, Any]) -> float:
    value = entry.get("beam_sigma")
    if not isinstance(value, int | float) or not value > 0:
        raise ModelError(f"invalid beam_sigma {value!r}")
    return float(value)


def blend_members(
    entry: dict[str, Any], networks: Sequence[str]
) -> tuple[tuple[str, ...], tuple[float, ...]]:
    """The blend's member networks and their weights (each >= 0, at most 1 in total)."""
    members, weights = entry.get("members"), entry.get("weights")
    if (
        not isinstance(members, list)
        or not members
        or not all(isinstance(m, str) and m in networks for m in members)
        or len(set(members)) != len(members)
    ):
        raise ModelError(f"invalid blend members {members!r} (networks: {', '.join(networks)})")
    if (
        not isinstance(weights, list)
        or len(weights) != len(members)
        or not all(isinstance(w, int | float) for w in weights)
        or not convex_weights(weights)
    ):
        raise ModelError(f"invalid blend weights {weights!r} for members {members}")
    return tuple(members), tuple(float(w) for w in weights)


def write_manifest(models_dir: Path, manifest: dict[str, Any]) -> Path:
    path = models_dir / MANIFEST
    path.write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
    return path
