"""All shape estimators side by side, fed from the same sensor frames.

Every run (and every replay) compares them on identical data:

- ``tendon``: q = M^-1 alpha from the motor encoders (the conventional method);
- ``paper``: the seed paper's EKF per IMU (Algorithm 1 with its published
  constants; renormalised, with the covariance mapped through the
  normalisation), then theta/phi from adjacent disks;
- ``tdcr``: our single-IMU filter per IMU, then the same multi-IMU step;
- ``fused``: one PCC-constrained filter over all IMUs with gyro-bias states and
  a weak tendon prior (:mod:`estimation.fused`).

The bank calibrates every estimator from the straight static window at
start-up: the mean accelerometer reading per IMU and the filters' orientations
give the mounting tilts and initial yaws, and the mean gyro reading gives each
gyro's start-up offset, which is removed from every later sample fed to the
per-IMU filters (as IMU drivers do; the filters themselves are unchanged, and
the fused estimator takes it as its initial bias state).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from estimation.fused import FusedEstimator, frame_arrays
from estimation.imu_ekf import PaperEkf, TdcrFilter
from estimation.kinematics import Kinematics
from estimation.multi_imu import MultiImuShape
from estimation.tendon import TendonEstimator
from hardware.description import RobotDescription
from hardware.errors import TdcrError
from hardware.messages import SensorFrame

Array = NDArray[np.float64]

#: Estimator names, in report order.
ESTIMATORS = ("tendon", "paper", "tdcr", "fused")


class EstimatorBank:
    """The estimators of one run.

    Args:
        desc: Robot description.
        kin: Its kinematics (motor map, and the fused estimator's model).
        rate_hz: Control rate: one sensor frame per period [Hz].

    Attributes:
        q: Latest q (2n,) [rad] per estimator name (views, updated in place).
        calibrated: Whether the multi-IMU steps are calibrated.
        samples_rejected: IMU samples refused for NaN/inf or saturation [-].
        samples_used: IMU samples accepted [-].
        imu_frames_dropped: Samples the robot reported lost [-].
    """

    def __init__(self, desc: RobotDescription, kin: Kinematics, rate_hz: float) -> None:
        n = desc.n_imus
        self.n = n
        self.paper_filters = [PaperEkf() for _ in range(n)]
        self.tdcr_filters = [TdcrFilter() for _ in range(n)]
        self.paper_shape = MultiImuShape(n, desc.gravity_in_base)
        self.tdcr_shape = MultiImuShape(n, desc.gravity_in_base)
        self.tendon = TendonEstimator(kin.motor_matrix)
        self.fused = FusedEstimator(desc, kin)
        self._gyro = np.zeros((n, 3))
        self._acc = np.zeros((n, 3))
        self._valid = np.zeros(n, dtype=bool)
        self._gyro_sum = np.zeros((n, 3))
        self.gyro_offset = np.zeros((n, 3))
        self._g = np.zeros(3)
        self._quats_paper = np.zeros((n, 4))
        self._quats_tdcr = np.zeros((n, 4))
        self._last_t = np.full(n, np.nan)
        self._dt0 = 1.0 / rate_hz
        self._acc_sum = np.zeros((n, 3))
        self._acc_count = np.zeros(n)
        self.q: dict[str, Array] = {
            "tendon": self.tendon.q,
            "paper": self.paper_shape.q,
            "tdcr": self.tdcr_shape.q,
            "fused": self.fused.q,
        }
        self.calibrated = False
        self._alpha_last = np.zeros(desc.n_motors)
        self.samples_rejected = 0
        self.samples_used = 0
        self.imu_frames_dropped = 0

    def update(self, frame: SensorFrame, collect_calibration: bool = False) -> None:
        """Feed one sensor frame to every estimator.

        Args:
            frame: Samples since the previous frame.
            collect_calibration: Accumulate accelerometer readings for the
                straight-pose calibration (during the static window).
        """
        last = self._last_t
        for s in frame.imu:
            i = s.imu
            dt = s.t - last[i] if last[i] == last[i] else self._dt0
            if not dt > 0.0:
                dt = self._dt0
            g = self._g
            g[:] = s.gyro
            g -= self.gyro_offset[i]
            ok = self.tdcr_filters[i].update(g, s.acc, dt)
            self.paper_filters[i].update(g, s.acc, dt)
            if not ok:
                self.samples_rejected += 1
                continue
            last[i] = s.t
            self.samples_used += 1
            if collect_calibration:
                self._acc_sum[i] += s.acc
                self._gyro_sum[i] += s.gyro
                self._acc_count[i] += 1
        self.imu_frames_dropped += frame.dropped
        self.tendon.update(frame.motor_angles)
        self._alpha_last = frame.motor_angles
        if self.calibrated:
            self._shapes()
            frame_arrays(frame, self._gyro, self._acc, self._valid)
            self.fused.update(self._gyro, self._acc, self._valid, self._dt0, frame.motor_angles)

    def _shapes(self) -> None:
        qp, qt = self._quats_paper, self._quats_tdcr
        for i in range(self.n):
            qp[i] = self.paper_filters[i]._q
            qt[i] = self.tdcr_filters[i]._q
        self.paper_shape.update(qp)
        self.tdcr_shape.update(qt)

    def calibrate(self) -> None:
        """Calibrate the multi-IMU steps from the static window collected so far.

        Raises:
            TdcrError: If an IMU gave no valid sample in the window.
        """
        for i in range(self.n):
            if self._acc_count[i] == 0:
                raise TdcrError(f"IMU {i} gave no valid sample during the calibration window")
        mean_acc = self._acc_sum / self._acc_count[:, None]
        mean_gyro = self._gyro_sum / self._acc_count[:, None]
        for i in range(self.n):
            self._quats_paper[i] = self.paper_filters[i]._q
            self._quats_tdcr[i] = self.tdcr_filters[i]._q
        self.paper_shape.calibrate(self._quats_paper, mean_acc)
        self.tdcr_shape.calibrate(self._quats_tdcr, mean_acc)
        self.fused.calibrate(mean_acc, mean_gyro, self._alpha_last)
        self.gyro_offset[:] = mean_gyro
        self.calibrated = True
        self._shapes()
