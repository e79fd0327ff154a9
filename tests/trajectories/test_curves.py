"""Curves, spark, attitude and static references: derivatives, geometry, continuity, durations.

The finite-difference and continuity tests run over every reference type.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from trajectories import (
    AttitudeSegment,
    AttitudeSequence,
    Circle,
    FigureEight,
    Plane,
    Reference,
    ReferenceSample,
    Spark,
    Spiral,
    StaticPoses,
    TrajectoryError,
    Waypoints,
    durability_sequence,
    hold_pose,
    path_length,
    planar_shapes,
    with_approach,
)

STRAIGHT_TIP = (0.0, 0.0, 0.45)
TILTED = (0.3, -0.2, 1.0)



def _p(s: ReferenceSample) -> np.ndarray:
    assert s.position is not None
    return s.position


def _v(s: ReferenceSample) -> np.ndarray:
    assert s.velocity is not None
    return s.velocity


def _rp(s: ReferenceSample) -> np.ndarray:
    assert s.roll_pitch is not None
    return s.roll_pitch


def _rpd(s: ReferenceSample) -> np.ndarray:
    assert s.roll_pitch_rate is not None
    return s.roll_pitch_rate


def _q(s: ReferenceSample) -> np.ndarray:
    assert s.q is not None
    return s.q


def _qd(s: ReferenceSample) -> np.ndarray:
    assert s.q_rate is not None
    return s.q_rate

def _refs() -> dict[str, Reference]:
    return {
        "circle": Circle((0.01, 0.0, 0.40), TILTED, 0.08, 10.0, repeats=2, start_angle=0.4),
        "circle+approach": with_approach(Circle((0.0, 0.0, 0.40), (0, 0, 1), 0.08, 10.0, 2),
                                         STRAIGHT_TIP, 3.0, 1.0),
        "spiral": Spiral((0.0, 0.0, 0.38), TILTED, 0.08, 5.0, turns=2, inner_size=0.01,
                         rise=0.01, repeats=2),
        "figure8": FigureEight((0.0, 0.01, 0.40), (1.0, 0.0, 1.0), 0.08, 12.0, repeats=2),
        "spark": Spark((0.0, 0.0, 0.40), TILTED, 0.08, 12.0, strokes=5, repeats=2),
        "waypoints-closed": Waypoints([(0.04, 0, 0.40), (-0.02, 0.035, 0.39),
                                       (-0.02, -0.035, 0.41)], 9.0, True, 2),
        "waypoints-open": Waypoints([(0.04, 0, 0.40), (0, 0.04, 0.39), (-0.04, 0, 0.41),
                                     (0, -0.04, 0.38)], 9.0, False, 3),
        "durability": AttitudeSequence(durability_sequence(), repeats=2),
        "static-q": StaticPoses(planar_shapes([[0.3, 0.3, 0.3], [-0.5, 0.0, 0.5]]),
                                "configuration", 2.0, 1.5, start=np.zeros(6), repeats=2),
        "static-p": StaticPoses([(0.03, 0, 0.42), (0, 0.03, 0.41)], "position", 2.0, 1.5,
                                start=STRAIGHT_TIP),
    }


REFS = _refs()


def _value(s: ReferenceSample) -> np.ndarray:
    parts = [x for x in (s.position, s.roll_pitch, s.q) if x is not None]
    return np.concatenate(parts)


def _rate(s: ReferenceSample) -> np.ndarray:
    parts = [x for x in (s.velocity, s.roll_pitch_rate, s.q_rate) if x is not None]
    return np.concatenate(parts)


def _kinks(ref: Reference) -> list[float]:
    """Times where a reference's rate may jump by design (attitude ramp corners, sine starts)."""
    if not isinstance(ref, AttitudeSequence):
        return []
    ts, t = [], 0.0
    for _ in range(ref.repeats):
        for seg in ref.segments:
            ts.append(t)
            if seg.kind == "step":
                ts.append(t + seg.transition)
            t += seg.duration
    ts.append(t)
    return ts


@pytest.mark.parametrize("name", sorted(REFS))
def test_velocity_is_the_derivative_of_position(name: str) -> None:
    ref = REFS[name]
    rng = np.random.default_rng(7)
    h = 1e-6
    kinks = _kinks(ref)
    checked = 0
    for t in rng.uniform(h, ref.duration - h, 300):
        if any(abs(t - k) < 10 * h for k in kinks):
            continue
        fd = (_value(ref.sample(t + h)) - _value(ref.sample(t - h))) / (2 * h)
        an = _rate(ref.sample(t))
        scale = max(1.0, float(np.abs(an).max()))
        assert np.allclose(an, fd, atol=2e-6 * scale), (name, t, an, fd)
        checked += 1
    assert checked > 250


