"""Property tests of the quaternion maths (w, x, y, z; Hamilton; body to world)."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from estimation import quaternion as quat

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)


@st.composite
def unit_quats(draw: st.DrawFn) -> np.ndarray:
    q = np.array([draw(finite) for _ in range(4)])
    assume(np.linalg.norm(q) > 0.1)
    return q / np.linalg.norm(q)


@st.composite
def nonzero_vecs(draw: st.DrawFn) -> np.ndarray:
    v = draw(vec3)
    assume(np.linalg.norm(v) > 0.1)
    return v


def same_rotation(a: np.ndarray, b: np.ndarray, tol: float = 1e-9) -> bool:
    """q and -q are the same rotation."""
    return min(np.abs(a - b).max(), np.abs(a + b).max()) < tol


def skew(w: np.ndarray) -> np.ndarray:
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


def test_product_basis_hamilton() -> None:
    i, j, k = np.eye(4)[1], np.eye(4)[2], np.eye(4)[3]
    np.testing.assert_allclose(quat.multiply(i, j), k)
    np.testing.assert_allclose(quat.multiply(j, k), i)
    np.testing.assert_allclose(quat.multiply(k, i), j)
    np.testing.assert_allclose(quat.multiply(i, i), [-1, 0, 0, 0])


def test_rotation_about_z_is_body_to_world() -> None:
    q = quat.from_axis_angle([0, 0, 1], math.pi / 2)
    np.testing.assert_allclose(quat.rotate(q, [1, 0, 0]), [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(quat.to_matrix(q), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)


@given(unit_quats(), unit_quats(), unit_quats())
def test_product_associative(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> None:
    np.testing.assert_allclose(
        quat.multiply(quat.multiply(a, b), c), quat.multiply(a, quat.multiply(b, c)), atol=1e-12
    )


@given(unit_quats())
def test_conjugate_is_inverse(q: np.ndarray) -> None:
    np.testing.assert_allclose(quat.multiply(q, quat.conjugate(q)), quat.identity(), atol=1e-12)
    np.testing.assert_allclose(quat.multiply(quat.identity(), q), q, atol=1e-15)


@given(unit_quats(), unit_quats())
def test_product_keeps_unit_norm(a: np.ndarray, b: np.ndarray) -> None:
    assert abs(np.linalg.norm(quat.multiply(a, b)) - 1.0) < 1e-12


@given(unit_quats(), vec3)
def test_matrix_is_rotation_and_matches_rotate(q: np.ndarray, v: np.ndarray) -> None:
    r = quat.to_matrix(q)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert abs(np.linalg.det(r) - 1.0) < 1e-12
    np.testing.assert_allclose(quat.rotate(q, v), r @ v, atol=1e-12)
    # the sandwich product q (0, v) q*
    sandwich = quat.multiply(quat.multiply(q, np.r_[0.0, v]), quat.conjugate(q))
    np.testing.assert_allclose(sandwich[1:], r @ v, atol=1e-12)


@given(unit_quats(), unit_quats(), vec3)
def test_composition(a: np.ndarray, b: np.ndarray, v: np.ndarray) -> None:
    np.testing.assert_allclose(
        quat.rotate(quat.multiply(a, b), v), quat.rotate(a, quat.rotate(b, v)), atol=1e-12
    )
    np.testing.assert_allclose(
        quat.to_matrix(quat.multiply(a, b)), quat.to_matrix(a) @ quat.to_matrix(b), atol=1e-12
    )


@given(unit_quats())
def test_matrix_round_trip(q: np.ndarray) -> None:
    back = quat.from_matrix(quat.to_matrix(q))
    assert back[0] >= 0.0
    assert same_rotation(back, q, 1e-9)


@settings(max_examples=200)
@given(vec3.map(lambda v: v * 3.0))
def test_exp_log_round_trip(r: np.ndarray) -> None:
    assume(np.linalg.norm(r) < math.pi - 1e-6)
    np.testing.assert_allclose(quat.log(quat.exp(r)), r, atol=1e-9)


@given(unit_quats())
def test_log_exp_round_trip(q: np.ndarray) -> None:
    assert same_rotation(quat.exp(quat.log(q)), q, 1e-9)


@given(vec3)
def test_exp_matches_matrix_exponential(r: np.ndarray) -> None:
    # Rodrigues: exp([r]x) = I + sin(a) K + (1 - cos(a)) K^2, K = [r/a]x
    a = np.linalg.norm(r)
    assume(a > 1e-6)
    k = skew(r / a)
    rod = np.eye(3) + math.sin(a) * k + (1 - math.cos(a)) * k @ k
    np.testing.assert_allclose(quat.to_matrix(quat.exp(r)), rod, atol=1e-12)


def test_exp_log_small_angles() -> None:
    r = np.array([1e-12, -2e-12, 3e-12])
    np.testing.assert_allclose(quat.log(quat.exp(r)), r, rtol=1e-9, atol=1e-24)
    np.testing.assert_allclose(quat.log(quat.identity()), np.zeros(3))


@given(nonzero_vecs(), finite.map(lambda x: x * math.pi))
def test_axis_angle_round_trip(axis: np.ndarray, angle: float) -> None:
    assume(1e-6 < abs(angle) < math.pi - 1e-6)  # at pi, axis and -axis coincide
    q = quat.from_axis_angle(axis, angle)
    a2, ang2 = quat.to_axis_angle(q)
    # (axis, angle) and (-axis, -angle) are the same rotation
    np.testing.assert_allclose(a2 * ang2, axis / np.linalg.norm(axis) * angle, atol=1e-9)


@given(nonzero_vecs(), nonzero_vecs())
def test_from_two_vectors(u: np.ndarray, v: np.ndarray) -> None:
    q = quat.from_two_vectors(u, v)
    uu, vv = u / np.linalg.norm(u), v / np.linalg.norm(v)
    np.testing.assert_allclose(quat.rotate(q, uu), vv, atol=1e-9)
    # the smallest such rotation: its angle is the angle between u and v
    angle = math.acos(float(np.clip(uu @ vv, -1.0, 1.0)))
    assert abs(quat.to_axis_angle(q)[1] - angle) < 1e-6


def test_from_two_vectors_opposite() -> None:
    for u in (np.array([0, 0, 1.0]), np.array([1.0, 0, 0]), np.array([0.3, -0.2, 0.9])):
        q = quat.from_two_vectors(u, -u)
        np.testing.assert_allclose(quat.rotate(q, u), -u, atol=1e-12)


@given(nonzero_vecs())
def test_from_gravity_has_no_twist_and_puts_acc_up(acc: np.ndarray) -> None:
    q = quat.from_gravity(acc)
    assert abs(q[3]) < 1e-9  # no rotation component about world z (round-off near upside down)
    np.testing.assert_allclose(quat.rotate(q, acc), [0, 0, np.linalg.norm(acc)], atol=1e-9)


@given(unit_quats(), unit_quats(), finite)
def test_inclination_error_ignores_heading(q: np.ndarray, p: np.ndarray, yaw: float) -> None:
    z = quat.from_axis_angle([0, 0, 1], 3.0 * yaw)
    e1 = quat.inclination_error(q, p)
    e2 = quat.inclination_error(quat.multiply(z, q), p)
    assert abs(e1 - e2) < 1e-6
    assert quat.inclination_error(quat.multiply(z, p), p) < 1e-6


@given(unit_quats(), unit_quats())
def test_inclination_error_is_angle_between_body_verticals(q: np.ndarray, p: np.ndarray) -> None:
    # The world vertical seen in each body frame: R^T e_z.
    a = quat.to_matrix(q).T @ np.array([0, 0, 1.0])
    b = quat.to_matrix(p).T @ np.array([0, 0, 1.0])
    angle = math.acos(float(np.clip(a @ b, -1.0, 1.0)))
    assert abs(float(quat.inclination_error(q, p)) - angle) < 1e-6


@given(unit_quats(), unit_quats())
def test_angle_between(a: np.ndarray, b: np.ndarray) -> None:
    rel = quat.multiply(a, quat.conjugate(b))
    assert abs(quat.angle_between(a, b) - quat.to_axis_angle(rel)[1]) < 1e-6


def test_vectorised_forms_match_single() -> None:
    rng = np.random.default_rng(1)
    qs = quat.normalize(rng.normal(size=(5, 4)))
    ps = quat.normalize(rng.normal(size=(5, 4)))
    vs = rng.normal(size=(5, 3))
    prod = quat.multiply(qs, ps)
    mats = quat.to_matrix(qs)
    back = quat.from_matrix(mats)
    for i in range(5):
        np.testing.assert_allclose(prod[i], quat.multiply(qs[i], ps[i]))
        np.testing.assert_allclose(quat.rotate(qs, vs)[i], mats[i] @ vs[i], atol=1e-12)
        assert same_rotation(back[i], qs[i])
