"""Velocity estimates built by hand, for tests of what is made of them."""

from __future__ import annotations

from datetime import UTC, datetime

import numpy as np

from dvlbridge.velocity import Attitude, BodyVelocity, VelocityEstimate, to_ned


def body(
    v: tuple[float, float, float],
    sigma: float = 0.01,
    altitude: float | None = 9.5,
    stage: str = "measured",
    n_valid: int = 4,
) -> BodyVelocity:
    return BodyVelocity(
        ensemble_number=1,
        time=datetime(2022, 6, 8, tzinfo=UTC),
        velocity=np.array(v),
        covariance=np.diag([sigma**2, 2 * sigma**2, 3 * sigma**2]) + 1e-6,
        beams=np.zeros(4),
        stage=stage,
        n_valid=n_valid,
        beam_sigma=sigma,
        altitude_m=altitude,
        dvl_attitude=Attitude(0.0, 0.0, 0.0, "dvl"),
    )


def estimate(
    usec: int = 1_000_000,
    yaw: float = 0.3,
    sigma: float = 0.01,
    stage: str = "measured",
    n_valid: int = 4,
) -> VelocityEstimate:
    return to_ned(
        body((1.0, 0.2, -0.1), sigma, stage=stage, n_valid=n_valid),
        Attitude(0.05, -0.02, yaw, "autopilot"),
        usec,
    )
