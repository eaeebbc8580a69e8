"""``dvlbridge train``: train the repair networks, export ONNX and the manifest.

Needs the ``train`` extra (PyTorch), imported only here, when the command runs.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from dvlbridge import logs
from dvlbridge.errors import ModelError
from dvlbridge.repair.manifest import read_manifest
from dvlbridge.repair.registry import NETWORKS as TRAINED_NETWORKS
from dvlbridge.resources import models_dir
from dvlbridge.snapir import TRAIN_TRAJECTORIES

if TYPE_CHECKING:
    from dvlbridge_lab.training.rollout import RolloutConfig
    from dvlbridge_lab.training.trainer import TrainConfig


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out", type=Path, default=None, help="output folder (default: the shipped models/)"
    )
    parser.add_argument("--epochs", type=int, default=100, help="epochs (default 100)")
    parser.add_argument(
        "--max-steps", type=int, default=None, help="stop each network after this many steps"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of data noise and weights")
    parser.add_argument(
        "--seeds",
        type=int,
        default=3,
        help="also train each network from this many seeds in all and average them, for the "
        "blend (default 3; 1: no seed-averaged networks)",
    )
    parser.add_argument(
        "--trajectories",
        default="1-11",
        help="Snapir trajectories to train and validate on, e.g. 1-11 or 1,2 (default 1-11)",
    )
    parser.add_argument(
        "--networks",
        default=",".join(TRAINED_NETWORKS),
        help=f"comma-separated networks to train (default: all, {','.join(TRAINED_NETWORKS)})",
    )
    parser.add_argument(
        "--rollout-networks",
        default=None,
        help="comma-separated networks to train on rollouts, their own repairs feeding the "
        "history, instead of one step at a time; MissBeamNet and LiBeamsNet are trained one "
        "step at a time first and fine-tuned on the rollouts (default: outagenet; '' for none)",
    )
    parser.add_argument(
        "--rollout-epochs",
        type=int,
        default=None,
        help="epochs of rollout training (default: as shipped)",
    )
    parser.add_argument(
        "--loro",
        type=Path,
        default=None,
        help="instead of training the models to ship, validate leave-one-recording-out: train "
        "without each recording in turn, score every stage on it, write the scores (JSON) here",
    )
    parser.add_argument(
        "--chain",
        action="store_true",
        help="with --loro: also score the default chain, shadow scoring and all, on each "
        "held-out trajectory's validation tails, its networks the fold's",
    )
    parser.add_argument(
        "--loro-models",
        type=Path,
        default=None,
        help="with --loro --chain: keep each fold's networks (ONNX) here, in without-N/ with "
        "fold.json, for `dvlbridge eval --validation --loro-models DIR`",
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="with --loro: folds trained at once, each in its own process (default 1)",
    )
    parser.add_argument(
        "--update",
        action="store_true",
        help="train only --networks and update their entries and the blend in the manifest "
        "already in --out; the other stages stay as trained there",
    )
    parser.add_argument(
        "--priors-only",
        action="store_true",
        help="train nothing: validate the model-based stages, measure the shadow priors (each "
        "stage's validation beam RMSE per outage age) of the models already in --out, and "
        "store both in its manifest; needs no PyTorch",
    )
    parser.add_argument(
        "--no-augmentation",
        action="store_true",
        help="train on rollouts of the recordings as they are: no resampled, scaled, rotated "
        "or noisier copies",
    )


def _trajectories(text: str) -> tuple[int, ...]:
    out: list[int] = []
    for part in text.split(","):
        first, _, last = part.partition("-")
        out.extend(range(int(first), int(last or first) + 1))
    return tuple(out)


def run(args: argparse.Namespace) -> int:
    if args.priors_only:
        return _priors_only(args)
    try:
        from dvlbridge_lab.training.rollout import RolloutConfig  # noqa: PLC0415
        from dvlbridge_lab.training.trainer import (  # noqa: PLC0415
            NETWORKS,
            ROLLOUT_NETWORKS,
            TrainConfig,
            train,
        )
    except ImportError as err:
        sys.stderr.write(
            f"dvlbridge train needs the 'train' extra (pip install 'dvlbridge[train]'): {err}\n"
        )
        return 2
    networks = tuple(n for n in args.networks.split(",") if n)
    rollout_networks = (
        ROLLOUT_NETWORKS
        if args.rollout_networks is None
        else tuple(n for n in args.rollout_networks.split(",") if n)
    )
    unknown = [n for n in (*networks, *rollout_networks) if n not in NETWORKS]
    if unknown or not networks:
        sys.stderr.write(f"unknown networks {unknown}; choose from {', '.join(NETWORKS)}\n")
        return 2
    if (
        args.epochs < 1
        or args.seeds < 1
        or any(v is not None and v < 1 for v in (args.max_steps, args.rollout_epochs))
    ):
        sys.stderr.write("--epochs, --seeds, --max-steps and --rollout-epochs must be positive\n")
        return 2
    trajectories = _checked_trajectories(args.trajectories)
    if trajectories is None:
        return 2
    out = models_dir() if args.out is None else args.out
    config = TrainConfig(
        out=out,
        epochs=args.epochs,
        max_steps=args.max_steps,
        seed=args.seed,
        seeds=args.seeds,
        networks=networks,
        trajectories=trajectories,
        rollout=_rollout_config(RolloutConfig(), args),
        rollout_networks=rollout_networks,
        update=args.update,
    )
    if args.loro is not None:
        return _leave_one_out(
            config, args.loro, chain=args.chain, jobs=args.jobs, keep=args.loro_models
        )
    if args.update:
        try:
            read_manifest(out)
        except ModelError as err:
            sys.stderr.write(f"--update needs the manifest of an earlier run in {out}: {err}\n")
            return 2
    manifest = train(config)
    summary = {
        name: {"beam_sigma": round(entry.beam_sigma, 6), **entry.validation["mean"]}
        for name in manifest.stages
        for entry in (manifest.stage(name),)
    }
    sys.stderr.write(
        f"wrote {out} in {manifest.provenance.get('update', manifest.provenance)['wall_time_s']} "
        "s; validation (mean over pairs):\n" + json.dumps(summary, indent=2) + "\n"
    )
    return 0


def _checked_trajectories(text: str) -> tuple[int, ...] | None:
    """The ``--trajectories`` (``None``, said on stderr, when invalid)."""
    try:
        trajectories = _trajectories(text)
    except ValueError:
        sys.stderr.write(f"--trajectories: cannot read {text!r}\n")
        return None
    if not trajectories or not set(trajectories) <= set(TRAIN_TRAJECTORIES):
        sys.stderr.write("--trajectories must be within the training trajectories 1-11\n")
        return None
    return trajectories


def _priors_only(args: argparse.Namespace) -> int:
    from dvlbridge.geometry import paper_geometry  # noqa: PLC0415
    from dvlbridge_lab.training.model_based import write_model_based  # noqa: PLC0415
    from dvlbridge_lab.training.priors import validation_tails, write_age_priors  # noqa: PLC0415

    trajectories = _checked_trajectories(args.trajectories)
    if trajectories is None:
        return 2
    out = models_dir() if args.out is None else args.out
    try:
        read_manifest(out)
    except ModelError as err:
        sys.stderr.write(f"--priors-only needs the manifest of a training run in {out}: {err}\n")
        return 2
    tails = validation_tails(trajectories, seed=args.seed)
    recorded = [t.tail for t in tails if t.variant == "1s"]  # the training's validation data
    write_model_based(out, recorded, paper_geometry())
    write_age_priors(out, tails)
    sys.stderr.write(f"wrote the model-based stages' entries and the shadow priors into {out}\n")
    return 0


def _rollout_config(default: RolloutConfig, args: argparse.Namespace) -> RolloutConfig:
    out = default if args.rollout_epochs is None else replace(default, epochs=args.rollout_epochs)
    return replace(out, augmentation=None) if args.no_augmentation else out


def _leave_one_out(
    config: TrainConfig, path: Path, *, chain: bool, jobs: int, keep: Path | None
) -> int:
    from dvlbridge_lab.training.loro import leave_one_out  # noqa: PLC0415 (needs torch)

    if len(config.trajectories) < 3:
        sys.stderr.write("--loro needs at least three trajectories\n")
        return 2
    if jobs < 1:
        sys.stderr.write("--jobs must be at least 1\n")
        return 2
    logs.configure("auto", "warning")  # the chain's own log: warnings only, on stderr
    result = leave_one_out(config, chain=chain, jobs=jobs, keep=keep)
    path.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    shown = {"relative_to_constrained": result["relative_to_constrained"]}
    if chain:
        shown["chain_within_1.05"] = {k: v["within"] for k, v in result["chain_summary"].items()}
    sys.stderr.write(
        f"wrote {path}; vector RMSE relative to constrained, mean over held-out recordings:\n"
        + json.dumps(shown, indent=1)
        + "\n"
    )
    return 0
