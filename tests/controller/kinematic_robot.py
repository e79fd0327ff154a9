"""A PCC-exact robot for fast loop tests: q = M^+ alpha, ideal IMUs, exact truth."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from estimation.kinematics import Kinematics
from hardware.description import RobotDescription
from hardware.interface import Robot
from hardware.messages import GroundTruth, ImuSample, MotorCommand, Pose, SensorFrame


def _wxyz(r):
    x, y, z, w = Rotation.from_matrix(r).as_quat()
    return (float(w), float(x), float(y), float(z))


class KinematicRobot(Robot):
    lockstep = True

    def __init__(self, desc: RobotDescription, rate_hz: float = 1000.0, mocap_hz: float = 240.0,
                 nan_every: int = 0):
        super().__init__(desc)
        self.kin = Kinematics(desc)
        self.pinv = np.linalg.pinv(self.kin.motor_matrix)
        self.dt = 1.0 / rate_hz
        self.mocap_dt = 1.0 / mocap_hz
        self.alpha = np.zeros(desc.n_motors)
        self.q = np.zeros(desc.n_q)
        self.q_prev = np.zeros(desc.n_q)
        self.p_hist = [self.kin.end_frames(self.q)[0]] * 3
        self.t = 0.0
        self.next_mocap = 0.0
        self.g = np.asarray(desc.gravity_in_base)
        self.nan_every = nan_every
        self.samples = 0
        self.writes = 0

    def connect(self):
        self.connected = True

    def read(self) -> SensorFrame:
        _, rots = self.kin.end_frames(self.q)
        jw = np.asarray(self.kin.f_jac_ends(self.q))
        qdot = (self.q - self.q_prev) / self.dt
        p0, p1, p2 = self.p_hist
        lin = (p2 - 2 * p1 + p0) / self.dt**2  # disk accelerations, base frame
        imu = []
        for i, r in enumerate(rots):
            w = r.T @ (jw[3 * i:3 * i + 3] @ qdot)
            a = r.T @ (lin[i] - self.g)
            self.samples += 1
            if self.nan_every and self.samples % self.nan_every == 0:
                a = np.array([np.nan, 0, 0])
            imu.append(ImuSample(i, self.t, tuple(w), tuple(a)))
        truth = ()
        if self.t >= self.next_mocap:
            self.next_mocap += self.mocap_dt
            p, r = self.kin.tip(self.q)
            truth = (GroundTruth(self.t, Pose(tuple(p), _wxyz(r)), ()),)
        return SensorFrame(self.t, tuple(imu), self.alpha.copy(), truth)

    def write(self, cmd: MotorCommand) -> MotorCommand:
        applied = self.clamp(cmd)
        self.writes += 1
        self.alpha = applied.angles.copy()
        self.q_prev = self.q
        self.q = self.pinv @ self.alpha
        self.p_hist = [self.p_hist[1], self.p_hist[2], self.kin.end_frames(self.q)[0]]
        self.t += self.dt
        return applied

    def close(self):
        self.connected = False
