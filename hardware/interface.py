"""The robot interface every backend implements (sim, serial, virtual bridge).

Like lerobot's Robot: ``connect``, ``read``, ``write`` and ``close``, usable as a
context manager, where ``write`` returns the command actually applied.
"""

from __future__ import annotations

import abc
import math
from types import TracebackType

import numpy as np

from hardware.description import RobotDescription
from hardware.errors import TdcrError
from hardware.messages import MotorCommand, SensorFrame


class Robot(abc.ABC):
    """A tendon-driven continuum robot.

    On a simulated backend the plant runs in lockstep: each ``write`` advances
    it by one control period. On hardware time runs by itself.

    Args:
        desc: The robot description.
    """

    #: Whether the backend advances only when written to (simulation).
    lockstep: bool = False

    def __init__(self, desc: RobotDescription) -> None:
        self.desc = desc
        self.connected = False

    @abc.abstractmethod
    def connect(self) -> None:
        """Open the link (or build the plant) and bring the robot to its start state."""

    @abc.abstractmethod
    def read(self) -> SensorFrame:
        """Return everything measured since the previous read."""

    @abc.abstractmethod
    def write(self, cmd: MotorCommand) -> MotorCommand:
        """Send motor setpoints.

        Args:
            cmd: Requested setpoints [rad].

        Returns:
            The command actually applied, after clamping to the stroke limits,
            with ``clamped`` set per motor.

        Raises:
            TdcrError: If the command holds NaN or inf, or has the wrong size.
        """

    @abc.abstractmethod
    def close(self) -> None:
        """Hold the motors and release the link. Safe to call twice."""

    def hold(self) -> None:  # noqa: B027 - optional hook with a sane default
        """Hold the motors where they are (default: nothing beyond the device's own)."""

    def clamp(self, cmd: MotorCommand) -> MotorCommand:
        """Validate and clamp a command to the motor stroke (shared by backends).

        Args:
            cmd: Requested setpoints [rad].

        Returns:
            The clamped command with per-motor ``clamped`` flags.

        Raises:
            TdcrError: On NaN/inf or a wrong number of motors.
        """
        a = np.asarray(cmd.angles, dtype=float)
        if a.shape != (self.desc.n_motors,):
            raise TdcrError(
                f"motor command has shape {a.shape}; expected ({self.desc.n_motors},)"
            )
        if not np.all(np.isfinite(a)):
            bad = [i for i, x in enumerate(a) if not math.isfinite(x)]
            raise TdcrError(f"motor command holds NaN or inf for motors {bad}: {a.tolist()}")
        s = self.desc.motors.stroke
        c = np.clip(a, -s, s)
        return MotorCommand(cmd.t, c, tuple(bool(x) for x in (c != a)))

    def __enter__(self) -> Robot:
        self.connect()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
