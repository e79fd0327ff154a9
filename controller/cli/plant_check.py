"""``tdcr plant-check``: is the simulated plant physically honest?

Measures, on the MuJoCo plant (hardware.sim), and prints as a table (and
writes as JSON with ``--json``):

- ``pcc_agreement``: gravity off, no payload, no friction; random
  configurations q inside every section's bend cone (area-uniform in the
  disk |u_i| <= max_bend_i, and within the motor stroke); the motors are
  commanded alpha = M q, the plant settles, and its tip is compared with the
  PCC forward kinematics of q. Target: median <= 2 mm.
- ``sorosim``: the backbone's chain generator run as a bare rod of each
  SoRoSim material, under each reference shape's gravity and mid/tip
  wrenches, against the Cosserat tip (error in % of rod length). Target:
  mean <= 1 %.
- ``payload_sag``: the plant as configured (gravity, friction) holds a fixed
  bent pose with its motors locked while the tip payload grows 0, 80, ...,
  480 g (as in the paper's loading test); per payload, the tip's sag from
  the unloaded pose and the tendon model's tip error, the PCC tip of
  q = pinv(M) alpha_measured against the true tip. Target: growing with payload.
- ``imu``: noise densities and gyro bias instability read back from static
  simulated IMU data by Allan deviation, as ratios to the configured values.
  Target: 1 +- 0.1.
- ``real_time_factor``: simulated / wall time of the plant with IMU model and
  motion capture, written at the control rate (1 kHz by default) with a
  moving command; the best of 3 runs with the garbage collector off during
  the timed loop, as :mod:`timeit` does (every run, and 3 with it on, are
  listed under ``real_time``, with ``tendon_forces``: whether the plant
  stepped MuJoCo's own tendons or the compiled tendon kernel of
  :class:`hardware.sim.motors.TendonForces`). Target: >= 10.
- ``timestep_study``: the same bend manoeuvre (every section swinging to
  0.7 of its bend limit, then held) at 1/4, 1/2, 1 and 2 times the
  configured timestep (control rate halved for the last, since one write
  needs at least one step); tip RMS difference along the motion and at rest
  against the 1/4 step.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimation.kinematics import Kinematics
from hardware.description import DEFAULT_ROBOT, RobotDescription, load_description
from hardware.errors import SimulationError
from hardware.messages import MotorCommand
from hardware.sim.allan import imu_allan_check
from hardware.sim.config import DEFAULT_SIM, Integration, SimConfig, load_sim_config
from hardware.sim.plant import SimRobot
from hardware.sim.sorosim import DEFAULT_DATA, sorosim_check

NAME = "plant-check"
HELP = "Check the simulated plant: PCC agreement, SoRoSim rods, payload sag, IMU, speed."

Array = NDArray[np.float64]

#: Payloads of the paper's loading test [kg].
PAYLOADS = (0.0, 0.08, 0.18, 0.28, 0.38, 0.48)
#: Bend of every section in the payload pose [rad] (a planar C toward +x).
SAG_BEND = 0.6
#: Targets of the issue.
PCC_TARGET_MM = 2.0
SOROSIM_TARGET_PCT = 1.0
IMU_TOLERANCE = 0.1
RTF_TARGET = 10.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the command's options."""
    p.add_argument("--json", type=Path, default=None, help="write the results to this file")
    p.add_argument("--robot", type=Path, default=DEFAULT_ROBOT, help="robot description TOML")
    p.add_argument("--sim", type=Path, default=DEFAULT_SIM, help="plant configuration TOML")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument("--pcc-configs", type=int, default=50,
                   help="random configurations for the PCC agreement (default 50)")
    p.add_argument("--sorosim-shapes", type=int, default=None,
                   help="SoRoSim shapes per rod (default: all 500)")
    p.add_argument("--sorosim-data", type=Path, default=DEFAULT_DATA,
                   help="folder of the SoRoSim reference CSV files")
    p.add_argument("--imu-seconds", type=float, default=2000.0,
                   help="simulated static IMU data for the Allan check [s] (default 2000)")
    p.add_argument("--rtf-seconds", type=float, default=5.0,
                   help="simulated time of the real-time-factor run [s] (default 5)")
    p.add_argument("--settle", type=float, default=1.5,
                   help="longest settling time after the motors arrive [s] (default 1.5)")
    p.add_argument("--no-timestep-study", action="store_true",
                   help="skip the timestep study")


