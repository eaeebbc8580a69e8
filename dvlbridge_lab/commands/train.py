"""``dvlbridge train``: train the repair networks, export ONNX and the manifest.

Needs the ``train`` extra (PyTorch), imported only here, when the command runs.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dvlbridge.repair.registry import NETWORKS as TRAINED_NETWORKS
from dvlbridge.resources import models_dir
from dvlbridge.snapir import TRAIN_TRAJECTORIES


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


def _trajectories(text: str) -> tuple[int, ...]:
    out: list[int] = []
    for part in text.split(","):
        first, _, last = part.partition("-")
        out.extend(range(int(first), int(last or first) + 1))
    return tuple(out)


def run(args: argparse.Namespace) -> int:
    try:
        from dvlbridge_lab.training.trainer import NETWORKS, TrainConfig, train  # noqa: PLC0415
    except ImportError as err:
        sys.stderr.write(
            f"dvlbridge train needs the 'train' extra (pip install 'dvlbridge[train]'): {err}\n"
        )
        return 2
    networks = tuple(n for n in args.networks.split(",") if n)
    unknown = [n for n in networks if n not in NETWORKS]
    if unknown or not networks:
        sys.stderr.write(f"unknown networks {unknown}; choose from {', '.join(NETWORKS)}\n")
        return 2
    if args.epochs < 1 or args.seeds < 1 or (args.max_steps is not None and args.max_steps < 1):
        sys.stderr.write("--epochs, --seeds and --max-steps must be positive\n")
        return 2
    try:
        trajectories = _trajectories(args.trajectories)
    except ValueError:
        sys.stderr.write(f"--trajectories: cannot read {args.trajectories!r}\n")
        return 2
    if not trajectories or not set(trajectories) <= set(TRAIN_TRAJECTORIES):
        sys.stderr.write("--trajectories must be within the training trajectories 1-11\n")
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
    )
    manifest = train(config)
    summary = {
        name: {"beam_sigma": round(entry.beam_sigma, 6), **entry.validation["mean"]}
        for name in manifest.stages
        for entry in (manifest.stage(name),)
    }
    sys.stderr.write(
        f"wrote {out} in {manifest.provenance['wall_time_s']} s; validation (mean over pairs):\n"
        + json.dumps(summary, indent=2)
        + "\n"
    )
    return 0
