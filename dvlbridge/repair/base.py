"""The estimator interface shared by every repair stage.

Beam vectors are four values in m/s, in the beam convention of the configured
:class:`~dvlbridge.geometry.BeamGeometry` (``beams = B @ v``). Beam indices
are 0-based in code (beam 1 is index 0).
"""

from __future__ import annotations

import enum
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, cast, runtime_checkable

import numpy as np
import numpy.typing as npt

from dvlbridge.frames import N_BEAMS
from dvlbridge.geometry import BeamGeometry

Array = npt.NDArray[np.float64]

#: Past beam vectors an estimator sees (the paper's N).
HISTORY = 3
#: Every missing-beam pair, 0-based, in the order of the networks' one-hot pair input.
PAIRS: tuple[tuple[int, int], ...] = tuple(itertools.combinations(range(N_BEAMS), 2))


def pair_label(pair: tuple[int, int]) -> str:
    """``(0, 1)`` -> ``"1,2"``: beams are numbered from 1 outside the code."""
    return f"{pair[0] + 1},{pair[1] + 1}"


def masked_beams(beams: npt.ArrayLike, pair: tuple[int, int]) -> Array:
    """A float copy of the four ``beams`` with ``pair`` missing (NaN)."""
    out = np.array(beams, dtype=np.float64)
    out[list(pair)] = np.nan
    return out


def pair_one_hot(pair: tuple[int, int]) -> list[float]:
    """The one-hot of ``pair`` over :data:`PAIRS`: a row of the networks' ``pair`` input."""
    out = [0.0] * len(PAIRS)
    out[PAIRS.index(pair)] = 1.0
    return out


@dataclass(frozen=True, eq=False)
class RepairRequest:
    """What an estimator gets: the last N complete beam vectors and the partial current one.

    ``history`` is (n, 4), oldest first, 0 <= n: measured or previously
    repaired values (fewer than N right after start; a stage that needs more
    raises :class:`NotEnoughHistoryError`). ``beams`` is (4,) with NaN at
    the two ``missing`` indices. ``geometry`` is the DVL's, when the caller
    knows it (from the fixed leader): the model-based stages solve with it.
    ``interval_s`` is the time since the previous ensemble (the last history
    row), when the caller knows it: a stage whose model runs in time
    (``level``) steps by it. ``heave_m_s`` is the slow mean of the measured
    velocity's component along the DVL's z axis before this ensemble
    (:class:`HeaveMean`), when the caller tracks it: the heave a vehicle
    flying as it has been flying keeps (a climb, a dive, a trim or a mounting
    tilt), which ``level`` and ``level_damped`` pull towards instead of none. ``age_s`` is the
    outage's age, the time since the last measured ensemble (``interval_s`` for
    the first repair of a dropout), when the caller knows it: how long the
    history's newest rows have been estimates, which sets how hard
    ``level_damped`` pulls.
    """

    history: Array
    beams: Array
    missing: tuple[int, int]
    geometry: BeamGeometry | None = None
    interval_s: float | None = None
    heave_m_s: float | None = None
    age_s: float | None = None

    def __post_init__(self) -> None:
        if self.history.ndim != 2 or self.history.shape[1] != 4:
            raise ValueError(f"history must be (N, 4), got {self.history.shape}")
        if self.beams.shape != (4,):
            raise ValueError(f"beams must be (4,), got {self.beams.shape}")
        a, b = self.missing
        if not (0 <= a < b < 4):
            raise ValueError(f"missing must be two sorted beam indices, got {self.missing}")
        finite = [math.isfinite(v) for v in self.beams.tolist()]
        if finite[a] or finite[b] or sum(finite) != 2:
            raise ValueError("beams must be NaN exactly at the missing indices")
        if self.interval_s is not None and not self.interval_s > 0:
            raise ValueError(f"interval_s must be a positive number of s, got {self.interval_s}")
        if self.heave_m_s is not None and not math.isfinite(self.heave_m_s):
            raise ValueError(f"heave_m_s must be a finite number of m/s, got {self.heave_m_s}")
        if self.age_s is not None and not 0 < self.age_s < math.inf:
            raise ValueError(f"age_s must be a positive number of s, got {self.age_s}")

    @classmethod
    def masking(
        cls,
        history: Array,
        beams: npt.ArrayLike,
        pair: tuple[int, int],
        geometry: BeamGeometry | None = None,
        *,
        interval_s: float | None = None,
        heave_m_s: float | None = None,
        age_s: float | None = None,
    ) -> RepairRequest:
        """The request a stage gets for ``beams`` with ``pair`` missing: how a repair is
        asked where the pair's values are known (shadow scoring, evaluation)."""
        return cls(history, masked_beams(beams, pair), pair, geometry, interval_s, heave_m_s, age_s)

    @property
    def measured(self) -> tuple[int, int]:
        a, b = (i for i in range(4) if i not in self.missing)
        return a, b


