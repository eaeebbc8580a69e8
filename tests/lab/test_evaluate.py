"""``dvlbridge eval``: the JSON shape, on a short recording."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from dvlbridge.cli import main
from dvlbridge.errors import ModelError
from dvlbridge.geometry import paper_geometry
from dvlbridge.repair.base import Array, Estimator, RepairRequest
from dvlbridge.repair.registry import REGISTRY, STAGE_NAMES, Kind
from dvlbridge.repair.shadow import AGITATION, ShadowPriors, ShadowSettings
from dvlbridge.repair.stages.average import AverageEstimator
from dvlbridge.repair.stages.constrained import (
    ConstrainedEstimator,
    DampedNetworkEstimator,
    LevelEstimator,
    ProjectedEstimator,
)
from dvlbridge.resources import models_dir
from dvlbridge.snapir import BeamModel, velocity_csv
from dvlbridge_lab.commands.evaluate import time_warnings
from dvlbridge_lab.evaluation.chain import CHAIN, chain_factory, evaluate_chain
from dvlbridge_lab.evaluation.folds import (
    FOLD_FILE,
    Fold,
    fold_stages,
    kept_folds,
    learned,
    score_fold,
)
from dvlbridge_lab.evaluation.protocols import (
    evaluate_stage,
    heave_means,
    outage_protocol,
    paper_protocol,
)
from dvlbridge_lab.evaluation.validation import (
    calibration,
    held_out,
    loro_priors,
    markdown,
    stage_reports,
    summary,
    validate,
    vector_rmse,
)
from dvlbridge_lab.training.dataset import recording, rotation
from dvlbridge_lab.training.model_based import model_based_stages
from dvlbridge_lab.training.priors import (
    Tail,
    age_priors,
    shadow_priors,
    tail_errors,
    validation_tails,
)

PAIRS = {"1,2", "1,3", "1,4", "2,3", "2,4", "3,4"}
METRICS = {"rmse", "mae", "r2", "vaf", "vector_rmse"}


def write_recording(tmp_path: Path, samples: int, interval_s: float) -> Path:
    t = np.arange(samples) * interval_s
    velocity = np.column_stack(
        [2.0 + 0.1 * np.sin(t / 9.0), 0.3 * np.sin(t / 13.0), 0.02 * np.cos(t / 5.0)]
    )
    path = tmp_path / f"DVL_trajectory_{samples}_{interval_s}.csv"
    lines = ["Time [s],DVL X [m/s],DVL Y [m/s],DVL Z [m/s]"]
    lines += [f"{ti},{v[0]},{v[1]},{v[2]}" for ti, v in zip(t, velocity, strict=True)]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture
def recording_csv(tmp_path: Path) -> Path:
    return write_recording(tmp_path, 100, 1.0)


def test_json_shape(recording_csv: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["eval", "--json", "--velocity-csv", str(recording_csv)])
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    names = set(out["estimators"])
    assert names == {*STAGE_NAMES, "chain"}  # every stage and the chain by default
    for report in out["estimators"].values():
        assert set(report) == {
            "mean",
            "pairs",
            "outage",
            "calibration",
            "calibration_interval",
            "answered_by",
        }
        answered = report["answered_by"]
        assert set(answered) == {"paper", "outage"}
        assert set(answered["outage"]) == {"1", "5", "10", "30"}
        for shares in (answered["paper"], *answered["outage"].values()):
            assert sum(shares.values()) == pytest.approx(1.0)
        assert set(report["calibration"]) == {"paper", "outage"}
        assert set(report["calibration"]["outage"]) == {"1", "5", "10", "30"}
        assert all(
            c > 0
            for c in (report["calibration"]["paper"], *report["calibration"]["outage"].values())
        )
        spread = report["calibration_interval"]
        assert set(spread) == {"paper", "outage"}
        assert set(spread["outage"]) == {"1", "5", "10", "30"}
        for value, (low, high) in zip(
            (report["calibration"]["paper"], *report["calibration"]["outage"].values()),
            (spread["paper"], *spread["outage"].values()),
            strict=True,
        ):
            assert 0 < low <= value <= high  # the calibration lies inside its own interval
        assert set(report["mean"]) == METRICS
        assert set(report["pairs"]) == PAIRS
        assert all(set(m) == METRICS for m in report["pairs"].values())
        assert set(report["outage"]) == {"1", "5", "10", "30"}
        assert all(set(m) == {"rmse", "vector_rmse"} for m in report["outage"].values())
        mean_rmse = np.mean([m["rmse"] for m in report["pairs"].values()])
        assert report["mean"]["rmse"] == pytest.approx(mean_rmse)
        assert 0.0 < report["mean"]["rmse"] <= report["mean"]["vector_rmse"] + 1e-12
    est = out["estimators"]
    for name in STAGE_NAMES:  # a single stage answers every repair itself
        assert est[name]["answered_by"]["paper"] == {name: 1.0}
    assert set(est["chain"]["answered_by"]["outage"]["30"]) <= set(STAGE_NAMES)
    # on a smooth recording the constrained estimator beats the plain average
    assert est["constrained"]["mean"]["vector_rmse"] < est["average"]["mean"]["vector_rmse"]


def test_text_table_and_selected_estimators(
    recording_csv: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(
        ["eval", "--estimators", "average,constrained", "--velocity-csv", str(recording_csv)]
    )
    assert code == 0
    text = capsys.readouterr().out
    assert "average" in text and "constrained" in text and "missbeamnet" not in text
    rows: dict[str, list[str]] = {}
    for line in text.splitlines():
        cells = line.split()
        if cells and cells[0] in ("average", "constrained"):
            rows.setdefault(cells[0], cells)  # the first table's row
    # the change of RMSE against the average: none for the average, negative when better
    assert rows["average"][6] == "-"
    assert float(rows["constrained"][6].rstrip("%")) < 0
    assert "answered the chain's repairs" not in text  # no chain, no such section


def test_text_output_lists_the_chains_answering_stages(
    recording_csv: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["eval", "--estimators", "constrained,chain", "--chain-order", "constrained,average"]
    assert main([*argv, "--velocity-csv", str(recording_csv)]) == 0
    lines = capsys.readouterr().out.splitlines()
    start = lines.index("the stages that answered the chain's repairs, share of them")
    section = {line.split()[0]: line.split()[1:] for line in lines[start + 1 : start + 6]}
    assert set(section) == {"paper", "out1s", "out5s", "out10s", "out30s"}
    # on a smooth recording constrained stays trusted, so it answers the chain's repairs
    assert section["paper"] == ["constrained", "100%"]


def test_unknown_estimator_and_missing_file(tmp_path: Path) -> None:
    assert main(["eval", "--estimators", "oracle"]) == 2
    assert main(["eval", "--velocity-csv", str(tmp_path / "absent.csv")]) == 1


def test_plot_writes_pngs(recording_csv: Path, tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    out = tmp_path / "plots"
    code = main(
        [
            "eval",
            "--estimators",
            "average,constrained",
            "--velocity-csv",
            str(recording_csv),
            "--plot",
            str(out),
        ]
    )
    assert code == 0
    assert sorted(p.name for p in out.iterdir()) == ["errors.png", "speed_0.png"]


@pytest.mark.parametrize(("interval_s", "fits_30s"), [(0.5, True), (0.2, False), (2.0, True)])
def test_any_sampling_interval(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], interval_s: float, fits_30s: bool
) -> None:
    """Outage lengths are seconds: a 30 s outage that does not fit in 100 samples is null."""
    path = write_recording(tmp_path, 100, interval_s)
    code = main(
        [
            "eval",
            "--json",
            "--estimators",
            "constrained,chain",
            "--chain-order",
            "constrained,average",
            "--velocity-csv",
            str(path),
        ]
    )
    assert code == 0
    out = json.loads(capsys.readouterr().out)["estimators"]
    for report in out.values():
        assert (report["outage"]["30"] is not None) is fits_30s
        assert (report["calibration"]["outage"]["30"] is not None) is fits_30s
        assert report["outage"]["1"]["vector_rmse"] > 0
    # the chain of constrained then average answers with constrained while it is trusted
    assert out["chain"]["mean"]["vector_rmse"] <= 1.05 * out["constrained"]["mean"]["vector_rmse"]


def test_time_column_must_increase(tmp_path: Path) -> None:
    path = write_recording(tmp_path, 100, 1.0)
    lines = path.read_text().splitlines()
    lines[5], lines[6] = lines[6], lines[5]
    path.write_text("\n".join(lines) + "\n")
    assert main(["eval", "--estimators", "average", "--velocity-csv", str(path)]) == 1


def test_a_gap_in_the_time_column_is_warned_of(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write_recording(tmp_path, 100, 1.0)
    lines = path.read_text().splitlines()
    for i in range(51, len(lines)):  # a 10 s gap after the 50th sample
        t, *rest = lines[i].split(",")
        lines[i] = ",".join([str(float(t) + 9.0), *rest])
    path.write_text("\n".join(lines) + "\n")
    assert main(["eval", "--estimators", "average", "--velocity-csv", str(path)]) == 0
    err = capsys.readouterr().err
    assert "1 gap longer than twice the sampling interval of 1 s (the longest 10 s)" in err


@pytest.mark.parametrize(("interval_s", "says"), [(0.01, True), (0.02, False), (10.0, False)])
def test_an_interval_no_dvl_has_is_warned_of(interval_s: float, says: bool) -> None:
    time = np.arange(100) * interval_s
    warned = time_warnings(time, interval_s)
    assert bool(warned) is says and all("is the time column in seconds?" in w for w in warned)
    assert time_warnings(np.arange(100) * 1000.0, 1000.0)  # a 1 s recording in milliseconds


@pytest.mark.parametrize(
    ("field", "says"), [("", "could not convert"), ("nan", "1 rows with a non-finite velocity")]
)
def test_a_row_without_a_velocity_is_refused_naming_the_file_and_row(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], field: str, says: str
) -> None:
    path = write_recording(tmp_path, 100, 1.0)
    lines = path.read_text().splitlines()
    cells = lines[7].split(",")
    lines[7] = ",".join([*cells[:2], field, cells[3]])
    path.write_text("\n".join(lines) + "\n")
    assert main(["eval", "--estimators", "average", "--velocity-csv", str(path)]) == 1
    err = capsys.readouterr().err
    assert f"cannot read the recording: {path}: " in err and says in err
    assert not field or "the first on line 8" in err


def _tail(number: int, samples: int, interval_s: float) -> Tail:
    t = np.arange(samples) * interval_s
    velocity = np.column_stack(
        [1.5 + 0.2 * np.sin(t / (7.0 + number)), 0.3 * np.sin(t / 11.0), 0.05 * np.cos(t / 3.0)]
    )
    rec = recording(number, velocity, paper_geometry(), BeamModel(), 0)
    return Tail(number, f"{interval_s:g}s", interval_s, rec, cut=samples * 4 // 5)


def test_age_priors_are_geometric_means_over_the_tails_that_have_samples() -> None:
    nan = float("nan")
    per_tail = [{"a": (1.0, 4.0, nan, 2.0), "b": (1.0, nan, 1.0, 1.0)}, {"a": (4.0, 1.0, 9.0, 8.0)}]
    priors = age_priors(per_tail)
    assert priors.keys() == {"a"}  # no tail has a sample of b in 2-5 s
    assert priors["a"] == pytest.approx((2.0, 2.0, 9.0, 4.0))


def test_a_drifting_stage_has_a_larger_prior_in_longer_outages() -> None:
    stages: list[Estimator] = [ConstrainedEstimator(paper_geometry(), 1.0), AverageEstimator(1.0)]
    errors = tail_errors(stages, _tail(1, 300, 1.0))
    assert set(errors.rmse) == set(errors.scaled) == {"constrained", "average"}
    for table in (errors.rmse, errors.scaled):
        constrained = table["constrained"]
        assert all(np.isfinite(constrained)) and constrained[3] > 2 * constrained[0]
    assert errors.floor_m_s == ShadowSettings().agitation_floor_m_s
    # per unit of agitation: the RMSE over the floor at least (the agitation is never below it)
    floor = ShadowSettings().agitation_floor_m_s
    assert floor is not None
    assert all(
        s < r / floor for s, r in zip(errors.scaled["constrained"], constrained, strict=True)
    )
    unscaled = tail_errors(stages, _tail(1, 300, 1.0), floor_m_s=None)
    assert unscaled.rmse == errors.rmse and unscaled.scaled == {}


@dataclasses.dataclass(frozen=True, eq=False)
class AskedHeave(LevelEstimator):
    """``level``, keeping the mean heave each of its requests carries."""

    asked: list[float | None] = dataclasses.field(default_factory=list)

    def estimate(self, request: RepairRequest) -> Array:
        self.asked.append(request.heave_m_s)
        return super().estimate(request)


def test_a_tails_prior_is_scored_with_the_mean_heave_of_the_whole_recording() -> None:
    """The shadow cells a prior stands in for are filled by a bridge that has measured the
    recording from its start: the tail's shadow requests carry the mean heave before them
    over the whole recording, not a mean begun with the tail."""
    tail = _tail(1, 200, 1.0)
    geometry = paper_geometry()
    stage = AskedHeave(geometry, 0.01)
    tail_errors([stage], tail, geometry)
    asked = stage.asked
    means = heave_means(tail.recording, geometry, 1.0)
    first_round = tail.cut + 3  # the first sample with a measured history before it
    assert asked[0] == means[first_round] != heave_means(tail.tail, geometry, 1.0)[3]
    assert set(asked) <= set(means[first_round:])


def test_validation_scores_the_chain_on_the_single_stages_samples() -> None:
    """A chain of one stage repairs as that stage does on the tail: the same samples (warmed on
    the head), the same vector RMSE in every protocol up to the chain's PD0 beam quantisation
    (1 mm/s: it runs inside the pipeline, on the ensembles the DVL would send)."""
    tails = [_tail(1, 200, 1.0), _tail(2, 200, 1.0)]
    stages: list[Estimator] = [ConstrainedEstimator(paper_geometry(), 1.0), AverageEstimator(1.0)]
    settings = ShadowSettings()
    priors = loro_priors(stages, tails, paper_geometry(), settings)
    other = tail_errors(stages, tails[1])  # only the other trajectory's
    rmse, scaled = age_priors([other.rmse]), age_priors([other.scaled])
    floor = settings.agitation_floor_m_s
    assert priors[0] == ShadowPriors(rmse, {1.0: rmse}, scaled, {1.0: scaled}, floor, AGITATION)
    scores = validate(
        stages[:1], stages, tails, paper_geometry(), settings=ShadowSettings(), priors="loro"
    )
    for s in scores:
        assert s.rmse[CHAIN] == pytest.approx(s.rmse["constrained"], rel=0.03)
        assert s.ratio["paper"] == pytest.approx(1.0, rel=0.03)  # constrained beats the average
        assert s.best["paper"] == "constrained"
        low, high = s.ratio_interval["paper"] or (0.0, 0.0)
        assert 0.9 < low <= high < 1.1  # the same what-ifs drawn for the chain and each stage
    total = summary(scores)["1s"]
    assert total["within"]["paper"] == 2 and total["recordings"]["30"] == 2
    assert total["clearly_above"]["paper"] == 0
    assert "| within 1.05 | 2 of 2" in markdown(scores)


@dataclasses.dataclass(frozen=True, eq=False)
class FailsOnPair(ConstrainedEstimator):
    """``constrained``, failing every request with beams 1 and 2 missing."""

    def estimate(self, request: RepairRequest) -> Array:
        if request.missing == (0, 1):
            raise RuntimeError("no answer for this pair")
        return super().estimate(request)


def test_the_chains_report_names_the_stage_that_answered_its_repairs() -> None:
    """The chain's report counts who answered: here the first stage for five pairs of six,
    the next one where the first fails, in every protocol; a single stage answers itself."""
    rec = _tail(1, 120, 1.0).recording
    stages: list[Estimator] = [FailsOnPair(paper_geometry(), 1.0), AverageEstimator(1.0)]
    settings = ShadowSettings(min_samples=math.inf)  # no shadow verdict, no priors: all trusted
    chain = chain_factory(stages, ShadowPriors(), settings)
    report = evaluate_chain(chain, [rec], paper_geometry())
    assert set(report.answered_by) == {"paper", "1", "5", "10", "30"}
    for shares in report.answered_by.values():
        assert shares == pytest.approx({"constrained": 5 / 6, "average": 1 / 6})
    assert evaluate_stage(stages[1], [rec], paper_geometry()).answered_by["30"] == {"average": 1.0}


def test_validation_reports_which_stage_answered_the_chain() -> None:
    """Each tail names the chain's answering stages per protocol; the summary averages them
    over the tails and the markdown shows each tail's most frequent one."""
    tails = [_tail(1, 200, 1.0), _tail(2, 200, 1.0)]
    chain: list[Estimator] = [FailsOnPair(paper_geometry(), 1.0), AverageEstimator(1.0)]
    stages: list[Estimator] = [ConstrainedEstimator(paper_geometry(), 1.0), AverageEstimator(1.0)]
    settings = ShadowSettings(min_samples=math.inf)
    scores = validate(chain, stages, tails, paper_geometry(), settings=settings, priors="none")
    for s in scores:
        assert s.answered_by["paper"] == pytest.approx({"constrained": 5 / 6, "average": 1 / 6})
        assert s.as_json()["chain_answered_by"] == s.answered_by
    mean = summary(scores)["1s"]["chain_answered_by"]["30"]
    assert list(mean) == ["constrained", "average"]  # the largest share first
    assert mean == pytest.approx({"constrained": 5 / 6, "average": 1 / 6})
    assert "| constrained 83% / constrained 83% |" in markdown(scores)


