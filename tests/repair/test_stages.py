"""The model-based estimators and the ONNX stage loader."""

from __future__ import annotations

import json
import math
from collections.abc import MutableMapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import structlog

from dvlbridge.errors import ModelError
from dvlbridge.geometry import BeamGeometry, paper_geometry
from dvlbridge.repair.base import (
    PAIRS,
    Batching,
    NotEnoughHistoryError,
    RepairRequest,
    estimate_many,
    stoppable,
)
from dvlbridge.repair.chain import InlineStageRunner, UnavailableStage, build_chain, load_stages
from dvlbridge.repair.manifest import MANIFEST, read_manifest, sha256_file
from dvlbridge.repair.registry import network_names
from dvlbridge.repair.stages.average import AverageEstimator
from dvlbridge.repair.stages.constrained import (
    LEVEL_GAIN_PER_S,
    LEVEL_TIME_CONSTANT_S,
    ConstrainedEstimator,
    DampedLevelEstimator,
    DampedNetworkEstimator,
    HeavePull,
    LevelEstimator,
    ProjectedEstimator,
    constraint_line,
    reversion,
    reversion_step,
)
from dvlbridge.repair.stages.onnx import OnnxEstimator, open_session
from dvlbridge.resources import models_dir
from dvlbridge.snapir import load_trajectory

GEOMETRY = paper_geometry()


def test_average_is_the_mean_of_the_past_values() -> None:
    history = np.array([[1.0, 2.0, 3.0, 4.0], [2.0, 3.0, 4.0, 5.0], [3.0, 7.0, 5.0, 9.0]])
    out = AverageEstimator(beam_sigma=0.1).estimate(
        RepairRequest.masking(history, np.array([9, 9, 8, 7]), (0, 1))
    )
    np.testing.assert_allclose(out, [2.0, 4.0, 8.0, 7.0])


def test_average_needs_three_rows() -> None:
    with pytest.raises(NotEnoughHistoryError):
        AverageEstimator(beam_sigma=0.1).estimate(
            RepairRequest.masking(np.ones((2, 4)), np.ones(4), (1, 3))
        )


@pytest.mark.parametrize("pair", PAIRS)
def test_constraint_line_satisfies_the_measured_beams(pair: tuple[int, int]) -> None:
    line = constraint_line(GEOMETRY.matrix, pair)
    measured = [i for i in range(4) if i not in pair]
    rows = GEOMETRY.matrix[measured]
    np.testing.assert_allclose(rows @ line.direction, 0.0, atol=1e-12)
    y = np.array([0.3, -0.2])
    v_p = line.solve @ y
    for t in (-1.0, 0.0, 2.5):
        np.testing.assert_allclose(rows @ (v_p + t * line.direction), y, atol=1e-12)


@pytest.mark.parametrize("pair", PAIRS)
def test_constrained_is_exact_at_constant_velocity(pair: tuple[int, int]) -> None:
    v = np.array([2.0, -0.3, 0.1])
    beams = GEOMETRY.beams(v)
    history = np.tile(beams, (3, 1))
    out = ConstrainedEstimator(GEOMETRY, beam_sigma=0.01).estimate(
        RepairRequest.masking(history, beams, pair)
    )
    np.testing.assert_allclose(out, beams, atol=1e-12)


def test_constrained_keeps_measured_beams_and_uses_only_the_free_direction() -> None:
    pair = (0, 2)
    previous = np.array([2.0, 0.0, 0.0])
    current = np.array([2.1, 0.2, -0.05])  # the vehicle accelerated
    history = np.tile(GEOMETRY.beams(previous), (1, 1))  # one row is enough
    beams = GEOMETRY.beams(current)
    out = ConstrainedEstimator(GEOMETRY, beam_sigma=0.01).estimate(
        RepairRequest.masking(history, beams, pair)
    )
    assert out[1] == beams[1] and out[3] == beams[3]
    v_hat = GEOMETRY.least_squares(out)
    n = constraint_line(GEOMETRY.matrix, pair).direction
    # the repaired velocity differs from the truth only along n, and matches the last velocity there
    residual = v_hat - current
    np.testing.assert_allclose(residual - (residual @ n) * n, 0.0, atol=1e-12)
    assert v_hat @ n == pytest.approx(previous @ n)
    # the four beams agree exactly with the repaired velocity
    np.testing.assert_allclose(GEOMETRY.beams(v_hat), out, atol=1e-12)


def _level_request(
    pair: tuple[int, int], interval_s: float | None, age_s: float | None = None
) -> RepairRequest:
    """The vehicle was level (no heave) and now climbs: the constrained estimate keeps the
    old free component, the heave-free one is the level velocity on the line."""
    history = np.tile(GEOMETRY.beams(np.array([2.0, 0.3, 0.0])), (3, 1))
    return RepairRequest.masking(
        history,
        GEOMETRY.beams(np.array([2.2, 0.1, 0.15])),
        pair,
        interval_s=interval_s,
        age_s=age_s,
    )


def _free(request: RepairRequest, beams: np.ndarray[Any, Any]) -> float:
    n = constraint_line(GEOMETRY.matrix, request.missing).direction
    return float(n @ GEOMETRY.least_squares(beams))


