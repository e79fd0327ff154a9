"""Smooth paths through waypoints (the paper's 3- and 4-waypoint trajectories).

A cubic spline per axis passes through every waypoint with continuous
position, velocity and acceleration. Knots are spaced in proportion to the
distance between waypoints, so the tip speed stays roughly even.

- ``closed = True``: a periodic spline that loops back to the first waypoint;
  each repeat is one more loop and the joins are C2.
- ``closed = False``: a clamped spline from the first to the last waypoint with
  zero velocity at both ends; repeats go back and forth (odd passes reversed),
  so the joins are at rest.

The spline is built with SciPy at construction; :meth:`Waypoints.sample`
evaluates the stored coefficients with plain floats.
"""

from __future__ import annotations

import bisect

import numpy as np
from scipy.interpolate import CubicSpline

from trajectories.base import (
    Kind,
    PointsLike,
    ReferenceSample,
    TrajectoryError,
    check_positive,
    check_repeats,
)


class Waypoints:
    """A C2 cubic-spline path through waypoints.

    Args:
        points: Waypoints (k, 3) in the base frame [m], k >= 2 (>= 3 if closed).
        period: Time of one pass (first to last, or once around if closed) [s].
        closed: Loop back to the first waypoint.
        repeats: Passes [-].

    Attributes:
        points: The waypoints (k, 3) [m].
        knots: Time at which each waypoint is reached within a pass [s].
    """

    kind: Kind = "position"

    def __init__(self, points: PointsLike, period: float, closed: bool = True,
                 repeats: int = 1) -> None:
        pts = np.asarray(points, float)
        if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
            raise TrajectoryError(f"waypoints must be a (k, 3) list of finite numbers [m], "
                                  f"got shape {pts.shape}")
        need = 3 if closed else 2
        if len(pts) < need:
            raise TrajectoryError(f"{len(pts)} waypoints given; a {'closed' if closed else 'open'}"
                                  f" path needs at least {need}")
        self.points = pts
        self.closed = bool(closed)
        self.period = check_positive("period", period)
        self.repeats = check_repeats(repeats)
        self.duration = self.period * self.repeats
        path = np.vstack([pts, pts[:1]]) if closed else pts
        chords = np.linalg.norm(np.diff(path, axis=0), axis=1)
        if np.any(chords < 1e-9):
            i = int(np.argmin(chords))
            raise TrajectoryError(f"waypoints {i} and {(i + 1) % len(pts)} coincide "
                                  f"({pts[i].tolist()} m)")
        knots = np.concatenate([[0.0], np.cumsum(chords)])
        knots *= self.period / knots[-1]
        knots[-1] = self.period
        self.knots = knots[: len(pts)] if closed else knots
        spline = CubicSpline(knots, path, bc_type="periodic" if closed else "clamped")
        self._x = [float(x) for x in knots]
        # coefficients per segment, per axis, highest power first
        self._coef = [[tuple(float(spline.c[k, seg, ax]) for k in range(4)) for ax in range(3)]
                      for seg in range(len(knots) - 1)]
        self._last = len(knots) - 2

    def _eval(self, tau: float) -> tuple[list[float], list[float]]:
        seg = min(max(bisect.bisect_right(self._x, tau) - 1, 0), self._last)
        d = tau - self._x[seg]
        pos: list[float] = []
        vel: list[float] = []
        for c3, c2, c1, c0 in self._coef[seg]:
            pos.append(((c3 * d + c2) * d + c1) * d + c0)
            vel.append((3.0 * c3 * d + 2.0 * c2) * d + c1)
        return pos, vel

    def sample(self, t: float) -> ReferenceSample:
        """The reference at ``t`` [s]."""
        hold = t > self.duration
        tau = 0.0 if t < 0.0 else (self.duration if hold else t)
        lap = min(int(tau / self.period), self.repeats - 1)
        local = tau - lap * self.period
        if not self.closed and lap % 2 == 1:
            pos, vel = self._eval(self.period - local)
            vel = [-v for v in vel]
        else:
            pos, vel = self._eval(local)
        return ReferenceSample(t, np.array(pos), np.zeros(3) if hold else np.array(vel),
                               None, None)
