"""The seed paper's multi-IMU shape estimate: theta/phi from adjacent disks.

Each section's end disk carries an IMU whose own filter gives its orientation
in that filter's world frame. A straight static pose calibrates, per IMU, the
mounting tilt (IMU to disk) and the filter's initial yaw (its world frame to
the robot base), so that every disk frame reads identity there. Afterwards

    R_i = G_i R_wi_imu(t) D_i          disk i in the base frame
    R_rel = R_{i-1}^T R_i              section i's rotation (R_0 = I)
    z = R_rel e_z,  theta = atan2(|z_xy|, z_z),  phi = atan2(z_y, z_x)

(atan2, not the paper's arccos, which loses the sign). Under PCC the section
rotation is exp([w]x) with w = (-u_y, u_x, 0), whose z axis is exactly
(sin theta cos phi, sin theta sin phi, cos theta), so u = theta (cos phi, sin phi).

The per-tick maths is one compiled CasADi function (generated C, cached).
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from estimation.compiled import FastFunction, compile_native
from hardware.errors import TdcrError

Array = NDArray[np.float64]


def _quat_to_rot_sx(q: ca.SX) -> ca.SX:
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        ca.horzcat(2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        ca.horzcat(2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def quat_to_rot(q: Array) -> Array:
    """Rotation matrix of a unit quaternion (w, x, y, z), body to world."""
    w, x, y, z = (float(v) for v in q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def tilt_between(a: Array, b: Array) -> Array:
    """Smallest rotation R with R a/|a| = b/|b| (no twist about the axis)."""
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1 + 1e-12:  # opposite: turn pi about any axis orthogonal to a
        axis = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1 + c)


def shape_expression(quats: ca.SX, g: ca.SX, d: ca.SX) -> ca.SX:
    """The bending vectors as a CasADi expression (the module docstring's maths).

    Args:
        quats: (4, n) IMU orientations (w, x, y, z), IMU to each filter's world.
        g: (3, 3n) the G_i side by side (filter world -> base).
        d: (3, 3n) the D_i side by side (disk -> IMU).

    Returns:
        q (2n,) [rad].
    """
    n = quats.shape[1]
    prev = ca.SX.eye(3)
    out = []
    for i in range(n):
        r_i = g[:, 3 * i : 3 * i + 3] @ _quat_to_rot_sx(quats[:, i]) @ d[:, 3 * i : 3 * i + 3]
        rel = prev.T @ r_i
        zx, zy, zz = rel[0, 2], rel[1, 2], rel[2, 2]
        rxy = ca.sqrt(zx * zx + zy * zy)
        theta = ca.atan2(rxy, zz)
        # u = theta * (zx, zy) / |z_xy|, with theta/|z_xy| -> 1 as the section straightens.
        scale = ca.if_else(rxy > 1e-9, theta / ca.fmax(rxy, 1e-9), 1.0)
        out += [scale * zx, scale * zy]
        prev = r_i
    return ca.vertcat(*out)


class MultiImuShape:
    """Bending vectors from the orientations of the section end-disk IMUs.

    Args:
        n_sections: Number of sections (one IMU on each end disk) [-].
        gravity_in_base: Gravity in the robot base frame [m/s^2].

    Attributes:
        q: Latest estimate (2n,) [rad].
        calibrated: Whether :meth:`calibrate` has run.
    """

    def __init__(self, n_sections: int, gravity_in_base: tuple[float, float, float]) -> None:
        self.n = n_sections
        self.up_base = -np.asarray(gravity_in_base, float) / np.linalg.norm(gravity_in_base)
        self.q = np.zeros(2 * n_sections)
        self.calibrated = False
        self.mount = np.tile(np.eye(3), (n_sections, 1, 1))  # D_i: disk -> IMU
        self.world_to_base = np.tile(np.eye(3), (n_sections, 1, 1))  # G_i
        # Compiled C (cached; CasADi's VM if no compiler): ~10 us a call in the VM.
        self._fast = FastFunction(compile_native(self._build(n_sections))[0])

    @staticmethod
    def _build(n: int) -> ca.Function:
        quats = ca.SX.sym("quats", 4, n)
        g = ca.SX.sym("G", 3, 3 * n)
        d = ca.SX.sym("D", 3, 3 * n)
        return ca.Function("multi_imu", [quats, g, d], [shape_expression(quats, g, d)])

    @property
    def calibration_buffers(self) -> tuple[Array, Array]:
        """The calibrated G and D as the compiled step reads them.

        Each is (3, 3n), column-major, flat (views, rewritten by :meth:`calibrate`).
        """
        return self._fast.args[1], self._fast.args[2]

    def calibrate(self, quats: Array, mean_acc: Array) -> None:
        """Calibrate from a straight static pose.

        Args:
            quats: (n, 4) each IMU filter's orientation (w, x, y, z), IMU to
                its world frame, at the end of the static window.
            mean_acc: (n, 3) mean accelerometer reading of each IMU over the
                window [m/s^2].

        Raises:
            TdcrError: If a reading is not finite or the accelerometer is near zero.
        """
        quats = np.asarray(quats, float).reshape(self.n, 4)
        mean_acc = np.asarray(mean_acc, float).reshape(self.n, 3)
        if not (np.all(np.isfinite(quats)) and np.all(np.isfinite(mean_acc))):
            raise TdcrError("multi-IMU calibration got NaN/inf orientations or accelerations")
        for i in range(self.n):
            na = float(np.linalg.norm(mean_acc[i]))
            if na < 1.0:
                raise TdcrError(
                    f"multi-IMU calibration: IMU {i} mean |acc| = {na:.3f} m/s^2; expected ~9.81"
                )
            # At the straight pose each disk frame is the base frame: the IMU's
            # measured up direction fixes its mounting tilt D_i (disk -> IMU) ...
            self.mount[i] = tilt_between(self.up_base, mean_acc[i])
            # ... and the filter's world frame to base follows, yaw included.
            c = quat_to_rot(quats[i])
            self.world_to_base[i] = (c @ self.mount[i]).T
        self._fast.args[1][:] = np.hstack(list(self.world_to_base)).ravel(order="F")
        self._fast.args[2][:] = np.hstack(list(self.mount)).ravel(order="F")
        self.calibrated = True

    def update(self, quats: Array) -> Array:
        """Streaming form: (n, 4) IMU orientations -> q (2n,) [rad] (a view; copy to keep)."""
        if not self.calibrated:
            raise TdcrError("multi-IMU estimate used before its straight-pose calibration")
        self._fast.args[0][:] = np.asarray(quats, float).ravel()  # (n,4) C = (4,n) F
        self._fast()
        self.q[:] = self._fast.res[0]
        return self.q

    def batch(self, quats: Array) -> Array:
        """Batch form: (N, n, 4) orientations -> (N, 2n) [rad]."""
        qs = np.asarray(quats, float)
        out = np.empty((qs.shape[0], 2 * self.n))
        for k in range(qs.shape[0]):
            out[k] = self.update(qs[k])
        return out


def theta_phi_deg(q: Array) -> list[tuple[float, float]]:
    """(theta, phi) per section in degrees, for display."""
    u = np.asarray(q, float).reshape(-1, 2)
    return [(math.degrees(math.hypot(x, y)), math.degrees(math.atan2(y, x))) for x, y in u]