def test_validations_single_stages_have_the_head_as_their_measured_past() -> None:
    """A single stage is scored on the tail's samples, as the chain is, and its requests carry
    the mean heave over the whole recording before them, as a bridge running since the
    recording began would: not a mean begun with the tail. A stage that reads no heave scores
    as on the tail alone."""
    tail = _tail(1, 200, 1.0)
    geometry = paper_geometry()
    level = AskedHeave(geometry, 0.01)
    constrained = ConstrainedEstimator(geometry, 0.01)
    reports = stage_reports([level, constrained], [tail], geometry)[0]
    alone = evaluate_stage(constrained, [tail.tail], geometry)
    assert reports["constrained"].as_json() == alone.as_json()
    means = heave_means(tail.recording, geometry, 1.0)
    first = tail.cut + 3
    paper_asked = level.asked[: 6 * (200 - first)]
    assert paper_asked == [means[k] for _ in range(6) for k in range(first, 200)]
    assert means[first] != heave_means(tail.tail, geometry, 1.0)[3]


def test_a_held_out_trajectory_is_scored_with_the_other_trajectories_priors() -> None:
    """held_out gives what the leave-one-out validation gives that trajectory's tails: the
    chain's priors come from the other trajectories only (kept as the sigma throughout, so
    that every number depends on them)."""
    tails = [_tail(1, 200, 1.0), _tail(2, 200, 1.0), _tail(3, 200, 1.0)]
    stages: list[Estimator] = [AverageEstimator(1.0), ConstrainedEstimator(paper_geometry(), 1.0)]
    settings = ShadowSettings(prior_samples=math.inf)
    held = held_out(stages, tails, 2, paper_geometry(), settings)
    assert [s.number for s in held] == [2]
    every = validate(stages, stages, tails, paper_geometry(), settings=settings, priors="loro")
    assert held[0].as_json() == every[1].as_json()


