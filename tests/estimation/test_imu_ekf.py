"""The paper's EKF and our filter on synthetic data with known truth."""

from __future__ import annotations

import math
from typing import NamedTuple

import casadi as ca
import numpy as np
import pytest

from estimation import imu_ekf
from estimation import quaternion as quat
from estimation.imu_ekf import PAPER_GRAVITY, PaperEkf, TdcrFilter, TdcrFilterParams
from hardware.errors import ConfigError, DataError

RATE = 500.0  # [Hz]
DT = 1.0 / RATE
G = 9.81
DEG = math.pi / 180.0


class Motion(NamedTuple):
    gyr: np.ndarray  # (N, 3) measured [rad/s]
    acc: np.ndarray  # (N, 3) measured [m/s^2]
    q_true: np.ndarray  # (N, 4)
    moving: np.ndarray  # (N,) bool


def synthetic(
    duration: float,
    bias: tuple[float, float, float] = (0.0, 0.0, 0.0),
    gyr_noise: float = 0.0,
    acc_noise: float = 0.0,
    rest: float = 0.0,
    lin_acc: float = 0.0,
    rate_scale: float = 1.0,
    seed: int = 0,
) -> Motion:
    """A known rotation, its exact gyro and gravity-in-body accelerometer.

    The truth integrates omega exactly, step by step: q_k = q_{k-1} exp(w_k dt),
    so w_k is the exact gyro of sample k. After ``rest`` seconds at rest, the
    rate is a sum of sines (up to ~70 deg tilt). Optional linear acceleration
    (world frame, zero-mean sines of amplitude ``lin_acc``) is added to the
    specific force; bias and white noise to the measurements.
    """
    rng = np.random.default_rng(seed)
    n = int(round(duration * RATE))
    t = np.arange(n) * DT
    ramp = np.clip((t - rest) / 1.0, 0.0, 1.0)  # smooth start of the motion
    w = (
        rate_scale
        * np.stack(
            [
                0.9 * np.sin(0.9 * t) + 0.4 * np.sin(2.3 * t + 1.0),
                0.7 * np.sin(1.3 * t + 0.5) + 0.3 * np.sin(3.1 * t),
                0.6 * np.sin(0.5 * t + 2.0),
            ],
            axis=1,
        )
        * ramp[:, None]
    )
    q = np.empty((n, 4))
    qk = quat.from_axis_angle([1.0, 1.0, 0.0], 0.3)
    for k in range(n):
        qk = quat.normalize(quat.multiply(qk, quat.exp(w[k] * DT)))
        q[k] = qk
    f_world = np.tile([0.0, 0.0, G], (n, 1))
    if lin_acc > 0.0:
        f_world[:, 0] += lin_acc * np.sin(2 * math.pi * 0.8 * t) * ramp
        f_world[:, 1] += lin_acc * np.sin(2 * math.pi * 1.3 * t + 0.7) * ramp
        f_world[:, 2] += 0.5 * lin_acc * np.sin(2 * math.pi * 1.1 * t + 0.2) * ramp
    acc = np.einsum("nji,nj->ni", quat.to_matrix(q), f_world)
    gyr = w + np.asarray(bias) + gyr_noise * rng.normal(size=(n, 3))
    acc = acc + acc_noise * rng.normal(size=(n, 3))
    return Motion(gyr, acc, q, t >= rest + 1.0)


def incl_rmse_deg(q_est: np.ndarray, q_true: np.ndarray, mask: np.ndarray) -> float:
    e = quat.inclination_error(q_est[mask], q_true[mask])
    return float(np.degrees(np.sqrt(np.mean(e**2))))


@pytest.fixture(scope="module")
def noisy() -> Motion:
    # Noise of a consumer MEMS IMU; bias 0.3 deg/s per axis; 3 s rest first.
    return synthetic(40.0, bias=(0.3 * DEG, -0.2 * DEG, 0.25 * DEG), gyr_noise=0.005,
                     acc_noise=0.05, rest=3.0, seed=1)  # fmt: skip


