"""Build a reference from a TOML table, strictly: every key checked, unknown keys refused.

Units are SI: [m], [s], [rad], [m/s]. Example (an experiment file's
``[trajectory]`` table)::

    [trajectory]
    type = "circle"
    centre = [0.0, 0.0, 0.40]   # [m] in the robot base frame
    normal = [0.0, 0.0, 1.0]
    size = 0.08                 # [m] diameter
    period = 12.0               # [s] per lap (or give speed = 0.02 [m/s])
    repeats = 3
    approach = 3.0              # [s] from the start point, at rest

Keys by ``type``:

``circle``, ``spiral``, ``figure8``, ``spark`` (curves in a plane)
    - ``centre`` (required): 3 numbers [m], the curve's centre (the crossing
      point of the figure-eight, the hub of the spark).
    - ``normal``: 3 numbers, the plane normal (default [0, 0, 1]).
    - ``size`` (required): diameter [m] (figure-eight: width; spiral: outer
      diameter; spark: twice the stroke length), in (0, 2].
    - ``period`` [s], in (0, 3600]: time per lap (spiral: per turn; figure-eight:
      per figure; spark: per star of all strokes).
    - ``speed`` [m/s], in (0, 2]: mean tip speed; sets the period from the
      path length instead. Give exactly one of ``period`` and ``speed``.
    - ``repeats``: laps (spiral: out-and-back cycles), integer in [1, 10000],
      default 1.
    - ``start_angle`` [rad]: where on the curve it starts, about the normal
      from the plane's first axis (default 0).
    - ``start``: 3 numbers [m], where the approach starts; default the
      caller's ``start_position`` (e.g. the straight-pose tip), else the centre.
    - ``approach`` [s], in [0, 600]: duration of the smooth approach from the
      start point at rest onto the curve (default 3; 0 for none).
    - ``stop`` [s], in [0, 600]: duration of the smooth stop after the last lap
      (default 1; 0 to stop dead).
    - spiral only: ``turns`` laps outward per cycle (and as many back), in
      (0, 100], default 3; ``inner_size`` [m] inner diameter, default 0;
      ``rise`` [m] height along the normal at the outer radius, default 0.
    - figure8 only: ``aspect`` height / width, in (0, 10], default 0.5.
    - spark only: ``strokes`` number of radial strokes, integer in [1, 64],
      default 6.

``waypoints``
    - ``waypoints`` (required): list of [x, y, z] [m], 2 to 64 of them
      (3 or more if closed).
    - ``closed``: loop back to the first waypoint (default true); open paths
      go back and forth on repeats.
    - ``period`` [s] per pass, or ``speed`` [m/s]; ``repeats``, ``start``,
      ``approach``, ``stop`` as above (the approach ends on the first waypoint).

``attitude`` (tip roll/pitch)
    - ``sequence``: ``"durability"`` (the 90 s motion of
      :func:`~trajectories.attitude.durability_sequence`) or ``"segments"``
      (default), read from ``[[trajectory.segments]]``.
    - ``amplitude`` [rad], in (0, 1.5]: largest angle of the durability
      sequence (default 0.5236, 30 deg); only with ``sequence = "durability"``.
    - ``start_roll_pitch``: 2 numbers [rad], angles at t = 0 (default [0, 0]).
    - ``repeats``: as above.
    - each ``[[trajectory.segments]]``: ``kind`` = hold | step | ramp | sine,
      ``duration`` [s] in (0, 3600]; step/ramp: ``roll``, ``pitch`` targets
      [rad] in [-pi, pi] (default 0), step: ``transition`` [s] rise time
      (default a fifth of the duration); sine: ``period`` [s] (required),
      ``roll_amplitude``, ``pitch_amplitude``, ``roll_phase``, ``pitch_phase``
      [rad] (default 0).

``static`` (hold poses: shape deformation, payloads)
    - exactly one of: ``positions`` list of [x, y, z] tip positions [m];
      ``configurations`` list of q = [u1x, u1y, ..., unx, uny] [rad];
      ``bends`` list of per-section bending angles [theta_1, ..., theta_n]
      [rad], all in the plane ``bend_direction`` [rad] (default pi/2: the Y-Z
      plane).
    - ``hold`` [s] at each pose, in (0, 36000], default 5; ``move`` [s] per
      move, in (0, 600], default 3; ``repeats`` as above.
    - ``from_start``: move from the start to the first pose (default true):
      the ``start`` key or ``start_position`` for positions, the straight pose
      q = 0 for configurations and bends.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, cast

from hardware.schema import Table
from trajectories.attitude import (
    SEGMENT_KINDS,
    AttitudeSegment,
    AttitudeSequence,
    SegmentKind,
    durability_sequence,
)
from trajectories.base import Kind, Reference, TrajectoryError, path_length, with_approach
from trajectories.curves import Circle, FigureEight, Spiral
from trajectories.spark import Spark
from trajectories.static import StaticPoses, planar_shapes
from trajectories.waypoints import Waypoints

#: Values of ``type``.
TYPES = ("circle", "spiral", "figure8", "waypoints", "spark", "attitude", "static")

_MAX_SIZE = 2.0  # [m]
_MAX_SPEED = 2.0  # [m/s]
_MAX_PERIOD = 3600.0  # [s]


def reference_from_table(t: Table, start_position: Sequence[float] | None = None,
                         n_q: int | None = None) -> Reference:
    """Build the reference a ``[trajectory]`` table describes (keys: module docstring).

    Args:
        t: The table, e.g. ``Table(data["trajectory"], path, "trajectory")``.
        start_position: Tip position the robot starts from [m] (e.g. the
            straight-pose tip); the approach of position references starts
            here unless the table gives ``start``.
        n_q: Configuration size 2n, to check ``configurations``/``bends`` of
            static references against the robot.

    Returns:
        The reference.

    Raises:
        ConfigError: Naming the file, the key, the value and what is allowed,
            for a missing, bad or unknown key.
    """
    kind = t.string("type", choices=TYPES)
    builder = _BUILDERS[kind]
    ref = builder(t, start_position, n_q)
    t.finish()
    return ref


# --- helpers ---------------------------------------------------------------------------


def _vectors(t: Table, name: str, length: int | None, lo: int, hi: int,
             what: str) -> list[tuple[float, ...]]:
    """Read a list of equal-length lists of finite numbers (the schema has no reader yet)."""
    raw: Any = t._get(name, None)  # marks the key as read for finish()
    if raw is None:
        raise t.error(name, "<missing>", f"a list of {what} (the key is required)")
    ok = isinstance(raw, list) and lo <= len(raw) <= hi
    rows: list[tuple[float, ...]] = []
    if ok:
        for row in raw:
            if (not isinstance(row, list) or (length is not None and len(row) != length)
                    or (rows and len(row) != len(rows[0])) or not row
                    or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                               and math.isfinite(x) for x in row)):
                ok = False
                break
            rows.append(tuple(float(x) for x in row))
    if not ok:
        n = f"{lo}" if lo == hi else f"{lo} to {hi}"
        raise t.error(name, raw, f"a list of {n} {what}")
    return rows


def _timing(t: Table, shape: Callable[[float], Reference]) -> float:
    """The period [s], from ``period`` or from ``speed`` and the path length."""
    if t.has("period") and t.has("speed"):
        raise t.error("speed", t.data["speed"], "either 'period' or 'speed', not both")
    if t.has("speed"):
        speed = t.number("speed", lo=0.0, hi=_MAX_SPEED, lo_open=True)
        ref = shape(1.0)
        per_lap = path_length(ref) / ref.duration  # path length of a 1 s period [m]
        return per_lap / speed
    if not t.has("period"):
        raise t.error("period", "<missing>", "a period [s] in (0, 3600], or a speed [m/s]")
    return t.number("period", lo=0.0, hi=_MAX_PERIOD, lo_open=True)


def _framed(t: Table, inner: Reference, start_position: Sequence[float] | None,
            default_start: Sequence[float] | None) -> Reference:
    start: Sequence[float] | None = (t.vector("start", 3) if t.has("start")
                                     else start_position)
    if start is None:
        start = default_start
    approach = t.number("approach", 3.0, lo=0.0, hi=600.0)
    stop = t.number("stop", 1.0, lo=0.0, hi=600.0)
    try:
        return with_approach(inner, start, approach, stop)
    except TrajectoryError as exc:
        raise t.error("approach", approach, str(exc)) from None


def _plane_keys(t: Table) -> tuple[tuple[float, ...], tuple[float, ...], float, int, float]:
    centre = t.vector("centre", 3)
    normal = t.vector("normal", 3, [0.0, 0.0, 1.0])
    if math.hypot(*normal) < 1e-9:
        raise t.error("normal", list(normal), "a non-zero 3-vector")
    size = t.number("size", lo=0.0, hi=_MAX_SIZE, lo_open=True)
    repeats = t.integer("repeats", 1, lo=1, hi=10000)
    start_angle = t.number("start_angle", 0.0, lo=-2 * math.pi, hi=2 * math.pi)
    return centre, normal, size, repeats, start_angle


# --- builders -------------------------------------------------------------------------


def _circle(t: Table, start: Sequence[float] | None, n_q: int | None) -> Reference:
    c, n, size, rep, a0 = _plane_keys(t)
    period = _timing(t, lambda p: Circle(c, n, size, p, 1, a0))
    return _framed(t, Circle(c, n, size, period, rep, a0), start, c)


def _spiral(t: Table, start: Sequence[float] | None, n_q: int | None) -> Reference:
    c, n, size, rep, a0 = _plane_keys(t)
    turns = t.number("turns", 3.0, lo=0.0, hi=100.0, lo_open=True)
    inner = t.number("inner_size", 0.0, lo=0.0, hi=_MAX_SIZE)
    if inner >= size:
        raise t.error("inner_size", inner, f"[0, size = {size:g}) [m]")
    rise = t.number("rise", 0.0, lo=-_MAX_SIZE, hi=_MAX_SIZE)

    def make(p: float, r: int = 1) -> Spiral:
        return Spiral(c, n, size, p, turns, inner, rise, r, a0)

    period = _timing(t, make)
    return _framed(t, make(period, rep), start, c)


def _figure8(t: Table, start: Sequence[float] | None, n_q: int | None) -> Reference:
    c, n, size, rep, a0 = _plane_keys(t)
    aspect = t.number("aspect", 0.5, lo=0.0, hi=10.0, lo_open=True)
    period = _timing(t, lambda p: FigureEight(c, n, size, p, aspect, 1, a0))
    return _framed(t, FigureEight(c, n, size, period, aspect, rep, a0), start, c)


def _spark(t: Table, start: Sequence[float] | None, n_q: int | None) -> Reference:
    c, n, size, rep, a0 = _plane_keys(t)
    strokes = t.integer("strokes", 6, lo=1, hi=64)
    period = _timing(t, lambda p: Spark(c, n, size, p, strokes, 1, a0))
    return _framed(t, Spark(c, n, size, period, strokes, rep, a0), start, c)


def _waypoints(t: Table, start: Sequence[float] | None, n_q: int | None) -> Reference:
    closed = t.boolean("closed", True)
    pts = _vectors(t, "waypoints", 3, 3 if closed else 2, 64, "[x, y, z] waypoints [m]")
    repeats = t.integer("repeats", 1, lo=1, hi=10000)
    try:
        period = _timing(t, lambda p: Waypoints(pts, p, closed, 1))
        ref = Waypoints(pts, period, closed, repeats)
    except TrajectoryError as exc:
        raise t.error("waypoints", [list(p) for p in pts], str(exc)) from None
    return _framed(t, ref, start, None)


def _attitude(t: Table, start: Sequence[float] | None, n_q: int | None) -> Reference:
    which = t.string("sequence", "segments", choices=("segments", "durability"))
    rp0 = t.vector("start_roll_pitch", 2, [0.0, 0.0])
    repeats = t.integer("repeats", 1, lo=1, hi=10000)
    if which == "durability":
        if t.has("segments"):
            raise t.error("segments", "[[segments]]", "no segments with sequence = 'durability'")
        amp = t.number("amplitude", math.radians(30.0), lo=0.0, hi=1.5, lo_open=True)
        segs = durability_sequence(amp)
    else:
        if t.has("amplitude"):
            raise t.error("amplitude", t.data["amplitude"],
                          "amplitude only with sequence = 'durability'")
        segs = [_segment(s) for s in t.tables("segments")]
        if not segs:
            raise t.error("segments", [], "at least one [[segments]] table")
    try:
        return AttitudeSequence(segs, (rp0[0], rp0[1]), repeats)
    except TrajectoryError as exc:
        raise t.error("repeats", repeats, str(exc)) from None


def _segment(s: Table) -> AttitudeSegment:
    kind = cast(SegmentKind, s.string("kind", choices=SEGMENT_KINDS))
    duration = s.number("duration", lo=0.0, hi=_MAX_PERIOD, lo_open=True)
    pi = math.pi
    if kind == "sine":
        seg = AttitudeSegment(
            "sine", duration,
            period=s.number("period", lo=0.0, hi=_MAX_PERIOD, lo_open=True),
            roll_amplitude=s.number("roll_amplitude", 0.0, lo=-pi, hi=pi),
            pitch_amplitude=s.number("pitch_amplitude", 0.0, lo=-pi, hi=pi),
            roll_phase=s.number("roll_phase", 0.0, lo=-2 * pi, hi=2 * pi),
            pitch_phase=s.number("pitch_phase", 0.0, lo=-2 * pi, hi=2 * pi))
    elif kind == "hold":
        seg = AttitudeSegment("hold", duration)
    else:
        roll = s.number("roll", 0.0, lo=-pi, hi=pi)
        pitch = s.number("pitch", 0.0, lo=-pi / 2, hi=pi / 2)
        transition = (s.number("transition", 0.0, lo=0.0, hi=duration)
                      if kind == "step" else 0.0)
        seg = AttitudeSegment(kind, duration, roll=roll, pitch=pitch,
                              transition=transition)
    s.finish()
    return seg


def _static(t: Table, start: Sequence[float] | None, n_q: int | None) -> Reference:
    given = [k for k in ("positions", "configurations", "bends") if t.has(k)]
    if len(given) != 1:
        raise t.error(given[1] if given else "positions", given or "<missing>",
                      "exactly one of 'positions', 'configurations', 'bends'")
    hold = t.number("hold", 5.0, lo=0.0, hi=36000.0, lo_open=True)
    move = t.number("move", 3.0, lo=0.0, hi=600.0, lo_open=True)
    repeats = t.integer("repeats", 1, lo=1, hi=10000)
    from_start = t.boolean("from_start", True)
    if given[0] == "positions":
        poses = _vectors(t, "positions", 3, 1, 1000, "[x, y, z] tip positions [m]")
        first: Sequence[float] | None = (t.vector("start", 3) if t.has("start")
                                         else start)
        kind: Kind = "position"
    else:
        if given[0] == "configurations":
            poses = _vectors(t, "configurations", n_q, 1, 1000,
                             f"q lists{'' if n_q is None else f' of {n_q}'} [rad]")
            if len(poses[0]) % 2:
                raise t.error("configurations", [list(p) for p in poses],
                              "q lists of 2n entries [rad] (two per section)")
        else:
            n = None if n_q is None else n_q // 2
            rows = _vectors(t, "bends", n, 1, 1000,
                            f"per-section bend lists{'' if n is None else f' of {n}'} [rad]")
            direction = t.number("bend_direction", math.pi / 2, lo=-2 * math.pi,
                                 hi=2 * math.pi)
            poses = [tuple(float(x) for x in q) for q in planar_shapes(rows, direction)]
        first = [0.0] * len(poses[0])
        kind = "configuration"
    return StaticPoses(poses, kind, hold, move, first if from_start else None, repeats)


_BUILDERS: dict[str, Callable[[Table, Sequence[float] | None, int | None], Reference]] = {
    "circle": _circle,
    "spiral": _spiral,
    "figure8": _figure8,
    "waypoints": _waypoints,
    "spark": _spark,
    "attitude": _attitude,
    "static": _static,
}
