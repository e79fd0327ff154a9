"""The reference protocol, its sample type and the helpers every reference shares.

A reference is a function of time. The control loop calls
:meth:`Reference.sample` once per tick (1 kHz), so ``sample`` does plain float
maths with the :mod:`math` module and builds its few output arrays at the end;
everything else (plane bases, spline coefficients, boundary polynomials) is
computed once at construction. Velocities are analytic derivatives.

Conventions: positions are the tip point in the robot base frame [m] (z up the
backbone at the base), velocities [m/s]; tip roll/pitch as returned by
``estimation.kinematics.Kinematics.f_rp`` [rad] and their rates [rad/s];
configurations q = (u_1, ..., u_n) [rad] as in DESIGN.md section 2.

Before ``0`` a reference returns its first sample; after :attr:`duration` it
holds its last position with zero velocity.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal, NamedTuple, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from hardware.errors import TdcrError

Array = NDArray[np.float64]
Vec3 = tuple[float, float, float]
#: A vector given as a sequence of floats or an array.
VecLike = Sequence[float] | NDArray[np.float64]
#: A list of points, (k, d): a sequence of sequences or an array.
PointsLike = Sequence[Sequence[float]] | NDArray[np.float64]

#: The three kinds of reference.
Kind = Literal["position", "attitude", "configuration"]
KINDS: tuple[Kind, ...] = ("position", "attitude", "configuration")


class TrajectoryError(TdcrError):
    """A reference was built from invalid parameters (the message names them)."""


class ReferenceSample(NamedTuple):
    """The reference at one instant. Fields a reference does not set are None.

    Attributes:
        t: Time since the reference started [s].
        position: Tip position (3,) in the base frame [m].
        velocity: Tip velocity (3,) [m/s].
        roll_pitch: Tip roll and pitch (2,) [rad].
        roll_pitch_rate: Their rates (2,) [rad/s].
        q: Configuration target (2n,) [rad], for configuration references.
        q_rate: Its rate (2n,) [rad/s].
    """

    t: float
    position: Array | None
    velocity: Array | None
    roll_pitch: Array | None
    roll_pitch_rate: Array | None
    q: Array | None = None
    q_rate: Array | None = None


@runtime_checkable
class Reference(Protocol):
    """What the control loop and the reachability check need from a reference.

    Attributes:
        kind: ``position`` (tip position and velocity), ``attitude`` (tip
            roll/pitch and rates) or ``configuration`` (q and q rate).
        duration: Total duration, approach and repeats included [s].
    """

    kind: Kind
    duration: float

    def sample(self, t: float) -> ReferenceSample:
        """The reference at time ``t`` [s] (cheap: called every control tick)."""
        ...


# --- small shared maths --------------------------------------------------------------


def min_jerk(x: float) -> tuple[float, float]:
    """Minimum-jerk profile s(x) = 10x^3 - 15x^4 + 6x^5 on [0, 1] and ds/dx.

    Args:
        x: Normalised time, clamped to [0, 1] [-].

    Returns:
        (s, ds/dx) [-].
    """
    if x <= 0.0:
        return 0.0, 0.0
    if x >= 1.0:
        return 1.0, 0.0
    x2 = x * x
    return x2 * x * (10.0 + x * (-15.0 + 6.0 * x)), 30.0 * x2 * (1.0 + x * (-2.0 + x))


def unit(v: VecLike, name: str = "vector") -> Vec3:
    """Normalise a 3-vector.

    Raises:
        TrajectoryError: If it is (nearly) zero or not 3 finite numbers.
    """
    a = np.asarray(v, float).reshape(-1)
    n = float(np.linalg.norm(a)) if a.size == 3 else 0.0
    if a.size != 3 or not math.isfinite(n) or n < 1e-12:
        raise TrajectoryError(f"{name} = {list(a)} must be a non-zero 3-vector")
    return (float(a[0] / n), float(a[1] / n), float(a[2] / n))


class Plane(NamedTuple):
    """A plane through ``centre`` with an orthonormal in-plane basis.

    Attributes:
        centre: Origin of the plane [m].
        normal: Unit normal [-].
        e1: First in-plane axis (angle 0) [-].
        e2: Second in-plane axis, normal x e1 (angle +90 deg) [-].
    """

    centre: Vec3
    normal: Vec3
    e1: Vec3
    e2: Vec3

    @staticmethod
    def make(centre: VecLike, normal: VecLike = (0.0, 0.0, 1.0),
             start_angle: float = 0.0) -> Plane:
        """Build the plane and its basis.

        e1 is base x projected into the plane (base y if x is nearly the
        normal), turned by ``start_angle`` [rad] about the normal.

        Raises:
            TrajectoryError: If the normal is zero or the centre not 3 numbers.
        """
        c = np.asarray(centre, float).reshape(-1)
        if c.size != 3 or not np.all(np.isfinite(c)):
            raise TrajectoryError(f"centre = {list(c)} must be 3 finite numbers [m]")
        n = np.array(unit(normal, "normal"))
        ref = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        a = ref - n * float(ref @ n)
        a /= np.linalg.norm(a)
        b = np.cross(n, a)
        ca, sa = math.cos(start_angle), math.sin(start_angle)
        e1 = ca * a + sa * b
        e2 = np.cross(n, e1)

        def t3(x: Array) -> Vec3:
            return (float(x[0]), float(x[1]), float(x[2]))

        return Plane(t3(c), t3(n), t3(e1), t3(e2))


class Quintic:
    """A quintic per axis from one (value, rate, second derivative) state to another.

    Defined over ``[0, duration]``; C2 at both ends.

    Args:
        p0: Start value (d,).
        v0: Start rate (d,).
        a0: Start second derivative (d,).
        p1: End value (d,).
        v1: End rate (d,).
        a1: End second derivative (d,).
        duration: Time to go from start to end [s] (> 0).
    """

    def __init__(self, p0: VecLike, v0: VecLike,
                 a0: VecLike, p1: VecLike,
                 v1: VecLike, a1: VecLike,
                 duration: float) -> None:
        if not duration > 0.0:
            raise TrajectoryError(f"quintic duration = {duration!r} must be > 0 [s]")
        tt = float(duration)
        self.duration = tt
        m = np.array([
            [1, 0, 0, 0, 0, 0],
            [0, 1, 0, 0, 0, 0],
            [0, 0, 2, 0, 0, 0],
            [1, tt, tt**2, tt**3, tt**4, tt**5],
            [0, 1, 2 * tt, 3 * tt**2, 4 * tt**3, 5 * tt**4],
            [0, 0, 2, 6 * tt, 12 * tt**2, 20 * tt**3],
        ], float)
        rhs = np.array([p0, v0, a0, p1, v1, a1], float)
        coef = np.linalg.solve(m, rhs)  # (6, d)
        self.dim = coef.shape[1]
        # Per axis, highest power first, as plain floats for Horner in sample().
        self._c = [tuple(float(x) for x in coef[::-1, k]) for k in range(self.dim)]

    def at(self, tau: float) -> tuple[list[float], list[float]]:
        """Value and rate at ``tau`` [s], clamped to [0, duration]."""
        tau = min(max(tau, 0.0), self.duration)
        pos: list[float] = []
        vel: list[float] = []
        for c5, c4, c3, c2, c1, c0 in self._c:
            pos.append(((((c5 * tau + c4) * tau + c3) * tau + c2) * tau + c1) * tau + c0)
            vel.append((((5.0 * c5 * tau + 4.0 * c4) * tau + 3.0 * c3) * tau + 2.0 * c2)
                       * tau + c1)
        return pos, vel


def acceleration_at(ref: Reference, t: float, h: float = 1e-4) -> Array:
    """Tip acceleration [m/s^2] by one-sided differences of the analytic velocity.

    Used at construction only (boundary conditions of approach segments); the
    stencil stays inside the reference when ``t`` is at either end.
    """
    s = 1.0 if t + 2 * h <= ref.duration else -1.0
    v = [_vel(ref.sample(t + s * k * h)) for k in range(3)]
    return s * (-3.0 * v[0] + 4.0 * v[1] - v[2]) / (2.0 * h)


def _vel(smp: ReferenceSample) -> Array:
    if smp.velocity is None:
        raise TrajectoryError("an approach segment needs a position reference")
    return smp.velocity


def path_length(ref: Reference, t0: float = 0.0, t1: float | None = None,
                n: int = 4000) -> float:
    """Length of the tip path between ``t0`` and ``t1`` [m] (construction-time use).

    Integrates |velocity| with the trapezoid rule over ``n`` intervals.
    """
    t1 = ref.duration if t1 is None else t1
    ts = np.linspace(t0, t1, n + 1)
    speeds = np.array([float(np.linalg.norm(_vel(ref.sample(float(t))))) for t in ts])
    return float(np.sum(0.5 * (speeds[1:] + speeds[:-1]) * np.diff(ts)))


class Approach:
    """A position reference framed by a smooth approach and a smooth stop.

    The approach is a quintic from ``start`` at rest to the inner reference's
    first position, velocity and acceleration; the stop is a quintic from the
    inner reference's last state to rest at the point it would coast to
    (p_end + v_end T / 2). Position, velocity and acceleration are continuous
    at both joins.

    Args:
        inner: The position reference to frame.
        start: Start tip position [m] (e.g. the straight-pose tip), or None to
            start at the inner reference's first point (no approach).
        approach_time: Approach duration [s]; 0 for none.
        stop_time: Stop duration [s]; 0 to hold the last point at once.
    """

    kind: Kind = "position"

    def __init__(self, inner: Reference, start: VecLike | None,
                 approach_time: float, stop_time: float = 0.0) -> None:
        if inner.kind != "position":
            raise TrajectoryError(f"an approach needs a position reference, not {inner.kind!r}")
        if approach_time < 0.0 or stop_time < 0.0:
            raise TrajectoryError(
                f"approach_time = {approach_time!r}, stop_time = {stop_time!r} must be >= 0 [s]")
        self.inner = inner
        first = inner.sample(0.0)
        p1, v1 = _pos(first), _vel(first)
        self._in: Quintic | None = None
        self.approach_time = 0.0
        if start is not None and approach_time > 0.0:
            a1 = acceleration_at(inner, 0.0)
            self._in = Quintic(start, (0, 0, 0), (0, 0, 0), p1, v1, a1, approach_time)
            self.approach_time = float(approach_time)
        last = inner.sample(inner.duration)
        pe, ve = _pos(last), _vel(last)
        self._out: Quintic | None = None
        self.stop_time = 0.0
        if stop_time > 0.0 and float(np.linalg.norm(ve)) > 1e-12:
            ae = acceleration_at(inner, inner.duration)
            self._out = Quintic(pe, ve, ae, pe + 0.5 * stop_time * ve, (0, 0, 0), (0, 0, 0),
                                stop_time)
            self.stop_time = float(stop_time)
        self.duration = self.approach_time + inner.duration + self.stop_time
        self._t_inner_end = self.approach_time + inner.duration
        self._end = (pe if self._out is None
                     else np.array(self._out.at(self._out.duration)[0]))

    def sample(self, t: float) -> ReferenceSample:
        """The reference at ``t`` [s]."""
        if t > self.duration:
            return ReferenceSample(t, self._end.copy(), np.zeros(3), None, None)
        if self._in is not None and t < self.approach_time:
            p, v = self._in.at(t)
            return ReferenceSample(t, np.array(p), np.array(v), None, None)
        if t <= self._t_inner_end or self._out is None:
            s = self.inner.sample(t - self.approach_time)
            return ReferenceSample(t, s.position, s.velocity, None, None)
        p, v = self._out.at(t - self._t_inner_end)
        return ReferenceSample(t, np.array(p), np.array(v), None, None)


def with_approach(inner: Reference, start: VecLike | None, approach_time: float,
                  stop_time: float = 0.0) -> Reference:
    """Frame a position reference with a smooth approach from ``start`` and a smooth stop.

    See :class:`Approach`; returns ``inner`` itself when both times are zero.
    """
    if (start is None or approach_time == 0.0) and stop_time == 0.0:
        return inner
    return Approach(inner, start, approach_time, stop_time)


def _pos(smp: ReferenceSample) -> Array:
    if smp.position is None:
        raise TrajectoryError("an approach segment needs a position reference")
    return smp.position


def check_positive(name: str, value: float) -> float:
    """Return ``value`` as float if finite and > 0, else raise naming it."""
    v = float(value)
    if not (math.isfinite(v) and v > 0.0):
        raise TrajectoryError(f"{name} = {value!r} must be a finite number > 0")
    return v


def check_repeats(repeats: int) -> int:
    """Return ``repeats`` if it is an integer >= 1, else raise."""
    if isinstance(repeats, bool) or int(repeats) != repeats or repeats < 1:
        raise TrajectoryError(f"repeats = {repeats!r} must be an integer >= 1")
    return int(repeats)
