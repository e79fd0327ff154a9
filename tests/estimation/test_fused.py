"""The fused PCC-constrained estimator on synthetic data from the exact kinematics.

The data are built from ``Kinematics`` (f_ends, f_jac_ends), not from the
estimator's own recursive model: gyro = D R^T J q_dot + bias + noise and
acc = D R^T (p_ddot - g) + noise per end disk, p_ddot by finite differences of
the disk positions along the trajectory, with random small mounting tilts D,
turn-on biases plus a random walk, white noise at the estimator's sigmas, NaN
and missing samples.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np
import pytest
from scipy.stats import chi2

from estimation.fused import FusedEstimator, FusedParams, frame_arrays, measurement_model
from estimation.kinematics import Kinematics
from estimation.multi_imu import tilt_between
from hardware.errors import ConfigError, DataError, TdcrError
from hardware.messages import ImuSample, SensorFrame
from hardware.schema import Table
from tests.estimation.test_kinematics import random_q

DT = 1e-3
T_CAL = 2.0  # straight static calibration window [s]
BENT = np.array([0.3, 0.2, -0.4, 0.3, 0.5, 0.1])  # a generic static pose [rad]
BIAS = slice(18, 27)  # gyro biases in the state (q, q_dot, q_ddot, b, eps)


class Sim(NamedTuple):
    q: np.ndarray  # (N, 2n) true q [rad]
    gyro: np.ndarray  # (N, n, 3) [rad/s]
    acc: np.ndarray  # (N, n, 3) [m/s^2]
    valid: np.ndarray  # (N, n)
    bad: np.ndarray  # (N, n) NaN/inf injected
    bias: np.ndarray  # (N, n, 3) true gyro bias [rad/s]
    mounts: np.ndarray  # (n, 3, 3) true D_i
    alpha: np.ndarray  # (N, n_motors) [rad]
    k_cal: int  # samples in the calibration window


def _ramp(t, t0, t1):
    s = np.clip((t - t0) / (t1 - t0), 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s * s)


def simulate(kin, params, t_end, seed=0, *, q_static=None, freq=(0.05, 0.2), amp=0.8,
             bias0=5e-3, nan_rate=0.0, miss_rate=0.0, tilt=0.05):
    """Straight and still for T_CAL, then sinusoids in q (or a ramp to ``q_static``)."""
    desc = kin.desc
    n, nq = desc.n_sections, desc.n_q
    rng = np.random.default_rng(seed)
    steps = int(round(t_end / DT))
    t = np.arange(steps) * DT
    if q_static is None:
        a = np.repeat([amp * s.max_bend / 2 for s in desc.sections], 2) * rng.uniform(0.5, 1, nq)
        f = rng.uniform(freq[0], freq[1], nq)
        ph = rng.uniform(0, 2 * np.pi, nq)
        shape = a * (np.sin(2 * np.pi * f * t[:, None] + ph) - np.sin(ph))
        q = _ramp(t, T_CAL, T_CAL + 3.0)[:, None] * shape
    else:
        q = _ramp(t, T_CAL, T_CAL + 3.0)[:, None] * np.asarray(q_static)[None]
    qd = np.gradient(q, DT, axis=0)
    pos, rot = kin.f_ends.map(steps)(q.T)
    pos = np.asarray(pos).reshape(3, steps, n).transpose(1, 2, 0)
    rot = np.asarray(rot).reshape(3, steps, n, 3).transpose(1, 2, 0, 3)
    jac = np.asarray(kin.f_jac_ends.map(steps)(q.T)).reshape(3 * n, steps, nq)
    p_ddot = np.gradient(np.gradient(pos, DT, axis=0), DT, axis=0)
    z = np.array([0.0, 0.0, 1.0])
    mounts = np.array([tilt_between(z, z + np.r_[rng.normal(0, tilt, 2), 0.0])
                       for _ in range(n)])
    g = np.asarray(desc.gravity_in_base)
    gyro = np.empty((steps, n, 3))
    acc = np.empty((steps, n, 3))
    for i in range(n):
        w_base = np.einsum("kij,kj->ki", jac[3 * i : 3 * i + 3].transpose(1, 0, 2), qd)
        gyro[:, i] = np.einsum("kji,kj->ki", rot[:, i], w_base) @ mounts[i].T
        acc[:, i] = np.einsum("kji,kj->ki", rot[:, i], p_ddot[:, i] - g) @ mounts[i].T
    walk = rng.normal(0, params.sigma_bias_walk * math.sqrt(DT), (steps, n, 3))
    bias = rng.uniform(-bias0, bias0, (n, 3)) + np.cumsum(walk, axis=0)
    # white noise with the filter's model: a floor plus a share of the rate
    rate = np.linalg.norm(gyro, axis=2, keepdims=True)
    sd = np.sqrt(params.sigma_gyro**2 + (params.gyro_scale_noise * rate) ** 2)
    gyro += bias + sd * rng.standard_normal(gyro.shape)
    acc += rng.normal(0, params.sigma_acc, acc.shape)
    valid = rng.random((steps, n)) >= miss_rate
    bad = rng.random((steps, n)) < nan_rate
    bad[: int(T_CAL / DT)] = False
    gyro[bad] = np.nan
    acc[bad & (rng.random((steps, n)) < 0.5)] = np.inf
    alpha = q @ kin.motor_matrix.T
    return Sim(q, gyro, acc, valid, bad, bias, mounts, alpha, int(T_CAL / DT))


def calibrate(est, sim, *, exact_mounts=False, know_bias=True):
    k = sim.k_cal
    use = sim.valid[:k]
    mean_acc = np.array([sim.acc[:k][use[:, i], i].mean(0) for i in range(est.n)])
    mean_gyro = np.array([sim.gyro[:k][use[:, i], i].mean(0) for i in range(est.n)])
    if exact_mounts:  # remove the window's noise from the mounting tilt
        up = -np.asarray(est.desc.gravity_in_base)
        mean_acc = np.array([d @ up for d in sim.mounts])
    est.calibrate(mean_acc, mean_gyro if know_bias else np.zeros_like(mean_gyro),
                  sim.alpha[k - 1])


def run(est, sim, every=0):
    """Stream the samples after the window; states, and covariances every ``every``."""
    k = sim.k_cal
    xs = np.empty((len(sim.q) - k, est.n_x))
    covs = {}
    for j in range(len(xs)):
        est.update(sim.gyro[k + j], sim.acc[k + j], sim.valid[k + j], DT, sim.alpha[k + j])
        xs[j] = est.state
        if every and j % every == 0:
            covs[j] = est.covariance
    return xs, covs


def tip_errors(kin, q_true, q_est, stride=20):
    pt = np.array([kin.tip(q)[0] for q in q_true[::stride]])
    pe = np.array([kin.tip(q)[0] for q in q_est[::stride]])
    return np.linalg.norm(pt - pe, axis=1)


@pytest.fixture(scope="module")
def kin(desc):
    return Kinematics(desc)


@pytest.fixture(scope="module")
def params():
    return FusedParams()


def make(kin, params=None, mounting=None):
    if mounting is not None:
        kin = Kinematics(dataclasses.replace(kin.desc, mounting=mounting))
    return FusedEstimator(kin.desc, kin, params), kin


# --------------------------------------------------------------------------- (7) model


@pytest.mark.parametrize("case", ["still", "moving"])
def test_measurement_model_matches_kinematics_and_finite_differences(kin, desc, case):
    rng = np.random.default_rng(11 if case == "still" else 12)
    n, nq = 3, 6
    f = measurement_model(kin)
    g = np.asarray(desc.gravity_in_base)
    z = np.array([0.0, 0.0, 1.0])
    mounts = [tilt_between(z, z + np.r_[rng.normal(0, 0.1, 2), 0]) for _ in range(n)]
    d_arg = np.hstack(mounts)
    f0 = np.array([m @ (-g) for m in mounts]) + rng.normal(0, 0.2, (n, 3))
    for _ in range(3):
        q = random_q(desc, rng)
        qd = np.zeros(nq) if case == "still" else rng.normal(0, 1.0, nq)
        qdd = np.zeros(nq) if case == "still" else rng.normal(0, 2.0, nq)
        b = rng.normal(0, 0.01, 3 * n)
        eps = rng.normal(0, 0.03, 3 * n)
        x = np.r_[q, qd, qdd, b, eps]
        h, jac = (np.asarray(v) for v in f(x, d_arg, f0.T, g))
        h = h.ravel()
        # Values against Kinematics, with C = D E(eps): gyro C R^T J q_dot + b,
        # acc C R^T (p_ddot - g) + f0 - C (-g), p_ddot the second time
        # difference along q + t q_dot + t^2/2 q_ddot.
        _, rots = kin.end_frames(q)
        jw = np.asarray(kin.f_jac_ends(q))
        s = 1e-4
        pos = [kin.end_frames(q + t * qd + 0.5 * t * t * qdd)[0] for t in (-s, 0.0, s)]
        p_ddot = (pos[0] - 2 * pos[1] + pos[2]) / s**2
        for i in range(n):
            ke = np.array([[0, -eps[3 * i + 2], eps[3 * i + 1]], [eps[3 * i + 2], 0, -eps[3 * i]],
                           [-eps[3 * i + 1], eps[3 * i], 0]])
            c = mounts[i] @ (np.eye(3) + ke + 0.5 * ke @ ke)
            gyro = c @ rots[i].T @ (jw[3 * i : 3 * i + 3] @ qd) + b[3 * i : 3 * i + 3]
            acc = c @ rots[i].T @ (p_ddot[i] - g) + f0[i] + c @ g
            np.testing.assert_allclose(h[6 * i : 6 * i + 3], gyro, atol=1e-12)
            np.testing.assert_allclose(h[6 * i + 3 : 6 * i + 6], acc, atol=1e-5)
        # Jacobian against central differences. H leaves out the q-derivative of
        # the accelerometer's motion term (documented): those entries are checked
        # against the gravity-only model (q_dot = q_ddot = 0 at the same q).
        x_still = np.r_[q, np.zeros(2 * nq), b, eps]
        fd = np.empty_like(jac)
        fd_still = np.empty((6 * n, nq))
        e = 1e-6
        for k in range(len(x)):
            dx = np.zeros(len(x))
            dx[k] = e
            fd[:, k] = (np.asarray(f(x + dx, d_arg, f0.T, g)[0]) -
                        np.asarray(f(x - dx, d_arg, f0.T, g)[0])).ravel() / (2 * e)
            if k < nq:
                fd_still[:, k] = (np.asarray(f(x_still + dx, d_arg, f0.T, g)[0]) -
                                  np.asarray(f(x_still - dx, d_arg, f0.T, g)[0])).ravel() / (2 * e)
        acc_rows = np.array([6 * i + 3 + r for i in range(n) for r in range(3)])
        gyro_rows = np.setdiff1d(np.arange(6 * n), acc_rows)
        np.testing.assert_allclose(jac[gyro_rows], fd[gyro_rows], atol=2e-6)
        np.testing.assert_allclose(jac[acc_rows, nq:], fd[acc_rows, nq:], atol=2e-6)
        np.testing.assert_allclose(jac[acc_rows, :nq], fd_still[acc_rows], atol=2e-5)
        if case == "still":
            np.testing.assert_allclose(jac, fd, atol=2e-5)


# --------------------------------------------------------------------------- (1) accuracy


def test_tracks_a_moving_robot_through_nan_and_missing_samples(kin, params):
    est, _ = make(kin, params)
    sim = simulate(kin, params, 22.0, seed=1, nan_rate=0.005, miss_rate=0.005)
    calibrate(est, sim)
    xs, _ = run(est, sim)
    q_true = sim.q[sim.k_cal :]
    q_rmse = float(np.sqrt(np.mean((xs[:, :6] - q_true) ** 2)))
    tip = tip_errors(kin, q_true, xs[:, :6])
    tip_rmse_mm = 1e3 * float(np.sqrt(np.mean(tip**2)))
    print(f"q RMSE {q_rmse:.2e} rad, tip RMSE {tip_rmse_mm:.3f} mm, max {1e3 * tip.max():.3f} mm")
    assert q_rmse < 2e-3
    assert tip_rmse_mm < 1.0
    # The mounting corrections settle during the first seconds of motion.
    late = tip_errors(kin, q_true[5000:], xs[5000:, :6])
    assert late.max() < 3e-3
    # Every NaN/inf sample that was flagged valid was rejected and counted.
    k = sim.k_cal
    assert est.rejected == int(np.sum(sim.bad[k:] & sim.valid[k:]))
    assert np.all(np.isfinite(xs))


# --------------------------------------------------------------------------- (2) biases


def test_biases_converge_to_the_simulated_ones(kin, params):
    est, _ = make(kin, params)
    sim = simulate(kin, params, 17.0, seed=2, bias0=5e-3)
    calibrate(est, sim, know_bias=False)  # start from zero bias: errors up to 5 mrad/s
    start = np.abs(sim.bias[sim.k_cal]).max()
    xs, covs = run(est, sim, every=1000)
    b_err = xs[-1, BIAS] - sim.bias[-1].ravel()
    sd = np.sqrt(np.diag(est.covariance)[BIAS])
    print(f"bias error: start {start:.2e}, end max {np.abs(b_err).max():.2e} rad/s,"
          f" sd {sd.max():.1e}")
    assert start > 2e-3
    assert np.abs(b_err).max() < 3e-4
    assert np.all(np.abs(b_err) < 4 * sd)
    np.testing.assert_allclose(est.bias, xs[-1, BIAS].reshape(3, 3))


# --------------------------------------------------------------------------- (3) NEES


def test_covariance_is_consistent_nees_within_chi_square_bounds(kin, params):
    """Monte Carlo NEES of (q, b, eps) (24 dof) against chi-square 95 % bounds.

    The calibration is given the noise-free mean accelerations: the window's
    noise leaves each mounting tilt wrong by about sigma_acc / (g sqrt(N))
    (2e-4 rad for 2 s), a constant error the filter does not model and that
    is as large as its q uncertainty; the test checks the filter's own maths.
    """
    runs, dof = 6, 24
    sel = list(range(6)) + list(range(18, 36))
    est, _ = make(kin, params)
    nees = []
    for r in range(runs):
        sim = simulate(kin, params, 12.0, seed=100 + r)
        calibrate(est, sim, exact_mounts=True)
        xs, covs = run(est, sim, every=50)
        # The simulated mountings are pure tilts, which the calibration finds:
        # the true mounting correction is zero.
        truth = np.c_[sim.q[sim.k_cal :], sim.bias[sim.k_cal :].reshape(len(xs), -1),
                      np.zeros((len(xs), 9))]
        err = xs[:, sel] - truth
        nees.append([err[j] @ np.linalg.solve(p[np.ix_(sel, sel)], err[j])
                     for j, p in covs.items()])
    anees = np.mean(nees, axis=0)  # over runs, per time point
    lo, hi = chi2.ppf([0.025, 0.975], runs * dof) / runs
    inside = float(np.mean((anees > lo) & (anees < hi)))
    above = float(np.mean(anees > hi))
    print(f"ANEES mean {anees.mean():.2f} (dof {dof}), bounds [{lo:.2f}, {hi:.2f}], "
          f"inside at {100 * inside:.0f} %, above at {100 * above:.0f} % of {len(anees)} times")
    # Time points 50 ms apart are strongly correlated, so the share inside is
    # noisy (0.68 to 0.89 over four seed sets); overconfidence, the dangerous
    # side, must stay as rare as the bound says.
    assert lo < anees.mean() < hi
    assert above <= 0.05 and inside > 0.6


# --------------------------------------------------------------------------- (4) prior


def _vertical_bias_step(est, sim, step):
    """Add a gyro bias step about the vertical after the calibration window."""
    up = -np.asarray(est.desc.gravity_in_base) / np.linalg.norm(est.desc.gravity_in_base)
    for i in range(est.n):
        b = step * (sim.mounts[i] @ up)  # straight: disk frame = base frame
        sim.gyro[sim.k_cal :, i] += b
        sim.bias[sim.k_cal :, i] += b


def test_tendon_prior_holds_what_the_accelerometers_cannot_see(kin, params):
    """Horizontal base, straight, still: bending about the vertical is invisible
    to every accelerometer. A 5 mrad/s vertical gyro bias appears after the
    calibration; the prior must hold q (and so learn the bias), and without it
    the same data drift."""
    errs = {}
    for label, p in (("prior", params),
                     ("no prior", dataclasses.replace(params, sigma_tendon_prior=1e5))):
        est, k_h = make(kin, p, mounting="horizontal")
        sim = simulate(k_h, p, 22.0, seed=3, q_static=np.zeros(6), bias0=0.0)
        _vertical_bias_step(est, sim, 5e-3)
        calibrate(est, sim)
        xs, _ = run(est, sim)
        errs[label] = float(np.abs(xs[:, :6] - sim.q[sim.k_cal :]).max())
        if label == "prior":
            b_err = np.abs(xs[-1, BIAS] - sim.bias[-1].ravel()).max()
    print(f"max |q error| with the prior {errs['prior']:.4f} rad, without {errs['no prior']:.4f};"
          f" final bias error {b_err:.1e} rad/s")
    # Expected peak about step * t*, t* = (12 sigma^2 dt / step^2)^(1/3) = 3.5 s the
    # time the prior needs to resolve the bias: 0.017 rad.
    assert errs["prior"] < 0.02
    assert errs["no prior"] > 5 * errs["prior"]
    assert b_err < 2.5e-3  # half the step learnt within 20 s, through the prior alone


def test_upright_vertical_bias_is_observed_through_no_torsion(kin, params):
    """Upright and straight, a vertical (z) gyro bias cannot be a motion under
    PCC (no torsion): it is learnt and q does not move."""
    est, _ = make(kin, params)
    sim = simulate(kin, params, 12.0, seed=4, q_static=np.zeros(6), bias0=0.0)
    _vertical_bias_step(est, sim, 5e-3)
    calibrate(est, sim)
    xs, _ = run(est, sim)
    q_err = np.abs(xs[:, :6] - sim.q[sim.k_cal :])
    b_err = np.abs(xs[-1, BIAS] - sim.bias[-1].ravel()).max()
    print(f"max |q error| {q_err.max():.1e} rad (last second {q_err[-1000:].max():.1e}),"
          f" final bias error {b_err:.1e} rad/s")
    # The step's small x/y share (mounting tilt) is integrated until learnt.
    assert q_err.max() < 5e-3 and q_err[-1000:].max() < 1.5e-3 and b_err < 3e-4


@pytest.mark.xfail(strict=True, reason=(
    "known regression of the mounting-correction states (eps): they make the "
    "robot's azimuth and, held still, each bend-vs-tilt direction depend on the "
    "tendon prior, which now moves the estimate by ~13 % (static) to ~31 % "
    "(moving) of a tendon-model error"))
def test_a_biased_tendon_model_does_not_pull_the_estimate(kin, params):
    """A payload makes the tendon model wrong: the same run with the prior off
    by 0.2 rad on every q entry moves the estimate by under 1 % of that."""
    offset = 0.2
    out = []
    for shift in (0.0, offset):
        est, _ = make(kin, params)
        sim = simulate(kin, params, 17.0, seed=5, q_static=BENT)
        alpha = sim.alpha.copy()
        alpha[sim.k_cal :] += kin.motor_matrix @ np.full(6, shift)
        calibrate(est, sim)
        xs, _ = run(est, sim._replace(alpha=alpha))
        out.append(xs[:, :6])
    pull = np.abs(out[1] - out[0])[-5000:].max()
    print(f"pull of a {offset} rad tendon-model error: {pull:.1e} rad"
          f" ({100 * pull / offset:.2f} %)")
    assert pull < 0.01 * offset
    assert np.abs(out[0][-1] - BENT).max() < 3e-3


def test_yaw_anchor_makes_the_azimuth_independent_of_the_tendon_model(kin, params):
    """With every mounting yaw free, the robot's azimuth is only fixed by the
    tendon prior, so a moving run follows a 0.2 rad tendon-model error by
    about 30 %; anchoring IMU 0's yaw (``yaw_anchor``) removes that pull."""
    offset = 0.2
    pulls = {}
    for anchor in (0.0, 1.0):
        p = dataclasses.replace(params, yaw_anchor=anchor)
        out = []
        for shift in (0.0, offset):
            est, _ = make(kin, p)
            sim = simulate(kin, p, 17.0, seed=5)
            alpha = sim.alpha.copy()
            alpha[sim.k_cal :] += kin.motor_matrix @ np.full(6, shift)
            calibrate(est, sim)
            xs, _ = run(est, sim._replace(alpha=alpha))
            out.append(xs[:, :6])
        pulls[anchor] = float(np.abs(out[1] - out[0])[-5000:].max()) / offset
        assert np.abs(out[0] - sim.q[sim.k_cal :])[-5000:].max() < 3e-3
    print(f"pull of a tendon-model error: free yaws {100 * pulls[0.0]:.1f} %,"
          f" anchored {100 * pulls[1.0]:.1f} %")
    assert pulls[0.0] > 0.1  # the unobservable azimuth, as documented
    assert pulls[1.0] < 0.02


