"""Shadow scoring: every stage's error measured on the vehicle's own data (pure, sans-IO).

While all four beams are measured, the scorer asks each stage to repair a
pair whose values are known, and keeps the error:

* **one step**: round-robin over the six pairs, the pair is masked in the
  current ensemble, the history being the measured one;
* **shadow outages**: one pair at a time (rotating) stays masked for
  :attr:`ShadowSettings.outage_s` seconds. Each stage keeps its own shadow
  history, in which the masked pair holds that stage's own repairs, as the
  real history does in a dropout.

Errors are kept per (pair, outage age bucket, stage), the age being the time
since the pair was last measured (:data:`BUCKET_LABELS`), as exponentially
weighted moments with time constant :attr:`ShadowSettings.forget_s`, so the
scores follow the vehicle, the bottom and the sea state.

**Priors.** Each stage may come with its validation beam RMSE per age bucket
(``priors``: the manifest's ``age_beam_rmse``, the same quantity the cells hold,
measured on the validation recordings). Until a cell holds
:attr:`ShadowSettings.prior_samples` shadow samples, a stage's error there in the trust
rule is that prior (or, without one, its age-blind ``beam_sigma``). The priors may also
come per sampling interval (:class:`ShadowPriors`, the manifest's
``age_beam_rmse_by_interval``): a network degrades per sample while the buckets are
in seconds, so a stage's error at an age depends on how often the vehicle samples.
Once the scorer knows the vehicle's interval (the median of the last
:data:`INTERVALS_KEPT` intervals between measured ensembles), it takes the priors of
the nearest interval measured, on a log scale; until then, those of every interval
pooled.

**The trust rule** (:meth:`ShadowScorer.untrusted`). Walking the chain
backwards, each stage is compared with every later stage that is itself
trusted (any of them would answer in its place). Against each of them, on the
samples both answered in this (pair, age) cell (or, where the pair's cell holds
fewer than ``min_samples`` effective samples, in every pair's cells at this age):

* the shadow evidence is *significant* when the weighted effective sample count
  is at least ``min_samples`` and the mean of the paired difference of squared
  errors ``d = e_i^2 - e_j^2`` is more than ``z`` standard errors from zero, either
  way, the count being deflated for the lag-one autocorrelation of ``d``
  (``n (1 - rho) / (1 + rho)``: errors within a shadow outage are strongly
  correlated);
* where it is, stage i is worse when ``d`` is positive and its shadow RMSE exceeds
  the other's by the factor ``shadow_margin``;
* where it is not, stage i is worse when its prior RMSE in this bucket exceeds the
  other's by the factor ``margin`` (no prior for either: not worse).

A stage worse than one of the later trusted stages is untrusted.

**The sigma** (:meth:`ShadowScorer.sigma`) of a stage's answer is its error in the
request's cell scaled by the request's agitation: each cell also keeps every
sample's squared error over ``f^2 + a``, and the sigma's square is that mean
times the request's own ``f^2 + a`` (:meth:`ShadowScorer.scale`: ``a`` is the
:func:`agitation` of the last rows, the mean square change per sample of the velocity
the two measured beams show, plus their :func:`drift` since the last measured
ensemble, the one the outage's age runs from; ``f``
:attr:`ShadowSettings.agitation_floor_m_s`), as a Student predictive: the prior (the
manifest's ``age_scaled_rmse``, the same quantity on the validation recordings)
counts as :attr:`ShadowSettings.prior_dof` samples beside the cell's independent
ones, and the estimate is widened by how few they are.

The scorer never times anything and owns no thread: :meth:`ShadowScorer.observe`
returns a :class:`ShadowRound`, one stage call per :meth:`ShadowRound.step` (the
round's seven masked requests in one batch), which the caller runs when no real
repair is waiting, and may abandon.
"""

from __future__ import annotations

import bisect
import itertools
import math
import statistics
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
import numpy.typing as npt

from dvlbridge.geometry import BeamGeometry, paper_geometry
from dvlbridge.repair.base import (
    HISTORY,
    PAIRS,
    Array,
    Estimator,
    RepairRequest,
    estimate_many,
)

#: Outage-age buckets (seconds since the pair was last measured) and their upper edges;
#: the last bucket also takes every longer outage.
BUCKET_LABELS = ("1", "2-5", "6-10", "11-30")
BUCKET_EDGES_S = (1.5, 5.5, 10.5)


def age_bucket(age_s: float) -> int:
    """Index into :data:`BUCKET_LABELS` of an outage age (s)."""
    return bisect.bisect_left(BUCKET_EDGES_S, age_s)


