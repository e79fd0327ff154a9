"""The control loop: read -> estimate -> reference -> IK -> smooth -> write -> log.

One tick per control period. On the simulated plant the loop runs in lockstep
as fast as it can (each ``write`` advances the plant one period); on hardware it
runs at a fixed rate on a monotonic clock and counts overruns. The tick time
reported is the controller's own work, plant physics (read/write) excluded.

Phases: a straight static window (``controller.calibration_s``) calibrates the
multi-IMU estimators; then the payload is attached (sim) and, after
``controller.settle_s``, the reference starts at reference time 0.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.estimators import ESTIMATORS, EstimatorBank
from controller.experiments import Experiment
from controller.ik import IkSolver
from controller.metrics import (
    ErrorStats,
    RunStats,
    angle_between,
    roll_pitch_of_matrix,
    roll_pitch_of_quat,
    z_axis_of_quat,
)
from controller.smoothing import MotorSmoother
from estimation.kinematics import Kinematics
from hardware.errors import TdcrError
from hardware.interface import Robot
from hardware.messages import MotorCommand, SensorFrame
from trajectories.base import Reference

Array = NDArray[np.float64]

#: Called with (tick index, total ticks) every few hundred ticks.
Progress = Callable[[int, int], None]


@dataclass
class Trace:
    """Decimated time series for plots (about 50 Hz), per capture.

    Attributes:
        t: Reference time [s].
        ref: Reference tip position (NaN when none) [m].
        ref_rp: Reference roll/pitch (NaN when none) [rad].
        truth: Truth tip position [m].
        truth_rp: Truth tip roll/pitch [rad].
        est: Per estimator, tip position [m].
        err: Per estimator, tip error against truth [m].
        payload_kg: Payload at that time [kg].
    """

    t: list[float] = field(default_factory=list)
    ref: list[Array] = field(default_factory=list)
    ref_rp: list[Array] = field(default_factory=list)
    truth: list[Array] = field(default_factory=list)
    truth_rp: list[Array] = field(default_factory=list)
    est: dict[str, list[Array]] = field(default_factory=dict)
    err: dict[str, list[float]] = field(default_factory=dict)
    payload_kg: list[float] = field(default_factory=list)

    def arrays(self) -> dict[str, Any]:
        """The trace as numpy arrays."""
        return {
            "t": np.array(self.t),
            "ref": np.array(self.ref).reshape(-1, 3),
            "ref_rp": np.array(self.ref_rp).reshape(-1, 2),
            "truth": np.array(self.truth).reshape(-1, 3),
            "truth_rp": np.array(self.truth_rp).reshape(-1, 2),
            "est": {k: np.array(v).reshape(-1, 3) for k, v in self.est.items()},
            "err": {k: np.array(v) for k, v in self.err.items()},
            "payload_kg": np.array(self.payload_kg),
        }


@dataclass
class Segment:
    """A named slice of reference time with its own statistics (stage or cycle).

    Attributes:
        name: Label.
        start: Reference time it starts [s].
        end: Reference time it ends [s].
        payload_kg: Payload during it (sim) [kg].
        stats: Its accumulators.
    """

    name: str
    start: float
    end: float
    payload_kg: float = 0.0
    stats: RunStats = field(default_factory=RunStats)


@dataclass
class LoopResult:
    """What a run measured.

    Attributes:
        complete: Whether the run reached its end.
        stop_reason: Why it stopped early ("" when complete).
        sim_time: Reference time reached [s].
        wall_time: Wall-clock time of the loop [s].
        ticks: Ticks run [-].
        stats: Whole-run accumulators.
        segments: Per-stage or per-cycle accumulators.
        tick_s: Controller time of every tick [s].
        overruns: Ticks that missed their deadline (hardware) [-].
        health: Counters.
        trace: Decimated series for plots.
        ik_summary: The IK's solve-time and status summary.
        smoothing_summary: The smoother's lag summary.
        peak_tip_speed: Largest truth tip speed [m/s].
        max_bend_rad: Per section, the largest theta seen per estimator [rad].
    """

    complete: bool
    stop_reason: str
    sim_time: float
    wall_time: float
    ticks: int
    stats: RunStats
    segments: list[Segment]
    tick_s: Array
    overruns: int
    health: dict[str, int]
    trace: Trace
    ik_summary: dict[str, Any]
    smoothing_summary: dict[str, Any]
    peak_tip_speed: float
    max_bend_rad: dict[str, list[float]]


class ControlLoop:
    """Wires robot, estimators, reference, IK and smoothing for one run.

    Args:
        exp: The experiment.
        robot: A connected robot (any backend).
        kin: Kinematics of the robot description.
        reference: The tip reference.
        segments: Optional stages/cycles to account separately; each may carry
            a payload applied at its start (sim only).
        on_tick: Optional telemetry sink called after each write (off the
            controller's timed section).
    """

    def __init__(
        self,
        exp: Experiment,
        robot: Robot,
        kin: Kinematics,
        reference: Reference,
        segments: list[Segment] | None = None,
        on_tick: Callable[[ControlLoop, SensorFrame, MotorCommand], None] | None = None,
    ) -> None:
        self.exp = exp
        self.robot = robot
        self.kin = kin
        self.desc = robot.desc
        self.reference = reference
        self.segments = segments or []
        self.on_tick = on_tick
        self.dt = 1.0 / exp.controller.rate_hz
        self.m = kin.motor_matrix
        self.bank = EstimatorBank(self.desc, self.m, exp.controller.rate_hz)
        self.ik = IkSolver.from_config(kin, self.desc, exp.ik, self.dt)
        mot = self.desc.motors
        n_m = self.desc.n_motors
        self.smoother = MotorSmoother(
            n_m, self.dt, [mot.max_velocity] * n_m, [mot.max_acceleration] * n_m,
            [mot.max_jerk] * n_m,
        ) if exp.smoothing else None
        self.feedback = exp.controller.feedback
        self.q_cmd = np.zeros(self.desc.n_q)
        self.alpha_target = np.zeros(n_m)
        self.alpha_rate = np.zeros(n_m)
        self.last_cmd = MotorCommand(0.0, np.zeros(n_m), (False,) * n_m)
        self.t0 = exp.controller.calibration_s + exp.controller.settle_s
        self.t_ref = -self.t0
        self.limit_clamps = 0
        self.payload_now = 0.0

    # The hot path -----------------------------------------------------------------
    def _estimate_q(self) -> Array:
        return self.bank.q[self.feedback] if self.bank.calibrated else self.q_cmd

    def run(self, duration: float, progress: Progress | None = None,
            should_stop: Callable[[], bool] | None = None) -> LoopResult:
        """Run until ``duration`` seconds of reference time have passed.

        Args:
            duration: Reference time to run [s] (after calibration and settling).
            progress: Optional progress callback.
            should_stop: Polled every tick; True ends the run early.

        Returns:
            The measurements, complete or not. Ctrl-C and TdcrErrors end the
            run early with ``complete = False`` and keep what was measured.
        """
        exp = self.exp
        robot = self.robot
        bank = self.bank
        ctl = exp.controller
        n_ticks = int(round((self.t0 + duration) / self.dt))
        tick_s = np.zeros(n_ticks)
        stats = RunStats()
        for name in ESTIMATORS:
            stats.estimation[name] = ErrorStats()
            stats.estimation_rp[name] = ErrorStats()
        trace = Trace(est={k: [] for k in ESTIMATORS}, err={k: [] for k in ESTIMATORS})
        seg_idx = 0
        last_trace_t = -math.inf
        prev_truth: tuple[float, Array] | None = None
        peak_speed = 0.0
        max_bend = {k: [0.0] * self.desc.n_sections for k in ESTIMATORS}
        overruns = 0
        complete = False
        reason = ""
        k = 0
        calibrated_at = ctl.calibration_s
        payload_applied = False
        fast_tip = self.kin.fast_tip
        realtime = not robot.lockstep
        wall0 = time.perf_counter()
        next_deadline = time.monotonic()
        try:
            for k in range(n_ticks):
                frame = robot.read()
                t_clock = time.perf_counter()
                t = (k + 1) * self.dt
                in_calib = t <= calibrated_at
                bank.update(frame, collect_calibration=in_calib)
                if not bank.calibrated and t >= calibrated_at:
                    bank.calibrate()
                if bank.calibrated and not payload_applied:
                    payload_applied = True
                    self._apply_payload_and_pushes(exp.payload_kg)
                self.t_ref = t_ref = t - self.t0
                if t_ref >= 0.0:
                    ref = self.reference.sample(t_ref)
                    res = self.ik.step(self._estimate_q(), ref, self.q_cmd)
                    self.q_cmd = res.q_cmd
                    np.dot(self.m, self.q_cmd, out=self.alpha_target)
                    np.dot(self.m, res.q_dot, out=self.alpha_rate)
                if self.smoother is not None:
                    alpha = self.smoother.update(self.alpha_target, self.alpha_rate)
                else:
                    alpha = self.alpha_target
                cmd = MotorCommand(t, alpha.copy())
                tick_s[k] = time.perf_counter() - t_clock
                applied = robot.write(cmd)
                if applied.any_clamped:
                    self.limit_clamps += 1
                self.last_cmd = applied
                if self.on_tick is not None:
                    self.on_tick(self, frame, applied)

                # Metrics at every motion-capture sample (off the timed section).
                for gt in frame.truth:
                    tr = gt.t - self.t0
                    truth_p = np.asarray(gt.tip.position)
                    truth_z = z_axis_of_quat(gt.tip.quat)
                    truth_rp = roll_pitch_of_quat(gt.tip.quat)
                    if prev_truth is not None and gt.t > prev_truth[0]:
                        v = float(np.linalg.norm(truth_p - prev_truth[1])) / (gt.t - prev_truth[0])
                        peak_speed = max(peak_speed, v)
                    prev_truth = (gt.t, truth_p)
                    if not bank.calibrated or tr < 0.0:
                        continue
                    ref_s = self.reference.sample(tr)
                    while seg_idx < len(self.segments) and tr >= self.segments[seg_idx].end:
                        seg_idx += 1
                    seg = self.segments[seg_idx] if seg_idx < len(self.segments) else None
                    if seg is not None and tr < seg.start:
                        seg = None
                    targets = [stats] + ([seg.stats] if seg is not None else [])
                    if seg is not None and not seg.stats.estimation:
                        for name in ESTIMATORS:
                            seg.stats.estimation[name] = ErrorStats()
                            seg.stats.estimation_rp[name] = ErrorStats()
                    counts = tr >= exp.metrics_skip_s
                    est_tips: dict[str, Array] = {}
                    for name in ESTIMATORS:
                        q = bank.q[name]
                        fast_tip(q)
                        p_est = fast_tip.res[0].copy()
                        r_est = fast_tip.out(1, (3, 3))
                        est_tips[name] = p_est
                        e = float(np.linalg.norm(p_est - truth_p))
                        e_rp = angle_between(r_est[:, 2], truth_z)
                        for st in targets:
                            st.estimation[name].add(e)
                            st.estimation_rp[name].add(e_rp)
                        th = np.hypot(q[0::2], q[1::2])
                        mb = max_bend[name]
                        for i, v_th in enumerate(th):
                            if v_th > mb[i]:
                                mb[i] = float(v_th)
                    fb_tip = est_tips.get(self.feedback, est_tips["paper"])
                    if counts:
                        if ref_s.position is not None:
                            rp_ = np.asarray(ref_s.position)
                            for st in targets:
                                st.tip.add(float(np.linalg.norm(truth_p - rp_)))
                                st.control.add(float(np.linalg.norm(fb_tip - rp_)))
                        if ref_s.roll_pitch is not None:
                            rr, pp = ref_s.roll_pitch
                            fast_tip(bank.q[self.feedback])
                            fb_rp = roll_pitch_of_matrix(fast_tip.out(1, (3, 3)))
                            for st in targets:
                                st.roll.add(truth_rp[0] - rr)
                                st.pitch.add(truth_rp[1] - pp)
                                st.control_roll.add(fb_rp[0] - rr)
                                st.control_pitch.add(fb_rp[1] - pp)
                    if tr - last_trace_t >= 0.02:
                        last_trace_t = tr
                        trace.t.append(tr)
                        trace.ref.append(np.asarray(ref_s.position) if ref_s.position is not None
                                         else np.full(3, np.nan))
                        trace.ref_rp.append(np.asarray(ref_s.roll_pitch) if ref_s.roll_pitch
                                            is not None else np.full(2, np.nan))
                        trace.truth.append(truth_p)
                        trace.truth_rp.append(np.asarray(truth_rp))
                        for name in ESTIMATORS:
                            trace.est[name].append(est_tips[name])
                            trace.err[name].append(float(np.linalg.norm(est_tips[name] - truth_p)))
                        trace.payload_kg.append(self.payload_now)

                # Stage payloads (sim): apply at the start of each segment.
                if self.segments and t_ref >= 0.0:
                    for sg in self.segments:
                        if sg.start <= t_ref < sg.start + self.dt and sg.payload_kg != self.payload_now:
                            self._apply_payload_and_pushes(sg.payload_kg, pushes=False)
                if progress is not None and k % 500 == 0:
                    progress(k, n_ticks)
                if should_stop is not None and should_stop():
                    reason = "stopped"
                    break
                if realtime:
                    next_deadline += self.dt
                    slack = next_deadline - time.monotonic()
                    if slack > 0:
                        time.sleep(slack)
                    else:
                        overruns += 1
            else:
                complete = True
        except KeyboardInterrupt:
            reason = "interrupted (Ctrl-C)"
        except TdcrError as exc:
            reason = f"error: {exc}"
        wall = time.perf_counter() - wall0
        ticks_done = k + 1 if n_ticks else 0
        if progress is not None:
            progress(ticks_done, n_ticks)
        return LoopResult(
            complete=complete,
            stop_reason=reason,
            sim_time=self.t_ref,
            wall_time=wall,
            ticks=ticks_done,
            stats=stats,
            segments=self.segments,
            tick_s=tick_s[:ticks_done],
            overruns=overruns,
            health={
                "qp_failures": int(self.ik.failures),
                "watchdog_trips": int(getattr(robot, "watchdog_trips", 0)),
                "imu_frames_dropped": int(bank.imu_frames_dropped),
                "samples_rejected": int(bank.samples_rejected),
                "limit_clamps": int(self.limit_clamps),
            },
            trace=trace,
            ik_summary=self.ik.summary(),
            smoothing_summary=self.smoother.lag_summary() if self.smoother is not None else {},
            peak_tip_speed=peak_speed,
            max_bend_rad=max_bend,
        )

    def _apply_payload_and_pushes(self, payload_kg: float, pushes: bool = True) -> None:
        robot: Any = self.robot
        if hasattr(robot, "set_payload"):
            robot.set_payload(payload_kg)
            self.payload_now = payload_kg
        if pushes and hasattr(robot, "push"):
            for p in self.exp.pushes:
                robot.push(p.disk, np.asarray(p.force), self.t0 + p.start, p.duration)
