"""MAVLink time sync (sans-IO): answering TIMESYNC, and estimating the autopilot's clock.

TIMESYNC carries nanoseconds: a request has ``tc1 = 0`` and the sender's time
in ``ts1``; the answer returns that ``ts1`` with the answerer's time in
``tc1``. PX4 replaces a sender's message times with their arrival times until
its own exchange with that sender has converged, so the bridge answers.

:class:`TimesyncEstimator` runs the bridge's side. An answer to one of its
requests, sent at local time ``t_s`` and back at ``t_a``, bounds the offset
``remote - local``: since neither link delay is negative it lies between
``tc1 - t_a`` and ``tc1 - t_s``. Over a sliding window of answers the
offset is a line ``offset + drift * t``; the drifts for which all those
bounds intersect form an interval (the intersection's width is concave in the
drift); the estimator takes its middle as the drift and the middle of the
intersection for that drift as the offset. Long delays only loosen a bound,
so late answers cannot pull the estimate; answers later than
:data:`MAX_RTT_NS` or to no request of ours are dropped, and a window whose
bounds contradict each other (the autopilot's clock jumped, e.g. a reboot) is
started afresh. The estimate counts as converged once :data:`MIN_SAMPLES`
answers are in and half the width of the intersection is within
:data:`CONVERGED_NS` (for the chosen drift that half width bounds the error
while no delay is negative), or once the window is full.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: Answers in the sliding window, and the fewest that give an estimate (48 s of answers:
#: the drift needs that span).
WINDOW = 128
MIN_SAMPLES = 96
#: The estimate is used once the offset's bounds are this narrow (half their width, ns),
#: or once the window is full however wide they are (a slow link).
CONVERGED_NS = 1_000_000
#: An answer later than this is not a sample (ns).
MAX_RTT_NS = 500_000_000
#: Outstanding requests remembered (answers to older ones are dropped).
OUTSTANDING = 16
INTERVAL_S = 0.5
#: The drift searched (dimensionless; crystal clocks are within 100 ppm) and how finely.
MAX_DRIFT = 500e-6
DRIFT_STEPS = 60
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


def answer(msg: Any, now_ns: int) -> tuple[int, int] | None:
    """(tc1, ts1) answering a TIMESYNC request, None when ``msg`` is itself an answer."""
    if msg.tc1 != 0:
        return None
    return now_ns, int(msg.ts1)


def _argmax_concave(f: Callable[[float], float], a: float, b: float) -> float:
    """Where the concave ``f`` peaks in [a, b] (golden-section search)."""
    for _ in range(DRIFT_STEPS):
        c, d = b - _GOLDEN * (b - a), a + _GOLDEN * (b - a)
        if f(c) < f(d):
            a = c
        else:
            b = d
    return (a + b) / 2.0


def _edge(f: Callable[[float], float], inside: float, limit: float) -> float:
    """The last point from ``inside`` (f >= 0) towards ``limit`` where the concave f >= 0."""
    if f(limit) >= 0:
        return limit
    for _ in range(DRIFT_STEPS):
        middle = (inside + limit) / 2.0
        if f(middle) >= 0:
            inside = middle
        else:
            limit = middle
    return inside


@dataclass(frozen=True)
class Sample:
    sent_ns: int  # local time of our request
    arrived_ns: int  # local time of the answer
    remote_ns: int  # the autopilot's time in the answer

    @property
    def rtt_ns(self) -> int:
        return self.arrived_ns - self.sent_ns


@dataclass
class TimesyncEstimator:
    """Offset and drift of the autopilot's clock against the bridge's, from TIMESYNC answers."""

    min_samples: int = MIN_SAMPLES
    samples: deque[Sample] = field(default_factory=lambda: deque(maxlen=WINDOW))
    rejected: int = 0
    restarts: int = 0
    _outstanding: deque[int] = field(default_factory=lambda: deque(maxlen=OUTSTANDING))
    # (reference local ns, offset ns there, drift, half width of the bounds ns)
    _fit: tuple[int, int, float, float] | None = None

    def request(self, now_ns: int) -> tuple[int, int]:
        """(tc1, ts1) of a new request sent now."""
        self._outstanding.append(now_ns)
        return 0, now_ns

    def handle(self, msg: Any, now_ns: int) -> Sample | None:
        """A TIMESYNC answer; the sample it gave, None when it was rejected or not ours."""
        if msg.tc1 == 0 or msg.ts1 not in self._outstanding:
            return None
        self._outstanding.remove(msg.ts1)
        sample = Sample(int(msg.ts1), now_ns, int(msg.tc1))
        if not 0 <= sample.rtt_ns <= MAX_RTT_NS:
            self.rejected += 1
            return None
        self.samples.append(sample)
        self._refit()
        return sample

    def _bounds(self) -> tuple[int, int, Any, Any, Any]:
        reference = self.samples[-1].arrived_ns
        base = self.samples[-1].remote_ns - reference
        x = np.array([((s.sent_ns + s.arrived_ns) // 2 - reference) / 1e9 for s in self.samples])
        low = np.array([float(s.remote_ns - s.arrived_ns - base) for s in self.samples])
        high = np.array([float(s.remote_ns - s.sent_ns - base) for s in self.samples])
        return reference, base, x, low, high

    def _refit(self) -> None:
        if len(self.samples) < self.min_samples:
            return
        reference, base, x, low, high = self._bounds()

        def width(drift_ns_per_s: float) -> float:
            return float(np.min(high - drift_ns_per_s * x) - np.max(low - drift_ns_per_s * x))

        widest = _argmax_concave(width, -MAX_DRIFT * 1e9, MAX_DRIFT * 1e9)
        if width(widest) < 0:  # contradictory bounds for every drift: the remote clock jumped
            self.restarts += 1
            last = self.samples[-1]
            self.samples.clear()
            self.samples.append(last)
            self._fit = None
            return
        # the middle of the drifts the bounds allow (steadier than the widest one)
        left = _edge(width, widest, -MAX_DRIFT * 1e9)
        right = _edge(width, widest, MAX_DRIFT * 1e9)
        drift = (left + right) / 2.0
        upper = float(np.min(high - drift * x))
        lower = float(np.max(low - drift * x))
        offset = base + round((upper + lower) / 2.0)
        self._fit = (reference, offset, drift / 1e9, (upper - lower) / 2.0)

    @property
    def converged(self) -> bool:
        fit = self._fit
        return fit is not None and (fit[3] <= CONVERGED_NS or len(self.samples) == WINDOW)

    @property
    def half_width_ns(self) -> float | None:
        """Half the width of the offset's bounds (for the chosen drift); None before a fit."""
        return None if self._fit is None else self._fit[3]

    @property
    def offset_ns(self) -> int | None:
        """Remote minus local at the latest answer; None until converged."""
        return self._fit[1] if self._fit is not None and self.converged else None

    @property
    def drift(self) -> float | None:
        """d(offset)/d(local time), dimensionless (1e-6 is 1 ppm); None until converged."""
        return self._fit[2] if self._fit is not None and self.converged else None

    def to_remote_ns(self, local_ns: int) -> int | None:
        """``local_ns`` in the autopilot's clock; None until converged."""
        if self._fit is None or not self.converged:
            return None
        reference, offset, drift, _ = self._fit
        return local_ns + offset + round(drift * (local_ns - reference))
