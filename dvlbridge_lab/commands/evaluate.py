"""``dvlbridge eval``: the repair stages' accuracy on held-out recordings.

By default the Snapir test trajectories 12 and 13, beams synthesised with the
paper's model; ``--velocity-csv`` evaluates on any ``DVL_trajectoryN.csv``
style recording instead, and ``--validation`` on the validation tails of
trajectories 1-11 (:mod:`dvlbridge_lab.evaluation.validation`), with
``--loro-models`` the kept leave-one-recording-out folds
(:mod:`dvlbridge_lab.evaluation.folds`). Reports the
paper's four metrics on the velocity norm plus the velocity-vector RMSE, for
each missing pair and their mean (paper protocol), the RMSEs under sustained
outages, and the calibration of the covariance the bridge would send. The
``chain`` estimator is the configured repair chain with its shadow scoring
(see :mod:`dvlbridge_lab.evaluation.chain`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dvlbridge import logs
from dvlbridge.config import RepairConfig
from dvlbridge.errors import ConfigError, ModelError
from dvlbridge.geometry import BeamGeometry, paper_geometry
from dvlbridge.repair.base import HISTORY, PAIRS, Array, Estimator, pair_label
from dvlbridge.repair.chain import (
    RepairChain,
    UnavailableStage,
    load_chain_stages,
    load_stages,
)
from dvlbridge.repair.registry import DEFAULT_ORDER, STAGE_NAMES
from dvlbridge.repair.shadow import ShadowSettings
from dvlbridge.snapir import TEST_TRAJECTORIES, BeamModel, velocity_csv
from dvlbridge_lab.evaluation.chain import CHAIN, chain_factory, evaluate_chain
from dvlbridge_lab.evaluation.folds import score_kept_folds
from dvlbridge_lab.evaluation.metrics import Metrics
from dvlbridge_lab.evaluation.protocols import StageReport, evaluate_stage, paper_protocol
from dvlbridge_lab.evaluation.uncertainty import LEVEL
from dvlbridge_lab.evaluation.validation import TailScores, markdown, summary, validate
from dvlbridge_lab.training.dataset import (
    INTERVALS,
    VALIDATION_FRACTION,
    Recording,
    recording,
    rotation,
    snapir_recordings,
)
from dvlbridge_lab.training.priors import validation_tails

#: The paper's three first, then every other stage.
DEFAULT_ESTIMATORS = (*DEFAULT_ORDER, *(n for n in STAGE_NAMES if n not in DEFAULT_ORDER), CHAIN)
#: The chain's shadow settings that ``--shadow`` can change.
SHADOW_KEYS = tuple(f.name for f in dataclasses.fields(ShadowSettings))
#: Seed of the synthesised test beams (independent of the training noise by construction).
DEFAULT_SEED = 2024


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--estimators",
        default=",".join(DEFAULT_ESTIMATORS),
        help=f"comma-separated stages (default: all, {', '.join(DEFAULT_ESTIMATORS)})",
    )
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument(
        "--velocity-csv",
        type=Path,
        action="append",
        help="evaluate on this recording (time, vx, vy, vz columns) instead of 12-13; repeatable",
    )
    parser.add_argument("--plot", type=Path, help="write PNG figures into this folder")
    parser.add_argument("--models", type=Path, help="models folder (default: the shipped one)")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help="seed of the beam noise")
    parser.add_argument(
        "--validation",
        action="store_true",
        help="evaluate on the validation tails of trajectories 1-11 (as recorded and resampled "
        "at 0.5 s and 2 s; beams as in training) instead of 12-13, each tail on its own, the "
        "chain warmed on the recording's first 80 %%",
    )
    parser.add_argument(
        "--loro-models",
        type=Path,
        help="with --validation: score again the folds that `dvlbridge train --loro FILE --chain "
        "--loro-models DIR` kept in DIR, each fold's default chain and its stages on its "
        "held-out trajectory, the chain's priors measured on the other trajectories' tails "
        "(--estimators and --chain-priors do not apply)",
    )
    parser.add_argument(
        "--intervals",
        type=_intervals,
        help="with --loro-models: the sampling intervals (s) the held-out trajectories are "
        f"scored at, comma-separated (default: {','.join(f'{i:g}' for i in INTERVALS)})",
    )
    parser.add_argument(
        "--whole",
        action="store_true",
        help="with --loro-models: score each held-out trajectory whole, the chain starting "
        "cold at its first sample as on a recording given with --velocity-csv, instead of its "
        "last 20 %% after the first 80 %%",
    )
    parser.add_argument(
        "--shadow",
        type=_shadow_setting,
        action="append",
        metavar="KEY=VALUE",
        help="a shadow-scoring setting of the `chain` estimator other than the shipped one, "
        f"repeatable; KEY one of {', '.join(SHADOW_KEYS)} (agitation_floor_m_s=none: no "
        "agitation scaling)",
    )
    parser.add_argument(
        "--chain-priors",
        choices=("loro", "none"),
        default="loro",
        help="with --validation: the chain's shadow priors per outage age, measured on the "
        "other trajectories' tails (loro, default), or none (the age-blind beam_sigma)",
    )
    parser.add_argument(
        "--tilt",
        type=_tilt,
        metavar="PITCH[,ROLL]",
        help="evaluate as a DVL mounted tilted by these angles (degrees) would measure: each "
        "evaluated recording's velocity is turned into the tilted frame before its beams are "
        "synthesised (with --loro-models the chain's priors stay measured on the recordings "
        "as recorded, as the shipped priors are)",
    )
    parser.add_argument(
        "--chain-order",
        default=",".join(RepairConfig().order),
        help="stages of the `chain` estimator, in order (default: the configured default, "
        f"{','.join(RepairConfig().order)})",
    )


def _shadow_setting(text: str) -> tuple[str, float | None]:
    key, sep, value = text.partition("=")
    if not sep or key not in SHADOW_KEYS:
        raise argparse.ArgumentTypeError(
            f"need KEY=VALUE, KEY one of {', '.join(SHADOW_KEYS)}; got {text!r}"
        )
    if key == "agitation_floor_m_s" and value == "none":
        return key, None
    try:
        number = float(value)
    except ValueError:
        number = math.nan
    if not number >= 0:
        raise argparse.ArgumentTypeError(f"{key} needs a number >= 0, got {value!r}")
    return key, number


def _tilt(text: str) -> Array:
    """``PITCH[,ROLL]`` in degrees: the mounting's rotation."""
    try:
        angles = [float(v) for v in text.split(",")]
    except ValueError:
        angles = []
    if not 1 <= len(angles) <= 2 or not all(abs(a) <= 90.0 for a in angles):
        raise argparse.ArgumentTypeError(
            f"expected PITCH[,ROLL] in degrees (at most 90), got {text!r}"
        )
    pitch, roll = (*angles, 0.0)[:2]
    return rotation(0.0, pitch, roll)


