"""The side-by-side estimators on the sim, through a 20 s figure-8 (fused feedback)."""

from controller.experiments import load_experiment
from controller.runner import RunOptions, run_experiment


def test_every_imu_estimator_stays_within_bounds_on_a_figure_eight(tmp_path):
    """The bank removes each gyro's static-window mean, so the tdcr filters must
    not learn the robot's motion as bias: with their stand-alone 0.5 deg/s bias
    prior they reached 5.1 mm / 31.7 mrad here, with the bank's 0.01 deg/s
    1.1 mm / 13.1 mrad (seeded sim, deterministic)."""
    exp = load_experiment("track_figure8")
    opts = RunOptions(duration=20.0, out=tmp_path, progress=False, quiet=True, telemetry=False)
    rep, _ = run_experiment(exp, opts)
    est = rep["estimation"]
    assert est["tdcr"]["tip_rmse_mm"] < 2.5 and est["tdcr"]["bend_rmse_mrad"] < 20.0, est["tdcr"]
    assert est["paper"]["tip_rmse_mm"] < 3.0, est["paper"]
    assert est["fused"]["tip_rmse_mm"] < 1.5, est["fused"]
    # the fused shape is the best of the three
    assert est["fused"]["bend_rmse_mrad"] < min(est[k]["bend_rmse_mrad"] for k in ("paper", "tdcr"))
