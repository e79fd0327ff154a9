"""The feedback-correction filter: closed-form responses, and the loop it keeps stable."""

import math

import numpy as np
import pytest

from controller.experiments import load_experiment
from controller.feedback_filter import CorrectionFilter
from controller.runner import RunOptions, run_experiment
from hardware.errors import ConfigError

DT = 1e-3


def test_disabled_filter_passes_the_estimate_itself():
    f = CorrectionFilter(6, 0.0, DT)
    q_hat = np.arange(6.0)
    assert f.update(q_hat, np.zeros(6)) is q_hat


def test_the_command_passes_without_lag():
    # q_hat == q_cmd: no correction, whatever q_cmd does
    f = CorrectionFilter(6, 1.0, DT)
    rng = np.random.default_rng(0)
    for _ in range(500):
        q = rng.normal(size=6)
        np.testing.assert_array_equal(f.update(q, q), q)


def test_step_response_is_the_closed_form_of_two_stages():
    # d2_n = 1 - r^n - n a r^n for a unit step in q_hat - q_cmd, r = 1 - a
    f = CorrectionFilter(2, 1.0, DT)
    a = f.gain
    assert a == pytest.approx(1.0 - math.exp(-2 * math.pi * DT))
    q_cmd = np.array([0.3, -0.2])
    for n in range(1, 3001):
        out = f.update(q_cmd + 1.0, q_cmd)
        r = (1.0 - a) ** n
        np.testing.assert_allclose(out - q_cmd, 1.0 - r - n * a * r, atol=1e-12)
    # and the continuous critically damped response 1 - e^(-t/tau) (1 + t/tau)
    t = 3.0
    tau = 1.0 / (2 * math.pi)
    assert f.correction[0] == pytest.approx(1 - math.exp(-t / tau) * (1 + t / tau), abs=1e-3)


@pytest.mark.parametrize("freq", [0.1, 1.0, 3.2])
def test_sine_gain_is_one_over_one_plus_f_squared(freq):
    fc = 1.0
    f = CorrectionFilter(1, fc, DT)
    n = int(round(20.0 / DT))
    t = np.arange(n) * DT
    y = np.empty(n)
    for k in range(n):
        y[k] = f.update(np.array([math.sin(2 * math.pi * freq * t[k])]), np.zeros(1))[0]
    tail = t > 10.0
    amp = math.sqrt(2.0) * float(np.sqrt(np.mean(y[tail] ** 2)))
    assert amp == pytest.approx(1.0 / (1.0 + (freq / fc) ** 2), rel=0.02)


def test_bad_cutoff_names_the_key():
    with pytest.raises(ConfigError, match="feedback_cutoff_hz"):
        CorrectionFilter(6, -1.0, DT)
    with pytest.raises(ConfigError, match="feedback_cutoff_hz"):
        CorrectionFilter(6, math.nan, DT)


def _circle(tmp_path, *sets):
    exp = load_experiment("track_circle", ["payload.mass_kg=0.2", "metrics.skip_s=4.0", *sets])
    opts = RunOptions(duration=12.0, out=tmp_path, progress=False, quiet=True, telemetry=False)
    rep, _ = run_experiment(exp, opts)
    assert rep["complete"]
    return rep["tracking"], rep["health"]


def test_paper_feedback_under_a_payload_is_stable_and_beats_open_loop(tmp_path):
    """0.2 kg on the sim: the filtered loop tracks its estimate, the raw one does not."""
    closed, health = _circle(tmp_path, "controller.feedback=paper")
    open_loop, _ = _circle(tmp_path, "controller.feedback=tendon")
    raw, _ = _circle(tmp_path, "controller.feedback=paper", "controller.feedback_cutoff_hz=0")
    assert health["qp_failures"] == 0
    assert closed["tip_rmse_vs_estimate_mm"] < 2.0, closed
    assert closed["tip_rmse_mm"] < 0.7 * open_loop["tip_rmse_mm"], (closed, open_loop)
    # the same gain on the raw estimate closes the accelerometer loop and diverges
    assert raw["tip_rmse_vs_estimate_mm"] > 5.0 * closed["tip_rmse_vs_estimate_mm"], raw
