"""Model-based repair that keeps the two measured beams as exact constraints.

Two measured beams are two linear equations ``A v = y`` in the three
velocity components, so the velocity lies on the line ``v = v_p + t n``:
``v_p = pinv(A) y`` (the point of the line nearest the origin) and ``n`` the
unit null direction of ``A`` (``n`` is orthogonal to ``v_p``). Only the
scalar ``t``, the velocity along ``n``, is unknown. It is taken from the most
recent velocity (the least-squares solution of the last complete history
row): ``t = n . v_{k-1}``, the orthogonal projection of the constant-velocity
prediction onto the line. (On validation trajectories the constant-velocity
prediction beat linear extrapolation, the mean of the window, and a
projection weighted by the acceleration covariance.) The missing beams are
then the forward model of the repaired velocity, so the four beams agree
exactly with it.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from dvlbridge.geometry import BeamGeometry
from dvlbridge.repair.base import (
    Array,
    Estimator,
    NotEnoughHistoryError,
    Preparing,
    RepairRequest,
    Stop,
    estimate_many,
    stoppable,
)

#: Rounding slack on a blend's total weight: weights written by hand or read back from a
#: manifest may sum a rounding error above 1.
SUM_SLACK = 1e-9


def convex_weights(weights: Sequence[float] | Array, *, slack: float = SUM_SLACK) -> bool:
    """Each weight >= 0 (NaN is not), and at most 1 in total (plus ``slack``)."""
    w = np.asarray(weights, dtype=np.float64)
    return bool(np.all(w >= 0.0) and w.sum() <= 1.0 + slack)


@dataclass(frozen=True)
class ConstraintLine:
    """``v = v_p + t n`` for one missing pair: ``v_p = solve @ measured_beams``."""

    solve: Array  # (3, 2) pseudo-inverse of the measured rows
    direction: Array  # (3,) unit null direction n


def constraint_line(matrix: Array, missing: tuple[int, int]) -> ConstraintLine:
    measured = [i for i in range(matrix.shape[0]) if i not in missing]
    rows = matrix[measured]
    n = np.cross(rows[0], rows[1])
    n = n / np.linalg.norm(n)
    solve = np.linalg.pinv(rows).astype(np.float64)
    return ConstraintLine(solve=solve, direction=n)


@dataclass(frozen=True, eq=False)
class ConstraintLines:
    """The constraint line of each missing pair for one geometry, computed once."""

    geometry: BeamGeometry
    _lines: dict[tuple[int, int], ConstraintLine] = field(default_factory=dict, repr=False)

    def line(self, missing: tuple[int, int]) -> ConstraintLine:
        if missing not in self._lines:
            self._lines[missing] = constraint_line(self.geometry.matrix, missing)
        return self._lines[missing]

    def point(self, request: RepairRequest) -> Array:
        """``v_p``: the point of the request's line nearest the origin."""
        measured: Array = self.line(request.missing).solve @ request.beams[list(request.measured)]
        return measured

    def complete(self, request: RepairRequest, t: float) -> Array:
        """The request's beams with the missing ones those of ``v_p + t n``."""
        velocity = self.point(request) + t * self.line(request.missing).direction
        out = request.beams.copy()
        missing = list(request.missing)
        out[missing] = self.geometry.matrix[missing] @ velocity
        return out

    def free_component(self, request: RepairRequest, estimate: Array) -> float:
        """The ``t`` of the velocity on the request's line whose missing beams are
        nearest (least squares) to ``estimate``'s."""
        missing = list(request.missing)
        rows = self.geometry.matrix[missing]
        slope = rows @ self.line(request.missing).direction
        offset = estimate[missing] - rows @ self.point(request)
        return float(slope @ offset / (slope @ slope))

    def last_component(self, request: RepairRequest) -> float:
        """``n . v_{k-1}``: the free component of the last complete history row."""
        previous = self.geometry.least_squares(request.history[-1])
        return float(self.line(request.missing).direction @ previous)


@dataclass(frozen=True, eq=False)
class _GeometryLines:
    """Constraint lines of the request's geometry (the DVL's, from its fixed leader), else
    of the configured one: a head whose beam angle is only known from its data still gets
    exact constraints."""

    default: BeamGeometry
    _by_matrix: dict[bytes, ConstraintLines] = field(default_factory=dict, repr=False)

    def __call__(self, request: RepairRequest) -> ConstraintLines:
        geometry = request.geometry or self.default
        key = geometry.matrix.tobytes()
        if key not in self._by_matrix:
            self._by_matrix[key] = ConstraintLines(geometry)
        return self._by_matrix[key]