#: :class:`HeaveMean`'s time constant (s), chosen on trajectories 1-11 (docs/networks.md).
HEAVE_TIME_CONSTANT_S = 60.0


@dataclass
class HeaveMean:
    """The slow mean of the measured velocity's z component (the DVL's frame, m/s).

    An exponential mean in time with ``time_constant_s``: a sample weighs by
    the time since the one before, so after a long gap the mean starts again
    from what is measured now. Until it has covered that long it is the plain
    mean of what it has seen, so the first samples are not held against a
    made-up start. ``None`` before the first sample.
    """

    time_constant_s: float = HEAVE_TIME_CONSTANT_S
    value: float | None = None
    last_s: float | None = None  # the last sample's time
    covered_s: float = 0.0

    def __post_init__(self) -> None:
        if not self.time_constant_s > 0:
            raise ValueError(f"time_constant_s must be positive, got {self.time_constant_s}")

    def update(self, heave_m_s: float, time_s: float) -> None:
        """One measured sample at ``time_s`` (one second after the last when the clock did
        not move forward)."""
        last, self.last_s = self.last_s, time_s
        step = time_s - last if last is not None and time_s > last else 1.0
        self.covered_s += step
        weight = max(-math.expm1(-step / self.time_constant_s), step / self.covered_s)
        previous = heave_m_s if self.value is None else self.value
        self.value = previous + weight * (heave_m_s - previous)


class Outcome(enum.StrEnum):
    """What one stage's attempt at one request came to (counted per stage by the chain)."""

    OK = "ok"
    TIMEOUT = "timeout"  # it did not answer within its share of the budget
    BUSY = "busy"  # it is still working on an earlier request that ran out of time
    ERROR = "error"  # it raised, or answered with the wrong shape
    NONFINITE = "nonfinite"  # it answered NaN or infinity
    IMPLAUSIBLE = "implausible"  # it answered a beam faster than any vehicle moves
    NO_HISTORY = "no_history"  # the request holds fewer past beams than it needs
    UNAVAILABLE = "unavailable"  # its model did not load
    UNTRUSTED = "untrusted"  # its shadow error here is demonstrably worse than a later stage's

    @property
    def budget_miss(self) -> bool:
        """The stage ran out of time (now or on an earlier request)."""
        return self in (Outcome.TIMEOUT, Outcome.BUSY)


class Estimator(Protocol):
    """A repair stage. ``estimate`` returns the full (4,) beam vector.

    ``inline`` stages are a few numpy operations that cannot hang: the chain
    calls them directly instead of through its :class:`StageRunner`, even when a
    slower stage before them overran the budget.
    """

    @property
    def name(self) -> str: ...

    @property
    def inline(self) -> bool: ...

    @property
    def beam_sigma(self) -> float:
        """1-sigma error of an estimated beam, m/s (from validation metrics)."""
        ...

    def estimate(self, request: RepairRequest) -> Array: ...


