"""The control loop: read -> estimate -> reference -> IK -> smooth -> write -> log.

One tick per control period. On the simulated plant the loop runs in lockstep
as fast as it can (each ``write`` advances the plant one period); on hardware it
runs at a fixed rate on a monotonic clock and counts overruns.

Each tick is split at the write. The latency-critical path, timed as the
*tick* (``tick_s``, report ``timing.tick_us_*``), is read -> the feedback
estimator (``EstimatorBank.update_feedback``) -> reference -> IK -> ruckig ->
write. Right after the write, still every tick and on the same frame, the
other estimators catch up (``EstimatorBank.update_others``), the raw sensors
are recorded and the motion capture is scored. The *cycle* (``cycle_s``,
``timing.cycle_us_*``) is all of that: the tick plus the side estimators,
recording and scoring, i.e. the controller's whole work per tick. Neither
includes plant physics (read/write) or telemetry (measured by its sink).

Phases: a straight static window (``controller.calibration_s``) calibrates the
multi-IMU estimators; then the payload is attached (sim) and, after
``controller.settle_s``, the reference starts at reference time 0.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from controller.estimators import ESTIMATORS, EstimatorBank
from controller.evaluation import Evaluator, Segment, Trace
from controller.experiments import Experiment, IkConfig
from controller.feedback_filter import CorrectionFilter
from controller.ik import (
    BendConeLimit,
    ConfigRateLimit,
    DampingTask,
    IkReference,
    IkSolver,
    Limit,
    MotorRateLimit,
    MotorStrokeLimit,
    PostureTask,
    Task,
    TendonTensionLimit,
    TipAttitudeTask,
    TipPositionTask,
)
from controller.metrics import RunStats, percentiles_us
from controller.recording import SensorRecorder
from controller.smoothing import MotorSmoother
from estimation.kinematics import Kinematics, friction_winding
from hardware.errors import TdcrError
from hardware.interface import Robot
from hardware.messages import MotorCommand, SensorFrame
from trajectories.base import Reference

Array = NDArray[np.float64]

#: Called with (tick index, total ticks) every few hundred ticks.
Progress = Callable[[int, int], None]


class TickSink(Protocol):
    """Telemetry the loop feeds after each write (off the timed section)."""

    def __call__(self, loop: ControlLoop, frame: SensorFrame, applied: MotorCommand,
                 tick_s: float) -> None:
        """Take one tick."""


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
        max_bend_rad: Per estimator, the largest theta seen per section [rad].
        cycle_s: Whole controller work of every tick: the tick plus the side
            estimators, recording and scoring (telemetry excluded) [s].
    """

    complete: bool
    stop_reason: str
    sim_time: float
    wall_time: float
    ticks: int
    stats: RunStats
    segments: list[Segment]
    tick_s: NDArray[np.float32]
    overruns: int
    health: dict[str, int]
    trace: Trace
    ik_summary: dict[str, Any]
    smoothing_summary: dict[str, Any]
    peak_tip_speed: float
    max_bend_rad: dict[str, list[float]] = field(default_factory=dict)
    cycle_s: NDArray[np.float32] = field(default_factory=lambda: np.zeros(0, np.float32))

    def cycle_block(self) -> dict[str, float]:
        """``cycle_us_{median,p99,max}`` of :attr:`cycle_s` [us] (NaN if empty)."""
        c = percentiles_us(self.cycle_s)
        return {"cycle_us_median": c["median"], "cycle_us_p99": c["p99"],
                "cycle_us_max": c["max"]}


def build_ik(kin: Kinematics, cfg: IkConfig, dt: float, reference_kind: str) -> IkSolver:
    """The IK of DESIGN section 4 for a reference kind.

    Args:
        kin: Kinematics.
        cfg: Weights, gains and limits.
        dt: Control period [s].
        reference_kind: ``position`` or ``attitude``.

    Returns:
        A set-up solver.
    """
    tasks: list[Task] = []
    if reference_kind == "attitude":
        tasks.append(TipAttitudeTask(cfg.attitude_weight or 1.0e2, cfg.attitude_gain))
    else:
        tasks.append(TipPositionTask(cfg.position_weight, cfg.position_gain))
        if cfg.attitude_weight > 0.0:
            tasks.append(TipAttitudeTask(cfg.attitude_weight, cfg.attitude_gain))
    tasks.append(PostureTask(cfg.posture_weight, cfg.posture_gain))
    tasks.append(DampingTask(math.sqrt(cfg.damping)))
    limits: list[Limit] = [
        BendConeLimit(cfg.cone_facets),
        ConfigRateLimit(cfg.q_rate_max),
        MotorStrokeLimit(),
        MotorRateLimit(),
    ]
    if not kin.desc.tendons.rigid:
        limits.append(TendonTensionLimit())
    return IkSolver(kin, tasks, limits, dt, jacobian_at=cfg.jacobian_at)