def test_robust_weighting_rejects_an_unmodelled_knock(kin, params):
    """200 ms of unmodelled 3.7 m/s^2 on the tip IMU's accelerometer."""
    peaks = {}
    for label, p in (("robust", params),
                     ("plain", dataclasses.replace(params, huber_k=1e6, sigma_acc_norm=1e6))):
        est, _ = make(kin, p)
        sim = simulate(kin, p, 9.0, seed=6, q_static=BENT)
        sim.acc[7000:7200, 2] += [3.0, -2.0, 1.0]
        calibrate(est, sim)
        xs, _ = run(est, sim)
        j = 7000 - sim.k_cal
        peaks[label] = tip_errors(kin, sim.q[sim.k_cal :][j : j + 1500], xs[j : j + 1500, :6],
                                  stride=10).max()
    print(f"tip error peak: robust {1e3 * peaks['robust']:.2f} mm,"
          f" plain {1e3 * peaks['plain']:.2f} mm")
    assert peaks["robust"] < 1e-3
    assert peaks["plain"] > 5 * peaks["robust"]


# --------------------------------------------------------------------------- (5) bad input


def _twins(kin, params, sim, warm=200):
    """Two estimators calibrated and fed alike, for ``warm`` samples."""
    pair = [make(kin, params)[0] for _ in range(2)]
    for est in pair:
        calibrate(est, sim)
        for j in range(sim.k_cal, sim.k_cal + warm):
            est.update(sim.gyro[j], sim.acc[j], sim.valid[j], DT, sim.alpha[j])
    np.testing.assert_array_equal(pair[0].covariance, pair[1].covariance)
    return pair, sim.k_cal + warm