@runtime_checkable
class Preparing(Estimator, Protocol):
    """A stage that can work out part of its next answer from the history alone.

    ``prepare`` is called off the critical path with the history the next
    repair will have; ``prepares`` says whether the stage has anything to work
    out. An answer never depends on whether ``prepare`` ran, only its latency.
    """

    @property
    def prepares(self) -> bool: ...

    @property
    def prepare_counts(self) -> dict[str, int]:
        """``ready``: calls that found their history prepared; ``computed``: the others."""
        ...

    def prepare(self, history: Array) -> None: ...


@runtime_checkable
class Batching(Estimator, Protocol):
    """A stage that answers several requests in one call (a network: one session run for
    all of them, which reads its weights once)."""

    def estimate_many(self, requests: Sequence[RepairRequest]) -> Array:
        """(n, 4): each request's full beam vector, in order."""
        ...


class Stop(Protocol):
    """What a :class:`Stoppable` stage's call watches (onnxruntime's ``RunOptions``): once
    ``terminate`` is set, from any thread, the call raises at its next step."""

    terminate: bool


class Stoppable(Estimator, Protocol):
    """A stage whose calls stop when told to, at the next of their short steps (the nodes
    of a network's graph): a runner can run it on the calling thread and still keep its
    deadline, with no hand-over to another thread.

    Each call is given the :class:`Stop` that ``stop_token`` made for it, or none.
    What runs within one step cannot be stopped. ``stops`` says whether it is so: a stage
    built on other stages stops only when every one of them does.
    """

    @property
    def stops(self) -> bool: ...

    def stop_token(self) -> Stop: ...

    def estimate_many(self, requests: Sequence[RepairRequest], stop: Stop | None = None) -> Array:
        """(n, 4): each request's full beam vector, in one call."""
        ...

    def prepare(self, history: Array, stop: Stop | None = None) -> None:
        """:meth:`Preparing.prepare`, stopped by ``stop``."""
        ...


def stoppable(stage: Estimator) -> Stoppable | None:
    """``stage`` if it is :class:`Stoppable` (checked without the cost of a protocol check)."""
    return cast("Stoppable", stage) if getattr(stage, "stops", False) else None


def estimate_many(stage: Estimator, requests: Sequence[RepairRequest]) -> Array:
    """(n, 4): ``stage``'s answer to each request, in one call where the stage batches."""
    many = getattr(stage, "estimate_many", None)  # isinstance(stage, Batching), without the
    if many is not None:  # cost of a protocol check on every call
        answers: Array = many(requests)
        return answers
    if not requests:
        return np.empty((0, N_BEAMS))
    return np.stack([np.asarray(stage.estimate(r), dtype=np.float64) for r in requests])


class StageTimeoutError(Exception):
    """A stage did not answer within the time it was given."""


class StageBusyError(Exception):
    """A stage is still working on an earlier request that ran out of time."""


class StageRunner(Protocol):
    """Runs one stage on one request within ``timeout_s`` seconds.

    Returns the stage's (4,) output, raises :class:`StageTimeoutError` or
    :class:`StageBusyError`, or lets the stage's own exception through.
    """

    def __call__(self, stage: Estimator, request: RepairRequest, timeout_s: float) -> Array: ...

    def many(self, stage: Estimator, requests: Sequence[RepairRequest], timeout_s: float) -> Array:
        """:func:`estimate_many` of ``stage`` on ``requests``, as :meth:`__call__` runs one."""
        ...

    def prepare(self, stage: Preparing, history: Array, timeout_s: float) -> None:
        """Run ``stage``'s :meth:`Preparing.prepare` as its calls run, within ``timeout_s``."""
        ...


class NotEnoughHistoryError(Exception):
    """A stage needs more past beam vectors than the request holds."""

    def __init__(self, stage: str, needed: int, got: int) -> None:
        super().__init__(f"{stage} needs {needed} history rows, got {got}")
        self.needed = needed
        self.got = got