def _first_pull(
    level: HeavePull, pair: tuple[int, int]
) -> tuple[RepairRequest, np.ndarray[Any, Any], float, float | None]:
    """``level``'s answer to a 1 s request of ``pair`` without an age: (request, answer, the
    constrained free component t0, the heave-free one t_z, None on a horizontal line, where
    the answer is checked to be t0). The measured beams are checked to be kept."""
    line = constraint_line(GEOMETRY.matrix, pair)
    request = _level_request(pair, 1.0)
    t0 = _free(request, ConstrainedEstimator(GEOMETRY, 0.01).estimate(request))
    out = level.estimate(request)
    measured = list(request.measured)
    np.testing.assert_array_equal(out[measured], request.beams[measured])
    if abs(line.direction[2]) <= 0.05:  # a horizontal line: no heave-free velocity on it
        assert _free(request, out) == pytest.approx(t0, abs=1e-12)
        return request, out, t0, None
    v_p = line.solve @ request.beams[measured]
    return request, out, t0, float(-v_p[2] / line.direction[2])


@pytest.mark.parametrize("pair", PAIRS)
def test_level_pulls_the_free_component_towards_no_heave_by_the_gain_per_second(
    pair: tuple[int, int],
) -> None:
    level = LevelEstimator(GEOMETRY, beam_sigma=0.01)
    request, out, t0, t_z = _first_pull(level, pair)
    if t_z is None:
        return
    assert _free(request, out) == pytest.approx(t0 + LEVEL_GAIN_PER_S * (t_z - t0), abs=1e-12)
    # the pull is per second: a 0.5 s step leaves sqrt(1 - gain) of the way, two of them as
    # much as one 1 s step
    half = level.estimate(_level_request(pair, 0.5))
    t_half = _free(request, half)
    assert t_z - t_half == pytest.approx((t0 - t_z) * -((1 - LEVEL_GAIN_PER_S) ** 0.5), abs=1e-12)
    # without an interval the request is taken as 1 s apart
    np.testing.assert_allclose(level.estimate(_level_request(pair, None)), out, atol=1e-12)
    # the fixed pull does not read the outage's age
    np.testing.assert_allclose(level.estimate(_level_request(pair, 1.0, 10.0)), out, atol=1e-12)


def _outage(
    level: HeavePull,
    pair: tuple[int, int],
    start: np.ndarray[Any, Any],
    truth: np.ndarray[Any, Any],
    *,
    interval_s: float,
    seconds: float,
    heave: float | None = None,
) -> np.ndarray[Any, Any]:
    """The velocity a heave pull repairs after ``seconds`` of an outage of ``pair`` whose measured
    beams are ``truth``'s, the history ``start``'s when it began."""
    history = np.tile(GEOMETRY.beams(start), (3, 1))
    for k in range(round(seconds / interval_s)):
        request = RepairRequest.masking(
            history,
            GEOMETRY.beams(truth),
            pair,
            interval_s=interval_s,
            heave_m_s=heave,
            age_s=(k + 1) * interval_s,
        )
        history = np.vstack([history[1:], level.estimate(request)])
    return GEOMETRY.least_squares(history[-1])


SLOPED = [p for p in PAIRS if abs(constraint_line(GEOMETRY.matrix, p).direction[2]) > 0.05]


@pytest.mark.parametrize("stage", [LevelEstimator, DampedLevelEstimator])
@pytest.mark.parametrize("pair", SLOPED)
def test_in_an_outage_a_heave_pull_settles_on_the_velocity_with_the_requests_mean_heave(
    pair: tuple[int, int], stage: type[HeavePull]
) -> None:
    """A vehicle that has been climbing at 0.2 m/s (or a DVL tilted on its mounting) keeps
    that heave: with the request's mean heave the outage settles on the true velocity, on
    the zero heave prior it settles 0.2 m/s off along z."""
    truth = np.array([1.8, -0.4, 0.2])
    level = stage(GEOMETRY, beam_sigma=0.01)
    start = truth + 0.05 * constraint_line(GEOMETRY.matrix, pair).direction
    settled = {
        h: _outage(level, pair, start, truth, interval_s=1.0, seconds=200.0, heave=h)
        for h in (0.2, None)
    }
    np.testing.assert_allclose(settled[0.2], truth, atol=1e-6)
    assert settled[None][2] == pytest.approx(0.0, abs=1e-6)


def test_level_with_no_gain_is_constrained_and_a_gain_outside_zero_to_one_is_refused() -> None:
    request = _level_request((0, 2), 1.0)
    np.testing.assert_allclose(
        LevelEstimator(GEOMETRY, 0.01, gain_per_s=0.0).estimate(request),
        ConstrainedEstimator(GEOMETRY, 0.01).estimate(request),
        atol=1e-12,
    )
    for gain in (-0.1, 1.0, float("nan")):
        with pytest.raises(ValueError, match="gain_per_s"):
            LevelEstimator(GEOMETRY, 0.01, gain_per_s=gain)


