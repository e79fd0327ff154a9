"""Simulated motion capture: rate, noise, pass-through, config."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hardware.errors import ConfigError
from hardware.messages import Pose
from hardware.schema import Table
from hardware.sim.mocap import MocapParams, MotionCapture, mocap_params_from_table

TIP = Pose((0.01, -0.02, 0.45), (math.cos(0.2), 0.0, math.sin(0.2), 0.0))
DISKS = tuple(Pose((0.0, 0.0, 0.03 * i), (1.0, 0.0, 0.0, 0.0)) for i in range(1, 16))


def run(mc: MotionCapture, seconds: float, fs: float = 1000.0) -> list[float]:
    times = []
    for k in range(int(round(seconds * fs))):
        t = k / fs
        if mc.due(t):
            times.append(mc.capture(t, TIP, DISKS).t)
    return times


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, v1 = a[..., :1], a[..., 1:]
    w2, v2 = b[..., :1], b[..., 1:]
    return np.concatenate([w1 * w2 - np.sum(v1 * v2, -1, keepdims=True),
                           w1 * v2 + w2 * v1 + np.cross(v1, v2)], -1)


def test_default_rate_is_240_hz_over_one_second() -> None:
    mc = MotionCapture(MocapParams(), np.random.default_rng(0))
    times = run(mc, 1.0)
    assert len(times) == 240
    gaps = np.diff(times)
    # At a 1 kHz tick a 1/240 s grid lands 4 or 5 ms apart.
    assert np.all((gaps > 0.0035) & (gaps < 0.0055))
    assert mc.captures == 240


def test_rate_is_configurable_and_due_is_once_per_period() -> None:
    mc = MotionCapture(MocapParams(rate_hz=100.0), np.random.default_rng(1))
    assert len(run(mc, 2.0)) == 200
    mc2 = MotionCapture(MocapParams(), np.random.default_rng(1))
    assert mc2.due(0.0) and not mc2.due(0.0)


def test_noise_is_sub_millimetre_with_the_configured_std() -> None:
    p = MocapParams()
    mc = MotionCapture(p, np.random.default_rng(2))
    caps = [mc.capture(k / 240, TIP, DISKS) for k in range(3000)]
    pos = np.array([[c.tip.position, *[d.position for d in c.disks]] for c in caps])
    err = pos - np.array([TIP.position, *[d.position for d in DISKS]])[None]
    # 3000 x 16 x 3 = 144000 draws: std relative error 0.2 %; 2 % is 10 sigma.
    assert np.std(err) / p.position_noise_m == pytest.approx(1.0, abs=0.02)
    assert np.std(err) < 1e-3
    assert abs(np.mean(err)) < 5 * p.position_noise_m / math.sqrt(err.size)
    q = np.array([[c.tip.quat, *[d.quat for d in c.disks]] for c in caps])
    assert np.allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    q0 = np.array([TIP.quat, *[d.quat for d in DISKS]])
    conj = q0 * np.array([1.0, -1.0, -1.0, -1.0])
    d = quat_mul(np.broadcast_to(conj, q.shape), q)  # body-frame error rotation
    d *= np.sign(d[..., :1])
    rotvec = 2.0 * d[..., 1:]  # small-angle: the rotation vector
    assert np.std(rotvec) / p.angle_noise_rad == pytest.approx(1.0, abs=0.02)
    assert abs(np.mean(rotvec)) < 5 * p.angle_noise_rad / math.sqrt(rotvec.size)


def test_zero_noise_passes_poses_through() -> None:
    mc = MotionCapture(MocapParams(position_noise_m=0.0, angle_noise_rad=0.0),
                       np.random.default_rng(3))
    c = mc.capture(0.5, TIP, DISKS)
    assert c.t == 0.5 and len(c.disks) == len(DISKS)
    assert np.allclose(c.tip.position, TIP.position, atol=1e-15)
    assert np.allclose(c.tip.quat, TIP.quat, atol=1e-15)
    pairs = zip(c.disks, DISKS, strict=True)
    assert all(np.allclose(a.position, b.position, atol=1e-15) for a, b in pairs)


def test_table_defaults_and_bad_keys() -> None:
    assert mocap_params_from_table(Table({}, "sim.toml", "mocap")) == MocapParams()
    p = mocap_params_from_table(Table({"rate_hz": 120}, "sim.toml", "mocap"))
    assert p.rate_hz == 120.0
    for data, key in (({"rate": 100.0}, "mocap.rate"), ({"rate_hz": 0.0}, "mocap.rate_hz"),
                      ({"position_noise_m": -1e-4}, "mocap.position_noise_m")):
        with pytest.raises(ConfigError) as e:
            mocap_params_from_table(Table(data, "sim.toml", "mocap"))
        assert e.value.key == key


def test_bound_capture_equals_capture_of_the_same_poses() -> None:
    # bound to body arrays (as the plant binds MuJoCo's xpos/xquat/xmat): the
    # tip is placed along the last body's z axis, and every pose gets exactly
    # the noise capture() gives it
    rng = np.random.default_rng(5)
    nb, bodies, off = 6, [2, 3, 4, 5], 0.012
    xquat = rng.normal(size=(nb, 4))
    xquat /= np.linalg.norm(xquat, axis=1, keepdims=True)
    xpos = rng.normal(size=(nb, 3))
    xmat = np.zeros((nb, 9))
    for i, (w, x, y, z) in enumerate(xquat):
        xmat[i] = [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                   2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                   2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]
    a = MotionCapture(MocapParams(), np.random.default_rng(6), block=7)
    b = MotionCapture(MocapParams(), np.random.default_rng(6), block=7)
    a.bind(xpos, xquat, xmat, bodies, off)
    for k in range(20):  # crosses two noise blocks
        xpos += 0.001 * k
        disks = tuple(Pose(tuple(xpos[j]), tuple(xquat[j])) for j in bodies)
        p, m = xpos[bodies[-1]], xmat[bodies[-1]]
        tip = Pose((p[0] + m[2] * off, p[1] + m[5] * off, p[2] + m[8] * off), disks[-1].quat)
        assert a.capture_bound(k / 240) == b.capture(k / 240, tip, disks)
    assert a.captures == b.captures == 20
    with pytest.raises(ValueError, match="bind"):
        MotionCapture(MocapParams(), np.random.default_rng(7)).capture_bound(0.0)
