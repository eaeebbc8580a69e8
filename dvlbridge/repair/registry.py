"""Every repair stage by name: what kind it is, how it is built, and the default order.

This module is the one list of stage names. Naming stages (the configuration
does, to validate ``[repair] order``) loads no model runtime: each factory
imports its stage's module when it builds one.

Kinds:

* ``network``: one exported ONNX network (the paper's MissBeamNet and
  LiBeamsNet, the constrained net, and each averaged over training seeds);
* ``derived``: built from networks, projected onto the measured beams'
  constraint line (``missbeamnet_projected``, ``blend``, and ``missbeamnet_damped``,
  MissBeamNet's step fading onto ``level_damped``);
* ``model``: model-based, no file needed (``constrained``, ``level``, ``level_damped``,
  ``average``).
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import structlog

from dvlbridge.errors import ModelError
from dvlbridge.geometry import BeamGeometry
from dvlbridge.repair.base import Estimator
from dvlbridge.repair.manifest import MANIFEST, Manifest

log = structlog.get_logger(__name__)

#: The networks training makes, each one model file.
NETWORKS = ("missbeamnet", "libeamsnet", "constrainednet", "outagenet")
#: Each network averaged over several training seeds: one model file too.
SEED_AVERAGED = {f"{name}_seeds": name for name in NETWORKS}
#: A network's estimate projected onto the measured beams' constraint line.
PROJECTED = {"missbeamnet_projected": "missbeamnet"}
#: A network's step over the last velocity, on its constraint line, added to ``level_damped``'s
#: answer with a weight that fades as the outage ages: the network's skill in a short outage,
#: the heave pull's in a long one. Leave-one-recording-out on trajectories 1-11 (whole held-out
#: recordings, 1 s), 0.852 of ``constrained``'s error in 5-sample outages and 0.701 in 30-sample
#: ones (docs/networks.md). Not in the default order.
DAMPED = {"missbeamnet_damped": "missbeamnet"}
#: Every derived stage built from one network, and that network.
ONE_NETWORK = PROJECTED | DAMPED
#: Projected networks blended with the constrained stage; training chooses the members
#: and the weights (the manifest's ``members`` and ``weights``).
BLEND = "blend"
#: The two heave pulls, ``level_damped`` (critically damped in the outage's age) and ``level``
#: (a fixed pull per second), then ``constrained`` (no pull), then the paper's chain
#: (MissBeamNet, LiBeamsNet, the average of the last N beams) in the paper's order.
#: Leave-one-recording-out on trajectories 1-11, every network retrained per fold, at the
#: recorded and the resampled intervals, held to the best of the same six single stages: with
#: ``level_damped`` first the chain is within 1.05 of it in 143 of 275 (recording, interval,
#: protocol) cells against 115 with ``level`` first, 237 calibrations in range against 229, and
#: its mean is lower in 20 of the 25 columns (docs/networks.md). ``level`` had taken OutageNet's
#: place by the same evaluation (135 of 275 against 121, docs/repair.md): OutageNet's selected
#: weights are its untrained ones, which ``level`` computes exactly at 1 s sampling on a vehicle
#: with no mean heave, with the pull per second instead of per sample and no network call.
DEFAULT_ORDER = ("level_damped", "level", "constrained", "missbeamnet", "libeamsnet", "average")
#: beam_sigma of a model-based stage whose validation metrics are missing (m/s): deliberately
#: larger than any stage's measured validation error.
FALLBACK_BEAM_SIGMA = 0.2


class Kind(enum.Enum):
    NETWORK = "network"
    DERIVED = "derived"
    MODEL = "model"


@dataclass(frozen=True)
class LoadContext:
    """What a factory builds from: the models folder, its manifest (or why it has none),
    and the DVL's beam geometry; and the networks loaded so far, so that stages built on
    the same network share one session and its prepared history."""

    directory: Path
    manifest: Manifest | None
    manifest_error: str
    geometry: BeamGeometry
    networks: dict[str, Estimator] = field(default_factory=dict, repr=False)

    def require_manifest(self) -> Manifest:
        if self.manifest is None:
            raise ModelError(self.manifest_error)
        return self.manifest

    def model_based_sigma(self, name: str) -> float:
        """The validated beam sigma of a model-based stage, or a cautious default."""
        try:
            return self.require_manifest().stage(name).beam_sigma
        except ModelError as err:
            log.warning(
                "repair.sigma_default",
                stage=name,
                path=str(self.directory / MANIFEST),
                reason=str(err),
                beam_sigma=FALLBACK_BEAM_SIGMA,
            )
            return FALLBACK_BEAM_SIGMA

    def network(self, name: str) -> Estimator:
        """Network ``name``, loaded the first time it is asked for (a failure is not kept:
        each stage that needs it is told why)."""
        if name not in self.networks:
            from dvlbridge.repair.stages.onnx import OnnxEstimator  # noqa: PLC0415 (module doc)

            self.networks[name] = OnnxEstimator.load(name, self.directory, self.require_manifest())
        return self.networks[name]

    def model_path(self, name: str) -> Path:
        """The file stage ``name`` is loaded from (the manifest's, when it names none)."""
        if self.manifest is not None:
            entry = self.manifest.stages.get(ONE_NETWORK.get(name, name))
            file = getattr(entry, "file", None)
            if isinstance(file, str):
                return self.directory / file
        return self.directory / MANIFEST


Factory = Callable[[str, LoadContext], Estimator]


@dataclass(frozen=True)
class StageSpec:
    name: str
    kind: Kind
    build: Factory


def _network(name: str, ctx: LoadContext) -> Estimator:
    return ctx.network(name)


def _projected(name: str, ctx: LoadContext) -> Estimator:
    from dvlbridge.repair.stages.constrained import ProjectedEstimator  # noqa: PLC0415

    manifest = ctx.require_manifest()
    entry = manifest.stage(name)
    if name == BLEND:
        members, weights = entry.members, entry.weights
        if not members or any(m not in network_names() for m in members):
            raise ModelError(f"invalid blend members {list(members)} (networks: {network_names()})")
    else:
        members, weights = (PROJECTED[name],), (1.0,)
    networks = tuple(ctx.network(m) for m in members)
    return ProjectedEstimator(networks, weights, ctx.geometry, entry.beam_sigma, name)


def _damped(name: str, ctx: LoadContext) -> Estimator:
    from dvlbridge.repair.stages.constrained import DampedNetworkEstimator  # noqa: PLC0415

    entry = ctx.require_manifest().stage(name)
    network = ctx.network(DAMPED[name])
    return DampedNetworkEstimator(ctx.geometry, entry.beam_sigma, name=name, member=network)


def _constrained(name: str, ctx: LoadContext) -> Estimator:
    from dvlbridge.repair.stages.constrained import ConstrainedEstimator  # noqa: PLC0415

    return ConstrainedEstimator(ctx.geometry, beam_sigma=ctx.model_based_sigma(name))


def _heave_pull(name: str, ctx: LoadContext) -> Estimator:
    from dvlbridge.repair.stages.constrained import (  # noqa: PLC0415
        DampedLevelEstimator,
        LevelEstimator,
    )

    stage = DampedLevelEstimator if name == "level_damped" else LevelEstimator
    return stage(ctx.geometry, beam_sigma=ctx.model_based_sigma(name))


def _average(name: str, ctx: LoadContext) -> Estimator:
    from dvlbridge.repair.stages.average import AverageEstimator  # noqa: PLC0415

    return AverageEstimator(beam_sigma=ctx.model_based_sigma(name))


REGISTRY: dict[str, StageSpec] = {
    spec.name: spec
    for spec in (
        *(StageSpec(n, Kind.NETWORK, _network) for n in (*NETWORKS, *SEED_AVERAGED)),
        *(StageSpec(n, Kind.DERIVED, _projected) for n in (*PROJECTED, BLEND)),
        *(StageSpec(n, Kind.DERIVED, _damped) for n in DAMPED),
        StageSpec("constrained", Kind.MODEL, _constrained),
        StageSpec("level", Kind.MODEL, _heave_pull),
        StageSpec("level_damped", Kind.MODEL, _heave_pull),
        StageSpec("average", Kind.MODEL, _average),
    )
}
STAGE_NAMES = tuple(REGISTRY)


def network_names() -> tuple[str, ...]:
    """The stages that are one ONNX file each."""
    return tuple(n for n, s in REGISTRY.items() if s.kind is Kind.NETWORK)


def order_problems(order: Sequence[str]) -> list[str]:
    """Why ``order`` is not a valid repair order (empty when it is)."""
    problems = [
        f"unknown repair stage {name!r} (valid: {', '.join(STAGE_NAMES)})"
        for name in order
        if name not in REGISTRY
    ]
    problems += [
        f"repair stage {name!r} listed twice"
        for name in sorted(set(order))
        if list(order).count(name) > 1
    ]
    if not order:
        problems.append("the repair order names no stage")
    return problems
