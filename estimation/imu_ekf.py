"""Single-IMU orientation filters: the seed paper's EKF and our own filter.

Both are pure (no I/O, no clock) and share one interface:

* streaming: ``update(gyro, acc, dt)`` for one sample, then read ``.quat``;
* batch: ``update_batch(gyr (N, 3), acc (N, 3), dt) -> quats (N, 4)``, which
  runs exactly the streaming step over the arrays.

Quaternions are (w, x, y, z), Hamilton, body to world, with world z up (an
accelerometer at rest reads (0, 0, +g) when upright). A filter starts from the
first valid accelerometer sample (static initialisation: the smallest
rotation that makes the reading vertical, no rotation about the vertical; that
sample only initialises) or from an explicit initial quaternion.

Each streaming step is one compiled CasADi call
(:class:`~estimation.compiled.FastFunction`) on preallocated buffers, plus a
few scalar Python operations; input checks run inside the compiled call. The
step is generated as C and compiled once per parameter set (:func:`native`,
cached in ``$TDCR_CACHE_DIR`` or ``~/.cache/tdcr/casadi``: the only file I/O,
at construction); without a C compiler CasADi's SX virtual machine runs it,
about three times slower.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import ClassVar

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimation import quaternion as quat
from estimation.compiled import FastFunction, compile_native
from hardware.errors import ConfigError, DataError

Array = NDArray[np.float64]

#: Gravity magnitude used by the paper's measurement model [m/s^2].
PAPER_GRAVITY = 9.81
_DEG = math.pi / 180.0


# --------------------------------------------------------------------------- SX helpers


def _qmul(a: ca.SX, b: ca.SX) -> ca.SX:
    """Hamilton product of two SX 4-vectors."""
    return ca.vertcat(
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    )


def _qmat(q: ca.SX) -> ca.SX:
    """Rotation matrix (body to world) of an SX unit quaternion."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        ca.horzcat(2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        ca.horzcat(2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def _unit(v: ca.SX) -> ca.SX:
    return v / ca.sqrt(ca.sumsqr(v))


class _LowPass:
    """A Butterworth low-pass (order 2 or 3) on a vector of channels.

    A 2nd-order section (natural frequency wn [rad/s], damping zeta) and, for
    order 3, a 1st-order section (wn), each by the bilinear transform
    pre-warped at wn, in direct form II transposed. Order 3 with zeta = 0.5
    is the 3rd-order Butterworth. State: 2 (+1) values per channel.
    """

    def __init__(self, tau: float, order: int) -> None:
        self.order = order
        # Cut-off so that the 2nd-order form matches a 1st-order time constant tau.
        self.wn = math.sqrt(2.0) / tau
        self.zeta = math.sqrt(0.5) if order == 2 else 0.5

    def size(self, n: int) -> int:
        return n * self.order

    def coeffs(self, dt: ca.SX | float) -> tuple:
        tan = ca.tan if isinstance(dt, ca.SX) else math.tan
        c = tan(0.5 * self.wn * dt)
        d = c * c + 2.0 * self.zeta * c + 1.0
        b0 = c * c / d
        second = (
            b0,
            2.0 * b0,
            b0,
            2.0 * (c * c - 1.0) / d,
            (1.0 - 2.0 * self.zeta * c + c * c) / d,
        )
        first = (c / (1.0 + c), c / (1.0 + c), (c - 1.0) / (1.0 + c))
        return second, first

    def step(self, xin: ca.SX, st: ca.SX, co: tuple) -> tuple[ca.SX, ca.SX]:
        n = xin.shape[0]
        (b0, b1, b2, a1, a2), (c0, c1, e1) = co
        s0, s1 = st[0:n], st[n : 2 * n]
        y = b0 * xin + s0
        out = [b1 * xin - a1 * y + s1, b2 * xin - a2 * y]
        if self.order == 3:
            z = c0 * y + st[2 * n : 3 * n]
            out.append(c1 * y - e1 * z)
            y = z
        return y, ca.vertcat(*out)

    def rest_state(self, y: Array, dt: float) -> Array:
        (b0, _, b2, _, a2), (c0, c1, e1) = self.coeffs(dt)
        parts = [(1.0 - b0) * y, (b2 - a2) * y]
        if self.order == 3:
            parts.append((c1 - e1) * y)
        return np.concatenate(parts)