def _order(args: argparse.Namespace) -> list[str]:
    """The ``chain`` estimator's stages, in order."""
    return [n for n in args.chain_order.split(",") if n]


def _settings(args: argparse.Namespace) -> ShadowSettings:
    """The chain's shadow settings: the shipped ones with ``--shadow``'s changes."""
    return ShadowSettings(**dict(args.shadow or []))


#: Sampling intervals (s) a DVL's recording can have; outside them the time column is
#: probably not in seconds.
PLAUSIBLE_INTERVAL_S = (0.02, 10.0)


def _intervals(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(x) for x in text.split(","))
    except ValueError:
        values = ()
    if not values or not all(math.isfinite(v) and v > 0 for v in values):
        raise argparse.ArgumentTypeError(f"need positive intervals in seconds, got {text!r}")
    return values


def sampling_interval(time: np.ndarray[Any, Any], path: Path) -> float:
    """The recording's sampling interval: the median step of its time column."""
    steps = np.diff(time)
    if len(time) <= HISTORY or not np.all(np.isfinite(steps)) or not np.all(steps > 0):
        raise ValueError(f"{path}: the time column must increase, over more than {HISTORY} rows")
    return float(np.median(steps))


def time_warnings(time: np.ndarray[Any, Any], interval_s: float) -> list[str]:
    """What looks wrong in a recording's time column of median step ``interval_s``."""
    out = []
    lo, hi = PLAUSIBLE_INTERVAL_S
    if not lo <= interval_s <= hi:
        out.append(
            f"a sampling interval of {interval_s:.3g} s, outside the {lo}-{hi} s at which a DVL "
            "pings: is the time column in seconds?"
        )
    steps = np.diff(time)
    if n := int((steps > 2.0 * interval_s).sum()):
        out.append(
            f"{n} {'gap' if n == 1 else 'gaps'} longer than twice the sampling interval of "
            f"{interval_s:.3g} s (the longest {steps.max():.3g} s); the samples on either side "
            "are taken as consecutive"
        )
    return out