def _with(cfg: SimConfig, **tables: dict[str, Any]) -> SimConfig:
    """A copy of ``cfg`` with fields of its sub-tables replaced."""
    out = cfg
    for name, values in tables.items():
        out = dataclasses.replace(out, **{name: dataclasses.replace(getattr(out, name),
                                                                    **values)})
    return out


def ideal_config(cfg: SimConfig) -> SimConfig:
    """``cfg`` with gravity off, no payload and no friction."""
    return _with(cfg, loads={"gravity": False, "payload": 0.0},
                 tendons={"frictionloss": 0.0}, backbone={"joint_frictionloss": 0.0})


def settle(robot: SimRobot, alpha: Array, max_time: float, tol: float = 2e-6) -> float:
    """Hold ``alpha`` until the motors arrived and the tip is at rest.

    Rest: the tip moved less than ``tol`` over the last 50 ms.

    Args:
        robot: A connected plant.
        alpha: Motor setpoints [rad].
        max_time: Longest time after the motors arrived [s].
        tol: Tip motion allowed over 50 ms [m].

    Returns:
        The plant time at rest [s].
    """
    cmd = MotorCommand(robot.time, np.asarray(alpha, dtype=float))
    motors = robot.motors
    while True:  # until the motors arrive (they move at their own limits)
        robot.write(cmd)
        robot.read()
        if motors.at_rest():
            break
        if robot.time > 60.0:
            raise SimulationError("settle: the motors did not reach their targets in 60 s")
    ticks = max(1, int(round(0.05 * robot.cfg.integration.control_rate_hz)))
    t_end = robot.time + max_time
    last = np.array(robot.truth().tip.position)
    while robot.time < t_end:
        for _ in range(ticks):
            robot.write(cmd)
            robot.read()
        now = np.array(robot.truth().tip.position)
        if float(np.linalg.norm(now - last)) < tol:
            break
        last = now
    return robot.time


def random_configurations(desc: RobotDescription, kin: Kinematics, n: int,
                          rng: np.random.Generator) -> list[Array]:
    """Configurations area-uniform in every bend cone, within the motor stroke.

    With elastic tendons also within the load-free tension bounds of
    ``desc.tendons`` (every tendon taut, no motor past its stall tension),
    the configurations the IK's tension limit lets the controller command.
    """
    out: list[Array] = []
    stroke = desc.motors.stroke
    tp = desc.tendons
    t0, g = kin.tension_offset, kin.tension_matrix
    while len(out) < n:
        q = []
        for sec in desc.sections:
            th = sec.max_bend * math.sqrt(float(rng.uniform()))
            ph = float(rng.uniform(-math.pi, math.pi))
            q += [th * math.cos(ph), th * math.sin(ph)]
        qa = np.array(q)
        t = t0 + g @ qa
        if (float(np.max(np.abs(kin.motor_matrix @ qa))) <= stroke
                and t.min() >= tp.min_tension and t.max() <= tp.max_tension):
            out.append(qa)
    return out


def pcc_agreement(desc: RobotDescription, cfg: SimConfig, n: int, seed: int,
                  max_settle: float) -> dict[str, Any]:
    """Plant tip against PCC FK on ``n`` random commanded configurations (ideal plant)."""
    kin = Kinematics(desc)
    qs = random_configurations(desc, kin, n, np.random.default_rng(seed))
    robot = SimRobot(desc, ideal_config(cfg), seed=seed)
    errs = []
    slack = []
    for q in qs:
        robot.connect()
        settle(robot, kin.motor_matrix @ q, max_settle)
        tip = np.array(robot.truth().tip.position)
        errs.append(float(np.linalg.norm(tip - kin.tip(q)[0])) * 1000.0)
        slack.append(int(np.sum(robot.tendon_tensions() <= 1e-9)))
    e = np.array(errs)
    return {
        "median_tip_error_mm": float(np.median(e)),
        "p90_tip_error_mm": float(np.percentile(e, 90)),
        "max_tip_error_mm": float(np.max(e)),
        "n_configurations": n,
        "mean_slack_tendons": float(np.mean(slack)),
    }