def test_a_fold_description_reads_back_and_bad_ones_are_refused(tmp_path: Path) -> None:
    fold = Fold(3, (1, 2, 3), 7, {"libeamsnet": 0.021, "outagenet": 0.09})
    fold.write(tmp_path)
    assert Fold.read(tmp_path) == fold
    with pytest.raises(ModelError, match="cannot read"):
        Fold.read(tmp_path / "nowhere")
    (tmp_path / FOLD_FILE).write_text('{"held_out": 3, "seed": 0}')
    with pytest.raises(ModelError, match="not a fold description"):
        Fold.read(tmp_path)
    Fold(4, (1, 2, 3), 0, {}).write(tmp_path)
    with pytest.raises(ModelError, match="trajectory 4 is not among"):
        Fold.read(tmp_path)
    Fold(3, (1, 2, 3), 0, {"average": 0.1, "bignet": 0.1}).write(tmp_path)
    with pytest.raises(ModelError, match="no such networks: average, bignet"):
        Fold.read(tmp_path)
    Fold(3, (1, 2, 3), 0, {"libeamsnet": math.nan}).write(tmp_path)
    with pytest.raises(ModelError, match="positive"):
        Fold.read(tmp_path)
    with pytest.raises(ModelError, match=r"libeamsnet\.onnx"):  # its network's file is missing
        fold.networks(tmp_path)


