"""Training loop, ONNX export and manifest of the repair networks."""

from __future__ import annotations

import platform
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import onnx
import torch
from torch import Tensor

from dvlbridge.errors import ModelError
from dvlbridge.geometry import BeamGeometry, paper_geometry
from dvlbridge.repair.base import HISTORY, PAIRS, Estimator
from dvlbridge.repair.manifest import (
    Manifest,
    ManifestGeometry,
    Normalisation,
    StageEntry,
    TensorSpec,
    read_manifest,
    sha256_file,
    write_manifest,
)
from dvlbridge.repair.registry import BLEND as BLEND_STAGE
from dvlbridge.repair.registry import SEED_AVERAGED as SEED_AVERAGED_STAGES
from dvlbridge.repair.stages.constrained import ConstrainedEstimator, ProjectedEstimator
from dvlbridge.repair.stages.onnx import (
    INPUTS,
    OUTPUT,
    OnnxEstimator,
    expected_shapes,
    open_session,
)
from dvlbridge.snapir import TRAIN_TRAJECTORIES, BeamModel
from dvlbridge_lab.evaluation.metrics import geometric_mean
from dvlbridge_lab.evaluation.protocols import (
    Repairs,
    paper_protocol,
)
from dvlbridge_lab.training.blend import choose_blend
from dvlbridge_lab.training.dataset import (
    VALIDATION_FRACTION,
    Recording,
    Windows,
    snapir_recordings,
    split,
    windows,
)
from dvlbridge_lab.training.model_based import model_based_stages, one_network_stages
from dvlbridge_lab.training.model_based import validate as validate_stage
from dvlbridge_lab.training.networks import (
    ConstrainedNet,
    OutageNet,
    RepairNet,
    SeedAverage,
    libeamsnet,
    missbeamnet,
)
from dvlbridge_lab.training.priors import validation_tails, write_age_priors
from dvlbridge_lab.training.rollout import BestWeights, RolloutConfig, descend, fit_rollout
from dvlbridge_lab.training.split import split_network

NETWORKS: dict[str, Callable[[Normalisation, BeamGeometry, int], RepairNet]] = {
    "missbeamnet": lambda norm, geometry, n: missbeamnet(norm, n),
    "libeamsnet": lambda norm, geometry, n: libeamsnet(norm, n),
    "constrainednet": lambda norm, geometry, n: ConstrainedNet(norm, geometry.matrix),
    "outagenet": lambda norm, geometry, n: OutageNet(norm, geometry.matrix),
}
#: Networks trained on rollouts (:mod:`dvlbridge_lab.training.rollout`); the others as in
#: the paper, one step at a time.
ROLLOUT_NETWORKS = ("outagenet",)
#: Networks whose untrained weights are no estimator (the constrained net's and OutageNet's
#: are the model-based stage they correct). Trained on rollouts, they first learn one step at
#: a time, by the paper's recipe, and the rollouts then fine-tune them: from scratch, 30
#: rollout epochs left LiBeamsNet 26 % worse than ``constrained`` one step ahead by
#: leave-one-recording-out (docs/networks.md).
ONE_STEP_FIRST = ("missbeamnet", "libeamsnet")
OPSET = 17
BLEND_SELECTION = (
    "weights: least-squares combination of the projected networks' velocities with the "
    "constrained stage's over the validation samples and pairs (paper protocol), every recording "
    "weighing the same; members: the set of networks with the lowest geometric mean over "
    "validation recordings of the leave-one-recording-out vector RMSE, among those whose weights "
    "form a convex blend"
)


@dataclass(frozen=True)
class TrainConfig:
    out: Path
    epochs: int = 100
    lr: float = 1e-3
    lr_step_epochs: int = 50
    lr_gamma: float = 0.1
    batch: int = 4
    seed: int = 0
    max_steps: int | None = None
    #: Each network is also trained from this many seeds in all and averaged (1: not).
    seeds: int = 3
    networks: tuple[str, ...] = tuple(NETWORKS)
    trajectories: tuple[int, ...] = TRAIN_TRAJECTORIES
    validation_fraction: float = VALIDATION_FRACTION
    history: int = HISTORY
    beam_model: BeamModel = field(default_factory=BeamModel)
    rollout: RolloutConfig = field(default_factory=RolloutConfig)
    rollout_networks: tuple[str, ...] = ROLLOUT_NETWORKS
    #: Train only ``networks`` and update their entries (and the blend's) in the manifest
    #: already in ``out``; every other stage stays as it was trained there.
    update: bool = False


