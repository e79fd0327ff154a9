"""The fused estimator on the simulated plant: covariance consistency and gyro biases.

The plant (MuJoCo, elastic tendons, the default IMU error model with bias
instability and random walk) is driven open loop through a slow motion with no
payload; the truth q of each section is read from the plant's end-disk
orientations (:meth:`SimRobot.truth`: the bending vector that tilts one end
disk's z axis onto the next one's), the true gyro biases from
:attr:`SimRobot.true_imu_bias`. Everything is seeded.

The noise levels are :data:`PLANT_PARAMS`: white noise large enough to cover
what the model leaves out on this plant (the sections' departure from
constant curvature, the IMUs' scale and cross-axis errors). With the
defaults (:class:`FusedParams`, tuned for tip accuracy) the same run gives a
NEES near 300 for 6 dof: they are overconfident on the plant.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import pytest
from scipy.stats import chi2

from estimation.fused import FusedEstimator, FusedParams, frame_arrays
from estimation.kinematics import Kinematics
from estimation.multi_imu import quat_to_rot
from hardware.description import load_description
from hardware.messages import MotorCommand

sim_mod = pytest.importorskip("hardware.sim.plant")

RATE = 1000.0  # [Hz]
T_CAL = 1.0  # straight static window [s]
T_MOVE = 14.0  # slow motion after it [s]
EVERY = 50  # ticks between recorded samples
#: Noise levels that make the covariance consistent on the plant (see above).
PLANT_PARAMS = FusedParams(sigma_acc=1.0, sigma_gyro=0.03, sigma_bias_walk=1e-4)


class Run(NamedTuple):
    t: np.ndarray  # (K,) [s]
    q_true: np.ndarray  # (K, 2n) [rad]
    q_est: np.ndarray  # (K, 2n) [rad]
    p_q: np.ndarray  # (K, 2n, 2n) covariance of q [rad^2]
    b_true: np.ndarray  # (K, n, 3) [rad/s]
    b_est: np.ndarray  # (K, n, 3) [rad/s]
    p_b: np.ndarray  # (K, 3n) variance of each bias entry [rad^2/s^2]


def true_q(kin: Kinematics, truth) -> np.ndarray:
    """Bending vectors from the plant's end-disk orientations (torsion ignored)."""
    ends = [j for j, d in enumerate(kin.disks) if d.is_end]
    prev = np.eye(3)
    q = []
    for j in ends:
        rot = quat_to_rot(np.asarray(truth.disks[j].quat))
        z = (prev.T @ rot)[:, 2]
        theta = math.atan2(math.hypot(z[0], z[1]), z[2])
        phi = math.atan2(z[1], z[0])
        q += [theta * math.cos(phi), theta * math.sin(phi)]
        prev = rot
    return np.asarray(q)


@pytest.fixture(scope="module")
def run() -> Run:
    from hardware.sim.config import load_sim_config

    desc = load_description()
    kin = Kinematics(desc)
    robot = sim_mod.SimRobot(desc, load_sim_config(), seed=3)
    est = FusedEstimator(desc, kin, PLANT_PARAMS)
    n = desc.n_sections
    gyro, acc, valid = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n, bool)
    sum_acc, sum_gyro, count = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n)
    # Slow motion: every section bends and turns (0.1-0.2 Hz), smoothly from rest.
    amp = np.array([0.25, 0.2, -0.2, 0.25, 0.3, -0.15])
    freq = np.array([0.11, 0.13, 0.17, 0.07, 0.19, 0.09])
    rows: list[tuple] = []
    dt = 1.0 / RATE
    steps = int(round((T_CAL + T_MOVE) * RATE))
    with robot:
        for k in range(steps):
            t = (k + 1) * dt
            frame = robot.read()
            frame_arrays(frame, gyro, acc, valid)
            if t <= T_CAL:
                sum_acc[valid] += acc[valid]
                sum_gyro[valid] += gyro[valid]
                count[valid] += 1
                if t >= T_CAL - 0.5 * dt:
                    est.calibrate(sum_acc / count[:, None], sum_gyro / count[:, None],
                                  frame.motor_angles)
                q_cmd = np.zeros(desc.n_q)
            else:
                est.update(gyro, acc, valid, dt, frame.motor_angles)
                tm = t - T_CAL
                ramp = min(tm / 3.0, 1.0) ** 2 * (3.0 - 2.0 * min(tm / 3.0, 1.0))
                q_cmd = ramp * amp * np.sin(2.0 * np.pi * freq * tm)
                if k % EVERY == 0:
                    cov = est.covariance
                    nq, nb = desc.n_q, slice(3 * desc.n_q, 3 * desc.n_q + 3 * n)
                    rows.append((t, true_q(kin, robot.truth()), est.q.copy(),
                                 cov[:nq, :nq].copy(), robot.true_imu_bias.copy(),
                                 est.bias.copy(), np.diag(cov)[nb].copy()))
            robot.write(MotorCommand(t, kin.motor_matrix @ q_cmd))
    cols = list(zip(*rows, strict=True))
    return Run(*(np.asarray(c) for c in cols))


def test_covariance_is_consistent_with_the_plant_nees_within_chi_square_bounds(run):
    """NEES of q (2n dof) against the true q, over the motion after 4 s of convergence.

    Samples 50 ms apart are correlated over about a second (the filter's
    accelerometer time constant), so the bounds on the time-averaged NEES use
    one independent sample per second: chi-square(2n T) / T at 99 %.
    """
    use = run.t >= T_CAL + 4.0
    err = run.q_est[use] - run.q_true[use]
    nees = np.array([e @ np.linalg.solve(p, e) for e, p in zip(err, run.p_q[use], strict=True)])
    dof = err.shape[1]
    t_eff = int(run.t[use][-1] - run.t[use][0])
    lo, hi = chi2.ppf([0.005, 0.995], dof * t_eff) / t_eff
    q_rms = float(np.sqrt(np.mean(err**2)))
    print(f"NEES mean {nees.mean():.2f} (dof {dof}), bounds [{lo:.2f}, {hi:.2f}] over"
          f" {t_eff} s; q error RMS {1e3 * q_rms:.2f} mrad; 95th pct NEES"
          f" {np.percentile(nees, 95):.1f}")
    assert lo < nees.mean() < hi
    assert q_rms < 0.01


def test_gyro_biases_converge_to_the_simulated_ones(run):
    """From the start-up mean (which holds the turn-on bias plus the static
    window's noise), the bias states follow the plant's drifting biases."""
    err = run.b_est - run.b_true
    start, end = np.abs(err[0]).max(), np.abs(err[-20:]).max()
    sd = np.sqrt(run.p_b[-1])
    print(f"bias error: first {1e3 * start:.3f} mrad/s, last second max {1e3 * end:.3f} mrad/s,"
          f" sd {1e3 * sd.min():.3f}-{1e3 * sd.max():.3f} mrad/s; true bias up to"
          f" {1e3 * np.abs(run.b_true).max():.2f} mrad/s")
    assert np.abs(run.b_true).max() > 2e-3  # there is a bias worth learning
    assert end < 0.1 * np.abs(run.b_true).max()
    assert np.all(np.abs(err[-1]).ravel() < 4 * sd + 1e-4)
