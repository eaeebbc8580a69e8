"""A few steps of training export models that the runtime then loads and runs."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dvlbridge.cli import main
from dvlbridge.errors import ModelError
from dvlbridge.geometry import paper_geometry
from dvlbridge.repair.base import PAIRS, RepairRequest
from dvlbridge.repair.chain import InlineStageRunner, RepairResult, build_chain
from dvlbridge.repair.manifest import (
    Manifest,
    Normalisation,
    StageEntry,
    read_manifest,
    sha256_file,
    write_manifest,
)
from dvlbridge.repair.registry import DEFAULT_ORDER, NETWORKS
from dvlbridge.repair.registry import SEED_AVERAGED as SEED_AVERAGED_STAGES
from dvlbridge.repair.shadow import AGITATION, BUCKET_LABELS, ShadowSettings
from dvlbridge.snapir import BeamModel
from dvlbridge_lab.evaluation.protocols import evaluate_stage
from dvlbridge_lab.training.dataset import VALIDATION_FRACTION, snapir_recordings, split
from dvlbridge_lab.training.model_based import model_based_stages, write_model_based

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")


def _smoke(out: Path, *extra: str) -> int:
    base = ["train", "--epochs", "1", "--max-steps", "3", "--trajectories", "1,2"]
    return main([*base, "--out", str(out), *extra])


def test_smoke_training_exports_loadable_models(tmp_path: Path) -> None:
    out = tmp_path / "models"
    assert _smoke(out, "--seeds", "2") == 0
    manifest = read_manifest(out)
    assert manifest.training["trajectories"] == [1, 2]
    assert manifest.history == 3
    # the host is recorded: another processor's rounding makes other networks
    assert manifest.provenance["cpu"]
    assert manifest.provenance["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    for name in NETWORKS:
        entry = manifest.stage(name)
        assert entry.details["steps"] == 3
        assert entry.file is not None and entry.sha256 == sha256_file(out / entry.file)
        assert [i.name for i in entry.inputs] == ["history", "current", "pair"]
        assert entry.beam_sigma > 0
        assert set(entry.validation["mean"]) == {"rmse", "mae", "r2", "vaf", "vector_rmse"}
    for name in SEED_AVERAGED_STAGES:
        entry = manifest.stage(name)
        assert entry.details["seeds"] == 2
        assert entry.details["steps"] == [3, 3]
        assert entry.file is not None and entry.sha256 == sha256_file(out / entry.file)
        single = manifest.stage(name.removesuffix("_seeds"))
        assert entry.details["parameters"] == 2 * single.details["parameters"]
    assert set(manifest.stage("blend").members) <= set(SEED_AVERAGED_STAGES)
    for name in ("average", "constrained"):
        assert manifest.stage(name).beam_sigma > 0
    for name in ("missbeamnet_projected", "missbeamnet_damped"):  # derived from MissBeamNet
        entry = manifest.stage(name)
        assert entry.base == "missbeamnet" and entry.file is None and entry.beam_sigma > 0
    # every stage has its shadow priors, one validation beam RMSE per outage-age bucket
    assert manifest.shadow_priors().pooled.keys() == manifest.stages.keys()
    assert read_manifest(out) == manifest  # the writer and the parser agree
    # MissBeamNet's LSTM is cut out to run ahead; LiBeamsNet's history part is not worth it
    split = manifest.stage("missbeamnet").split
    assert split is not None and manifest.stage("libeamsnet").split is None
    for part in (split.history_part, split.rest):
        assert part.sha256 == sha256_file(out / part.file)

    chain = build_chain(
        [*NETWORKS, *SEED_AVERAGED_STAGES, "missbeamnet_damped"],
        1.0,  # loading is under test, not speed: a generous budget on a busy machine
        InlineStageRunner(),
        out,
    )
    assert chain.unavailable == ()
    request = RepairRequest(
        history=np.tile([0.5, 0.4, -0.3, -0.2], (3, 1)),
        beams=np.array([0.5, np.nan, np.nan, -0.2]),
        missing=(1, 2),
    )
    result = chain.repair(request)
    assert isinstance(result, RepairResult)
    assert result.stage == "missbeamnet"
    assert result.beam_sigma == manifest.stage("missbeamnet").beam_sigma
    assert np.all(np.isfinite(result.beams))


def test_further_seeds_leave_the_first_network_as_it_was(tmp_path: Path) -> None:
    """Every network's first seed trains before any further one: the single networks do not
    depend on --seeds, and one seed makes no seed-averaged stage."""
    assert _smoke(tmp_path / "one", "--seeds", "1", "--networks", "libeamsnet") == 0
    assert _smoke(tmp_path / "two", "--seeds", "2", "--networks", "libeamsnet") == 0
    one, two = read_manifest(tmp_path / "one"), read_manifest(tmp_path / "two")
    assert one.stage("libeamsnet").sha256 == two.stage("libeamsnet").sha256
    assert "libeamsnet_seeds" not in one.stages
    assert "libeamsnet_seeds" in two.stages
    assert one.training["seeds"] == 1


def test_training_builds_every_network_the_chain_loads() -> None:
    from dvlbridge_lab.training.trainer import NETWORKS as BUILDERS  # noqa: PLC0415 (needs torch)

    assert tuple(BUILDERS) == NETWORKS


def test_bad_arguments_are_refused(tmp_path: Path) -> None:
    assert main(["train", "--seeds", "0", "--out", str(tmp_path)]) == 2
    assert main(["train", "--networks", "nonsense", "--out", str(tmp_path)]) == 2
    assert main(["train", "--trajectories", "12,13", "--out", str(tmp_path)]) == 2
    assert not any(tmp_path.iterdir())


def test_seed_average_is_the_mean_of_its_members() -> None:
    from dvlbridge_lab.training.networks import SeedAverage, libeamsnet  # noqa: PLC0415

    norm = Normalisation(beam_mean=(0.5, 0.4, -0.3, -0.2), beam_std=0.3, step_std=0.02)
    torch.manual_seed(1)
    members = [libeamsnet(norm, 3).eval() for _ in range(3)]
    history = torch.randn(5, 3, 4) * 0.3
    current = torch.randn(5, 4) * 0.3
    pair = torch.nn.functional.one_hot(torch.arange(5) % 6, 6).float()
    with torch.no_grad():
        outputs = [m(history, current, pair) for m in members]
        mean = SeedAverage(members).eval()(history, current, pair)
    assert not torch.allclose(outputs[0], outputs[1])
    assert torch.allclose(mean, sum(outputs) / 3, atol=1e-6)


def test_a_paper_network_on_rollouts_is_trained_one_step_first_then_fine_tuned(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A paper network in --rollout-networks learns one step at a time first; the rollouts
    then continue those very weights, at the fine-tuning rate. OutageNet, whose untrained
    weights are an estimator already, starts its rollouts untrained, at its own rate."""
    from dvlbridge_lab.training import rollout, trainer  # noqa: PLC0415 (needs torch)

    one_step, rollouts = [], []
    fit, fit_rollout = trainer.fit, rollout.fit_rollout

    def spy_fit(*args: Any, **kwargs: Any) -> Any:
        done = fit(*args, **kwargs)
        one_step.append(done.net)
        return done

    def spy_rollout(label: str, net: Any, **kwargs: Any) -> Any:
        rollouts.append((label, net, kwargs["config"].lr))
        return fit_rollout(label, net, **kwargs)

    monkeypatch.setattr(trainer, "fit", spy_fit)
    monkeypatch.setattr(trainer, "fit_rollout", spy_rollout)
    networks = "libeamsnet,outagenet"
    extra = ("--seeds", "1", "--networks", networks, "--rollout-networks", networks)
    assert _smoke(tmp_path / "models", *extra, "--rollout-epochs", "1") == 0
    manifest = read_manifest(tmp_path / "models")
    assert manifest.stage("libeamsnet").details["steps"] == 3 + 3
    assert manifest.stage("outagenet").details["steps"] == 3
    (libeamsnet, outagenet) = rollouts
    roll = rollout.RolloutConfig()
    assert libeamsnet[0].startswith("libeamsnet") and libeamsnet[1] is one_step[0]
    assert libeamsnet[2] == roll.finetune_lr != roll.lr
    assert outagenet[0].startswith("outagenet") and outagenet[2] == roll.lr
    assert len(one_step) == 1  # OutageNet had no one-step training
    record = manifest.training["rollout"]
    assert record["one_step_first"] == ["libeamsnet"]
    assert record["finetune_lr"] == roll.finetune_lr