@dataclass(frozen=True, eq=False)
class ConstrainedEstimator:
    """Measured beams as exact constraints, the free component from the last velocity."""

    geometry: BeamGeometry
    beam_sigma: float
    name: str = "constrained"
    lines: _GeometryLines = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "lines", _GeometryLines(self.geometry))

    @property
    def inline(self) -> bool:
        """A few (3, 4) array operations: bounded, microseconds."""
        return True

    def estimate(self, request: RepairRequest) -> Array:
        if len(request.history) < 1:
            raise NotEnoughHistoryError(self.name, 1, 0)
        lines = self.lines(request)
        return lines.complete(request, self.free_component(lines, request))

    def free_component(self, lines: ConstraintLines, request: RepairRequest) -> float:
        """The answer's ``t``: the last velocity's."""
        return lines.last_component(request)


#: ``level``'s pull: the fraction of the way to the velocity with the prior's heave the estimate
#: moves in one second. OutageNet's gain before training, per sample, chosen by
#: leave-one-recording-out on the 1 s recordings 1-11 (docs/networks.md).
LEVEL_GAIN_PER_S = 0.1
#: ``level_damped``'s time constant (s): the deviation of the free component from the velocity
#: with the mean heave decays as ``(1 + a / T) exp(-a / T)`` with the outage's age ``a``. Chosen
#: on trajectories 1-11, as recorded and resampled at 0.5 s and 2 s (docs/networks.md).
LEVEL_TIME_CONSTANT_S = 3.0
#: Below this ``|n_z|`` a constraint line is (nearly) horizontal: the heave does not fix a
#: velocity on it to pull towards (OutageNet's threshold).
MIN_HEAVE_DIRECTION = 0.05


def reversion(age_s: float, time_constant_s: float) -> float:
    """``r(a) = (1 + a / T) e^(-a / T)``: the share of a deviation a critically damped return
    leaves after ``age_s`` (1 at no age, 0 once it underflows in a long outage)."""
    x = max(0.0, age_s) / time_constant_s
    return (1.0 + x) * math.exp(-x)


def reversion_step(age_s: float, step_s: float, time_constant_s: float) -> float:
    """``r(a) / r(a - dt)`` of a critically damped return ``r(a) = (1 + a / T) e^(-a / T)`` (the
    share of a deviation left after ``a``; 1 at no age): the share of what was left ``step_s``
    before ``age_s`` that is left at it. In closed form, so that it stays finite in an outage
    of any length, where ``r`` itself underflows."""
    a, b = max(0.0, age_s), max(0.0, age_s - step_s)
    return (time_constant_s + a) / (time_constant_s + b) * math.exp((b - a) / time_constant_s)


def _interval(request: RepairRequest) -> float:
    """The request's ``interval_s``; 1 s when it does not know it."""
    return request.interval_s or 1.0


@dataclass(frozen=True, eq=False)
class HeavePull(ConstrainedEstimator, ABC):
    """``constrained`` with a heave prior that runs in time.

    A vehicle that flies level hardly moves along the DVL's vertical axis, or
    keeps moving along it as it has been: the request's ``heave_m_s``, the slow
    mean of the measured heave (none when the request does not carry it), is
    what a climb, a dive, a trim or a tilted mounting leaves there. Where the
    pair's constraint line is not horizontal it holds one velocity with that
    heave, at ``t_z = (h - v_p,z) / n_z``. The answer's free component is
    the last velocity's, ``t0``, pulled towards it: ``t0 + g (t_z - t0)``, the
    gain ``g`` the subclass's :meth:`gain`. Within an outage the history holds
    the repairs, so the pull repeats every sample and the estimate settles on
    that velocity instead of drifting with the last measured one. It is
    OutageNet's structure (:class:`dvlbridge_lab.training.networks.OutageNet`)
    without its learned correction, which did not earn its place on
    validation, with the pull in time instead of per sample, and towards the
    measured mean heave instead of none.
    """

    def free_component(self, lines: ConstraintLines, request: RepairRequest) -> float:
        t0 = lines.last_component(request)
        n_z = float(lines.line(request.missing).direction[2])
        if abs(n_z) <= MIN_HEAVE_DIRECTION:
            return t0
        t_z = ((request.heave_m_s or 0.0) - float(lines.point(request)[2])) / n_z
        return float(t0 + self.gain(request) * (t_z - t0))

    @abstractmethod
    def gain(self, request: RepairRequest) -> float:
        """The share of the way to the velocity with the mean heave this repair moves."""