@pytest.mark.parametrize("name", sorted(REFS))
def test_position_and_velocity_are_continuous(name: str) -> None:
    # dense sampling: no jump in value anywhere, no jump in rate except by design
    ref = REFS[name]
    ts = np.linspace(0.0, ref.duration, 20001)
    dt = ts[1] - ts[0]
    vals = np.array([_value(ref.sample(t)) for t in ts])
    rates = np.array([_rate(ref.sample(t)) for t in ts])
    peak_rate = np.abs(rates).max(axis=0) + 1e-9
    jumps = np.abs(np.diff(vals, axis=0))
    assert np.all(jumps <= 1.01 * peak_rate * dt + 1e-12)
    if not _kinks(ref):
        acc = np.abs(np.diff(rates, axis=0)).max()
        assert acc < 0.05 * peak_rate.max(), (name, acc)


@pytest.mark.parametrize("name", sorted(REFS))
def test_holds_after_the_end_and_before_the_start(name: str) -> None:
    ref = REFS[name]
    end, after = ref.sample(ref.duration), ref.sample(ref.duration + 5.0)
    assert np.allclose(_value(after), _value(end), atol=1e-12)
    assert np.all(_rate(after) == 0.0)
    assert np.allclose(_value(ref.sample(-1.0)), _value(ref.sample(0.0)))


def test_kinds() -> None:
    assert {n: r.kind for n, r in REFS.items()} == {
        "circle": "position", "circle+approach": "position", "spiral": "position",
        "figure8": "position", "spark": "position", "waypoints-closed": "position",
        "waypoints-open": "position", "durability": "attitude", "static-q": "configuration",
        "static-p": "position"}
    for r in REFS.values():
        assert isinstance(r, Reference)


def _plane_coords(p: np.ndarray, plane: Plane) -> np.ndarray:
    d = p - np.array(plane.centre)
    return np.stack([d @ np.array(plane.e1), d @ np.array(plane.e2), d @ np.array(plane.normal)],
                    axis=-1)


def test_plane_basis_is_orthonormal_and_right_handed() -> None:
    for n in [(0, 0, 1), (1, 0, 0), TILTED, (0, -1, 0.01)]:
        pl = Plane.make((0, 0, 0.4), n, start_angle=1.1)
        b = np.array([pl.e1, pl.e2, pl.normal])
        assert np.allclose(b @ b.T, np.eye(3), atol=1e-12)
        assert np.allclose(np.cross(pl.e1, pl.e2), pl.normal, atol=1e-12)
        assert np.allclose(pl.normal, np.array(n) / np.linalg.norm(n))


def test_circle_lies_in_its_plane_with_its_size_and_period() -> None:
    c = Circle((0.01, -0.02, 0.40), TILTED, 0.08, 10.0, repeats=3, start_angle=0.4)
    ts = np.linspace(0, c.duration, 3001)
    pts = np.array([_p(c.sample(t)) for t in ts])
    loc = _plane_coords(pts, c.plane)
    assert np.abs(loc[:, 2]).max() < 1e-12
    assert np.allclose(np.hypot(loc[:, 0], loc[:, 1]), 0.04, atol=1e-12)
    assert c.duration == pytest.approx(30.0)
    assert np.allclose(_p(c.sample(0.0)), _p(c.sample(10.0)), atol=1e-12)
    # it starts at start_angle about the normal from the plane's first axis
    assert np.allclose(loc[0, :2], [0.04, 0.0], atol=1e-12)
    speeds = np.linalg.norm([_v(c.sample(t)) for t in ts], axis=1)
    assert np.allclose(speeds, math.pi * 0.08 / 10.0)
    assert path_length(c) == pytest.approx(3 * math.pi * 0.08, rel=1e-6)


