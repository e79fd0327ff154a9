"""The reachability check: reachable references pass with a valid IK path; unreachable
ones are refused with a message naming the time, the point and the limit."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from controller.reachability import (
    ReachabilityChecker,
    ReachabilityReport,
    UnreachableReference,
    check_reachable,
    quick_reject,
    workspace_radius,
)
from estimation.kinematics import Kinematics
from hardware.description import RobotDescription, description_from_dict
from tests.conftest import make_robot, robot_dict
from trajectories import (
    AttitudeSequence,
    Circle,
    FigureEight,
    Reference,
    ReferenceSample,
    Spark,
    StaticPoses,
    Waypoints,
    durability_sequence,
    hold_pose,
    planar_shapes,
    with_approach,
)

STRAIGHT_TIP = (0.0, 0.0, 0.45)


def _p(s: ReferenceSample) -> np.ndarray:
    assert s.position is not None
    return s.position





def _q(s: ReferenceSample) -> np.ndarray:
    assert s.q is not None
    return s.q



@pytest.fixture(scope="module")
def kin(desc: RobotDescription) -> Kinematics:
    return Kinematics(desc)


@pytest.fixture(scope="module")
def checker(kin: Kinematics) -> ReachabilityChecker:
    return ReachabilityChecker(kin)


def _paper_circle() -> Reference:
    """A circle like the paper's: 80 mm across, 12 s a lap, at a tip height of 0.40 m."""
    c = Circle((0.0, 0.0, 0.40), (0, 0, 1), 0.08, 12.0, 2)
    return with_approach(c, STRAIGHT_TIP, 3.0, 1.0)


def _assert_valid_path(rep: ReachabilityReport, ref: Reference, kin: Kinematics,
                       desc: RobotDescription) -> None:
    """The report's q path really reaches the reference and holds every limit."""
    assert rep.ok and not rep.violations
    m = kin.motor_matrix
    for t, q in zip(rep.times, rep.q, strict=True):
        s = ref.sample(float(t))
        if s.position is not None:
            assert np.linalg.norm(kin.tip(q)[0] - s.position) <= 1e-3
        if s.roll_pitch is not None:
            rp = np.asarray(kin.f_rp(q)[0]).ravel()
            assert np.abs(rp - s.roll_pitch).max() <= math.radians(0.5)
        theta = np.hypot(q[0::2], q[1::2])
        assert np.all(theta <= np.array([sec.max_bend for sec in desc.sections]) + 1e-9)
        assert np.abs(m @ q).max() <= desc.motors.stroke + 1e-9
    assert rep.peak_motor_rate <= desc.motors.max_velocity
    assert np.all(rep.bend_margin >= -1e-9) and rep.rate_margin >= 0.0


@pytest.mark.parametrize("name", ["circle", "figure8", "spark", "waypoints", "durability",
                                  "static"])
def test_paper_like_references_are_reachable(name: str, checker: ReachabilityChecker,
                                             kin: Kinematics, desc: RobotDescription) -> None:
    refs = {
        "circle": _paper_circle(),
        "figure8": with_approach(FigureEight((0.0, 0.0, 0.40), (0, 0, 1), 0.10, 15.0),
                                 STRAIGHT_TIP, 3.0, 1.0),
        "spark": with_approach(Spark((0.0, 0.0, 0.38), (0, 0, 1), 0.08, 16.0, 6),
                               STRAIGHT_TIP, 3.0),
        "waypoints": Waypoints([(0.04, 0, 0.40), (0, 0.04, 0.38), (-0.04, 0, 0.41),
                                (0, -0.04, 0.39)], 12.0, True),
        "durability": AttitudeSequence(durability_sequence()),
        "static": StaticPoses(planar_shapes([[0.4, 0.4, 0.4], [-0.6, 0.2, 0.8]]),
                              "configuration", 3.0, 2.0, start=np.zeros(6)),
    }
    ref = refs[name]
    rep = checker.check(ref)
    _assert_valid_path(rep, ref, kin, desc)
    assert rep.times[0] == 0.0 and rep.times[-1] == pytest.approx(ref.duration)
    assert "reachable" in rep.summary()