#: Intervals between measured ensembles whose median is the vehicle's sampling interval.
INTERVALS_KEPT = 9
#: The geometry of a request that carries none (the shipped networks' layout).
_PAPER = paper_geometry()


#: Priors of each stage: one value per age bucket (stage -> values).
PriorTable = Mapping[str, Sequence[float]]
#: Four beam velocities as plain floats.
Beams = tuple[float, ...]
#: The agitation the scaled priors are per unit of (:class:`ShadowPriors`, the manifest's
#: ``agitation``): :func:`agitation` plus :func:`drift` (:meth:`ShadowScorer.scale`).
#: Tables measured per unit of another are not scaled.
AGITATION = "steps+drift"


@dataclass(frozen=True)
class ShadowPriors:
    """Each stage's validation beam RMSE per age bucket (stage -> one value per bucket):
    every sampling interval pooled, and per sampling interval measured (seconds -> ...).

    ``scaled`` and ``scaled_by_interval`` (optional) hold the same per unit of agitation: the
    root of the mean of each squared error over its request's ``f^2 + a``
    (:meth:`ShadowScorer.scale`), measured with the agitation floor ``floor_m_s`` and the
    agitation named ``agitation``. A scorer with another floor, or none, or tables per unit
    of another agitation than :data:`AGITATION`, cannot scale them and uses the RMSE
    instead, as it does at an interval (one of ``by_interval``) that ``scaled_by_interval``
    lacks."""

    pooled: PriorTable = field(default_factory=dict)
    by_interval: Mapping[float, PriorTable] = field(default_factory=dict)
    scaled: PriorTable = field(default_factory=dict)
    scaled_by_interval: Mapping[float, PriorTable] = field(default_factory=dict)
    floor_m_s: float | None = None
    agitation: str | None = None

    def nearest(self, interval_s: float) -> float | None:
        """The measured interval nearest to ``interval_s`` on a log scale (None: the pooled
        priors apply, the interval being unknown (infinite) or no interval measured)."""
        if not self.by_interval or not 0.0 < interval_s < math.inf:
            return None
        return min(self.by_interval, key=lambda k: abs(math.log(k / interval_s)))

    def at(self, key: float | None) -> PriorTable:
        return self.pooled if key is None else self.by_interval[key]

    def scaled_at(self, key: float | None) -> PriorTable:
        return self.scaled if key is None else self.scaled_by_interval.get(key, {})


@dataclass(frozen=True)
class ShadowSettings:
    outage_s: float = 30.0  # length of one shadow outage
    forget_s: float = 600.0  # time constant of the exponential forgetting
    prior_samples: float = 5.0  # shadow samples before they replace the prior error
    min_samples: float = 20.0  # effective samples before the shadow evidence can decide
    z: float = 1.0  # standard errors of the paired difference: significant shadow evidence
    # (chosen by leave-one-recording-out, networks retrained per fold: docs/repair.md)
    margin: float = 1.2  # prior RMSE ratio beyond which a stage is untrusted (validation)
    # the same for the shadow RMSE where its evidence is significant (leave-one-recording-out)
    shadow_margin: float = 1.1
    max_gap_s: float = 5.0  # a longer gap between measured ensembles restarts the shadows
    # sigma scaled by each request's agitation (ShadowScorer.scale), this floor (m/s) under
    # it (None: the cell's RMSE alone; chosen by leave-one-recording-out)
    agitation_floor_m_s: float | None = 0.006
    # degrees of freedom the prior is worth in the sigma (Student predictive: more than 2)
    prior_dof: float = 3.0

    def __post_init__(self) -> None:
        if not self.prior_dof > 2.0:
            raise ValueError(f"prior_dof must be more than 2, not {self.prior_dof}")


@dataclass(eq=False)
class _Means:
    """Exponentially weighted sums of one value per stage: its weights and the weighted sum."""

    shape: tuple[int, ...]
    w: Array = field(init=False)  # sum of weights
    s1: Array = field(init=False)  # weighted sum of x
    #: The sums, in what several cells pool.
    TOTALS: ClassVar[tuple[str, ...]] = ("w", "s1")

    def __post_init__(self) -> None:
        for name in self.TOTALS:
            setattr(self, name, np.zeros(self.shape))

    def decay(self, f: float) -> None:
        self.w *= f
        self.s1 *= f

    def add(self, x: Array) -> None:
        """Add one sample wherever ``x`` is finite."""
        ok = np.isfinite(x)
        self.w += ok
        self.s1 += np.where(ok, x, 0.0)


#: The largest lag-one autocorrelation an effective count is deflated for.
_MAX_RHO = 0.99
#: A variance below this times the mean squared is rounding (of equal values), not a spread.
_RESOLVED = 1e-9


