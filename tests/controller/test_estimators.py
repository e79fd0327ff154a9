"""The estimator bank's split update: feedback first, the rest after the write.

The split (``update_feedback`` then ``update_others``), with its compiled
one-call step for the paper and tdcr filters, must give exactly what the
all-in-one ``update`` gives, frame by frame, for every estimator and counter,
including frames the fast path refuses (rejected, missing, extra, reordered
samples).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.estimators import ESTIMATORS, EstimatorBank
from estimation.kinematics import Kinematics
from hardware.errors import TdcrError
from hardware.messages import ImuSample, SensorFrame

RATE = 1000.0
DT = 1.0 / RATE
CALIB_TICKS = 200


@pytest.fixture(scope="module")
def kin(desc) -> Kinematics:
    return Kinematics(desc)


def _frames(desc, n_ticks: int, seed: int, faults: bool) -> list[SensorFrame]:
    """Noisy IMU samples of a slowly bending robot; with faults, odd frames."""
    rng = np.random.default_rng(seed)
    n = desc.n_imus
    g = -np.asarray(desc.gravity_in_base, float)
    tilt = rng.normal(0.0, 0.05, (n, 3))
    frames: list[SensorFrame] = []
    for k in range(n_ticks):
        t = k * DT
        moving = k >= CALIB_TICKS
        w = 0.4 * np.sin(2.0 * math.pi * 0.5 * t + np.arange(n))[:, None] * moving
        samples = []
        for i in range(n):
            gyro = w[i] * np.array([1.0, -0.5, 0.2]) + rng.normal(0.0, 2e-3, 3) + 0.01
            acc = g + 9.81 * tilt[i] + rng.normal(0.0, 0.05, 3)
            samples.append(ImuSample(i, t + 1e-5 * i, tuple(gyro), tuple(acc)))
        dropped = 0
        if faults and moving:
            kind = k % 23
            if kind == 3:  # NaN: both filter families reject it
                samples[1] = samples[1]._replace(acc=(math.nan, 0.0, 9.8))
            elif kind == 6:  # saturated gyro: TdcrFilter rejects, PaperEkf takes it
                samples[2] = samples[2]._replace(gyro=(40.0, 0.0, 0.0))
            elif kind == 9:  # a lost sample
                del samples[0]
                dropped = 1
            elif kind == 12:  # two samples of one IMU in one frame
                s = samples[1]
                samples.insert(2, s._replace(t=s.t + 0.5 * DT))
            elif kind == 15:  # out of order
                samples.reverse()
            elif kind == 18:  # a repeated time stamp (dt falls back to the period)
                samples[0] = samples[0]._replace(t=frames[-1].imu[0].t)
        alpha = 0.3 * np.sin(2.0 * math.pi * 0.3 * t + np.arange(desc.n_motors)) * moving
        if faults and moving and k % 29 == 5:
            alpha = alpha.copy()
            alpha[0] = math.nan
        frames.append(SensorFrame(t, tuple(samples), alpha, (), dropped))
    return frames


def _run(bank: EstimatorBank, frames: list[SensorFrame],
         split: bool) -> list[dict[str, np.ndarray]]:
    out = []
    for k, frame in enumerate(frames):
        collect = k < CALIB_TICKS
        if split:
            bank.update_feedback(frame, collect_calibration=collect)
        else:
            bank.update(frame, collect_calibration=collect)
        if not bank.calibrated and k == CALIB_TICKS - 1:
            bank.calibrate()
        if split:
            bank.update_others()
        out.append({name: bank.q[name].copy() for name in ESTIMATORS})
    return out


def _state(bank: EstimatorBank) -> dict[str, object]:
    return {
        "paper_x": np.array([f._x for f in bank.paper_filters]),
        "tdcr_x": np.array([f._x for f in bank.tdcr_filters]),
        "paper_q": np.array([f.quat for f in bank.paper_filters]),
        "samples": [f.samples for f in bank.paper_filters + bank.tdcr_filters],
        "rejected": [(f.rejected_nonfinite, f.rejected_saturated)
                     for f in bank.paper_filters + bank.tdcr_filters],
        "fused_x": bank.fused.state.copy(),
        "counters": (bank.samples_rejected, bank.samples_used, bank.imu_frames_dropped,
                     bank.tendon.rejected),
    }


@pytest.mark.parametrize("faults", [False, True])
@pytest.mark.parametrize("feedback", ESTIMATORS)
def test_split_update_equals_the_all_in_one_update(desc, kin, feedback, faults):
    frames = _frames(desc, 900, seed=3, faults=faults)
    ref_bank = EstimatorBank(desc, kin, RATE)
    split_bank = EstimatorBank(desc, kin, RATE, feedback)
    ref = _run(ref_bank, frames, split=False)
    got = _run(split_bank, frames, split=True)
    for k, (a, b) in enumerate(zip(ref, got, strict=True)):
        for name in ESTIMATORS:
            assert np.array_equal(a[name], b[name]), (k, name, a[name], b[name])
    sa, sb = _state(ref_bank), _state(split_bank)
    for key in sa:
        assert np.array_equal(np.asarray(sa[key]), np.asarray(sb[key])), key
    # The estimates moved, the faults were seen, and the fast path was taken.
    assert np.abs(got[-1]["paper"]).max() > 1e-3
    if faults:
        assert ref_bank.samples_rejected > 0 and ref_bank.imu_frames_dropped > 0
    if feedback in ("paper", "tdcr"):
        moving = len(frames) - CALIB_TICKS
        assert split_bank.fast_frames >= (0.6 if faults else 1.0) * moving - 1


def test_feedback_q_is_current_before_the_others_run(desc, kin):
    frames = _frames(desc, CALIB_TICKS + 50, seed=5, faults=False)
    ref_bank = EstimatorBank(desc, kin, RATE)
    bank = EstimatorBank(desc, kin, RATE, "paper")
    _run(ref_bank, frames[:-1], split=False)
    _run(bank, frames[:-1], split=True)
    ref_bank.update(frames[-1])
    tdcr_before = bank.q["tdcr"].copy()
    bank.update_feedback(frames[-1])
    assert np.array_equal(bank.q["paper"], ref_bank.q["paper"])
    assert np.array_equal(bank.q["tdcr"], tdcr_before)  # not yet...
    bank.update_others()
    assert np.array_equal(bank.q["tdcr"], ref_bank.q["tdcr"])  # ...now


def test_unknown_feedback_is_refused(desc, kin):
    with pytest.raises(TdcrError, match="feedback"):
        EstimatorBank(desc, kin, RATE, "magic")