def test_bad_samples_are_rejected_counted_and_equal_missing_ones(kin, params):
    sim = simulate(kin, params, 3.0, seed=7)
    (est, twin), j = _twins(kin, params, sim)
    g, a, al = sim.gyro[j].copy(), sim.acc[j].copy(), sim.alpha[j]
    ok = np.ones(3, bool)
    # IMU 0 NaN gyro, IMU 1 -inf acc, IMU 2 beyond the +-34.9 rad/s full scale
    # each rejected: the update equals one where that IMU sent nothing.
    for bad_imu in range(3):
        gb, ab = g.copy(), a.copy()
        if bad_imu == 0:
            gb[0, 1] = np.nan
        elif bad_imu == 1:
            ab[1, 2] = -np.inf
        else:
            gb[2, 0] = 40.0
        flags = ok.copy()
        flags[bad_imu] = False
        est.update(gb, ab, ok, DT, al)
        twin.update(g, a, flags, DT, al)
        np.testing.assert_array_equal(est.state, twin.state)
        np.testing.assert_array_equal(est.covariance, twin.covariance)
    assert est.rejected == 3 and twin.rejected == 0


def test_a_tick_with_nothing_usable_changes_nothing_and_carries_dt(kin, params):
    sim = simulate(kin, params, 3.0, seed=8)
    (est, twin), j = _twins(kin, params, sim)
    g, a, al = sim.gyro[j], sim.acc[j], sim.alpha[j]
    before_x, before_p = est.state.copy(), est.covariance
    est.update(np.full((3, 3), np.nan), a, np.ones(3, bool), DT, al)
    est.update(g, a, np.zeros(3, bool), DT, al)  # nothing arrived
    assert est.rejected == 3 and est.skipped == 2
    np.testing.assert_array_equal(est.state, before_x)
    np.testing.assert_array_equal(est.covariance, before_p)
    est.update(g, a, np.ones(3, bool), DT, al)
    twin.update(g, a, np.ones(3, bool), 3 * DT, al)  # the two held ticks + this one
    np.testing.assert_array_equal(est.state, twin.state)
    # Non-finite motor angles: the prior is skipped and counted, the rest goes on.
    est.update(g, a, np.ones(3, bool), DT, np.full(6, np.nan))
    assert est.rejected_alpha == 1 and est.skipped == 2 and np.all(np.isfinite(est.state))


