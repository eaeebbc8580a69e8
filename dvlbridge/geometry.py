"""Beam geometry, least-squares velocity, the 3-beam solution and rotations.

Every beam matrix ``B`` here is a *forward model*: ``beams = B @ v``, where
``v`` is the vehicle's velocity over ground expressed in the matrix's own
frame and each beam value is the component of ``v`` along that beam's outward
unit vector (transducer -> bottom). Two layouts are provided:

* :func:`paper_beam_matrix` -- Cohen & Klein eq. 1: azimuths
  psi_i = 45 + 90 (i - 1) degrees, pitch alpha, rows
  ``[cos psi sin alpha, sin psi sin alpha, cos alpha]``. Frame: the DVL/body
  frame of the Snapir recordings, x forward, y starboard, z down.
* :func:`janus_beam_matrix` -- the Teledyne RDI Janus convention of PD0:
  beam 1 port, beam 2 starboard, beam 3 forward, beam 4 aft. Frame: the RDI
  instrument frame, X toward beam 2, Y toward beam 3, Z up along the
  instrument axis (the beams point down, -Z).

PD0 beam velocities are "positive toward the transducer" for the bottom's
motion relative to the instrument. The bottom moves at -v relative to the
vehicle, so the PD0 value -(-v . e) = v . e: the same number as the forward
model above, and PD0 beam values go into :func:`least_squares` unchanged.
RDI's own beam -> instrument transform (:func:`rdi_instrument_matrix`) gives
the *bottom's* velocity, hence the vehicle's velocity is its negative.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from operator import mul
from typing import Literal

import numpy as np
import numpy.typing as npt

from dvlbridge.frames import N_BEAMS

Array = npt.NDArray[np.float64]
#: A small matrix as rows of plain floats: what the per-ensemble path multiplies.
Rows = tuple[tuple[float, ...], ...]
Layout = Literal["paper", "janus"]
#: Beam angle (deg) of the paper's layout: the geometry of the Snapir beams and of the
#: shipped models, and the model-based stages' default when nothing else is known.
PAPER_BEAM_ANGLE_DEG = 20.0


def paper_beam_matrix(alpha_deg: float = PAPER_BEAM_ANGLE_DEG) -> Array:
    """Cohen & Klein eq. 1, frame x fwd / y stbd / z down; beam i at azimuth 45 + 90 (i-1)."""
    a = math.radians(alpha_deg)
    rows = []
    for i in range(N_BEAMS):
        psi = math.radians(45.0 + 90.0 * i)
        rows.append([math.cos(psi) * math.sin(a), math.sin(psi) * math.sin(a), math.cos(a)])
    return np.array(rows)


def janus_beam_matrix(beam_angle_deg: float, convex: bool = True) -> Array:
    """RDI Janus, RDI instrument frame (X -> beam 2, Y -> beam 3, Z up).

    Rows are the outward beam unit vectors; a concave head crosses the beams,
    which flips their horizontal components.
    """
    t = math.radians(beam_angle_deg)
    s = math.sin(t) * (1.0 if convex else -1.0)
    c = math.cos(t)
    return np.array([[-s, 0.0, -c], [s, 0.0, -c], [0.0, s, -c], [0.0, -s, -c]])


def rdi_instrument_matrix(beam_angle_deg: float, convex: bool = True) -> Array:
    """TRDI's beam -> instrument transform (rows x, y, z, error velocity).

    Applied to PD0 beam velocities it gives the bottom's (or water's) velocity
    relative to the instrument, in the RDI instrument frame: the vehicle's
    velocity is the negative of its first three rows.
    """
    t = math.radians(beam_angle_deg)
    c = 1.0 if convex else -1.0
    a = 1.0 / (2.0 * math.sin(t))
    b = 1.0 / (4.0 * math.cos(t))
    d = a / math.sqrt(2.0)
    return np.array(
        [
            [c * a, -c * a, 0.0, 0.0],
            [0.0, 0.0, -c * a, c * a],
            [b, b, b, b],
            [d, d, -d, -d],
        ]
    )


def error_direction(matrix: Array) -> Array:
    """Unit vector w with ``w @ matrix == 0``: the beam combination no velocity explains.

    ``w @ beams`` is (proportional to) the error velocity. For both layouts it
    pairs opposite beams: Janus b1 + b2 - b3 - b4, paper b1 - b2 + b3 - b4.
    """
    u, _, _ = np.linalg.svd(matrix)
    w: Array = u[:, -1]
    # Sign fixed so the first non-zero component is positive.
    k = int(np.flatnonzero(np.abs(w) > 1e-12)[0])
    return w if w[k] > 0 else -w


@dataclass(frozen=True, eq=False)
class BeamGeometry:
    """A beam layout and the frame it resolves velocity in; pseudo-inverses cached per beam set."""

    matrix: Array
    layout: Layout
    beam_angle_deg: float
    _pinv: dict[tuple[bool, ...], Array] = field(default_factory=dict, repr=False)
    _metrics: dict[tuple[int, int], tuple[float, float, float]] = field(
        default_factory=dict, repr=False
    )

    @classmethod
    def create(cls, layout: Layout, beam_angle_deg: float, convex: bool = True) -> BeamGeometry:
        if layout == "paper":
            matrix = paper_beam_matrix(beam_angle_deg)
        elif layout == "janus":
            matrix = janus_beam_matrix(beam_angle_deg, convex)
        else:
            raise ValueError(f"unknown beam layout {layout!r}")
        return cls(matrix=matrix, layout=layout, beam_angle_deg=beam_angle_deg)

    @property
    def error(self) -> Array:
        return error_direction(self.matrix)

    def beams(self, velocity: Array) -> Array:
        """Forward model: the four beam values a velocity produces."""
        out: Array = self.matrix @ velocity
        return out

    def least_squares(self, beams: Array) -> Array:
        """Velocity from the finite beams (paper eq. 5); needs at least three.

        With exactly three beams this is RDI's 3-beam solution: the system is
        square, so the error velocity is zero by construction.
        """
        finite = np.isfinite(beams)
        out: Array = self.pseudo_inverse(finite) @ beams[finite]
        return out

    def pseudo_inverse(self, valid: Array | tuple[bool, ...]) -> Array:
        """The pseudo-inverse of the ``valid`` beams' rows (at least three), cached."""
        key = tuple(np.asarray(valid, dtype=bool).tolist())
        pinv = self._pinv.get(key)
        if pinv is None:
            if sum(key) < 3:
                raise ValueError(f"least squares needs 3 beams, got {sum(key)}")
            pinv = self._pinv[key] = np.linalg.pinv(self.matrix[list(key)]).astype(np.float64)
        return pinv

    def velocity_change_sq(self, a: int, b: int, da: float, db: float) -> float:
        """The squared norm of the smallest velocity change that changes beams ``a`` and ``b``
        by ``da`` and ``db``: ``g_aa da² + 2 g_ab da db + g_bb db²``, ``g`` the inverse of
        the two rows' Gram matrix (cached per pair). Two near-vertical beams see heave almost
        in full and a horizontal change only through the sine of the beam angle; in beam
        units a heave would count many times a horizontal change of the same size, here
        both count alike. Plain floats: it runs on every repair's path, and numpy's per-call
        cost on a few numbers is many times the arithmetic."""
        metric = self._metrics.get((a, b))
        if metric is None:
            rows = self.matrix[[a, b]]
            inverse = np.linalg.inv(rows @ rows.T)
            metric = float(inverse[0, 0]), float(inverse[0, 1]), float(inverse[1, 1])
            self._metrics[(a, b)] = metric
        g_aa, g_ab, g_bb = metric
        return g_aa * da * da + 2.0 * g_ab * da * db + g_bb * db * db

    def complete_three_beam(self, beams: Array) -> Array:
        """Fill one missing beam so that the error velocity is zero (RDI's 3-beam rule)."""
        missing = np.flatnonzero(~np.isfinite(beams))
        if len(missing) != 1:
            raise ValueError(f"3-beam completion needs one missing beam, got {len(missing)}")
        k = int(missing[0])
        w = self.error
        out = beams.copy()
        out[k] = 0.0
        out[k] = -float(w @ out) / w[k]
        return out

    def covariance(self, beam_sigma: Array, valid: Array | None = None) -> Array:
        """Covariance of the least-squares velocity over the ``valid`` beams (default: all
        four) for independent beam errors of std ``beam_sigma`` (4,)."""
        use = np.ones(4, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
        pinv = self.pseudo_inverse(use)
        out: Array = (pinv * np.square(beam_sigma[use])) @ pinv.T
        return out


def rows(matrix: Array) -> Rows:
    """A matrix as :data:`Rows` of plain floats."""
    return tuple(tuple(row) for row in matrix.tolist())


# Products of the 3x3 and 3x4 matrices each ensemble needs, on plain floats: one numpy call
# on so small an operand costs more than the arithmetic, and with the caches cold between
# ensembles the per-ensemble solve took about twice as long in numpy (docs/latency.md).


def mat_vec(m: Sequence[Sequence[float]], x: Sequence[float]) -> tuple[float, ...]:
    """``m @ x``."""
    return tuple([sum(map(mul, row, x)) for row in m])


def _symmetric(left: Sequence[Sequence[float]], right: Rows) -> Rows:
    """``left @ right.T`` for three rows each, where it is known to be symmetric: the upper
    triangle, mirrored, so that the result is exactly symmetric."""
    (l0, l1, l2), (r0, r1, r2) = left, right
    d01, d02, d12 = sum(map(mul, l0, r1)), sum(map(mul, l0, r2)), sum(map(mul, l1, r2))
    return (
        (sum(map(mul, l0, r0)), d01, d02),
        (d01, sum(map(mul, l1, r1)), d12),
        (d02, d12, sum(map(mul, l2, r2))),
    )


def scaled_gram(m: Rows, w: Sequence[float]) -> Rows:
    """``m @ diag(w) @ m.T`` for a ``m`` of three rows: the covariance of ``m @ x`` for
    independent ``x`` of variance ``w``."""
    return _symmetric([tuple(map(mul, row, w)) for row in m], m)


def congruence(r: Rows, c: Sequence[Sequence[float]]) -> Rows:
    """``r @ c @ r.T`` for 3x3 ``r`` and a symmetric ``c`` (a covariance): ``c`` rotated by
    ``r``."""
    return _symmetric([mat_vec(c, row) for row in r], r)


def rotation_rpy_rows(roll: float, pitch: float, yaw: float) -> Rows:
    """:func:`rotation_rpy` as :data:`Rows`."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return (
        (cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
        (sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
        (-sp, cp * sr, cp * cr),
    )


def rotation_rpy(roll: float, pitch: float, yaw: float) -> Array:
    """Rotation matrix from Euler angles (radians), aerospace Z-Y-X order.

    Maps vectors from the rotated frame to the reference frame: with vehicle
    roll/pitch/yaw it maps body (x fwd, y stbd, z down) to NED.
    """
    return np.array(rotation_rpy_rows(roll, pitch, yaw))


def rotation_rpy_deg(roll_deg: float, pitch_deg: float, yaw_deg: float) -> Array:
    """:func:`rotation_rpy` with angles in degrees (mounting rotations come in degrees)."""
    return rotation_rpy(math.radians(roll_deg), math.radians(pitch_deg), math.radians(yaw_deg))


#: ENU -> NED. The same swap takes RDI ship axes (X starboard, Y bow, Z up) to the body's
#: (x forward, y starboard, z down), and a down-looking RDI instrument with beam 3 forward
#: to the body (see :func:`rotation_rpy_deg` (180, 0, 90)).
ENU_TO_NED: Array = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def rdi_earth_rotation(heading_deg: float, pitch_deg: float, roll_deg: float) -> Array:
    """TRDI's instrument -> earth rotation ``M``: ``(east, north, up) = M @ (X, Y, Z)``.

    After TRDI's "ADCP Coordinate Transformation" (2008, section 5.6). Instrument
    axes: X toward beam 2, Y toward beam 3, Z up for a down-looking head. Heading H
    is clockwise from north; pitch is tilt 1 as the internal sensor records it,
    corrected here to the gimbal pitch P = arctan(tan(tilt 1) cos(tilt 2)); roll R
    is tilt 2. Positive pitch raises beam 3 (Y tilts up), positive roll lowers
    beam 2 (X tilts down): the same senses as aerospace pitch and roll of a body
    whose x is beam 3 and y beam 2, applied in the same order (H, then P, then R).
    An up-looking instrument needs 180 degrees added to the roll; a TRDI instrument
    without tilts (EX bit 2 clear) uses pitch = roll = 0.
    """
    h = math.radians(heading_deg)
    r = math.radians(roll_deg)
    p = math.atan(math.tan(math.radians(pitch_deg)) * math.cos(r))
    ch, sh = math.cos(h), math.sin(h)
    cp, sp = math.cos(p), math.sin(p)
    cr, sr = math.cos(r), math.sin(r)
    return np.array(
        [
            [ch * cr + sh * sp * sr, sh * cp, ch * sr - sh * sp * cr],
            [-sh * cr + ch * sp * sr, ch * cp, -sh * sr - ch * sp * cr],
            [-cp * sr, sp, cp * cr],
        ]
    )


def body_to_ned(velocity_body: Array, roll: float, pitch: float, yaw: float) -> Array:
    """Rotate a body-frame velocity to NED with the vehicle attitude (radians)."""
    out: Array = rotation_rpy(roll, pitch, yaw) @ velocity_body
    return out


def paper_geometry() -> BeamGeometry:
    """The paper's layout at its 20-degree beam angle."""
    return BeamGeometry.create("paper", PAPER_BEAM_ANGLE_DEG)
