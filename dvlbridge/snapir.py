"""The Snapir AUV recordings (A-KIT dataset) and the paper's beam-measurement model.

The recordings hold DVL velocity vectors (DVL/body frame: x forward,
y starboard, z down) and the INS ground truth, at 1 Hz. Beams are
synthesised as in Cohen & Klein eq. 3: ``y = B [v (1 + s)] + b + n``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from dvlbridge.resources import data_dir

Array = npt.NDArray[np.float64]

TRAJECTORIES = range(1, 14)
TRAIN_TRAJECTORIES = tuple(range(1, 12))
TEST_TRAJECTORIES = (12, 13)


@dataclass(frozen=True, eq=False)
class Trajectory:
    """One recording: time (s), DVL velocity (m/s, DVL frame), attitude (rad) and NED velocity."""

    number: int
    time: Array  # (T,)
    velocity: Array  # (T, 3) DVL/body frame
    roll: Array  # (T,)
    pitch: Array
    yaw: Array
    velocity_ned: Array  # (T, 3) from the INS


def snapir_dir() -> Path:
    return data_dir() / "snapir-akit"


def velocity_csv(path: Path) -> tuple[Array, Array]:
    """Read a ``DVL_trajectoryN.csv``-style file: (time, velocity (T, 3))."""
    try:
        table = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from err
    if table.shape[1] < 4:
        raise ValueError(f"{path}: need columns time, vx, vy, vz; got {table.shape[1]}")
    return table[:, 0].copy(), table[:, 1:4].copy()


def load_trajectory(number: int, directory: Path | None = None) -> Trajectory:
    """Load Snapir trajectory ``number`` (1-13) with its ground truth."""
    if number not in TRAJECTORIES:
        raise ValueError(f"trajectory {number} not in 1-13")
    root = directory or snapir_dir()
    time, velocity = velocity_csv(root / f"DVL_trajectory{number}.csv")
    gt = np.loadtxt(root / f"GT_trajectory{number}.csv", delimiter=",", skiprows=1, ndmin=2)
    if len(gt) != len(time):
        raise ValueError(f"trajectory {number}: {len(time)} DVL rows but {len(gt)} GT rows")
    return Trajectory(
        number=number,
        time=time,
        velocity=velocity,
        roll=gt[:, 7].copy(),
        pitch=gt[:, 8].copy(),
        yaw=gt[:, 9].copy(),
        velocity_ned=gt[:, 4:7].copy(),
    )


@dataclass(frozen=True)
class BeamModel:
    """Cohen & Klein eq. 3 error model: scale s, bias b (m/s), white noise std (m/s)."""

    scale: float = 0.0
    bias: float = 0.001
    noise_std: float = 0.001

    def synthesize(self, matrix: Array, velocity: Array, rng: np.random.Generator) -> Array:
        """Beam measurements (T, 4) for velocities (T, 3) through beam matrix (4, 3)."""
        clean = (velocity * (1.0 + self.scale)) @ matrix.T
        noise = rng.normal(0.0, self.noise_std, size=clean.shape)
        out: Array = clean + self.bias + noise
        return out