# --------------------------------------------------------------------------- native code


def native(fun: ca.Function) -> tuple[ca.Function, bool]:
    """The same function as compiled C (``estimation.compiled.compile_native``).

    Args:
        fun: An SX function.

    Returns:
        The function to call and whether it is native code.
    """
    f, backend = compile_native(fun)
    return f, backend == "c"


def input_status(u: ca.SX, gyr_sat: float, acc_sat: float) -> ca.SX:
    """A filter's input check as an expression: 0 valid, 1 NaN/inf, 2 clipped, 3 bad dt.

    Args:
        u: (gyro (3) [rad/s], acc (3) [m/s^2], dt [s]).
        gyr_sat: Gyro magnitude per axis treated as clipped [rad/s] (inf allowed).
        acc_sat: Accelerometer magnitude per axis treated as clipped [m/s^2].
    """
    mag = ca.fabs(u[0:6])
    # NaN compares false, so "finite" is "|v| < inf" on every component.
    finite = ca.SX(1)
    within = ca.SX(1)
    for i in range(6):
        finite = ca.logic_and(finite, mag[i] < math.inf)
        within = ca.logic_and(within, mag[i] < (gyr_sat if i < 3 else acc_sat))
    dt_ok = ca.logic_and(u[6] > 0.0, u[6] < math.inf)
    return ca.if_else(finite, ca.if_else(within, ca.if_else(dt_ok, 0.0, 3.0), 2.0), 1.0)


# --------------------------------------------------------------------------- base class