def test_check_reachable_caches_the_checker(kin: Kinematics) -> None:
    ref = hold_pose((0.03, 0.0, 0.42), 1.0, kind="position")
    a = check_reachable(ref, kin)
    b = check_reachable(ref, kin, kin.desc)
    assert a.ok and b.ok
    assert np.allclose(a.q, b.q)


def test_refusal_outside_the_workspace_names_time_point_and_limit(
        checker: ReachabilityChecker) -> None:
    # a 500 mm circle at 0.40 m: its far side is 472 mm from the base, beyond 450 mm
    ref = Circle((0.0, 0.0, 0.40), (0, 0, 1), 0.50, 12.0, start_angle=0.0)
    with pytest.raises(UnreachableReference) as err:
        checker.check(ref)
    e = err.value
    assert e.t == 0.0 and e.limit == "outside the workspace"
    assert np.allclose(e.point, (0.25, 0.0, 0.40))
    msg = str(e)
    assert "t = 0.000 s" in msg
    assert "tip position (250.0, 0.0, 400.0) mm" in msg
    assert "471.7 mm from the base" in msg and "450.0 mm" in msg


def test_refusal_names_the_first_offending_time(checker: ReachabilityChecker) -> None:
    # a path that leaves the workspace part-way: refused at the first sample it cannot reach
    ref = Waypoints([(0.0, 0.0, 0.40), (0.30, 0.0, 0.40)], 10.0, closed=False)
    ts = np.linspace(0.0, ref.duration, 201)
    out = [t for t in ts if np.linalg.norm(_p(ref.sample(t))) > 0.45 + 1e-3]
    with pytest.raises(UnreachableReference) as err:
        checker.check(ref, dt_check=0.05)
    e = err.value
    rep = checker.check(ref, dt_check=0.05, raise_on_failure=False)
    assert e.t == rep.violations[0].t
    assert 2.0 < e.t <= out[0]  # at the latest when it leaves the 450 mm ball
    assert f"t = {e.t:.3f} s" in str(e)
    assert np.allclose(e.point, _p(ref.sample(e.t)))
    x, y, z = _p(ref.sample(e.t)) * 1e3
    assert f"tip position ({x:.1f}, {y:.1f}, {z:.1f}) mm" in str(e)
    # every sample before it was reached, and each later one is refused too
    assert all(v.t >= e.t for v in rep.violations)
    assert len(rep.violations) >= len(out)


def test_refusal_by_a_bend_cone() -> None:
    # bends limited to 10 deg per section: a 100 mm-wide circle needs more
    stiff = make_robot(max_bend=math.radians(10.0))
    ch = ReachabilityChecker(Kinematics(stiff))
    ref = Circle((0.0, 0.0, 0.40), (0, 0, 1), 0.20, 12.0)
    with pytest.raises(UnreachableReference) as err:
        ch.check(ref)
    e = err.value
    assert re.fullmatch(r"section [123] bend cone", e.limit)
    assert e.limit in str(e) and "max_bend 10.0 deg" in str(e)
    assert "t = 0.000 s" in str(e) and "tip position (100.0, 0.0, 400.0) mm" in str(e)
    gap = float(re.search(r"closest point found is ([\d.]+) mm", str(e)).group(1))  # type: ignore[union-attr]
    assert gap > 1.0
    # ... while the circle the robot sweeps with every section bent 6 deg is fine on it
    x, _, z = Kinematics(stiff).tip(np.radians([6.0, 0, 6.0, 0, 6.0, 0]))[0]
    assert ch.check(Circle((0.0, 0.0, z), (0, 0, 1), 2 * x, 12.0)).ok


def test_refusal_by_a_motor_stroke() -> None:
    d = robot_dict()
    d["motors"]["stroke"] = 1.0  # [rad]: much less than the bend cones allow
    short = description_from_dict(d, "<test>")
    ch = ReachabilityChecker(Kinematics(short))
    with pytest.raises(UnreachableReference) as err:
        ch.check(Circle((0.0, 0.0, 0.38), (0, 0, 1), 0.16, 12.0))
    e = err.value
    assert re.fullmatch(r"motor [1-6] stroke", e.limit)
    assert e.limit in str(e) and "+-1.00 rad" in str(e)
    rep = ch.check(Circle((0.0, 0.0, 0.445), (0, 0, 1), 0.02, 12.0))
    assert rep.ok and rep.stroke_margin >= -1e-9