# --------------------------------------------------------------------------- the paper


def algorithm1_reference(q: np.ndarray, p: np.ndarray, gyr: np.ndarray, acc: np.ndarray,
                         dt: float) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Algorithm 1 written out in numpy, independently of the compiled step.

    Plus our renormalisation, with P mapped through its Jacobian
    J = (I - q q^T) / |q| (q the renormalised quaternion).
    """
    wx, wy, wz = gyr
    omega = np.array([[0, -wx, -wy, -wz], [wx, 0, wz, -wy], [wy, -wz, 0, wx], [wz, wy, -wx, 0]])
    a = np.eye(4) + 0.5 * dt * omega
    qp = a @ q
    pp = a @ p @ a.T + 1e-2 * np.eye(4)
    qw, qx, qy, qz = qp
    g = PAPER_GRAVITY
    h = g * np.array([2 * (qx * qz - qw * qy), 2 * (qw * qx + qy * qz),
                      qw**2 - qx**2 - qy**2 + qz**2])  # fmt: skip
    hj = 2 * g * np.array([[-qy, qz, -qw, qx], [qx, qw, qz, qy], [qw, -qx, -qy, qz]])
    k = pp @ hj.T @ np.linalg.inv(hj @ pp @ hj.T + 1e4 * np.eye(3))
    qn = qp + k @ (acc - h)
    norm = np.linalg.norm(qn)
    qn = qn / norm
    jn = (np.eye(4) - np.outer(qn, qn)) / norm
    return qn, jn @ (np.eye(4) - k @ hj) @ pp @ jn.T


def test_paper_measurement_model_h_and_H_consistent() -> None:
    """H of Eq. (8) is the Jacobian of h, and h is gravity in the body frame."""
    q = ca.SX.sym("q", 4)
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    h = PAPER_GRAVITY * ca.vertcat(2 * (qx * qz - qw * qy), 2 * (qw * qx + qy * qz),
                                   qw**2 - qx**2 - qy**2 + qz**2)  # fmt: skip
    jac = ca.Function("j", [q], [ca.jacobian(h, q)])
    rng = np.random.default_rng(3)
    for _ in range(5):
        qn = quat.normalize(rng.normal(size=4))
        w, x, y, z = qn
        eq8 = 2 * PAPER_GRAVITY * np.array([[-y, z, -w, x], [x, w, z, y], [w, -x, -y, z]])
        np.testing.assert_allclose(np.array(jac(qn)), eq8, atol=1e-12)
        # h(q) = R(q)^T (0, 0, g): what an accelerometer at rest measures
        hq = ca.Function("h", [q], [h])(qn)
        np.testing.assert_allclose(
            np.array(hq).ravel(), quat.to_matrix(qn).T @ [0, 0, PAPER_GRAVITY], atol=1e-12
        )


def test_paper_step_is_algorithm1() -> None:
    rng = np.random.default_rng(7)
    m = synthetic(2.0, gyr_noise=0.01, acc_noise=0.1, seed=7)
    ekf = PaperEkf(q0=m.q_true[0])
    ekf.update(m.gyr[0], m.acc[0], DT)  # initialises at q0
    q, p = m.q_true[0].copy(), 1e-3 * np.eye(4)
    np.testing.assert_allclose(ekf.covariance, p)
    for k in range(1, 200):
        dt = DT * (1.0 + 0.2 * rng.uniform())
        ekf.update(m.gyr[k], m.acc[k], dt)
        q, p = algorithm1_reference(q, p, m.gyr[k], m.acc[k], dt)
        np.testing.assert_allclose(ekf.quat, q, atol=1e-12)
        np.testing.assert_allclose(ekf.covariance, p, rtol=1e-10, atol=1e-12)


def test_paper_tracks_slow_rotation_without_bias() -> None:
    # Without linear acceleration or bias the published EKF does well:
    # measured 0.016 deg RMSE here; 0.1 deg leaves margin.
    m = synthetic(30.0, gyr_noise=0.002, acc_noise=0.02, rate_scale=0.5, seed=2)
    q = PaperEkf().update_batch(m.gyr, m.acc, DT)
    assert incl_rmse_deg(q, m.q_true, m.moving) < 0.1


def heading_error_deg(q_est: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    """Rotation about the world vertical between two orientation series [deg]."""
    e = quat.multiply(q_est, quat.conjugate(q_true))  # world-frame error
    return np.degrees(np.abs(2.0 * np.arctan2(e[:, 3], e[:, 0])))


@pytest.mark.parametrize("acc_scale", [1.02, 1.03])
def test_paper_accelerometer_magnitude_error_does_not_turn_heading(acc_scale: float) -> None:
    """An |a| != g residual must not rotate the heading (regression, issue 4).

    The accelerometer carries no heading information, and the gyro here is
    exact. With the renormalisation but P left as (I - K H) P-, P kept a
    radial part the state no longer had; with U's unbounded growth about the
    vertical it coupled the persistent magnitude residual into yaw: 37 deg of
    heading error after 20 s at a 2 % magnitude error (the sim's IMU 0 on the
    figure-eight reads 9.89 m/s^2 at rest).
    """
    m = synthetic(20.0, rate_scale=0.5, seed=2)
    q = PaperEkf(q0=m.q_true[0]).update_batch(m.gyr, acc_scale * m.acc, DT)
    assert heading_error_deg(q, m.q_true).max() < 0.5
    assert incl_rmse_deg(q, m.q_true, m.moving) < 0.5


def test_paper_covariance_stays_in_the_tangent_space() -> None:
    """After each step P has no component along q (the renormalised direction)."""
    m = synthetic(3.0, gyr_noise=0.01, acc_noise=0.1, seed=4)
    ekf = PaperEkf(q0=m.q_true[0])
    for k in range(len(m.gyr)):
        ekf.update(m.gyr[k], 1.02 * m.acc[k], DT)
    p, q = ekf.covariance, ekf.quat
    assert np.linalg.norm(p @ q) < 1e-9 * np.linalg.norm(p)
    np.testing.assert_allclose(p, p.T, atol=1e-9 * np.abs(p).max())


def test_paper_static_initialisation() -> None:
    acc = quat.rotate(quat.conjugate(quat.from_axis_angle([1, 2, 0], 0.4)), [0, 0, G])
    ekf = PaperEkf()
    assert ekf.update([0, 0, 0], acc, DT)
    assert ekf.initialized
    np.testing.assert_allclose(quat.rotate(ekf.quat, acc), [0, 0, G], atol=1e-9)


# --------------------------------------------------------------------------- ours


def test_tdcr_accuracy_and_bias_convergence(noisy: Motion) -> None:
    f = TdcrFilter()
    q = f.update_batch(noisy.gyr, noisy.acc, DT)
    rmse = incl_rmse_deg(q, noisy.q_true, noisy.moving)
    # Measured 0.15 deg here (the gravity low-pass lags the noisy gyro
    # frame a little); 0.3 deg leaves margin.
    assert rmse < 0.3
    # Rest at the start gives all three bias components, motion keeps them:
    # measured error 0.021 deg/s at most, against 0.3 deg/s uncorrected.
    bias_err = f.bias - np.array([0.3, -0.2, 0.25]) * DEG
    assert np.abs(bias_err).max() < 0.05 * DEG


def test_tdcr_learns_bias_during_motion_without_rest() -> None:
    # No rest at all: only the tilt correction observes the horizontal part.
    b = np.array([0.4, -0.3, 0.2]) * DEG
    m = synthetic(90.0, bias=tuple(b), gyr_noise=0.002, acc_noise=0.02, seed=4)
    f = TdcrFilter()
    q = f.update_batch(m.gyr, m.acc, DT)
    # Measured: the error norm shrinks from 0.54 deg/s (initial) to 0.023.
    assert np.linalg.norm(f.bias - b) < 0.1 * DEG
    # Measured 0.07 deg over the last 10 s.
    assert incl_rmse_deg(q[-5000:], m.q_true[-5000:], np.ones(5000, bool)) < 0.3


def test_tdcr_rejects_linear_acceleration() -> None:
    # 2 m/s^2 of sinusoidal translation: a filter that trusted |acc| direction
    # would tilt by up to atan(2 / 9.81) = 11.5 deg.
    m = synthetic(40.0, gyr_noise=0.002, acc_noise=0.02, rest=3.0, lin_acc=2.0, seed=5)
    # Measured: ours 0.025 deg, the paper's 9.6 deg.
    q = TdcrFilter().update_batch(m.gyr, m.acc, DT)
    assert incl_rmse_deg(q, m.q_true, m.moving) < 0.2
    paper = PaperEkf().update_batch(m.gyr, m.acc, DT)
    assert incl_rmse_deg(paper, m.q_true, m.moving) > 3.0


@pytest.mark.parametrize("make", [TdcrFilter, PaperEkf], ids=["tdcr", "paper"])
def test_streaming_equals_batch(make: type, noisy: Motion) -> None:
    n = 3000
    batch = make().update_batch(noisy.gyr[:n], noisy.acc[:n], DT)
    f = make()
    stream = np.empty((n, 4))
    for k in range(n):
        f.update(noisy.gyr[k], noisy.acc[k], DT)
        stream[k] = f.quat
    np.testing.assert_array_equal(stream, batch)


@pytest.mark.parametrize("make", [TdcrFilter, PaperEkf], ids=["tdcr", "paper"])
def test_explicit_initial_quaternion(make: type) -> None:
    q0 = quat.from_axis_angle([0.2, -1.0, 0.5], 0.8)
    f = make(q0=q0)
    assert f.update([0.0, 0.0, 0.0], [0.0, 0.0, G], DT)  # acc disagrees: q0 wins
    np.testing.assert_allclose(f.quat, q0, atol=1e-15)
    with pytest.raises(ConfigError, match="q0"):
        make(q0=[1.0, 1.0, 0.0, 0.0])


def _invalid_samples() -> list[tuple[str, list[float], list[float]]]:
    ok_g, ok_a = [0.1, 0.0, 0.0], [0.0, 0.0, G]
    return [
        ("nonfinite", [math.nan, 0.0, 0.0], ok_a),
        ("nonfinite", ok_g, [0.0, math.inf, G]),
        ("nonfinite", [0.0, -math.inf, 0.0], ok_a),
        ("nonfinite", ok_g, [0.0, 0.0, math.nan]),
        ("saturated", [0.0, 0.0, 35.0], ok_a),  # beyond 98 % of 2000 deg/s
        ("saturated", ok_g, [0.0, -160.0, G]),  # beyond 98 % of 16 g
    ]


@pytest.mark.parametrize("kind,gyr,acc", _invalid_samples())
def test_tdcr_rejects_bad_samples_and_keeps_state(
    kind: str, gyr: list[float], acc: list[float], noisy: Motion
) -> None:
    f = TdcrFilter()
    f.update_batch(noisy.gyr[:2000], noisy.acc[:2000], DT)
    x0, q0, bias0 = f._x.copy(), f.quat, f.bias
    assert not f.update(gyr, acc, DT)
    np.testing.assert_array_equal(f._x, x0)
    np.testing.assert_array_equal(f.quat, q0)
    np.testing.assert_array_equal(f.bias, bias0)
    assert f.rejected_nonfinite == (kind == "nonfinite")
    assert f.rejected_saturated == (kind == "saturated")
    # and the filter carries on exactly as if the sample had never come
    ref = TdcrFilter()
    ref.update_batch(noisy.gyr[:2000], noisy.acc[:2000], DT)
    f.update(noisy.gyr[2000], noisy.acc[2000], DT)
    ref.update(noisy.gyr[2000], noisy.acc[2000], DT)
    np.testing.assert_array_equal(f.quat, ref.quat)


def test_rejection_in_batch_is_counted() -> None:
    m = synthetic(5.0, gyr_noise=0.002, acc_noise=0.02, seed=6)
    gyr, acc = m.gyr.copy(), m.acc.copy()
    gyr[[0, 100, 900]] = math.nan  # a leading bad sample delays initialisation
    acc[500] = [200.0, 0.0, 0.0]
    f = TdcrFilter()
    q = f.update_batch(gyr, acc, DT)
    assert (f.rejected_nonfinite, f.rejected_saturated) == (3, 1)
    assert np.isnan(q[0]).all() and np.isfinite(q[1:]).all()
    np.testing.assert_array_equal(q[100], q[99])  # held through the rejected sample
    assert f.samples == m.gyr.shape[0] - 4


def test_paper_rejects_nonfinite_and_configured_saturation() -> None:
    f = PaperEkf(gyr_saturation=10.0)
    f.update([0, 0, 0], [0, 0, G], DT)
    x0 = f._x.copy()
    assert not f.update([math.nan, 0, 0], [0, 0, G], DT)
    assert not f.update([20.0, 0, 0], [0, 0, G], DT)
    assert (f.rejected_nonfinite, f.rejected_saturated) == (1, 1)
    np.testing.assert_array_equal(f._x, x0)


def test_custom_saturation_range() -> None:
    f = TdcrFilter(TdcrFilterParams(acc_saturation=50.0))
    f.update([0, 0, 0], [0, 0, G], DT)
    assert not f.update([0, 0, 0], [0, 0, 60.0], DT)
    assert f.rejected_saturated == 1
    assert TdcrFilter().update([0, 0, 0], [0, 0, 60.0], DT)  # default: 16 g range


def test_bad_dt_and_shapes_are_errors() -> None:
    f = TdcrFilter()
    with pytest.raises(DataError, match="dt"):
        f.update([0, 0, 0], [0, 0, G], 0.0)
    with pytest.raises(DataError, match="shape"):
        f.update_batch(np.zeros((4, 3)), np.zeros((5, 3)), DT)
    with pytest.raises(ConfigError, match="tau_acc"):
        TdcrFilterParams(tau_acc=-1.0)
    with pytest.raises(ConfigError, match="lp_order"):
        TdcrFilterParams(lp_order=4)


def test_zero_acc_cannot_initialise() -> None:
    f = TdcrFilter()
    assert not f.update([0, 0, 0], [0, 0, 0], DT)
    assert not f.initialized
    assert f.update([0, 0, 0], [0, 0, G], DT)


def test_tdcr_rest_detection() -> None:
    m = synthetic(8.0, gyr_noise=0.002, acc_noise=0.02, rest=4.0, seed=8)
    f = TdcrFilter()
    at_rest = []
    for k in range(m.gyr.shape[0]):
        f.update(m.gyr[k], m.acc[k], DT)
        at_rest.append(f.at_rest)
    t = np.arange(len(at_rest)) * DT
    r = np.array(at_rest)
    assert not r[t < 1.0].any()  # needs rest_time (1.5 s) of steadiness
    assert r[(t > 2.5) & (t < 3.9)].all()
    assert not r[t > 5.5].any()


@pytest.mark.parametrize("make", [TdcrFilter, PaperEkf], ids=["tdcr", "paper"])
def test_native_code_matches_casadi_vm(make: type) -> None:
    """The generated C (when a compiler exists) computes what the SX function does."""
    f = make()
    sx = f._build(math.inf, math.inf)
    fun, is_native = imu_ekf.native(sx)
    if not is_native:
        pytest.skip("no C compiler (or TDCR_NO_NATIVE=1): the filters use CasADi's SX VM")
    rng = np.random.default_rng(11)
    for _ in range(5):
        x = rng.normal(size=sx.nnz_in(0))
        x[0:4] /= np.linalg.norm(x[0:4])
        u = np.r_[rng.normal(size=3), rng.normal(size=3) + [0, 0, G], DT]
        for a, b in zip(fun(x, u), sx(x, u), strict=True):
            np.testing.assert_allclose(np.array(a), np.array(b), rtol=1e-12, atol=1e-12)
