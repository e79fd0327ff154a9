"""Unit-quaternion maths in plain numpy (off the hot path, and for tests).

Convention: q = (w, x, y, z), Hamilton product, and a quaternion maps body
coordinates to world coordinates: v_world = q * (0, v_body) * conj(q), i.e.
``rotate(q, v) == to_matrix(q) @ v``. Every function accepts a single
quaternion of shape (4,) or a stack of shape (..., 4) (vectors (..., 3)) and
broadcasts over the leading axes.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

#: Below this rotation angle the series forms of exp/log are used [rad].
_SMALL_ANGLE = 1e-8


def identity() -> Array:
    """The identity rotation (1, 0, 0, 0)."""
    return np.array([1.0, 0.0, 0.0, 0.0])


def normalize(q: ArrayLike) -> Array:
    """Scale to unit norm.

    Args:
        q: Quaternion(s) (..., 4), not zero.

    Returns:
        Unit quaternion(s) (..., 4).
    """
    q = np.asarray(q, dtype=float)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def canonical(q: ArrayLike) -> Array:
    """The representative with w >= 0 (q and -q are the same rotation)."""
    q = np.asarray(q, dtype=float)
    return np.where(q[..., :1] < 0.0, -q, q)


def multiply(a: ArrayLike, b: ArrayLike) -> Array:
    """Hamilton product a * b (apply b first, then a).

    Args:
        a: Quaternion(s) (..., 4).
        b: Quaternion(s) (..., 4).

    Returns:
        The product (..., 4).
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def conjugate(q: ArrayLike) -> Array:
    """Conjugate (w, -x, -y, -z): the inverse of a unit quaternion."""
    return np.asarray(q, dtype=float) * np.array([1.0, -1.0, -1.0, -1.0])


def rotate(q: ArrayLike, v: ArrayLike) -> Array:
    """Rotate body vector(s) v into the world frame: R(q) v.

    Args:
        q: Unit quaternion(s) (..., 4).
        v: Vector(s) (..., 3).

    Returns:
        The rotated vector(s) (..., 3).
    """
    qa = np.asarray(q, dtype=float)
    va = np.asarray(v, dtype=float)
    u = qa[..., 1:]
    w = qa[..., :1]
    t = 2.0 * np.cross(u, va)
    return va + w * t + np.cross(u, t)


