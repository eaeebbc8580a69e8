"""What the live status page shows (sans-IO): beams, stage, velocity history, counters.

The runtime tells :class:`StatusModel` about every ensemble's outcome and sets
the latest ``stats`` counters and autopilot results; :meth:`StatusModel.snapshot`
is the JSON document served as ``/status.json`` and drawn by the page.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from importlib import resources
from typing import Any

from dvlbridge.autopilot.health import NO_STAGE, horizontal_sigma, stage_code
from dvlbridge.velocity import MEASURED, THREE_BEAM, NoVelocity, VelocityEstimate

#: Seconds of velocity history on the page, and the most points kept.
HISTORY_S = 300.0
HISTORY_MAX = 3000
VALID, MISSING, REPAIRED = "valid", "missing", "repaired"
#: The page's files, shipped in this package.
ASSETS = {"/": ("page.html", "text/html"), "/status.js": ("status.js", "text/javascript")}


def asset(name: str) -> bytes:
    return resources.files(__package__).joinpath(name).read_bytes()


def _finite(value: float | None) -> float | None:
    """JSON has no NaN: a missing or non-finite number is null."""
    return None if value is None or not math.isfinite(value) else round(float(value), 6)


@dataclass(frozen=True)
class Point:
    time: float  # Unix seconds
    velocity_ned: tuple[float, float, float]
    sigma: float
    sigma_h: float


@dataclass
class StatusModel:
    history_s: float = HISTORY_S
    beams: list[str] = field(default_factory=lambda: [MISSING] * 4)
    stage: str | None = None
    reason: str | None = None  # why there is no velocity
    range_m: float | None = None
    stats: dict[str, Any] = field(default_factory=dict)
    autopilot: dict[str, Any] = field(default_factory=dict)
    history: deque[Point] = field(default_factory=lambda: deque(maxlen=HISTORY_MAX))

    def velocity(self, now: float, valid: Sequence[bool], estimate: VelocityEstimate) -> None:
        """A velocity was sent; ``valid`` says which beams the DVL measured."""
        body = estimate.body
        repaired = body.stage not in (MEASURED, THREE_BEAM)
        self.beams = [VALID if ok else (REPAIRED if repaired else MISSING) for ok in valid]
        self.stage, self.reason, self.range_m = body.stage, None, body.altitude_m
        v = estimate.velocity_ned
        point = Point(
            now,
            (float(v[0]), float(v[1]), float(v[2])),
            estimate.sigma,
            horizontal_sigma(estimate),
        )
        self.history.append(point)
        self._trim(now)

    def no_velocity(
        self, now: float, valid: Sequence[bool], reason: NoVelocity, range_m: float | None
    ) -> None:
        self.beams = [VALID if ok else MISSING for ok in valid]
        self.stage, self.reason, self.range_m = None, reason.value, range_m
        self._trim(now)

    def _trim(self, now: float) -> None:
        while self.history and self.history[0].time < now - self.history_s:
            self.history.popleft()

    def snapshot(self, now: float) -> dict[str, Any]:
        """The JSON document of ``/status.json``."""
        self._trim(now)
        return {
            "time": now,
            "beams": list(self.beams),
            "stage": self.stage,
            "stage_code": NO_STAGE if self.stage is None else stage_code(self.stage),
            "reason": self.reason,
            "range_m": _finite(self.range_m),
            "history": {
                "t": [round(p.time - now, 3) for p in self.history],
                "north": [_finite(p.velocity_ned[0]) for p in self.history],
                "east": [_finite(p.velocity_ned[1]) for p in self.history],
                "down": [_finite(p.velocity_ned[2]) for p in self.history],
                "sigma": [_finite(p.sigma) for p in self.history],
            },
            "stats": self.stats,
            "autopilot": self.autopilot,
        }
