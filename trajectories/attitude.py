"""Tip roll/pitch sequences: holds, smoothed steps, ramps and sinusoids.

A sequence is a list of :class:`AttitudeSegment`; each starts where the
previous one ended, so the commanded angles are continuous (rates jump at
the corners of ramps and at the start of a sinusoid, as commanded).

Roll and pitch are those of ``estimation.kinematics.Kinematics.f_rp``:
roll = atan2(R21, R22), pitch = asin(-R20) of the tip rotation [rad].

:func:`durability_sequence` builds a 90 s roll/pitch motion in the spirit of
the paper's durability test (Section IV-A, Fig. 6: a closed-loop attitude
motion of 90 s, repeated 20 times). The figure's exact commands are not in
the paper's text, so the sequence is a reconstruction: roll steps, pitch
steps, combined ramps and sinusoids, returning to level so it can repeat.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from trajectories.base import Kind, ReferenceSample, TrajectoryError, check_repeats, min_jerk

SegmentKind = Literal["hold", "step", "ramp", "sine"]
SEGMENT_KINDS: tuple[SegmentKind, ...] = ("hold", "step", "ramp", "sine")


@dataclass(frozen=True)
class AttitudeSegment:
    """One piece of a roll/pitch sequence.

    Attributes:
        kind: ``hold`` (keep the current angles), ``step`` (minimum-jerk move to
            ``roll``/``pitch`` within ``transition``, then hold), ``ramp``
            (linear to ``roll``/``pitch`` over the whole segment) or ``sine``
            (current + amplitude (sin(2 pi tau / period + phase) - sin(phase))).
        duration: Segment length [s].
        roll: Target roll for step/ramp [rad].
        pitch: Target pitch for step/ramp [rad].
        transition: Step rise time [s] (0: a fifth of the duration).
        period: Sine period [s].
        roll_amplitude: Sine roll amplitude [rad].
        pitch_amplitude: Sine pitch amplitude [rad].
        roll_phase: Sine roll phase [rad].
        pitch_phase: Sine pitch phase [rad].
    """

    kind: SegmentKind
    duration: float
    roll: float = 0.0
    pitch: float = 0.0
    transition: float = 0.0
    period: float = 0.0
    roll_amplitude: float = 0.0
    pitch_amplitude: float = 0.0
    roll_phase: float = 0.0
    pitch_phase: float = 0.0


class AttitudeSequence:
    """A roll/pitch reference made of segments, optionally repeated.

    Args:
        segments: The segments, in order.
        start: Roll and pitch at t = 0 [rad].
        repeats: Times the whole sequence runs [-]; with more than one, the
            sequence must end where it started.

    Raises:
        TrajectoryError: Naming the segment and the bad value.
    """

    kind: Kind = "attitude"

    def __init__(self, segments: Sequence[AttitudeSegment],
                 start: tuple[float, float] = (0.0, 0.0), repeats: int = 1) -> None:
        if not segments:
            raise TrajectoryError("an attitude sequence needs at least one segment")
        self.segments = tuple(segments)
        self.repeats = check_repeats(repeats)
        self.start = (float(start[0]), float(start[1]))
        t0 = 0.0
        r, p = self.start
        self._t0: list[float] = []
        self._plan: list[tuple[SegmentKind, float, float, float, float, float, float, float,
                               float, float, float]] = []
        for i, s in enumerate(self.segments):
            _validate(i, s)
            rise = s.transition if s.transition > 0.0 else 0.2 * s.duration
            if s.kind == "sine":
                w = 2.0 * math.pi / s.period
                a_r, a_p = s.roll_amplitude, s.pitch_amplitude
                f_r, f_p = s.roll_phase, s.pitch_phase
                self._plan.append(("sine", r, p, a_r, a_p, w, f_r, f_p, math.sin(f_r),
                                   math.sin(f_p), s.duration))
                r_end = r + a_r * (math.sin(w * s.duration + f_r) - math.sin(f_r))
                p_end = p + a_p * (math.sin(w * s.duration + f_p) - math.sin(f_p))
            elif s.kind == "hold":
                self._plan.append(("hold", r, p, 0, 0, 0, 0, 0, 0, 0, s.duration))
                r_end, p_end = r, p
            else:
                span = rise if s.kind == "step" else s.duration
                self._plan.append((s.kind, r, p, s.roll - r, s.pitch - p, span, 0, 0, 0, 0,
                                   s.duration))
                r_end, p_end = s.roll, s.pitch
            self._t0.append(t0)
            t0 += s.duration
            r, p = r_end, p_end
        self.cycle = t0
        self.end = (r, p)
        if self.repeats > 1 and (abs(r - self.start[0]) > 1e-9 or abs(p - self.start[1]) > 1e-9):
            raise TrajectoryError(
                f"the sequence ends at roll/pitch ({math.degrees(r):.3f}, "
                f"{math.degrees(p):.3f}) deg, not at its start ({math.degrees(self.start[0]):.3f}, "
                f"{math.degrees(self.start[1]):.3f}) deg, so repeats = {self.repeats} would jump")
        self.duration = self.cycle * self.repeats

    def sample(self, t: float) -> ReferenceSample:
        """The reference at ``t`` [s]."""
        if t >= self.duration:
            return ReferenceSample(t, None, None, np.array(self.end), np.zeros(2))
        tau = 0.0 if t < 0.0 else t
        lap = min(int(tau / self.cycle), self.repeats - 1)
        local = tau - lap * self.cycle
        i = max(bisect.bisect_right(self._t0, local) - 1, 0)
        kind, r0, p0, a, b, c, f_r, f_p, s_r, s_p, _ = self._plan[i]
        x = local - self._t0[i]
        if kind == "sine":
            roll = r0 + a * (math.sin(c * x + f_r) - s_r)
            pitch = p0 + b * (math.sin(c * x + f_p) - s_p)
            droll = a * c * math.cos(c * x + f_r)
            dpitch = b * c * math.cos(c * x + f_p)
        elif kind == "hold":
            roll, pitch, droll, dpitch = r0, p0, 0.0, 0.0
        elif kind == "step":
            s, ds = min_jerk(x / c)
            roll, pitch, droll, dpitch = r0 + a * s, p0 + b * s, a * ds / c, b * ds / c
        else:  # ramp
            f = min(x / c, 1.0)
            roll, pitch, droll, dpitch = r0 + a * f, p0 + b * f, a / c, b / c
        return ReferenceSample(t, None, None, np.array([roll, pitch]), np.array([droll, dpitch]))


def _validate(i: int, s: AttitudeSegment) -> None:
    where = f"attitude segment {i} ({s.kind})"
    if s.kind not in SEGMENT_KINDS:
        raise TrajectoryError(f"{where}: kind must be one of {', '.join(SEGMENT_KINDS)}")
    if not (math.isfinite(s.duration) and s.duration > 0.0):
        raise TrajectoryError(f"{where}: duration = {s.duration!r} must be > 0 [s]")
    if s.kind == "step" and not 0.0 <= s.transition <= s.duration:
        raise TrajectoryError(
            f"{where}: transition = {s.transition!r} must be in [0, duration = {s.duration}] [s]")
    if s.kind == "sine" and not (math.isfinite(s.period) and s.period > 0.0):
        raise TrajectoryError(f"{where}: period = {s.period!r} must be > 0 [s]")
    for name in ("roll", "pitch", "roll_amplitude", "pitch_amplitude", "roll_phase",
                 "pitch_phase"):
        v = getattr(s, name)
        if not math.isfinite(v):
            raise TrajectoryError(f"{where}: {name} = {v!r} must be finite [rad]")


def durability_sequence(amplitude: float = math.radians(30.0)) -> list[AttitudeSegment]:
    """The 90 s roll/pitch motion of the durability test (a reconstruction of Fig. 6).

    Level hold, roll steps to +-A and back, pitch steps likewise, ramps to
    (+A, +A), (-A, -A) and level, a roll sine and a pitch sine (two periods
    each), and a final level hold. It starts and ends level, so it repeats
    seamlessly.

    Args:
        amplitude: A, the largest commanded roll or pitch [rad].

    Returns:
        The segments; total duration 90 s.
    """
    a = float(amplitude)
    return [
        AttitudeSegment("hold", 5.0),
        AttitudeSegment("step", 7.5, roll=a, transition=1.5),
        AttitudeSegment("step", 7.5, roll=-a, transition=1.5),
        AttitudeSegment("step", 5.0, roll=0.0, transition=1.5),
        AttitudeSegment("step", 7.5, pitch=a, transition=1.5),
        AttitudeSegment("step", 7.5, pitch=-a, transition=1.5),
        AttitudeSegment("step", 5.0, pitch=0.0, transition=1.5),
        AttitudeSegment("ramp", 5.0, roll=a, pitch=a),
        AttitudeSegment("ramp", 10.0, roll=-a, pitch=-a),
        AttitudeSegment("ramp", 5.0, roll=0.0, pitch=0.0),
        AttitudeSegment("sine", 10.0, period=5.0, roll_amplitude=a),
        AttitudeSegment("sine", 10.0, period=5.0, pitch_amplitude=a),
        AttitudeSegment("hold", 5.0),
    ]