@dataclass(frozen=True, eq=False)
class Batch:
    history: Tensor
    current: Tensor
    pair: Tensor
    target: Tensor

    def __len__(self) -> int:
        return len(self.target)

    def rows(self, index: Tensor) -> Batch:
        return Batch(self.history[index], self.current[index], self.pair[index], self.target[index])


def make_batch(data: Windows, pair_index: np.ndarray[Any, np.dtype[np.int64]]) -> Batch:
    """Windows with the given missing pair each: inputs as exported, target the measured beams."""
    missing = np.array(PAIRS)[pair_index]  # (K, 2)
    rows = np.arange(len(data))[:, None]
    current = data.current.copy()
    target = current[rows, missing]
    current[rows, missing] = 0.0
    one_hot = np.eye(len(PAIRS))[pair_index]

    def f32(a: np.ndarray[Any, Any]) -> Tensor:
        return torch.tensor(a, dtype=torch.float32)

    return Batch(f32(data.history), f32(current), f32(one_hot), f32(target))


def every_pair(data: Windows) -> Batch:
    index = np.repeat(np.arange(len(PAIRS)), len(data))
    tiled = Windows(
        np.tile(data.history, (len(PAIRS), 1, 1)),
        np.tile(data.current, (len(PAIRS), 1)),
        np.tile(data.velocity, (len(PAIRS), 1)),
    )
    return make_batch(tiled, index)


def _loss(net: RepairNet, batch: Batch, scale: float) -> Tensor:
    out = net(batch.history, batch.current, batch.pair)
    return torch.mean(torch.square((out - batch.target) / scale))


@dataclass
class FitResult:
    net: RepairNet
    best_epoch: int
    best_val_rmse: float
    steps: int
    time_s: float


def fit(
    name: str,
    net: RepairNet,
    *,
    train: Windows,
    val: Sequence[Batch],
    config: TrainConfig,
    rng: np.random.Generator,
    progress: TextIO,
) -> FitResult:
    """Adam with a step decay; keeps the weights of the epoch with the best validation score.

    The score is the geometric mean over validation recordings of the RMSE
    of the estimated beams against the measured ones (m/s).
    """
    fit_started = time.perf_counter()
    scale = net.step_std
    optimiser = torch.optim.Adam(net.parameters(), lr=config.lr)
    schedule = torch.optim.lr_scheduler.StepLR(
        optimiser, step_size=config.lr_step_epochs, gamma=config.lr_gamma
    )

    def val_rmse() -> float:
        net.eval()
        with torch.no_grad():
            value = geometric_mean([float(torch.sqrt(_loss(net, b, 1.0))) for b in val])
        net.train()
        return value

    best = BestWeights.initial(net, val_rmse())
    progress.write(f"{name}: {len(train)} windows, validation score {best.score:.5f} m/s\n")
    steps = 0
    for epoch in range(1, config.epochs + 1):
        started = time.perf_counter()
        batch = make_batch(train, rng.integers(len(PAIRS), size=len(train)))
        order = torch.from_numpy(rng.permutation(len(batch)))
        total = 0.0
        count = 0
        for start in range(0, len(order), config.batch):
            if config.max_steps is not None and steps >= config.max_steps:
                break
            total += descend(
                optimiser, _loss(net, batch.rows(order[start : start + config.batch]), scale)
            )
            steps += 1
            count += 1
        schedule.step()
        rmse = val_rmse()
        best.offer(epoch, rmse, net)
        progress.write(
            f"{name}: epoch {epoch}/{config.epochs} steps {steps} "
            f"train loss {total / max(count, 1):.4f} val score {rmse:.5f} m/s "
            f"(best {best.score:.5f} @ {best.epoch}) lr {optimiser.param_groups[0]['lr']:.0e} "
            f"{time.perf_counter() - started:.1f} s\n"
        )
        progress.flush()
        if config.max_steps is not None and steps >= config.max_steps:
            break
    best.restore(net)
    return FitResult(
        net=net,
        best_epoch=best.epoch,
        best_val_rmse=best.score,
        steps=steps,
        time_s=time.perf_counter() - fit_started,
    )


def export(net: torch.nn.Module, path: Path, history: int) -> None:
    example = (
        torch.zeros(1, history, 4),
        torch.zeros(1, 4),
        torch.nn.functional.one_hot(torch.tensor([0]), len(PAIRS)).float(),
    )
    batch = {0: "batch"}
    torch.onnx.export(
        net,
        example,
        str(path),
        input_names=list(INPUTS),
        output_names=[OUTPUT],
        dynamic_axes={name: batch for name in (*INPUTS, OUTPUT)},
        opset_version=OPSET,
        dynamo=False,
    )
    onnx.checker.check_model(onnx.load(str(path)))


