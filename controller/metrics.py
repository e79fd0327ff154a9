"""Run metrics: error accumulators and the report's tracking/estimation blocks.

Errors are accumulated online (sums of squares and maxima), so a run of any
length keeps constant memory; samples for plots are decimated separately.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


@dataclass
class ErrorStats:
    """RMS and maximum of a scalar error stream.

    Attributes:
        n: Samples [-].
        sum_sq: Sum of squared errors [unit^2].
        max_abs: Largest absolute error [unit].
    """

    n: int = 0
    sum_sq: float = 0.0
    max_abs: float = 0.0

    def add(self, err: float) -> None:
        """Add one error sample (NaN is ignored)."""
        if err != err:
            return
        self.n += 1
        self.sum_sq += err * err
        a = abs(err)
        if a > self.max_abs:
            self.max_abs = a

    @property
    def rms(self) -> float:
        """Root mean square, NaN with no samples [unit]."""
        return math.sqrt(self.sum_sq / self.n) if self.n else math.nan

    def merge(self, other: ErrorStats) -> None:
        """Fold another accumulator into this one."""
        self.n += other.n
        self.sum_sq += other.sum_sq
        self.max_abs = max(self.max_abs, other.max_abs)


@dataclass
class RunStats:
    """Every accumulator of a run (or of one stage or cycle).

    Attributes:
        tip: Truth tip against the reference position [m].
        roll: Truth tip roll against the reference [rad].
        pitch: Truth tip pitch against the reference [rad].
        control: Feedback estimate's tip against the reference [m].
        control_roll: Feedback estimate's roll against the reference [rad].
        control_pitch: Feedback estimate's pitch against the reference [rad].
        estimation: Per estimator, its tip against the truth tip [m].
        estimation_rp: Per estimator, its tip inclination against the truth [rad].
        bend: Per estimator, its bending vectors against the truth end disks'
            (one sample per section) [rad].
        pcc_floor: PCC tip of the truth end disks' bends against the truth tip:
            the model's own error, which no PCC estimator can go below
            except by luck [m].
    """

    tip: ErrorStats = field(default_factory=ErrorStats)
    roll: ErrorStats = field(default_factory=ErrorStats)
    pitch: ErrorStats = field(default_factory=ErrorStats)
    control: ErrorStats = field(default_factory=ErrorStats)
    control_roll: ErrorStats = field(default_factory=ErrorStats)
    control_pitch: ErrorStats = field(default_factory=ErrorStats)
    estimation: dict[str, ErrorStats] = field(default_factory=dict)
    estimation_rp: dict[str, ErrorStats] = field(default_factory=dict)
    bend: dict[str, ErrorStats] = field(default_factory=dict)
    pcc_floor: ErrorStats = field(default_factory=ErrorStats)

    def tracking_block(self) -> dict[str, float | None]:
        """The report's ``tracking`` block (mm and degrees, as named)."""
        return {
            "tip_rmse_mm": _mm(self.tip.rms),
            "tip_max_mm": _mm(self.tip.max_abs if self.tip.n else math.nan),
            "roll_rms_deg": _deg(self.roll.rms),
            "pitch_rms_deg": _deg(self.pitch.rms),
            "roll_max_deg": _deg(self.roll.max_abs if self.roll.n else math.nan),
            "pitch_max_deg": _deg(self.pitch.max_abs if self.pitch.n else math.nan),
            "tip_rmse_vs_estimate_mm": _mm(self.control.rms),
            "roll_rms_vs_estimate_deg": _deg(self.control_roll.rms),
            "pitch_rms_vs_estimate_deg": _deg(self.control_pitch.rms),
            "samples": self.tip.n or self.roll.n,
        }

    def estimation_block(self) -> dict[str, dict[str, float | None]]:
        """The report's ``estimation`` block: per estimator, tip error vs truth."""
        out = {}
        for name, st in self.estimation.items():
            rp = self.estimation_rp.get(name, ErrorStats())
            bd = self.bend.get(name, ErrorStats())
            out[name] = {
                "tip_rmse_mm": _mm(st.rms),
                "tip_max_mm": _mm(st.max_abs if st.n else math.nan),
                "inclination_rms_deg": _deg(rp.rms),
                "bend_rmse_mrad": _mm(bd.rms),  # x 1000 as for mm
                "samples": st.n,
            }
        return out

    def model_block(self) -> dict[str, float | None]:
        """The report's ``model`` block: the PCC model's own tip error [mm]."""
        f = self.pcc_floor
        return {"pcc_tip_rmse_mm": _mm(f.rms),
                "pcc_tip_max_mm": _mm(f.max_abs if f.n else math.nan),
                "samples": f.n}


def _mm(x: float) -> float | None:
    return None if x != x else round(1000.0 * x, 4)


def _deg(x: float) -> float | None:
    return None if x != x else round(math.degrees(x), 4)


def roll_pitch_of_quat(q: tuple[float, float, float, float] | Array) -> tuple[float, float]:
    """Roll and pitch [rad] (ZYX Euler) of a body-to-base quaternion (w, x, y, z)."""
    w, x, y, z = (float(v) for v in q)
    r20 = 2 * (x * z - w * y)
    r21 = 2 * (y * z + w * x)
    r22 = 1 - 2 * (x * x + y * y)
    return math.atan2(r21, r22), math.asin(max(-1.0, min(1.0, -r20)))


def roll_pitch_of_matrix(r: Array) -> tuple[float, float]:
    """Roll and pitch [rad] (ZYX Euler) of a rotation matrix, as in Kinematics.f_rp."""
    return math.atan2(r[2, 1], r[2, 2]), math.asin(max(-1.0, min(1.0, -r[2, 0])))


def z_axis_of_quat(q: tuple[float, float, float, float] | Array) -> tuple[float, float, float]:
    """The body z axis in the base frame of a quaternion (w, x, y, z)."""
    w, x, y, z = (float(v) for v in q)
    return (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))


def angle_between(a: tuple[float, float, float] | Array, b: tuple[float, float, float] | Array,
                  ) -> float:
    """Angle between two unit vectors [rad]."""
    c = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    return math.acos(max(-1.0, min(1.0, c)))


def percentiles_us(samples_s: NDArray[np.floating[Any]]) -> dict[str, float]:
    """Median, p99 and max of durations given in seconds, in microseconds."""
    if samples_s.size == 0:
        return {"median": math.nan, "p99": math.nan, "max": math.nan}
    us = samples_s * 1e6
    return {
        "median": float(np.median(us)),
        "p99": float(np.percentile(us, 99)),
        "max": float(np.max(us)),
    }
