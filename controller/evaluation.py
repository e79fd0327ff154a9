"""Scoring a run against motion-capture truth, shared by the loop and replay.

At every motion-capture sample the evaluator compares the truth tip with the
reference (tracking), the feedback estimate with the reference (control error)
and every estimator's tip with the truth (estimation), and keeps a decimated
trace of bounded size for plots. The loop and ``tdcr replay`` call the same
code on the same data, so a replay reproduces the run's estimation metrics
exactly.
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
from estimation.multi_imu import quat_to_rot
from hardware.messages import GroundTruth
from trajectories.base import Reference

Array = NDArray[np.float64]


class Trace:
    """Decimated series for plots, in one fixed float64 buffer (bounded memory).

    A row is t, ref (3), ref_rp (2), truth (3), truth_rp (2), payload, then per
    estimator its tip (3) and error (1). The buffer holds at most ``budget``
    rows: when it is full every other row is dropped and from then on only
    every ``stride``-th offered row is kept, so the rows stay evenly spaced and
    a run of any length keeps the same memory (about 7 MB at the default
    budget with 4 estimators, taken up front). Metrics never come from here:
    they are accumulated at the full motion-capture rate.

    Args:
        estimators: Estimator names, in column order.
        budget: Most rows kept [-] (even, >= 2).

    Raises:
        ValueError: For a budget that is odd or below 2.
    """

    _BASE = 12  # t, ref 3, ref_rp 2, truth 3, truth_rp 2, payload
    DEFAULT_BUDGET = 1 << 15

    def __init__(self, estimators: Sequence[str], budget: int = DEFAULT_BUDGET) -> None:
        if budget < 2 or budget % 2:
            raise ValueError(f"Trace budget {budget}: expected an even number of rows >= 2")
        self.names = tuple(estimators)
        self.width = self._BASE + 4 * len(self.names)
        self.budget = budget
        # full() writes every page now: with np.empty the pages were mapped as rows
        # came in, and the run's RSS grew for the first 650 s (50 rows/s) of a run
        self._buf = np.full((budget, self.width), np.nan)
        self.n = 0
        self.stride = 1
        self.offered = 0

    def add(self, t: float, ref: Array | None, ref_rp: Array | None, truth: Array,
            truth_rp: Sequence[float], payload_kg: float, est: dict[str, Array],
            err: dict[str, float]) -> None:
        """Offer one row (None references are stored as NaN); every ``stride``-th is kept."""
        k = self.offered
        self.offered = k + 1
        if k % self.stride:
            return
        if self.n == self.budget:
            self._halve()
            if k % self.stride:
                return
        r = self._buf[self.n]
        r[0] = t
        r[1:4] = np.nan if ref is None else ref
        r[4:6] = np.nan if ref_rp is None else ref_rp
        r[6:9] = truth
        r[9:11] = truth_rp
        r[11] = payload_kg
        for i, name in enumerate(self.names):
            c = self._BASE + 4 * i
            r[c:c + 3] = est[name]
            r[c + 3] = err[name]
        self.n += 1

    def _halve(self) -> None:
        """Keep every other row, in place, and double the stride."""
        half = self.n // 2
        self._buf[:half] = self._buf[0 : self.n : 2]
        self.n = half
        self.stride *= 2

    def __len__(self) -> int:
        return self.n

    def arrays(self) -> dict[str, Any]:
        """The trace as numpy arrays (copies)."""
        b = self._buf[: self.n]
        base = self._BASE
        return {
            "t": b[:, 0].copy(),
            "ref": b[:, 1:4].copy(),
            "ref_rp": b[:, 4:6].copy(),
            "truth": b[:, 6:9].copy(),
            "truth_rp": b[:, 9:11].copy(),
            "est": {k: b[:, base + 4 * i: base + 4 * i + 3].copy()
                    for i, k in enumerate(self.names)},
            "err": {k: b[:, base + 4 * i + 3].copy() for i, k in enumerate(self.names)},
            "payload_kg": b[:, 11].copy(),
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
        self.trace = Trace(self.names)
        self._last_trace = -math.inf
        self._seg = 0
        self._prev: tuple[float, Array] | None = None
        self.peak_tip_speed = 0.0
        self.max_bend = {k: [0.0] * (kin.n_q // 2) for k in self.names}
        self.payload_kg = 0.0
        self._ends = [j for j, d in enumerate(kin.disks) if d.is_end]
        self._q_true = np.zeros(kin.n_q)

    def _new_stats(self) -> RunStats:
        st = RunStats()
        for name in self.names:
            st.estimation[name] = ErrorStats()
            st.estimation_rp[name] = ErrorStats()
            st.bend[name] = ErrorStats()
        return st

    def _truth_bends(self, gt: GroundTruth) -> bool:
        """Bending vectors of the truth end disks into ``_q_true`` (torsion dropped).

        Section i's bend is the one that tilts end disk i-1's z axis onto end
        disk i's, as the multi-IMU step defines it. False if the capture has
        no disk poses.
        """
        if len(gt.disks) != len(self.kin.disks):
            return False
        prev = np.eye(3)
        q = self._q_true
        for i, j in enumerate(self._ends):
            rot = quat_to_rot(np.asarray(gt.disks[j].quat))
            z = prev.T @ rot[:, 2]
            th = math.atan2(math.hypot(z[0], z[1]), z[2])
            ph = math.atan2(z[1], z[0])
            q[2 * i] = th * math.cos(ph)
            q[2 * i + 1] = th * math.sin(ph)
            prev = rot
        return True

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
        have_bends = self._truth_bends(gt)
        if have_bends:
            fast_tip(self._q_true)
            e_floor = float(np.linalg.norm(fast_tip.res[0] - truth_p))
            for st in targets:
                st.pcc_floor.add(e_floor)
        n_sec = len(self._ends)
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
            if have_bends:
                qt = self._q_true
                for i in range(n_sec):
                    e_b = math.hypot(qn[2 * i] - qt[2 * i], qn[2 * i + 1] - qt[2 * i + 1])
                    for st in targets:
                        st.bend[name].add(e_b)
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
            self.trace.add(tr, ref.position, ref.roll_pitch, truth_p, truth_rp, self.payload_kg,
                           tips, {k: float(np.linalg.norm(tips[k] - truth_p)) for k in self.names})
