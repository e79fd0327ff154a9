"""Timestamped messages between the robot and the stack, in SI units.

Times are seconds on the robot's clock (the sim clock, or the bridge's device
clock converted to seconds). Arrays are numpy float64.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


class ImuSample(NamedTuple):
    """One 6-axis IMU reading, in the IMU's own frame.

    Attributes:
        imu: IMU index, 0 at the most proximal section [-].
        t: Sample time [s].
        gyro: Angular rate (x, y, z) [rad/s].
        acc: Specific force (x, y, z), gravity included: (0, 0, 9.81) at rest
            upright [m/s^2].
    """

    imu: int
    t: float
    gyro: tuple[float, float, float]
    acc: tuple[float, float, float]


class Pose(NamedTuple):
    """A rigid pose in the robot base frame.

    Attributes:
        position: (x, y, z) [m].
        quat: Orientation as a unit quaternion (w, x, y, z), body to base.
    """

    position: tuple[float, float, float]
    quat: tuple[float, float, float, float]


@dataclass(frozen=True)
class GroundTruth:
    """Motion-capture (or simulator) truth. Estimators never read it.

    Attributes:
        t: Capture time [s].
        tip: Tip pose in the base frame.
        disks: Pose of every disk, base to tip, in the base frame.
    """

    t: float
    tip: Pose
    disks: tuple[Pose, ...]


@dataclass(frozen=True)
class SensorFrame:
    """Everything the robot reported since the previous read.

    Attributes:
        t: Time of the read [s].
        imu: All IMU samples since the previous read, in time order.
        motor_angles: Encoder angle of every motor [rad].
        truth: Ground-truth captures since the previous read (empty on
            hardware without motion capture).
        dropped: IMU samples known lost since the previous read [-].
    """

    t: float
    imu: tuple[ImuSample, ...]
    motor_angles: Array
    truth: tuple[GroundTruth, ...] = ()
    dropped: int = 0


@dataclass(frozen=True)
class MotorCommand:
    """Motor angle setpoints.

    Attributes:
        t: Time the command is meant for [s].
        angles: Setpoint of every motor, relative to its straight-pose zero [rad].
        clamped: Per motor, whether the robot clamped the request (only set on
            the command returned by ``Robot.write``).
    """

    t: float
    angles: Array
    clamped: tuple[bool, ...] = field(default=())

    @property
    def any_clamped(self) -> bool:
        """Whether any motor was clamped."""
        return any(self.clamped)
