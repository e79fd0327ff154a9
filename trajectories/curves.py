"""Closed curves in a plane: circle, spiral, figure-eight.

Each curve lives in the plane through ``centre`` [m] with unit ``normal``;
angle 0 is the plane's first axis (see :class:`~trajectories.base.Plane`),
turned by ``start_angle`` [rad]. ``size`` is the curve's diameter (its width
for the figure-eight) [m], ``period`` the time of one lap [s] and ``repeats``
the number of laps. Travel is counter-clockwise about the normal.

Curves start on the curve, at full speed; frame them with
:func:`trajectories.base.with_approach` to start from rest at a given point.
"""

from __future__ import annotations

import math

import numpy as np

from trajectories.base import (
    Kind,
    Plane,
    ReferenceSample,
    TrajectoryError,
    VecLike,
    check_positive,
    check_repeats,
)


class _PlaneCurve:
    """Shared plumbing: clamping, holding at the end, output arrays."""

    kind: Kind = "position"

    def __init__(self, centre: VecLike, normal: VecLike, period: float,
                 repeats: int, start_angle: float) -> None:
        self.plane = Plane.make(centre, normal, start_angle)
        self.period = check_positive("period", period)
        self.repeats = check_repeats(repeats)
        self.duration = self._lap_time() * self.repeats
        c, n, e1, e2 = self.plane
        self._c = c
        self._n = n
        self._e1 = e1
        self._e2 = e2

    def _lap_time(self) -> float:
        return self.period

    def _local(self, tau: float) -> tuple[float, float, float, float, float, float]:
        """In-plane (a, b, h) coordinates and their rates at time ``tau``."""
        raise NotImplementedError

    def sample(self, t: float) -> ReferenceSample:
        """The reference at ``t`` [s]."""
        hold = t > self.duration
        tau = 0.0 if t < 0.0 else (self.duration if hold else t)
        a, b, h, da, db, dh = self._local(tau)
        c, n, e1, e2 = self._c, self._n, self._e1, self._e2
        pos = np.array([c[0] + a * e1[0] + b * e2[0] + h * n[0],
                        c[1] + a * e1[1] + b * e2[1] + h * n[1],
                        c[2] + a * e1[2] + b * e2[2] + h * n[2]])
        if hold:
            vel = np.zeros(3)
        else:
            vel = np.array([da * e1[0] + db * e2[0] + dh * n[0],
                            da * e1[1] + db * e2[1] + dh * n[1],
                            da * e1[2] + db * e2[2] + dh * n[2]])
        return ReferenceSample(t, pos, vel, None, None)


class Circle(_PlaneCurve):
    """A circle of diameter ``size`` [m] about ``centre``.

    Args:
        centre: Centre [m].
        normal: Plane normal [-].
        size: Diameter [m].
        period: Time per lap [s].
        repeats: Laps [-].
        start_angle: Angle of the first point about the normal [rad].
    """

    def __init__(self, centre: VecLike, normal: VecLike, size: float,
                 period: float, repeats: int = 1, start_angle: float = 0.0) -> None:
        self.radius = 0.5 * check_positive("size", size)
        super().__init__(centre, normal, period, repeats, start_angle)
        self._w = 2.0 * math.pi / self.period

    def _local(self, tau: float) -> tuple[float, float, float, float, float, float]:
        r, w = self.radius, self._w
        ca, sa = math.cos(w * tau), math.sin(w * tau)
        return r * ca, r * sa, 0.0, -r * w * sa, r * w * ca, 0.0


class Spiral(_PlaneCurve):
    """A spiral out from radius r0 to r1 over ``turns`` laps and back in.

    The radius follows a raised cosine, r = r0 + (r1 - r0) (1 - cos(2 pi tau / T)) / 2
    with T = 2 turns period, so it grows over ``turns`` laps, shrinks over as
    many, and joins smoothly at repeats. ``rise`` lifts the curve along the
    normal with the same profile (0: a flat spiral; > 0: a 3D bowl).

    Args:
        centre: Centre [m].
        normal: Plane normal [-].
        size: Outer diameter 2 r1 [m].
        period: Time per lap [s].
        turns: Laps outward (and as many inward) per repeat [-].
        inner_size: Inner diameter 2 r0 [m] (0: start at the centre).
        rise: Height gained along the normal at the outer radius [m].
        repeats: Out-and-back cycles [-].
        start_angle: Angle of the first point about the normal [rad].
    """

    def __init__(self, centre: VecLike, normal: VecLike, size: float,
                 period: float, turns: float = 3.0, inner_size: float = 0.0,
                 rise: float = 0.0, repeats: int = 1, start_angle: float = 0.0) -> None:
        self.r1 = 0.5 * check_positive("size", size)
        self.r0 = 0.5 * float(inner_size)
        if not 0.0 <= self.r0 < self.r1:
            raise TrajectoryError(
                f"inner_size = {inner_size!r} must be in [0, size = {size!r}) [m]")
        self.turns = check_positive("turns", turns)
        if not math.isfinite(rise):
            raise TrajectoryError(f"rise = {rise!r} must be finite [m]")
        self.rise = float(rise)
        super().__init__(centre, normal, period, repeats, start_angle)
        self._w = 2.0 * math.pi / self.period
        self._wc = 2.0 * math.pi / self._lap_time()

    def _lap_time(self) -> float:
        return 2.0 * self.turns * self.period

    def _local(self, tau: float) -> tuple[float, float, float, float, float, float]:
        wc = self._wc
        g = 0.5 * (1.0 - math.cos(wc * tau))
        dg = 0.5 * wc * math.sin(wc * tau)
        dr = self.r1 - self.r0
        r, rd = self.r0 + dr * g, dr * dg
        w = self._w
        ca, sa = math.cos(w * tau), math.sin(w * tau)
        return (r * ca, r * sa, self.rise * g,
                rd * ca - r * w * sa, rd * sa + r * w * ca, self.rise * dg)


class FigureEight(_PlaneCurve):
    """A figure-eight (lemniscate of Gerono) through ``centre``.

    a = (size / 2) sin(w t), b = (aspect size / 2) sin(2 w t): width ``size``
    along the plane's first axis, height ``aspect * size``; it starts at the
    crossing point, the centre.

    Args:
        centre: Crossing point [m].
        normal: Plane normal [-].
        size: Width [m].
        period: Time per figure [s].
        aspect: Height / width [-] (0.5 is Gerono's own shape).
        repeats: Figures [-].
        start_angle: Direction of the long axis about the normal [rad].
    """

    def __init__(self, centre: VecLike, normal: VecLike, size: float,
                 period: float, aspect: float = 0.5, repeats: int = 1,
                 start_angle: float = 0.0) -> None:
        self.half_width = 0.5 * check_positive("size", size)
        self.half_height = 0.5 * check_positive("aspect", aspect) * float(size)
        super().__init__(centre, normal, period, repeats, start_angle)
        self._w = 2.0 * math.pi / self.period

    def _local(self, tau: float) -> tuple[float, float, float, float, float, float]:
        w, ha, hb = self._w, self.half_width, self.half_height
        s1, c1 = math.sin(w * tau), math.cos(w * tau)
        s2, c2 = math.sin(2.0 * w * tau), math.cos(2.0 * w * tau)
        return ha * s1, hb * s2, 0.0, ha * w * c1, 2.0 * hb * w * c2, 0.0