def test_level_answers_as_the_shipped_outagenet_at_one_second() -> None:
    """OutageNet's selected weights are its untrained ones: the same pull, per sample."""
    level, outagenet = load_stages(["level", "outagenet"])
    assert not isinstance(level, UnavailableStage) and not isinstance(outagenet, UnavailableStage)
    beams = GEOMETRY.beams(load_trajectory(3).velocity[:60].T).T
    for k in range(3, len(beams)):
        for pair in PAIRS:
            request = RepairRequest.masking(beams[k - 3 : k], beams[k], pair, interval_s=1.0)
            np.testing.assert_allclose(
                level.estimate(request), outagenet.estimate(request), atol=1e-5
            )


TAU = LEVEL_TIME_CONSTANT_S


def test_the_reversion_starts_flat_and_stays_finite_in_an_outage_of_any_length() -> None:
    tau = TAU
    assert reversion(0.0, tau) == 1.0 and reversion(tau, tau) == pytest.approx(2.0 / np.e)
    assert reversion(2 * tau, tau) == pytest.approx(3.0 / np.e**2)
    for age, step in ((1.0, 1.0), (0.5, 1.0), (10.0, 1.0), (6.0, 0.5), (30.0, 2.0)):
        expected = reversion(age, tau) / reversion(age - step, tau)
        assert reversion_step(age, step, tau) == pytest.approx(expected, rel=1e-12)
    # flat at first: the first second moves far less than a pull of 1 / tau per second would
    assert 1.0 - reversion_step(1.0, 1.0, tau) < 0.5 * (1.0 - math.exp(-1.0 / tau))
    # each step of an outage moves more of the way than the one before, towards 1 - e^(-dt/tau)
    steps = [1.0 - reversion_step(a, 1.0, tau) for a in np.arange(1.0, 61.0)]
    assert np.all(np.diff(steps) > 0) and steps[-1] < 1.0 - math.exp(-1.0 / tau)
    # an hour into an outage r itself underflows; the step does not
    assert reversion(3600.0, tau) == 0.0
    assert reversion_step(3600.0, 1.0, tau) == pytest.approx(math.exp(-1.0 / tau), rel=1e-3)


@pytest.mark.parametrize("pair", PAIRS)
def test_level_damped_pulls_the_free_component_towards_no_heave_by_the_outages_age(
    pair: tuple[int, int],
) -> None:
    level = DampedLevelEstimator(GEOMETRY, beam_sigma=0.01)
    request, out, t0, t_z = _first_pull(level, pair)
    if t_z is None:
        return
    # a request without an age is a first repair, one interval after a measured ensemble
    first = 1.0 - reversion(1.0, TAU)
    assert _free(request, out) == pytest.approx(t0 + first * (t_z - t0), abs=1e-12)
    np.testing.assert_allclose(level.estimate(_level_request(pair, 1.0, 1.0)), out, atol=1e-12)
    # ten seconds into an outage a one-second step moves by 1 - r(10) / r(9) of the way
    late = _free(request, level.estimate(_level_request(pair, 1.0, 10.0)))
    gain = 1.0 - reversion(10.0, TAU) / reversion(9.0, TAU)
    assert late == pytest.approx(t0 + gain * (t_z - t0), abs=1e-12)
    assert gain > first
    # without an interval the request is taken as 1 s apart
    np.testing.assert_allclose(level.estimate(_level_request(pair, None)), out, atol=1e-12)


@pytest.mark.parametrize("pair", SLOPED)
def test_over_an_outage_the_deviation_left_is_the_reversion_of_its_age_at_any_interval(
    pair: tuple[int, int],
) -> None:
    """The steps of an outage multiply to r(age): 6 s into it the free component is as far
    from the level velocity at 0.5, 1 and 2 s sampling."""
    level = DampedLevelEstimator(GEOMETRY, beam_sigma=0.01)
    n = constraint_line(GEOMETRY.matrix, pair).direction
    truth = np.array([1.8, -0.4, 0.0])  # level: the heave-free velocity on the line
    start = truth + 0.05 * n
    for interval in (0.5, 1.0, 2.0):
        v = _outage(level, pair, start, truth, interval_s=interval, seconds=6.0)
        assert float(n @ (v - truth)) == pytest.approx(0.05 * reversion(6.0, TAU), abs=1e-12)


def test_a_time_constant_that_is_not_a_positive_time_is_refused() -> None:
    for tau in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="time_constant_s"):
            DampedLevelEstimator(GEOMETRY, 0.01, time_constant_s=tau)


def test_a_request_refuses_an_interval_or_an_age_that_is_not_a_positive_time() -> None:
    history = np.zeros((1, 4))
    for interval in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="interval_s"):
            RepairRequest.masking(history, np.zeros(4), (0, 1), interval_s=interval)
        with pytest.raises(ValueError, match="age_s"):
            RepairRequest.masking(history, np.zeros(4), (0, 1), age_s=interval)
    with pytest.raises(ValueError, match="age_s"):
        RepairRequest.masking(history, np.zeros(4), (0, 1), age_s=float("inf"))


