"""All shape estimators side by side, fed from the same sensor frames.

Every run (and every replay) compares them on identical data:

- ``tendon``: q = M^-1 alpha from the motor encoders (the conventional method);
- ``paper``: the seed paper's EKF per IMU (Algorithm 1 with its published
  constants; renormalised, with the covariance mapped through the
  normalisation), then theta/phi from adjacent disks;
- ``tdcr``: our single-IMU filter per IMU, then the same multi-IMU step;
- ``fused``: one PCC-constrained filter over all IMUs with gyro-bias states and
  a weak tendon prior (:mod:`estimation.fused`).

The bank calibrates every estimator from the straight static window at
start-up: the mean accelerometer reading per IMU and the filters' orientations
give the mounting tilts and initial yaws, and the mean gyro reading gives each
gyro's start-up offset, which is removed from every later sample fed to the
per-IMU filters (as IMU drivers do; the filters themselves are unchanged, and
the fused estimator takes it as its initial bias state).

The control loop needs only the feedback estimator before it can command the
motors, so the bank splits each frame (given ``feedback``):
:meth:`EstimatorBank.update_feedback` runs the feedback estimator alone (the
latency-critical path), and :meth:`EstimatorBank.update_others` the rest, on
the same frame, after the command is written. For ``paper`` and ``tdcr`` the
feedback part is one compiled call (the three single-IMU filter steps and the
multi-IMU step together, :class:`FeedbackImuStep`) when the frame carries one
valid sample per IMU, as the loop's frames do; any other frame (a missing,
extra or rejected sample, or before calibration) runs every estimator in
:meth:`~EstimatorBank.update_feedback`, exactly as :meth:`~EstimatorBank.update`
does. Either way every estimator sees every frame and the results are those
of :meth:`~EstimatorBank.update` (tested to the bit).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from estimation.compiled import FastFunction, compile_native
from estimation.fused import FusedEstimator, FusedParams, frame_arrays
from estimation.imu_ekf import (
    PaperEkf,
    TdcrFilter,
    TdcrFilterParams,
    _StreamingFilter,
    input_status,
)
from estimation.kinematics import Kinematics
from estimation.multi_imu import MultiImuShape, shape_expression
from estimation.tendon import TendonEstimator
from hardware.description import RobotDescription
from hardware.errors import TdcrError
from hardware.messages import SensorFrame

Array = NDArray[np.float64]

#: Estimator names, in report order.
ESTIMATORS = ("tendon", "paper", "tdcr", "fused")

#: The bank subtracts each gyro's mean over the static window, so what bias is
#: left is the window's noise and the slow drift: the tdcr filters start with
#: 0.01 deg/s of bias uncertainty, not the 0.5 deg/s of an unknown turn-on bias.
#: With 0.5 they learned spurious biases of up to 16 mrad/s from the robot's
#: motion (full-length suite: figure-8 9.7 -> 1.1 mm, spiral 18.8 -> 4.5 mm).
BANK_TDCR_PARAMS = TdcrFilterParams(bias_sigma_init=math.radians(0.01))


class FeedbackImuStep:
    """One compiled call for n single-IMU filter steps and their multi-IMU step.

    Inputs are bound in place: each filter's state (through
    :meth:`~estimation.imu_ekf._StreamingFilter.bind_state`, so all states sit
    in one (n, nx) array), the gyro offsets, the multi-IMU calibration, and the
    (n, 7) sample rows (gyro [rad/s], acc [m/s^2], dt [s]) the caller fills.
    The call returns every filter's next state and orientation, the bending
    vectors from those orientations, and per IMU the worse of the filter's own
    input status and a gate's (the bank's acceptance test: TdcrFilter's
    saturation limits). The expressions are the filters' and the shape's own,
    so the results are theirs; nothing is written back until :meth:`commit`.

    Args:
        filters: One initialised-or-not filter per IMU, all of one class.
        shape: The multi-IMU step they feed.
        gyro_offset: (n, 3) gyro start-up offsets, subtracted from the rows'
            gyro (the array itself is bound, later writes count) [rad/s].
        gate_saturation: (gyro [rad/s], acc [m/s^2]) limits of the gate.

    Attributes:
        rows: (n, 7) sample rows to fill before :meth:`__call__`.
        status: (n,) worst status per IMU after a call (0 valid).
        q: (2n,) bending vectors after a call [rad].
        backend: ``"c"`` or ``"vm (...)"``.
    """

    def __init__(self, filters: Sequence[_StreamingFilter], shape: MultiImuShape,
                 gyro_offset: Array, gate_saturation: tuple[float, float]) -> None:
        n = len(filters)
        nx = filters[0].state_size
        self.n = n
        self.filters = list(filters)
        self.states = np.zeros((n, nx))
        self.quats = np.zeros((n, 4))
        for i, f in enumerate(self.filters):
            f.bind_state(self.states[i], self.quats[i])
        xs = ca.SX.sym("x", nx, n)
        us = ca.SX.sym("u", 7, n)
        off = ca.SX.sym("gyro_offset", 3, n)
        g = ca.SX.sym("G", 3, 3 * n)
        d = ca.SX.sym("D", 3, 3 * n)
        x_out, q_out, st_out = [], [], []
        for i, f in enumerate(self.filters):
            # The filter sees gyro - offset, as EstimatorBank.update feeds it.
            u = ca.vertcat(us[0:3, i] - off[:, i], us[3:7, i])
            xn, q, st = f.symbolic_step(xs[:, i], u)
            x_out.append(xn)
            q_out.append(q)
            st_out.append(ca.fmax(st, input_status(u, *gate_saturation)))
        quats = ca.horzcat(*q_out)
        fun = ca.Function(
            f"feedback_{type(filters[0]).__name__.lower()}_{n}",
            [xs, us, off, g, d],
            [ca.vertcat(*x_out), ca.vec(quats), ca.vertcat(*st_out),
             shape_expression(quats, g, d)],
        )
        fun, self.backend = compile_native(fun)
        self._fn = FastFunction(fun)
        a = self._fn.args
        self.rows = a[1].reshape(n, 7)  # (7, n) column-major = (n, 7) row-major
        gbuf, dbuf = shape.calibration_buffers
        if gyro_offset.shape != (n, 3) or not gyro_offset.flags.c_contiguous:
            raise TdcrError(f"FeedbackImuStep: gyro_offset must be a contiguous ({n}, 3) array")
        for i, arr in ((0, self.states.reshape(-1)), (2, gyro_offset.reshape(-1)), (3, gbuf),
                       (4, dbuf)):
            self._fn._buf.set_arg(i, memoryview(arr))  # type: ignore[call-arg,arg-type]
            a[i] = arr
        r = self._fn.res
        self._x_next = r[0].reshape(n, nx)
        self._q_next = r[1].reshape(n, 4)
        self.status = r[2]
        self.q = r[3]
        self._eval = self._fn._eval

    def __call__(self) -> bool:
        """Evaluate on the current rows; True if every IMU's status is 0."""
        self._eval()
        return not self.status.any()

    def commit(self) -> None:
        """Take the evaluated step: every filter's state and orientation."""
        self.states[:] = self._x_next
        self.quats[:] = self._q_next
        for f in self.filters:
            f.commit()