@dataclass(eq=False)
class _Moments(_Means):
    """The same, with the second moments and lag-one products the evidence needs."""

    w2: Array = field(init=False)  # sum of squared weights
    s2: Array = field(init=False)  # weighted sum of x^2
    lag_w: Array = field(init=False)  # weights of the lag-one products
    lag: Array = field(init=False)  # weighted sum of x_k x_{k-1}
    last: Array = field(init=False)  # the previous x (NaN: none)
    TOTALS: ClassVar[tuple[str, ...]] = ("w", "w2", "s1", "s2", "lag_w", "lag")

    def __post_init__(self) -> None:
        super().__post_init__()
        self.last = np.full(self.shape, np.nan)

    def decay(self, f: float) -> None:
        for name in ("w", "s1", "s2", "lag_w", "lag"):
            getattr(self, name)[...] *= f
        self.w2 *= f * f

    def add(self, x: Array) -> None:
        ok = np.isfinite(x)
        v = np.where(ok, x, 0.0)
        self.w += ok
        self.w2 += ok
        self.s1 += v
        self.s2 += v * v
        chained = ok & np.isfinite(self.last)
        self.lag_w += chained
        self.lag += np.where(chained, v * self.last, 0.0)  # NaN where not chained: dropped
        self.last = np.where(ok, x, self.last)

    def evidence(self) -> tuple[Array, Array, Array]:
        """(mean, standard error, effective count) of each entry."""
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = self.s1 / self.w
            var = np.maximum(self.s2 / self.w - mean * mean, 0.0)
            n = self.w * self.w / self.w2
            rho = (self.lag / self.lag_w - mean * mean) / var
            rho = np.clip(np.where(np.isnan(rho), 0.0, rho), 0.0, _MAX_RHO)
            se = np.sqrt(var / (n * (1.0 - rho) / (1.0 + rho)))
        return mean, se, np.where(np.isnan(n), 0.0, n)

    def independent(self, i: int) -> tuple[float, float]:
        """(mean, independent samples) of entry ``i``: the effective count deflated for the
        lag-one autocorrelation, ``n (1 - rho) / (1 + rho)`` (0 without a sample). Plain
        floats: it runs on every repair's path."""
        w, w2, s1, s2 = (float(a[i]) for a in (self.w, self.w2, self.s1, self.s2))
        if w <= 0.0:
            return 0.0, 0.0
        mean = s1 / w
        var = max(s2 / w - mean * mean, 0.0)
        lag_w = float(self.lag_w[i])
        rho = 0.0
        if var > _RESOLVED * mean * mean and lag_w > 0.0:  # else rounding, not a variance
            rho = min(max((float(self.lag[i]) / lag_w - mean * mean) / var, 0.0), _MAX_RHO)
        return mean, w * w / w2 * (1.0 - rho) / (1.0 + rho)


@dataclass(eq=False)
class _Cell:
    """The errors of every stage for one (pair, age bucket)."""

    stages: int
    time_s: float | None = None
    squared: _Means = field(init=False)  # mean squared error of the two estimated beams
    paired: _Moments = field(init=False)  # d[i, j] = e_i^2 - e_j^2
    scaled: _Moments = field(init=False)  # the squared error over its request's agitation
    #: The moments, in what several cells pool.
    MOMENTS: ClassVar[tuple[str, ...]] = ("squared", "paired", "scaled")

    def __post_init__(self) -> None:
        self.squared = _Means((self.stages,))
        self.paired = _Moments((self.stages, self.stages))
        self.scaled = _Moments((self.stages,))

    def add(self, time_s: float, squared: Array, forget_s: float, scale: float) -> None:
        """One target's squared errors (one per stage), ``scale`` its request's agitation."""
        if self.time_s is not None:
            f = math.exp(-max(0.0, time_s - self.time_s) / forget_s)
            for name in self.MOMENTS:
                getattr(self, name).decay(f)
        self.time_s = time_s
        self.squared.add(squared)
        self.paired.add(squared[:, None] - squared[None, :])
        self.scaled.add(squared / scale)


#: How a round asks one stage all its requests: (n, 4) answers, in order.
StageCall = Callable[[Estimator, Sequence[RepairRequest]], Array]


@dataclass(frozen=True)
class _Target:
    """One masked request of a round, asked of every stage: where its errors go."""

    pair: int  # index into PAIRS
    age_s: float  # outage age of the request
    outage: int | None  # the shadow outage it steps (its pair index), None for a one-step
    heave_m_s: float | None  # the mean measured heave its request carries
    reference: Beams  # the beams last measured before its pair was masked (its drift's start)


