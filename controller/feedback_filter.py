"""Low-pass on the feedback correction: q_fb = q_cmd + LP(q_hat - q_cmd).

The IK closes its loop on ``q_fb`` instead of the raw estimate ``q_hat``. The
command ``q_cmd`` passes without lag, so the feedforward along the reference
is untouched; only the estimate's *correction* of it is filtered. The slow part
of that correction (payload sag, tendon stretch, friction offsets) is what
feedback is for, and it passes. The fast part does not: with a tip payload the
robot swings at about 3 Hz, the IMU filters read the swing's acceleration as
tilt, and fed back raw that reading closes a loop through the accelerometers
that goes unstable (docs/control.md has the measurements).

The filter is two equal first-order stages (critically damped second order):
gain 1 / (1 + (f / f_c)^2) at frequency f, so about 0.09 at 3.2 Hz for
f_c = 1 Hz.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from hardware.errors import ConfigError

Array = NDArray[np.float64]


class CorrectionFilter:
    """q_cmd + LP(q_hat - q_cmd), with all buffers taken up front.

    Args:
        n: Length of q [-].
        cutoff_hz: Corner frequency f_c of each stage [Hz]; 0 passes q_hat raw.
        dt: Update period [s].
    """

    def __init__(self, n: int, cutoff_hz: float, dt: float) -> None:
        if not (math.isfinite(cutoff_hz) and cutoff_hz >= 0.0):
            raise ConfigError("controller", "feedback_cutoff_hz", cutoff_hz, "finite and >= 0 [Hz]")
        if not (math.isfinite(dt) and dt > 0.0):
            raise ConfigError("controller", "rate_hz", 1.0 / dt if dt else dt, "> 0 [Hz]")
        self.cutoff_hz = float(cutoff_hz)
        # exact discretisation of a first-order stage with time constant 1 / (2 pi f_c)
        self.gain = 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * dt) if cutoff_hz > 0 else 1.0
        self._d1 = np.zeros(n)
        self._d2 = np.zeros(n)
        self._tmp = np.zeros(n)
        self._out = np.zeros(n)

    @property
    def enabled(self) -> bool:
        """Whether the filter acts (cutoff > 0)."""
        return self.cutoff_hz > 0.0

    @property
    def correction(self) -> Array:
        """The filtered correction LP(q_hat - q_cmd) after the last update [rad]."""
        return self._d2

    def update(self, q_hat: Array, q_cmd: Array) -> Array:
        """Advance one period and return q_fb (a view, valid until the next call).

        Args:
            q_hat: The feedback estimator's bending vector [rad].
            q_cmd: The command the IK integrates [rad].

        Returns:
            q_cmd + LP(q_hat - q_cmd) [rad]; ``q_hat`` itself when disabled.
        """
        if not self.enabled:
            return q_hat
        a = self.gain
        tmp = self._tmp
        np.subtract(q_hat, q_cmd, out=tmp)
        tmp -= self._d1
        tmp *= a
        self._d1 += tmp
        np.subtract(self._d1, self._d2, out=tmp)
        tmp *= a
        self._d2 += tmp
        np.add(q_cmd, self._d2, out=self._out)
        return self._out