def _recordings(
    args: argparse.Namespace, geometry: BeamGeometry
) -> tuple[list[Recording], list[float]]:
    """The recordings and their sampling intervals (s)."""
    model = BeamModel()
    if not args.velocity_csv:
        recs = snapir_recordings(TEST_TRAJECTORIES, geometry, model, args.seed, args.tilt)
        return recs, [1.0] * len(recs)
    out, intervals = [], []
    for number, path in enumerate(args.velocity_csv):
        time, velocity = velocity_csv(path)
        if (bad := ~np.isfinite(velocity).all(axis=1)).any():
            raise ValueError(
                f"{path}: {int(bad.sum())} rows with a non-finite velocity (the first on line "
                f"{int(np.argmax(bad)) + 2}, after the header); every row needs the velocity "
                "it is scored on"
            )
        interval = sampling_interval(time, path)
        for text in time_warnings(time, interval):
            sys.stderr.write(f"warning: {path}: {text}\n")
        intervals.append(interval)
        if args.tilt is not None:
            velocity = velocity @ args.tilt
        out.append(recording(number, velocity, geometry, model, args.seed))
    return out, intervals


def _chain_factory(
    order: Sequence[str], models: Path | None, settings: ShadowSettings
) -> Callable[[], RepairChain]:
    """Fresh chains of the ``order`` stages (loaded once) with the manifest's shadow priors,
    each with its own shadow state."""
    return chain_factory(*load_chain_stages(order, models), settings)


def _available(stages: Sequence[Estimator | UnavailableStage]) -> list[Estimator]:
    for stage in stages:
        if isinstance(stage, UnavailableStage):
            sys.stderr.write(f"skipping {stage.name}: {stage.reason}\n")
    return [s for s in stages if not isinstance(s, UnavailableStage)]


def _validation(args: argparse.Namespace, names: Sequence[str]) -> int:
    """``--validation``: the chain and the single stages on every validation tail."""
    if args.loro_models is not None:
        try:
            scores = score_kept_folds(
                args.loro_models,
                paper_geometry(),
                intervals=args.intervals or INTERVALS,
                settings=_settings(args),
                order=_order(args),
                models=args.models,
                turn=args.tilt,
                fraction=1.0 if args.whole else VALIDATION_FRACTION,
                warn=lambda text: sys.stderr.write(f"warning: {text}\n"),
            )
        except (ConfigError, ModelError) as err:
            sys.stderr.write(f"{err}\n")
            return 2
        return _write_validation(args, scores)
    for given, flag in ((args.intervals is not None, "--intervals"), (args.whole, "--whole")):
        if given:
            sys.stderr.write(f"{flag} needs --loro-models\n")
            return 2
    singles = [n for n in names if n != CHAIN]
    if not singles:
        sys.stderr.write("--validation needs a single stage besides the chain to compare it with\n")
        return 2
    try:
        chain_stages = _available(load_stages(_order(args), args.models))
        stages = _available(load_stages(singles, args.models))
    except ConfigError as err:
        sys.stderr.write(f"{err}\n")
        return 2
    if not chain_stages or not stages:
        sys.stderr.write("--validation needs the chain and at least one single stage\n")
        return 1
    scores = validate(
        chain_stages,
        stages,
        validation_tails(turn=args.tilt),
        paper_geometry(),
        settings=_settings(args),
        priors=args.chain_priors,
    )
    return _write_validation(args, scores)


