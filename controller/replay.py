"""Re-running the estimators over a run's recorded raw sensor data.

The replay rebuilds the run's estimators and evaluator from its resolved
``config.toml`` and feeds them the recorded frames tick by tick, in the order
the loop saw them, so it reproduces the run's estimation metrics exactly. It is
also the way to try a new estimator on old data.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from controller.estimators import ESTIMATORS, EstimatorBank
from controller.evaluation import Evaluator
from controller.experiments import experiment_from_dict
from controller.recording import load_recording
from controller.runner import build_reference, build_segments
from estimation.kinematics import Kinematics
from hardware.description import load_description
from hardware.errors import DataError
from hardware.messages import GroundTruth, ImuSample, Pose, SensorFrame
from hardware.schema import load_toml

_NO_POSE = Pose((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))  # a disk the recording does not hold


def replay(run_dir: Path) -> dict[str, Any]:
    """Replay a run dir's recording through the estimators.

    Args:
        run_dir: A run dir written by ``tdcr run``.

    Returns:
        ``{"estimation": {...}, "ticks": N}`` in the report's format.

    Raises:
        DataError: If the run dir lacks its config or recording.
    """
    cfg = run_dir / "config.toml"
    if not cfg.exists():
        raise DataError(f"{run_dir}: no config.toml; is this a tdcr run dir?")
    exp = experiment_from_dict(load_toml(cfg), str(cfg))
    rec = load_recording(run_dir)
    desc = load_description(exp.robot_file)
    kin = Kinematics(desc)
    reference = build_reference(exp, kin)
    bank = EstimatorBank(desc, kin, exp.controller.rate_hz, fused_params=exp.fused_params)
    t0 = exp.controller.calibration_s + exp.controller.settle_s
    ev = Evaluator(kin, ESTIMATORS, reference, exp.controller.feedback, t0,
                   exp.metrics_skip_s, build_segments(exp))
    dt = 1.0 / exp.controller.rate_hz
    calib_t = exp.controller.calibration_s
    imu_ticks = rec.imu[:, 0].astype(np.int64)
    truth_ticks = rec.truth[:, 0].astype(np.int64)
    ii = gi = 0
    for row in rec.motors:
        k = int(row[0])
        samples = []
        while ii < len(imu_ticks) and imu_ticks[ii] == k:
            r = rec.imu[ii]
            samples.append(ImuSample(int(r[1]), float(r[2]), (r[3], r[4], r[5]),
                                     (r[6], r[7], r[8])))
            ii += 1
        truths = []
        while gi < len(truth_ticks) and truth_ticks[gi] == k:
            r = rec.truth[gi]
            disks: tuple[Pose, ...] = ()
            if rec.truth_disks and np.all(np.isfinite(r[9:])):
                dl = [_NO_POSE] * len(kin.disks)
                for i, j in enumerate(rec.truth_disks):
                    q4 = r[9 + 4 * i : 13 + 4 * i]
                    dl[j] = Pose((0.0, 0.0, 0.0), (q4[0], q4[1], q4[2], q4[3]))
                disks = tuple(dl)
            truths.append(GroundTruth(float(r[1]), Pose((r[2], r[3], r[4]),
                                                        (r[5], r[6], r[7], r[8])), disks))
            gi += 1
        frame = SensorFrame(float(row[1]), tuple(samples), row[3:].copy(), (), int(row[2]))
        t = (k + 1) * dt
        bank.update(frame, collect_calibration=t <= calib_t)
        if not bank.calibrated and t >= calib_t:
            bank.calibrate()
        for gt in truths:
            ev.on_truth(gt, bank.q, bank.calibrated)
    return {"estimation": ev.stats.estimation_block(), "model": ev.stats.model_block(),
            "ticks": len(rec.motors),
            "samples_rejected": bank.samples_rejected}
