"""How ArduPilot reads VISION_SPEED_ESTIMATE's covariance (what the bridge's must be right for).

ArduPilot master (PR #32478, merged 2026-03-18) turns the message's row-major
3x3 NED velocity covariance (m^2/s^2) into one velocity error, as it does for
the position covariance since PR #32084: the square root of the sum of the
diagonal variances (entries 0, 4 and 8; the off-diagonal entries are not used),
and no error at all when the first entry is NaN. The EKF takes that one number
as the noise of each axis. Up to the 4.6 releases the covariance is ignored
and every sample gets ``VISO_VEL_M_NSE``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

#: The diagonal of a row-major 3x3 matrix sent as nine floats.
DIAGONAL = (0, 4, 8)


def ardupilot_velocity_error(covariance: Sequence[float]) -> float | None:
    """The velocity error (m/s) ArduPilot master takes from a VISION_SPEED_ESTIMATE covariance."""
    if len(covariance) != 9 or math.isnan(covariance[0]):
        return None
    return math.sqrt(max(0.0, sum(covariance[i] for i in DIAGONAL)))
