"""Beam geometry against hand-computed cases, the PD0 sign relation, the 3-beam rule, rotations."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from dvlbridge.geometry import (
    Array,
    BeamGeometry,
    body_to_ned,
    congruence,
    error_direction,
    janus_beam_matrix,
    mat_vec,
    paper_beam_matrix,
    paper_geometry,
    rdi_instrument_matrix,
    rotation_rpy,
    rotation_rpy_deg,
    rotation_rpy_rows,
    rows,
    scaled_gram,
)

S20, C20 = math.sin(math.radians(20)), math.cos(math.radians(20))
H = S20 / math.sqrt(2)  # horizontal component along each axis of a 45-degree beam


def test_paper_matrix_by_hand() -> None:
    # azimuths 45, 135, 225, 315 deg in x fwd / y stbd / z down, pitched 20 deg off vertical
    expected = np.array([[H, H, C20], [-H, H, C20], [-H, -H, C20], [H, -H, C20]])
    np.testing.assert_allclose(paper_beam_matrix(20.0), expected, atol=1e-12)
    assert pytest.approx(0.2418448, abs=1e-7) == H and pytest.approx(0.9396926, abs=1e-7) == C20


def test_janus_matrix_by_hand() -> None:
    # theta = 30: sin 0.5, cos 0.8660; X -> beam 2, Y -> beam 3, Z up, beams point down
    c = math.sqrt(3) / 2
    convex = np.array([[-0.5, 0, -c], [0.5, 0, -c], [0, 0.5, -c], [0, -0.5, -c]])
    np.testing.assert_allclose(janus_beam_matrix(30.0, convex=True), convex, atol=1e-12)
    concave = convex * np.array([-1.0, -1.0, 1.0])  # crossed beams: horizontal parts flip
    np.testing.assert_allclose(janus_beam_matrix(30.0, convex=False), concave, atol=1e-12)


def test_paper_beams_of_a_forward_vehicle() -> None:
    g = BeamGeometry.create("paper", 20.0)
    # 1 m/s forward: the two forward-looking beams (1 at 45, 4 at 315 deg) see +sin(a)/sqrt(2)
    np.testing.assert_allclose(g.beams(np.array([1.0, 0, 0])), [H, -H, -H, H], atol=1e-12)
    # 1 m/s down: every beam closes on the bottom at cos(a)
    np.testing.assert_allclose(g.beams(np.array([0, 0, 1.0])), [C20] * 4, atol=1e-12)


def test_pd0_beam_sign_for_a_vehicle_moving_toward_beam_3() -> None:
    # A Janus head (30 deg, convex) moving at 1 m/s toward beam 3 (+Y): the bottom approaches
    # beam 3's transducer (PD0 positive, +sin 30) and recedes from beam 4 (-sin 30).
    beams = np.array([0.0, 0.0, 0.5, -0.5])
    g = BeamGeometry.create("janus", 30.0)
    np.testing.assert_allclose(g.beams(np.array([0, 1.0, 0])), beams, atol=1e-12)
    # RDI's transform gives the bottom's velocity relative to the instrument: -Y ...
    rdi = rdi_instrument_matrix(30.0) @ beams
    np.testing.assert_allclose(rdi, [0.0, -1.0, 0.0, 0.0], atol=1e-12)
    # ... and the vehicle's velocity is its negative, which least squares gives directly.
    np.testing.assert_allclose(g.least_squares(beams), [0.0, 1.0, 0.0], atol=1e-12)


@pytest.mark.parametrize("convex", [True, False])
@pytest.mark.parametrize("angle", [20.0, 30.0])
def test_vehicle_velocity_is_minus_the_rdi_transform(angle: float, convex: bool) -> None:
    b = janus_beam_matrix(angle, convex)
    # RDI's x, y, z rows invert the forward model up to the sign: R @ B = -I
    np.testing.assert_allclose(rdi_instrument_matrix(angle, convex)[:3] @ b, -np.eye(3), atol=1e-12)
    # its error row is orthogonal to every velocity
    np.testing.assert_allclose(rdi_instrument_matrix(angle, convex)[3] @ b, 0.0, atol=1e-12)
    g = BeamGeometry.create("janus", angle, convex)
    rng = np.random.default_rng(1)
    for _ in range(5):
        beams = rng.normal(size=4)
        np.testing.assert_allclose(
            g.least_squares(beams), -(rdi_instrument_matrix(angle, convex)[:3] @ beams), atol=1e-12
        )


def test_error_directions_pair_opposite_beams() -> None:
    np.testing.assert_allclose(error_direction(janus_beam_matrix(20.0)), [0.5, 0.5, -0.5, -0.5])
    np.testing.assert_allclose(error_direction(paper_beam_matrix(20.0)), [0.5, -0.5, 0.5, -0.5])


@pytest.mark.parametrize(
    ("missing", "rule"),
    [
        (0, lambda b: b[2] + b[3] - b[1]),  # b1 = b3 + b4 - b2
        (1, lambda b: b[2] + b[3] - b[0]),  # b2 = b3 + b4 - b1
        (2, lambda b: b[0] + b[1] - b[3]),  # b3 = b1 + b2 - b4
        (3, lambda b: b[0] + b[1] - b[2]),  # b4 = b1 + b2 - b3
    ],
)
def test_rdi_three_beam_rule(missing: int, rule: object) -> None:
    g = BeamGeometry.create("janus", 20.0)
    beams = np.array([0.31, -0.12, 0.57, 0.08])
    partial = beams.copy()
    partial[missing] = np.nan
    completed = g.complete_three_beam(partial)
    assert callable(rule)
    assert completed[missing] == pytest.approx(rule(beams))
    # the three-beam least-squares solution is the four-beam solution of the completed set
    np.testing.assert_allclose(g.least_squares(partial), g.least_squares(completed), atol=1e-12)
    assert g.error @ completed == pytest.approx(0.0, abs=1e-12)


def test_paper_three_beam_rule_and_exact_recovery() -> None:
    g = BeamGeometry.create("paper", 20.0)
    v = np.array([1.2, -0.4, 0.05])
    beams = g.beams(v)
    for k in range(4):
        partial = beams.copy()
        partial[k] = np.nan
        np.testing.assert_allclose(g.least_squares(partial), v, atol=1e-12)
        np.testing.assert_allclose(g.complete_three_beam(partial), beams, atol=1e-12)
    # b1 - b2 + b3 - b4 = 0 for any velocity
    assert beams[0] - beams[1] + beams[2] - beams[3] == pytest.approx(0.0, abs=1e-12)


def test_least_squares_refuses_two_beams() -> None:
    g = BeamGeometry.create("paper", 20.0)
    with pytest.raises(ValueError, match="3 beams"):
        g.least_squares(np.array([0.1, np.nan, np.nan, 0.2]))
    with pytest.raises(ValueError, match="one missing beam"):
        g.complete_three_beam(np.array([0.1, np.nan, np.nan, 0.2]))


def test_least_squares_averages_noise_on_four_beams() -> None:
    # Eq. 5 with all four beams: the least-squares fit of an inconsistent set
    g = BeamGeometry.create("paper", 20.0)
    beams = g.beams(np.array([1.0, 0.0, 0.0])) + np.array([0.004, 0.0, 0.0, 0.0])
    v = g.least_squares(beams)
    np.testing.assert_allclose(v, np.linalg.lstsq(g.matrix, beams, rcond=None)[0], atol=1e-12)
    # beam 1 off by e moves v_x by e * H / (2 sin^2 a), from (B^T B)^-1 B^T
    assert v[0] == pytest.approx(1.0 + 0.004 * H / (2 * S20**2))


def test_covariance_by_hand() -> None:
    # B^T B = diag(2 sin^2 a, 2 sin^2 a, 4 cos^2 a) for the paper layout
    g = BeamGeometry.create("paper", 20.0)
    cov = g.covariance(np.full(4, 0.01))
    expected = 1e-4 * np.diag([1 / (2 * S20**2), 1 / (2 * S20**2), 1 / (4 * C20**2)])
    np.testing.assert_allclose(cov, expected, atol=1e-15)


def test_rotations_by_hand() -> None:
    half = math.pi / 2
    # heading east: forward goes east
    np.testing.assert_allclose(rotation_rpy(0, 0, half) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    # nose up 90 deg: forward goes up (NED -z)
    np.testing.assert_allclose(rotation_rpy(0, half, 0) @ [1, 0, 0], [0, 0, -1], atol=1e-12)
    # roll starboard down 90 deg: starboard goes down
    np.testing.assert_allclose(rotation_rpy(half, 0, 0) @ [0, 1, 0], [0, 0, 1], atol=1e-12)


def test_rotation_is_z_y_x() -> None:
    roll, pitch, yaw = 0.3, -0.2, 2.5

    def rx(a: float) -> np.ndarray:
        return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])

    def ry(a: float) -> np.ndarray:
        return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])

    def rz(a: float) -> np.ndarray:
        return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])

    r = rotation_rpy(roll, pitch, yaw)
    np.testing.assert_allclose(r, rz(yaw) @ ry(pitch) @ rx(roll), atol=1e-12)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_allclose(rotation_rpy_deg(*np.degrees([roll, pitch, yaw])), r, atol=1e-12)
    v = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(body_to_ned(v, roll, pitch, yaw), r @ v)


def test_janus_mounting_beam_3_forward() -> None:
    # Head down, beam 3 forward: instrument -> body is roll 180, pitch 0, yaw 90
    m = rotation_rpy_deg(180.0, 0.0, 90.0)
    np.testing.assert_allclose(m @ [0, 1, 0], [1, 0, 0], atol=1e-12)  # beam 3 (+Y) forward
    np.testing.assert_allclose(m @ [1, 0, 0], [0, 1, 0], atol=1e-12)  # beam 2 (+X) starboard
    np.testing.assert_allclose(m @ [0, 0, 1], [0, 0, -1], atol=1e-12)  # instrument up is up
    # a body velocity seen through that head comes back through least squares and mounting
    g = BeamGeometry.create("janus", 20.0)
    v_body = np.array([1.5, -0.3, 0.1])
    beams = g.beams(m.T @ v_body)
    np.testing.assert_allclose(m @ g.least_squares(beams), v_body, atol=1e-12)
    # moving forward closes on beam 3 and opens from beam 4
    fwd = g.beams(m.T @ np.array([1.0, 0, 0]))
    assert fwd[2] > 0 > fwd[3] and fwd[0] == pytest.approx(0) == pytest.approx(fwd[1])


def test_unknown_layout_is_refused() -> None:
    with pytest.raises(ValueError, match="layout"):
        BeamGeometry.create("cross", 20.0)  # type: ignore[arg-type]


@pytest.mark.parametrize("seed", range(20))
def test_plain_float_products_are_numpys_and_covariances_exactly_symmetric(seed: int) -> None:
    rng = np.random.default_rng(seed)
    m = rng.normal(size=(3, 3 + seed % 2))  # the 3x4 and 3x3 pseudo-inverses
    x, w = rng.normal(size=(m.shape[1],)), rng.random((m.shape[1],))
    r, c = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
    c = c @ c.T
    np.testing.assert_allclose(mat_vec(rows(m), x.tolist()), m @ x, rtol=1e-12, atol=1e-14)
    gram: Array = np.array(scaled_gram(rows(m), w.tolist()))
    np.testing.assert_allclose(gram, m @ np.diag(w) @ m.T, rtol=1e-12, atol=1e-14)
    rotated: Array = np.array(congruence(rows(r), rows(c)))
    np.testing.assert_allclose(rotated, r @ c @ r.T, rtol=1e-12, atol=1e-12)
    assert np.array_equal(gram, gram.T) and np.array_equal(rotated, rotated.T)


def test_rotation_rows_are_the_rotation() -> None:
    angles = (0.3, -0.7, 2.9)
    assert np.array_equal(np.array(rotation_rpy_rows(*angles)), rotation_rpy(*angles))


@pytest.mark.parametrize("geometry", [paper_geometry(), BeamGeometry.create("janus", 30.0)])
def test_velocity_change_sq_is_the_smallest_change_that_explains_two_beams(
    geometry: BeamGeometry,
) -> None:
    rng = np.random.default_rng(3)
    for a, b in itertools.combinations(range(4), 2):
        da, db = rng.normal(size=2)
        rows = geometry.matrix[[a, b]]
        smallest = np.linalg.pinv(rows) @ np.array([da, db])  # the minimum-norm velocity
        assert rows @ smallest == pytest.approx([da, db])
        assert geometry.velocity_change_sq(a, b, da, db) == pytest.approx(smallest @ smallest)
