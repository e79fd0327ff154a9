"""``fused``: one PCC-constrained EKF over the whole robot and all its IMUs.

The seed paper runs one orientation filter per IMU and differences adjacent
orientations; each filter's yaw drifts with its gyro bias and nothing ties the
IMUs together. Here a single extended Kalman filter estimates

    x = (q (2n), q_dot (2n), q_ddot (2n), b (3n), eps (3n))

with q the PCC bending vectors, b_i the gyro bias of IMU i (IMU frame) and
eps_i a small correction of its mounting, so every measurement passes through
the no-torsion PCC kinematics: a yaw drift that would twist a section is
simply not in the model.

Process model: constant acceleration driven by white jerk of density
``sigma_jerk`` per q entry (its exact discretisation), biases and mounting
corrections random walks of density ``sigma_bias_walk``, ``sigma_mount_walk``::

    q' = q + dt q_dot + dt^2/2 q_ddot,   q_dot' = q_dot + dt q_ddot,   b' = b,  eps' = eps

Measurements of IMU i on end disk i (C_i = D_i E(eps_i) the disk -> IMU
mounting, D_i the calibrated tilt, R_i(q) the disk's rotation, p_i(q) its
position, both in the base, f0_i the calibration window's mean reading)::

    gyro_i = C_i R_i^T J_i(q) q_dot + b_i             sigma_gyro (+ gyro_scale_noise |gyro_i|)
    acc_i  = C_i R_i^T (a_i(q, q_dot, q_ddot) - g_base) + f0_i + C_i g_base  sigma_acc, robust

with a_i = d^2 p_i / dt^2 the disk's acceleration (see
:func:`measurement_model`). The mounting correction matters on the plant: a
static window cannot see an IMU's yaw about its disk normal, and it takes the
accelerometer's offset for tilt; about 1 deg of each turns into 10-20 mrad of
q error once the disks tilt (measured on ``track_circle``: tip RMSE 3.6 mm
without eps, 0.7-0.9 mm with it). The motion makes them observable: the gyros
tie the change of each disk's orientation to q_dot. Held still, a bend and a
mounting tilt look alike to the accelerometers.

Accelerometer samples disturbed by what the model leaves out (knocks,
vibration, the IMU's lever arm) are down-weighted: the block's noise is scaled
by max(1, d / huber_k), d its Mahalanobis distance (a Huber weight), times
1 + ((|acc| - |acc_pred|) / sigma_acc_norm)^2, a tilt-independent check that
works while P is still large.

The tendon model q = M^+ (alpha - alpha_0) is a weak prior on q, one entry per
update in turn (``sigma_tendon_prior`` = 0.3 rad per update at 1 kHz, a few
thousand times weaker than the accelerometers wherever they see q). It is the
only absolute information in the directions the IMUs cannot see: the
azimuth of the whole robot about the vertical (with the mounting yaws
estimated, rotating every bend and every yaw together changes no reading),
and bending about the vertical axis of a horizontal disk. Held still, where a
bend and a mounting tilt look alike, it also takes part of the weight of the
accelerometers. That is a weakness of the eps states: on synthetic data a
0.2 rad error of the tendon model moves the estimate by about 13 % of it
(static) to 31 % (moving), against 0.1 % without eps (``test_fused``, marked
xfail). ``yaw_anchor = 1`` takes IMU 0's mounting yaw as known, which fixes
the azimuth without the prior: the moving pull drops to 0.5 %, the static one
to 10 %. It is off by default because the plant's IMU 0 is mounted 1.2 deg off
in yaw: anchored, the circle's tip RMSE goes 0.73 -> 1.34 mm. Use it where the
IMUs are keyed to their disks. On the plant's payload sweep the 480 g stage
reads 8.4 mm (anchored 9.2 mm, without eps 7.2 mm, a 100x weaker prior 8.6 mm:
the growth with load is not the prior's pull).

Every field of :class:`FusedParams` can be set per experiment in its
``[estimators.fused]`` table (or ``--set estimators.fused.KEY=VALUE``).

Start-up (:meth:`FusedEstimator.calibrate`): a straight static window gives
each mounting tilt D_i, the readings f0_i, the initial biases (mean gyro) and
alpha_0; eps starts at 0 with ``sigma_mount0``.

The defaults are tuned for tip accuracy and are overconfident on the plant
(NEES about 300 for q's 6 dof, ``test_fused_sim``); sigma_acc = 1.0,
sigma_gyro = 0.03, sigma_bias_walk = 1e-4 make the covariance consistent there.

One update (predict; the gyro, then the accelerometer block of every usable
IMU; the prior; each a symmetric block update of the upper triangle of P,
linearised at the prediction, so the sequence equals one batched update) is a
single CasADi function, compiled to C and cached on disk, called through
:class:`~estimation.compiled.FastFunction`. Samples flagged invalid, or with a
NaN/inf or saturated component, are skipped inside it and counted; if no IMU
sample is usable the state is left unchanged and the tick's dt is carried into
the next update.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import shutil
import subprocess
import tempfile
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, ClassVar

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimation.compiled import FastFunction
from estimation.compiled import cache_dir as compiled_cache_dir
from estimation.kinematics import Kinematics
from estimation.multi_imu import tilt_between
from hardware.description import RobotDescription
from hardware.errors import ConfigError, DataError, SolverError, TdcrError
from hardware.messages import SensorFrame
from hardware.schema import Table

Array = NDArray[np.float64]


@dataclass(frozen=True)
class FusedParams:
    """Noise model and robust-weighting settings of the fused estimator.

    Defaults suit the ICM-42688-P model of the simulated plant at 1 kHz: the
    datasheet's white noise (1.5e-3 rad/s, 0.022 m/s^2 per sample) inflated
    for what the model leaves out (scale and cross-axis errors, torsion, the
    IMU's lever arm, mounting-calibration error). They are not tuned on the
    plant yet.

    Attributes:
        sigma_gyro: Gyro noise per sample [rad/s].
        gyro_scale_noise: Gyro noise proportional to the measured rate, for
            scale and cross-axis errors (0.5 % and 1.25 % on the ICM-42688-P):
            sigma^2 = sigma_gyro^2 + (gyro_scale_noise |omega|)^2 [-].
        sigma_acc: Accelerometer noise per sample, model error included [m/s^2].
        sigma_jerk: White-jerk density of the constant-acceleration model,
            per q entry [rad/s^3/sqrt(Hz)].
        sigma_bias_walk: Gyro bias random-walk density [rad/s/sqrt(s)].
        sigma_tendon_prior: Standard deviation of the tendon prior on each q
            entry per update [rad] (applied one entry per update in turn, with
            the variance scaled to give the same information).
        huber_k: Mahalanobis distance of an accelerometer block beyond which
            its noise is inflated by d / k [-] (3.37 = chi-square(3) 99 %).
        sigma_acc_norm: Scale of the specific-force-norm inflation [m/s^2].
        sigma_q0: Initial standard deviation of q after calibration [rad].
        sigma_qdot0: Initial standard deviation of q_dot [rad/s].
        sigma_qddot0: Initial standard deviation of q_ddot [rad/s^2].
        sigma_bias0: Initial standard deviation of each bias axis [rad/s].
        sigma_mount0: Initial standard deviation of each axis of each IMU's
            mounting correction eps_i [rad] (about 1 deg mountings and 20 mg
            accelerometer offsets: 0.03).
        sigma_mount_walk: Random-walk density of the mounting corrections
            [rad/sqrt(s)].
        sigma_mount_yaw0: Initial standard deviation of the yaw (about the
            disk normal) of each mounting correction [rad].
        yaw_anchor: 1 to take IMU 0's mounting yaw as known (its correction
            starts at 0 with variance 0), 0 to estimate it like the others.
            With every yaw free, turning all bends and all yaws together about
            the vertical changes no reading, and only the tendon prior fixes
            the robot's azimuth [-].
        gyro_saturation: Gyro full scale; a component at or beyond it is
            rejected [rad/s].
        acc_saturation: Accelerometer full scale, likewise [m/s^2].
    """

    sigma_gyro: float = 3.0e-3
    gyro_scale_noise: float = 0.01
    sigma_acc: float = 0.1
    sigma_jerk: float = 20.0
    sigma_bias_walk: float = 2.0e-5
    sigma_tendon_prior: float = 0.3
    huber_k: float = 3.37
    sigma_acc_norm: float = 0.3
    sigma_q0: float = 2.0e-3
    sigma_qdot0: float = 0.01
    sigma_qddot0: float = 0.1
    sigma_bias0: float = 2.0e-3
    sigma_mount0: float = 0.03
    sigma_mount_walk: float = 1.0e-6
    sigma_mount_yaw0: float = 0.03
    yaw_anchor: float = 0.0
    gyro_saturation: float = 34.9
    acc_saturation: float = 156.9

    _LIMITS: ClassVar[dict[str, tuple[float, float]]] = {
        "sigma_gyro": (1e-9, 10.0),
        "gyro_scale_noise": (0.0, 1.0),
        "sigma_acc": (1e-9, 100.0),
        "sigma_jerk": (1e-9, 1e6),
        "sigma_qddot0": (1e-9, 1e4),
        "sigma_bias_walk": (0.0, 1.0),
        "sigma_tendon_prior": (1e-6, 1e6),
        "huber_k": (0.5, 1e6),
        "sigma_acc_norm": (1e-6, 1e6),
        "sigma_q0": (1e-9, 10.0),
        "sigma_qdot0": (1e-9, 100.0),
        "sigma_bias0": (1e-12, 10.0),
        "sigma_mount0": (1e-9, 1.0),
        "sigma_mount_walk": (0.0, 1.0),
        "sigma_mount_yaw0": (0.0, 1.0),
        "yaw_anchor": (0.0, 1.0),
        "gyro_saturation": (1e-3, math.inf),
        "acc_saturation": (1e-3, math.inf),
    }

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            lo, hi = self._LIMITS[f.name]
            if not (isinstance(v, (int, float)) and lo <= v <= hi) or isinstance(v, bool):
                raise ConfigError("FusedParams", f.name, v, f"a number in [{lo:g}, {hi:g}]")

    @classmethod
    def from_table(cls, table: Table) -> FusedParams:
        """Read the parameters from a TOML table (missing keys keep defaults).

        Args:
            table: e.g. an experiment's ``[estimators.fused]`` table.

        Returns:
            The parameters.

        Raises:
            ConfigError: Naming file, key, value and range for a bad or unknown key.
        """
        d = cls()
        vals = {}
        for f in fields(cls):
            lo, hi = cls._LIMITS[f.name]
            vals[f.name] = table.number(f.name, getattr(d, f.name), lo=lo, hi=hi)
        table.finish()
        return cls(**vals)


# --------------------------------------------------------------------------- graph helpers


def _triu_index(nx: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Row and column of each stored upper-triangle entry of P (row-major)."""
    return np.triu_indices(nx)


