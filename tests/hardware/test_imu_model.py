"""The simulated IMU error model: each error term, the config reader, the Allan read-back."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from hardware.errors import ConfigError, SimulationError
from hardware.schema import Table
from hardware.sim.allan import imu_allan_check
from hardware.sim.imu_model import (
    BIAS_INSTABILITY_FACTOR,
    ImuErrorParams,
    ImuModel,
    analytic_allan_variance,
    imu_params_from_table,
)

G = 9.80665
DEFAULT = ImuErrorParams()
# Only white noise: no bias terms, no scale/cross-axis, 32-bit words (LSB ~ 1e-8 rad/s).
WHITE_ONLY = replace(
    DEFAULT, gyro_bias_instability=0.0, accel_bias_instability=0.0, gyro_random_walk=0.0,
    accel_random_walk=0.0, gyro_turn_on_bias=0.0, accel_turn_on_bias=0.0,
    gyro_scale_error=0.0, accel_scale_error=0.0, gyro_cross_axis=0.0, accel_cross_axis=0.0,
    gyro_bits=32, accel_bits=32, timestamp_jitter=0.0,
)
# No random error at all: only the deterministic chain (T, saturation, quantization).
NOISELESS = replace(WHITE_ONLY, gyro_noise_density=0.0, accel_noise_density=0.0)


def static(m: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    g = np.zeros((m, n, 3))
    a = np.zeros((m, n, 3))
    a[..., 2] = G
    return g, a


def test_white_noise_std_matches_density() -> None:
    # Per-sample std of discrete white noise of Allan density N at fs is N sqrt(fs)
    # (AVAR = sigma^2 / (fs tau) = N^2 / tau). 9 x 20000 samples: the std's relative
    # standard error is 1/sqrt(2 * 180000) = 0.17 %, so 1 % is about 6 sigma.
    m = ImuModel(WHITE_ONLY, 3, np.random.default_rng(1))
    g, a = static(20000, 3)
    _, yg, ya = m.simulate(0.0, g, a)
    fs = DEFAULT.rate_hz
    assert np.std(yg) / (DEFAULT.gyro_noise_density * math.sqrt(fs)) == pytest.approx(1, abs=0.01)
    assert np.std(ya - a) / (DEFAULT.accel_noise_density * math.sqrt(fs)) == pytest.approx(
        1, abs=0.01)
    assert abs(np.mean(yg)) < 5 * np.std(yg) / math.sqrt(yg.size)


def test_allan_read_back_within_ten_percent() -> None:
    r = imu_allan_check(DEFAULT, seconds=2000.0, seed=0)
    for key in ("gyro_noise_density_ratio", "accel_noise_density_ratio",
                "gyro_bias_instability_ratio"):
        assert r[key] == pytest.approx(1.0, abs=0.1), key
    assert r["gyro_noise_density_configured"] == DEFAULT.gyro_noise_density
    assert r["gyro_bias_instability_measured"] == pytest.approx(
        r["gyro_bias_instability_ratio"] * DEFAULT.gyro_bias_instability)


def test_flicker_gain_puts_the_allan_minimum_at_0664_b() -> None:
    taus = np.logspace(-2, 3.5, 3000)
    pairs = (("gyro", DEFAULT.gyro_bias_instability), ("accel", DEFAULT.accel_bias_instability))
    for s, b in pairs:
        adev = np.sqrt(analytic_allan_variance(DEFAULT, s, taus))
        assert adev.min() / (BIAS_INSTABILITY_FACTOR * b) == pytest.approx(1.0, abs=2e-3)


def test_saturation_clips_at_full_scale() -> None:
    m = ImuModel(DEFAULT, 3, np.random.default_rng(2))
    g = np.array([[100.0, -100.0, 0.0]] * 3)
    a = np.array([[1000.0, -1000.0, 0.0]] * 3)
    for s in m.sample(0.0, g, a):
        assert s.gyro[0] == pytest.approx(DEFAULT.gyro_range - DEFAULT.gyro_lsb, rel=1e-12)
        assert s.gyro[1] == pytest.approx(-DEFAULT.gyro_range, rel=1e-12)
        assert s.acc[0] == pytest.approx(DEFAULT.accel_range - DEFAULT.accel_lsb, rel=1e-12)
        assert s.acc[1] == pytest.approx(-DEFAULT.accel_range, rel=1e-12)
        # The unsaturated axis sees only cross-axis leakage and bias.
        assert abs(s.gyro[2]) <= 200.0 * DEFAULT.gyro_cross_axis + DEFAULT.gyro_turn_on_bias + 0.01
        assert abs(s.gyro[2]) < DEFAULT.gyro_range - DEFAULT.gyro_lsb


def test_outputs_are_whole_lsbs_and_steps_are_one_lsb() -> None:
    p = replace(NOISELESS, gyro_bits=16, accel_bits=16)
    m = ImuModel(p, 1, np.random.default_rng(3))
    ramp = np.linspace(-0.05, 0.05, 4001)
    g = np.zeros((ramp.size, 1, 3))
    g[:, 0, 0] = ramp
    _, a = static(ramp.size, 1)
    _, yg, ya = m.simulate(0.0, g, a)
    counts = yg[:, 0, 0] / p.gyro_lsb
    assert np.allclose(counts, np.round(counts), atol=1e-9)
    steps = np.diff(np.unique(yg[:, 0, 0]))
    assert np.allclose(steps, p.gyro_lsb, rtol=1e-9)
    assert np.max(np.abs(yg[:, 0, 0] - ramp)) <= 0.5 * p.gyro_lsb * (1 + 1e-9)
    acc_counts = ya / p.accel_lsb
    assert np.allclose(acc_counts, np.round(acc_counts), atol=1e-9)
    # With the default model (noise, biases) the outputs are whole LSBs as well.
    md = ImuModel(DEFAULT, 3, np.random.default_rng(4))
    s = md.sample(0.0, np.zeros((3, 3)), static(1, 3)[1][0])
    c = np.array([x.gyro for x in s]) / DEFAULT.gyro_lsb
    assert np.allclose(c, np.round(c), atol=1e-9)


def test_turn_on_bias_differs_per_imu_and_reproduces_with_seed() -> None:
    p = replace(NOISELESS, gyro_turn_on_bias=DEFAULT.gyro_turn_on_bias,
                accel_turn_on_bias=DEFAULT.accel_turn_on_bias)
    b1 = ImuModel(p, 3, np.random.default_rng(7)).true_gyro_bias
    b2 = ImuModel(p, 3, np.random.default_rng(7)).true_gyro_bias
    b3 = ImuModel(p, 3, np.random.default_rng(8)).true_gyro_bias
    assert np.array_equal(b1, b2)
    assert not np.allclose(b1, b3)
    assert len({tuple(r) for r in b1.round(12)}) == 3  # every IMU its own part
    assert np.all(np.abs(b1) <= p.gyro_turn_on_bias)
    # The static output is that bias, quantized.
    m = ImuModel(p, 3, np.random.default_rng(7))
    _, yg, _ = m.simulate(0.0, *static(10, 3))
    assert np.allclose(yg, b1[None], atol=1e-7)


def test_scale_and_misalignment_are_a_fixed_matrix() -> None:
    p = replace(NOISELESS, gyro_scale_error=0.005, gyro_cross_axis=0.0125,
                accel_scale_error=0.005, accel_cross_axis=0.01)
    m = ImuModel(p, 3, np.random.default_rng(9))
    rng = np.random.default_rng(10)
    u = rng.normal(size=(200, 3, 3))
    _, a = static(200, 3)
    _, y, _ = m.simulate(0.0, u, a)
    # Columns from unit inputs: T e_j.
    eye = np.broadcast_to(np.eye(3)[:, None, :], (3, 3, 3)).copy()
    _, cols, _ = m.simulate(0.0, eye, a[:3])
    t_est = np.transpose(cols, (1, 2, 0))  # (imu, out axis, in axis)
    assert np.allclose(y, np.einsum("nij,tnj->tni", t_est, u), atol=1e-7)  # linear, fixed
    off = t_est - np.eye(3)
    diag = np.einsum("nii->ni", off)
    assert np.all(np.abs(diag) <= p.gyro_scale_error + 1e-7)
    cross = off - np.einsum("ni,ij->nij", diag, np.eye(3))
    assert np.all(np.abs(cross) <= p.gyro_cross_axis + 1e-7)
    assert np.max(np.abs(off)) > 1e-3  # not the identity
    assert np.allclose(t_est, m.misalignment[:, 0], atol=1e-7)


def test_disabled_is_exact_pass_through() -> None:
    m = ImuModel(DEFAULT, 3, np.random.default_rng(11), enabled=False)
    g = np.random.default_rng(12).normal(size=(3, 3))
    a = np.random.default_rng(13).normal(size=(3, 3))
    out = m.sample(0.123, g, a)
    assert [s.imu for s in out] == [0, 1, 2]
    assert all(s.t == 0.123 for s in out)
    assert np.array_equal(np.array([s.gyro for s in out]), g)
    assert np.array_equal(np.array([s.acc for s in out]), a)
    assert np.array_equal(m.true_gyro_bias, np.zeros((3, 3)))


def test_sample_and_simulate_draw_the_same_stream() -> None:
    m1 = ImuModel(DEFAULT, 3, np.random.default_rng(14))
    m2 = ImuModel(DEFAULT, 3, np.random.default_rng(14))
    g, a = static(2500, 3)  # crosses two block refills
    per_tick = [m1.sample(k * 1e-3, g[k], a[k]) for k in range(2500)]
    t, yg, ya = m2.simulate(0.0, g, a)
    assert np.array_equal(np.array([[s.gyro for s in tick] for tick in per_tick]), yg)
    assert np.array_equal(np.array([[s.acc for s in tick] for tick in per_tick]), ya)
    assert np.allclose(np.array([[s.t for s in tick] for tick in per_tick]), t, atol=1e-12)


def test_timestamp_jitter_keeps_the_nominal_grid() -> None:
    m = ImuModel(DEFAULT, 3, np.random.default_rng(15))
    t, _, _ = m.simulate(5.0, *static(20000, 3))
    nominal = 5.0 + np.arange(20000)[:, None] * 1e-3
    e = t - nominal
    # 60000 draws: std relative error 0.3 %; 3 % is 10 sigma. No drift: the mean is ~0.
    assert np.std(e) / DEFAULT.timestamp_jitter == pytest.approx(1.0, abs=0.03)
    assert abs(np.mean(e)) < 5 * DEFAULT.timestamp_jitter / math.sqrt(e.size)
    assert np.all(np.diff(t, axis=0) > 0)


def test_true_gyro_bias_is_the_bias_in_the_output() -> None:
    # Static gyro output minus the reported bias is white noise plus quantization.
    m = ImuModel(DEFAULT, 3, np.random.default_rng(16))
    z, acc = np.zeros((3, 3)), static(1, 3)[1][0]
    res = []
    biases = []
    for k in range(3000):
        s = m.sample(k * 1e-3, z, acc)
        biases.append(m.true_gyro_bias)
        res.append(np.array([x.gyro for x in s]) - biases[-1])
    r = np.array(res)
    sigma = math.hypot(DEFAULT.gyro_noise_density * math.sqrt(1e3),
                       DEFAULT.gyro_lsb / math.sqrt(12))
    assert np.std(r) / sigma == pytest.approx(1.0, abs=0.03)  # 27000 samples: 10 sigma
    assert abs(np.mean(r)) < 5 * sigma / math.sqrt(r.size)
    b = np.array(biases)
    assert np.max(np.abs(b[-1] - b[0])) > 0  # stateful: the bias wanders


def test_nan_true_value_raises() -> None:
    m = ImuModel(DEFAULT, 3, np.random.default_rng(17))
    g = np.zeros((3, 3))
    g[1, 2] = math.nan
    with pytest.raises(SimulationError):
        m.sample(0.0, g, np.zeros((3, 3)))


def test_table_defaults_and_overrides() -> None:
    assert imu_params_from_table(Table({}, "sim.toml", "imu")) == DEFAULT
    p = imu_params_from_table(Table({"gyro_bits": 20, "timestamp_jitter": 0.0}, "sim.toml", "imu"))
    assert p.gyro_bits == 20 and p.timestamp_jitter == 0.0
    assert p.gyro_noise_density == DEFAULT.gyro_noise_density


@pytest.mark.parametrize(
    ("data", "key"),
    [
        ({"gyro_noise_densty": 1e-4}, "imu.gyro_noise_densty"),  # typo: unknown key
        ({"gyro_noise_density": -1e-4}, "imu.gyro_noise_density"),
        ({"accel_bits": 16.5}, "imu.accel_bits"),
        ({"rate_hz": "1kHz"}, "imu.rate_hz"),
        ({"timestamp_jitter": 1e-3}, "imu.timestamp_jitter"),  # >= half a period
        ({"bias_corr_time_min": 10.0, "bias_corr_time_max": 5.0}, "imu.bias_corr_time_max"),
        ({"gyro_bias_instability": 1e-7}, "imu.gyro_bias_instability"),  # below the Allan V
    ],
)
def test_bad_imu_keys_name_the_key(data: dict[str, object], key: str) -> None:
    with pytest.raises(ConfigError) as e:
        imu_params_from_table(Table(data, "sim.toml", "imu"))
    assert e.value.key == key
    assert "sim.toml" in str(e.value) and key in str(e.value)


def test_bound_sampling_reads_the_bound_arrays_and_matches_simulate() -> None:
    # large, moving true values (some beyond full scale): the compiled reading
    # (bound to the caller's arrays, as the plant binds MuJoCo's sensordata)
    # is the same stream as the batch numpy one, saturation included
    rng = np.random.default_rng(18)
    g = rng.normal(size=(1200, 3, 3)) * 20.0
    a = rng.normal(size=(1200, 3, 3)) * 80.0
    m1 = ImuModel(DEFAULT, 3, np.random.default_rng(19))
    m2 = ImuModel(DEFAULT, 3, np.random.default_rng(19))
    gb, ab = np.zeros((3, 3)), np.zeros((3, 3))
    m1.bind(gb, ab)
    per_tick = []
    for k in range(1200):
        gb[:] = g[k]
        ab[:] = a[k]
        per_tick.append(m1.sample_bound(k * 1e-3))
    _, yg, ya = m2.simulate(0.0, g, a)
    assert np.array_equal(np.array([[s.gyro for s in tick] for tick in per_tick]), yg)
    assert np.array_equal(np.array([[s.acc for s in tick] for tick in per_tick]), ya)
    assert np.max(np.abs(yg)) == pytest.approx(DEFAULT.gyro_range, rel=1e-3)
    gb[0, 1] = math.nan
    with pytest.raises(SimulationError, match="NaN"):
        m1.sample_bound(1.2)
    with pytest.raises(ValueError, match="C-contiguous"):
        m1.bind(np.zeros((3, 3)).T[:, :2], ab)
    with pytest.raises(SimulationError, match="bind"):
        ImuModel(DEFAULT, 3, np.random.default_rng(20)).sample_bound(0.0)
