"""Cost of one 1 kHz tick of the simulated plant, by part, and its real-time factor.

The plant (config/robot.toml, config/sim.toml) runs the plant-check bend
manoeuvre; after 1.5 s of it (bent and moving) each part of a tick is timed
with ``time.perf_counter_ns`` over the next 1.5 s: the command clamp, the
tendon drive, ``mj_step1``, the tendon forces, ``mj_step2`` (or ``mj_step``
with MuJoCo's own tendons), the IMU reading, the mocap capture (averaged over
all ticks: one tick in ~4 captures at 240 Hz) and the read. Then the
real-time factor of write + read, both tendon paths interleaved, best of the
repeats with the garbage collector off (as ``tdcr plant-check``). Timings
on a shared machine are noisy: compare the two paths within one run.

Usage: ``.venv/bin/python bench/plant_cost.py [--repeats 3] [--seconds 3]``.
"""

from __future__ import annotations

import argparse
import gc
import time

import mujoco
import numpy as np

from controller.cli.plant_check import _manoeuvre
from estimation.kinematics import Kinematics
from hardware.description import load_description
from hardware.messages import MotorCommand
from hardware.sim.config import load_sim_config
from hardware.sim.plant import SimRobot

PARTS = ("clamp", "drive", "mj_step1|mj_step", "tendon forces", "mj_step2", "imu", "mocap",
         "read")


def breakdown(r: SimRobot, cmds: list[MotorCommand]) -> np.ndarray:
    """Per-tick time of each part [us] (ticks x parts); the first half of cmds warms up."""
    r.connect()
    half = len(cmds) // 2
    for c in cmds[:half]:
        r.write(c)
        r.read()
    m, d = r.model, r.data
    imu, mocap = r.imu, r.mocap
    kern = r.tendons.evaluate if r.tendons is not None else None
    clk = time.perf_counter_ns
    out = np.zeros((len(cmds) - half, len(PARTS)))
    gc.disable()
    try:
        for i, c in enumerate(cmds[half:]):
            t0 = clk()
            r.motors.set_target(r._clamp(c).angles)
            t1 = clk()
            r.motors.step()
            t2 = clk()
            if kern is None:
                mujoco.mj_step(m, d)
                t3 = t4 = clk()
            else:
                mujoco.mj_step1(m, d)
                t3 = clk()
                kern()
                t4 = clk()
                mujoco.mj_step2(m, d)
            t5 = clk()
            r._imu_buf.extend(imu.sample_bound(d.time))
            t6 = clk()
            if mocap.due(d.time):
                r._truth_buf.append(mocap.capture_bound(d.time))
            t7 = clk()
            r.read()
            t8 = clk()
            out[i] = (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t6 - t5, t7 - t6, t8 - t7)
    finally:
        gc.enable()
    return out * 1e-3


def rtf(r: SimRobot, cmds: list[MotorCommand]) -> float:
    """Simulated / wall time of write + read over cmds, GC off."""
    r.connect()
    gc.collect()
    gc.disable()
    try:
        t0 = time.perf_counter()
        for c in cmds:
            r.write(c)
            r.read()
        wall = time.perf_counter() - t0
    finally:
        gc.enable()
    return len(cmds) / r.cfg.integration.control_rate_hz / wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="real-time-factor runs per path")
    parser.add_argument("--seconds", type=float, default=3.0, help="simulated time per run [s]")
    args = parser.parse_args()
    desc = load_description()
    cfg = load_sim_config()
    alpha_of = _manoeuvre(desc, Kinematics(desc))
    rate = cfg.integration.control_rate_hz
    cmds = [MotorCommand(k / rate, alpha_of(k / rate)) for k in range(int(args.seconds * rate))]
    robots = {"MuJoCo tendons": SimRobot(desc, cfg, native_tendons=True),
              "tendon kernel": SimRobot(desc, cfg)}
    if robots["tendon kernel"].tendons is None:
        print("note: no compiled tendon kernel here (no C compiler?); both paths are MuJoCo's")
    print(f"per tick, bent and moving [us]: median (mean), {len(cmds) - len(cmds) // 2} ticks")
    cols = {name: breakdown(r, cmds) for name, r in robots.items()}
    print(f"{'part':17s}" + "".join(f"{n:>22s}" for n in cols))
    for j, part in enumerate(PARTS):
        print(f"{part:17s}" + "".join(f"{np.median(c[:, j]):12.1f} ({np.mean(c[:, j]):6.1f})"
                                      for c in cols.values()))
    print(f"{'sum of means':17s}" + "".join(f"{np.sum(np.mean(c, axis=0)):21.1f} "
                                           for c in cols.values()))
    runs: dict[str, list[float]] = {n: [] for n in robots}
    for _ in range(max(1, args.repeats)):
        for name, r in robots.items():
            runs[name].append(rtf(r, cmds))
    print("real-time factor (write + read, GC off): best of runs")
    for name, v in runs.items():
        print(f"  {name:15s} {max(v):5.2f}   runs " + ", ".join(f"{x:.2f}" for x in v))


if __name__ == "__main__":
    main()