@dataclass(eq=False)
class _ShadowOutage:
    """One pair kept masked: since when, and each stage's history of its own repairs."""

    start_s: float  # when the pair was last measured
    histories: list[deque[Array]]
    heave_m_s: float | None  # the mean measured heave then: a real outage's stays as it was
    reference: Beams  # the beams measured then


class ShadowRound:
    """The shadow work of one ensemble: one stage per :meth:`step`, asked every masked
    request of the round in one call, then the trust verdicts the next repair will want.

    A measured ensemble's round (:meth:`ShadowScorer.observe`) has the stage calls
    and then the verdicts of the six pairs; a repaired one's
    (:meth:`ShadowScorer.after_repair`) only the verdict of the dropout's next repair.
    Each call's requests are built in its step, so that observing an ensemble costs
    its caller almost nothing: the histories a round reads change only when it is
    recorded, at the end of its calls."""

    def __init__(
        self,
        scorer: ShadowScorer,
        time_s: float,
        beams: Array,
        targets: Sequence[tuple[_Target, Sequence[Iterable[Array]]]],
        verdicts: Sequence[tuple[tuple[int, int], float]] = (),
        *,
        geometry: BeamGeometry | None = None,
        interval_s: float | None = None,
    ) -> None:
        """``verdicts``: the (pair, outage age) whose verdicts the round works out last;
        ``geometry`` and ``interval_s`` (since the previous ensemble): the ensemble's, which
        its masked requests carry as a real one would."""
        self._scorer = scorer
        self.time_s = time_s
        self.beams = beams
        self.geometry = geometry
        self.interval_s = interval_s
        self.targets = tuple(t for t, _ in targets)
        self._histories = tuple(histories for _, histories in targets)
        self._jobs = deque(range(len(scorer.names)) if targets else ())
        self._verdicts = deque(verdicts)
        #: Mean squared error of the two estimated beams, per target and stage (NaN: none).
        self.errors = np.full((len(self.targets), len(scorer.names)), np.nan)
        #: (target, stage) -> the stage's shadow-history row (its repair of the masked pair).
        self.rows: dict[tuple[int, int], Array] = {}
        #: (target, beam): whether the beam is masked, so estimated.
        self._estimated = np.zeros((len(self.targets), len(beams)), dtype=bool)
        for t, target in enumerate(self.targets):
            self._estimated[t, list(PAIRS[target.pair])] = True
        #: Each target's agitation scale (:meth:`ShadowScorer.scale`), from its first call's
        #: requests: every stage's history holds the same measured beams.
        self.scales: Array | None = None

    @property
    def pending(self) -> int:
        return len(self._jobs) + len(self._verdicts)

    def step(self) -> bool:
        """Run the next stage's call, or after the last, work out the next verdict; ``False``
        once nothing was left to do (the calls are recorded after the last of them)."""
        if not self._jobs:
            if not self._verdicts:
                return False
            self._scorer.untrusted(*self._verdicts.popleft())
            return True
        stage = self._jobs.popleft()
        requests = [
            RepairRequest.masking(
                np.array(histories[stage]),
                self.beams,
                PAIRS[target.pair],
                self.geometry,
                interval_s=self.interval_s,
                heave_m_s=target.heave_m_s,
                age_s=target.age_s,
            )
            for target, histories in zip(self.targets, self._histories, strict=True)
        ]
        if self.scales is None:
            targets = zip(requests, self.targets, strict=True)
            self.scales = np.array([self._scorer.scale(r, t.reference) for r, t in targets])
        out, usable = self._scorer.call(stage, requests, self._estimated)
        repaired = np.where(self._estimated, out, self.beams)
        # the mean of the two estimated beams' squared errors
        self.errors[usable, stage] = np.square(repaired - self.beams)[usable].sum(axis=1) / 2
        for t in np.flatnonzero(usable):
            self.rows[(int(t), stage)] = repaired[t]
        if not self._jobs:
            self._scorer.record(self)
        return True

    def run(self) -> None:
        while self.step():
            pass

    def abandon(self) -> None:
        """Drop the rest of the round (a real repair is waiting): the shadow outages restart
        (unless only the verdicts were left to work out)."""
        self._verdicts.clear()
        if self._jobs:
            self._jobs.clear()
            self._scorer.restart()


