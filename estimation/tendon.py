"""The conventional ("Conv") tendon-length estimator: q = M^-1 alpha.

It trusts the motor encoders and the PCC tendon map, so it is blind to tendon
stretch, friction, slack and payload sag: the baseline every IMU method beats.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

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

    def update(self, motor_angles: Array) -> Array:
        """Streaming form: one encoder reading [rad] -> q [rad] (a view; copy to keep)."""
        a = np.asarray(motor_angles, float)
        if not np.all(np.isfinite(a)):
            self.rejected += 1
            return self.q
        np.dot(self._pinv, a, out=self.q)
        return self.q

    def batch(self, motor_angles: Array) -> Array:
        """Batch form: (N, n_motors) [rad] -> (N, 2n) [rad]; NaN rows give NaN."""
        return np.asarray(motor_angles, float) @ self._pinv.T