def _blend(
    constrained: Estimator,
    networks: dict[str, OnnxEstimator],
    val_recs: Sequence[Recording],
    geometry: BeamGeometry,
    *,
    validate: Callable[[Estimator], tuple[float, dict[str, Any]]],
    progress: TextIO,
) -> dict[str, StageEntry]:
    """The manifest entry of the blend stage, or none when no convex blend fits."""
    candidates: dict[str, Estimator] = {
        "constrained": constrained,
        **{n: ProjectedEstimator((net,), (1.0,), geometry, 1.0, n) for n, net in networks.items()},
    }
    try:
        choice = choose_blend(
            [
                {
                    name: Repairs.concatenate(
                        [paper_protocol(stage, [rec], geometry, pair) for pair in PAIRS]
                    )
                    for name, stage in candidates.items()
                }
                for rec in val_recs
            ],
            "constrained",
            list(networks),
        )
    except ValueError as err:
        progress.write(f"{BLEND_STAGE}: not written: {err}\n")
        return {}
    progress.write(
        f"{BLEND_STAGE}: {' + '.join(choice.members)}, weights "
        f"{', '.join(f'{w:.4f}' for w in choice.weights)} (cross-validated vector RMSE "
        f"{', '.join(f'{k} {v:.5f}' for k, v in choice.scores.items())})\n"
    )
    blend = ProjectedEstimator(
        tuple(networks[m] for m in choice.members),
        choice.weights,
        geometry,
        1.0,
        BLEND_STAGE,
    )
    sigma, metrics = validate(blend)
    return {
        BLEND_STAGE: StageEntry(
            members=tuple(choice.members),
            weights=tuple(choice.weights),
            beam_sigma=sigma,
            validation=metrics,
            details={"selection": BLEND_SELECTION, "cross_validated_vector_rmse": choice.scores},
        )
    }


def fit_network_on(
    name: str,
    label: str,
    *,
    norm: Normalisation,
    geometry: BeamGeometry,
    data: tuple[Sequence[Recording], Sequence[Recording]],
    config: TrainConfig,
    rng: np.random.Generator,
    progress: TextIO,
) -> FitResult:
    """Network ``name`` trained on ``data``'s (training, validation) recordings: on
    rollouts if it is one of ``config.rollout_networks`` (after one-step training if it is
    one of :data:`ONE_STEP_FIRST`), else one step at a time."""
    train_recs, val_recs = data
    net = NETWORKS[name](norm, geometry, config.history)
    if name not in config.rollout_networks:
        return _fit_one_step(label, net, data=data, config=config, rng=rng, progress=progress)
    roll, steps, time_s = config.rollout, 0, 0.0
    if name in ONE_STEP_FIRST:
        first = _fit_one_step(label, net, data=data, config=config, rng=rng, progress=progress)
        net, steps, time_s = first.net, first.steps, first.time_s
        roll = replace(roll, lr=roll.finetune_lr)
    done = fit_rollout(
        label,
        net,
        train=train_recs,
        val=val_recs,
        config=roll,
        geometry=geometry,
        model=config.beam_model,
        rng=rng,
        progress=progress,
        baseline=ConstrainedNet(norm, geometry.matrix),
        max_steps=config.max_steps,
    )
    return FitResult(
        done.net, done.best_epoch, done.best_score, steps + done.steps, time_s + done.time_s
    )


def _fit_one_step(
    label: str,
    net: RepairNet,
    *,
    data: tuple[Sequence[Recording], Sequence[Recording]],
    config: TrainConfig,
    rng: np.random.Generator,
    progress: TextIO,
) -> FitResult:
    """``net`` trained one step at a time, as in the paper."""
    train_recs, val_recs = data
    return fit(
        label,
        net,
        train=windows(train_recs, config.history),
        val=[every_pair(windows([rec], config.history)) for rec in val_recs],
        config=config,
        rng=rng,
        progress=progress,
    )


def _load_kept(
    names: Iterable[str], kept: Mapping[str, object], directory: Path, manifest: Manifest
) -> dict[str, OnnxEstimator]:
    """The networks of ``names`` that an update keeps, loaded from their files."""
    return {n: OnnxEstimator.load(n, directory, manifest) for n in names if n in kept}


