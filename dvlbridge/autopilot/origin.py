"""Setting the EKF origin (sans-IO): SET_GPS_GLOBAL_ORIGIN until GPS_GLOBAL_ORIGIN matches.

Without a GPS, ArduPilot refuses AUTO and GUIDED until an origin is set. The
bridge sends the configured origin once the autopilot has been heard, then
again with a doubling interval, and asks for GPS_GLOBAL_ORIGIN after each
send. A reply within :data:`MATCH_E7` / :data:`MATCH_MM` of the configured
origin confirms it; after ``tries`` sends without one the attempt has failed
(ArduPilot sets the origin only once per boot, so an autopilot that already
has another origin answers with that one: it is reported).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Any

FIRST_INTERVAL_S = 1.0
MAX_INTERVAL_S = 16.0
TRIES = 6
#: A reply this close matches (1e-7 degree, about 1 cm; 1 cm of altitude).
MATCH_E7 = 1
MATCH_MM = 10


class OriginOutcome(enum.Enum):
    PENDING = "pending"
    CONFIRMED = "confirmed"
    FAILED = "failed"


@dataclass(frozen=True)
class Origin:
    """A geodetic origin: degrees and metres (WGS-84 ellipsoid altitude, as MAVLink)."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    @property
    def wire(self) -> tuple[int, int, int]:
        """(latitude 1e-7 deg, longitude 1e-7 deg, altitude mm) as MAVLink carries them."""
        return round(self.lat_deg * 1e7), round(self.lon_deg * 1e7), round(self.alt_m * 1000)

    @classmethod
    def from_wire(cls, lat_e7: int, lon_e7: int, alt_mm: int) -> Origin:
        return cls(lat_e7 / 1e7, lon_e7 / 1e7, alt_mm / 1000)


def origin_problem(values: tuple[float, ...]) -> str | None:
    """Why ``[lat, lon, alt]`` is not an origin, or None."""
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        return "must be [lat_deg, lon_deg, alt_m], three finite numbers"
    lat, lon, alt = values
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0 and -1000.0 <= alt <= 10_000.0):
        return "must have -90 <= lat <= 90, -180 <= lon <= 180, -1000 <= alt <= 10000"
    return None


@dataclass
class OriginSetter:
    """The origin exchange with one autopilot; :meth:`poll` says when to send."""

    origin: Origin
    tries: int = TRIES
    first_interval_s: float = FIRST_INTERVAL_S
    max_interval_s: float = MAX_INTERVAL_S
    outcome: OriginOutcome = OriginOutcome.PENDING
    sent: int = 0
    reported: Origin | None = None  # the last origin the autopilot answered with
    _next_at: float = field(default=-math.inf, repr=False)

    def poll(self, now: float) -> bool:
        """True when SET_GPS_GLOBAL_ORIGIN (and a GPS_GLOBAL_ORIGIN request) is due now."""
        if self.outcome is not OriginOutcome.PENDING or now < self._next_at:
            return False
        if self.sent >= self.tries:
            self.outcome = OriginOutcome.FAILED
            return False
        interval = min(self.max_interval_s, self.first_interval_s * 2.0**self.sent)
        self.sent += 1
        self._next_at = now + interval
        return True

    def handle(self, msg: Any) -> bool:
        """A GPS_GLOBAL_ORIGIN; True when it confirmed the origin."""
        if self.outcome is not OriginOutcome.PENDING:
            return False
        lat, lon, alt = self.origin.wire
        self.reported = Origin.from_wire(msg.latitude, msg.longitude, msg.altitude)
        if (
            abs(msg.latitude - lat) <= MATCH_E7
            and abs(msg.longitude - lon) <= MATCH_E7
            and abs(msg.altitude - alt) <= MATCH_MM
        ):
            self.outcome = OriginOutcome.CONFIRMED
            return True
        return False

    def text(self) -> str:
        """The STATUSTEXT for the outcome."""
        if self.outcome is OriginOutcome.CONFIRMED:
            return "DVL: EKF origin set"
        if self.reported is not None:
            r = self.reported
            return f"DVL: EKF origin is {r.lat_deg:.5f},{r.lon_deg:.5f}"
        return f"DVL: EKF origin unconfirmed, {self.sent} tries"
