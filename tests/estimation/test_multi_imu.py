import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from estimation.kinematics import Kinematics, motor_matrix
from estimation.multi_imu import MultiImuShape, tilt_between
from estimation.tendon import TendonEstimator
from hardware.errors import TdcrError
from tests.conftest import make_robot
from tests.estimation.test_kinematics import random_q


def wxyz(r: np.ndarray) -> np.ndarray:
    x, y, z, w = Rotation.from_matrix(r).as_quat()
    return np.array([w, x, y, z])


def imu_quats(kin, q, mounts, yaws):
    """Each IMU's orientation in its own filter world frame (arbitrary yaw)."""
    _, rots = kin.end_frames(q)
    out = []
    for r, d, g in zip(rots, mounts, yaws, strict=True):
        out.append(wxyz(g.T @ r @ d.T))
    return np.array(out)


@pytest.mark.parametrize("mounting", ["upright", "hanging", "horizontal"])
def test_recovers_q_with_unknown_mounting_tilt_and_filter_yaw(desc, mounting):
    import dataclasses

    d = dataclasses.replace(desc, mounting=mounting)
    kin = Kinematics(d)
    rng = np.random.default_rng(3)
    up = -np.asarray(d.gravity_in_base) / 9.81
    # Tilt-only mountings (yaw about the disk normal is not observable statically).
    mounts = [tilt_between(up, up + rng.normal(0, 0.05, 3)) for _ in range(3)]
    # Each filter's world frame: gravity-aligned, arbitrary yaw, relative to base.
    yaws = [Rotation.from_rotvec(rng.uniform(-np.pi, np.pi) * up).as_matrix() for _ in range(3)]
    m = MultiImuShape(3, d.gravity_in_base)
    acc = np.array([dm @ up * 9.81 for dm in mounts])
    m.calibrate(imu_quats(kin, np.zeros(6), mounts, yaws), acc)
    for _ in range(10):
        q = random_q(d, rng)
        np.testing.assert_allclose(m.update(imu_quats(kin, q, mounts, yaws)), q, atol=1e-9)


def test_straight_and_sign_of_phi(desc):
    kin = Kinematics(desc)
    m = MultiImuShape(3, desc.gravity_in_base)
    eye = [np.eye(3)] * 3
    m.calibrate(imu_quats(kin, np.zeros(6), eye, eye), np.tile([0, 0, 9.81], (3, 1)))
    np.testing.assert_allclose(m.update(imu_quats(kin, np.zeros(6), eye, eye)), 0, atol=1e-12)
    # Bending toward -y (phi = -90 deg): the sign survives (arccos would lose it).
    q = np.array([0, -0.5, 0, 0, 0, 0.2])
    np.testing.assert_allclose(m.update(imu_quats(kin, q, eye, eye)), q, atol=1e-12)
    assert m.batch(np.array([imu_quats(kin, q, eye, eye)] * 2)).shape == (2, 6)


def test_use_before_calibration_and_bad_calibration_are_errors():
    m = MultiImuShape(2, (0, 0, -9.81))
    with pytest.raises(TdcrError, match="calibration"):
        m.update(np.tile([1, 0, 0, 0.0], (2, 1)))
    with pytest.raises(TdcrError, match="IMU 1"):
        m.calibrate(np.tile([1, 0, 0, 0.0], (2, 1)), np.array([[0, 0, 9.8], [0, 0, 0.1]]))
    with pytest.raises(TdcrError, match="NaN"):
        m.calibrate(np.tile([1, 0, 0, math.nan], (2, 1)), np.tile([0, 0, 9.8], (2, 1)))


@pytest.mark.parametrize("n,tendons,act", [(3, 4, "push_pull"), (2, 3, "independent")])
def test_tendon_estimator_inverts_the_motor_map(n, tendons, act):
    d = make_robot(n, tendons, act)
    mm = motor_matrix(d)
    est = TendonEstimator(mm)
    rng = np.random.default_rng(0)
    qs = np.array([random_q(d, rng) for _ in range(5)])
    np.testing.assert_allclose(est.batch(qs @ mm.T), qs, atol=1e-12)
    np.testing.assert_allclose(est.update(mm @ qs[0]), qs[0], atol=1e-12)
    before = est.q.copy()
    est.update(np.full(mm.shape[0], np.nan))
    assert est.rejected == 1
    np.testing.assert_array_equal(est.q, before)


def test_tendon_estimator_refuses_rank_deficient_map():
    with pytest.raises(TdcrError, match="rank"):
        TendonEstimator(np.ones((4, 4)))


def test_tendon_estimator_rejects_any_nonfinite_entry_and_keeps_large_finite_ones():
    d = make_robot(3, 4, "push_pull")
    mm = motor_matrix(d)
    est = TendonEstimator(mm)
    q0 = random_q(d, np.random.default_rng(1))
    est.update(mm @ q0)
    for bad in (math.inf, -math.inf, math.nan):
        for j in range(mm.shape[0]):
            a = mm @ q0
            a[j] = bad
            est.update(a)
            np.testing.assert_allclose(est.q, q0, atol=1e-12)
    assert est.rejected == 3 * mm.shape[0]
    big = np.full(mm.shape[0], 1e300)  # finite, even though sums of them overflow
    est.update(big)
    assert est.rejected == 3 * mm.shape[0]
    np.testing.assert_allclose(est.q, np.linalg.pinv(mm) @ big, rtol=1e-12)