def _write_validation(args: argparse.Namespace, scores: Sequence[TailScores]) -> int:
    if args.json:
        out = {"tails": [s.as_json() for s in scores], "summary": summary(scores)}
        sys.stdout.write(json.dumps(out, indent=2) + "\n")
    else:
        sys.stdout.write(markdown(scores) + "\n")
    return 0


def _table(reports: dict[str, StageReport], durations: Sequence[str]) -> str:
    base = reports.get("average")
    head = f"{'estimator':<23}{'RMSE':>9}{'MAE':>9}{'R2':>8}{'VAF%':>8}{'vecRMSE':>9}{'vs avg':>8}"
    head += "".join(f"{'out' + d + 's':>9}" for d in durations) + f"{'calib':>7}"
    lines = [
        "paper protocol, mean over the six pairs (m/s); outage columns: RMSE during outages",
        head,
    ]
    for name, r in reports.items():
        m = r.mean
        # the RMSE's change relative to the average estimator's: negative is better
        change = (
            "-" if base is None or r is base else f"{(m.rmse / base.mean.rmse - 1) * 100:+.1f}%"
        )
        row = f"{name:<23}{m.rmse:>9.5f}{m.mae:>9.5f}{m.r2:>8.4f}{m.vaf:>8.2f}{m.vector_rmse:>9.5f}"
        row += f"{change:>8}" + "".join(_cell(r.outage[d], 9) for d in durations)
        lines.append(row + f"{r.calibration:>7.2f}")
    lines.append("")
    lines.append(
        "calibration, sqrt(mean(e^T Sigma^-1 e) / 3): 1 when the covariance tells the truth"
    )
    lines.append(
        f"{'estimator':<23}{'paper':>7}" + "".join(f"{'out' + d + 's':>9}" for d in durations)
    )
    for name, r in reports.items():
        cal = [r.outage_calibration[d] for d in durations]
        lines.append(
            f"{name:<23}{r.calibration:>7.2f}"
            + "".join("        -" if c is None else f"{c:>9.2f}" for c in cal)
        )
    lines.append("")
    lines.append(
        f"calibration, {LEVEL:.0%} interval over the what-ifs (paper samples, outages) drawn again"
    )
    lines.append(
        f"{'estimator':<23}{'paper':>11}" + "".join(f"{'out' + d + 's':>11}" for d in durations)
    )
    for name, r in reports.items():
        value = r.calibration_interval()
        lines.append(
            f"{name:<23}"
            + "".join(
                f"{'-':>11}" if (c := value[p]) is None else f"{c[0]:>6.2f}-{c[1]:<4.2f}"
                for p in ("paper", *durations)
            )
        )
    if CHAIN in reports:
        lines.append("")
        lines.append("the stages that answered the chain's repairs, share of them")
        answered = reports[CHAIN].answered_by
        for p in ("paper", *durations):
            shares = answered.get(p, {})
            parts = ", ".join(f"{name} {share:.0%}" for name, share in shares.items())
            lines.append(f"{'paper' if p == 'paper' else 'out' + p + 's':<9}{parts or '-'}")
    lines.append("")
    lines.append("RMSE per missing pair (beams numbered from 1)")
    labels = [pair_label(p) for p in PAIRS]
    lines.append(f"{'estimator':<23}" + "".join(f"{label:>9}" for label in labels))
    for name, r in reports.items():
        lines.append(f"{name:<23}" + "".join(f"{r.pairs[k].rmse:>9.5f}" for k in labels))
    return "\n".join(lines)


def _cell(metrics: Metrics | None, width: int) -> str:
    """An outage RMSE, or ``-`` when no outage that long fits in the recordings."""
    return f"{'-':>{width}}" if metrics is None else f"{metrics.rmse:>{width}.5f}"