def test_update_trains_only_the_named_networks_and_keeps_the_others(tmp_path: Path) -> None:
    out = tmp_path / "models"
    assert main(["train", "--update", "--out", str(out)]) == 2  # nothing to update yet
    assert _smoke(out, "--seeds", "1", "--networks", "libeamsnet") == 0
    before = read_manifest(out)
    assert _smoke(out, "--seeds", "1", "--networks", "outagenet", "--update") == 0
    after = read_manifest(out)
    assert after.stage("libeamsnet") == before.stage("libeamsnet")
    assert after.stage("outagenet").details["steps"] == 3
    assert after.training["updated_networks"] == ["outagenet"]
    assert "update" in after.provenance
    chain = build_chain(["libeamsnet", "outagenet"], 1.0, InlineStageRunner(), out)
    assert chain.unavailable == ()


def test_validating_the_model_based_stages_again_keeps_their_shadow_priors(tmp_path: Path) -> None:
    ages = dict.fromkeys(BUCKET_LABELS, 0.1)
    tables = {
        "age_beam_rmse": ages,
        "age_beam_rmse_by_interval": {"1": ages},
        "age_scaled_rmse": dict.fromkeys(BUCKET_LABELS, 2.0),
        "age_scaled_rmse_by_interval": {"1": dict.fromkeys(BUCKET_LABELS, 3.0)},
    }
    old = StageEntry(beam_sigma=0.1, **tables)  # type: ignore[arg-type]
    stages: dict[str, StageEntry | ModelError] = {"constrained": old}
    write_manifest(tmp_path, Manifest(history=3, pairs=PAIRS, geometry=None, stages=stages))
    geometry = paper_geometry()
    _, validation = split(snapir_recordings([1], geometry, BeamModel(), 0)[0], VALIDATION_FRACTION)
    entry = write_model_based(tmp_path, [validation], geometry).stage("constrained")
    assert entry.beam_sigma != old.beam_sigma  # validated again
    for key, table in tables.items():
        assert getattr(entry, key) == table