def test_kept_folds_are_found_by_held_out_trajectory(tmp_path: Path) -> None:
    for name in ("without-10", "without-2", "notes", "without-x"):
        (tmp_path / name).mkdir()
    (tmp_path / "without-3").write_text("a file, not a fold")
    assert [p.name for p in kept_folds(tmp_path)] == ["without-2", "without-10"]
    with pytest.raises(ModelError, match="no kept folds"):
        kept_folds(tmp_path / "notes")
    with pytest.raises(ModelError, match="no kept folds"):
        kept_folds(tmp_path / "nowhere")


def test_rescoring_kept_folds_refuses_what_it_cannot_do(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["eval", "--validation", "--intervals", "0.75"]) == 2
    assert "--intervals needs --loro-models" in capsys.readouterr().err
    assert main(["eval", "--validation", "--whole"]) == 2
    assert "--whole needs --loro-models" in capsys.readouterr().err
    assert main(["eval", "--validation", "--loro-models", str(tmp_path)]) == 2
    assert "no kept folds" in capsys.readouterr().err
    for bad in ("0", "-1,1", "x", "nan"):
        with pytest.raises(SystemExit):
            main(["eval", "--validation", "--loro-models", str(tmp_path), "--intervals", bad])


def test_validation_of_the_chain_alone_says_what_it_needs(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["eval", "--validation", "--estimators", "chain"]) == 2
    assert "needs a single stage besides the chain" in capsys.readouterr().err