class _StreamingFilter:
    """Shared streaming/batch machinery around one compiled step function.

    Subclasses define ``_step(x, u) -> (x', q)`` in CasADi SX and the initial
    state ``_initial_state(q0, acc0, dt)``. The input vector u is (gyro (3)
    [rad/s], acc (3) [m/s^2], dt [s]). The compiled function also returns a
    status computed from u (0 valid, 1 NaN/inf, 2 clipped, 3 bad dt), so the
    whole input check costs nothing in Python; the state buffer is only
    overwritten when the status is 0.
    """

    _cache: ClassVar[dict[object, tuple[ca.Function, bool]]]

    def __init__(
        self, key: object, q0: ArrayLike | None, gyr_saturation: float, acc_saturation: float
    ) -> None:
        for name, v in (("gyr_saturation", gyr_saturation), ("acc_saturation", acc_saturation)):
            if not v > 0.0:
                raise ConfigError(type(self).__name__, name, v, "a number > 0 (inf allowed)")
        cache = type(self)._cache
        key = (key, float(gyr_saturation), float(acc_saturation))
        self._saturation = (float(gyr_saturation), float(acc_saturation))
        if key not in cache:
            cache[key] = native(self._build(float(gyr_saturation), float(acc_saturation)))
        fun, native_code = cache[key]
        #: Whether the step runs as compiled C (else CasADi's SX virtual machine).
        self.native = native_code
        self._fn = FastFunction(fun)
        self._x = self._fn.args[0]
        self._u = self._fn.args[1]
        self._x_next = self._fn.res[0]
        self._q_out = self._fn.res[1]
        self._status = self._fn.res[2]
        self._eval = self._fn._eval
        self._q = np.array([1.0, 0.0, 0.0, 0.0])
        self.initialized = False
        #: Samples rejected for a NaN/inf component [-].
        self.rejected_nonfinite = 0
        #: Samples rejected for a component at or beyond the saturation limit [-].
        self.rejected_saturated = 0
        #: Samples used (including the initialising one) [-].
        self.samples = 0
        self._q0 = None if q0 is None else self._check_quat(q0)

    @staticmethod
    def _check_quat(q0: ArrayLike) -> Array:
        q = np.asarray(q0, dtype=float).reshape(-1)
        n = float(np.linalg.norm(q)) if q.shape == (4,) else 0.0
        if q.shape != (4,) or not math.isfinite(n) or abs(n - 1.0) > 1e-3:
            raise ConfigError("filter", "q0", q0, "a unit quaternion (w, x, y, z), |q| = 1")
        return q / n

    def _step(self, x: ca.SX, u: ca.SX) -> tuple[ca.SX, ca.SX]:  # pragma: no cover
        raise NotImplementedError

    def _initial_state(self, q0: Array, acc0: Array, dt: float) -> Array:  # pragma: no cover
        raise NotImplementedError

    _NX = 0

    def _build(self, gyr_sat: float, acc_sat: float) -> ca.Function:
        x = ca.SX.sym("x", self._NX)
        u = ca.SX.sym("u", 7)
        xn, q, status = self.symbolic_step(x, u)
        name = type(self).__name__.lower() + "_step"
        return ca.Function(name, [x, u], [xn, q, status])

    def symbolic_step(self, x: ca.SX, u: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
        """The streaming step as CasADi expressions, for composing larger functions.

        Args:
            x: State (the filter's state size).
            u: Input (gyro (3) [rad/s], acc (3) [m/s^2], dt [s]).

        Returns:
            (next state, orientation, status): dense expressions; the status
            is that of :meth:`update` (0 valid, 1 NaN/inf, 2 clipped, 3 bad dt).
        """
        xn, q = self._step(x, u)
        status = input_status(u, *self._saturation)
        return ca.densify(xn), ca.densify(q), status

    @property
    def saturation(self) -> tuple[float, float]:
        """The input check's limits: (gyro [rad/s], acc [m/s^2]) per axis."""
        return self._saturation

    @property
    def state_size(self) -> int:
        """Length of the flat state vector [-]."""
        return int(self._NX)

    def bind_state(self, x: Array, q: Array) -> None:
        """Keep the state and orientation in caller-owned arrays (views), values kept.

        Lets a caller that steps several filters in one compiled call (see
        :meth:`symbolic_step`) commit all their states with one copy.

        Args:
            x: (state_size,) float64 array, contiguous.
            q: (4,) float64 array, contiguous.
        """
        if x.shape != (self._NX,) or q.shape != (4,) or not (
                x.flags.c_contiguous and q.flags.c_contiguous):
            raise ConfigError(type(self).__name__, "bind_state", (x.shape, q.shape),
                              f"contiguous arrays of shapes ({self._NX},) and (4,)")
        x[:] = self._x
        q[:] = self._q
        self._fn._buf.set_arg(0, memoryview(x))  # type: ignore[call-arg,arg-type]
        self._fn.args[0] = x
        self._x = x
        self._q = q

    def commit(self) -> None:
        """Count one sample whose state was written through :meth:`bind_state`'s arrays."""
        self.samples += 1

    @property
    def quat(self) -> Array:
        """Current orientation (w, x, y, z), body to world (a copy)."""
        return self._q.copy()

    def update(self, gyro: ArrayLike, acc: ArrayLike, dt: float) -> bool:
        """Process one sample.

        A sample with a NaN/inf component, or a component at or beyond the
        saturation limits, is rejected: it is counted and the state is left
        unchanged. Until initialised, the first valid sample with a non-zero
        accelerometer reading initialises the filter (static initialisation,
        or the explicit q0) and is not otherwise used.

        Args:
            gyro: Angular rate (3,) [rad/s] in the IMU frame.
            acc: Specific force (3,) [m/s^2], gravity included.
            dt: Time since the previous sample [s], finite and > 0.

        Returns:
            True if the sample was used, False if it was rejected.

        Raises:
            DataError: if dt is not finite and > 0 (for a valid sample).
        """
        u = self._u
        u[0:3] = gyro
        u[3:6] = acc
        u[6] = dt
        self._eval()
        st = self._status[0]
        if st != 0.0:
            if st == 1.0:
                self.rejected_nonfinite += 1
                return False
            if st == 2.0:
                self.rejected_saturated += 1
                return False
            raise DataError(f"sample period dt = {dt!r} s is invalid; allowed: finite and > 0")
        if not self.initialized:
            return self._initialize(dt)
        self._x[:] = self._x_next
        self._q[:] = self._q_out
        self.samples += 1
        return True

    def _initialize(self, dt: float) -> bool:
        acc0 = self._u[3:6].copy()
        if self._q0 is not None:
            q0 = self._q0
        elif np.any(acc0):
            q0 = quat.from_gravity(acc0)
        else:
            return False  # an all-zero reading carries no direction
        self._x[:] = self._initial_state(q0, acc0, dt)
        self._q[:] = q0
        self.initialized = True
        self.samples += 1
        return True

    def update_batch(self, gyr: ArrayLike, acc: ArrayLike, dt: float) -> Array:
        """Run the streaming step over arrays of samples.

        Args:
            gyr: Angular rates (N, 3) [rad/s].
            acc: Specific forces (N, 3) [m/s^2].
            dt: Sample period [s].

        Returns:
            Orientation after each sample (N, 4); rows before initialisation
            (leading invalid samples) are NaN.

        Raises:
            DataError: if the arrays do not both have shape (N, 3).
        """
        g = np.asarray(gyr, dtype=float)
        a = np.asarray(acc, dtype=float)
        if g.ndim != 2 or g.shape[1] != 3 or a.shape != g.shape:
            raise DataError(f"gyr and acc must both have shape (N, 3); got {g.shape} and {a.shape}")
        out = np.full((g.shape[0], 4), np.nan)
        step = self.update
        q = self._q
        i = 0
        n = g.shape[0]
        while i < n and not self.initialized:
            step(g[i], a[i], dt)
            if self.initialized:
                out[i] = q
            i += 1
        for j in range(i, n):
            step(g[j], a[j], dt)
            out[j] = q
        return out


# --------------------------------------------------------------------------- the paper


class PaperEkf(_StreamingFilter):
    """The seed paper's quaternion EKF (Peng et al., RA-L 2024, Algorithm 1).

    As published: the state is the quaternion alone (no bias),

        A = I + Omega(w) dt / 2,  q- = A q,  P- = A P A^T + U,
        h(q) = g [2(qx qz - qw qy), 2(qw qx + qy qz), qw^2 - qx^2 - qy^2 + qz^2],
        H = dh/dq (the paper's Eq. 8, consistent with h),
        K = P- H^T (H P- H^T + V)^-1,  q = q- + K (a - h(q-)),  P = (I - K H) P-,

    with P0 = 1e-3 I4, U = 1e-2 I4, V = 1e4 I3 and g = 9.81 m/s^2. Our
    additions: the quaternion is renormalised after each step (the paper
    leaves it unnormalised), and P is mapped through that normalisation's
    Jacobian J = (I - q q^T)/|q| (P <- J P J^T) so it stays the covariance of
    the state actually kept; and input hygiene: NaN/inf samples are rejected
    and counted (and, if limits are given, clipped ones).

    A limitation of the published algorithm, kept as published: the
    accelerometer does not observe the rotation about the vertical, so U makes
    P grow there without bound (by about 10 per second at 1 kHz), and any
    misalignment of that large variance with the current yaw direction (the
    additive quaternion correction leaves some) lets accelerometer residuals
    turn the heading. On the sim's durability attitude sequence it reached
    37 deg on one IMU within 90 s; removing P's yaw component each step
    stopped it (under 1 deg), but that changes the algorithm, so it is not
    done here.

    Args:
        q0: Explicit initial quaternion; default: static initialisation.
        gyr_saturation: Gyro magnitude per axis treated as clipped [rad/s].
        acc_saturation: Accelerometer magnitude per axis treated as clipped
            [m/s^2].
    """

    #: Algorithm 1's constants.
    P0 = 1e-3
    U = 1e-2
    V = 1e4

    _cache: ClassVar[dict[object, tuple[ca.Function, bool]]] = {}

    def __init__(
        self,
        q0: ArrayLike | None = None,
        gyr_saturation: float = math.inf,
        acc_saturation: float = math.inf,
    ) -> None:
        super().__init__("paper", q0, gyr_saturation, acc_saturation)

    @property
    def covariance(self) -> Array:
        """Quaternion error covariance P (4, 4)."""
        return self._x[4:20].reshape(4, 4, order="F").copy()

    def _initial_state(self, q0: Array, acc0: Array, dt: float) -> Array:
        return np.concatenate([q0, (self.P0 * np.eye(4)).ravel(order="F")])

    _NX = 20

    def _step(self, x: ca.SX, u: ca.SX) -> tuple[ca.SX, ca.SX]:
        q = x[0:4]
        p = ca.reshape(x[4:20], 4, 4)
        wx, wy, wz = u[0], u[1], u[2]
        acc = u[3:6]
        dt = u[6]
        omega = ca.vertcat(
            ca.horzcat(0, -wx, -wy, -wz),
            ca.horzcat(wx, 0, wz, -wy),
            ca.horzcat(wy, -wz, 0, wx),
            ca.horzcat(wz, wy, -wx, 0),
        )
        a_mat = ca.SX.eye(4) + 0.5 * dt * omega
        qp = a_mat @ q
        pp = a_mat @ p @ a_mat.T + self.U * ca.SX.eye(4)
        qw, qx, qy, qz = qp[0], qp[1], qp[2], qp[3]
        g = PAPER_GRAVITY
        h = g * ca.vertcat(
            2 * (qx * qz - qw * qy), 2 * (qw * qx + qy * qz), qw * qw - qx * qx - qy * qy + qz * qz
        )
        hj = (
            2
            * g
            * ca.vertcat(
                ca.horzcat(-qy, qz, -qw, qx),
                ca.horzcat(qx, qw, qz, qy),
                ca.horzcat(qw, -qx, -qy, qz),
            )
        )
        s = hj @ pp @ hj.T + self.V * ca.SX.eye(3)
        k = pp @ hj.T @ ca.inv(s)
        qn = qp + k @ (acc - h)
        norm = ca.sqrt(ca.sumsqr(qn))
        qn = qn / norm
        # The renormalisation q -> q/|q| is a step of the state, so P goes through
        # its Jacobian J = (I - q q^T)/|q| too. Without this P keeps a radial part
        # the state no longer has; with Algorithm 1's U (unbounded growth about the
        # unobserved yaw) it couples yaw to the accelerometer-magnitude residual
        # (|a| != g): 37 deg of heading error in 20 s at |a| = 1.02 g, no gyro error.
        jn = (ca.SX.eye(4) - qn @ qn.T) / norm
        pn = jn @ ((ca.SX.eye(4) - k @ hj) @ pp) @ jn.T
        xn = ca.vertcat(qn, ca.reshape(pn, 16, 1))
        return xn, qn


# --------------------------------------------------------------------------- ours


@dataclass(frozen=True)
class TdcrFilterParams:
    """Tuning of :class:`TdcrFilter` (defaults are the benchmarked ones).

    tau_acc, lp_order and bias_sigma_motion were chosen by a coarse sweep on
    the six BROAD trials of ``tdcr imu-bench`` (so that figure is in-sample);
    the other values are VQF's published defaults.

    Attributes:
        tau_acc: Time scale of the gravity low-pass in the quasi-inertial
            frame [s]; its cut-off is sqrt(2) / tau [rad/s]. Longer rejects
            more linear acceleration, shorter follows frame drift faster.
        lp_order: Order of that low-pass, 2 or 3 (Butterworth) [-].
        bias_sigma_init: Initial gyro-bias standard deviation [rad/s].
        bias_rw: Gyro-bias random walk [rad/s/sqrt(s)].
        bias_clip: Largest bias estimate magnitude per axis [rad/s].
        bias_sigma_motion: Steady-state bias standard deviation that the
            observation from the tilt correction during motion should reach
            (sets its noise) [rad/s].
        bias_vertical_factor: The vertical axis of that observation is
            unobservable; its variance is divided by this [-].
        bias_sigma_rest: The same for the observation at rest [rad/s].
        rest_tau: Low-pass time scale of rest detection [s].
        rest_gyr: Gyro deviation from its low-pass below which the IMU may be
            at rest [rad/s].
        rest_acc: Accelerometer deviation from its low-pass below which the
            IMU may be at rest [m/s^2].
        rest_time: Time both must hold before rest is declared [s].
        gyr_saturation: Gyro magnitude per axis treated as clipped [rad/s]
            (default 98 % of a 2000 deg/s range).
        acc_saturation: Accelerometer magnitude per axis treated as clipped
            [m/s^2] (default 98 % of a 16 g range).
    """

    tau_acc: float = 2.5
    lp_order: int = 3
    bias_sigma_init: float = 0.5 * _DEG
    bias_rw: float = 0.1 * _DEG / 10.0
    bias_clip: float = 2.0 * _DEG
    bias_sigma_motion: float = 0.05 * _DEG
    bias_vertical_factor: float = 1e-4
    bias_sigma_rest: float = 0.03 * _DEG
    rest_tau: float = 0.5
    rest_gyr: float = 2.0 * _DEG
    rest_acc: float = 0.5
    rest_time: float = 1.5
    gyr_saturation: float = 0.98 * 2000.0 * _DEG
    acc_saturation: float = 0.98 * 16.0 * 9.80665

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "lp_order":
                if v not in (2, 3):
                    raise ConfigError("TdcrFilterParams", f.name, v, "2 or 3")
            elif not (isinstance(v, int | float) and v > 0.0) or math.isnan(v):
                raise ConfigError("TdcrFilterParams", f.name, v, "a number > 0 (inf allowed)")
        if math.isinf(self.tau_acc) or math.isinf(self.rest_tau):
            raise ConfigError("TdcrFilterParams", "tau_acc", self.tau_acc, "finite")


class _Layout:
    """Offsets of the named blocks in a flat state vector."""

    def __init__(self, blocks: list[tuple[str, int]]) -> None:
        self.slices: dict[str, slice] = {}
        i = 0
        for name, n in blocks:
            self.slices[name] = slice(i, i + n)
            i += n
        self.size = i


class TdcrFilter(_StreamingFilter):
    """Our single-IMU orientation filter.

    Tilt from a quasi-inertial gravity estimate, a gyro-bias Kalman filter,
    rest detection and input rejection.

    The orientation is q = a * g: g integrates the bias-corrected gyro
    exactly (a quasi-inertial frame that drifts only by residual bias and
    gyro scale errors), and a is a pure tilt that turns the gravity estimate
    upright each step. The gravity estimate is the specific force rotated
    into the quasi-inertial frame and low-pass filtered there: linear
    acceleration is the second derivative of a bounded position, so it
    averages out while gravity stays constant in that frame. A 3rd-order
    Butterworth leaves a residual of wc^3 |p| / w for a translation of
    amplitude |p| at frequency w > wc, against wc^2 |p| for the 2nd-order
    filter of the same cut-off wc (the approach of VQF, Laidig and Seel
    2023): hand-held and robot motions are well above the default
    wc = 0.57 rad/s (0.09 Hz).

    The gyro bias (3 states) has its own Kalman filter. During motion, the
    tilt correction rate c satisfies c + LP(R b_hat) = LP(R) b (R the
    current body-to-world rotation, LP the same low-pass), which observes the
    horizontal bias components; at rest (gyro and acc steady for
    ``rest_time``) the low-passed gyro observes all three directly.

    NaN/inf samples and samples at or beyond the saturation limits are
    rejected whole, counted (``rejected_nonfinite``, ``rejected_saturated``)
    and leave the state unchanged.

    Args:
        params: Tuning; default :class:`TdcrFilterParams`.
        q0: Explicit initial quaternion; default: static initialisation.
        bias0: Initial gyro bias (3,) [rad/s]; default zero.
    """

    _cache: ClassVar[dict[object, tuple[ca.Function, bool]]] = {}

    def __init__(
        self,
        params: TdcrFilterParams | None = None,
        q0: ArrayLike | None = None,
        bias0: ArrayLike | None = None,
    ) -> None:
        self.params = params if params is not None else TdcrFilterParams()
        self._lp = _LowPass(self.params.tau_acc, self.params.lp_order)
        self._lp_rest = _LowPass(self.params.rest_tau, 2)
        self._lay = _Layout(
            [
                ("gq", 4), ("aq", 4), ("bias", 3), ("P", 9),
                ("acc_lp", self._lp.size(3)), ("acc_lp_y", 3),
                ("r_lp", self._lp.size(9)), ("rb_lp", self._lp.size(2)),
                ("rest_gyr", self._lp_rest.size(3)), ("rest_gyr_y", 3),
                ("rest_acc", self._lp_rest.size(3)), ("rest_t", 1),
            ]
        )  # fmt: skip
        self._NX = self._lay.size
        super().__init__(self.params, q0, self.params.gyr_saturation, self.params.acc_saturation)
        b0 = np.zeros(3) if bias0 is None else np.asarray(bias0, dtype=float).reshape(-1)
        if b0.shape != (3,) or not np.isfinite(b0).all():
            raise ConfigError("TdcrFilter", "bias0", bias0, "3 finite values [rad/s]")
        self._bias0 = b0

    # ---- state readers
    def _block(self, name: str) -> Array:
        return self._x[self._lay.slices[name]]

    @property
    def bias(self) -> Array:
        """Gyro bias estimate (3,) [rad/s]."""
        return self._block("bias").copy() if self.initialized else self._bias0.copy()

    @property
    def bias_sigma(self) -> float:
        """Largest standard deviation of the bias estimate [rad/s]."""
        if not self.initialized:
            return self.params.bias_sigma_init
        p = self._block("P").reshape(3, 3)
        return float(math.sqrt(max(np.linalg.eigvalsh(0.5 * (p + p.T)).max(), 0.0)))

    @property
    def at_rest(self) -> bool:
        """Whether rest is currently detected."""
        return bool(self._block("rest_t")[0] >= self.params.rest_time)

    # ---- construction
    def _initial_state(self, q0: Array, acc0: Array, dt: float) -> Array:
        p = self.params
        x = np.zeros(self._lay.size)
        sl = self._lay.slices
        x[sl["gq"]] = q0
        x[sl["aq"]] = quat.identity()
        x[sl["bias"]] = self._bias0
        x[sl["P"]] = (p.bias_sigma_init**2 * np.eye(3)).ravel()
        # Filters start at rest on values consistent with q0, so nothing snaps.
        g_i = np.array([0.0, 0.0, float(np.linalg.norm(acc0))])
        x[sl["acc_lp"]] = self._lp.rest_state(g_i, dt)
        x[sl["acc_lp_y"]] = g_i
        r = quat.to_matrix(q0)
        x[sl["r_lp"]] = self._lp.rest_state(r.ravel(), dt)
        x[sl["rb_lp"]] = self._lp.rest_state((r @ self._bias0)[:2], dt)
        x[sl["rest_gyr"]] = self._lp_rest.rest_state(self._bias0, dt)
        x[sl["rest_gyr_y"]] = self._bias0
        x[sl["rest_acc"]] = self._lp_rest.rest_state(acc0, dt)
        return x

    def _step(self, x: ca.SX, u: ca.SX) -> tuple[ca.SX, ca.SX]:
        p = self.params
        sl = self._lay.slices
        gyr, acc, dt = u[0:3], u[3:6], u[6]
        gq, aq, bias = x[sl["gq"]], x[sl["aq"]], x[sl["bias"]]
        pb = ca.reshape(x[sl["P"]], 3, 3)
        co = self._lp.coeffs(dt)
        co_rest = self._lp_rest.coeffs(dt)

        # Rest detection: gyro and acc close to their own low-passes for a while.
        rg, rg_st = self._lp_rest.step(gyr, x[sl["rest_gyr"]], co_rest)
        ra, ra_st = self._lp_rest.step(acc, x[sl["rest_acc"]], co_rest)
        steady = ca.logic_and(
            ca.logic_and(ca.sumsqr(gyr - rg) < p.rest_gyr**2, ca.sumsqr(acc - ra) < p.rest_acc**2),
            ca.mmax(ca.fabs(rg)) < p.bias_clip,
        )
        rest_t = ca.if_else(steady, x[sl["rest_t"]] + dt, 0.0)
        at_rest = rest_t >= p.rest_time

        # Strapdown integration of the bias-corrected rate (exact exponential).
        w = gyr - bias
        wn = ca.sqrt(ca.sumsqr(w) + 1e-300)
        half = 0.5 * wn * dt
        gq = _unit(_qmul(gq, ca.vertcat(ca.cos(half), ca.sin(half) / wn * w)))

        # Gravity estimate in the quasi-inertial frame.
        lpy, lp_st = self._lp.step(_qmat(gq) @ acc, x[sl["acc_lp"]], co)

        # Tilt correction: the smallest rotation that makes R(aq) lpy vertical.
        v = _unit(_qmat(aq) @ lpy)
        cw = ca.sqrt(ca.fmax((v[2] + 1.0) * 0.5, 1e-12))
        corr = ca.vertcat(cw, 0.5 * v[1] / cw, -0.5 * v[0] / cw, 0.0)
        aq = _unit(_qmul(corr, aq))
        q = _unit(_qmul(aq, gq))

        # Bias Kalman filter.
        r = _qmat(q)
        rlp_flat, rlp_st = self._lp.step(ca.reshape(r.T, 9, 1), x[sl["r_lp"]], co)
        blp, blp_st = self._lp.step((r @ bias)[0:2], x[sl["rb_lp"]], co)
        rlp = ca.reshape(rlp_flat, 3, 3).T
        # Motion: observation LP(R) b = c + LP(R b_hat), c the tilt-correction rate.
        e_motion = ca.vertcat(-v[1] / dt + blp[0], v[0] / dt + blp[1], 0.0) - rlp @ bias
        # Noises chosen so that the steady-state bias variance under the random
        # walk q_rw is sigma^2 (scalar Kalman filter: P ~ sqrt(q_rw W)).
        q_rw = p.bias_rw**2 * dt
        pm = p.bias_sigma_motion**2
        pr = p.bias_sigma_rest**2
        w_motion = pm * pm / q_rw + pm
        w_rest = pr * pr / q_rw + pr
        w_vert = w_motion / p.bias_vertical_factor
        h = ca.if_else(at_rest, ca.SX.eye(3), rlp)
        e = ca.if_else(at_rest, rg - bias, e_motion)
        wdiag = ca.if_else(
            at_rest, ca.vertcat(w_rest, w_rest, w_rest), ca.vertcat(w_motion, w_motion, w_vert)
        )
        # Predict (variance capped at its initial value), then update.
        p_cap = p.bias_sigma_init**2
        pd = ca.vertcat(
            *[ca.if_else(pb[i, i] < p_cap, pb[i, i] + q_rw, pb[i, i]) for i in range(3)]
        )
        pb = pb - ca.diag(ca.diag(pb)) + ca.diag(pd)
        clip = p.bias_clip
        e = ca.fmin(ca.fmax(e, -clip), clip)
        s = h @ pb @ h.T + ca.diag(wdiag)
        k = pb @ h.T @ ca.inv(s)
        bias = ca.fmin(ca.fmax(bias + k @ e, -clip), clip)
        pb = pb - k @ h @ pb
        pb = 0.5 * (pb + pb.T)

        xn = ca.vertcat(
            gq, aq, bias, ca.reshape(pb, 9, 1), lp_st, lpy, rlp_st, blp_st,
            rg_st, rg, ra_st, rest_t,
        )  # fmt: skip
        return xn, q
