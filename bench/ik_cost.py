"""Cost of the IK step (Jacobians + QP) and of the ruckig smoother on the reference robot.

Tracks a circle with the exact kinematics as the robot (q_hat = q_cmd), the
IK command going through the smoother as it does in the loop, and prints
median / p99 / max per tick. ``--accuracy`` also solves every 10th QP exactly
(an independent active-set solve from the tests) and prints the largest
difference in dq.

    .venv/bin/python bench/ik_cost.py [--ticks 5000] [--attitude] [--accuracy]
        [--no-polish] [--eps 1e-3] [--damping-only]
        [--experiment track_circle [--set robot=PATH ...]]

``--experiment`` builds the IK exactly as the control loop does for that
experiment (its ``[ik]`` weights and limits, its robot file, the tension
limit of elastic tendons): the loop's IK in isolation, without the plant
stepping between ticks (which costs it cache misses in the loop).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from controller.ik import (
    DampingTask,
    IkReference,
    IkSolver,
    OsqpTuning,
    PostureTask,
    default_limits,
    default_tasks,
)
from controller.smoothing import MotorSmoother
from estimation.kinematics import Kinematics
from hardware.description import load_description


def _stats(x: np.ndarray) -> str:
    us = np.asarray(x) * 1e6
    return f"{np.median(us):8.1f} {np.percentile(us, 99):8.1f} {us.max():8.1f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=5000)
    ap.add_argument("--dt", type=float, default=1e-3, help="control period [s]")
    ap.add_argument("--radius", type=float, default=0.05, help="circle radius [m]")
    ap.add_argument("--freq", type=float, default=0.25, help="circle frequency [Hz]")
    ap.add_argument("--attitude", action="store_true", help="add the roll/pitch task")
    ap.add_argument("--accuracy", action="store_true", help="compare with an exact solve")
    ap.add_argument("--no-codegen", action="store_true", help="CasADi VM instead of C")
    ap.add_argument("--no-polish", action="store_true", help="ADMM answers only")
    ap.add_argument("--eps", type=float, default=1e-3, help="OSQP eps_abs = eps_rel [-]")
    ap.add_argument("--damping-only", action="store_true",
                    help="regularise the null space by damping 1/rad instead of the posture task")
    ap.add_argument("--experiment", help="build the IK as the loop does for this experiment")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="experiment override, e.g. robot=/path/robot.toml")
    args = ap.parse_args()

    dt = args.dt
    if args.experiment:
        from controller.experiments import load_experiment
        from controller.loop import build_ik

        exp = load_experiment(args.experiment, list(args.set))
        desc = load_description(exp.robot_file)
        kin = Kinematics(desc)
        ik = build_ik(kin, exp.ik, dt, "attitude" if args.attitude else "position")
    else:
        desc = load_description()
        kin = Kinematics(desc)
        tasks = default_tasks(args.attitude)
        if args.damping_only:
            tasks = [t for t in tasks if not isinstance(t, PostureTask)] + [DampingTask(1.0)]
        tuning = OsqpTuning(eps_abs=args.eps, eps_rel=args.eps, polishing=not args.no_polish)
        ik = IkSolver(kin, tasks, default_limits(), dt, tuning, codegen=not args.no_codegen)
    m = desc.motors
    mm = kin.motor_matrix
    q = np.array([0.3, 0.1, -0.2, 0.4, 0.5, -0.3])
    sm = MotorSmoother(desc.n_motors, dt, m.max_velocity, m.max_acceleration, m.max_jerk,
                       initial_position=mm @ q)
    p0, _ = kin.tip(q)
    rp0 = np.asarray(kin.f_rp(q)[0]).ravel()
    centre = p0 - np.array([args.radius, 0.0, 0.0])
    w = 2 * np.pi * args.freq

    exact = None
    if args.accuracy:
        sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
        from tests.controller.test_ik import active_set_qp

        exact = active_set_qp

    qs = np.empty((args.ticks, kin.n_q))
    ps = np.empty((args.ticks, 3))
    t_ik = np.empty(args.ticks)
    t_sm = np.empty(args.ticks)
    worst = 0.0
    checks = 0
    for k in range(args.ticks):
        t = k * dt
        pos = centre + args.radius * np.array([np.cos(w * t), np.sin(w * t), 0.0])
        vel = args.radius * w * np.array([-np.sin(w * t), np.cos(w * t), 0.0])
        ref = IkReference(pos, vel, rp0 + 0.1 * np.sin(w * t) if args.attitude else None, None)
        if exact is not None and k % 10 == 0:
            x = exact(*ik.problem(q, None, ref, q))[0]
        t0 = time.perf_counter()
        res = ik.step(q, None, ref, q)
        t1 = time.perf_counter()
        alpha = mm @ res.q_cmd
        alpha_dot = mm @ res.dq / dt
        t2 = time.perf_counter()
        sm.update(alpha, alpha_dot)
        t3 = time.perf_counter()
        t_ik[k] = t1 - t0
        t_sm[k] = t3 - t2
        if exact is not None and k % 10 == 0 and res.ok:
            worst = max(worst, float(np.abs(res.dq - x).max()))
            checks += 1
        q = res.q_cmd
        qs[k] = q
        ps[k] = pos

    # Tracking error after the loop, so FK calls do not disturb the timings.
    err = np.array([np.linalg.norm(kin.tip(qk)[0] - pk) for qk, pk in zip(qs, ps, strict=True)])
    s = ik.summary()
    warm = slice(min(200, args.ticks // 10), None)
    print(f"reference robot, dt = {dt * 1e3:g} ms, {args.ticks} ticks, circle r = "
          f"{args.radius * 1e3:g} mm at {args.freq:g} Hz, tasks: "
          + ", ".join(t.name for t in ik.tasks) + f"; backend {s['backend']}, "
          f"{ik.m} limit rows")
    print(f"{'per tick [us]':34s} {'median':>8s} {'p99':>8s} {'max':>8s}")
    print(f"{'IK step (Jacobians + QP), caller':34s} {_stats(t_ik)}")
    print(f"{'  of which OSQP solve + check':34s} {_stats(ik.recent()[1])}")
    print(f"{'smoother update (ruckig)':34s} {_stats(t_sm)}")
    print(f"IK: {s['status_counts']}, failures {s['failures']}, polish retries "
          f"{s['polish_retries']}, iterations median {s['iterations']['median']:g} "
          f"max {s['iterations']['max']}")
    lag = sm.lag_summary()
    print(f"smoother lag mean {lag['lag_mean_s'] * 1e3:.2f} ms, max "
          f"{lag['lag_max_s'] * 1e3:.2f} ms over {lag['windows']} windows; error rms "
          f"{lag['error_rms_rad'] * 1e3:.3f} mrad, max {lag['error_max_rad'] * 1e3:.3f} mrad")
    print(f"tip tracking error (command, exact FK) median {np.median(err[warm]) * 1e3:.3f} mm,"
          f" max {err[warm].max() * 1e3:.3f} mm")
    if exact is not None:
        print(f"max |dq - exact| over {checks} accepted checks: {worst:.2e} rad "
              f"(polishing {'off' if args.no_polish else 'on'}, eps {args.eps:g})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