class ShadowScorer:
    """Per-stage shadow errors by (pair, outage age) on the measured ensembles; trust and sigma."""

    def __init__(
        self,
        stages: Sequence[Estimator],
        settings: ShadowSettings | None = None,
        *,
        priors: ShadowPriors | Mapping[str, Sequence[float]] | None = None,
        call: StageCall = estimate_many,
    ) -> None:
        self.settings = settings or ShadowSettings()
        self._stages = tuple(stages)
        self.names = tuple(s.name for s in self._stages)
        self._priors = priors if isinstance(priors, ShadowPriors) else ShadowPriors(priors or {})
        keys = (None, *self._priors.by_interval)
        self._prior_tables = {k: _prior_table(self.names, self._priors.at(k)) for k in keys}
        floor = self.settings.agitation_floor_m_s
        scalable = (
            floor is not None
            and self._priors.floor_m_s == floor
            and self._priors.agitation == AGITATION
        )
        self._scaled_tables = {
            k: _prior_table(self.names, self._priors.scaled_at(k) if scalable else {}) for k in keys
        }
        self._sigma = np.array([[s.beam_sigma] for s in self._stages], dtype=np.float64)
        #: The sampling interval whose priors are in use (None: the pooled priors).
        self.prior_interval_s: float | None = None
        #: (stage, bucket): the validation beam RMSE, NaN where the stage has no prior.
        self._prior_rmse = self._prior_tables[None]
        #: (stage, bucket): the error until the shadow has samples: the prior, else beam_sigma.
        self._prior_mse = _prior_mse(self._prior_rmse, self._sigma)
        #: (stage, bucket): the validation RMSE per unit of agitation, NaN where unknown.
        self._prior_scaled = self._scaled_tables[None]
        self._call = call
        # [pair][bucket]
        self._cells = [[_Cell(len(self._stages)) for _ in BUCKET_LABELS] for _ in PAIRS]
        self._measured: deque[Array] = deque(maxlen=HISTORY)
        self._last_time: float | None = None
        #: When the last measured ensemble came, and its beams (kept across interruptions:
        #: outage ages, and the drift of a repair's measured beams since).
        self.last_measured_s: float | None = None
        self.last_measured: Beams | None = None
        self._turn = 0  # round-robin position of the one-step pair
        self._outages: list[_ShadowOutage | None] = [None] * len(PAIRS)
        self._open: ShadowRound | None = None
        #: Stage calls that raised or returned unusable values, per stage.
        self.failures = dict.fromkeys(self.names, 0)
        #: Rounds recorded; the cells (and so the trust rule's verdicts) change only when it grows.
        self.rounds = 0
        self.abandoned = 0
        self._interval_s = math.inf  # the vehicle's sampling interval (median of the last ones)
        self._intervals: deque[float] = deque(maxlen=INTERVALS_KEPT)
        # the trust rule's verdicts per (pair, age bucket), and every pair's cells pooled per
        # bucket: both hold until the next round is recorded
        self._verdicts: dict[tuple[tuple[int, int], int], frozenset[str]] = {}
        self._pooled_cells: dict[int, _Cell] = {}
        self._pooled_evidence: dict[int, tuple[Array, Array, Array]] = {}

    # -- observing -------------------------------------------------------------------------

    def observe(
        self,
        time_s: float,
        beams: Array,
        geometry: BeamGeometry | None = None,
        heave_m_s: float | None = None,
    ) -> ShadowRound:
        """A measured ensemble (four finite beams) at ``time_s``: the shadow work it brings.
        ``geometry`` is the ensemble's (a real request's), else the stages' default;
        ``heave_m_s`` the mean measured heave before it, which a real request would carry.

        An unfinished earlier round is abandoned first."""
        if beams.shape != (4,) or not np.all(np.isfinite(beams)):
            raise ValueError("observe takes the four measured beams")
        if self._open is not None:
            self._open.abandon()
        previous = self._last_time
        if previous is not None and not 0.0 < time_s - previous <= self.settings.max_gap_s:
            self.interrupt()
            previous = None
        self._last_time = self.last_measured_s = time_s
        reference, self.last_measured = self.last_measured, tuple(beams.tolist())
        targets: list[tuple[_Target, Sequence[Iterable[Array]]]] = []
        if previous is not None:
            self._intervals.append(time_s - previous)
            self._interval_s = statistics.median(self._intervals)
            self._use_priors(self._priors.nearest(self._interval_s))
        if len(self._measured) == HISTORY and previous is not None and reference is not None:
            pair = self._turn % len(PAIRS)
            self._turn += 1
            measured = np.array(self._measured)
            one_step = _Target(pair, time_s - previous, None, heave_m_s, reference)
            targets.append((one_step, [measured] * len(self._stages)))
            targets += self._outage_targets(time_s, previous, heave_m_s, reference)
        self._measured.append(beams.copy())
        # a dropout starting with the next ensemble: its age would be the last interval
        verdicts = [(pair, self._interval_s) for pair in PAIRS] if targets else []
        self._open = ShadowRound(
            self,
            time_s,
            beams.copy(),
            targets,
            verdicts,
            geometry=geometry,
            interval_s=None if previous is None else time_s - previous,
        )
        return self._open

    def after_repair(self, pair: tuple[int, int], time_s: float) -> ShadowRound:
        """The work a repair of ``pair`` at ``time_s`` brings: the verdict for the next
        ensemble of the dropout, one interval older."""
        age = self.age(time_s) + self._interval_s
        return ShadowRound(self, time_s, np.full(4, np.nan), [], [(pair, age)])

    def _use_priors(self, key: float | None) -> None:
        """Take the priors of sampling interval ``key`` (None: every interval pooled)."""
        if key == self.prior_interval_s:
            return
        self.prior_interval_s = key
        self._prior_rmse = self._prior_tables[key]
        self._prior_mse = _prior_mse(self._prior_rmse, self._sigma)
        self._prior_scaled = self._scaled_tables[key]
        self._verdicts.clear()

    def _outage_targets(
        self, time_s: float, previous: float, heave_m_s: float | None, reference: Beams
    ) -> list[tuple[_Target, Sequence[Iterable[Array]]]]:
        """One step of each pair's shadow outage (restarting those that have run their length,
        from the ensemble measured at ``previous``, whose beams are ``reference``): the target
        and each stage's history."""
        out: list[tuple[_Target, Sequence[Iterable[Array]]]] = []
        for p, running in enumerate(self._outages):
            outage = running
            if outage is None or time_s - outage.start_s > self.settings.outage_s:
                outage = _ShadowOutage(
                    previous,
                    [deque(self._measured, maxlen=HISTORY) for _ in self._stages],
                    heave_m_s,
                    reference,
                )
                self._outages[p] = outage
            target = _Target(p, time_s - outage.start_s, p, outage.heave_m_s, outage.reference)
            out.append((target, outage.histories))
        return out

    def call(
        self, index: int, requests: Sequence[RepairRequest], estimated: npt.NDArray[np.bool_]
    ) -> tuple[Array, npt.NDArray[np.bool_]]:
        """One stage's (n, 4) answers to ``requests`` and whether each is usable: finite
        where ``estimated`` (n, 4). The unusable ones are counted as failures: all of them
        when the call raised or answered the wrong shape."""
        try:
            out = np.asarray(self._call(self._stages[index], requests), dtype=np.float64)
        except Exception:  # a failing stage is scored as absent, never a crash
            out = np.full(1, np.nan)
        if out.shape != estimated.shape:
            out = np.full(estimated.shape, np.nan)
        usable: npt.NDArray[np.bool_] = np.all(np.isfinite(out) | ~estimated, axis=1)
        self.failures[self.names[index]] += int(np.count_nonzero(~usable))
        return out, usable

    def record(self, finished: ShadowRound) -> None:
        """Keep a completed round's errors and advance the shadow histories."""
        self._open = None
        if not finished.targets:
            return
        self.rounds += 1
        self._verdicts.clear()
        self._pooled_cells.clear()
        self._pooled_evidence.clear()
        for t, target in enumerate(finished.targets):
            cell = self._cells[target.pair][age_bucket(target.age_s)]
            scale = 1.0 if finished.scales is None else float(finished.scales[t])
            cell.add(finished.time_s, finished.errors[t], self.settings.forget_s, scale)
            outage = None if target.outage is None else self._outages[target.outage]
            if outage is not None:
                for i, history in enumerate(outage.histories):
                    history.append(finished.rows.get((t, i), finished.beams))

    def restart(self) -> None:
        """Start new shadow outages at the next measured ensemble."""
        self.abandoned += 1
        self._open = None
        self._outages = [None] * len(PAIRS)

    def interrupt(self) -> None:
        """The measured sequence broke (a real dropout, a gap, a reset): the shadows restart."""
        self._measured.clear()
        self._outages = [None] * len(PAIRS)
        self._last_time = None

    # -- using the scores ------------------------------------------------------------------

    @property
    def sampling_interval_s(self) -> float:
        """The vehicle's sampling interval as the scorer sees it (infinite until it knows)."""
        return self._interval_s

    def age(self, time_s: float) -> float:
        """Outage age at ``time_s``: the time since the last measured ensemble (infinite when
        none was seen, which takes the longest-outage bucket)."""
        if self.last_measured_s is None:
            return math.inf
        return max(0.0, time_s - self.last_measured_s)

    def _mse(self, moments: _Means, bucket: int) -> Array:
        """Mean squared error per stage: the prior until ``prior_samples`` shadow samples."""
        with np.errstate(invalid="ignore", divide="ignore"):
            shadow = moments.s1 / moments.w
        prior = self._prior_mse[:, bucket]
        out: Array = np.where(moments.w >= self.settings.prior_samples, shadow, prior)
        return out

    def scale(self, request: RepairRequest, reference: Beams | None = None) -> float:
        """The request's agitation, the square of the floor plus its :func:`agitation` and
        its :func:`drift` since ``reference``, by default the last measured ensemble's beams
        (a real repair's outage runs from it); 1 without a floor: no scaling. Either alone
        can miss what the other sees: the drift, a vehicle whose measured beams have come
        back to where they were while it is still turning; the change per sample, how far a
        long outage has gone."""
        floor = self.settings.agitation_floor_m_s
        if floor is None:
            return 1.0
        start = self.last_measured if reference is None else reference
        return floor * floor + agitation(request) + drift(request, start)

    def sigma(self, stage: str, request: RepairRequest, age_s: float) -> float:
        """The beam sigma of ``stage``'s answer to ``request``, a Student predictive: the
        prior worth ``prior_dof`` (nu0) samples and the cell's ``nu`` independent samples of
        the squared error per unit of agitation (mean m), times the request's agitation s,

            sigma^2 = (nu0 p + nu m s) / (nu0 + nu - 2),

        the prior p being the stage's scaled prior times s, else (no scaled prior, or another
        floor) its prior RMSE squared, else its ``beam_sigma`` squared. Without a floor, s is
        1 and m the cell's mean squared error. The ``- 2`` is what a variance estimated from
        few samples needs to be right on average in the normalised error: a cell early in a
        recording, or holding a handful of shadow outages, widens the covariance."""
        bucket = age_bucket(age_s)
        cell = self._cells[PAIRS.index(request.missing)][bucket]
        i = self.names.index(stage)
        s = self.scale(request)
        scaled = float(self._prior_scaled[i, bucket])
        prior = scaled * scaled * s if math.isfinite(scaled) else float(self._prior_mse[i, bucket])
        mean, nu = cell.scaled.independent(i)
        nu0 = self.settings.prior_dof
        return math.sqrt((nu0 * prior + nu * mean * s) / (nu0 + nu - 2.0))

    def sigma_samples(self, stage: str, pair: tuple[int, int], age_s: float) -> float:
        """The independent shadow samples (``nu``) behind :meth:`sigma` for this pair and age."""
        cell = self._cells[PAIRS.index(pair)][age_bucket(age_s)]
        return cell.scaled.independent(self.names.index(stage))[1]

    def rmse(self, stage: str, pair: tuple[int, int], age_s: float) -> float:
        """The stage's estimated-beam RMSE for this pair and outage age (or its prior)."""
        bucket = age_bucket(age_s)
        cell = self._cells[PAIRS.index(pair)][bucket]
        return math.sqrt(float(self._mse(cell.squared, bucket)[self.names.index(stage)]))

    def samples(self, stage: str, pair: tuple[int, int], age_s: float) -> float:
        """The (forgetting-weighted) shadow samples behind :meth:`rmse`."""
        cell = self._cells[PAIRS.index(pair)][age_bucket(age_s)]
        return float(cell.squared.w[self.names.index(stage)])

    def pooled_rmse(self, stage: str, *, scaled: bool = False) -> tuple[float, ...]:
        """The stage's shadow RMSE in each age bucket, every pair pooled (NaN: no sample);
        ``scaled``: its root mean squared error per unit of agitation (:meth:`scale`)."""
        i = self.names.index(stage)
        out = []
        for bucket in range(len(BUCKET_LABELS)):
            cell = self._pooled_at(bucket)
            moments = cell.scaled if scaled else cell.squared
            out.append(math.sqrt(moments.s1[i] / moments.w[i]) if moments.w[i] > 0 else math.nan)
        return tuple(out)

    def untrusted(self, pair: tuple[int, int], age_s: float) -> frozenset[str]:
        """Stages worse than a later stage that would answer in their place (see the module
        doc): by the shadow evidence where it is significant, else by the priors.

        The evidence is this pair's; where it holds fewer than ``min_samples`` effective
        samples, that of every pair at this outage age. A verdict holds until the next
        round is recorded: during a dropout, when none is, it is worked out once per pair
        and age bucket."""
        bucket = age_bucket(age_s)
        key = (pair, bucket)
        verdict = self._verdicts.get(key)
        if verdict is None:
            verdict = self._verdicts[key] = self._untrusted(pair, bucket)
        return verdict

    def _untrusted(self, pair: tuple[int, int], bucket: int) -> frozenset[str]:
        cell = self._cells[PAIRS.index(pair)][bucket]
        pooled = self._pooled_at(bucket)
        own = cell.paired.evidence()
        every = self._pooled_evidence.get(bucket)
        if every is None:
            every = self._pooled_evidence[bucket] = pooled.paired.evidence()
        thin = own[2] < self.settings.min_samples
        mean, se, n = (np.where(thin, b, a) for a, b in zip(own, every, strict=True))
        mse = np.where(
            thin.diagonal(), self._mse(pooled.squared, bucket), self._mse(cell.squared, bucket)
        )
        worse = self._worse(mean, se, n, mse, bucket)
        out: set[str] = set()
        answering: list[int] = [len(self._stages) - 1]  # later stages that stay trusted
        for i in range(len(self._stages) - 2, -1, -1):
            if any(worse[i, j] for j in answering):
                out.add(self.names[i])
            else:
                answering.append(i)
        return frozenset(out)

    def _pooled_at(self, bucket: int) -> _Cell:
        """Every pair's cell at this age bucket, pooled."""
        pooled = self._pooled_cells.get(bucket)
        if pooled is None:
            pooled = self._pooled_cells[bucket] = _pooled([row[bucket] for row in self._cells])
        return pooled

    def _worse(self, mean: Array, se: Array, n: Array, mse: Array, bucket: int) -> Array:
        """[i, j]: stage i is worse than stage j, by the paired shadow evidence (mean, standard
        error, effective count of d_ij) where it is significant, else by the priors."""
        s = self.settings
        with np.errstate(invalid="ignore"):
            significant = (n >= s.min_samples) & (np.abs(mean) > s.z * se)
            by_shadow = (mean > 0) & (mse[:, None] > s.shadow_margin**2 * mse[None, :])
            prior = self._prior_rmse[:, bucket]
            by_prior = prior[:, None] > s.margin * prior[None, :]  # NaN (no prior): False
        out: Array = np.where(significant, by_shadow, by_prior)
        return out