@dataclass(frozen=True, eq=False)
class LevelEstimator(HeavePull):
    """The heave pull at a fixed rate per second: ``g = 1 - (1 - gain_per_s) ** dt`` for the
    request's ``interval_s`` ``dt`` (1 s when the request does not know it), the same rate
    per second whatever the DVL's sampling interval."""

    name: str = "level"
    gain_per_s: float = LEVEL_GAIN_PER_S

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0.0 <= self.gain_per_s < 1.0:
            raise ValueError(f"gain_per_s must be in [0, 1), got {self.gain_per_s}")

    def gain(self, request: RepairRequest) -> float:
        return float(1.0 - (1.0 - self.gain_per_s) ** _interval(request))


@dataclass(frozen=True, eq=False)
class DampedLevelEstimator(HeavePull):
    """The heave pull as a critically damped return: over an outage the deviation ``t - t_z``
    decays as ``r(a) = (1 + a / T) e^(-a / T)`` of the outage's age ``a``.

    Each repair moves ``g = 1 - r(a) / r(a - dt)`` of the way (:func:`reversion_step`), ``a`` the
    request's ``age_s`` and ``dt`` its ``interval_s`` (1 s when the request
    does not know it; ``a = dt``, a first repair, when it does not know its
    age), so the steps multiply to ``r(a)`` whatever the sampling interval. It
    starts flat (a first repair one second after a measured ensemble moves
    4.4 % of the way at 3 s), as the last velocity is the best guess at first,
    and returns faster than ``level``'s fixed pull later in an outage.
    """

    name: str = "level_damped"
    time_constant_s: float = LEVEL_TIME_CONSTANT_S

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0.0 < self.time_constant_s < math.inf:
            raise ValueError(f"time_constant_s must be a positive time, got {self.time_constant_s}")

    def gain(self, request: RepairRequest) -> float:
        return 1.0 - reversion_step(self.age(request), _interval(request), self.time_constant_s)

    @staticmethod
    def age(request: RepairRequest) -> float:
        """The request's outage age; a first repair's (its interval) when it does not know it."""
        return _interval(request) if request.age_s is None else request.age_s


class OnNetworks:
    """A stage built on networks (:meth:`networks`) that passes the chain's calls on to them,
    so that it runs as they do: on the calling thread, stopped at its deadline, when every
    one of them stops when told; and with their history parts worked out ahead. A network it
    shares with another stage of the chain (the chain loads each once) is prepared once for
    both, and its counts are both stages' calls."""

    def networks(self) -> tuple[Estimator, ...]:
        raise NotImplementedError

    @property
    def stops(self) -> bool:
        return all(stoppable(n) is not None for n in self.networks())

    def stop_token(self) -> Stop:
        """One :class:`~dvlbridge.repair.base.Stop` for every network's run in the call."""
        first = stoppable(self.networks()[0])
        if first is None or not self.stops:
            raise TypeError(f"{type(self).__name__}: not every network it is built on stops")
        return first.stop_token()

    def answers(self, requests: Sequence[RepairRequest], stop: Stop | None) -> list[Array]:
        """Each network's answers to ``requests``, one call each, stopped by ``stop``."""
        out = []
        for network in self.networks():
            net = stoppable(network)
            out.append(
                estimate_many(network, requests)
                if stop is None or net is None
                else net.estimate_many(requests, stop)
            )
        return out

    def _preparing(self) -> list[Preparing]:
        return [n for n in self.networks() if isinstance(n, Preparing) and n.prepares]

    @property
    def prepares(self) -> bool:
        return bool(self._preparing())

    @property
    def prepare_counts(self) -> dict[str, int]:
        counts = [n.prepare_counts for n in self._preparing()]
        return {key: sum(c[key] for c in counts) for key in ("ready", "computed")}

    def prepare(self, history: Array, stop: Stop | None = None) -> None:
        for network in self._preparing():
            net = stoppable(network)
            if stop is None or net is None:
                network.prepare(history)
            else:
                net.prepare(history, stop)


