"""Overlapping Allan deviation against closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import lfilter

from hardware.errors import DataError
from hardware.sim.allan import allan_deviation, read_bias_instability, read_noise_density
from hardware.sim.imu_model import _gm_avar


def slope(taus: np.ndarray, adev: np.ndarray) -> float:
    return float(np.polyfit(np.log(taus), np.log(adev), 1)[0])


def test_white_noise_has_minus_half_slope_and_density() -> None:
    fs, sigma = 100.0, 0.3
    x = np.random.default_rng(0).normal(0.0, sigma, (200_000, 4))
    taus, adev = allan_deviation(x, fs, np.logspace(-1.5, 1.5, 13))
    avg = np.sqrt(np.mean(adev**2, axis=1))
    assert slope(taus, avg) == pytest.approx(-0.5, abs=0.02)
    # AVAR = sigma^2 / (fs tau): N = sigma / sqrt(fs) at tau = 1 s. At tau <= 1 s there are
    # >= 500 clusters per channel, 4 channels: relative error < 2 %; 4 % is a wide bound.
    n = read_noise_density(taus, avg, (0.03, 1.0))
    assert n / (sigma / math.sqrt(fs)) == pytest.approx(1.0, abs=0.04)


def test_rate_random_walk_has_plus_half_slope() -> None:
    fs, k = 100.0, 0.01
    w = np.random.default_rng(1).normal(size=(400_000, 4))
    x = np.cumsum(w * k / math.sqrt(fs), axis=0)
    taus, adev = allan_deviation(x, fs, np.logspace(0, 2, 9))
    avg = np.sqrt(np.mean(adev**2, axis=1))
    assert slope(taus, avg) == pytest.approx(0.5, abs=0.05)
    # AVAR = K^2 tau / 3; at tau <= 100 s there are >= 40 clusters x 4 channels.
    assert np.allclose(avg / (k * np.sqrt(taus / 3.0)), 1.0, atol=0.15)


def test_ramp_closed_form_and_offset_is_ignored() -> None:
    # A rate ramping at r: adjacent tau-averages differ by r tau, so ADEV = r tau / sqrt(2).
    fs, r = 50.0, 0.2
    x = 7.0 + r * np.arange(10_000) / fs
    taus, adev = allan_deviation(x, fs, np.array([0.02, 1.0, 10.0, 50.0]))
    assert np.allclose(adev, r * taus / math.sqrt(2.0), rtol=1e-6)
    _, zero = allan_deviation(np.full(1000, 3.0), fs)
    assert np.all(zero == 0.0)


def test_gauss_markov_matches_closed_form() -> None:
    # A unit-variance first-order Gauss-Markov process, Tc = 1 s, against
    # AVAR = (2u - 3 + 4e^-u - e^-2u) / u^2 (the formula the flicker band is built on).
    fs, tc = 100.0, 1.0
    phi = math.exp(-1.0 / (fs * tc))
    rng = np.random.default_rng(2)
    w = rng.normal(size=(400_000, 6)) * math.sqrt(1 - phi**2)
    x = lfilter([1.0], [1.0, -phi], w, axis=0, zi=phi * rng.normal(size=(1, 6)))[0]
    taus = np.array([0.1, 0.3, 1.0, 3.0, 10.0])
    _, adev = allan_deviation(x, fs, taus)
    avg = np.sqrt(np.mean(adev**2, axis=1))
    model = np.sqrt(_gm_avar(taus, np.array([tc])))
    # The discrete process differs from the continuous one by O(1/(fs tc)) = 1 %.
    assert np.allclose(avg / model, 1.0, atol=0.06)


def test_columns_are_independent_channels_and_taus_are_whole_samples() -> None:
    x = np.random.default_rng(3).normal(size=(5000, 2))
    taus, both = allan_deviation(x, 200.0, np.array([0.0123, 0.5]))
    assert np.allclose(taus * 200.0, np.round(taus * 200.0))
    _, one = allan_deviation(x[:, 1], 200.0, np.array([0.0123, 0.5]))
    assert np.allclose(both[:, 1], one)
    t_default, a_default = allan_deviation(x[:, 0], 200.0)
    assert t_default[0] == pytest.approx(1 / 200.0) and t_default[-1] <= 5000 / 2 / 200.0
    assert np.all(np.diff(t_default) > 0) and a_default.shape == t_default.shape


def test_bias_instability_reading_is_minimum_over_0664() -> None:
    taus = np.array([1.0, 10.0, 100.0, 1000.0])
    adev = np.array([3.0, 1.0, 2.0, 0.5])
    b, tau = read_bias_instability(taus, adev, tau_max=200.0)  # 1000 s excluded
    assert tau == 10.0 and b == pytest.approx(1.0 / math.sqrt(2 * math.log(2) / math.pi))


@pytest.mark.parametrize(
    ("x", "fs", "taus"),
    [
        (np.array([1.0, np.nan, 2.0, 3.0]), 10.0, None),
        (np.zeros(100), 0.0, None),
        (np.zeros(100), 10.0, np.array([100.0])),
        (np.zeros(2), 10.0, None),
        (np.zeros((3, 3, 3)), 10.0, None),
    ],
)
def test_bad_input_raises_data_error(x: np.ndarray, fs: float, taus: np.ndarray | None) -> None:
    with pytest.raises(DataError):
        allan_deviation(x, fs, taus)