def _updated(previous: Manifest, manifest: Manifest, config: TrainConfig) -> Manifest:
    """``manifest`` of an update run: the kept stages' training and provenance records stay,
    and the update's are added."""
    return replace(
        manifest,
        training={
            **previous.training,
            "rollout": manifest.training["rollout"],
            "updated_networks": list(config.networks),
        },
        provenance={**previous.provenance, "update": dict(manifest.provenance)},
    )


def rollout_description(config: TrainConfig) -> dict[str, Any]:
    """The manifest's record of how the rollout-trained networks learnt."""
    roll = config.rollout
    return {
        "networks": list(config.rollout_networks),
        "one_step_first": [n for n in config.rollout_networks if n in ONE_STEP_FIRST],
        "epochs": roll.epochs,
        "lr": roll.lr,
        "finetune_lr": roll.finetune_lr,
        "lr_decay": "cosine",
        "batch": roll.batch,
        "steps": roll.steps,
        "stride": roll.stride,
        "own_repairs_ramp": roll.ramp,
        "loss": "mean over outage lengths 1, 5, 10, 30 of the mean squared velocity error of "
        "their first steps, each relative to the constrained stage's on the training data",
        "selection": "weights of the epoch with the lowest geometric mean over validation "
        "recordings of the mean vector RMSE over the paper protocol and outages 1, 5, 10, 30",
        "augmentation": None
        if roll.augmentation is None
        else {
            "copies": roll.copies,
            **{
                k: list(v) if isinstance(v, tuple) else v
                for k, v in asdict(roll.augmentation).items()
            },
        },
    }


def _host_record() -> dict[str, str]:
    """The machine's processor and the instruction set torch's kernels use on it. The same
    code, seed and torch make the same networks on one machine, but another processor's
    floating-point paths round differently, and a long training ends on other weights."""
    model = platform.processor() or platform.machine()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        names = [
            line.split(":", 1)[1].strip()
            for line in cpuinfo.read_text().splitlines()
            if line.startswith("model name")
        ]
        model = names[0] if names else model
    return {"cpu": model, "cpu_capability": torch.backends.cpu.get_cpu_capability()}


def _training_record(config: TrainConfig, windows: int) -> dict[str, Any]:
    """The manifest's ``training`` table: the data and settings the networks were trained with."""
    return {
        "data": "Snapir AUV (A-KIT), beams synthesised with Cohen & Klein eq. 3",
        "beam_model": {
            "scale": config.beam_model.scale,
            "bias": config.beam_model.bias,
            "noise_std": config.beam_model.noise_std,
        },
        "trajectories": list(config.trajectories),
        "validation": f"the last {config.validation_fraction:.0%} of each trajectory",
        "windows": windows,
        "epochs": config.epochs,
        "max_steps": config.max_steps,
        "optimiser": "Adam",
        "lr": config.lr,
        "lr_decay": {"every_epochs": config.lr_step_epochs, "gamma": config.lr_gamma},
        "batch": config.batch,
        "selection": "weights of the epoch with the lowest geometric mean over validation "
        "recordings of the estimated-beam RMSE (score)",
        "beam_sigma": "RMSE of the estimated beams against the true ones, all validation data",
        "pairs": "one model per network, told the pair; a random pair per window each epoch",
        "seeds": config.seeds,
        "rollout": rollout_description(config),
    }


def _split_recordings(
    config: TrainConfig, geometry: BeamGeometry
) -> tuple[list[Recording], list[Recording]]:
    """(training parts, validation parts) of the training recordings."""
    parts = [
        split(rec, config.validation_fraction)
        for rec in snapir_recordings(config.trajectories, geometry, config.beam_model, config.seed)
    ]
    return [head for head, _ in parts], [tail for _, tail in parts]


