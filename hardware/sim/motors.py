"""The tendon motors: position servos with limits, gear backlash and encoders.

Each motor is a position servo. Per step of length dt, with e = target - x:

    v_des = clip(K e, +-min(v_max, sqrt(2 a_max |e|)))    (can still stop in time)
    v    += clip(v_des - v, +-a_max dt)
    x    += v dt

so the shaft x never exceeds the velocity and acceleration limits. The spool
(output) angle follows the shaft through a gear backlash of width b (a play
element): ``spool = clip(spool, x - b/2, x + b/2)``. The encoder sits on the
shaft, before the backlash, and reads whole counts (``round(x / lsb) lsb``,
lsb = 2 pi / counts), as on a hobby servo, so the spool's lag in the play is
invisible to it.

The state is kept in Python lists: for a handful of motors a plain loop costs
about 2 us per step, several times less than the same maths as numpy calls
on tiny arrays.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from hardware.description import Motors

Array = NDArray[np.float64]


class MotorModel:
    """``n`` identical tendon motors.

    Args:
        n: Number of motors [-].
        limits: Velocity, acceleration, backlash and encoder figures (robot.toml).
        bandwidth: Position-loop gain K [1/s].
        dt: Step length [s].
        backlash: Whether the gear backlash is modelled.
        quantize: Whether the encoder rounds to whole counts.
    """

    def __init__(self, n: int, limits: Motors, bandwidth: float, dt: float,
                 backlash: bool = True, quantize: bool = True) -> None:
        self.n = n
        self.dt = dt
        self.v_max = limits.max_velocity
        self.a_max = limits.max_acceleration
        self.gain = bandwidth
        self.half_play = 0.5 * limits.backlash if backlash else 0.0
        self.lsb = 2.0 * math.pi / limits.encoder_counts if quantize else 0.0
        self._target = [0.0] * n
        self._x = [0.0] * n
        self._v = [0.0] * n
        self._spool = [0.0] * n

    def reset(self, angles: Sequence[float] | None = None) -> None:
        """Put every motor at rest at ``angles`` (default 0) [rad], spool centred."""
        a = [0.0] * self.n if angles is None else [float(x) for x in angles]
        self._target = list(a)
        self._x = list(a)
        self._spool = list(a)
        self._v = [0.0] * self.n

    def set_target(self, angles: Array) -> None:
        """Set the setpoint of every motor [rad]."""
        self._target = angles.tolist()

    @property
    def target(self) -> Array:
        """Setpoints [rad]."""
        return np.array(self._target)

    @property
    def shaft(self) -> Array:
        """Shaft angles x [rad]."""
        return np.array(self._x)

    @property
    def velocity(self) -> Array:
        """Shaft velocities [rad/s]."""
        return np.array(self._v)

    @property
    def spool(self) -> Array:
        """Spool (output) angles after the backlash [rad]."""
        return np.array(self._spool)

    def spool_list(self) -> list[float]:
        """Spool angles as the internal list (do not modify) [rad]."""
        return self._spool

    def at_rest(self, tol: float = 1e-9) -> bool:
        """Whether every shaft is at its target and still."""
        return all(abs(t - x) < tol and abs(v) < tol
                   for t, x, v in zip(self._target, self._x, self._v, strict=True))

    def step(self) -> None:
        """Advance every motor by ``dt`` toward its target."""
        k, vmax, amax, dt, hb = self.gain, self.v_max, self.a_max, self.dt, self.half_play
        adt = amax * dt
        two_a = 2.0 * amax
        tgt, x, v, sp = self._target, self._x, self._v, self._spool
        for i in range(self.n):
            e = tgt[i] - x[i]
            lim = math.sqrt(two_a * abs(e))
            if lim > vmax:
                lim = vmax
            vd = k * e
            if vd > lim:
                vd = lim
            elif vd < -lim:
                vd = -lim
            dv = vd - v[i]
            if dv > adt:
                dv = adt
            elif dv < -adt:
                dv = -adt
            vi = v[i] + dv
            v[i] = vi
            xi = x[i] + vi * dt
            x[i] = xi
            s = sp[i]
            if s < xi - hb:
                sp[i] = xi - hb
            elif s > xi + hb:
                sp[i] = xi + hb

    def encoder(self) -> Array:
        """Encoder angle of every shaft [rad] (a new array)."""
        x = np.array(self._x)
        if self.lsb > 0.0:
            np.rint(x / self.lsb, out=x)
            x *= self.lsb
        return x