class ControlLoop:
    """Wires robot, estimators, reference, IK and smoothing for one run.

    Args:
        exp: The experiment.
        robot: A connected robot (any backend).
        kin: Kinematics of the robot description.
        reference: The tip reference.
        segments: Stages/cycles scored separately; a segment's payload is
            applied at its start (sim only).
        recorder: Raw sensor recording, if any.
        sink: Telemetry fed after each write, if any.
    """

    def __init__(self, exp: Experiment, robot: Robot, kin: Kinematics, reference: Reference,
                 segments: Sequence[Segment] = (), recorder: SensorRecorder | None = None,
                 sink: TickSink | None = None) -> None:
        if reference.kind not in ("position", "attitude", "configuration"):
            raise TdcrError(f"the control loop tracks position, attitude or configuration "
                            f"references, not '{reference.kind}'")
        self.exp = exp
        self.robot = robot
        self.kin = kin
        self.desc = robot.desc
        self.reference = reference
        self.recorder = recorder
        self.sink = sink
        self.dt = 1.0 / exp.controller.rate_hz
        self.m = kin.motor_matrix
        self.bank = EstimatorBank(self.desc, kin, exp.controller.rate_hz,
                                  exp.controller.feedback, exp.fused_params)
        self.ik = build_ik(kin, exp.ik, self.dt,
                           "position" if reference.kind == "configuration" else reference.kind)
        self._cone = np.array([s.max_bend * math.cos(math.pi / exp.ik.cone_facets)
                               for s in self.desc.sections])
        mot = self.desc.motors
        n_m = self.desc.n_motors
        self.smoother = (
            MotorSmoother(n_m, self.dt, [mot.max_velocity] * n_m, [mot.max_acceleration] * n_m,
                          [mot.max_jerk] * n_m, gain=exp.smoothing_gain)
            if exp.smoothing else None
        )
        self.feedback = exp.controller.feedback
        self.q_cmd = np.zeros(self.desc.n_q)
        self.q_rate = np.zeros(self.desc.n_q)
        self.alpha_target = np.zeros(n_m)
        self.alpha_rate = np.zeros(n_m)
        self._friction_amp = friction_winding(self.desc)
        self._friction_on = bool(exp.controller.friction_compensation and self._friction_amp.any())
        self._friction_eps = 0.2  # [rad/s] motor speed over which the compensation fades in
        self._lp_gain = self.dt / 0.2  # rate low-pass, 0.2 s time constant
        self._rate_lp = np.zeros(n_m)
        self._fric = np.zeros(n_m)
        self.feedback_filter = CorrectionFilter(self.desc.n_q,
                                                exp.controller.feedback_cutoff_hz, self.dt)
        self.t0 = exp.controller.calibration_s + exp.controller.settle_s
        self.t_ref = -self.t0
        self.last_ref: Any = None
        self.last_ik: Any = None
        self.limit_clamps = 0
        self.evaluator = Evaluator(kin, ESTIMATORS, reference, self.feedback, self.t0,
                                   exp.metrics_skip_s, segments)
        self.segments = self.evaluator.segments

    def _estimate_q(self) -> Array:
        if not self.bank.calibrated:
            return self.q_cmd
        # once per tick: the filter advances on every call
        return self.feedback_filter.update(self.bank.q[self.feedback], self.q_cmd)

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
        ev = self.evaluator
        ctl = exp.controller
        n_ticks = int(round((self.t0 + duration) / self.dt))
        # float32: 8 bytes per tick for both (14 MB at 1800 s), exact to ~0.1 us;
        # full() takes the memory up front, so the run's RSS does not grow into it
        tick_s = np.full(n_ticks, 0.0, dtype=np.float32)
        cycle_s = np.full(n_ticks, 0.0, dtype=np.float32)
        clock = time.perf_counter
        overruns = 0
        complete = False
        reason = ""
        k = -1
        calib_t = ctl.calibration_s
        payload_applied = False
        realtime = not robot.lockstep
        ref_kind = self.reference.kind
        ikref_pos = ref_kind == "position"
        seg_payloads = [(s.start, s.payload_kg) for s in self.segments if s.payload_kg >= 0.0]
        next_seg = 0
        wall0 = time.perf_counter()
        deadline = time.monotonic()
        try:
            for k in range(n_ticks):
                frame = robot.read()
                tc = clock()
                t = (k + 1) * self.dt
                bank.update_feedback(frame, collect_calibration=t <= calib_t)
                if not bank.calibrated and t >= calib_t:
                    bank.calibrate()
                self.t_ref = t_ref = t - self.t0
                if t_ref >= 0.0 and ref_kind == "configuration":
                    ref = self.reference.sample(t_ref)
                    self.last_ref = ref
                    self._configuration_step(ref)
                    np.dot(self.m, self.q_cmd, out=self.alpha_target)
                    np.dot(self.m, self.q_rate, out=self.alpha_rate)
                elif t_ref >= 0.0:
                    ref = self.reference.sample(t_ref)
                    self.last_ref = ref
                    ikr = (IkReference(position=ref.position, velocity=ref.velocity) if ikref_pos
                           else IkReference(roll_pitch=ref.roll_pitch,
                                            roll_pitch_rate=ref.roll_pitch_rate))
                    res = self.ik.step(self._estimate_q(), None, ikr, self.q_cmd)
                    self.last_ik = res
                    self.q_cmd = res.q_cmd
                    np.multiply(res.dq, 1.0 / self.dt, out=self.q_rate)
                    np.dot(self.m, self.q_cmd, out=self.alpha_target)
                    np.dot(self.m, self.q_rate, out=self.alpha_rate)
                if self._friction_on and t_ref >= 0.0:
                    # wind against the holes' friction in each motor's direction of motion
                    # direction from the low-passed motor rate: the IK's per-tick rate is
                    # noisy, and a flickering sign would shake the robot
                    self._rate_lp += self._lp_gain * (self.alpha_rate - self._rate_lp)
                    np.multiply(self._rate_lp, 1.0 / self._friction_eps, out=self._fric)
                    np.tanh(self._fric, out=self._fric)
                    self._fric *= self._friction_amp
                    self.alpha_target += self._fric
                alpha = (self.smoother.update(self.alpha_target, self.alpha_rate)
                         if self.smoother is not None else self.alpha_target)
                cmd = MotorCommand(t, alpha.copy())
                dt_tick = clock() - tc
                tick_s[k] = dt_tick
                applied = robot.write(cmd)
                if applied.any_clamped:
                    self.limit_clamps += 1

                # Off the critical path, same frame: the other estimators,
                # recording, scoring (together with the tick: the cycle).
                ts = clock()
                bank.update_others()
                if self.recorder is not None:
                    self.recorder.frame(k, frame)
                for gt in frame.truth:
                    ev.on_truth(gt, bank.q, bank.calibrated)
                cycle_s[k] = dt_tick + (clock() - ts)
                # Not controller work: telemetry, the payload schedule, progress.
                if self.sink is not None:
                    self.sink(self, frame, applied, dt_tick)
                if bank.calibrated and not payload_applied:
                    payload_applied = True
                    self._set_payload(exp.payload_kg)
                    self._schedule_pushes()
                while next_seg < len(seg_payloads) and t_ref >= seg_payloads[next_seg][0]:
                    self._set_payload(seg_payloads[next_seg][1])
                    next_seg += 1
                if progress is not None and k % 500 == 0:
                    progress(k, n_ticks)
                if should_stop is not None and should_stop():
                    reason = "stopped"
                    break
                if realtime:
                    deadline += self.dt
                    slack = deadline - time.monotonic()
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
        done = k + 1 if complete else max(k, 0)
        if progress is not None:
            progress(done, n_ticks)
        return LoopResult(
            complete=complete,
            stop_reason=reason,
            sim_time=self.t_ref,
            wall_time=wall,
            ticks=done,
            stats=ev.stats,
            segments=ev.segments,
            tick_s=tick_s[:done],
            overruns=overruns,
            health={
                "qp_failures": int(self.ik.failures),
                "watchdog_trips": int(getattr(robot, "watchdog_trips", 0)),
                "imu_frames_dropped": int(bank.imu_frames_dropped),
                "samples_rejected": int(bank.samples_rejected),
                "limit_clamps": int(self.limit_clamps),
            },
            trace=ev.trace,
            ik_summary=self.ik.summary(),
            smoothing_summary=self.smoother.lag_summary() if self.smoother is not None else {},
            peak_tip_speed=ev.peak_tip_speed,
            max_bend_rad=ev.max_bend,
            cycle_s=cycle_s[:done],
        )

    def _configuration_step(self, ref: Any) -> None:
        """Track a configuration reference in joint space, within the limits.

        dq = dt q_rate + K dt (q_ref - q_hat), each entry rate-limited, then
        each section's bending vector kept inside the polygonal cone's inscribed
        circle; the motor stroke and rate are enforced by the robot and ruckig.
        """
        ik = self.exp.ik
        k = min(ik.position_gain * self.dt, 1.0)
        dq = self.dt * ref.q_rate + k * (ref.q - self._estimate_q())
        lim = ik.q_rate_max * self.dt
        np.clip(dq, -lim, lim, out=dq)
        q = self.q_cmd + dq
        for i, cap in enumerate(self._cone):
            th = math.hypot(q[2 * i], q[2 * i + 1])
            if th > cap:
                q[2 * i : 2 * i + 2] *= cap / th
        np.multiply(q - self.q_cmd, 1.0 / self.dt, out=self.q_rate)
        self.q_cmd = q

    def _set_payload(self, kg: float) -> None:
        setter = getattr(self.robot, "set_payload", None)
        if setter is not None:
            setter(kg)
            self.evaluator.payload_kg = kg

    def _schedule_pushes(self) -> None:
        pusher = getattr(self.robot, "push", None)
        if pusher is not None:
            for p in self.exp.pushes:
                pusher(p.disk, np.asarray(p.force), self.t0 + p.start, p.duration)