def _prior_mse(prior_rmse: Array, sigma: Array) -> Array:
    """(stage, bucket) squared error until the shadow has samples: the prior, else sigma."""
    out: Array = np.square(np.where(np.isfinite(prior_rmse), prior_rmse, sigma))
    return out


def _prior_table(names: Sequence[str], priors: PriorTable) -> Array:
    """(stage, bucket) prior RMSE from ``priors`` (stage -> one value per age bucket)."""
    out = np.full((len(names), len(BUCKET_LABELS)), np.nan)
    for i, name in enumerate(names):
        values = priors.get(name)
        if values is None:
            continue
        row = np.asarray(values, dtype=np.float64)
        if row.shape != (len(BUCKET_LABELS),) or not np.all(np.isfinite(row) & (row > 0)):
            raise ValueError(f"the prior of {name} is not one positive RMSE per age bucket")
        out[i] = row
    return out


def _pooled(cells: Sequence[_Cell]) -> _Cell:
    """The cells' moments summed (the evidence of several pairs together)."""
    out = _Cell(cells[0].stages)
    for moments in _Cell.MOMENTS:
        target = getattr(out, moments)
        for name in target.TOTALS:
            setattr(target, name, sum(getattr(getattr(c, moments), name) for c in cells))
    return out


def agitation(request: RepairRequest) -> float:
    """The mean square change per sample and component (m²/s²) of the velocity that the two
    measured beams show, over the request's last :data:`HISTORY` rows and its current one
    (0 without a history): the smallest velocity change that explains each step of the two
    beams (:meth:`~dvlbridge.geometry.BeamGeometry.velocity_change_sq` of the request's
    geometry, else the paper layout's), over the two components of their plane."""
    a, b = request.measured
    rows = request.history[-HISTORY:].tolist()
    if not rows:
        return 0.0
    rows.append(request.beams.tolist())
    change = (request.geometry or _PAPER).velocity_change_sq
    steps = [change(a, b, q[a] - p[a], q[b] - p[b]) for p, q in itertools.pairwise(rows)]
    return math.fsum(steps) / (2 * len(steps))


def drift(request: RepairRequest, reference: Beams | None) -> float:
    """The mean square per component (m²/s²) of the velocity change that the two measured
    beams show between ``reference`` (the beams of the ensemble the outage's age runs from;
    without one, the request's oldest history row, and 0 without a history) and the
    request: the smallest velocity change that explains the two beams' change
    (:meth:`~dvlbridge.geometry.BeamGeometry.velocity_change_sq`, as in :func:`agitation`),
    over the two components of their plane.

    A repair's error grows with how far the vehicle has gone from the motion last measured,
    which the measured beams show in part: on a steady vehicle they stay put however long
    the outage, on a turning one they move with its age."""
    a, b = request.measured
    if reference is None:
        if not len(request.history):
            return 0.0
        reference = tuple(request.history[0].tolist())
    beams: list[float] = request.beams.tolist()
    change = (request.geometry or _PAPER).velocity_change_sq
    return change(a, b, beams[a] - reference[a], beams[b] - reference[b]) / 2.0
