"""Overlapping Allan deviation, and the Allan check of the simulated IMU.

Conventions (IEEE Std 952-1997, Annex C), for a rate signal (gyro [rad/s] or
accelerometer [m/s^2]) sampled at ``fs``:

- Allan variance ``AVAR(tau) = <(ybar_{k+1} - ybar_k)^2> / 2`` of adjacent
  ``tau``-averages, estimated with fully overlapping clusters from the
  integrated signal (the "phase") ``theta``.
- White noise of density ``N`` (rate random walk in angle: ARW/VRW) gives
  ``AVAR = N^2 / tau``: the -1/2 slope; ``N`` is that line read at tau = 1 s.
- Flicker (bias instability ``B``) gives the flat bottom,
  ``ADEV = sqrt(2 ln 2 / pi) B = 0.664 B``: ``B`` is read as the minimum / 0.664.
- Rate random walk ``K`` gives ``AVAR = K^2 tau / 3``: the +1/2 slope.

:func:`imu_allan_check` runs static data through the simulated IMU and reads
these back, so plant-check can report measured / configured for each.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hardware.errors import DataError
from hardware.sim.imu_model import (
    BIAS_INSTABILITY_FACTOR,
    ImuErrorParams,
    ImuModel,
    analytic_allan_variance,
)

Array = NDArray[np.float64]

#: tau window [s] in which the white-noise (-1/2 slope) line is fitted: short
#: enough that bias terms are negligible, long enough to average many samples.
NOISE_TAU_WINDOW = (0.005, 0.05)

#: Smallest number of independent clusters (record length / tau) for a tau to
#: be used in the bias-instability reading; beyond it the estimate is too noisy.
MIN_CLUSTERS = 10


def _cluster_sizes(n: int, fs: float, taus: Array | None, per_decade: int = 10) -> NDArray[Any]:
    """Integer cluster sizes m (samples) for the requested taus."""
    m_max = (n - 1) // 2
    if m_max < 1:
        raise DataError(f"Allan deviation needs at least 3 samples, got {n}")
    if taus is None:
        decades = math.log10(m_max)
        ms = np.unique(np.round(np.logspace(0, decades, int(decades * per_decade) + 1)))
        return ms.astype(np.int64)
    t = np.asarray(taus, dtype=np.float64).ravel()
    if t.size == 0 or not np.all(np.isfinite(t)):
        raise DataError(f"taus must be a non-empty list of finite times [s], got {taus!r}")
    ms = np.round(t * fs).astype(np.int64)
    if ms.min() < 1 or ms.max() > m_max:
        raise DataError(
            f"taus must lie in [{1.0 / fs:g}, {m_max / fs:g}] s for {n} samples at {fs:g} Hz, "
            f"got [{t.min():g}, {t.max():g}]"
        )
    return np.unique(ms)


def avar_from_phase(theta: Array, tau0: float, ms: NDArray[Any]) -> Array:
    """Overlapping Allan variance from the integrated signal.

    Args:
        theta: Integrated signal (N+1,) or (N+1, k), ``theta[0] = 0``, sampled
            every ``tau0`` [signal unit * s].
        tau0: Spacing of ``theta`` [s].
        ms: Cluster sizes, in samples of ``theta``, each <= (N) / 2 [-].

    Returns:
        Allan variance (len(ms),) or (len(ms), k) [signal unit^2].
    """
    out = np.empty((len(ms),) + theta.shape[1:])
    for i, m in enumerate(ms):
        m = int(m)
        d = theta[2 * m :] - 2.0 * theta[m:-m] + theta[: -2 * m]
        tau = m * tau0
        out[i] = np.einsum("i...,i...->...", d, d) / (2.0 * tau * tau * d.shape[0])
    return out


def allan_deviation(
    x: NDArray[Any], fs: float, taus: NDArray[Any] | None = None
) -> tuple[Array, Array]:
    """Overlapping Allan deviation of a rate signal.

    Args:
        x: Samples (N,) or (N, k), one column per channel [unit].
        fs: Sample rate [Hz].
        taus: Averaging times [s]; each is rounded to a whole number of
            samples. Default: about 10 per decade from 1/fs to (N-1)/(2 fs).

    Returns:
        ``(taus, adev)``: the averaging times actually used (len M,) [s] and
        the Allan deviation (M,) or (M, k) [unit].

    Raises:
        DataError: On non-finite samples, a bad rate, or taus out of range.
    """
    a = np.asarray(x, dtype=np.float64)
    if a.ndim not in (1, 2):
        raise DataError(f"x must be (N,) or (N, k), got shape {a.shape}")
    if not (math.isfinite(fs) and fs > 0.0):
        raise DataError(f"fs must be a positive sample rate [Hz], got {fs!r}")
    if not np.all(np.isfinite(a)):
        raise DataError(f"x holds {int(np.sum(~np.isfinite(a)))} non-finite samples")
    ms = _cluster_sizes(a.shape[0], fs, taus)
    theta = np.zeros((a.shape[0] + 1,) + a.shape[1:])
    # Removing the mean first keeps the cumulative sum well conditioned.
    np.cumsum((a - a.mean(axis=0)) / fs, axis=0, out=theta[1:])
    avar = avar_from_phase(theta, 1.0 / fs, ms)
    return ms / fs, np.sqrt(avar)


def read_noise_density(taus: Array, adev: Array, window: tuple[float, float] = NOISE_TAU_WINDOW
                       ) -> float:
    """White-noise density: the -1/2 slope line fitted in ``window``, read at 1 s.

    Args:
        taus: Averaging times [s].
        adev: Allan deviation at ``taus`` [unit].
        window: tau range of the fit [s].

    Returns:
        N [unit/sqrt(Hz)], i.e. [unit * sqrt(s)].
    """
    sel = (taus >= window[0]) & (taus <= window[1])
    if not np.any(sel):
        raise DataError(f"no tau in the noise-density window {window} s")
    # Least squares in log-log with the slope fixed at -1/2: a geometric mean.
    return float(np.exp(np.mean(np.log(adev[sel] * np.sqrt(taus[sel])))))


def read_bias_instability(taus: Array, adev: Array, tau_max: float) -> tuple[float, float]:
    """Bias instability: the Allan minimum over tau <= ``tau_max``, divided by 0.664.

    Returns:
        ``(B, tau_at_min)`` [unit], [s].
    """
    sel = taus <= tau_max
    i = int(np.argmin(np.where(sel, adev, np.inf)))
    return float(adev[i] / BIAS_INSTABILITY_FACTOR), float(taus[i])


def imu_allan_check(
    params: ImuErrorParams,
    seconds: float = 2000.0,
    seed: int = 0,
    n_imus: int = 3,
) -> dict[str, float]:
    """Read noise density and bias instability back from simulated static data.

    Every IMU sits still and upright (gyro 0, specific force (0, 0, g)) for
    ``seconds``; the full error model runs (turn-on bias, scale, misalignment,
    saturation, quantization). The Allan variance is averaged over the
    3 axes of ``n_imus`` IMUs (independent, identically configured channels),
    then read as in the module docstring: N from the -1/2 slope line fitted
    at tau in ``NOISE_TAU_WINDOW`` and read at 1 s (at tau = 1 s itself the
    bias terms already add about 9 % at the defaults), B as the minimum over
    tau <= seconds / 10 (at least 10 clusters), divided by 0.664.
    At the defaults, over seeds 0-4, the ratios are 1.02 (gyro N, of which
    quantization is 2 %), 1.00 (accel N) and 1.00 +- 0.02 (gyro B).

    Args:
        params: The configured IMU errors.
        seconds: Simulated length [s]; 2000 s gives ratios within a few
            percent of 1 at the datasheet defaults.
        seed: Random seed [-].
        n_imus: Simulated IMUs [-].

    Returns:
        ``gyro_noise_density_ratio``, ``accel_noise_density_ratio``,
        ``gyro_bias_instability_ratio``, ``accel_bias_instability_ratio``
        (measured / configured [-]), the measured and configured values
        (``*_measured``, ``*_configured``) in SI units, and the tau [s] of
        each measured and model minimum (``*_tau``, ``*_model_tau``).
    """
    fs = params.rate_hz
    n_ticks = int(round(seconds * fs))
    decim = 10  # theta kept every 10 ticks for long taus; exact phase, fewer overlaps
    n_short = min(n_ticks, int(round(20.0 * fs)))  # full-rate part for the -1/2 slope
    if n_ticks < 2 * decim * MIN_CLUSTERS or n_ticks % decim:
        raise DataError(f"seconds must give a multiple of {decim} ticks and at least "
                        f"{2 * decim * MIN_CLUSTERS}, got {seconds!r} s")
    block = 50_000
    model = ImuModel(params, n_imus, np.random.default_rng(seed), block_ticks=block)
    gyro_true = np.zeros((block, n_imus, 3))
    acc_true = np.zeros((block, n_imus, 3))
    acc_true[..., 2] = 9.80665

    k = 3 * n_imus
    th_long = {s: np.zeros((n_ticks // decim + 1, k)) for s in ("gyro", "acc")}
    short = {s: np.empty((n_short, k)) for s in ("gyro", "acc")}
    run = {s: np.zeros(k) for s in ("gyro", "acc")}
    mean: dict[str, Array] = {}
    done = 0
    while done < n_ticks:
        m = min(block, n_ticks - done)
        _, g, a = model.simulate(done / fs, gyro_true[:m], acc_true[:m])
        for s, y in (("gyro", g), ("acc", a)):
            y2 = y.reshape(m, k)
            if s not in mean:
                mean[s] = y2.mean(axis=0)  # conditioning only; AVAR ignores offsets
            if done < n_short:
                c = min(m, n_short - done)
                short[s][done : done + c] = y2[:c]
            th = np.cumsum((y2 - mean[s]) / fs, axis=0) + run[s]
            run[s] = th[-1]
            th_long[s][done // decim + 1 : (done + m) // decim + 1] = th[decim - 1 :: decim]
        done += m

    out: dict[str, float] = {}
    for s, name in (("gyro", "gyro"), ("acc", "accel")):
        lo, hi = NOISE_TAU_WINDOW
        taus_s, adev_s = allan_deviation(short[s], fs, np.logspace(math.log10(lo),
                                                                   math.log10(hi), 11))
        avar_short = np.mean(adev_s**2, axis=1)
        n_meas = read_noise_density(taus_s, np.sqrt(avar_short))
        tau0 = decim / fs
        n_th = th_long[s].shape[0] - 1
        ms = np.unique(np.round(np.logspace(0, math.log10(n_th // 2), 80))).astype(np.int64)
        avar_long = np.mean(avar_from_phase(th_long[s], tau0, ms), axis=1)
        taus_l = (ms * tau0).astype(np.float64)
        b_meas, b_tau = read_bias_instability(taus_l, np.sqrt(avar_long), seconds / MIN_CLUSTERS)
        n_cfg = params.gyro_noise_density if s == "gyro" else params.accel_noise_density
        b_cfg = params.gyro_bias_instability if s == "gyro" else params.accel_bias_instability
        model_tau = _model_minimum_tau(params, s)
        out[f"{name}_noise_density_measured"] = n_meas
        out[f"{name}_noise_density_configured"] = n_cfg
        out[f"{name}_noise_density_ratio"] = n_meas / n_cfg
        out[f"{name}_bias_instability_measured"] = b_meas
        out[f"{name}_bias_instability_configured"] = b_cfg
        out[f"{name}_bias_instability_ratio"] = b_meas / b_cfg
        out[f"{name}_bias_instability_tau"] = b_tau
        out[f"{name}_bias_instability_model_tau"] = model_tau
    out["seconds"] = float(seconds)
    out["n_imus"] = float(n_imus)
    return out


def _model_minimum_tau(params: ImuErrorParams, sensor: str) -> float:
    """Where the model's analytic Allan deviation has its minimum [s]."""
    taus = np.logspace(-2, 4, 2000)
    return float(taus[int(np.argmin(analytic_allan_variance(params, sensor, taus)))])
