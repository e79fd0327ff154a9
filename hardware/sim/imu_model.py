"""Error model of a 6-axis MEMS IMU, sampled at 1 kHz by the simulated plant.

MuJoCo's sensor ``noise`` attribute has done nothing since 3.1.4, so every
error is added here, per IMU, in the IMU's own frame::

    y = Q( sat( T (true) + b_on + b_flicker(t) + b_rw(t) + w ) ),   t_k = k/fs + e_k

- ``T = I + E``: scale-factor error on the diagonal of ``E``, cross-axis
  sensitivity (misalignment) off it; fixed per IMU at construction.
- ``b_on``: turn-on bias, drawn once per IMU and axis.
- ``b_flicker``: bias instability; a sum of first-order Gauss-Markov
  processes with log-spaced correlation times, which approximates flicker
  noise over that band (its Allan deviation is flat there).
- ``b_rw``: rate random walk (the +1/2 slope of the Allan deviation).
- ``w``: white noise of density ``N``; per sample ``std = N sqrt(fs)``.
- ``sat``: clip to the full-scale range; ``Q``: round to the LSB of the
  ``bits``-bit output, as the part outputs raw counts times the sensitivity.
- ``e_k``: timestamp jitter, N(0, jitter^2), on the nominal 1/fs grid (the
  reading is of the state at the nominal time; only its stamp is perturbed).

Allan conventions (IEEE Std 952-1997), used both to define the parameters
and by :mod:`hardware.sim.allan` to read them back:

- ``N`` [unit/sqrt(Hz)] is the -1/2 slope line of the Allan deviation read at
  tau = 1 s, i.e. ``AVAR = N^2 / tau``. The datasheet's noise spectral
  density is used as ``N`` directly (the usual simulator convention, e.g.
  Kalibr's ``noise_density``). If the datasheet figure were a one-sided PSD
  the Allan ``N`` would be smaller by sqrt(2); TDK does not say which.
- ``B`` [unit] is the bias instability: the minimum of the Allan deviation is
  ``0.664 B`` (the flicker floor, sqrt(2 ln 2 / pi) B). The flicker amplitude
  is chosen at construction so that the *model's analytic* Allan minimum,
  white noise and random walk included, is exactly 0.664 B: the value a lab
  would read off this part's Allan plot.
- ``K`` [unit/sqrt(s)] is the rate random walk: ``AVAR = K^2 tau / 3``.

Defaults: TDK InvenSense ICM-42688-P, datasheet DS-000347 (rev. 1.x),
low-noise mode, power-on full-scale ranges, converted to SI with
g = 9.80665 m/s^2 and 1 deg = pi/180 rad:

===============================  ===========================  ========================
datasheet figure                 value                        SI default
===============================  ===========================  ========================
gyro rate noise spectral density 0.0028 dps/sqrt(Hz)          4.887e-5 rad/s/sqrt(Hz)
accel noise spectral density     70 ug/sqrt(Hz)               6.865e-4 m/s^2/sqrt(Hz)
gyro full-scale range (FS_SEL=0) +-2000 dps, 16.4 LSB/dps     34.91 rad/s, 16 bits
accel full-scale range (FS_SEL=0) +-16 g, 2048 LSB/g          156.9 m/s^2, 16 bits
gyro initial ZRO tolerance       +-0.5 dps                    8.727e-3 rad/s (bound)
accel zero-g offset              +-20 mg                      0.1961 m/s^2 (bound)
gyro sensitivity tolerance       +-0.5 %                      0.005 (bound)
accel sensitivity tolerance      +-0.5 %                      0.005 (bound)
gyro cross-axis sensitivity      +-1.25 %                     0.0125 (bound)
accel cross-axis sensitivity     +-1 %                        0.01 (bound)
output data rate                 1 kHz (one of the ODRs)      1000 Hz
===============================  ===========================  ========================

Quantization adds white noise of LSB / sqrt(12 fs): at +-2000 dps (LSB
1.065e-3 rad/s) the measured gyro N reads about 2 % above the configured one,
as a real part's would; the accelerometer's share is 0.2 %.

"Bound" figures are drawn uniformly in +-bound (so no simulated part is
worse than the datasheet limit). TDK does not specify bias instability,
random walk or timestamp jitter; those defaults are *not* datasheet
figures but consumer-MEMS values, on the pessimistic side: gyro B = 15 deg/h
(7.27e-5 rad/s), K = 100 deg/h/sqrt(h) (8.08e-6 rad/s/sqrt(s)); accel
B = 60 ug (5.88e-4 m/s^2), K = 6e-5 m/s^2/sqrt(s) (the order of the random
walks in Kalibr/VINS configurations of consumer IMUs); jitter 5 us (host read
latency, not the part). With them the Allan minimum lies near tau = 10 s
(gyro) and 25 s (accel), where 2000 s of 1 kHz data reads B back within a
few percent.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray
from scipy.signal import lfilter

from hardware.errors import ConfigError, SimulationError
from hardware.messages import ImuSample
from hardware.schema import Table
from hardware.sim.motors import compile_c

Array = NDArray[np.float64]

G0 = 9.80665  # standard gravity [m/s^2]; datasheets' g
DEG = math.pi / 180.0  # [rad]
#: Allan minimum of flicker noise per unit bias instability, sqrt(2 ln 2 / pi).
BIAS_INSTABILITY_FACTOR = math.sqrt(2.0 * math.log(2.0) / math.pi)
#: Bias processes advance every this many ticks (they are slow); exact at tau >> 10 ms.
BIAS_DECIMATION = 10


@dataclass(frozen=True)
class ImuErrorParams:
    """Errors of one IMU type; every IMU of the robot draws its own part.

    Defaults are the TDK InvenSense ICM-42688-P (see the module docstring for
    the datasheet figures, their conversion, and which defaults are not
    datasheet figures).

    Attributes:
        rate_hz: Output data rate [Hz].
        gyro_noise_density: Gyro white noise N [rad/s/sqrt(Hz)].
        accel_noise_density: Accelerometer white noise N [m/s^2/sqrt(Hz)].
        gyro_bias_instability: Gyro bias instability B; Allan minimum 0.664 B [rad/s].
        accel_bias_instability: Accelerometer bias instability B [m/s^2].
        gyro_random_walk: Gyro rate random walk K [rad/s/sqrt(s)].
        accel_random_walk: Accelerometer bias random walk K [m/s^2/sqrt(s)].
        gyro_turn_on_bias: Bound of the gyro turn-on bias, per axis [rad/s].
        accel_turn_on_bias: Bound of the accelerometer turn-on bias, per axis [m/s^2].
        gyro_scale_error: Bound of the gyro scale-factor error [-].
        accel_scale_error: Bound of the accelerometer scale-factor error [-].
        gyro_cross_axis: Bound of each gyro cross-axis (misalignment) term [-].
        accel_cross_axis: Bound of each accelerometer cross-axis term [-].
        gyro_range: Gyro full-scale range, +-[rad/s].
        accel_range: Accelerometer full-scale range, +-[m/s^2].
        gyro_bits: Gyro output word length [bit]; LSB = range / 2^(bits-1).
        accel_bits: Accelerometer output word length [bit].
        timestamp_jitter: Standard deviation of the sample-time error [s].
        bias_corr_time_min: Shortest correlation time of the flicker band [s].
        bias_corr_time_max: Longest correlation time of the flicker band [s].
        bias_processes_per_decade: Gauss-Markov processes per decade of the band [-].
    """

    rate_hz: float = 1000.0
    gyro_noise_density: float = 0.0028 * DEG
    accel_noise_density: float = 70e-6 * G0
    gyro_bias_instability: float = 15.0 * DEG / 3600.0
    accel_bias_instability: float = 60e-6 * G0
    gyro_random_walk: float = 100.0 * DEG / 3600.0 / 60.0
    accel_random_walk: float = 6.0e-5
    gyro_turn_on_bias: float = 0.5 * DEG
    accel_turn_on_bias: float = 20e-3 * G0
    gyro_scale_error: float = 0.005
    accel_scale_error: float = 0.005
    gyro_cross_axis: float = 0.0125
    accel_cross_axis: float = 0.01
    gyro_range: float = 2000.0 * DEG
    accel_range: float = 16.0 * G0
    gyro_bits: int = 16
    accel_bits: int = 16
    timestamp_jitter: float = 5e-6
    bias_corr_time_min: float = 0.3
    bias_corr_time_max: float = 300.0
    bias_processes_per_decade: int = 2

    @property
    def gyro_lsb(self) -> float:
        """Gyro output resolution [rad/s]."""
        return self.gyro_range / 2.0 ** (self.gyro_bits - 1)

    @property
    def accel_lsb(self) -> float:
        """Accelerometer output resolution [m/s^2]."""
        return self.accel_range / 2.0 ** (self.accel_bits - 1)


# (key, lower bound, lower bound open, upper bound, integer); upper bounds guard typos.
_LIMITS: dict[str, tuple[float, bool, float, bool]] = {
    "rate_hz": (0.0, True, 1e5, False),
    "gyro_noise_density": (0.0, False, 1.0, False),
    "accel_noise_density": (0.0, False, 10.0, False),
    "gyro_bias_instability": (0.0, False, 1.0, False),
    "accel_bias_instability": (0.0, False, 10.0, False),
    "gyro_random_walk": (0.0, False, 1.0, False),
    "accel_random_walk": (0.0, False, 10.0, False),
    "gyro_turn_on_bias": (0.0, False, 1.0, False),
    "accel_turn_on_bias": (0.0, False, 10.0, False),
    "gyro_scale_error": (0.0, False, 0.5, False),
    "accel_scale_error": (0.0, False, 0.5, False),
    "gyro_cross_axis": (0.0, False, 0.5, False),
    "accel_cross_axis": (0.0, False, 0.5, False),
    "gyro_range": (0.0, True, 1e3, False),
    "accel_range": (0.0, True, 1e4, False),
    "gyro_bits": (8, False, 32, True),
    "accel_bits": (8, False, 32, True),
    "timestamp_jitter": (0.0, False, 1e-3, False),
    "bias_corr_time_min": (0.0, True, 1e6, False),
    "bias_corr_time_max": (0.0, True, 1e6, False),
    "bias_processes_per_decade": (1, False, 10, True),
}


def imu_params_from_table(t: Table) -> ImuErrorParams:
    """Read the ``[imu]`` table of config/sim.toml.

    Every key is optional and named as the :class:`ImuErrorParams` field, in
    SI units; a missing key takes the datasheet default.

    Args:
        t: The ``[imu]`` table.

    Returns:
        The parameters.

    Raises:
        ConfigError: Naming the key on a value out of range, an unknown key, a
            flicker band with min >= max, a jitter of half a period or more,
            or a bias instability too small to show an Allan floor.
    """
    defaults = ImuErrorParams()
    values: dict[str, Any] = {}
    for f in fields(ImuErrorParams):
        lo, lo_open, hi, integer = _LIMITS[f.name]
        d = getattr(defaults, f.name)
        if integer:
            values[f.name] = t.integer(f.name, d, lo=lo, hi=hi)
        else:
            values[f.name] = t.number(f.name, d, lo=lo, hi=hi, lo_open=lo_open)
    t.finish()
    p = ImuErrorParams(**values)
    problem = validate(p)
    if problem is not None:
        key, allowed = problem
        raise t.error(key, getattr(p, key), allowed)
    return p


def validate(p: ImuErrorParams) -> tuple[str, str] | None:
    """Cross-field checks. Returns ``(key, allowed)`` of the first problem, or None."""
    if p.bias_corr_time_min >= p.bias_corr_time_max:
        return "bias_corr_time_max", f"greater than bias_corr_time_min = {p.bias_corr_time_min:g} s"
    if p.timestamp_jitter >= 0.5 / p.rate_hz:
        return "timestamp_jitter", f"below half a sample period, {0.5 / p.rate_hz:g} s"
    for s in ("gyro", "accel"):
        b = getattr(p, f"{s}_bias_instability")
        if b > 0.0 and flicker_gain(p, s) is None:
            floor = math.sqrt(_white_rw_minimum(p, s)) / BIAS_INSTABILITY_FACTOR
            return (f"{s}_bias_instability",
                    f"0, or above {floor:.4g}: below it the white noise and random walk "
                    "already lie above the Allan floor 0.664 B")
    return None


def _corr_times(p: ImuErrorParams) -> Array:
    """Correlation times of the flicker band [s], log-spaced, both ends included."""
    decades = math.log10(p.bias_corr_time_max / p.bias_corr_time_min)
    n = max(2, int(round(decades * p.bias_processes_per_decade)) + 1)
    return np.logspace(math.log10(p.bias_corr_time_min), math.log10(p.bias_corr_time_max), n)


def _gm_avar(taus: Array, tcs: Array) -> Array:
    """Allan variance of unit-variance Gauss-Markov processes, summed over ``tcs``.

    For autocovariance exp(-|s|/Tc): AVAR = (2u - 3 + 4 e^-u - e^-2u) / u^2, u = tau/Tc.
    """
    u = taus[:, None] / tcs[None, :]
    small = u < 1e-3
    us = np.where(small, 1.0, u)
    exact = (2.0 * us - 3.0 + 4.0 * np.exp(-us) - np.exp(-2.0 * us)) / (us * us)
    return np.asarray(np.sum(np.where(small, 2.0 * u / 3.0, exact), axis=1))


def _sensor(p: ImuErrorParams, sensor: str) -> tuple[float, float, float]:
    if sensor == "gyro":
        return p.gyro_noise_density, p.gyro_bias_instability, p.gyro_random_walk
    if sensor in ("acc", "accel"):
        return p.accel_noise_density, p.accel_bias_instability, p.accel_random_walk
    raise ValueError(f"sensor must be 'gyro' or 'accel', got {sensor!r}")


def _tau_grid(p: ImuErrorParams) -> Array:
    """Where the Allan minimum is sought [s]: 10 samples to 10x the flicker band."""
    return np.logspace(math.log10(10.0 / p.rate_hz), math.log10(10.0 * p.bias_corr_time_max), 800)


def _white_rw_minimum(p: ImuErrorParams, sensor: str) -> float:
    n, _, k = _sensor(p, sensor)
    taus = _tau_grid(p)
    return float(np.min(n * n / taus + k * k * taus / 3.0))


def flicker_gain(p: ImuErrorParams, sensor: str) -> float | None:
    """Standard deviation of each Gauss-Markov process of the flicker band.

    Chosen so that the minimum over tau of the model's Allan deviation
    (white + flicker band + random walk) is 0.664 B.

    Returns:
        The gain [unit], 0 for B = 0, or None if B is too small to be reached.
    """
    n, b, k = _sensor(p, sensor)
    if b == 0.0:
        return 0.0
    taus = _tau_grid(p)
    base = n * n / taus + k * k * taus / 3.0
    shape = _gm_avar(taus, _corr_times(p))
    target = (BIAS_INSTABILITY_FACTOR * b) ** 2
    if np.min(base) >= target:
        return None
    lo, hi = 0.0, target / float(np.min(shape))
    while np.min(base + hi * shape) < target:
        hi *= 2.0
    for _ in range(60):  # bisection on the variance; the minimum grows monotonically with it
        mid = 0.5 * (lo + hi)
        if np.min(base + mid * shape) < target:
            lo = mid
        else:
            hi = mid
    return math.sqrt(0.5 * (lo + hi))


def analytic_allan_variance(p: ImuErrorParams, sensor: str, taus: NDArray[Any]) -> Array:
    """The model's Allan variance (white + flicker band + random walk), no quantization.

    Args:
        p: Parameters.
        sensor: ``"gyro"`` or ``"accel"``.
        taus: Averaging times [s].

    Returns:
        AVAR at ``taus`` [unit^2].
    """
    n, _, k = _sensor(p, sensor)
    t = np.asarray(taus, dtype=np.float64)
    a = flicker_gain(p, sensor)
    if a is None:
        raise ConfigError("ImuErrorParams", f"{sensor}_bias_instability", _sensor(p, sensor)[1],
                          "large enough to show an Allan floor (see validate())")
    return np.asarray(n * n / t + a * a * _gm_avar(t, _corr_times(p)) + k * k * t / 3.0)


@functools.lru_cache(maxsize=8)
def _compiled_sample_function(n: int, cmin: tuple[float, ...], cmax: tuple[float, ...],
                              lsb: tuple[float, ...]) -> ca.Function:
    """:func:`_sample_function` as compiled C (~0.3 us) where possible, once per process."""
    fun = _sample_function(n, np.array(cmin), np.array(cmax), np.array(lsb))
    return compile_c(fun) or fun


def _sample_function(n: int, cmin: Array, cmax: Array, lsb: Array) -> ca.Function:
    """One reading of ``n`` IMUs: (T, gyro, acc, err) -> (readings, sum of the inputs).

    ``T`` (n, 6, 6) maps true values to counts (only its gyro and accel 3x3
    blocks are read), ``err`` (n, 6) is bias + white noise in counts; each
    reading is ``lsb * rint(clip(T true + err, cmin, cmax))``. ``rint`` is
    ``x - remainder(x, 1)`` (round half to even, exact). C's fmin/fmax drop
    NaN, so the NaN check is on the second output, which propagates it.
    """
    tm = ca.SX.sym("t_counts", 36 * n)
    g = ca.SX.sym("gyro", 3 * n)
    a = ca.SX.sym("acc", 3 * n)
    e = ca.SX.sym("err", 6 * n)
    out = []
    for i in range(n):
        x = [g[3 * i + j] for j in range(3)] + [a[3 * i + j] for j in range(3)]
        for r in range(6):
            b = 3 * (r // 3)  # the block of row r
            row = 36 * i + 6 * r
            y = tm[row + b] * x[b] + tm[row + b + 1] * x[b + 1] + tm[row + b + 2] * x[b + 2]
            y = ca.fmax(ca.fmin(y + e[6 * i + r], float(cmax[r])), float(cmin[r]))
            out.append((y - ca.remainder(y, 1.0)) * float(lsb[r]))
    return ca.Function("imu_sample", [tm, g, a, e], [ca.vertcat(*out), ca.sum1(g) + ca.sum1(a)])


class ImuModel:
    """Stateful error model of ``n_imus`` identical-type IMUs.

    Random numbers are drawn ``block_ticks`` at a time into preallocated
    arrays, and one reading is a CasADi function evaluated on bound buffers.

    Args:
        params: Error parameters.
        n_imus: Number of IMUs [-].
        rng: Random generator; every random quantity comes from it, in a fixed
            order, so a seed reproduces the parts and their noise.
        enabled: False gives the ideal sensor: exact pass-through, exact times.
        block_ticks: Ticks drawn per refill [-], a multiple of 10.

    Raises:
        ConfigError: If ``params`` fail :func:`validate`.
    """

    def __init__(self, params: ImuErrorParams, n_imus: int, rng: np.random.Generator,
                 enabled: bool = True, block_ticks: int = 1000) -> None:
        problem = validate(params)
        if problem is not None:
            raise ConfigError("ImuErrorParams", problem[0], getattr(params, problem[0]),
                              problem[1])
        if n_imus < 1:
            raise ConfigError("ImuModel", "n_imus", n_imus, "an integer >= 1")
        if block_ticks < BIAS_DECIMATION or block_ticks % BIAS_DECIMATION:
            raise ConfigError("ImuModel", "block_ticks", block_ticks,
                              f"a positive multiple of {BIAS_DECIMATION}")
        self.params = params
        self.n_imus = n_imus
        self.enabled = enabled
        self._rng = rng
        self._block = block_ticks
        n, p = n_imus, params
        self._dt = 1.0 / p.rate_hz
        self._tick = 0  # ticks sampled so far
        g3, a3 = np.ones(3), np.ones(3)
        self._lsb = np.concatenate([g3 * p.gyro_lsb, a3 * p.accel_lsb])  # (6,)
        bits = np.array([p.gyro_bits] * 3 + [p.accel_bits] * 3, dtype=np.float64)
        self._cmax = 2.0 ** (bits - 1) - 1.0  # two's complement: -2^(b-1) .. 2^(b-1)-1
        self._cmin = -(2.0 ** (bits - 1))
        self._white = np.concatenate([g3 * p.gyro_noise_density, a3 * p.accel_noise_density])
        self._white *= math.sqrt(p.rate_hz)
        dtb = BIAS_DECIMATION * self._dt
        self._rw = np.concatenate([g3 * p.gyro_random_walk, a3 * p.accel_random_walk])
        self._rw *= math.sqrt(dtb)
        gains = [flicker_gain(p, "gyro"), flicker_gain(p, "accel")]
        self._gain = np.concatenate([g3 * (gains[0] or 0.0), a3 * (gains[1] or 0.0)])
        self._tcs = _corr_times(p)
        self._phi = np.exp(-dtb / self._tcs)
        self._drive = np.sqrt(1.0 - self._phi**2)

        # Fixed per part, drawn in this order: turn-on bias, scale and cross-axis.
        on = np.concatenate([g3 * p.gyro_turn_on_bias, a3 * p.accel_turn_on_bias])
        self._turn_on = rng.uniform(-1.0, 1.0, (n, 6)) * on
        t_mat = np.zeros((n, 6, 6))
        for s, (scale, cross) in enumerate(((p.gyro_scale_error, p.gyro_cross_axis),
                                            (p.accel_scale_error, p.accel_cross_axis))):
            e = rng.uniform(-1.0, 1.0, (n, 3, 3)) * cross
            e[:, range(3), range(3)] = rng.uniform(-1.0, 1.0, (n, 3)) * scale
            t_mat[:, 3 * s : 3 * s + 3, 3 * s : 3 * s + 3] = np.eye(3) + e
        self._t_mat = t_mat
        self._t_counts = t_mat / self._lsb[None, :, None]  # true [SI] -> counts
        # Bias processes start in their stationary distribution; the walk at 0.
        self._gm = rng.standard_normal((n, 6, len(self._tcs)))
        self._walk = np.zeros((n, 6))

        nb = block_ticks
        self._bias = np.empty((nb, n, 6))  # total bias [SI]
        self._err = np.empty((nb, n, 6))  # bias + white noise [counts]
        self._jit = np.empty((nb, n))  # timestamp error [s]
        self._k = 0  # next row of the block
        self._jit_flat: list[float] = []
        # one reading as a (compiled) CasADi function on bound buffers (~0.3 us,
        # 2 us in CasADi's VM, against ~10 us of numpy calls); the true values
        # come from _g_in/_a_in or bind()
        self._fun = _compiled_sample_function(n, tuple(self._cmin.tolist()),
                                              tuple(self._cmax.tolist()),
                                              tuple(self._lsb.tolist()))
        self._sbuf, self._seval = self._fun.buffer()
        self._g_in = np.zeros(3 * n)
        self._a_in = np.zeros(3 * n)
        self._reading = np.zeros(6 * n)
        self._insum = np.zeros(1)
        self._bound: tuple[Any, Any] | None = None
        self._err_view = memoryview(b"")
        self._set_arg = self._sbuf.set_arg
        self._set_arg(0, memoryview(self._t_counts.reshape(-1)))  # type: ignore[call-arg,arg-type]
        self._set_arg(1, memoryview(self._g_in))  # type: ignore[call-arg,arg-type]
        self._set_arg(2, memoryview(self._a_in))  # type: ignore[call-arg,arg-type]
        self._sbuf.set_res(0, memoryview(self._reading))  # type: ignore[call-arg,arg-type]
        self._sbuf.set_res(1, memoryview(self._insum))  # type: ignore[call-arg,arg-type]
        self._refill()

    def bind(self, gyro_true: Array, acc_true: Array) -> None:
        """Read the true values of :meth:`sample_bound` from these arrays.

        Args:
            gyro_true: (n, 3) C-contiguous float64, e.g. a view of MuJoCo's
                ``sensordata``; read at every :meth:`sample_bound` [rad/s].
            acc_true: (n, 3) C-contiguous float64 [m/s^2].

        Raises:
            ValueError: On another shape, type or layout.
        """
        n = self.n_imus
        for a in (gyro_true, acc_true):
            if a.shape != (n, 3) or a.dtype != np.float64 or not a.flags.c_contiguous:
                raise ValueError(f"bind wants C-contiguous float64 ({n}, 3) arrays")
        self._set_arg(1, memoryview(gyro_true.reshape(-1)))  # type: ignore[call-arg,arg-type]
        self._set_arg(2, memoryview(acc_true.reshape(-1)))  # type: ignore[call-arg,arg-type]
        self._bound = (gyro_true, acc_true)

    @property
    def true_gyro_bias(self) -> Array:
        """Total gyro bias of every IMU at the last sample (n, 3) [rad/s]."""
        if not self.enabled:
            return np.zeros((self.n_imus, 3))
        return self._bias[max(self._k - 1, 0), :, :3].copy()

    @property
    def true_accel_bias(self) -> Array:
        """Total accelerometer bias of every IMU at the last sample (n, 3) [m/s^2]."""
        if not self.enabled:
            return np.zeros((self.n_imus, 3))
        return self._bias[max(self._k - 1, 0), :, 3:].copy()

    @property
    def misalignment(self) -> Array:
        """Per IMU, the matrices T (I + scale + cross-axis) (n, 2, 3, 3): gyro, accel [-]."""
        t = self._t_mat
        return np.stack([t[:, :3, :3], t[:, 3:, 3:]], axis=1)

    def _refill(self) -> None:
        """Draw the next block of bias, white noise and jitter."""
        n, nb = self.n_imus, self._block
        ns = nb // BIAS_DECIMATION
        rng = self._rng
        flick = np.zeros((ns, n, 6))
        w = rng.standard_normal((len(self._tcs), ns, n, 6))
        for j in range(len(self._tcs)):
            phi = self._phi[j]
            x = lfilter([self._drive[j]], [1.0, -phi], w[j], axis=0,
                        zi=phi * self._gm[None, :, :, j])[0]
            self._gm[:, :, j] = x[-1]
            flick += x
        walk = np.cumsum(rng.standard_normal((ns, n, 6)) * self._rw, axis=0) + self._walk
        self._walk = walk[-1].copy()
        slow = self._turn_on + flick * self._gain + walk
        self._bias[:] = np.repeat(slow, BIAS_DECIMATION, axis=0)
        rng.standard_normal((nb, n, 6), out=self._err)
        self._err *= self._white
        self._err += self._bias
        self._err /= self._lsb
        rng.standard_normal((nb, n), out=self._jit)
        self._jit *= self.params.timestamp_jitter
        self._jit_flat = self._jit.reshape(-1).tolist()
        self._err_view = memoryview(self._err.reshape(-1))  # type: ignore[arg-type]
        self._k = 0

    def sample(self, t: float, gyro_true: NDArray[Any], acc_true: NDArray[Any]
               ) -> tuple[ImuSample, ...]:
        """One 1 kHz reading of every IMU.

        Args:
            t: Nominal sample time [s].
            gyro_true: True angular rate of each IMU, in its frame (n, 3) [rad/s].
            acc_true: True specific force, gravity included (n, 3) [m/s^2].

        Returns:
            One sample per IMU, in index order.

        Raises:
            SimulationError: If a true value is NaN (a diverged plant).
        """
        if not self.enabled:
            g = np.asarray(gyro_true, dtype=np.float64).tolist()
            a = np.asarray(acc_true, dtype=np.float64).tolist()
            return tuple(ImuSample(i, t, tuple(g[i]), tuple(a[i])) for i in range(self.n_imus))
        if self._bound is not None:  # back to the own input buffers
            self._set_arg(1, memoryview(self._g_in))  # type: ignore[call-arg,arg-type]
            self._set_arg(2, memoryview(self._a_in))  # type: ignore[call-arg,arg-type]
            self._bound = None
        self._g_in.reshape(-1, 3)[:] = gyro_true
        self._a_in.reshape(-1, 3)[:] = acc_true
        return self._read(t)

    def sample_bound(self, t: float) -> tuple[ImuSample, ...]:
        """:meth:`sample` of the arrays given to :meth:`bind` (no copy).

        Raises:
            SimulationError: If a true value is NaN, or nothing was bound.
        """
        if self._bound is None or not self.enabled:
            if self._bound is None:
                raise SimulationError("ImuModel.sample_bound before bind()")
            return self.sample(t, *self._bound)
        return self._read(t)

    def _read(self, t: float) -> tuple[ImuSample, ...]:
        if self._k == self._block:
            self._refill()
        k = self._k
        n = self.n_imus
        self._set_arg(3, self._err_view[6 * n * k : 6 * n * (k + 1)])  # type: ignore[call-arg,arg-type]
        self._seval()
        s = self._insum[0]
        if s != s:  # NaN survives the sum (inf cannot be read: it is clipped)
            raise SimulationError(f"IMU model got a NaN true value at t = {t:g} s")
        r = self._reading.tolist()
        jit = self._jit_flat
        self._k = k + 1
        self._tick += 1
        # tuple.__new__ skips NamedTuple's Python-level __new__ (hot path).
        new = tuple.__new__
        return tuple([
            new(ImuSample, (i, t + jit[n * k + i], (r[6 * i], r[6 * i + 1], r[6 * i + 2]),
                            (r[6 * i + 3], r[6 * i + 4], r[6 * i + 5])))
            for i in range(n)
        ])

    def simulate(self, t0: float, gyro_true: NDArray[Any], acc_true: NDArray[Any]
                 ) -> tuple[Array, Array, Array]:
        """Many consecutive 1 kHz readings at once (the same stream as :meth:`sample`).

        Args:
            t0: Nominal time of the first reading [s].
            gyro_true: True angular rates (m, n, 3) [rad/s].
            acc_true: True specific forces (m, n, 3) [m/s^2].

        Returns:
            ``(t, gyro, acc)``: sample times (m, n) [s], readings (m, n, 3)
            [rad/s] and (m, n, 3) [m/s^2].
        """
        g_in = np.asarray(gyro_true, dtype=np.float64)
        a_in = np.asarray(acc_true, dtype=np.float64)
        m, n = g_in.shape[0], self.n_imus
        if g_in.shape != (m, n, 3) or a_in.shape != (m, n, 3):
            raise SimulationError(f"simulate expects (m, {n}, 3) arrays, got {g_in.shape} and "
                                  f"{a_in.shape}")
        t = t0 + np.arange(m)[:, None] * self._dt + np.zeros((1, n))
        if not self.enabled:
            return t, g_in.copy(), a_in.copy()
        y = np.empty((m, n, 6))
        done = 0
        while done < m:
            if self._k == self._block:
                self._refill()
            c = min(m - done, self._block - self._k)
            sl = slice(done, done + c)
            ks = slice(self._k, self._k + c)
            ys = y[sl]
            ys[:] = self._err[ks]
            tc = self._t_counts
            for j in range(3):  # T @ true as 3 broadcast products (einsum is slow here)
                ys[:, :, :3] += tc[None, :, :3, j] * g_in[sl, :, j, None]
                ys[:, :, 3:] += tc[None, :, 3:, 3 + j] * a_in[sl, :, j, None]
            t[sl] += self._jit[ks]
            self._k += c
            done += c
        self._tick += m
        np.clip(y, self._cmin, self._cmax, out=y)
        np.rint(y, out=y)
        y *= self._lsb
        return t, y[..., :3], y[..., 3:]
