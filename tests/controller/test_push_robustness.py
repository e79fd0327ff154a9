"""The fused estimator through a push on the sim (push_disturbance, first push).

A 2 N push for 0.5 s on section 1's end disk shakes the robot faster and less
like PCC than anything the filter's motion model expects. Gyro noise that
grows with the rate (scale and cross-axis errors, ``gyro_scale_noise``) keeps
that burst from driving the mounting and bias states; without it the estimate
stays off after the push.
"""

from controller.experiments import load_experiment
from controller.runner import RunOptions, run_experiment


def _after_push(tmp_path, *sets):
    exp = load_experiment("push_disturbance", list(sets))
    opts = RunOptions(duration=10.0, out=tmp_path, progress=False, quiet=True, telemetry=False)
    rep, _ = run_experiment(exp, opts)
    (after,) = [s for s in rep["stages"] if s["name"].startswith("push 1") and "after" in s["name"]]
    return after["estimation"]["fused"]["tip_rmse_mm"]


def test_fused_estimate_recovers_after_a_push(tmp_path):
    with_scale = _after_push(tmp_path)
    without = _after_push(tmp_path, "estimators.fused.gyro_scale_noise=0")
    print(f"fused tip RMSE in the 3 s after push 1: {with_scale:.2f} mm"
          f" (without rate noise {without:.2f} mm)")
    # measured 3.48 against 7.45 mm (seeded sim, deterministic)
    assert with_scale < 4.5
    assert without > 1.5 * with_scale