class EstimatorBank:
    """The estimators of one run.

    Args:
        desc: Robot description.
        kin: Its kinematics (motor map, and the fused estimator's model).
        rate_hz: Control rate: one sensor frame per period [Hz].
        feedback: The estimator the controller closes the loop on; given, the
            bank can split each frame into :meth:`update_feedback` and
            :meth:`update_others`. None: :meth:`update` only (e.g. replay).
        fused_params: Noise model of the fused estimator (None: the defaults).

    Attributes:
        q: Latest q (2n,) [rad] per estimator name (views, updated in place).
        calibrated: Whether the multi-IMU steps are calibrated.
        samples_rejected: IMU samples refused for NaN/inf or saturation [-].
        samples_used: IMU samples accepted [-].
        imu_frames_dropped: Samples the robot reported lost [-].
        fast_frames: Frames whose feedback part ran as one compiled call [-].
    """

    def __init__(self, desc: RobotDescription, kin: Kinematics, rate_hz: float,
                 feedback: str | None = None, fused_params: FusedParams | None = None) -> None:
        if feedback is not None and feedback not in ESTIMATORS:
            raise TdcrError(f"feedback estimator '{feedback}'; expected one of {ESTIMATORS}")
        n = desc.n_imus
        self.n = n
        self.feedback = feedback
        self.paper_filters = [PaperEkf() for _ in range(n)]
        self.tdcr_filters = [TdcrFilter(BANK_TDCR_PARAMS) for _ in range(n)]
        self.paper_shape = MultiImuShape(n, desc.gravity_in_base)
        self.tdcr_shape = MultiImuShape(n, desc.gravity_in_base)
        self.tendon = TendonEstimator(kin.motor_matrix)
        self.fused = FusedEstimator(desc, kin, fused_params)
        self._gyro = np.zeros((n, 3))
        self._acc = np.zeros((n, 3))
        self._valid = np.zeros(n, dtype=bool)
        self._gyro_sum = np.zeros((n, 3))
        self.gyro_offset = np.zeros((n, 3))
        self._g = np.zeros(3)
        self._quats_paper = np.zeros((n, 4))
        self._quats_tdcr = np.zeros((n, 4))
        self._last_t = [math.nan] * n  # a list: cheaper to index than an array
        self._dt0 = 1.0 / rate_hz
        self._acc_sum = np.zeros((n, 3))
        self._acc_count = np.zeros(n)
        self.q: dict[str, Array] = {
            "tendon": self.tendon.q,
            "paper": self.paper_shape.q,
            "tdcr": self.tdcr_shape.q,
            "fused": self.fused.q,
        }
        self.calibrated = False
        self._alpha_last = np.zeros(desc.n_motors)
        self.samples_rejected = 0
        self.samples_used = 0
        self.imu_frames_dropped = 0
        self.fast_frames = 0
        self._pending: SensorFrame | None = None
        self._step: FeedbackImuStep | None = None
        if feedback in ("paper", "tdcr"):
            filters = self.paper_filters if feedback == "paper" else self.tdcr_filters
            shape = self.paper_shape if feedback == "paper" else self.tdcr_shape
            # The gate is the bank's acceptance test: TdcrFilter's input check.
            gate = self.tdcr_filters[0].saturation
            self._step = FeedbackImuStep(filters, shape, self.gyro_offset, gate)
            self._rows_flat = self._step.rows.reshape(-1)
            self._rows_used = self._step.rows[:, 6]  # the dt each IMU's step used
            self._vals: list[float] = []
            # Once calibrated the shape's q is the compiled step's output.
            self._fb_shape = shape

    # ------------------------------------------------------------------ updates
    def update(self, frame: SensorFrame, collect_calibration: bool = False) -> None:
        """Feed one sensor frame to every estimator.

        Args:
            frame: Samples since the previous frame.
            collect_calibration: Accumulate accelerometer readings for the
                straight-pose calibration (during the static window).
        """
        self._imu_filters(frame, collect_calibration)
        self.tendon.update(frame.motor_angles)
        self._alpha_last = frame.motor_angles
        if self.calibrated:
            self._shapes()
            self._fused(frame)

    def _imu_filters(self, frame: SensorFrame, collect_calibration: bool) -> None:
        """Every sample through both per-IMU filters (gyro offset removed), counted."""
        last = self._last_t
        for s in frame.imu:
            i = s.imu
            dt = s.t - last[i] if last[i] == last[i] else self._dt0
            if not dt > 0.0:
                dt = self._dt0
            g = self._g
            g[:] = s.gyro
            g -= self.gyro_offset[i]
            ok = self.tdcr_filters[i].update(g, s.acc, dt)
            self.paper_filters[i].update(g, s.acc, dt)
            if not ok:
                self.samples_rejected += 1
                continue
            last[i] = s.t
            self.samples_used += 1
            if collect_calibration:
                self._acc_sum[i] += s.acc
                self._gyro_sum[i] += s.gyro
                self._acc_count[i] += 1
        self.imu_frames_dropped += frame.dropped

    def update_feedback(self, frame: SensorFrame, collect_calibration: bool = False) -> None:
        """The latency-critical part of :meth:`update`: the feedback estimator.

        After it, ``q[feedback]`` is current; :meth:`update_others` must follow
        (before the next frame) to bring the other estimators up to the same
        frame. A frame the split cannot handle (see the module docstring) is
        fed to every estimator here.

        Args:
            frame: Samples since the previous frame.
            collect_calibration: As for :meth:`update`.
        """
        self._pending = None
        fb = self.feedback
        if fb is None or not self.calibrated or collect_calibration:
            self.update(frame, collect_calibration)
        elif fb == "tendon":
            self.tendon.update(frame.motor_angles)
            self._pending = frame
        elif fb == "fused":
            self._fused(frame)
            self._pending = frame
        elif self._fast_imu(frame):
            self._pending = frame
        else:
            self.update(frame)

    def update_others(self) -> None:
        """Bring every other estimator up to the frame :meth:`update_feedback` took."""
        frame = self._pending
        if frame is None:
            return
        self._pending = None
        fb = self.feedback
        if fb == "tendon" or fb == "fused":
            # As update(), less the feedback estimator.
            self._imu_filters(frame, False)
            if fb == "fused":
                self.tendon.update(frame.motor_angles)
            self._alpha_last = frame.motor_angles
            self._shapes()
            if fb == "tendon":
                self._fused(frame)
            return
        # paper / tdcr through the compiled step: the other filter family, with
        # the dt and the offset-corrected gyro the step used.
        other = self.tdcr_filters if fb == "paper" else self.paper_filters
        rows = self._rows_used
        g = self._g
        for i, s in enumerate(frame.imu):
            g[:] = s.gyro
            g -= self.gyro_offset[i]
            other[i].update(g, s.acc, float(rows[i]))
        self.tendon.update(frame.motor_angles)
        self._alpha_last = frame.motor_angles
        if fb == "paper":
            self.tdcr_shape.update(self._quat_rows(self.tdcr_filters, self._quats_tdcr))
        else:
            self.paper_shape.update(self._quat_rows(self.paper_filters, self._quats_paper))
        self._fused(frame)

    def _fast_imu(self, frame: SensorFrame) -> bool:
        # One sample per IMU, in order, all accepted: the compiled step.
        step = self._step
        imu = frame.imu
        n = self.n
        if step is None or len(imu) != n:
            return False
        last = self._last_t
        dt0 = self._dt0
        vals = self._vals
        vals.clear()
        for i in range(n):
            s = imu[i]
            if s.imu != i:
                return False
            li = last[i]
            dt = s.t - li if li == li else dt0
            if not dt > 0.0:
                dt = dt0
            vals.extend(s.gyro)
            vals.extend(s.acc)
            vals.append(dt)
        self._rows_flat[:] = vals  # one conversion for the whole frame
        if not step():
            return False
        step.commit()
        self._fb_shape.q[:] = step.q
        for i in range(n):
            last[i] = imu[i].t
        self.samples_used += n
        self.imu_frames_dropped += frame.dropped
        self.fast_frames += 1
        return True

    def _fused(self, frame: SensorFrame) -> None:
        frame_arrays(frame, self._gyro, self._acc, self._valid)
        self.fused.update(self._gyro, self._acc, self._valid, self._dt0, frame.motor_angles)

    @staticmethod
    def _quat_rows(filters: Sequence[_StreamingFilter], out: Array) -> Array:
        for i, f in enumerate(filters):
            out[i] = f._q
        return out

    def _shapes(self) -> None:
        self.paper_shape.update(self._quat_rows(self.paper_filters, self._quats_paper))
        self.tdcr_shape.update(self._quat_rows(self.tdcr_filters, self._quats_tdcr))

    def calibrate(self) -> None:
        """Calibrate the multi-IMU steps from the static window collected so far.

        Raises:
            TdcrError: If an IMU gave no valid sample in the window.
        """
        for i in range(self.n):
            if self._acc_count[i] == 0:
                raise TdcrError(f"IMU {i} gave no valid sample during the calibration window")
        mean_acc = self._acc_sum / self._acc_count[:, None]
        mean_gyro = self._gyro_sum / self._acc_count[:, None]
        self._quat_rows(self.paper_filters, self._quats_paper)
        self._quat_rows(self.tdcr_filters, self._quats_tdcr)
        self.paper_shape.calibrate(self._quats_paper, mean_acc)
        self.tdcr_shape.calibrate(self._quats_tdcr, mean_acc)
        self.fused.calibrate(mean_acc, mean_gyro, self._alpha_last)
        self.gyro_offset[:] = mean_gyro
        self.calibrated = True
        self._shapes()
