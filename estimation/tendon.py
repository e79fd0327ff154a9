"""The conventional ("Conv") tendon-length estimator: q = M^-1 alpha.

It trusts the motor encoders and the PCC tendon map, so it is blind to tendon
stretch, friction, slack and payload sag: the baseline every IMU method beats.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from estimation.compiled import FastFunction, compile_native
from hardware.errors import TdcrError

Array = NDArray[np.float64]


class TendonEstimator:
    """q from measured motor angles through the (pseudo-)inverse motor map.

    Args:
        motor_matrix: M with alpha = M q (n_motors x 2n) [rad/rad].

    Attributes:
        q: Latest estimate (2n,) [rad].
        rejected: Motor readings refused for NaN/inf [-].
    """

    name = "tendon"

    def __init__(self, motor_matrix: Array) -> None:
        m = np.asarray(motor_matrix, float)
        if np.linalg.matrix_rank(m) < m.shape[1]:
            raise TdcrError(
                f"motor matrix {m.shape} has rank {np.linalg.matrix_rank(m)} < {m.shape[1]}:"
                " the motors cannot observe every bending vector"
            )
        self._pinv = np.linalg.pinv(m)
        self.q = np.zeros(m.shape[1])
        self.rejected = 0
        # q = M^+ alpha and a finiteness flag in one compiled call (numpy's
        # isfinite + dot on six entries cost several microseconds a tick).
        # M^+ is an input (bound once), so one compiled function serves every
        # robot of the same size.
        alpha = ca.SX.sym("alpha", m.shape[0])
        pinv = ca.SX.sym("pinv", m.shape[1], m.shape[0])
        q = pinv @ alpha
        # NaN compares false, so "finite" is "|a| < inf" on every entry.
        finite = ca.SX(1)
        for i in range(m.shape[0]):
            finite = ca.logic_and(finite, ca.fabs(alpha[i]) < math.inf)
        flag = ca.if_else(finite, 0.0, 1.0)
        self._fast = FastFunction(compile_native(
            ca.Function("tendon_estimate", [alpha, pinv], [ca.vertcat(q, flag)]))[0])
        self._alpha = self._fast.args[0]
        self._fast.args[1][:] = self._pinv.ravel(order="F")
        self._out = self._fast.res[0]
        self._nq = m.shape[1]

    def update(self, motor_angles: Array) -> Array:
        """Streaming form: one encoder reading [rad] -> q [rad] (a view; copy to keep)."""
        self._alpha[:] = motor_angles
        self._fast._eval()
        out = self._out
        if out[-1] != 0.0:
            self.rejected += 1
            return self.q
        self.q[:] = out[: self._nq]
        return self.q

    def batch(self, motor_angles: Array) -> Array:
        """Batch form: (N, n_motors) [rad] -> (N, 2n) [rad]; NaN rows give NaN."""
        return np.asarray(motor_angles, float) @ self._pinv.T