def test_a_shadow_setting_out_of_its_range_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eval", "--validation", "--shadow", "prior_dof=2"]) == 2
    assert "--shadow: prior_dof must be more than 2" in capsys.readouterr().err


def test_shadow_settings_reach_the_chain(
    recording_csv: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--shadow`` changes the chain's shadow scoring: without the agitation scaling its
    covariance, and so its calibration, is another; the single stages are untouched."""
    argv = ["eval", "--json", "--estimators", "constrained,chain"]
    argv += ["--chain-order", "constrained,average", "--velocity-csv", str(recording_csv)]
    runs = []
    for extra in ([], ["--shadow", "agitation_floor_m_s=none", "--shadow", "margin=1.5"]):
        assert main([*argv, *extra]) == 0
        runs.append(json.loads(capsys.readouterr().out)["estimators"])
    shipped, changed = runs
    assert changed["constrained"] == shipped["constrained"]
    assert changed["chain"]["calibration"] != shipped["chain"]["calibration"]


@pytest.mark.parametrize("bad", ["margin", "margin=x", "bogus=1", "z=-1", "z=nan", "z=none"])
def test_bad_shadow_settings_are_refused(bad: str) -> None:
    with pytest.raises(SystemExit):
        main(["eval", "--estimators", "chain", "--shadow", bad])


def test_a_folds_chain_takes_the_given_order_and_names_what_it_did_not_train() -> None:
    trained: dict[str, Estimator] = {"constrained": ConstrainedEstimator(paper_geometry(), 0.5)}
    stages, shipped = fold_stages(trained, ["average", "constrained"])
    assert [s.name for s in stages] == ["average", "constrained"]
    assert stages[1] is trained["constrained"] and shipped == ["average"]


def test_a_folds_stages_built_on_its_network_are_built_on_the_folds_own() -> None:
    """Not on the shipped network, which has seen the held-out recording; with the fold's
    network's sigma, since a fold writes none for them."""
    network = AverageEstimator(beam_sigma=0.02)  # stands in for the fold's MissBeamNet
    order = ["missbeamnet_damped", "missbeamnet_projected", "average"]
    (damped, projected, _), shipped = fold_stages({"missbeamnet": network}, order)
    assert isinstance(damped, DampedNetworkEstimator) and damped.member is network
    assert isinstance(projected, ProjectedEstimator) and projected.members == (network,)
    assert damped.beam_sigma == projected.beam_sigma == 0.02
    assert shipped == ["average"]
    # what a fold takes from the shipped models is named when it has learnt from data
    assert learned(["blend", "average", "missbeamnet", "level_damped"]) == ["blend", "missbeamnet"]


def test_a_folds_other_stages_come_from_the_given_models_folder(tmp_path: Path) -> None:
    (tmp_path / "manifest.json").write_text((models_dir() / "manifest.json").read_text())
    order = ["libeamsnet", "average"]
    assert [s.name for s in fold_stages({}, order)[0]] == order
    stages, shipped = fold_stages({}, order, tmp_path)  # no libeamsnet.onnx in it
    assert [s.name for s in stages] == shipped == ["average"]


def test_rescoring_kept_folds_refuses_an_unknown_stage(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = tmp_path / "without-1"
    folder.mkdir()
    Fold(1, (1, 2, 3), 0, {}).write(folder)
    argv = ["eval", "--validation", "--loro-models", str(tmp_path), "--chain-order", "bignet"]
    assert main(argv) == 2
    assert "bignet" in capsys.readouterr().err


def test_a_fold_scored_whole_is_its_recording_from_the_first_sample_with_the_same_priors() -> None:
    """``--whole``: the held-out recording is scored from its first sample, the chain starting
    cold, as ``dvlbridge eval --velocity-csv`` scores a recording; its priors are still those of
    the other trajectories' tails."""
    geometry, settings = paper_geometry(), ShadowSettings()
    fold, order = Fold(2, (1, 2, 3), 0, {}), ["constrained", "average"]
    stages, _, (whole,) = score_fold(
        fold, {}, geometry, settings=settings, order=order, intervals=[2.0], fraction=1.0
    )
    *_, (tail,) = score_fold(fold, {}, geometry, settings=settings, order=order, intervals=[2.0])
    others = validation_tails([1, 3], geometry=geometry)
    priors = shadow_priors(others, [tail_errors(stages, t, geometry) for t in others])
    (held,) = validation_tails([2], geometry=geometry, intervals=[2.0], fraction=1.0)
    assert held.cut == 0
    chain = evaluate_chain(
        chain_factory(stages, priors, settings), [held.recording], geometry, intervals=[2.0]
    )
    assert whole.rmse[CHAIN] == vector_rmse(chain)
    assert whole.calibration[CHAIN] == calibration(chain)
    for stage in stages:
        alone = evaluate_stage(stage, [held.recording], geometry, intervals=[2.0])
        assert whole.rmse[stage.name] == vector_rmse(alone)
    assert tail.rmse[CHAIN]["paper"] != whole.rmse[CHAIN]["paper"]


def test_every_model_based_stage_of_the_registry_is_validated_as_one() -> None:
    """Training and ``--priors-only`` write an entry for each model-based stage: the list they
    validate is the registry's."""
    model = {name for name, spec in REGISTRY.items() if spec.kind is Kind.MODEL}
    assert {stage.name for stage in model_based_stages(paper_geometry())} == model


def test_each_evaluated_request_carries_the_mean_heave_before_it_frozen_in_an_outage() -> None:
    """As the daemon's requests do: the slow mean of the measured heave before the sample, and
    in an outage the mean when it began (nothing measured reaches it during a dropout); and
    the outage's age."""
    geometry = paper_geometry()
    t = np.arange(40.0)
    velocity = np.column_stack([np.full(40, 1.5), np.zeros(40), 0.01 * t])  # climbing faster
    rec = recording(1, velocity, geometry, BeamModel(), 0)
    means = heave_means(rec, geometry, 1.0)
    assert means[0] is None
    assert means[10] == pytest.approx(np.mean(velocity[:10, 2]), abs=2e-3)
    asked: list[float | None] = []

    ages: list[float | None] = []

    class Recorder(ConstrainedEstimator):
        def estimate(self, request: RepairRequest) -> Array:
            asked.append(request.heave_m_s)
            ages.append(request.age_s)
            return super().estimate(request)

    stage = Recorder(geometry, 0.01)
    outage_protocol(stage, [rec], geometry, (0, 1), 5)
    starts = list(range(3, 40 - 5 + 1, 5 + 3))
    assert asked == [means[s] for s in starts for _ in range(5)]
    asked.clear()
    paper_protocol(stage, [rec], geometry, (0, 1))
    assert asked == means[3:]
    ages.clear()
    outage_protocol(stage, [rec], geometry, (0, 1), 5, interval_s=0.5)
    assert ages == [0.5 * (j + 1) for _ in starts for j in range(5)]  # the outage's age
    ages.clear()
    paper_protocol(stage, [rec], geometry, (0, 1), interval_s=0.5)
    assert ages == [0.5] * len(means[3:])  # one interval after a measured sample


def test_on_a_tilted_mounting_level_keeps_its_outages_where_a_pull_to_no_heave_loses_them(
    recording_csv: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """At 3 degrees of pitch a 2 m/s vehicle shows the DVL 0.1 m/s of heave that is not
    there. ``level`` pulls towards the mean measured heave, so ``dvlbridge eval --tilt`` finds
    its sustained outages as on a level mounting; the same pull towards no heave does worse
    than ``constrained``, which keeps the last velocity."""
    results = {}
    for tilt in ([], ["--tilt", "3,1"]):
        argv = ["eval", "--json", "--estimators", "level,constrained", *tilt]
        assert main([*argv, "--velocity-csv", str(recording_csv)]) == 0
        results[bool(tilt)] = json.loads(capsys.readouterr().out)["estimators"]
    for d in ("5", "30"):
        level = [r["level"]["outage"][d]["vector_rmse"] for r in results.values()]
        assert level[1] == pytest.approx(level[0], rel=0.02)
    geometry = paper_geometry()
    _, velocity = velocity_csv(recording_csv)
    tilted = recording(0, velocity @ rotation(0.0, 3.0, 1.0), geometry, BeamModel(), 0)

    class NoHeave(LevelEstimator):
        def estimate(self, request: RepairRequest) -> Array:
            return super().estimate(dataclasses.replace(request, heave_m_s=None))

    errors = {
        s.name: evaluate_stage(s, [tilted], geometry).outage["30"]
        for s in (LevelEstimator(geometry, 0.01), NoHeave(geometry, 0.01, name="none"))
    }
    constrained = evaluate_stage(ConstrainedEstimator(geometry, 0.01), [tilted], geometry)
    limit = constrained.outage["30"]
    assert errors["level"] is not None and errors["none"] is not None and limit is not None
    assert errors["level"].vector_rmse < 0.8 * limit.vector_rmse < 0.8 * errors["none"].vector_rmse
    for bad in ("3,1,2", "north", "95"):
        with pytest.raises(SystemExit) as exit_info:
            main(["eval", "--tilt", bad, "--velocity-csv", str(recording_csv)])
        assert exit_info.value.code == 2


def test_turned_validation_tails_are_the_recordings_as_a_tilted_dvl_measures_them() -> None:
    turn = rotation(0.0, 3.0, 1.0)
    level, tilted = (validation_tails([1], intervals=[1.0, 2.0], turn=t)[1] for t in (None, turn))
    assert tilted.variant == level.variant == "2s" and tilted.cut == level.cut
    np.testing.assert_allclose(tilted.recording.velocity, level.recording.velocity @ turn)
    np.testing.assert_allclose(
        tilted.recording.beams, tilted.recording.velocity @ paper_geometry().matrix.T, atol=0.05
    )