@dataclass(frozen=True)
class Fixed:
    """A stage that always proposes the same four beams."""

    beams: np.ndarray[Any, Any]
    name: str = "fixed"
    beam_sigma: float = 0.1
    inline: bool = True

    def estimate(self, request: RepairRequest) -> np.ndarray[Any, Any]:
        return self.beams.copy()


def _damped(proposal: np.ndarray[Any, Any]) -> DampedNetworkEstimator:
    """``missbeamnet_damped``'s structure over a network that always proposes the beams of
    ``proposal``."""
    return DampedNetworkEstimator(GEOMETRY, 0.01, member=Fixed(GEOMETRY.beams(proposal)))


@pytest.mark.parametrize("pair", PAIRS)
def test_the_damped_network_adds_its_step_to_level_damped_fading_with_the_outages_age(
    pair: tuple[int, int],
) -> None:
    """t = t_pull + r(a) (t_net - t0): the network's step over the last velocity, on the
    constraint line, on top of ``level_damped``'s answer, weighted by what the same return
    leaves at the outage's age; the measured beams hold."""
    level = DampedLevelEstimator(GEOMETRY, beam_sigma=0.01)
    proposal = np.array([2.3, 0.0, 0.05])  # a network's guess, off the constraint line
    stage = _damped(proposal)
    assert not stage.inline and stage.name == "missbeamnet_damped"
    for interval, age in ((1.0, None), (1.0, 1.0), (0.5, 2.0), (1.0, 10.0), (2.0, 30.0)):
        request = _level_request(pair, interval, age)
        t0 = _free(request, ConstrainedEstimator(GEOMETRY, 0.01).estimate(request))
        projected = ProjectedEstimator((stage.member,), (1.0,), GEOMETRY, 0.01, "p")
        t_net = _free(request, projected.estimate(request))
        t_pull = _free(request, level.estimate(request))
        out = stage.estimate(request)
        measured = list(request.measured)
        np.testing.assert_allclose(out[measured], request.beams[measured], atol=1e-12)
        share = reversion(interval if age is None else age, TAU)
        assert _free(request, out) == pytest.approx(t_pull + share * (t_net - t0), abs=1e-12)
    # an hour into an outage the network's step is gone: the answer is level_damped's
    late = _level_request(pair, 1.0, 3600.0)
    np.testing.assert_allclose(stage.estimate(late), level.estimate(late), atol=1e-12)


def test_the_damped_network_answers_a_batch_as_one_by_one_and_keeps_a_non_finite_answer() -> None:
    requests = [_level_request(p, 1.0, age) for p in PAIRS for age in (1.0, 5.0, 20.0)]
    stage = _damped(np.array([2.3, 0.0, 0.05]))
    np.testing.assert_allclose(
        stage.estimate_many(requests), [stage.estimate(r) for r in requests], atol=1e-12
    )
    # a network's NaN stays a NaN, even where its step no longer counts, for the chain to refuse
    broken = DampedNetworkEstimator(GEOMETRY, 0.01, member=Fixed(np.full(4, np.nan)))
    for age in (1.0, 3600.0):
        request = _level_request((0, 2), 1.0, age)
        assert not np.all(np.isfinite(broken.estimate(request)))


@pytest.mark.parametrize("pair", PAIRS)
def test_projection_keeps_a_consistent_estimate(pair: tuple[int, int]) -> None:
    beams = GEOMETRY.beams(np.array([1.5, 0.4, -0.1]))
    stage = ProjectedEstimator((Fixed(beams),), (1.0,), GEOMETRY, 0.1, "p")
    out = stage.estimate(RepairRequest.masking(np.empty((0, 4)), beams, pair))
    np.testing.assert_allclose(out, beams, atol=1e-12)


@pytest.mark.parametrize("pair", PAIRS)
def test_projection_moves_only_along_the_free_direction(pair: tuple[int, int]) -> None:
    truth = np.array([1.5, 0.4, -0.1])
    beams = GEOMETRY.beams(truth)
    proposal = beams + np.array([0.03, -0.02, 0.05, 0.01])  # inconsistent with the measured
    stage = ProjectedEstimator((Fixed(proposal),), (1.0,), GEOMETRY, 0.1, "p")
    out = stage.estimate(RepairRequest.masking(np.empty((0, 4)), beams, pair))
    measured = [i for i in range(4) if i not in pair]
    np.testing.assert_array_equal(out[measured], beams[measured])
    v_hat = GEOMETRY.least_squares(out)
    np.testing.assert_allclose(GEOMETRY.beams(v_hat), out, atol=1e-12)  # on the line
    n = constraint_line(GEOMETRY.matrix, pair).direction
    residual = v_hat - truth
    np.testing.assert_allclose(residual - (residual @ n) * n, 0.0, atol=1e-12)
    # the chosen point is the least-squares fit of the proposed missing beams along the line
    rows = GEOMETRY.matrix[list(pair)]

    def cost(t: float) -> float:
        return float(np.sum((rows @ (v_hat + t * n) - proposal[list(pair)]) ** 2))

    assert cost(0.0) <= min(cost(-1e-4), cost(1e-4))