def payload_sag(desc: RobotDescription, cfg: SimConfig, seed: int, max_settle: float,
                payloads: tuple[float, ...] = PAYLOADS) -> list[dict[str, float]]:
    """Sag and tendon-model error in a fixed bent pose as the payload grows."""
    kin = Kinematics(desc)
    q = np.zeros(desc.n_q)
    for i, sec in enumerate(desc.sections):
        q[2 * i] = min(SAG_BEND, 0.9 * sec.max_bend)
    m = kin.motor_matrix
    m_pinv = np.linalg.pinv(m)
    alpha = m @ q
    robot = SimRobot(desc, _with(cfg, loads={"payload": 0.0}), seed=seed)
    robot.connect()
    out = []
    tip0 = None
    for kg in payloads:
        robot.set_payload(kg)
        settle(robot, alpha, max_settle)
        tip = np.array(robot.truth().tip.position)
        if tip0 is None:
            tip0 = tip
        q_tendon = m_pinv @ robot.read().motor_angles
        est = kin.tip(q_tendon)[0]
        out.append({
            "payload_kg": kg,
            "tip_sag_mm": float(np.linalg.norm(tip - tip0)) * 1000.0,
            "tendon_tip_error_mm": float(np.linalg.norm(est - tip)) * 1000.0,
            "slack_tendons": int(np.sum(robot.tendon_tensions() <= 1e-9)),
        })
    return out


def _manoeuvre(desc: RobotDescription, kin: Kinematics) -> Callable[[float], Array]:
    """A bend manoeuvre: every section swings to 0.7 of its limit and back, in 3D."""
    amp = np.array([0.7 * s.max_bend for s in desc.sections])

    def q_of(t: float) -> Array:
        q = np.zeros(desc.n_q)
        ph = np.arange(desc.n_sections) * 2.0
        th = amp * math.sin(min(t, 1.0) * math.pi / 2.0)
        q[0::2] = th * np.cos(ph + 1.5 * t)
        q[1::2] = th * np.sin(ph + 1.5 * t)
        return np.asarray(kin.motor_matrix @ q)

    return q_of


def real_time_factor(desc: RobotDescription, cfg: SimConfig, seconds: float, seed: int,
                     repeats: int = 3) -> dict[str, Any]:
    """Wall-clock speed of the plant with IMU model and motion capture.

    The manoeuvre is run ``repeats`` times from a fresh connect with Python's
    garbage collector off during the timed loop (as :mod:`timeit` does), then
    as often with it on. The figure is the best GC-off run, the one least
    disturbed by other processes on a shared machine; every run is listed.
    """
    kin = Kinematics(desc)
    alpha_of = _manoeuvre(desc, kin)
    rate = cfg.integration.control_rate_hz
    n = int(round(seconds * rate))
    cmds = [MotorCommand(k / rate, alpha_of(k / rate)) for k in range(n)]
    robot = SimRobot(desc, cfg, seed=seed)
    runs: dict[bool, list[float]] = {False: [], True: []}
    was_enabled = gc.isenabled()
    try:
        for collect in (False, True):
            for _ in range(max(1, repeats)):
                robot.connect()
                gc.collect()
                if collect:
                    gc.enable()
                else:
                    gc.disable()
                t0 = time.perf_counter()
                for c in cmds:
                    robot.write(c)
                    robot.read()
                runs[collect].append(seconds / (time.perf_counter() - t0))
    finally:
        if was_enabled:
            gc.enable()
        else:
            gc.disable()
    best = max(runs[False])
    return {"real_time_factor": best, "us_per_tick": 1e6 / (best * rate),
            "control_rate_hz": rate, "runs": runs[False], "runs_gc_on": runs[True],
            "tendon_forces": "MuJoCo" if robot.tendons is None else
            ("compiled kernel" if robot.tendons.compiled else "kernel (CasADi VM)")}


