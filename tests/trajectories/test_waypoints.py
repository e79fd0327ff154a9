"""Waypoint paths: through every waypoint, smooth at each, looping or back and forth."""

from __future__ import annotations

import numpy as np
import pytest

from trajectories import ReferenceSample, TrajectoryError, Waypoints, path_length

THREE = [(0.04, 0.0, 0.40), (-0.02, 0.035, 0.39), (-0.02, -0.035, 0.41)]
FOUR = [(0.04, 0.0, 0.40), (0.0, 0.04, 0.38), (-0.04, 0.0, 0.41), (0.0, -0.04, 0.39)]



def _p(s: ReferenceSample) -> np.ndarray:
    assert s.position is not None
    return s.position


def _v(s: ReferenceSample) -> np.ndarray:
    assert s.velocity is not None
    return s.velocity





def _acc(w: Waypoints, t: float, h: float = 1e-6) -> np.ndarray:
    return (_v(w.sample(t + h)) - _v(w.sample(t - h))) / (2 * h)


@pytest.mark.parametrize("pts", [THREE, FOUR], ids=["3", "4"])
@pytest.mark.parametrize("closed", [True, False], ids=["closed", "open"])
def test_passes_through_every_waypoint(pts: list, closed: bool) -> None:
    w = Waypoints(pts, 12.0, closed)
    assert len(w.knots) == len(pts) and w.knots[0] == 0.0
    for p, t in zip(pts, w.knots, strict=True):
        assert np.allclose(_p(w.sample(float(t))), p, atol=1e-12)
    if not closed:
        assert np.allclose(_p(w.sample(12.0)), pts[-1], atol=1e-12)


@pytest.mark.parametrize("pts", [THREE, FOUR], ids=["3", "4"])
@pytest.mark.parametrize("closed", [True, False], ids=["closed", "open"])
def test_velocity_and_acceleration_continuous_at_waypoints(pts: list, closed: bool) -> None:
    w = Waypoints(pts, 12.0, closed, repeats=2)
    eps = 1e-9
    inner = w.knots[1:] if closed else w.knots[1:-1]
    for t in inner:
        a, b = w.sample(t - eps), w.sample(t + eps)
        assert np.allclose(_v(a), _v(b), atol=1e-7)
        assert np.allclose(_acc(w, t - 1e-5), _acc(w, t + 1e-5), atol=1e-3)
        assert np.linalg.norm(_v(w.sample(t))) > 1e-3  # smooth *through*, not stop-and-go


def test_closed_path_loops_back_smoothly() -> None:
    w = Waypoints(FOUR, 12.0, closed=True, repeats=3)
    assert w.duration == pytest.approx(36.0)
    for lap in (12.0, 24.0):
        a, b = w.sample(lap - 1e-9), w.sample(lap + 1e-9)
        assert np.allclose(_p(a), FOUR[0], atol=1e-9)
        assert np.allclose(_v(a), _v(b), atol=1e-7)
        assert np.allclose(_acc(w, lap - 1e-5), _acc(w, lap + 1e-5), atol=1e-3)
    assert np.allclose(_v(w.sample(0.0)), _v(w.sample(12.0)), atol=1e-12)


def test_open_path_rests_at_its_ends_and_goes_back_on_repeats() -> None:
    w = Waypoints(THREE, 10.0, closed=False, repeats=3)
    for t in (0.0, 10.0, 20.0, 30.0):
        assert np.allclose(_v(w.sample(t)), 0.0, atol=1e-12)
    assert np.allclose(_p(w.sample(10.0)), THREE[-1])
    assert np.allclose(_p(w.sample(20.0)), THREE[0])
    # the second pass is the first one backwards in time
    for t in (1.0, 4.2, 7.7):
        fwd, back = w.sample(t), w.sample(20.0 - t)
        assert np.allclose(_p(fwd), _p(back), atol=1e-12)
        assert np.allclose(_v(fwd), -_v(back), atol=1e-12)


def test_knots_follow_the_distances_so_speed_is_even() -> None:
    pts = [(0.0, 0.0, 0.40), (0.06, 0.0, 0.40), (0.06, 0.02, 0.40)]  # legs of 60 and 20 mm
    w = Waypoints(pts, 8.0, closed=False)
    assert w.knots[1] / w.knots[2] == pytest.approx(0.75)
    length = path_length(w, n=20000)
    assert length >= 0.08 - 1e-9  # at least the chords


def test_bad_waypoints_are_refused() -> None:
    with pytest.raises(TrajectoryError, match="coincide"):
        Waypoints([(0, 0, 0.4), (0, 0, 0.4), (0.01, 0, 0.4)], 10.0)
    with pytest.raises(TrajectoryError, match="at least 3"):
        Waypoints([(0, 0, 0.4), (0.01, 0, 0.4)], 10.0, closed=True)
    with pytest.raises(TrajectoryError, match=r"\(k, 3\)"):
        Waypoints([(0, 0), (0.01, 0)], 10.0, closed=False)
