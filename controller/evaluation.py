"""Scoring a run against motion-capture truth, shared by the loop and replay.

At every motion-capture sample the evaluator compares the truth tip with the
reference (tracking), the feedback estimate with the reference (control error)
and every estimator's tip with the truth (estimation), and keeps a decimated
trace for plots. The loop and ``tdcr replay`` call the same code on the same
data, so a replay reproduces the run's estimation metrics exactly.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.metrics import (
    ErrorStats,
    RunStats,
    angle_between,
    roll_pitch_of_matrix,
    roll_pitch_of_quat,
    z_axis_of_quat,
)
from estimation.kinematics import Kinematics
from hardware.messages import GroundTruth
from trajectories.base import Reference

Array = NDArray[np.float64]


@dataclass
class Trace:
    """Decimated series for plots (about 50 Hz).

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
    """A slice of reference time scored on its own (a payload stage or a cycle).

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


class Evaluator:
    """Accumulates every metric of a run at motion-capture rate.

    Args:
        kin: Kinematics (for the estimators' tip poses).
        estimators: Names of the estimators to score.
        reference: The run's reference.
        feedback: Name of the feedback estimator (for the control error).
        t0: Robot time at which reference time 0 starts [s].
        metrics_skip_s: Reference time excluded from tracking metrics [s].
        segments: Stages or cycles scored separately.
        trace_period: Trace decimation [s].
    """

    def __init__(self, kin: Kinematics, estimators: Sequence[str], reference: Reference,
                 feedback: str, t0: float, metrics_skip_s: float = 0.0,
                 segments: Sequence[Segment] = (), trace_period: float = 0.02) -> None:
        self.kin = kin
        self.names = tuple(estimators)
        self.reference = reference
        self.feedback = feedback
        self.t0 = t0
        self.skip = metrics_skip_s
        self.segments = list(segments)
        self.trace_period = trace_period
        self.stats = self._new_stats()
        for s in self.segments:
            s.stats = self._new_stats()
        self.trace = Trace(est={k: [] for k in self.names}, err={k: [] for k in self.names})
        self._last_trace = -math.inf
        self._seg = 0
        self._prev: tuple[float, Array] | None = None
        self.peak_tip_speed = 0.0
        self.max_bend = {k: [0.0] * (kin.n_q // 2) for k in self.names}
        self.payload_kg = 0.0

    def _new_stats(self) -> RunStats:
        st = RunStats()
        for name in self.names:
            st.estimation[name] = ErrorStats()
            st.estimation_rp[name] = ErrorStats()
        return st

    def _segment(self, tr: float) -> Segment | None:
        while self._seg < len(self.segments) and tr >= self.segments[self._seg].end:
            self._seg += 1
        if self._seg < len(self.segments) and tr >= self.segments[self._seg].start:
            return self.segments[self._seg]
        return None

    def on_truth(self, gt: GroundTruth, q: dict[str, Array], calibrated: bool) -> None:
        """Score one motion-capture sample.

        Args:
            gt: The capture.
            q: Current q per estimator [rad].
            calibrated: Whether the IMU estimators are calibrated yet.
        """
        truth_p = np.asarray(gt.tip.position, float)
        if self._prev is not None and gt.t > self._prev[0]:
            v = float(np.linalg.norm(truth_p - self._prev[1])) / (gt.t - self._prev[0])
            self.peak_tip_speed = max(self.peak_tip_speed, v)
        self._prev = (gt.t, truth_p)
        tr = gt.t - self.t0
        if not calibrated or tr < 0.0:
            return
        truth_z = z_axis_of_quat(gt.tip.quat)
        truth_rp = roll_pitch_of_quat(gt.tip.quat)
        ref = self.reference.sample(tr)
        if ref.position is None and ref.q is not None:
            # A configuration reference is scored by the tip it implies.
            self.kin.fast_tip(ref.q)
            ref = ref._replace(position=self.kin.fast_tip.res[0].copy())
        seg = self._segment(tr)
        targets = (self.stats,) if seg is None else (self.stats, seg.stats)
        fast_tip = self.kin.fast_tip
        tips: dict[str, Array] = {}
        fb_rp = (math.nan, math.nan)
        for name in self.names:
            qn = q[name]
            fast_tip(qn)
            p_est = fast_tip.res[0].copy()
            r_est = fast_tip.out(1, (3, 3))
            tips[name] = p_est
            if name == self.feedback:
                fb_rp = roll_pitch_of_matrix(r_est)
            e = float(np.linalg.norm(p_est - truth_p))
            e_rp = angle_between(r_est[:, 2], truth_z)
            for st in targets:
                st.estimation[name].add(e)
                st.estimation_rp[name].add(e_rp)
            mb = self.max_bend[name]
            for i in range(len(mb)):
                th = math.hypot(qn[2 * i], qn[2 * i + 1])
                if th > mb[i]:
                    mb[i] = th
        if tr >= self.skip:
            fb_tip = tips.get(self.feedback)
            if ref.position is not None:
                for st in targets:
                    st.tip.add(float(np.linalg.norm(truth_p - ref.position)))
                    if fb_tip is not None:
                        st.control.add(float(np.linalg.norm(fb_tip - ref.position)))
            if ref.roll_pitch is not None:
                rr, pp = float(ref.roll_pitch[0]), float(ref.roll_pitch[1])
                for st in targets:
                    st.roll.add(truth_rp[0] - rr)
                    st.pitch.add(truth_rp[1] - pp)
                    st.control_roll.add(fb_rp[0] - rr)
                    st.control_pitch.add(fb_rp[1] - pp)
        if tr - self._last_trace >= self.trace_period:
            self._last_trace = tr
            tc = self.trace
            tc.t.append(tr)
            tc.ref.append(ref.position.copy() if ref.position is not None else np.full(3, np.nan))
            tc.ref_rp.append(ref.roll_pitch.copy() if ref.roll_pitch is not None
                             else np.full(2, np.nan))
            tc.truth.append(truth_p)
            tc.truth_rp.append(np.asarray(truth_rp))
            for name in self.names:
                tc.est[name].append(tips[name])
                tc.err[name].append(float(np.linalg.norm(tips[name] - truth_p)))
            tc.payload_kg.append(self.payload_kg)