def timestep_study(desc: RobotDescription, cfg: SimConfig, seed: int,
                   seconds: float = 3.0) -> list[dict[str, Any]]:
    """The manoeuvre at dt/4, dt/2, dt and 2 dt: tip differences against dt/4."""
    kin = Kinematics(desc)
    alpha_of = _manoeuvre(desc, kin)
    dt0 = cfg.integration.timestep
    rate0 = cfg.integration.control_rate_hz

    def run(dt: float) -> tuple[Array, Array] | None:
        rate = min(rate0, 1.0 / dt)
        sub = int(round(1.0 / (rate * dt)))
        c = dataclasses.replace(cfg, integration=Integration(rate, dt, sub,
                                                             cfg.integration.settle_time))
        c = dataclasses.replace(c, imu=dataclasses.replace(c.imu, rate_hz=rate))
        robot = SimRobot(desc, c, seed=seed)
        robot.connect()
        every = max(1, int(round(0.01 * rate)))
        tips = []
        try:
            for k in range(int(round(seconds * rate))):
                t = k / rate
                alpha = alpha_of(min(t, seconds - 1.0))  # hold still for the last second
                robot.write(MotorCommand(t, alpha))
                robot.read()
                if (k + 1) % every == 0:
                    tips.append(robot.truth().tip.position)
        except SimulationError:
            return None
        return np.array(tips), np.array(robot.truth().tip.position)

    ref = run(dt0 / 4.0)
    if ref is None:
        raise SimulationError(f"timestep study: the plant diverged at dt = {dt0 / 4:g} s")
    out = []
    for dt in (dt0 / 4.0, dt0 / 2.0, dt0, 2.0 * dt0):
        res = run(dt)
        entry: dict[str, Any] = {"timestep": dt, "stable": res is not None}
        if res is not None:
            n = min(len(res[0]), len(ref[0]))
            d = np.linalg.norm(res[0][:n] - ref[0][:n], axis=1)
            entry["tip_rms_diff_mm"] = float(np.sqrt(np.mean(d**2))) * 1000.0
            entry["rest_tip_diff_mm"] = float(np.linalg.norm(res[1] - ref[1])) * 1000.0
        out.append(entry)
    return out


def run_checks(args: argparse.Namespace) -> dict[str, Any]:
    """Run every check; returns the JSON document."""
    desc = load_description(args.robot)
    cfg = load_sim_config(args.sim)
    res: dict[str, Any] = {
        "robot": str(args.robot),
        "sim": str(args.sim),
        "plant": {
            "shell_bending_stiffness": desc.backbone.shell_bending_stiffness,
            "rod_bending_stiffness": desc.backbone.rod_bending_stiffness,
            "tendon_axial_stiffness": cfg.tendons.axial_stiffness,
            "tendon_pretension": cfg.tendons.pretension,
            "tendon_frictionloss": cfg.tendons.frictionloss,
            "tendon_friction_model": cfg.tendons.friction_model,
            "timestep": cfg.integration.timestep,
            "substeps": cfg.integration.substeps,
            "armature": cfg.backbone.armature,
            "imu_rate_hz": cfg.imu.rate_hz,
            "mocap_rate_hz": cfg.mocap.rate_hz,
        },
    }
    # timing first: it is the check most sensitive to other load on the machine
    rtf = real_time_factor(desc, cfg, args.rtf_seconds, args.seed)
    res["real_time_factor"] = rtf["real_time_factor"]
    res["real_time"] = rtf
    res["pcc_agreement"] = pcc_agreement(desc, cfg, args.pcc_configs, args.seed, args.settle)
    res["sorosim"] = sorosim_check(args.sorosim_data, args.sorosim_shapes)
    res["payload_sag"] = payload_sag(desc, cfg, args.seed, args.settle)
    res["imu"] = imu_allan_check(cfg.imu, seconds=args.imu_seconds, seed=args.seed)
    if not args.no_timestep_study:
        res["timestep_study"] = timestep_study(desc, cfg, args.seed)
    return res


