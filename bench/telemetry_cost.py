"""Telemetry cost per control tick, on synthetic 1 kHz data.

The reference robot (3 sections: 3 IMUs, 6 motors) with 3 estimators: every
tick calls ``Telemetry.tick`` with 3 raw IMU samples, and a 240 Hz motion-capture
sample calls ``Telemetry.truth``. Inputs are precomputed, so only telemetry is
timed. Reported per tick, averaged over ``--ticks`` ticks:

- wall: ``Telemetry.cost_s / ticks``, the wall time inside tick() and truth()
  (the issue's figure; on a shared machine it includes time the OS gave to
  other processes);
- thread CPU: the calling thread's CPU time with telemetry minus the same loop
  with telemetry replaced by no-ops;
- process CPU: the same difference over all threads (includes rerun's sink
  threads, which run beside the control loop);
- p99 and max: the 99th percentile and the largest telemetry time of one tick
  (a batch is sent within one tick);
- close(): the time to flush and finish the file.

Usage: ``python bench/telemetry_cost.py [--ticks 30000] [--repeat 3]``.
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from controller.telemetry import Telemetry
from estimation.kinematics import Kinematics
from hardware.description import load_description
from hardware.messages import GroundTruth, ImuSample, Pose

ESTIMATORS = ("tendon", "paper", "fused")


def _wxyz(r: np.ndarray) -> tuple[float, float, float, float]:
    """A rotation matrix as a (w, x, y, z) quaternion (r has trace > -1 here)."""
    m = r.tolist()  # Python floats, as the sim delivers them
    w = math.sqrt(max(1e-12, 1.0 + m[0][0] + m[1][1] + m[2][2])) / 2.0
    return (w, (m[2][1] - m[1][2]) / (4 * w), (m[0][2] - m[2][0]) / (4 * w),
            (m[1][0] - m[0][1]) / (4 * w))


def synthetic(kin: Kinematics, ticks: int, rate_hz: float, mocap_hz: float,
              pool: int = 2000) -> dict:
    """Inputs for ``ticks`` ticks; a pool of ``pool`` distinct ticks is cycled."""
    rng = np.random.default_rng(1)
    n_q = kin.n_q
    t = np.arange(pool) / rate_hz
    base = 0.4 * np.sin(2 * np.pi * 0.5 * t[:, None] + np.arange(n_q)[None, :])
    q = {e: base + 0.01 * k * rng.standard_normal((pool, n_q)) for k, e in enumerate(ESTIMATORS)}
    m = kin.motor_matrix
    # Python floats in the messages, as the sim and the serial link deliver them.
    imu = [tuple(ImuSample(i, float(tk), tuple(rng.normal(0, 0.1, 3).tolist()),
                           tuple(rng.normal((0, 0, 9.81), 0.05).tolist())) for i in range(3))
           for tk in t]
    every = max(1, int(round(rate_hz / mocap_hz)))
    truth: list[GroundTruth | None] = []
    for k in range(pool):
        if k % every:
            truth.append(None)
            continue
        pd, rd = kin.disk_frames(base[k])
        pt, rt = kin.tip(base[k])
        truth.append(GroundTruth(float(t[k]), Pose(tuple(pt.tolist()), _wxyz(rt)),
                                 tuple(Pose(tuple(p.tolist()), _wxyz(r))
                                       for p, r in zip(pd, rd, strict=True))))
    return {"t": np.arange(ticks) / rate_hz, "q": q, "q_cmd": base,
            "alpha": base @ m.T, "imu": imu, "truth": truth, "pool": pool}


class _Null:
    """The loop's baseline: the same calls, doing nothing."""

    def tick(self, *args: object) -> None:
        return None

    def truth(self, *args: object) -> None:
        return None


def drive(tel: Telemetry | _Null, data: dict,
          per_tick: np.ndarray | None = None) -> tuple[float, float]:
    """Run the synthetic loop; return (thread CPU [s], process CPU [s]).

    With ``per_tick``, also store the wall time of each tick's telemetry calls [s].
    """
    pool = data["pool"]
    q, qc, alpha, imu, truth = data["q"], data["q_cmd"], data["alpha"], data["imu"], data["truth"]
    tip_ref = np.array([0.05, 0.0, 0.42])
    rp_ref = np.array([0.1, -0.1])  # both references: the costlier case
    names = ESTIMATORS
    qk = {e: q[e][0] for e in names}
    clock = time.perf_counter
    c0, p0 = time.thread_time(), time.process_time()
    for k, tk in enumerate(data["t"]):
        j = k % pool
        for e in names:
            qk[e] = q[e][j]
        w0 = clock()
        tel.tick(float(tk), qk, qc[j], tip_ref, rp_ref, imu[j], alpha[j], alpha[j], 1, 2.0e-5,
                 4.0e-5)
        gt = truth[j]
        if gt is not None:
            tel.truth(gt, float(tk))
        if per_tick is not None:
            per_tick[k] = clock() - w0
    return time.thread_time() - c0, time.process_time() - p0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=30000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--rate-hz", type=float, default=1000.0)
    ap.add_argument("--mocap-hz", type=float, default=240.0)
    ap.add_argument("--shape-hz", type=float, default=50.0)
    ap.add_argument("--batch-ticks", type=int, default=None,
                    help="ticks per motors/timing batch (default: the file-only cadence)")
    ap.add_argument("--slow-s", type=float, default=None,
                    help="period of the other entities [s] (default: the file-only cadence)")
    args = ap.parse_args()
    if args.ticks < 20000:
        ap.error("--ticks must be >= 20000")
    kin = Kinematics(load_description())
    data = synthetic(kin, args.ticks, args.rate_hz, args.mocap_hz)
    print(f"telemetry cost: {args.ticks} ticks at {args.rate_hz:g} Hz, {len(ESTIMATORS)} "
          f"estimators, 3 IMUs, {kin.desc.n_motors} motors, mocap {args.mocap_hz:g} Hz, shapes "
          f"{args.shape_hz:g} Hz; load average "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    print(f"{'run':>4} {'wall us/tick':>13} {'thread CPU':>11} {'process CPU':>12} "
          f"{'p99 us':>7} {'max us':>7} {'close ms':>9} {'sends':>6} {'MB':>6}")
    walls = []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeat):
            base_thread, base_proc = drive(_Null(), data)
            tel = Telemetry(Path(tmp) / f"run{r}", kin, ESTIMATORS, rate_hz=args.rate_hz,
                            shape_hz=args.shape_hz, batch_ticks=args.batch_ticks,
                            slow_s=args.slow_s)
            if r == 0:
                print(f"cadence: motors and timing every {tel.batch_ticks} ticks, the rest "
                      f"every {tel.slow_batches} batches")
            per_tick = np.zeros(args.ticks)
            th, pr = drive(tel, data, per_tick)
            c0 = time.perf_counter()
            tel.close()
            close_ms = 1e3 * (time.perf_counter() - c0)
            wall = tel.us_per_tick
            walls.append(wall)
            n = args.ticks
            print(f"{r:>4} {wall:>13.1f} {1e6 * (th - base_thread) / n:>11.1f} "
                  f"{1e6 * (pr - base_proc) / n:>12.1f} {1e6 * np.percentile(per_tick, 99):>7.0f} "
                  f"{1e6 * per_tick.max():>7.0f} {close_ms:>9.1f} {tel.sends:>6} "
                  f"{tel.path.stat().st_size / 1e6:>6.1f}")
    print(f"median wall: {float(np.median(walls)):.1f} us per tick (budget 20); "
          f"load average now {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