def _plot(
    directory: Path,
    stages: Sequence[Estimator],
    recordings: Sequence[Recording],
    geometry: BeamGeometry,
) -> list[Path]:
    try:
        import matplotlib  # noqa: PLC0415 -- optional, in the train extra

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt  # noqa: PLC0415
    except ImportError as err:
        raise RuntimeError(
            f"--plot needs matplotlib (pip install 'dvlbridge[train]'): {err}"
        ) from err
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    errors: dict[str, list[Any]] = {s.name: [] for s in stages}
    for rec in recordings:
        fig, axes = plt.subplots(3, 2, figsize=(12, 9), sharex=True)
        for ax, pair in zip(axes.ravel(), PAIRS, strict=True):
            first = True
            for stage in stages:
                rep = paper_protocol(stage, [rec], geometry, pair)
                if first:
                    ax.plot(np.linalg.norm(rep.truth, axis=1), "k", lw=1.5, label="truth")
                    first = False
                speed = np.linalg.norm(rep.velocity, axis=1)
                ax.plot(speed, lw=0.8, label=stage.name)
                errors[stage.name].append(speed - np.linalg.norm(rep.truth, axis=1))
            ax.set_title(f"beams {pair_label(pair)} missing")
            ax.set_ylabel("|v| (m/s)")
        axes[-1, 0].set_xlabel("sample (1 Hz)")
        axes[-1, 1].set_xlabel("sample (1 Hz)")
        axes[0, 0].legend(fontsize=7)
        fig.suptitle(f"recording {rec.number}: velocity norm, truth and repaired")
        fig.tight_layout()
        path = directory / f"speed_{rec.number}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    fig, ax = plt.subplots(figsize=(8, 5))
    for name, parts in errors.items():
        values = np.concatenate(parts)
        ax.hist(values, bins=80, histtype="step", label=name, range=(-0.2, 0.2))
    ax.set_xlabel("|v_hat| - |v| (m/s), all pairs")
    ax.set_ylabel("count")
    ax.set_title("velocity-norm error of the repaired frames")
    ax.legend()
    fig.tight_layout()
    path = directory / "errors.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    written.append(path)
    return written


def run(args: argparse.Namespace) -> int:
    logs.configure("auto", "warning")  # stderr: stdout carries the result
    try:
        _settings(args)
    except ValueError as err:
        sys.stderr.write(f"--shadow: {err}\n")
        return 2
    names = [n for n in args.estimators.split(",") if n]
    if args.validation:
        return _validation(args, names)
    try:
        loaded = (
            load_stages([n for n in names if n != CHAIN], args.models) if names != [CHAIN] else []
        )
        make_chain = (
            _chain_factory(_order(args), args.models, _settings(args)) if CHAIN in names else None
        )
    except ConfigError as err:
        sys.stderr.write(f"{err}\n")
        return 2
    geometry = paper_geometry()
    try:
        recordings, intervals = _recordings(args, geometry)
    except (OSError, ValueError) as err:
        sys.stderr.write(f"cannot read the recording: {err}\n")
        return 1
    stages = _available(loaded)
    if not stages and make_chain is None:
        sys.stderr.write("no estimator could be loaded\n")
        return 1
    reports = {s.name: evaluate_stage(s, recordings, geometry, intervals=intervals) for s in stages}
    if make_chain is not None:
        reports[CHAIN] = evaluate_chain(make_chain, recordings, geometry, intervals=intervals)
    if args.json:
        out = {
            "estimators": {
                name: r.as_json()
                | {"calibration_interval": r.interval_json(), "answered_by": r.answers_json()}
                for name, r in reports.items()
            }
        }
        sys.stdout.write(json.dumps(out, indent=2) + "\n")
    else:
        durations = list(next(iter(reports.values())).outage)
        sys.stdout.write(_table(reports, durations) + "\n")
    if args.plot is not None:
        try:
            written = _plot(args.plot, stages, recordings, geometry)
        except RuntimeError as err:
            sys.stderr.write(f"{err}\n")
            return 1
        sys.stderr.write("wrote " + ", ".join(str(p) for p in written) + "\n")
    return 0