def _inv_sym(s: list[list[Any]]) -> list[list[Any]]:
    """Closed-form inverse of a symmetric 1x1, 2x2 or 3x3 SX matrix (lists)."""
    m = len(s)
    if m == 1:
        return [[1.0 / s[0][0]]]
    if m == 2:
        a, b, d = s[0][0], s[0][1], s[1][1]
        det = a * d - b * b
        return [[d / det, -b / det], [-b / det, a / det]]
    a, b, c = s[0][0], s[0][1], s[0][2]
    d, e, f = s[1][1], s[1][2], s[2][2]
    c00 = d * f - e * e
    c01 = c * e - b * f
    c02 = b * e - c * d
    inv_det = 1.0 / (a * c00 + b * c01 + c * c02)
    c11 = a * f - c * c
    c12 = b * c - a * e
    c22 = a * d - b * b
    return [
        [c00 * inv_det, c01 * inv_det, c02 * inv_det],
        [c01 * inv_det, c11 * inv_det, c12 * inv_det],
        [c02 * inv_det, c12 * inv_det, c22 * inv_det],
    ]


class _Ekf:
    """Symbolic EKF state being built: x as a list, P as a symmetric list of lists."""

    def __init__(self, x: list[Any], p: list[list[Any]], x_lin: list[Any]) -> None:
        self.x = x
        self.p = p
        self.x_lin = x_lin

    def block_update(
        self,
        rows: list[dict[int, Any]],
        resid_lin: list[Any],
        r_diag: list[Any],
        gate: Any,
        robust: tuple[Any, Any] | None = None,
    ) -> Any:
        """One block update (1 to 3 rows), linearised at ``x_lin``.

        Args:
            rows: Per row, the Jacobian's nonzeros {column: SX}.
            resid_lin: z - h(x_lin) per row.
            r_diag: Measurement variance per row.
            gate: 1 to apply, 0 to skip (SX).
            robust: (huber_k, extra inflation SX) to enable robust weighting.

        Returns:
            The noise inflation applied (1 without robust weighting).
        """
        x, p, nx = self.x, self.p, len(self.x)
        m = len(rows)
        # Innovation at the current iterate, first order about x_lin (so the
        # sequence of blocks equals one batched update).
        e = [
            resid_lin[r] - sum(h * (x[k] - self.x_lin[k]) for k, h in rows[r].items())
            for r in range(m)
        ]
        ph = [[sum(p[i][k] * h for k, h in rows[r].items()) for i in range(nx)] for r in range(m)]
        s0 = [[sum(h * ph[c][k] for k, h in rows[r].items()) for c in range(m)] for r in range(m)]
        infl: Any = 1.0
        if robust is not None:
            k_h, extra = robust
            s_nom = [[s0[r][c] + (r_diag[r] if r == c else 0.0) for c in range(m)]
                     for r in range(m)]
            si = _inv_sym(s_nom)
            d2 = sum(e[r] * si[r][c] * e[c] for r in range(m) for c in range(m))
            huber = ca.if_else(d2 > k_h * k_h, ca.sqrt(ca.fmax(d2, 0.0)) / k_h, 1.0)
            infl = huber * extra
        s = [[s0[r][c] + (infl * r_diag[r] if r == c else 0.0) for c in range(m)]
             for r in range(m)]
        si = _inv_sym(s)
        si = [[gate * v for v in row] for row in si]
        gain = [[sum(ph[c][i] * si[c][r] for c in range(m)) for r in range(m)] for i in range(nx)]
        for i in range(nx):
            x[i] = x[i] + sum(gain[i][r] * e[r] for r in range(m))
        for i in range(nx):
            for j in range(i, nx):
                v = p[i][j] - sum(gain[i][r] * ph[r][j] for r in range(m))
                p[i][j] = v
                p[j][i] = v
        return infl