def train(config: TrainConfig, progress: TextIO = sys.stderr) -> Manifest:
    """Train, export and validate every network; write ``manifest.json`` with every stage's
    shadow priors; return it."""
    started = time.perf_counter()
    torch.set_num_threads(1)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    geometry = paper_geometry()
    train_recs, val_recs = _split_recordings(config, geometry)
    train_windows = windows(train_recs, config.history)
    norm = Normalisation.fit(train_windows.history, train_windows.current)
    previous = read_manifest(config.out) if config.update else None
    config.out.mkdir(parents=True, exist_ok=True)
    shapes = expected_shapes(config.history)

    def validate(stage: Estimator) -> tuple[float, dict[str, Any]]:
        return validate_stage(stage, val_recs, geometry, progress)

    def fit_network(name: str, label: str, fit_rng: np.random.Generator) -> FitResult:
        return fit_network_on(
            name,
            label,
            norm=norm,
            geometry=geometry,
            data=(train_recs, val_recs),
            config=config,
            rng=fit_rng,
            progress=progress,
        )

    def export_stage(
        name: str, net: torch.nn.Module, results: Sequence[FitResult]
    ) -> tuple[OnnxEstimator, StageEntry]:
        file = f"{name}.onnx"
        export(net, config.out / file, config.history)
        network = OnnxEstimator(name, 1.0, config.history, open_session(config.out / file))
        sigma, metrics = validate(network)
        return network, StageEntry(
            file=file,
            sha256=sha256_file(config.out / file),
            inputs=tuple(TensorSpec(n, tuple(shapes[n])) for n in INPUTS),
            outputs=(TensorSpec(OUTPUT, tuple(shapes[OUTPUT])),),
            normalisation=norm,
            beam_sigma=sigma,
            validation=metrics,
            details={
                "parameters": sum(p.numel() for p in net.parameters()),
                **(
                    {"best_epoch": results[0].best_epoch, "steps": results[0].steps}
                    if len(results) == 1
                    else {
                        "seeds": len(results),
                        "best_epoch": [r.best_epoch for r in results],
                        "steps": [r.steps for r in results],
                    }
                ),
                "train_time_s": round(sum(r.time_s for r in results), 1),
            },
            split=split_network(config.out / file),
        )

    constrained = ConstrainedEstimator(geometry, beam_sigma=1.0)
    networks: dict[str, OnnxEstimator] = {}
    stages: dict[str, StageEntry | ModelError] = {
        probe.name: StageEntry(*validate(probe))
        for probe in model_based_stages(geometry, config.history)
    }
    trained: dict[str, list[FitResult]] = {}
    for name in config.networks:
        result = fit_network(name, name, rng)
        networks[name], stages[name] = export_stage(name, result.net, [result])
        trained[name] = [result]
        for stage in one_network_stages(name, networks[name], geometry):
            sigma, metrics = validate(stage)
            stages[stage.name] = StageEntry(base=name, beam_sigma=sigma, validation=metrics)
    # The further seeds come after every network's first, which is then the same as
    # without them.
    for member in range(1, config.seeds):
        torch.manual_seed(int(np.random.SeedSequence([config.seed, member]).generate_state(1)[0]))
        member_rng = np.random.default_rng([config.seed, member])
        for name in config.networks:
            trained[name].append(fit_network(name, f"{name} seed {member}", member_rng))
    averaged: dict[str, OnnxEstimator] = {}
    if config.seeds > 1:
        for stage_name, name in SEED_AVERAGED_STAGES.items():
            if name in trained:
                results = trained[name]
                averaged[stage_name], stages[stage_name] = export_stage(
                    stage_name, SeedAverage([r.net for r in results]).eval(), results
                )
    kept: dict[str, StageEntry | ModelError] = {}
    if previous is not None:
        kept = {n: e for n, e in previous.stages.items() if n not in stages and n != BLEND_STAGE}
        networks = {**_load_kept(NETWORKS, kept, config.out, previous), **networks}
        if averaged:
            averaged = {**_load_kept(SEED_AVERAGED_STAGES, kept, config.out, previous), **averaged}
    if networks:
        stages |= _blend(
            constrained,
            averaged or networks,
            val_recs,
            geometry,
            validate=validate,
            progress=progress,
        )
    manifest = Manifest(
        history=config.history,
        pairs=PAIRS,
        geometry=ManifestGeometry(
            geometry.layout,
            geometry.beam_angle_deg,
            tuple(tuple(float(x) for x in row) for row in geometry.matrix),
        ),
        stages=kept | stages,
        training=_training_record(config, len(train_windows)),
        provenance={
            "seed": config.seed,
            "torch_version": torch.__version__,
            "onnx_opset": OPSET,
            "python": platform.python_version(),
            **_host_record(),
            "wall_time_s": round(time.perf_counter() - started, 1),
        },
    )
    if previous is not None:
        manifest = _updated(previous, manifest, config)
    write_manifest(config.out, manifest)
    tails = validation_tails(
        config.trajectories,
        geometry=geometry,
        model=config.beam_model,
        seed=config.seed,
        fraction=config.validation_fraction,
    )
    return write_age_priors(config.out, tails, progress)