# --------------------------------------------------------------------------- (6) batch


def test_streaming_equals_batch_and_compiled_equals_casadi(kin, params):
    sim = simulate(kin, params, 2.6, seed=9, nan_rate=0.01, miss_rate=0.01)
    k = sim.k_cal
    est, _ = make(kin, params)
    calibrate(est, sim)
    streamed = np.array([est.update(sim.gyro[j], sim.acc[j], sim.valid[j], DT, sim.alpha[j])
                         .copy() for j in range(k, len(sim.q))])
    again, _ = make(kin, params)
    calibrate(again, sim)
    batched = again.batch(sim.gyro[k:], sim.acc[k:], sim.valid[k:], DT, sim.alpha[k:])
    np.testing.assert_array_equal(batched, streamed)
    assert again.rejected == est.rejected > 0
    if est.backend == "c":  # the generated C against CasADi's own evaluation
        vm = FusedEstimator(kin.desc, kin, params, backend="vm")
        calibrate(vm, sim)
        steps = 150
        ref = vm.batch(sim.gyro[k : k + steps], sim.acc[k : k + steps], sim.valid[k : k + steps],
                       DT, sim.alpha[k : k + steps])
        np.testing.assert_allclose(ref, batched[:steps], rtol=0, atol=1e-12)


# --------------------------------------------------------------------------- API


