"""Streaming-update cost of the single-IMU filters (the 1 kHz hot path).

Each update is timed on its own (``time.perf_counter_ns`` around one
``update(gyro, acc, dt)`` call, which includes ~0.1 us of timer overhead), on
a smooth synthetic motion with noise; the first 1,000 updates warm up and are
not counted. Target: <= 10 us per update per IMU.

Usage: ``.venv/bin/python bench/imu_cost.py [--updates 20000] [--repeats 3]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from estimation import quaternion as quat
from estimation.imu_ekf import PaperEkf, TdcrFilter

RATE = 1000.0  # [Hz]


def signals(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Gyro (n, 3) [rad/s] and accelerometer (n, 3) [m/s^2] of a smooth motion."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / RATE
    w = np.stack([np.sin(0.9 * t), 0.7 * np.sin(1.3 * t + 0.5), 0.5 * np.sin(0.5 * t)], axis=1)
    q = np.empty((n, 4))
    qk = quat.identity()
    for k in range(n):
        qk = quat.multiply(qk, quat.exp(w[k] / RATE))
        q[k] = qk
    acc = np.einsum("nji,j->ni", quat.to_matrix(q), [0.0, 0.0, 9.81])
    return w + 0.003 * rng.normal(size=w.shape), acc + 0.03 * rng.normal(size=acc.shape)


def time_updates(make: type, gyr: np.ndarray, acc: np.ndarray, warmup: int) -> np.ndarray:
    """Per-update wall time [us] of a fresh filter over the samples."""
    f = make()
    dt = 1.0 / RATE
    update = f.update
    clock = time.perf_counter_ns
    out = np.empty(gyr.shape[0])
    rows_g = list(gyr)
    rows_a = list(acc)
    for k in range(gyr.shape[0]):
        t0 = clock()
        update(rows_g[k], rows_a[k], dt)
        out[k] = clock() - t0
    return out[warmup:] * 1e-3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=20000, help="timed updates per run")
    parser.add_argument("--repeats", type=int, default=3, help="runs per filter (best kept)")
    args = parser.parse_args()
    warmup = 1000
    gyr, acc = signals(args.updates + warmup)
    print(f"streaming update cost, {args.updates} updates per run, best of {args.repeats} runs")
    print(f"{'filter':<12} {'native C':>8} {'median [us]':>12} {'p99 [us]':>10} {'mean [us]':>10}")
    for name, make in (("PaperEkf", PaperEkf), ("TdcrFilter", TdcrFilter)):
        runs = [time_updates(make, gyr, acc, warmup) for _ in range(args.repeats)]
        best = min(runs, key=lambda r: float(np.median(r)))
        native = make().native
        print(
            f"{name:<12} {'yes' if native else 'no':>8} {np.median(best):>12.2f} "
            f"{np.percentile(best, 99):>10.2f} {best.mean():>10.2f}"
        )


if __name__ == "__main__":
    main()