@pytest.mark.parametrize("pair", PAIRS)
def test_blend_weighs_the_members_free_components_and_the_last_velocity(
    pair: tuple[int, int],
) -> None:
    previous = np.array([2.0, 0.0, 0.0])
    truth = np.array([2.1, 0.2, -0.05])
    other = np.array([1.9, -0.3, 0.1])
    beams = GEOMETRY.beams(truth)
    req = RepairRequest.masking(GEOMETRY.beams(previous)[None], beams, pair)
    n = constraint_line(GEOMETRY.matrix, pair).direction
    members = (Fixed(beams), Fixed(GEOMETRY.beams(other)))

    def free(stage: ProjectedEstimator) -> float:
        return float(GEOMETRY.least_squares(stage.estimate(req)) @ n)

    # each member alone is its projection: the truth's is exact, the other's is not
    t_truth, t_other = (free(ProjectedEstimator((m,), (1.0,), GEOMETRY, 0.1, "p")) for m in members)
    assert t_truth == pytest.approx(truth @ n, abs=1e-12)
    assert abs(t_other - truth @ n) > 0.01
    for weights in ((0.5, 0.2), (0.0, 0.0), (1.0, 0.0), (0.25, 0.75)):
        rest = 1.0 - sum(weights)
        expected = weights[0] * t_truth + weights[1] * t_other + rest * (previous @ n)
        assert free(ProjectedEstimator(members, weights, GEOMETRY, 0.1, "b")) == pytest.approx(
            expected, abs=1e-12
        )
    # with no weight on the members it is the constrained stage
    np.testing.assert_allclose(
        ProjectedEstimator(members, (0.0, 0.0), GEOMETRY, 0.1, "blend").estimate(req),
        ConstrainedEstimator(GEOMETRY, beam_sigma=0.01).estimate(req),
        atol=1e-12,
    )


@pytest.mark.parametrize(
    ("count", "weights"),
    [(1, (-0.1,)), (1, (1.5,)), (1, (float("nan"),)), (2, (0.6, 0.6)), (2, (0.5,)), (0, ())],
)
def test_blend_weights_that_are_not_convex_are_refused(
    count: int, weights: tuple[float, ...]
) -> None:
    members = tuple(Fixed(np.zeros(4)) for _ in range(count))
    with pytest.raises(ValueError, match="convex"):
        ProjectedEstimator(members, weights, GEOMETRY, 0.1, "blend")


def test_constrained_needs_one_row() -> None:
    with pytest.raises(NotEnoughHistoryError):
        ConstrainedEstimator(GEOMETRY, beam_sigma=0.01).estimate(
            RepairRequest.masking(np.empty((0, 4)), np.ones(4), (0, 1))
        )


def test_shipped_models_match_their_manifest_and_answer() -> None:
    manifest = read_manifest(models_dir())
    v = np.array([2.0, 0.1, 0.0])
    beams = GEOMETRY.beams(v)
    chain = build_chain(["missbeamnet_projected", "blend"], 0.01, InlineStageRunner())
    assert chain.unavailable == ()
    for name in network_names():
        stage = OnnxEstimator.load(name, models_dir(), manifest)
        assert stage.beam_sigma == manifest.stage(name).beam_sigma
        out = stage.estimate(RepairRequest.masking(np.tile(beams, (3, 1)), beams, (1, 2)))
        assert out[0] == beams[0] and out[3] == beams[3]
        assert np.all(np.isfinite(out))
        assert np.max(np.abs(out - beams)) < 0.05  # a steady vehicle is easy


def _copy_models(tmp_path: Path, name: str = "libeamsnet") -> dict[str, Any]:
    """The shipped manifest as raw JSON, with stage ``name``'s model files copied beside it."""
    manifest: dict[str, Any] = json.loads((models_dir() / MANIFEST).read_text())
    entry = manifest["stages"][name]
    parts = [p["file"] for p in entry.get("split", {}).values()]
    for file in (entry["file"], *parts):
        (tmp_path / file).write_bytes((models_dir() / file).read_bytes())
    (tmp_path / MANIFEST).write_text(json.dumps(manifest))
    return manifest


def _disabled(tmp_path: Path, name: str) -> list[MutableMapping[str, Any]]:
    with structlog.testing.capture_logs() as logs:
        chain = build_chain([name, "average"], 0.01, InlineStageRunner(), tmp_path)
    assert chain.unavailable == (name,)
    disabled = [e for e in logs if e["event"] == "repair.stage_disabled"]
    assert len(disabled) == 1
    assert disabled[0]["stage"] == name
    return disabled


def test_missing_model_disables_the_stage(tmp_path: Path) -> None:
    manifest = _copy_models(tmp_path)
    (tmp_path / manifest["stages"]["libeamsnet"]["file"]).unlink()
    (event,) = _disabled(tmp_path, "libeamsnet")
    assert event["path"].endswith("libeamsnet.onnx")
    assert "No such file" in event["reason"]


def test_missing_manifest_disables_networks_but_not_average(tmp_path: Path) -> None:
    with structlog.testing.capture_logs() as logs:
        chain = build_chain(["missbeamnet", "average"], 0.01, InlineStageRunner(), tmp_path)
    assert chain.unavailable == ("missbeamnet",)
    events = [e["event"] for e in logs]
    assert events.count("repair.stage_disabled") == 1
    assert events.count("repair.sigma_default") == 1


