"""End-to-end ``tdcr run`` on the MuJoCo plant: a short run, and Ctrl-C."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from controller.cli import main

ROOT = Path(__file__).resolve().parents[2]


def test_short_run_writes_run_dir(tmp_path, capsys):
    out = tmp_path / "runs"
    js = tmp_path / "r.json"
    rc = main(["run", "track_circle", "--duration", "5", "--out", str(out), "--json", str(js),
               "--no-progress", "--set", "payload.mass_kg=0.05", "--seed", "3",
               "--set", "metrics.skip_s=1.0"])
    assert rc == 0
    (run_dir,) = out.iterdir()
    rep = json.loads((run_dir / "report.json").read_text())
    assert rep == json.loads(js.read_text())
    assert rep["complete"] and rep["experiment"] == "track_circle" and rep["backend"] == "sim"
    assert rep["payload_kg"] == 0.05 and rep["seed"] == 3
    for key in ("tip_rmse_mm", "tip_max_mm", "roll_rms_deg", "pitch_rms_deg", "roll_max_deg",
                "pitch_max_deg", "tip_rmse_vs_estimate_mm"):
        assert key in rep["tracking"]
    assert rep["tracking"]["tip_rmse_mm"] is not None
    for name in ("tendon", "paper", "fused"):
        assert rep["estimation"][name]["tip_rmse_mm"] is not None
    for key in ("tick_us_median", "tick_us_p99", "tick_us_max", "overruns", "real_time_factor"):
        assert key in rep["timing"]
    for key in ("qp_failures", "watchdog_trips", "imu_frames_dropped", "samples_rejected",
                "limit_clamps"):
        assert key in rep["health"]
    assert rep["health"]["qp_failures"] == 0
    assert rep["duration_s"] == pytest.approx(5.0, abs=0.01)
    assert (run_dir / "config.toml").exists() and (run_dir / "recording.rrd").exists()
    assert "mass_kg = 0.05" in (run_dir / "config.toml").read_text()
    # the sim's capture holds the disks: every estimator's bends are scored,
    # and the PCC model's own error beside them
    for name in ("tendon", "paper", "fused"):
        assert rep["estimation"][name]["bend_rmse_mrad"] > 0.0
    assert 0.0 < rep["model"]["pcc_tip_rmse_mm"] < 3.0
    # the replay reproduces all of it from the raw recording, bends included
    from controller.replay import replay

    out = replay(run_dir)
    for name, e in out["estimation"].items():
        for key in ("tip_rmse_mm", "tip_max_mm", "bend_rmse_mrad"):
            assert e[key] == rep["estimation"][name][key], (name, key)
    assert out["model"] == rep["model"]
    # one .rrd, given its footer at the end (no footer_error, no backup left)
    assert "footer_error" not in rep["telemetry"]
    assert [p.name for p in run_dir.glob("*.rrd")] == ["recording.rrd"]
    assert f"rerun {run_dir / 'recording.rrd'}" in capsys.readouterr().out


def test_unknown_set_key_is_refused_before_anything_moves(tmp_path, capsys):
    rc = main(["run", "track_circle", "--set", "payload.mass=0.2", "--out", str(tmp_path)])
    assert rc == 2
    assert "payload.mass" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_unreachable_reference_is_refused(tmp_path, capsys):
    rc = main(["run", "track_circle", "--set", "reference.centre=[0.3, 0.0, 0.3]",
               "--out", str(tmp_path)])
    assert rc == 2
    err = capsys.readouterr().err
    assert "unreachable reference at t =" in err and "mm" in err
    assert not any(tmp_path.iterdir())


def test_ctrl_c_keeps_the_recording_and_writes_a_partial_report(tmp_path):
    out = tmp_path / "runs"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "controller.cli", "run", "track_circle", "--duration", "60",
         "--out", str(out), "--no-progress"],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while time.time() < deadline:
            imu = list(out.glob("*/imu.f64"))
            if imu and imu[0].stat().st_size > 200_000:
                break
            time.sleep(0.2)
        else:
            pytest.fail("the run never started recording")
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, stderr
    (run_dir,) = out.iterdir()
    rep = json.loads((run_dir / "report.json").read_text())
    assert rep["complete"] is False and "Ctrl-C" in rep["stop_reason"]
    assert 0 < rep["duration_s"] < 60
    assert (run_dir / "recording.rrd").stat().st_size > 0
    man = json.loads((run_dir / "recording.json").read_text())
    assert man["complete"] and man["rows"]["imu.f64"] > 0
    assert "INCOMPLETE" in stdout