@dataclass(frozen=True, eq=False)
class DampedNetworkEstimator(DampedLevelEstimator, OnNetworks):
    """``level_damped`` plus a network's step, which fades as the outage ages.

    The network (``member``) proposes the missing beams; only the free
    component ``t_net`` they imply on the measured beams' constraint line is
    kept, so the measured beams hold by construction. Its step over the last
    velocity, ``t_net - t0``, is added to ``level_damped``'s answer, weighted
    by the share of a deviation the same critically damped return leaves:
    ``t = t_pull + r(a) (t_net - t0)``. A first repair (``r`` near 1) is the
    network's step plus a slight pull; ten seconds into an outage the step
    counts 15 % at ``T`` = 3 s, and the answer becomes ``level_damped``'s, so
    a network fed its own repairs cannot drift away with the outage. On the
    two pairs whose line is horizontal (no pull) it is the network's step
    fading onto ``constrained``. A non-finite answer of the network stays
    non-finite, for the chain to refuse.
    """

    member: Estimator = field(kw_only=True)
    name: str = "missbeamnet_damped"

    @property
    def inline(self) -> bool:
        """Its member is a network: it runs through the chain's runner."""
        return False

    def estimate(self, request: RepairRequest) -> Array:
        return self._with_step(request, self.member.estimate(request))

    def networks(self) -> tuple[Estimator, ...]:
        return (self.member,)

    def estimate_many(self, requests: Sequence[RepairRequest], stop: Stop | None = None) -> Array:
        """The network's answers in one call, then each request's combination."""
        (answers,) = self.answers(requests, stop)
        return np.array([self._with_step(r, a) for r, a in zip(requests, answers, strict=True)])

    def _with_step(self, request: RepairRequest, estimate: Array) -> Array:
        lines = self.lines(request)
        step = lines.free_component(request, estimate) - lines.last_component(request)
        share = reversion(self.age(request), self.time_constant_s)
        return lines.complete(request, self.free_component(lines, request) + share * step)


@dataclass(frozen=True, eq=False)
class ProjectedEstimator(OnNetworks):
    """Other stages' estimates, projected so the two measured beams hold exactly, and blended.

    A network's missing beams need not agree with the measured ones on one
    velocity; least squares over all four then lets the estimates pull the
    well-measured components. Keeping only the free component ``t_i`` each
    member's estimate implies removes that error. The answer's free
    component is ``sum_i w_i t_i + (1 - sum_i w_i) n . v_{k-1}``: one member
    of weight 1 is a plain projection; weights summing to less than 1 shrink
    the members towards the constrained stage (see
    :func:`dvlbridge_lab.training.blend.choose_blend`).
    """

    members: tuple[Estimator, ...]
    weights: tuple[float, ...]
    geometry: BeamGeometry
    beam_sigma: float
    name: str
    lines: _GeometryLines = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if (
            not self.members
            or len(self.weights) != len(self.members)
            or not convex_weights(self.weights)
        ):
            raise ValueError(
                f"{self.name}: weights {self.weights} for {len(self.members)} members are not "
                "a convex blend (each >= 0, at most 1 in total)"
            )
        object.__setattr__(self, "lines", _GeometryLines(self.geometry))

    @property
    def inline(self) -> bool:
        """Its members are networks: they run through the chain's runner."""
        return False

    def estimate(self, request: RepairRequest) -> Array:
        return self._project(request, [m.estimate(request) for m in self.members])

    def networks(self) -> tuple[Estimator, ...]:
        return self.members

    def estimate_many(self, requests: Sequence[RepairRequest], stop: Stop | None = None) -> Array:
        """Each member's answers in one call, then each request's projection."""
        answers = self.answers(requests, stop)
        return np.array([self._project(r, [a[i] for a in answers]) for i, r in enumerate(requests)])

    def _project(self, request: RepairRequest, estimates: Sequence[Array]) -> Array:
        """The blend of the members' ``estimates`` (one per member) of ``request``."""
        lines = self.lines(request)
        t = sum(
            w * lines.free_component(request, e)
            for w, e in zip(self.weights, estimates, strict=True)
        )
        rest = 1.0 - sum(self.weights)
        if rest > 1e-9:
            t += rest * lines.last_component(request)
        return lines.complete(request, float(t))