def test_sha256_mismatch_disables_the_stage(tmp_path: Path) -> None:
    manifest = _copy_models(tmp_path)
    path = tmp_path / manifest["stages"]["libeamsnet"]["file"]
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF
    path.write_bytes(bytes(data))
    (event,) = _disabled(tmp_path, "libeamsnet")
    assert "sha256" in event["reason"]


def test_corrupt_model_with_matching_sha_disables_the_stage(tmp_path: Path) -> None:
    manifest = _copy_models(tmp_path)
    path = tmp_path / manifest["stages"]["libeamsnet"]["file"]
    path.write_bytes(b"\x08\x07not an onnx graph at all" * 10)
    manifest["stages"]["libeamsnet"]["sha256"] = sha256_file(path)
    (tmp_path / MANIFEST).write_text(json.dumps(manifest))
    (event,) = _disabled(tmp_path, "libeamsnet")
    assert "onnxruntime cannot load" in event["reason"]


def test_mis_shaped_model_disables_the_stage(tmp_path: Path) -> None:
    onnx = pytest.importorskip("onnx")
    helper, tensor = onnx.helper, onnx.TensorProto

    manifest = _copy_models(tmp_path)
    inputs = [
        helper.make_tensor_value_info("history", tensor.FLOAT, ["batch", 3, 3]),
        helper.make_tensor_value_info("current", tensor.FLOAT, ["batch", 4]),
        helper.make_tensor_value_info("pair", tensor.FLOAT, ["batch", 6]),
    ]
    output = helper.make_tensor_value_info("missing", tensor.FLOAT, ["batch", 3])
    graph = helper.make_graph(
        [helper.make_node("ReduceSum", ["history"], ["missing"], axes=[1], keepdims=0)],
        "wrong",
        inputs,
        [output],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 11)])
    path = tmp_path / manifest["stages"]["libeamsnet"]["file"]
    onnx.save(model, str(path))
    manifest["stages"]["libeamsnet"]["sha256"] = sha256_file(path)
    (tmp_path / MANIFEST).write_text(json.dumps(manifest))
    (event,) = _disabled(tmp_path, "libeamsnet")
    assert "shape" in event["reason"]


def _with_blend(tmp_path: Path, entry: dict[str, Any]) -> None:
    manifest = _copy_models(tmp_path, "missbeamnet")
    manifest["stages"]["blend"] = {"beam_sigma": 0.03, **entry}
    (tmp_path / MANIFEST).write_text(json.dumps(manifest))


def test_blend_loads_its_members(tmp_path: Path) -> None:
    _with_blend(tmp_path, {"members": ["missbeamnet"], "weights": [0.5]})
    chain = build_chain(["blend"], 0.01, InlineStageRunner(), tmp_path)
    assert chain.unavailable == ()


@pytest.mark.parametrize(
    ("entry", "reason"),
    [
        ({"weights": [0.5]}, "blend members"),
        ({"members": ["nosuchnet"], "weights": [0.5]}, "blend members"),
        ({"members": ["missbeamnet", "missbeamnet"], "weights": [0.5, 0.5]}, "blend members"),
        ({"members": ["missbeamnet"]}, "blend weights"),
        ({"members": ["missbeamnet"], "weights": [1.5]}, "blend weights"),
        ({"members": ["missbeamnet"], "weights": ["0.5"]}, "blend weights"),
        ({"members": ["missbeamnet", "libeamsnet"], "weights": [0.5]}, "blend weights"),
        ({"members": ["missbeamnet", "libeamsnet"], "weights": [0.5, 0.2]}, "No such file"),
    ],
)
def test_blend_with_bad_members_or_weights_is_disabled(
    tmp_path: Path, entry: dict[str, Any], reason: str
) -> None:
    _with_blend(tmp_path, entry)
    (event,) = _disabled(tmp_path, "blend")
    assert reason in event["reason"]


def test_manifest_errors_are_model_errors(tmp_path: Path) -> None:
    (tmp_path / MANIFEST).write_text("{not json")
    with pytest.raises(ModelError):
        read_manifest(tmp_path)
    (tmp_path / MANIFEST).write_text(json.dumps({"format": 99, "stages": {}}))
    with pytest.raises(ModelError, match="format"):
        read_manifest(tmp_path)


def test_networks_on_another_beam_layout_are_flagged_once() -> None:
    janus = BeamGeometry.create("janus", 30.0)
    with structlog.testing.capture_logs() as logs:
        chain = build_chain(
            ["missbeamnet", "libeamsnet", "constrained"],
            0.01,
            InlineStageRunner(),
            geometry=janus,
        )
    assert chain.unavailable == ()
    mismatch = [e for e in logs if e["event"] == "repair.geometry_mismatch"]
    assert len(mismatch) == 1
    assert mismatch[0]["stages"] == ["missbeamnet", "libeamsnet"]
    assert "trained on another beam layout" in mismatch[0]["reason"]
    with structlog.testing.capture_logs() as logs:
        build_chain(["libeamsnet"], 0.01, InlineStageRunner(), geometry=GEOMETRY)
    assert not [e for e in logs if e["event"] == "repair.geometry_mismatch"]