def test_priors_only_validates_the_model_based_stages_and_changes_nothing_else(
    tmp_path: Path,
) -> None:
    """Each model-based stage (those added since, ``level`` and ``level_damped``, included) gets
    the entry training would write, from the training's validation data; the priors are
    measured too."""
    entries = {
        name: StageEntry(beam_sigma=0.1, validation={"beam_rmse": 0.1})
        for name in ("constrained", "average")
    }
    stages: dict[str, StageEntry | ModelError] = dict(entries)
    before = Manifest(history=3, pairs=PAIRS, geometry=None, stages=stages)
    write_manifest(tmp_path, before)
    assert main(["train", "--priors-only", "--out", str(tmp_path / "absent")]) == 2
    assert main(["train", "--priors-only", "--trajectories", "1", "--out", str(tmp_path)]) == 0
    after = read_manifest(tmp_path)
    assert set(after.stages) == {"constrained", "average", "level", "level_damped"}
    geometry = paper_geometry()
    _, validation = split(snapir_recordings([1], geometry, BeamModel(), 0)[0], VALIDATION_FRACTION)
    for stage in model_based_stages(geometry):
        entry = after.stage(stage.name)
        expected = evaluate_stage(stage, [validation], geometry).beam_rmse
        assert entry.beam_sigma == expected == entry.validation["beam_rmse"]
        assert set(entry.age_beam_rmse) == set(entry.age_scaled_rmse) == set(BUCKET_LABELS)
    unscaled = replace(after, stages=stages, training={}, agitation_floor_m_s=None, agitation=None)
    assert unscaled == before
    assert {"age_beam_rmse", "age_scaled_rmse"} <= set(after.training)
    assert after.agitation_floor_m_s == ShadowSettings().agitation_floor_m_s
    assert after.agitation == AGITATION
    priors = after.shadow_priors()
    constrained = priors.pooled["constrained"]
    assert len(constrained) == len(BUCKET_LABELS)
    assert constrained[-1] > constrained[0]  # it drifts in long outages
    # per sampling interval too; at 2 s no sample is 1 s old: that bucket is the pooled one's
    assert set(priors.by_interval) == {0.5, 1.0, 2.0}
    assert priors.by_interval[1.0]["constrained"] != constrained
    assert priors.by_interval[2.0]["constrained"][0] == constrained[0]
    assert priors.by_interval[2.0]["constrained"][1] != constrained[1]
    assert set(priors.scaled_by_interval) == {0.5, 1.0, 2.0}
    assert priors.scaled["constrained"] != constrained  # per unit of agitation
    assert priors.floor_m_s == after.agitation_floor_m_s
    assert priors.agitation == AGITATION