def _verdict(ok: bool) -> str:
    return "ok" if ok else "FAIL"


def table(res: dict[str, Any]) -> str:
    """The results as a text table."""
    rows: list[tuple[str, str, str, str]] = []
    p = res["pcc_agreement"]
    rows.append(("pcc_agreement.median_tip_error_mm", f"{p['median_tip_error_mm']:.2f}",
                 f"<= {PCC_TARGET_MM:g}", _verdict(p["median_tip_error_mm"] <= PCC_TARGET_MM)))
    rows.append(("  p90 / max [mm]", f"{p['p90_tip_error_mm']:.2f} / {p['max_tip_error_mm']:.2f}",
                 f"n = {p['n_configurations']}", ""))
    for name, s in res["sorosim"].items():
        rows.append((f"sorosim.{name}.mean_tip_error_pct", f"{s['mean_tip_error_pct']:.3f}",
                     f"<= {SOROSIM_TARGET_PCT:g}",
                     _verdict(s["mean_tip_error_pct"] <= SOROSIM_TARGET_PCT)))
        rows.append(("  max [%] / shapes", f"{s['max_tip_error_pct']:.3f}",
                     f"n = {int(s['n_shapes'])}", ""))
    errs = [e["tendon_tip_error_mm"] for e in res["payload_sag"]]
    growing = all(b > a for a, b in zip(errs, errs[1:], strict=False))
    for e in res["payload_sag"]:
        rows.append((f"payload_sag {e['payload_kg'] * 1000:.0f} g: sag / tendon err [mm]",
                     f"{e['tip_sag_mm']:.1f} / {e['tendon_tip_error_mm']:.1f}", "", ""))
    rows.append(("  tendon error grows with payload", str(growing), "True", _verdict(growing)))
    for k in ("gyro_noise_density_ratio", "accel_noise_density_ratio",
              "gyro_bias_instability_ratio"):
        v = float(res["imu"][k])
        rows.append((f"imu.{k}", f"{v:.3f}", f"1 +- {IMU_TOLERANCE:g}",
                     _verdict(abs(v - 1.0) <= IMU_TOLERANCE)))
    rtf = float(res["real_time_factor"])
    rows.append(("real_time_factor", f"{rtf:.1f}", f">= {RTF_TARGET:g}",
                 _verdict(rtf >= RTF_TARGET)))
    rt = res["real_time"]
    rows.append(("  us per tick (best run)", f"{rt['us_per_tick']:.0f}",
                 f"at {rt['control_rate_hz']:g} Hz", ""))
    rows.append(("  runs, GC off / GC on", ", ".join(f"{r:.1f}" for r in rt["runs"]),
                 ", ".join(f"{r:.1f}" for r in rt["runs_gc_on"]), ""))
    if "tendon_forces" in rt:
        rows.append(("  tendon forces from", str(rt["tendon_forces"]), "", ""))
    for e in res.get("timestep_study", []):
        val = ("diverged" if not e["stable"] else
               f"{e['tip_rms_diff_mm']:.3f} / {e['rest_tip_diff_mm']:.3f}")
        rows.append((f"timestep {e['timestep'] * 1000:g} ms: tip rms / rest diff [mm]", val,
                     "vs dt/4", ""))
    w = [max(len(r[i]) for r in rows) for i in range(4)]
    head = ("metric", "value", "target", "")
    lines = ["  ".join(h.ljust(w[i]) for i, h in enumerate(head)).rstrip(),
             "  ".join("-" * w[i] for i in range(3))]
    lines += ["  ".join(r[i].ljust(w[i]) for i in range(4)).rstrip() for r in rows]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run the checks, print the table and write the JSON."""
    res = run_checks(args)
    print(table(res))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0