def test_figure_eight_extent_and_crossing() -> None:
    f = FigureEight((0.0, 0.01, 0.40), (1, 0, 1), 0.08, 12.0, aspect=0.6)
    pts = np.array([_p(f.sample(t)) for t in np.linspace(0, 12, 4001)])
    loc = _plane_coords(pts, f.plane)
    assert np.abs(loc[:, 2]).max() < 1e-12
    assert loc[:, 0].max() == pytest.approx(0.04, abs=1e-8)
    assert loc[:, 0].min() == pytest.approx(-0.04, abs=1e-8)
    assert loc[:, 1].max() - loc[:, 1].min() == pytest.approx(0.6 * 0.08, abs=1e-7)
    # it passes through the centre twice per figure (start and half-way)
    assert np.allclose(_p(f.sample(6.0)), f.plane.centre, atol=1e-12)
    assert np.allclose(_p(f.sample(0.0)), f.plane.centre, atol=1e-12)


def test_spiral_radius_grows_then_returns_and_rises() -> None:
    s = Spiral((0, 0, 0.38), TILTED, 0.08, 5.0, turns=2, inner_size=0.01, rise=0.01, repeats=2)
    assert s.duration == pytest.approx(2 * 2 * 2 * 5.0)
    ts = np.linspace(0, s.duration, 8001)
    loc = _plane_coords(np.array([_p(s.sample(t)) for t in ts]), s.plane)
    r = np.hypot(loc[:, 0], loc[:, 1])
    assert r.min() == pytest.approx(0.005, abs=1e-9)
    assert r.max() == pytest.approx(0.04, abs=1e-7)
    assert r[np.argmin(np.abs(ts - 10.0))] == pytest.approx(0.04, abs=1e-7)  # outermost half-way
    assert loc[:, 2].min() == pytest.approx(0.0, abs=1e-12)
    assert loc[:, 2].max() == pytest.approx(0.01, abs=1e-9)


def test_spark_strokes_go_out_to_the_radius_and_back_at_rest() -> None:
    sp = Spark((0, 0, 0.40), TILTED, 0.08, 12.0, strokes=5, start_angle=0.2)
    stroke = 12.0 / 5
    for j in range(5):
        t0 = j * stroke
        for t in (t0, t0 + stroke / 2):
            s = sp.sample(t)
            assert np.allclose(_v(s), 0.0, atol=1e-12)
        tip = _plane_coords(_p(sp.sample(t0 + stroke / 2)), sp.plane)
        assert np.hypot(tip[0], tip[1]) == pytest.approx(0.04, abs=1e-12)
        assert tip[2] == pytest.approx(0.0, abs=1e-12)
        ang = math.atan2(tip[1], tip[0])
        assert math.remainder(ang - 2 * math.pi * j / 5, 2 * math.pi) == pytest.approx(0, abs=1e-9)
        assert np.allclose(_p(sp.sample(t0)), sp.plane.centre, atol=1e-12)
    assert path_length(sp, n=20000) == pytest.approx(5 * 2 * 0.04, rel=1e-4)


def test_approach_starts_at_rest_at_the_start_and_joins_the_curve_smoothly() -> None:
    inner = Circle((0, 0, 0.40), (0, 0, 1), 0.08, 10.0, 2)
    r = with_approach(inner, STRAIGHT_TIP, 3.0, 1.0)
    assert r.duration == pytest.approx(3.0 + 20.0 + 1.0)
    s0 = r.sample(0.0)
    assert np.allclose(_p(s0), STRAIGHT_TIP) and np.allclose(_v(s0), 0.0)
    for t_join, t_in in ((3.0, 0.0), (23.0, 20.0)):
        a, b = r.sample(t_join - 1e-9), r.sample(t_join + 1e-9)
        assert np.allclose(_p(a), _p(b), atol=1e-9)
        assert np.allclose(_v(a), _v(b), atol=1e-7)
        assert np.allclose(_p(r.sample(t_join)), _p(inner.sample(t_in)), atol=1e-12)
    end = r.sample(r.duration)
    assert np.allclose(_v(end), 0.0, atol=1e-12)
    # acceleration is continuous at the approach join too (C2 quintic)
    h = 1e-4
    acc_in = (_v(r.sample(3.0 - h)) - _v(r.sample(3.0 - 2 * h))) / h
    acc_on = (_v(inner.sample(2 * h)) - _v(inner.sample(h))) / h
    assert np.allclose(acc_in, acc_on, atol=1e-3)


def test_with_approach_without_times_returns_the_curve() -> None:
    c = Circle((0, 0, 0.4), (0, 0, 1), 0.08, 10.0)
    assert with_approach(c, None, 3.0) is c
    assert with_approach(c, STRAIGHT_TIP, 0.0) is c


