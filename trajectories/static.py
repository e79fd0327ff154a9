"""Static poses: hold one pose, or visit a sequence of poses and hold each.

For the shape-deformation experiment (the paper's Fig. 7: consecutive static
shapes in the Y-Z plane) and the payload experiments (a fixed curved shape
while payloads are hung on the tip). A pose is either a tip position [m]
(``kind = "position"``) or a configuration q = (u_1, ..., u_n) [rad]
(``kind = "configuration"``). Between poses the reference moves by minimum
jerk over ``move_time``, so it is at rest at every pose.
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from trajectories.base import (
    Array,
    Kind,
    PointsLike,
    ReferenceSample,
    TrajectoryError,
    VecLike,
    check_positive,
    check_repeats,
    min_jerk,
)


class StaticPoses:
    """Visit poses in order, moving by minimum jerk and holding each.

    Timeline of one pass: [move to pose 0], hold, move to pose 1, hold, ...
    The first move exists only when ``start`` is given; later passes (repeats)
    move from the last pose back to the first.

    Args:
        poses: Poses (k, d): tip positions (d = 3) [m] or configurations
            (d = 2n) [rad].
        kind: ``position`` or ``configuration``.
        hold_time: Time at rest at each pose [s].
        move_time: Time of each move [s] (> 0 unless there is one pose and no
            start).
        start: Pose at t = 0 (e.g. the straight tip or q = 0), or None to start
            at pose 0.
        repeats: Passes through the poses [-].
    """

    def __init__(self, poses: PointsLike, kind: Kind = "configuration",
                 hold_time: float = 5.0, move_time: float = 3.0,
                 start: VecLike | None = None, repeats: int = 1) -> None:
        arr = np.asarray(poses, float)
        if arr.ndim != 2 or len(arr) == 0 or not np.all(np.isfinite(arr)):
            raise TrajectoryError(f"poses must be a non-empty (k, d) list of finite numbers, "
                                  f"got shape {arr.shape}")
        if kind == "position" and arr.shape[1] != 3:
            raise TrajectoryError(f"position poses need 3 entries [m], got {arr.shape[1]}")
        if kind == "configuration" and (arr.shape[1] % 2 or arr.shape[1] == 0):
            raise TrajectoryError(f"configuration poses need 2n entries [rad], got {arr.shape[1]}")
        if kind not in ("position", "configuration"):
            raise TrajectoryError(f"kind = {kind!r} must be 'position' or 'configuration'")
        self.kind: Kind = kind
        self.poses = arr
        self.hold_time = check_positive("hold_time", hold_time)
        self.repeats = check_repeats(repeats)
        self.start = None if start is None else np.asarray(start, float).reshape(-1)
        if self.start is not None and self.start.shape != (arr.shape[1],):
            raise TrajectoryError(f"start has {self.start.size} entries, poses have "
                                  f"{arr.shape[1]}")
        moves = len(arr) * self.repeats - (0 if self.start is not None else 1)
        self.move_time = check_positive("move_time", move_time) if moves else float(move_time)
        # (t_begin, from, to) per move and the time each hold ends
        self._events: list[tuple[float, tuple[float, ...], tuple[float, ...]]] = []
        t = 0.0
        prev = None if self.start is None else tuple(float(x) for x in self.start)
        for _ in range(self.repeats):
            for pose in arr:
                cur = tuple(float(x) for x in pose)
                if prev is not None:
                    self._events.append((t, prev, cur))
                    t += self.move_time
                else:
                    self._events.append((t, cur, cur))  # a zero-length "move"
                t += self.hold_time
                prev = cur
        self.duration = t
        self._begins = [e[0] for e in self._events]
        self._dim = arr.shape[1]

    def _value(self, t: float) -> tuple[list[float], list[float]]:
        i = max(bisect.bisect_right(self._begins, t) - 1, 0)
        t0, a, b = self._events[i]
        if a is b:
            return list(a), [0.0] * self._dim
        s, ds = min_jerk((t - t0) / self.move_time)
        rate = ds / self.move_time
        return ([x + (y - x) * s for x, y in zip(a, b, strict=True)],
                [(y - x) * rate for x, y in zip(a, b, strict=True)])

    def sample(self, t: float) -> ReferenceSample:
        """The reference at ``t`` [s]."""
        val, rate = self._value(min(max(t, 0.0), self.duration))
        v, r = np.array(val), np.array(rate)
        if self.kind == "position":
            return ReferenceSample(t, v, r, None, None)
        return ReferenceSample(t, None, None, None, None, v, r)


def hold_pose(pose: VecLike, duration: float, kind: Kind = "configuration",
              start: VecLike | None = None, move_time: float = 3.0) -> StaticPoses:
    """Hold one pose for ``duration`` [s] (after a move from ``start`` if given)."""
    return StaticPoses(np.atleast_2d(np.asarray(pose, float)), kind, hold_time=duration,
                       move_time=move_time, start=start)


def planar_shapes(bends: PointsLike, direction: float = math.pi / 2) -> Array:
    """Configurations whose sections all bend in one plane through the backbone.

    Args:
        bends: Per shape, the signed bending angle theta_i of each section [rad].
        direction: Bending-plane direction phi [rad]; pi/2 bends toward +y, so
            the shapes lie in the Y-Z plane as in the paper's Fig. 7.

    Returns:
        q per shape (k, 2n) [rad].
    """
    th = np.asarray(bends, float)
    if th.ndim != 2 or not np.all(np.isfinite(th)):
        raise TrajectoryError(f"bends must be a (k, n) list of finite angles [rad], "
                              f"got shape {th.shape}")
    q = np.empty((th.shape[0], 2 * th.shape[1]))
    q[:, 0::2] = th * math.cos(direction)
    q[:, 1::2] = th * math.sin(direction)
    return q