@pytest.mark.parametrize("pair", PAIRS)
def test_constrained_solves_with_the_geometry_of_the_request(pair: tuple[int, int]) -> None:
    """Configured for the 20 deg paper layout, fed a 30 deg Janus head's beams: still exact."""
    janus = BeamGeometry.create("janus", 30.0)
    v = np.array([1.5, -0.4, 0.05])
    beams = janus.beams(v)
    req = RepairRequest.masking(np.tile(beams, (3, 1)), beams, pair, janus)
    for stage in (
        ConstrainedEstimator(GEOMETRY, beam_sigma=0.01),
        ProjectedEstimator(
            (AverageEstimator(beam_sigma=0.01),), (1.0,), GEOMETRY, 0.01, "projected"
        ),
    ):
        np.testing.assert_allclose(stage.estimate(req), beams, atol=1e-12)
    # without it the configured geometry is used, and its answer is wrong
    wrong = ConstrainedEstimator(GEOMETRY, beam_sigma=0.01).estimate(
        RepairRequest.masking(np.tile(beams, (3, 1)), beams, pair)
    )
    assert not np.allclose(wrong, beams, atol=1e-3)


def _recorded_requests(count: int) -> list[RepairRequest]:
    """Two-beam requests from trajectory 1's beams, every pair in turn."""
    trajectory = load_trajectory(1)
    beams = GEOMETRY.beams(trajectory.velocity[: count + 3].T).T
    return [
        RepairRequest.masking(beams[k : k + 3], beams[k + 3], PAIRS[k % len(PAIRS)])
        for k in range(count)
    ]


def test_a_split_network_answers_as_the_whole_bit_for_bit() -> None:
    manifest = read_manifest(models_dir())
    entry = manifest.stage("missbeamnet")
    assert entry.split is not None and entry.file is not None
    split = OnnxEstimator.load("missbeamnet", models_dir(), manifest)
    assert split.part is not None
    whole = OnnxEstimator("whole", 1.0, manifest.history, open_session(models_dir() / entry.file))
    rng = np.random.default_rng(3)
    noisy = [RepairRequest.masking(rng.normal(0, 1, (3, 4)), rng.normal(0, 1, 4), p) for p in PAIRS]
    for req in [*_recorded_requests(60), *noisy]:
        expected = whole.estimate(req)
        np.testing.assert_array_equal(split.estimate(req), expected)
        split.prepare(req.history)
        np.testing.assert_array_equal(split.estimate(req), expected)


def test_a_prepared_history_serves_only_that_history() -> None:
    """A repair finds the history part ready only for the history it was prepared with."""
    stage = OnnxEstimator.load("missbeamnet", models_dir(), read_manifest(models_dir()))
    part = stage.part
    assert part is not None
    first, second = _recorded_requests(2)
    fresh = stage.estimate(second)
    assert (part.ready_used, part.computed) == (0, 1)
    stage.prepare(first.history)
    prepared = stage.estimate(first)
    assert (part.ready_used, part.computed) == (1, 1)  # prepared, then served
    np.testing.assert_array_equal(stage.estimate(second), fresh)  # another history: run again
    assert (part.ready_used, part.computed) == (1, 2)
    # a history longer than the network reads: its last rows are the ones prepared
    longer = RepairRequest(np.vstack([np.ones(4), first.history]), first.beams, first.missing)
    stage.prepare(np.ones((2, 4)))  # too short for the network: nothing to prepare
    np.testing.assert_array_equal(stage.estimate(longer), prepared)
    assert (part.ready_used, part.computed) == (2, 2)


def test_the_last_two_prepared_histories_are_kept() -> None:
    stage = OnnxEstimator.load("missbeamnet", models_dir(), read_manifest(models_dir()))
    part = stage.part
    assert part is not None
    requests = _recorded_requests(3)
    for req in requests:
        stage.prepare(req.history)
    # the oldest went when the third came; each of the other two is served, as often as asked
    answers = [stage.estimate(req) for req in (*requests[1:], *requests[1:], requests[0])]
    assert (part.ready_used, part.computed) == (4, 1)
    stage.prepare(requests[2].history)  # already prepared: kept, not run again
    np.testing.assert_array_equal(stage.estimate(requests[2]), answers[1])
    assert (part.ready_used, part.computed) == (5, 1)


@pytest.mark.parametrize("name", ["missbeamnet", "libeamsnet", "outagenet"])
def test_a_network_told_to_stop_raises_instead_of_answering(name: str) -> None:
    stage = OnnxEstimator.load(name, models_dir(), read_manifest(models_dir()))
    (request,) = _recorded_requests(1)
    untold = stage.stop_token()
    np.testing.assert_array_equal(
        stage.estimate_many([request], untold)[0], stage.estimate(request)
    )
    told = stage.stop_token()
    told.terminate = True
    with pytest.raises(Exception, match="terminate"):
        stage.estimate_many([request], told)
    if stage.prepares:  # the history part, run ahead, is stopped the same way
        with pytest.raises(Exception, match="terminate"):
            stage.prepare(request.history, told)
        stage.estimate(request)  # nothing was kept of the stopped run
        assert stage.prepare_counts["ready"] == 0