def test_durability_sequence_is_90_s_and_returns_level() -> None:
    seq = AttitudeSequence(durability_sequence(math.radians(25.0)))
    assert seq.duration == pytest.approx(90.0)
    assert seq.end == pytest.approx((0.0, 0.0), abs=1e-12)
    rp = np.array([_rp(seq.sample(t)) for t in np.linspace(0, 90, 9001)])
    assert np.abs(rp).max() == pytest.approx(math.radians(25.0), rel=1e-6)
    kinds = {s.kind for s in durability_sequence()}
    assert kinds == {"hold", "step", "ramp", "sine"}


def test_attitude_segments_do_what_they_say() -> None:
    a = math.radians(20.0)
    seq = AttitudeSequence([
        AttitudeSegment("step", 4.0, roll=a, transition=1.0),
        AttitudeSegment("ramp", 2.0, roll=0.0, pitch=a),
        AttitudeSegment("sine", 4.0, period=2.0, roll_amplitude=a, pitch_phase=0.5,
                        pitch_amplitude=a),
        AttitudeSegment("hold", 1.0),
    ], start=(0.0, 0.0))
    assert _rp(seq.sample(1.0)) == pytest.approx([a, 0.0])
    assert _rpd(seq.sample(3.9)) == pytest.approx([0.0, 0.0])
    assert _rp(seq.sample(5.0)) == pytest.approx([a / 2, a / 2])
    assert _rpd(seq.sample(5.0)) == pytest.approx([-a / 2, a / 2])
    # a sine starts from the current angles, whatever its phase
    assert _rp(seq.sample(6.0)) == pytest.approx([0.0, a])
    w = 2 * math.pi / 2.0
    assert _rp(seq.sample(6.5)) == pytest.approx(
        [a * math.sin(w * 0.5), a + a * (math.sin(w * 0.5 + 0.5) - math.sin(0.5))])
    assert seq.duration == pytest.approx(11.0)


def test_attitude_repeats_need_a_closed_sequence() -> None:
    with pytest.raises(TrajectoryError, match="repeats = 2 would jump"):
        AttitudeSequence([AttitudeSegment("step", 2.0, roll=0.2)], repeats=2)
    with pytest.raises(TrajectoryError, match="segment 0 .sine.: period"):
        AttitudeSequence([AttitudeSegment("sine", 2.0)])


def test_static_poses_visit_and_hold_each_pose() -> None:
    qs = planar_shapes([[0.3, 0.3, 0.3], [-0.5, 0.0, 0.5]])
    assert np.allclose(qs[0], [0, 0.3, 0, 0.3, 0, 0.3], atol=1e-12)  # Y-Z plane
    ref = StaticPoses(qs, "configuration", hold_time=2.0, move_time=1.5, start=np.zeros(6))
    assert ref.duration == pytest.approx(2 * (1.5 + 2.0))
    assert np.allclose(_q(ref.sample(0.0)), 0.0)
    for t, q in ((1.5, qs[0]), (3.4, qs[0]), (5.0, qs[1]), (7.0, qs[1])):
        s = ref.sample(t)
        assert np.allclose(_q(s), q) and np.allclose(_qd(s), 0.0)
        assert s.position is None and s.roll_pitch is None
    h = hold_pose((0.02, 0.0, 0.43), 10.0, kind="position")
    assert h.duration == 10.0 and np.allclose(_p(h.sample(5.0)), (0.02, 0.0, 0.43))


@pytest.mark.parametrize("bad", [
    lambda: Circle((0, 0, 0.4), (0, 0, 0), 0.08, 10.0),
    lambda: Circle((0, 0, 0.4), (0, 0, 1), -0.08, 10.0),
    lambda: Circle((0, 0, 0.4), (0, 0, 1), 0.08, 0.0),
    lambda: Circle((0, 0, 0.4), (0, 0, 1), 0.08, 10.0, repeats=0),
    lambda: Spiral((0, 0, 0.4), (0, 0, 1), 0.08, 10.0, inner_size=0.1),
    lambda: Spark((0, 0, 0.4), (0, 0, 1), 0.08, 10.0, strokes=0),
    lambda: StaticPoses([(0.0, 0.1)], "position"),
])
def test_bad_parameters_are_refused_by_name(bad) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(TrajectoryError, match="normal|size|period|repeats|inner_size|strokes|"
                                              "position poses"):
        bad()