def test_refusal_by_a_motor_rate(checker: ReachabilityChecker, desc: RobotDescription) -> None:
    # the paper's circle at 0.25 s a lap: ~1 m/s of tip speed, beyond 6 rad/s of motor
    ref = Circle((0.0, 0.0, 0.40), (0, 0, 1), 0.08, 0.25)
    with pytest.raises(UnreachableReference) as err:
        checker.check(ref, dt_check=0.01)
    e = err.value
    assert re.fullmatch(r"motor [1-6] rate", e.limit)
    msg = str(e)
    assert "too fast moving at 1005.3 mm/s" in msg
    needs = float(re.search(r"needs ([\d.]+) rad/s", msg).group(1))  # type: ignore[union-attr]
    assert needs > desc.motors.max_velocity
    assert "max_velocity 6.00 rad/s" in msg
    # the same circle at 12 s a lap is slow enough
    assert checker.check(Circle((0.0, 0.0, 0.40), (0, 0, 1), 0.08, 12.0)).ok


def test_configuration_reference_beyond_a_bend_cone(checker: ReachabilityChecker) -> None:
    # a slow move, so the cone and not the motor rate is what it breaks first
    ref = StaticPoses(planar_shapes([[0.3, 1.7, 0.3]]), "configuration", 2.0, 8.0,
                      start=np.zeros(6))
    with pytest.raises(UnreachableReference) as err:
        checker.check(ref)
    e = err.value
    assert e.limit == "section 2 bend cone"
    assert 0.0 < e.t < 8.0  # refused while moving there, before it gets there
    theta = math.degrees(float(_q(ref.sample(e.t))[3]))
    assert theta > 88.5
    assert f"section 2 bend cone (sections[1]): theta {theta:.1f} deg > max_bend 88.5 deg" in str(e)
    # the sample before was still inside the cone
    assert math.degrees(float(_q(ref.sample(e.t - 0.05))[3])) <= 88.5


def test_collecting_every_violation_instead_of_raising(checker: ReachabilityChecker) -> None:
    ref = Circle((0.0, 0.0, 0.40), (0, 0, 1), 0.50, 12.0)
    rep = checker.check(ref, dt_check=0.5, raise_on_failure=False)
    assert not rep.ok
    far = [t for t in rep.times if np.linalg.norm(_p(ref.sample(t))) > 0.451]
    assert [v.t for v in rep.violations] == pytest.approx(far)
    assert "UNREACHABLE" in rep.summary()
    with pytest.raises(UnreachableReference, match="more offending samples"):
        raise UnreachableReference(rep.violations[0], rep.violations)


def test_points_at_the_bend_limits_are_not_refused(kin: Kinematics,
                                                   checker: ReachabilityChecker) -> None:
    # targets made by forward kinematics from configurations with a section at its limit
    rng = np.random.default_rng(3)
    mb = np.array([s.max_bend for s in kin.desc.sections])
    for _ in range(12):
        theta = mb * rng.uniform(0.2, 1.0, 3)
        theta[rng.integers(3)] = mb[rng.integers(3)]
        theta = np.minimum(theta, mb)
        phi = rng.uniform(-math.pi, math.pi, 3)
        q = np.ravel(np.column_stack([theta * np.cos(phi), theta * np.sin(phi)]))
        ref = hold_pose(kin.tip(q)[0], 0.5, kind="position")
        assert checker.check(ref).ok


def test_two_section_robot() -> None:
    desc2 = make_robot(n_sections=2)
    kin2 = Kinematics(desc2)
    ch = ReachabilityChecker(kin2)
    assert workspace_radius(desc2) == pytest.approx(0.30)
    ref = with_approach(Circle((0.0, 0.0, 0.28), (0, 0, 1), 0.06, 12.0), (0, 0, 0.30), 3.0)
    rep = ch.check(ref)
    _assert_valid_path(rep, ref, kin2, desc2)


def test_quick_reject(desc: RobotDescription) -> None:
    assert quick_reject(np.array([0.0, 0.0, 0.45]), desc) is None
    why = quick_reject(np.array([0.0, 0.3, 0.4]), desc)
    assert why is not None and "500.0 mm from the base" in why