def test_stages_built_on_one_network_share_it_and_stop_and_prepare_as_it_does() -> None:
    """The chain loads MissBeamNet once for every stage built on it: one session, one
    prepared history. Each of them runs as the network does: stopped when told, its history
    part worked out ahead (the counts are the network's, every stage's calls)."""
    members = read_manifest(models_dir()).stage("blend").members
    names = ["missbeamnet", "missbeamnet_projected", "missbeamnet_damped", *members, "blend"]
    network, projected, damped, *networks, blend = load_stages(names)
    assert isinstance(network, OnnxEstimator) and network.part is not None
    assert isinstance(projected, ProjectedEstimator) and projected.members == (network,)
    assert isinstance(damped, DampedNetworkEstimator) and damped.member is network
    assert isinstance(blend, ProjectedEstimator) and blend.members == tuple(networks)
    assert stoppable(blend) is blend
    request, other = _recorded_requests(2)
    for stage in (projected, damped):
        assert stoppable(stage) is stage and stage.prepares
        answer = stage.estimate(request)
        np.testing.assert_array_equal(stage.estimate_many([request], stage.stop_token())[0], answer)
        told = stage.stop_token()
        told.terminate = True
        with pytest.raises(Exception, match="terminate"):
            stage.estimate_many([request], told)
        with pytest.raises(Exception, match="terminate"):
            stage.prepare(other.history, told)
        ready = network.part.ready_used
        stage.prepare(request.history)
        np.testing.assert_array_equal(stage.estimate(request), answer)
        assert network.part.ready_used == ready + 1
        assert stage.prepare_counts == network.prepare_counts


def test_a_stage_built_on_a_stage_that_cannot_stop_is_not_stoppable() -> None:
    """The runner must not run it on the calling thread, where no deadline could stop it."""
    fixed = Fixed(GEOMETRY.beams(np.array([1.0, 0.0, 0.1])))
    assert stoppable(fixed) is None
    for stage in (
        DampedNetworkEstimator(GEOMETRY, 0.01, member=fixed),
        ProjectedEstimator((fixed,), (1.0,), GEOMETRY, 0.01, "p"),
    ):
        assert stoppable(stage) is None and not stage.prepares
        with pytest.raises(TypeError, match="stops"):
            stage.stop_token()


@pytest.mark.parametrize("which", ["history_part", "rest"])
def test_a_missing_or_altered_split_part_disables_the_stage(tmp_path: Path, which: str) -> None:
    manifest = _copy_models(tmp_path, "missbeamnet")
    part = tmp_path / manifest["stages"]["missbeamnet"]["split"][which]["file"]
    part.unlink()
    (event,) = _disabled(tmp_path, "missbeamnet")
    assert "No such file" in event["reason"] and part.name in event["reason"]
    # the other part in its place: the sha256 is the manifest's, the graph is not this part
    other = "rest" if which == "history_part" else "history_part"
    entry = manifest["stages"]["missbeamnet"]["split"]
    part.write_bytes((tmp_path / entry[other]["file"]).read_bytes())
    entry[which]["sha256"] = sha256_file(part)
    (tmp_path / MANIFEST).write_text(json.dumps(manifest))
    (event,) = _disabled(tmp_path, "missbeamnet")
    assert event["reason"].startswith(
        f"the {'history part' if which == 'history_part' else 'rest'}"
    )


@pytest.mark.parametrize(
    "name", ["missbeamnet", "libeamsnet", "missbeamnet_projected", "missbeamnet_damped"]
)
def test_a_batch_answers_as_its_requests_one_by_one(name: str) -> None:
    (stage,) = load_stages([name])
    assert isinstance(stage, Batching)
    requests = _recorded_requests(14)
    alone = np.array([stage.estimate(r) for r in requests])
    # a batch may take other kernels than one row: float32 rounding, not a different answer
    np.testing.assert_allclose(stage.estimate_many(requests), alone, rtol=0, atol=1e-6)


def test_a_stage_that_does_not_batch_answers_a_batch_one_by_one() -> None:
    stage = AverageEstimator(beam_sigma=0.01)
    assert not isinstance(stage, Batching)
    requests = _recorded_requests(4)
    expected = np.array([stage.estimate(r) for r in requests])
    np.testing.assert_array_equal(estimate_many(stage, requests), expected)
    assert estimate_many(stage, []).shape == (0, 4)


def test_a_batch_takes_the_prepared_histories_and_runs_the_others_together() -> None:
    stage = OnnxEstimator.load("missbeamnet", models_dir(), read_manifest(models_dir()))
    part = stage.part
    assert part is not None
    requests = _recorded_requests(5)
    alone = np.array([stage.estimate(r) for r in requests])
    assert (part.ready_used, part.computed) == (0, 5)
    stage.prepare(requests[1].history)
    stage.prepare(requests[3].history)
    np.testing.assert_allclose(stage.estimate_many(requests), alone, rtol=0, atol=1e-6)
    assert (part.ready_used, part.computed) == (2, 8)  # two prepared, three run in one batch
