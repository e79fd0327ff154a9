"""The spark: radial strokes out from a centre and back.

Stroke j goes from ``centre`` out to radius ``size / 2`` along in-plane
direction ``start_angle + 2 pi j / strokes`` and back, each half a
minimum-jerk move, so the tip is at rest at the centre and at each stroke's
outer end; position and velocity are continuous everywhere.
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
    min_jerk,
)


class Spark:
    """Radial strokes out and back in the plane through ``centre``.

    Args:
        centre: Centre [m].
        normal: Plane normal [-].
        size: Diameter of the star, twice the stroke length [m].
        period: Time of all ``strokes`` strokes, out and back [s].
        strokes: Number of directions [-] (>= 1).
        repeats: Stars [-].
        start_angle: Direction of the first stroke about the normal [rad].
    """

    kind: Kind = "position"

    def __init__(self, centre: VecLike, normal: VecLike, size: float,
                 period: float, strokes: int = 6, repeats: int = 1,
                 start_angle: float = 0.0) -> None:
        if isinstance(strokes, bool) or int(strokes) != strokes or strokes < 1:
            raise TrajectoryError(f"strokes = {strokes!r} must be an integer >= 1")
        self.strokes = int(strokes)
        self.radius = 0.5 * check_positive("size", size)
        self.period = check_positive("period", period)
        self.repeats = check_repeats(repeats)
        self.duration = self.period * self.repeats
        self.plane = Plane.make(centre, normal, start_angle)
        c, _, e1, e2 = self.plane
        self._c = c
        self._half = 0.5 * self.period / self.strokes
        self._dirs = []
        for j in range(self.strokes):
            a = 2.0 * math.pi * j / self.strokes
            ca, sa = math.cos(a), math.sin(a)
            self._dirs.append(tuple(ca * e1[k] + sa * e2[k] for k in range(3)))

    def sample(self, t: float) -> ReferenceSample:
        """The reference at ``t`` [s]."""
        hold = t > self.duration
        tau = 0.0 if t < 0.0 else (self.duration if hold else t)
        n_half = int(tau / self._half)
        n_half = min(n_half, 2 * self.strokes * self.repeats - 1)
        x = (tau - n_half * self._half) / self._half
        s, ds = min_jerk(x)
        if n_half % 2:  # the way back
            s, ds = 1.0 - s, -ds
        d = self._dirs[(n_half // 2) % self.strokes]
        r = self.radius * s
        rd = 0.0 if hold else self.radius * ds / self._half
        c = self._c
        pos = np.array([c[0] + r * d[0], c[1] + r * d[1], c[2] + r * d[2]])
        return ReferenceSample(t, pos, np.array([rd * d[0], rd * d[1], rd * d[2]]), None, None)
