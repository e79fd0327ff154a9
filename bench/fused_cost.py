"""Cost of one fused-estimator update (the 1 kHz hot path), reference 3-section robot.

Each call is timed on its own (``time.perf_counter_ns`` around it, ~0.1 us of
timer overhead), on a smooth synthetic motion with noisy samples from the
estimator's own measurement model; the first 1,000 updates warm up and are
not counted. Two figures: the whole ``FusedEstimator.update`` call (input
copies, the compiled core, the state copy, counters) and the compiled core
alone. Target: <= 50 us per update for 3 IMUs.

Usage: ``.venv/bin/python bench/fused_cost.py [--updates 20000] [--repeats 3]
[--vm] [--flags=-O0,-O2]`` (``--vm`` also times CasADi's SX virtual machine;
``--flags`` compiles the same core with other gcc flags, ~5-60 s each).
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

from estimation import fused
from estimation.compiled import FastFunction
from estimation.kinematics import Kinematics
from hardware.description import load_description

RATE = 1000.0  # [Hz]


def samples(kin: Kinematics, steps: int, seed: int = 0):
    """Gyro, acc (steps, n, 3), alpha (steps, n_motors) of a smooth motion."""
    desc = kin.desc
    n, nq = desc.n_sections, desc.n_q
    rng = np.random.default_rng(seed)
    t = np.arange(steps) / RATE
    f = rng.uniform(0.05, 0.2, nq)
    a = rng.uniform(0.2, 0.6, nq)
    w = 2 * np.pi * f
    q = a * np.sin(w * t[:, None])
    x = np.c_[q, a * w * np.cos(w * t[:, None]), -a * w * w * np.sin(w * t[:, None]),
              np.full((steps, 3 * n), 1e-3), np.zeros((steps, 3 * n))]
    d = np.hstack([np.eye(3)] * n)
    g = np.asarray(desc.gravity_in_base, float)
    f0 = np.tile(-g[:, None], (1, n))  # straight-pose reading of level IMUs
    h = np.asarray(fused.measurement_model(kin).map(steps)(x.T, d, f0, g)[0])
    y = h.T.reshape(steps, n, 6)
    gyro = y[:, :, :3] + rng.normal(0, 3e-3, (steps, n, 3))
    acc = y[:, :, 3:] + rng.normal(0, 0.1, (steps, n, 3))
    return gyro, acc, q @ kin.motor_matrix.T


def time_update(est: fused.FusedEstimator, gyro, acc, alpha, warmup: int) -> np.ndarray:
    """Per-call wall time [us] of ``est.update`` over the samples."""
    est.calibrate(np.tile([0.0, 0.0, 9.81], (est.n, 1)), np.zeros((est.n, 3)), alpha[0])
    valid = np.ones(est.n, bool)
    clock = time.perf_counter_ns
    update = est.update
    dt = 1.0 / RATE
    out = np.empty(len(gyro))
    for k in range(len(gyro)):
        t0 = clock()
        update(gyro[k], acc[k], valid, dt, alpha[k])
        out[k] = clock() - t0
    return out[warmup:] * 1e-3


def time_core(fun: FastFunction, est: fused.FusedEstimator, repeats: int) -> np.ndarray:
    """Wall time [us] of the compiled core alone, on the estimator's buffers."""
    for a, b in zip(fun.args, est._fn.args, strict=True):
        a[:] = b
    ev = fun._eval
    clock = time.perf_counter_ns
    out = np.empty(repeats)
    for k in range(repeats):
        t0 = clock()
        ev()
        out[k] = clock() - t0
    return out * 1e-3


def row(label: str, us: np.ndarray) -> str:
    return (f"{label:<34} {np.median(us):>9.1f} {np.percentile(us, 99):>9.1f} "
            f"{us.mean():>9.1f} {us.max():>9.0f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=20000, help="timed updates per run")
    parser.add_argument("--repeats", type=int, default=3, help="runs (best median kept)")
    parser.add_argument("--vm", action="store_true", help="also time CasADi's SX VM")
    parser.add_argument("--flags", default="",
                        help="comma-separated gcc flag sets to compare, e.g. --flags=-O0,-O2")
    args = parser.parse_args()
    warmup = 1000
    desc = load_description()
    kin = Kinematics(desc)
    t0 = time.perf_counter()
    est = fused.FusedEstimator(desc, kin)
    build = time.perf_counter() - t0
    print(f"fused estimator, {desc.name}: {desc.n_sections} IMUs, {est.n_x} states; backend "
          f"{est.backend} ({' '.join(fused.CFLAGS)}), constructed in {build:.1f} s"
          f" (includes the C build on a cold cache: {fused.cache_dir()})")
    gyro, acc, alpha = samples(kin, args.updates + warmup)
    print(f"{args.updates} updates per run, best of {args.repeats} runs [us]")
    print(f"{'':<34} {'median':>9} {'p99':>9} {'mean':>9} {'max':>9}")
    runs = [time_update(est, gyro, acc, alpha, warmup) for _ in range(args.repeats)]
    print(row(f"update() call, {est.backend}", min(runs, key=np.median)))
    core = [time_core(est._fn, est, args.updates) for _ in range(args.repeats)]
    print(row(f"compiled core alone, {est.backend}", min(core, key=np.median)))
    step = fused.build_step(kin)
    for flags in filter(None, args.flags.split(",")):
        with tempfile.TemporaryDirectory() as tmp:
            cg = ca.CodeGenerator("fused_step.c", {"with_header": False})
            cg.add(step)
            cg.generate(tmp + "/")
            lib = Path(tmp) / "step.so"
            t0 = time.perf_counter()
            subprocess.run(["gcc", *flags.split(), "-fPIC", "-shared",
                            str(Path(tmp) / "fused_step.c"), "-o", str(lib)], check=True)
            took = time.perf_counter() - t0
            fun = FastFunction(ca.external("fused_step", str(lib)))
            best = min((time_core(fun, est, args.updates) for _ in range(args.repeats)),
                       key=np.median)
            print(row(f"core, gcc {flags} (built in {took:.0f} s)", best))
    if args.vm:
        vm = fused.FusedEstimator(desc, kin, backend="vm")
        n_vm = min(args.updates, 3000)
        best = min((time_update(vm, gyro[: n_vm + 200], acc[: n_vm + 200], alpha[: n_vm + 200],
                                200) for _ in range(args.repeats)), key=np.median)
        print(row("update() call, CasADi SX VM", best))


if __name__ == "__main__":
    main()