_SMALL = 1e-6  # theta^2 below which Taylor series are used [rad^2]


def _arc_coeffs(t2: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
    """(1 - cos t)/t^2, sin(t)/t and (1 - sin(t)/t)/t^2 of t2 = t^2, smooth through 0."""
    t = ca.sqrt(ca.fmax(t2, _SMALL))
    small = t2 < _SMALL
    c = ca.if_else(small, 0.5 - t2 / 24.0 + t2**2 / 720.0, (1.0 - ca.cos(t)) / ca.fmax(t2, _SMALL))
    s = ca.if_else(small, 1.0 - t2 / 6.0 + t2**2 / 120.0, ca.sin(t) / t)
    e = ca.if_else(small, 1.0 / 6.0 - t2 / 120.0 + t2**2 / 5040.0, (1.0 - s) / ca.fmax(t2, _SMALL))
    return c, s, e


def _skew(w: ca.SX) -> ca.SX:
    return ca.vertcat(
        ca.horzcat(0, -w[2], w[1]), ca.horzcat(w[2], 0, -w[0]), ca.horzcat(-w[1], w[0], 0)
    )


def measurement_model(kin: Kinematics) -> ca.Function:
    """The IMU measurement model and its exact Jacobian.

    Built recursively from base to tip (a quarter of the operations of going
    through R_i(q) and J_i(q) of :class:`Kinematics`, identical values). With
    R_j = exp([w_j]x), w_j = (-u_jy, u_jx, 0), section j's rotation, each end
    disk's body angular velocity and the up direction in its frame are

        omega_j = R_j^T omega_{j-1} + J_r(w_j) w_j_dot,   gamma_j = R_j^T gamma_{j-1}

    with J_r(w) = I - c [w]x + e [w]x^2 the right Jacobian of the exponential
    map, omega_0 = 0 and gamma_0 = -g_base. The disk's acceleration in the
    base frame, a_i = d/dq (J_p q_dot) q_dot + J_p q_ddot (forward-mode
    derivatives of its position p_i(q)), adds R_i^T a_i to the specific
    force. H holds that term's derivatives in q_dot, q_ddot and eps but not
    in q: they are |a_i| / g (about 1 %) of the gravity term's, and would
    double the cost. The IMU's offset from the disk centre is ignored.

    The mounting of IMU i is C_i = D_i E(eps_i), D_i the calibrated tilt and
    E(eps) = I + [eps]x + [eps]x^2 / 2 a small correction estimated online:
    its yaw about the disk normal (which a static window cannot see) and the
    tilt that the accelerometer bias made the calibration take. The
    accelerometer model keeps the calibration window's reading f0_i exactly
    (the bias that the correction moves out of the tilt)::

        gyro_i = C_i omega_i + b_i,   acc_i = C_i (gamma_i g + R_i^T a_i) + f0_i - C_i gamma_0 g

    Args:
        kin: The kinematics.

    Returns:
        ``h(x (12n), D (3 x 3n), f0 (3 x n), g_base (3)) -> (h (6n), H (6n x 12n))``
        with, per IMU i, rows 6i..6i+2 the gyro [rad/s] and 6i+3..6i+5 the
        accelerometer (specific force) [m/s^2], both in the IMU frame.
    """
    desc = kin.desc
    n = desc.n_sections
    nq = 2 * n
    x = ca.SX.sym("x", 12 * n)
    mount = ca.SX.sym("D", 3, 3 * n)
    f0 = ca.SX.sym("f0", 3, n)
    g_base = ca.SX.sym("g", 3)
    q, qd, qdd = x[:nq], x[nq : 2 * nq], x[2 * nq : 3 * nq]
    b, eps = x[3 * nq : 3 * nq + 3 * n], x[3 * nq + 3 * n :]
    omega = ca.SX.zeros(3)
    gamma0: Any = -g_base
    gamma = gamma0
    rot = ca.SX.eye(3)
    pos = ca.SX.zeros(3)
    h_static, h_motion = [], []
    for i, sec in enumerate(desc.sections):
        ux, uy = q[2 * i], q[2 * i + 1]
        k = _skew(ca.vertcat(-uy, ux, 0))
        k2 = k @ k
        c, s, e = _arc_coeffs(ux * ux + uy * uy)
        r_rel = ca.SX.eye(3) + s * k + c * k2
        omega = r_rel.T @ omega + (ca.SX.eye(3) - c * k + e * k2) @ ca.vertcat(
            -qd[2 * i + 1], qd[2 * i], 0)
        gamma = r_rel.T @ gamma
        pos = pos + rot @ (sec.length * ca.vertcat(c * ux, c * uy, s))
        rot = rot @ r_rel
        vel = ca.jtimes(pos, q, qd)
        acc = ca.jtimes(vel, q, qd) + ca.jtimes(pos, q, qdd)
        ke = _skew(eps[3 * i : 3 * i + 3])
        c_i = mount[:, 3 * i : 3 * i + 3] @ (ca.SX.eye(3) + ke + 0.5 * (ke @ ke))
        h_static += [c_i @ omega + b[3 * i : 3 * i + 3], c_i @ (gamma - gamma0) + f0[:, i]]
        h_motion += [ca.SX.zeros(3), c_i @ (rot.T @ acc)]
    hs = ca.vertcat(*h_static)
    hm = ca.vertcat(*h_motion)
    jac = ca.jacobian(hs, x) + ca.horzcat(ca.SX(6 * n, nq), ca.jacobian(hm, x[nq:]))
    return ca.Function("fused_h", [x, mount, f0, g_base], [hs + hm, jac],
                       ["x", "D", "f0", "g"], ["h", "H"], {"cse": True})


def _sym_p(p_vec: ca.SX, nx: int) -> list[list[Any]]:
    """Symmetric list of lists from the stored upper triangle of P."""
    iu, ju = _triu_index(nx)
    p: list[list[Any]] = [[None] * nx for _ in range(nx)]
    for k, (i, j) in enumerate(zip(iu, ju, strict=True)):
        p[i][j] = p[j][i] = p_vec[k]
    return p


def _triu_of(p: list[list[Any]]) -> ca.SX:
    iu, ju = _triu_index(len(p))
    return ca.vertcat(*[p[i][j] for i, j in zip(iu, ju, strict=True)])


#: Order of the runtime parameter vector of the compiled update.
_THETA = ("sigma_gyro", "sigma_acc", "sigma_jerk", "sigma_bias_walk", "sigma_tendon_prior",
          "huber_k", "sigma_acc_norm", "gyro_saturation", "acc_saturation", "sigma_mount_walk",
          "gyro_scale_noise")


def _predict_fn(nq: int, nx: int) -> ca.Function:
    """Constant-acceleration prediction.

    (x, P, dt, sigma_jerk, sigma_bias_walk, sigma_mount_walk) -> (x', P').
    """
    x = ca.SX.sym("x", nx)
    p_vec = ca.SX.sym("P", nx * (nx + 1) // 2)
    dt = ca.SX.sym("dt")
    s_jerk = ca.SX.sym("sigma_jerk")
    s_walk = ca.SX.sym("sigma_bias_walk")
    s_mount = ca.SX.sym("sigma_mount_walk")
    p = _sym_p(p_vec, nx)
    # F = exp(dt A) for the chain q <- q_dot <- q_ddot, biases and mountings constant.
    f_rows: list[dict[int, Any]] = []
    for i in range(nx):
        if i < nq:
            f_rows.append({i: 1.0, i + nq: dt, i + 2 * nq: 0.5 * dt * dt})
        elif i < 2 * nq:
            f_rows.append({i: 1.0, i + nq: dt})
        else:
            f_rows.append({i: 1.0})
    fp = [[sum(f * p[k][j] for k, f in f_rows[i].items()) for j in range(nx)]
          for i in range(nx)]
    pp: list[list[Any]] = [[None] * nx for _ in range(nx)]
    for i in range(nx):
        for j in range(i, nx):
            pp[i][j] = pp[j][i] = sum(f * fp[i][k] for k, f in f_rows[j].items())
    # White jerk per q entry (the exact discretisation); random walks.
    qj = s_jerk**2
    blk = [[dt**5 / 20.0, dt**4 / 8.0, dt**3 / 6.0],
           [dt**4 / 8.0, dt**3 / 3.0, dt**2 / 2.0],
           [dt**3 / 6.0, dt**2 / 2.0, dt]]
    for i in range(nq):
        for a in range(3):
            for c in range(a, 3):
                ia, ic = i + a * nq, i + c * nq
                pp[ia][ic] = pp[ic][ia] = pp[ia][ic] + qj * blk[a][c]
    n_b = 3 * nq // 2
    for i in range(3 * nq, nx):
        pp[i][i] = pp[i][i] + (s_walk if i < 3 * nq + n_b else s_mount) ** 2 * dt
    x_pred = [sum(f * x[k] for k, f in f_rows[i].items()) for i in range(nx)]
    return ca.Function("fused_predict", [x, p_vec, dt, s_jerk, s_walk, s_mount],
                       [ca.vertcat(*x_pred), _triu_of(pp)], {"cse": True})


def _shared_block_fn(name: str, nx: int, count: int) -> ca.Function:
    """One IMU block update on dense Jacobian rows, shared by every IMU.

    (x, P, x_lin, h_blk, H_blk, z, ok, sigma, huber_k, sigma_norm) -> (x', P', inflation)

    The same function serves every IMU (its rows are an input), so the
    generated C holds it once: per-IMU specialised copies made the update about
    1 MB of code, which the plant step evicted from the caches between ticks.
    """
    x = ca.SX.sym("x", nx)
    p_vec = ca.SX.sym("P", nx * (nx + 1) // 2)
    x_lin = ca.SX.sym("x_lin", nx)
    h = ca.SX.sym("h", count)
    jac = ca.SX.sym("H", count, nx)
    z = ca.SX.sym("z", count)
    ok = ca.SX.sym("ok")
    sigma = ca.SX.sym("sigma")
    k_h = ca.SX.sym("huber_k")
    s_norm = ca.SX.sym("sigma_norm")
    ekf = _Ekf(list(x.nz), _sym_p(p_vec, nx), list(x_lin.nz))
    resid = [z[k] - h[k] for k in range(count)]
    # Specific-force norm against the predicted one: independent of tilt, so
    # it flags unmodelled accelerations even while P is still large (callers
    # pass huber_k = sigma_norm = 1e30 for unit weighting).
    dev = ca.norm_2(z) - ca.norm_2(h)
    rob = (k_h, 1.0 + (dev / s_norm) ** 2)
    rows = [{k: jac[r, k] for k in range(nx)} for r in range(count)]
    infl = ekf.block_update(rows, resid, [sigma**2] * count, ok, rob)
    return ca.Function(name, [x, p_vec, x_lin, h, jac, z, ok, sigma, k_h, s_norm],
                       [ca.vertcat(*ekf.x), _triu_of(ekf.p), infl], {"cse": True})


def _prior_fn(nq: int, nx: int) -> ca.Function:
    """Tendon prior on entry k of q: (x, P, q_tendon, k, ok, sigma) -> (x', P').

    One entry per update, in turn, with variance ``sigma^2 / nq``: the same
    information per unit time as all nq rows every update, for 1/nq the cost.
    """
    x = ca.SX.sym("x", nx)
    p_vec = ca.SX.sym("P", nx * (nx + 1) // 2)
    q_t = ca.SX.sym("q_tendon", nq)
    k_sel = ca.SX.sym("k")
    ok = ca.SX.sym("ok")
    sigma = ca.SX.sym("sigma")
    p = _sym_p(p_vec, nx)
    sel = [k_sel == j for j in range(nq)]
    # h = e_k: P h = column k of P, innovation q_tendon[k] - q[k] (h is linear).
    ph = [sum(sel[j] * p[i][j] for j in range(nq)) for i in range(nx)]
    e = sum(sel[j] * (q_t[j] - x[j]) for j in range(nq))
    gain_scale = ok / (sum(sel[j] * ph[j] for j in range(nq)) + sigma**2 / nq)
    gain = [gain_scale * v for v in ph]
    x_new = [x[i] + gain[i] * e for i in range(nx)]
    p_new = [[p[i][j] - gain[i] * ph[j] if j >= i else None for j in range(nx)]
             for i in range(nx)]
    return ca.Function("fused_prior", [x, p_vec, q_t, k_sel, ok, sigma],
                       [ca.vertcat(*x_new), _triu_of(p_new)], {"cse": True})


def _inputs_fn(desc: RobotDescription, motor_pinv: Array) -> ca.Function:
    """Sample screening.

    (y, valid, alpha, alpha0, gyro_sat, acc_sat) -> (y clean, ok, q_tendon,
    alpha ok, used count, rejected count)
    """
    n = desc.n_sections
    y = ca.SX.sym("y", 6, n)
    valid = ca.SX.sym("valid", n)
    alpha = ca.SX.sym("alpha", desc.n_motors)
    alpha0 = ca.SX.sym("alpha0", desc.n_motors)
    g_sat = ca.SX.sym("gyro_saturation")
    a_sat = ca.SX.sym("acc_saturation")
    # Usable: flagged valid, finite and within full scale (NaN compares
    # false); unusable samples are zeroed so no NaN enters the update.
    ok = []
    clean = []
    for i in range(n):
        good: Any = valid[i] > 0.5
        for k in range(6):
            good = ca.logic_and(good, ca.fabs(y[k, i]) < (g_sat if k < 3 else a_sat))
        ok.append(good)
        clean += [ca.if_else(good, y[k, i], 0.0) for k in range(6)]
    a_ok: Any = ca.SX(1)
    for k in range(desc.n_motors):
        a_ok = ca.logic_and(a_ok, ca.fabs(alpha[k]) < math.inf)
    a_clean = ca.vertcat(*[ca.if_else(a_ok, alpha[k] - alpha0[k], 0.0)
                           for k in range(desc.n_motors)])
    n_used = sum(ok)
    n_rej = sum(ca.if_else(valid[i] > 0.5, 1.0 - ok[i], 0.0) for i in range(n))
    return ca.Function("fused_inputs", [y, valid, alpha, alpha0, g_sat, a_sat],
                       [ca.vertcat(*clean), ca.vertcat(*ok), ca.DM(motor_pinv) @ a_clean, a_ok,
                        n_used, n_rej])


def build_step(kin: Kinematics) -> ca.Function:
    """The whole EKF update as one CasADi function.

    It is composed of small SX functions (screening, prediction, the
    measurement model, one block update per sensor, the prior), which keeps the
    generated C quick to compile. The noise model and gravity are runtime
    inputs, so one compiled function serves every :class:`FusedParams` and
    mounting of a robot.

    Args:
        kin: The kinematics.

    Returns:
        ``step(x, P_triu, y, valid, dt, alpha, D, alpha0, k_prior, theta, g, f0) ->
        (x', P_triu', diag)`` with y (6 x n) each IMU's (gyro [rad/s], acc
        [m/s^2]), valid (n) the caller's flags, dt [s], alpha and alpha0 the
        motor angles and their straight-pose values [rad], D the mountings
        (3 x 3n), k_prior the q entry the prior updates, theta the parameters
        in the order of ``_THETA``, g gravity in the base frame [m/s^2], f0
        (3 x n) each IMU's mean specific force in the calibration window. diag
        holds (rejected samples, used samples, alpha usable, accelerometer
        noise inflation per IMU).
    """
    desc = kin.desc
    n = desc.n_sections
    nq, nx = 2 * n, 12 * n
    ntri = nx * (nx + 1) // 2
    x_in = ca.MX.sym("x", nx)
    p_in = ca.MX.sym("P", ntri)
    y_in = ca.MX.sym("y", 6, n)
    valid = ca.MX.sym("valid", n)
    dt = ca.MX.sym("dt")
    alpha = ca.MX.sym("alpha", desc.n_motors)
    mount = ca.MX.sym("D", 3, 3 * n)
    alpha0 = ca.MX.sym("alpha0", desc.n_motors)
    k_prior = ca.MX.sym("k_prior")
    theta = ca.MX.sym("theta", len(_THETA))
    g_base = ca.MX.sym("g", 3)
    f0 = ca.MX.sym("f0", 3, n)
    th = {name: theta[i] for i, name in enumerate(_THETA)}

    screen = _inputs_fn(desc, np.asarray(np.linalg.pinv(kin.motor_matrix), float))
    y, ok, q_t, a_ok, n_used, n_rej = screen(y_in, valid, alpha, alpha0, th["gyro_saturation"],
                                            th["acc_saturation"])
    x_pred, p_pred = _predict_fn(nq, nx)(x_in, p_in, dt, th["sigma_jerk"],
                                         th["sigma_bias_walk"], th["sigma_mount_walk"])
    model = measurement_model(kin)
    h, jac = model(x_pred, mount, f0, g_base)
    x, p = x_pred, p_pred
    # one robust block serves the gyros too: with huber_k and sigma_norm at 1e30
    # their weighting is exactly 1, and the C holds a single copy
    block = _shared_block_fn("fused_block", nx, 3)
    for i in range(n):
        y_g = y[6 * i : 6 * i + 3]
        # scale and cross-axis errors grow with the rate: without this term a
        # push's rate burst, which the PCC model cannot follow exactly, drove the
        # mounting and bias states (push_disturbance: 21 mm after push 4, now 10)
        s_g = ca.sqrt(th["sigma_gyro"] ** 2 + (th["gyro_scale_noise"] * ca.norm_2(y_g)) ** 2)
        x, p, _ = block(x, p, x_pred, h[6 * i : 6 * i + 3],
                        ca.densify(jac[6 * i : 6 * i + 3, :]), y_g, ok[i], s_g, 1e30, 1e30)
    infl = []
    for i in range(n):
        r = slice(6 * i + 3, 6 * i + 6)
        x, p, w = block(x, p, x_pred, h[r], ca.densify(jac[r, :]), y[r], ok[i], th["sigma_acc"],
                        th["huber_k"], th["sigma_acc_norm"])
        infl.append(w * ok[i])
    x, p = _prior_fn(nq, nx)(x, p, q_t, k_prior, a_ok, th["sigma_tendon_prior"])
    # Nothing usable: keep the state exactly (the caller carries dt over).
    used = n_used > 0.5
    x_out = ca.if_else(used, x, x_in)
    p_out = ca.if_else(used, p, p_in)
    diag = ca.vertcat(n_rej, n_used, a_ok, *infl)
    return ca.Function(
        "fused_step",
        [x_in, p_in, y_in, valid, dt, alpha, mount, alpha0, k_prior, theta, g_base, f0],
        [x_out, p_out, diag],
        ["x", "P", "y", "valid", "dt", "alpha", "D", "alpha0", "k_prior", "theta", "g", "f0"],
        ["x_next", "P_next", "diag"],
    )


#: Compiler flags for the generated C (measured on 2 shared cores, 3 sections):
#: -O1 compiles in ~8 s, once per robot and version (cached); -O0 compiles in
#: ~3 s but runs about 2x slower. With one block function shared by all six
#: IMU blocks the library is 0.46 MB (1.06 MB with per-IMU copies): 40 us per
#: update on its own (30 before), but the control tick with fused feedback
#: fell from 252 to 133 us median, the smaller code surviving the plant step
#: in the caches (docs/control.md).
CFLAGS: tuple[str, ...] = ("-O1",)
BACKENDS = ("auto", "c", "vm")
_CACHE: dict[tuple[str, str], tuple[ca.Function, str]] = {}


def cache_dir() -> Path:
    """Where compiled updates are kept (:func:`estimation.compiled.cache_dir`).

    Unlike :func:`estimation.compiled.compile_native`, the update is keyed by
    a hash of its inputs rather than of its generated C, because generating the
    C of this large function costs seconds at every construction.
    """
    return compiled_cache_dir()


#: This module's source as imported: a process that imported an older version
#: must not file the update it builds under the newer source's name.
_SOURCE = Path(__file__).read_bytes()


def _step_key(kin: Kinematics) -> str:
    """Hash of everything the compiled update depends on."""
    h = hashlib.sha256()
    h.update(repr(dataclasses.replace(kin.desc, source="", mounting="")).encode())
    h.update(np.ascontiguousarray(kin.motor_matrix).tobytes())
    h.update(str(ca.CasadiMeta.version()).encode())
    h.update(" ".join(CFLAGS).encode())
    h.update(_SOURCE)
    return h.hexdigest()[:20]


def _compiler() -> str | None:
    return shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")


def _compile(fun: ca.Function, target: Path, cc: str) -> None:
    """Generate C for ``fun``, compile it to the shared library ``target``."""
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
        cg = ca.CodeGenerator(f"{fun.name()}.c", {"with_header": False})
        cg.add(fun)
        cg.generate(tmp + os.sep)
        lib = Path(tmp) / "step.so"
        subprocess.run(
            [cc, *CFLAGS, "-fPIC", "-shared", str(Path(tmp) / f"{fun.name()}.c"), "-o", str(lib)],
            check=True, capture_output=True, text=True, timeout=600,
        )
        os.replace(lib, target)  # atomic: concurrent builders cannot see half a file


def load_step(kin: Kinematics, backend: str = "auto") -> tuple[ca.Function, str]:
    """The update function, compiled C if possible (cached on disk), else CasADi's VM.

    The library is named after a hash of the robot's geometry, this module's
    source, the CasADi version and :data:`CFLAGS`, so it is built once (the
    only file I/O, at construction) and rebuilt when any of them changes.

    Args:
        kin: The kinematics.
        backend: ``c`` (compiled, or raise), ``vm`` (CasADi's SX virtual
            machine, about 5x slower) or ``auto`` (C, falling back to the VM
            without a compiler, on a build failure or with ``TDCR_NO_NATIVE=1``).

    Returns:
        (function, backend used: ``c`` or ``vm``).

    Raises:
        ConfigError: For an unknown backend.
        SolverError: If ``backend="c"`` and the C code cannot be built or loaded.
    """
    if backend not in BACKENDS:
        raise ConfigError("FusedEstimator", "backend", backend, " | ".join(BACKENDS))
    if backend == "auto" and os.environ.get("TDCR_NO_NATIVE") == "1":
        backend = "vm"
    key = _step_key(kin)
    if (key, backend) in _CACHE:
        return _CACHE[(key, backend)]
    out: tuple[ca.Function, str] | None = None
    if backend in ("auto", "c"):
        so = cache_dir() / f"fused_step_{key}.so"
        cc = _compiler()
        try:
            if cc is None:
                raise OSError("no C compiler (cc or gcc) on PATH; set CC")
            if not so.exists():
                _compile(build_step(kin), so, cc)
            out = (ca.external("fused_step", str(so)), "c")
        except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
            if backend == "c":
                detail = getattr(exc, "stderr", "") or str(exc)
                raise SolverError(
                    f"fused estimator: cannot build the compiled update in {so.parent}"
                    f" with {cc} {' '.join(CFLAGS)}: {detail[-400:]}"
                ) from None
    if out is None:
        out = (build_step(kin), "vm")
    _CACHE[(key, backend)] = out
    return out


# --------------------------------------------------------------------------- estimator


def frame_arrays(frame: SensorFrame, gyro: Array, acc: Array, valid: NDArray[np.bool_]) -> int:
    """Fill the per-tick arrays of :meth:`FusedEstimator.update` from a sensor frame.

    Each IMU's latest sample in the frame is used; an IMU with no sample is
    flagged invalid. Values are copied as they are (NaN/inf screening happens
    in the update, where it is counted).

    Args:
        frame: The frame (one sample per IMU per tick expected).
        gyro: (n, 3) output [rad/s].
        acc: (n, 3) output [m/s^2].
        valid: (n,) output flags.

    Returns:
        Samples not used because a later one of the same IMU was in the frame [-].

    Raises:
        DataError: If a sample names an IMU index outside 0..n-1.
    """
    valid[:] = False
    extra = 0
    n = valid.shape[0]
    for s in frame.imu:
        if not 0 <= s.imu < n:
            raise DataError(
                f"sensor frame at t = {frame.t} s: IMU index {s.imu}; expected 0..{n - 1}")
        if valid[s.imu]:
            extra += 1
        gyro[s.imu] = s.gyro
        acc[s.imu] = s.acc
        valid[s.imu] = True
    return extra


class FusedEstimator:
    """The fused PCC-constrained multi-IMU estimator (see the module docstring).

    Args:
        desc: Robot description (one IMU per section end disk).
        kin: Its kinematics.
        params: Noise model; defaults if None.
        backend: ``auto`` (compiled C, cached in :func:`cache_dir`, else
            CasADi's VM), ``c`` or ``vm`` (see :func:`load_step`).

    Attributes:
        name: ``"fused"``.
        backend: The backend in use, ``c`` or ``vm``.
        params: The noise model.
        mount: (n, 3, 3) calibrated disk -> IMU mounting rotations D_i.
        alpha0: Motor angles of the straight calibration pose [rad].
        calibrated: Whether :meth:`calibrate` has run.
        rejected: IMU samples refused (NaN/inf or saturated) [-].
        rejected_alpha: Updates whose motor angles were not finite (prior skipped) [-].
        skipped: Updates with no usable IMU sample (state held, dt carried) [-].
        acc_inflation: Latest accelerometer noise inflation per IMU (0 if
            unused, 1 if fully trusted) [-].
    """

    name = "fused"

    def __init__(self, desc: RobotDescription, kin: Kinematics,
                 params: FusedParams | None = None, backend: str = "auto") -> None:
        self.desc = desc
        self.kin = kin
        self.params = params if params is not None else FusedParams()
        n = desc.n_sections
        self.n = n
        self.n_q = 2 * n
        self.n_x = 12 * n
        fun, self.backend = load_step(kin, backend)
        self._fn = FastFunction(fun)
        a, r = self._fn.args, self._fn.res
        self._x, self._p, self._y, self._valid = a[0], a[1], a[2], a[3]
        self._dt, self._alpha, self._mount, self._alpha0 = a[4], a[5], a[6], a[7]
        self._k_prior = a[8]
        a[9][:] = [getattr(self.params, name) for name in _THETA]
        a[10][:] = desc.gravity_in_base
        self._f0 = a[11]
        self._x_next, self._p_next, self._diag = r[0], r[1], r[2]
        self._y_rows = self._y.reshape(n, 6)  # (6, n) column-major = (n, 6) row-major
        self._eval = self._fn._eval
        self._iu, self._ju = _triu_index(self.n_x)
        #: Latest bending vectors (2n,) [rad] (a view into the state).
        self.q = self._x[: self.n_q]
        #: Latest bending rates (2n,) [rad/s] (a view into the state).
        self.q_dot = self._x[self.n_q : 2 * self.n_q]
        #: Latest bending accelerations (2n,) [rad/s^2] (a view into the state).
        self.q_ddot = self._x[2 * self.n_q : 3 * self.n_q]
        self.mount = np.tile(np.eye(3), (n, 1, 1))
        self.alpha0 = np.zeros(desc.n_motors)
        self.calibrated = False
        self.rejected = 0
        self.rejected_alpha = 0
        self.skipped = 0
        self.acc_inflation = self._diag[3:]
        self._dt_pending = 0.0
        self._up = -np.asarray(desc.gravity_in_base, float) / np.linalg.norm(
            desc.gravity_in_base)

    # ------------------------------------------------------------------ state views
    @property
    def bias(self) -> Array:
        """Gyro bias per IMU (n, 3) [rad/s] (a view into the state)."""
        return self._x[3 * self.n_q : 3 * self.n_q + 3 * self.n].reshape(self.n, 3)

    @property
    def mount_correction(self) -> Array:
        """Mounting correction eps_i of each IMU (n, 3) [rad] (a view into the state)."""
        return self._x[3 * self.n_q + 3 * self.n :].reshape(self.n, 3)

    def mounting(self) -> Array:
        """Current disk -> IMU mountings C_i = D_i E(eps_i) (n, 3, 3) (a new array)."""
        out = np.empty((self.n, 3, 3))
        for i, e in enumerate(self.mount_correction):
            k = np.array([[0.0, -e[2], e[1]], [e[2], 0.0, -e[0]], [-e[1], e[0], 0.0]])
            out[i] = self.mount[i] @ (np.eye(3) + k + 0.5 * k @ k)
        return out

    @property
    def state(self) -> Array:
        """The whole state (q, q_dot, q_ddot, b, eps) (12n,) (a view)."""
        return self._x

    @property
    def covariance(self) -> Array:
        """Full state covariance (10n, 10n) of the state (a new array)."""
        p = np.zeros((self.n_x, self.n_x))
        p[self._iu, self._ju] = self._p
        p[self._ju, self._iu] = self._p
        return p

    def set_state(self, x: ArrayLike, covariance: ArrayLike) -> None:
        """Overwrite the state and covariance (tests, warm starts)."""
        xa = np.asarray(x, float).reshape(self.n_x)
        pa = np.asarray(covariance, float).reshape(self.n_x, self.n_x)
        self._x[:] = xa
        self._p[:] = 0.5 * (pa + pa.T)[self._iu, self._ju]

    # ------------------------------------------------------------------ calibration
    def calibrate(self, mean_acc: ArrayLike, mean_gyro: ArrayLike, alpha: ArrayLike) -> None:
        """Initialise from a straight static window.

        The mounting tilt D_i (disk -> IMU) is the smallest rotation taking
        the base's up direction to IMU i's mean specific force (its yaw about
        the disk normal is not observable statically: nominal 0). The initial
        biases are the mean gyro readings, q = q_dot = q_ddot = 0, and
        ``alpha`` becomes the tendon prior's zero.

        Args:
            mean_acc: (n, 3) mean accelerometer reading per IMU [m/s^2].
            mean_gyro: (n, 3) mean gyro reading per IMU [rad/s].
            alpha: (n_motors,) motor angles during the window [rad].

        Raises:
            DataError: If a value is not finite, a mean |acc| is far from g,
                or a shape is wrong.
        """
        n = self.n
        acc = np.asarray(mean_acc, float)
        gyr = np.asarray(mean_gyro, float)
        alp = np.asarray(alpha, float)
        for nm, arr, shape in (("mean_acc", acc, (n, 3)), ("mean_gyro", gyr, (n, 3)),
                               ("alpha", alp, (self.desc.n_motors,))):
            if arr.shape != shape:
                raise DataError(f"fused calibration: {nm} has shape {arr.shape}; expected {shape}")
            if not np.all(np.isfinite(arr)):
                raise DataError(f"fused calibration: {nm} has NaN/inf entries: {arr.tolist()}")
        g = float(np.linalg.norm(self.desc.gravity_in_base))
        for i in range(n):
            na = float(np.linalg.norm(acc[i]))
            if not 0.5 * g < na < 1.5 * g:
                raise DataError(
                    f"fused calibration: IMU {i} mean |acc| = {na:.3f} m/s^2; expected"
                    f" {g:.2f} +- 50 % (a static window)"
                )
            self.mount[i] = tilt_between(self._up, acc[i])
        self._mount[:] = np.hstack(list(self.mount)).ravel(order="F")
        self._f0[:] = acc.ravel()  # (3, n) column-major = (n, 3) row-major
        self.alpha0[:] = alp
        self._alpha0[:] = alp
        x0 = np.zeros(self.n_x)
        x0[3 * self.n_q : 3 * self.n_q + 3 * n] = gyr.ravel()
        pr = self.params
        mount_var = np.full((n, 3), pr.sigma_mount0**2)
        mount_var[:, 2] = pr.sigma_mount_yaw0**2
        if pr.yaw_anchor:
            mount_var[0, 2] = 0.0  # the azimuth anchor (see FusedParams.yaw_anchor)
        var = np.concatenate([
            np.full(self.n_q, pr.sigma_q0**2),
            np.full(self.n_q, pr.sigma_qdot0**2),
            np.full(self.n_q, pr.sigma_qddot0**2),
            np.full(3 * n, pr.sigma_bias0**2),
            mount_var.ravel(),
        ])
        self.set_state(x0, np.diag(var))
        self._dt_pending = 0.0
        self._k_prior[0] = 0.0
        self.calibrated = True

    # ------------------------------------------------------------------ updates
    def update(self, gyro: ArrayLike, acc: ArrayLike, valid: ArrayLike, dt: float,
               alpha: ArrayLike) -> Array:
        """One filter update from the IMU samples of one tick.

        Args:
            gyro: (n, 3) angular rate per IMU, IMU frame [rad/s].
            acc: (n, 3) specific force per IMU, IMU frame [m/s^2].
            valid: (n,) whether each IMU delivered a sample this tick.
            dt: Time since the previous update [s], finite and > 0.
            alpha: (n_motors,) measured motor angles [rad].

        Returns:
            q (2n,) [rad]: a view into the state (copy to keep).

        Raises:
            TdcrError: If used before :meth:`calibrate`.
            DataError: If dt is not finite and > 0.
        """
        if not self.calibrated:
            raise TdcrError("fused estimator used before its straight-pose calibration")
        if not 0.0 < dt < math.inf:
            raise DataError(f"fused update: dt = {dt!r} s; expected a finite time > 0")
        yr = self._y_rows
        yr[:, :3] = gyro
        yr[:, 3:] = acc
        self._valid[:] = valid
        self._dt[0] = dt + self._dt_pending
        self._alpha[:] = alpha
        self._eval()
        d = self._diag
        if d[0]:
            self.rejected += int(d[0])
        if not d[2]:
            self.rejected_alpha += 1
        if d[1]:
            self._x[:] = self._x_next
            self._p[:] = self._p_next
            self._dt_pending = 0.0
            kp = self._k_prior
            kp[0] = kp[0] + 1.0 if kp[0] < self.n_q - 1 else 0.0
        else:
            self._dt_pending += dt
            self.skipped += 1
        return self.q

    def batch(self, gyro: ArrayLike, acc: ArrayLike, valid: ArrayLike, dt: ArrayLike | float,
              alpha: ArrayLike) -> Array:
        """Run :meth:`update` over a recording.

        Args:
            gyro: (N, n, 3) [rad/s].
            acc: (N, n, 3) [m/s^2].
            valid: (N, n) flags.
            dt: (N,) or a scalar [s].
            alpha: (N, n_motors) [rad].

        Returns:
            (N, 2n) q after each update [rad].
        """
        gy = np.asarray(gyro, float)
        ac = np.asarray(acc, float)
        va = np.asarray(valid, bool)
        al = np.asarray(alpha, float)
        steps = gy.shape[0]
        dts = np.broadcast_to(np.asarray(dt, float), (steps,))
        out = np.empty((steps, self.n_q))
        for k in range(steps):
            out[k] = self.update(gy[k], ac[k], va[k], float(dts[k]), al[k])
        return out

    def params_dict(self) -> dict[str, float]:
        """The noise model as a plain dict (for reports)."""
        return asdict(self.params)
