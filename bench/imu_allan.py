"""Allan read-back of the simulated IMU, and the cost of its 1 kHz hot path.

Prints, for each seed, the measured / configured ratios of noise density and
bias instability (what ``tdcr plant-check`` reports), their spread over the
seeds, the measured Allan deviation against the model's at a few taus, and
the per-call cost of ``ImuModel.sample`` (3 IMUs) and ``MotionCapture.capture``
(tip + 15 disks).

Usage: ``python bench/imu_allan.py [--seconds 2000] [--seeds 5] [--config config/sim.toml]``.
"""

from __future__ import annotations

import argparse
import math
import time
import timeit
from pathlib import Path

import numpy as np

from hardware.messages import Pose
from hardware.schema import Table, load_toml
from hardware.sim.allan import avar_from_phase, imu_allan_check
from hardware.sim.imu_model import (
    DEG,
    G0,
    ImuErrorParams,
    ImuModel,
    analytic_allan_variance,
    imu_params_from_table,
)
from hardware.sim.mocap import MocapParams, MotionCapture

KEYS = (
    ("gyro_noise_density", "rad/s/sqrt(Hz)"),
    ("accel_noise_density", "m/s^2/sqrt(Hz)"),
    ("gyro_bias_instability", "rad/s"),
    ("accel_bias_instability", "m/s^2"),
)


def load_params(path: str | None) -> ImuErrorParams:
    if path is None:
        return ImuErrorParams()
    root = Table(load_toml(path), str(path))
    return imu_params_from_table(root.sub("imu"))


def curve(params: ImuErrorParams, seconds: float, seed: int) -> None:
    """Measured gyro/accel Allan deviation (averaged over 3 IMUs x 3 axes) vs the model."""
    fs = params.rate_hz
    m = ImuModel(params, 3, np.random.default_rng(seed), block_ticks=50_000)
    n = int(seconds * fs)
    g = np.zeros((50_000, 3, 3))
    a = np.zeros((50_000, 3, 3))
    a[..., 2] = G0
    th = {"gyro": [np.zeros((1, 9))], "accel": [np.zeros((1, 9))]}
    done = 0
    while done < n:
        c = min(50_000, n - done)
        _, yg, ya = m.simulate(done / fs, g[:c], a[:c])
        for s, y in (("gyro", yg), ("accel", ya)):
            y2 = y.reshape(c, 9) - (0.0 if s == "gyro" else a[:c].reshape(c, 9))
            cs = np.cumsum(y2 / fs, axis=0) + th[s][-1][-1]
            th[s].append(cs[9::10])  # the phase every 10 ms: taus are multiples of it
        done += c
    taus = np.array([0.01, 0.1, 1.0, 10.0, 30.0, 100.0, 200.0])
    print(f"\nAllan deviation, seed {seed}, {seconds:g} s (measured / model, model "
          "without quantization)")
    print(f"{'tau [s]':>8} | {'gyro [rad/s]':>12} {'model':>10} {'ratio':>6} | "
          f"{'accel [m/s^2]':>13} {'model':>10} {'ratio':>6}")
    rows = {}
    for s in ("gyro", "accel"):
        theta = np.concatenate(th[s])
        ms = np.round(taus * fs / 10).astype(np.int64)
        meas = np.sqrt(np.mean(avar_from_phase(theta, 10 / fs, ms), axis=1))
        model = np.sqrt(analytic_allan_variance(params, s, taus))
        rows[s] = (meas, model)
    for i, t in enumerate(taus):
        gm, gmod = rows["gyro"][0][i], rows["gyro"][1][i]
        am, amod = rows["accel"][0][i], rows["accel"][1][i]
        print(f"{t:8.2f} | {gm:12.4e} {gmod:10.4e} {gm / gmod:6.3f} | "
              f"{am:13.4e} {amod:10.4e} {am / amod:6.3f}")