def to_matrix(q: ArrayLike) -> Array:
    """Rotation matrix (body to world) of unit quaternion(s).

    Args:
        q: Unit quaternion(s) (..., 4).

    Returns:
        Rotation matrices (..., 3, 3).
    """
    q = np.asarray(q, dtype=float)
    w, x, y, z = np.moveaxis(q, -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def from_matrix(m: ArrayLike) -> Array:
    """Unit quaternion (w >= 0) of rotation matrix(es), by Shepperd's method.

    Args:
        m: Rotation matrices (..., 3, 3) (body to world).

    Returns:
        Quaternion(s) (..., 4) with w >= 0.
    """
    m = np.asarray(m, dtype=float)
    shape = m.shape[:-2]
    r = m.reshape(-1, 3, 3)
    out = np.empty((r.shape[0], 4))
    tr = np.trace(r, axis1=1, axis2=2)
    diag = np.stack([tr, r[:, 0, 0], r[:, 1, 1], r[:, 2, 2]], axis=1)
    pick = np.argmax(diag, axis=1)
    for i in range(r.shape[0]):
        a = r[i]
        k = pick[i]
        if k == 0:
            s = 2.0 * np.sqrt(1.0 + tr[i])
            out[i] = [
                0.25 * s,
                (a[2, 1] - a[1, 2]) / s,
                (a[0, 2] - a[2, 0]) / s,
                (a[1, 0] - a[0, 1]) / s,
            ]
        elif k == 1:
            s = 2.0 * np.sqrt(1.0 + a[0, 0] - a[1, 1] - a[2, 2])
            out[i] = [
                (a[2, 1] - a[1, 2]) / s,
                0.25 * s,
                (a[0, 1] + a[1, 0]) / s,
                (a[0, 2] + a[2, 0]) / s,
            ]
        elif k == 2:
            s = 2.0 * np.sqrt(1.0 + a[1, 1] - a[0, 0] - a[2, 2])
            out[i] = [
                (a[0, 2] - a[2, 0]) / s,
                (a[0, 1] + a[1, 0]) / s,
                0.25 * s,
                (a[1, 2] + a[2, 1]) / s,
            ]
        else:
            s = 2.0 * np.sqrt(1.0 + a[2, 2] - a[0, 0] - a[1, 1])
            out[i] = [
                (a[1, 0] - a[0, 1]) / s,
                (a[0, 2] + a[2, 0]) / s,
                (a[1, 2] + a[2, 1]) / s,
                0.25 * s,
            ]
    return canonical(normalize(out)).reshape(*shape, 4)


def exp(rotvec: ArrayLike) -> Array:
    """Quaternion of a rotation vector (axis times angle [rad]).

    Args:
        rotvec: Rotation vector(s) (..., 3) [rad].

    Returns:
        Unit quaternion(s) (..., 4).
    """
    r = np.asarray(rotvec, dtype=float)
    angle = np.linalg.norm(r, axis=-1, keepdims=True)
    half = 0.5 * angle
    small = angle < _SMALL_ANGLE
    # sin(a/2)/a, with its series near zero so tiny rotations stay exact
    k = np.where(small, 0.5 - angle**2 / 48.0, np.sin(half) / np.where(small, 1.0, angle))
    return np.concatenate([np.cos(half), k * r], axis=-1)


def log(q: ArrayLike) -> Array:
    """Rotation vector (axis times angle in [0, pi] [rad]) of unit quaternion(s).

    Args:
        q: Unit quaternion(s) (..., 4).

    Returns:
        Rotation vector(s) (..., 3) [rad].
    """
    q = canonical(q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    small = s < _SMALL_ANGLE
    k = np.where(small, 2.0 / np.where(small, q[..., :1], 1.0), angle / np.where(small, 1.0, s))
    return k * v


def from_axis_angle(axis: ArrayLike, angle: ArrayLike) -> Array:
    """Quaternion of a rotation by ``angle`` [rad] about ``axis`` (any length > 0)."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    return exp(a * np.asarray(angle, dtype=float)[..., None])


def to_axis_angle(q: ArrayLike) -> tuple[Array, Array]:
    """Unit axis (..., 3) and angle in [0, pi] (...) [rad]; axis is e_x at zero angle."""
    r = log(q)
    angle = np.linalg.norm(r, axis=-1)
    safe = np.where(angle[..., None] > _SMALL_ANGLE, r, np.array([1.0, 0.0, 0.0]))
    return safe / np.linalg.norm(safe, axis=-1, keepdims=True), angle


def from_two_vectors(u: ArrayLike, v: ArrayLike) -> Array:
    """The smallest rotation that turns the direction of u into that of v.

    Args:
        u: Vector(s) (..., 3), not zero.
        v: Vector(s) (..., 3), not zero.

    Returns:
        Unit quaternion(s) (..., 4) with rotate(q, u/|u|) = v/|v|. For
        opposite vectors the rotation is by pi about an axis normal to u.
    """
    ua = np.asarray(u, dtype=float)
    va = np.asarray(v, dtype=float)
    ua = ua / np.linalg.norm(ua, axis=-1, keepdims=True)
    va = va / np.linalg.norm(va, axis=-1, keepdims=True)
    d = np.sum(ua * va, axis=-1, keepdims=True)
    c = np.cross(ua, va)
    q = np.concatenate([1.0 + d, c], axis=-1)
    # Opposite vectors: any axis normal to u; take the one from the smallest component.
    opposite = (1.0 + d[..., 0]) < 1e-12
    if np.any(opposite):
        uo = np.broadcast_to(ua, q.shape[:-1] + (3,))[opposite]
        helper = np.eye(3)[np.argmin(np.abs(uo), axis=-1)]
        axis = np.cross(uo, helper)
        q[opposite] = np.concatenate([np.zeros((axis.shape[0], 1)), axis], axis=-1)
    return normalize(q)


def angle_between(a: ArrayLike, b: ArrayLike) -> Array:
    """Rotation angle of a * conj(b), in [0, pi] [rad]."""
    e = multiply(a, conjugate(b))
    return 2.0 * np.arccos(np.clip(np.abs(e[..., 0]), 0.0, 1.0))


def inclination_error(q_est: ArrayLike, q_true: ArrayLike) -> Array:
    """Inclination (tilt) error that ignores heading, as BROAD defines it.

    With the earth-frame error q_err = q_est * conj(q_true), the error is
    2 arccos(sqrt(w^2 + z^2)) of q_err: the angle between the estimated and
    true vertical axes, whatever the yaw.

    Args:
        q_est: Estimated unit quaternion(s) (..., 4), body to world.
        q_true: True unit quaternion(s) (..., 4), body to world.

    Returns:
        Inclination error(s) (...) [rad].
    """
    e = multiply(q_est, conjugate(q_true))
    c = np.sqrt(e[..., 0] ** 2 + e[..., 3] ** 2) / np.linalg.norm(e, axis=-1)
    return 2.0 * np.arccos(np.clip(c, 0.0, 1.0))


def from_gravity(acc: ArrayLike) -> Array:
    """Zero-yaw orientation whose body-frame gravity direction is ``acc``.

    At rest an accelerometer measures the specific force (0, 0, +g) in the
    world frame, so the orientation maps acc/|acc| onto e_z.

    Args:
        acc: Accelerometer reading(s) (..., 3) [m/s^2], not zero.

    Returns:
        Unit quaternion(s) (..., 4), body to world.
    """
    return from_two_vectors(acc, np.array([0.0, 0.0, 1.0]))