def test_leave_one_out_scores_the_chain_on_every_held_out_trajectory(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    """Two folds at once, each in its own process: every stage and the chain scored on
    each held-out trajectory, the chain with that fold's network; the chain's debug log
    stays out of the output, in the workers too. The kept folds, scored again by
    ``dvlbridge eval --validation --loro-models``, give the run's own scores, and other
    sampling intervals too."""
    out, kept = tmp_path / "loro.json", tmp_path / "folds"
    argv = ["train", "--loro", str(out), "--chain", "--jobs", "2", "--networks", "libeamsnet"]
    argv += ["--loro-models", str(kept)]
    assert main([*argv, "--epochs", "1", "--max-steps", "2", "--trajectories", "1,2,3"]) == 0
    kept_files = sorted(p.name for p in (kept / "without-2").iterdir())
    assert kept_files == ["fold.json", "libeamsnet.onnx"]
    result = json.loads(out.read_text())
    assert list(result["folds"]) == ["1", "2", "3"]
    for number, fold in result["folds"].items():
        assert {"constrained", "average", "libeamsnet", "chain"} <= fold.keys()
        chain = fold["chain"]
        assert chain["order"] == list(DEFAULT_ORDER)
        assert "libeamsnet" not in chain["shipped"] and "missbeamnet" in chain["shipped"]
        assert [t["trajectory"] for t in chain["tails"]] == [int(number)] * 3
        assert all(r is not None and r > 0 for v in chain["ratio"].values() for r in v.values())
    printed = capfd.readouterr()
    assert "velocity.sent" not in printed.out + printed.err
    summary = result["chain_summary"]["1s"]
    assert summary["recordings"]["paper"] == 3
    assert set(summary["mean_vector_rmse"]) == {"chain", *chain["order"]}
    rescore = ["eval", "--validation", "--loro-models", str(kept), "--json"]
    assert main([*rescore, "--intervals", "2,1.5"]) == 0  # the shortest tails, to keep it quick
    printed = capfd.readouterr()
    again = json.loads(printed.out)
    warned = "without-3: missbeamnet from the shipped models, not trained without "
    warned += "trajectory 3"
    assert warned in printed.err
    run = [t for fold in result["folds"].values() for t in fold["chain"]["tails"]]
    scored = [t for t in again["tails"] if t["variant"] == "2s"]
    assert scored == [t for t in run if t["variant"] == "2s"]
    odd = [t for t in again["tails"] if t["variant"] == "1.5s"]
    assert [t["trajectory"] for t in odd] == [1, 2, 3]
    assert all(r is not None and r > 0 for t in odd for r in t["ratio"].values())


def test_leave_one_out_scores_the_damped_network_with_each_folds_network(tmp_path: Path) -> None:
    """``missbeamnet_damped`` is MissBeamNet's step on ``level_damped``: each fold scores it
    with its own MissBeamNet, on the whole held-out recording at every interval, and it is
    among the stages relative to ``constrained``."""
    out = tmp_path / "loro.json"
    argv = ["train", "--loro", str(out), "--jobs", "2", "--networks", "missbeamnet"]
    assert main([*argv, "--epochs", "1", "--max-steps", "2", "--trajectories", "1,2,3"]) == 0
    result = json.loads(out.read_text())
    for fold in result["folds"].values():
        scores = fold["missbeamnet_damped"]
        assert set(scores) == {"1s", "0.5s", "2s"}
        assert all(v > 0 for by in scores.values() for v in by.values())
        assert scores != fold["missbeamnet"] and scores != fold["level_damped"]
    assert "missbeamnet_damped" in result["relative_to_constrained"]


def test_leave_one_out_refuses_no_jobs(tmp_path: Path) -> None:
    argv = ["train", "--loro", str(tmp_path / "loro.json"), "--jobs", "0"]
    assert main([*argv, "--trajectories", "1,2,3"]) == 2