def cost(params: ImuErrorParams) -> None:
    m = ImuModel(params, 3, np.random.default_rng(0))
    g = np.zeros((3, 3))
    a = np.zeros((3, 3))
    a[:, 2] = G0
    n = 20_000  # 20 block refills per timing, so refills are amortised in the figure
    runs = timeit.repeat("m.sample(0.1, g, a)", globals=locals(), number=n, repeat=9,
                         timer=time.process_time)
    us = np.array(runs) / n * 1e6
    print(f"\nImuModel.sample, 3 IMUs: min {us.min():.2f} us, median {np.median(us):.2f} us "
          f"per call ({9} x {n} calls, block refills included)")
    mi = ImuModel(params, 3, np.random.default_rng(0), enabled=False)
    runs = timeit.repeat("mi.sample(0.1, g, a)", globals=locals(), number=n, repeat=9,
                         timer=time.process_time)
    us = np.array(runs) / n * 1e6
    print(f"ImuModel.sample, enabled=False: min {us.min():.2f} us, median {np.median(us):.2f} us")
    mc = MotionCapture(MocapParams(), np.random.default_rng(0))
    tip = Pose((0.0, 0.0, 0.45), (1.0, 0.0, 0.0, 0.0))
    disks = [Pose((0.0, 0.0, 0.03 * i), (1.0, 0.0, 0.0, 0.0)) for i in range(1, 16)]
    runs = timeit.repeat("mc.capture(0.1, tip, disks)", globals=locals(), number=5000,
                         repeat=9, timer=time.process_time)
    us = np.array(runs) / 5000 * 1e6
    print(f"MotionCapture.capture, tip + 15 disks: min {us.min():.2f} us, median "
          f"{np.median(us):.2f} us per capture ({us.min() * 240 / 1000:.2f} us per 1 kHz tick "
          "at 240 Hz)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=2000.0, help="static data per run [s]")
    ap.add_argument("--seeds", type=int, default=5, help="number of seeds (0, 1, ...)")
    ap.add_argument("--config", type=Path, default=None, help="sim TOML with an [imu] table")
    ap.add_argument("--no-curve", action="store_true", help="skip the Allan curve table")
    args = ap.parse_args()
    p = load_params(args.config)
    print("IMU model: TDK InvenSense ICM-42688-P defaults" if args.config is None
          else f"IMU model from {args.config} [imu]")
    print(f"configured: N_g = {p.gyro_noise_density:.4e} rad/s/sqrt(Hz) "
          f"({p.gyro_noise_density / DEG * 1e3:.2f} mdps/sqrt(Hz)), "
          f"N_a = {p.accel_noise_density:.4e} m/s^2/sqrt(Hz) "
          f"({p.accel_noise_density / G0 * 1e6:.0f} ug/sqrt(Hz)),")
    print(f"            B_g = {p.gyro_bias_instability:.4e} rad/s "
          f"({p.gyro_bias_instability / DEG * 3600:.1f} deg/h), "
          f"B_a = {p.accel_bias_instability:.4e} m/s^2 "
          f"({p.accel_bias_instability / G0 * 1e6:.0f} ug)")

    ratios: dict[str, list[float]] = {k: [] for k, _ in KEYS}
    print(f"\nAllan read-back, {args.seconds:g} s of 1 kHz static data, 3 IMUs x 3 axes")
    head = " ".join(f"{k.replace('_bias_instability', '_B').replace('_noise_density', '_N'):>9}"
                    for k, _ in KEYS)
    print(f"{'seed':>4} {head} {'tau_Bg':>7} {'tau_Ba':>7} {'s':>5}")
    last: dict[str, float] = {}
    for seed in range(args.seeds):
        t0 = time.perf_counter()
        r = imu_allan_check(p, args.seconds, seed)
        dt = time.perf_counter() - t0
        for k, _ in KEYS:
            ratios[k].append(r[f"{k}_ratio"])
        vals = " ".join(f"{r[f'{k}_ratio']:9.4f}" for k, _ in KEYS)
        print(f"{seed:4d} {vals} {r['gyro_bias_instability_tau']:7.1f} "
              f"{r['accel_bias_instability_tau']:7.1f} {dt:5.1f}")
        last = r
    print(f"\n{'quantity':24s} {'configured':>12s} {'measured':>12s}  {'unit':15s} "
          f"{'ratio':>7s} {'std':>7s} {'min':>7s} {'max':>7s}   (measured, ratio: mean over seeds)")
    for k, unit in KEYS:
        v = np.array(ratios[k])
        sd = v.std(ddof=1) if v.size > 1 else math.nan
        print(f"{k:24s} {last[f'{k}_configured']:12.4e} {last[f'{k}_configured'] * v.mean():12.4e}"
              f"  {unit:15s} {v.mean():7.4f} {sd:7.4f} {v.min():7.4f} {v.max():7.4f}")
    print(f"model minimum at tau = {last['gyro_bias_instability_model_tau']:.1f} s (gyro), "
          f"{last['accel_bias_instability_model_tau']:.1f} s (accel)")
    if not args.no_curve:
        curve(p, args.seconds, 0)
    cost(p)


if __name__ == "__main__":
    main()