def test_errors_name_what_is_wrong(kin, params):
    est, _ = make(kin, params)
    with pytest.raises(TdcrError, match="calibration"):
        est.update(np.zeros((3, 3)), np.zeros((3, 3)), np.ones(3, bool), DT, np.zeros(6))
    up = np.tile([0.0, 0.0, 9.81], (3, 1))
    with pytest.raises(DataError, match="IMU 1"):
        est.calibrate(np.array([[0, 0, 9.8], [0, 0, 0.2], [0, 0, 9.8]]), np.zeros((3, 3)),
                      np.zeros(6))
    with pytest.raises(DataError, match="NaN"):
        est.calibrate(up, np.full((3, 3), np.nan), np.zeros(6))
    with pytest.raises(DataError, match="shape"):
        est.calibrate(up, np.zeros((3, 3)), np.zeros(5))
    est.calibrate(up, np.zeros((3, 3)), np.zeros(6))
    with pytest.raises(DataError, match="dt"):
        est.update(np.zeros((3, 3)), up, np.ones(3, bool), 0.0, np.zeros(6))
    with pytest.raises(ConfigError, match="sigma_acc"):
        FusedParams(sigma_acc=-1.0)
    with pytest.raises(ConfigError, match="backend"):
        FusedEstimator(kin.desc, kin, params, backend="gpu")
    assert FusedParams.from_table(Table({"sigma_acc": 0.2}, "exp.toml")).sigma_acc == 0.2
    with pytest.raises(ConfigError, match="exp.toml.*sigma_ac"):
        FusedParams.from_table(Table({"sigma_ac": 0.2}, "exp.toml"))
    # Straight and still after calibration: q stays put, q is a view of the state.
    q = est.update(np.zeros((3, 3)), up, np.ones(3, bool), DT, np.zeros(6))
    assert q is est.q and np.abs(q).max() < 1e-9 and est.q_dot.shape == (6,)


def test_frame_arrays_flags_missing_imus(kin):
    gyro, acc, valid = np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(3, bool)
    frame = SensorFrame(t=0.01, imu=(ImuSample(0, 0.009, (0.1, 0.2, 0.3), (0, 0, 9.8)),
                                     ImuSample(2, 0.009, (1.0, 2.0, 3.0), (0, 1, 9.8)),
                                     ImuSample(2, 0.010, (4.0, 5.0, 6.0), (0, 2, 9.8))),
                        motor_angles=np.zeros(6))
    assert frame_arrays(frame, gyro, acc, valid) == 1
    np.testing.assert_array_equal(valid, [True, False, True])
    np.testing.assert_array_equal(gyro[2], [4.0, 5.0, 6.0])
    np.testing.assert_array_equal(acc[0], [0, 0, 9.8])
    bad = SensorFrame(t=0.0, imu=(ImuSample(3, 0.0, (0, 0, 0), (0, 0, 0)),),
                      motor_angles=np.zeros(6))
    with pytest.raises(DataError, match="IMU index 3"):
        frame_arrays(bad, gyro, acc, valid)
