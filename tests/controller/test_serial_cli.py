"""The real-robot path from the command line: tdcr ports, tdcr bridge-check, and runs on
--backend virtual / serial (matching the sim, frame loss, a vanishing port, bad ports)."""

from __future__ import annotations

import json
import os
import tty
from pathlib import Path
from types import SimpleNamespace

import pytest
import tomli_w

from controller.cli import main
from controller.experiments import experiment_from_dict
from controller.runner import RunOptions, run_experiment
from hardware.virtual_bridge import VirtualBridge

SHORT = {
    "name": "short_circle",
    "controller": {"feedback": "paper", "calibration_s": 0.5},
    "reference": {"type": "circle", "centre": [0.0, 0.0, 0.42], "normal": [0, 0, 1],
                  "size": 0.06, "period": 4.0, "repeats": 1, "approach": 1.0},
    "metrics": {"skip_s": 1.0},
}
DURATION = 2.5  # [s] of reference time


def _run(tmp_path: Path, backend: str, faults: dict | None = None):
    raw = json.loads(json.dumps(SHORT))
    if faults is not None:
        raw["faults"] = faults
    exp = experiment_from_dict(raw, "<test>")
    opts = RunOptions(backend=backend, duration=DURATION, out=tmp_path / backend,
                      progress=False, quiet=True, telemetry=False)
    return run_experiment(exp, opts)


@pytest.fixture(scope="module")
def sim_report(tmp_path_factory):
    return _run(tmp_path_factory.mktemp("sim"), "sim")[0]


def _tip(report) -> float:
    return report["tracking"]["tip_rmse_mm"]


def _paper(report) -> float:
    return report["estimation"]["paper"]["tip_rmse_mm"]


def test_virtual_backend_matches_the_sim(tmp_path, sim_report):
    rep, _ = _run(tmp_path, "virtual")
    assert rep["complete"] and rep["backend"] == "virtual"
    assert _tip(rep) == pytest.approx(_tip(sim_report), rel=0.10)
    assert _paper(rep) == pytest.approx(_paper(sim_report), rel=0.10)
    assert rep["health"]["watchdog_trips"] == 0 and rep["health"]["imu_frames_dropped"] == 0


def test_frame_loss_is_counted_and_survived(tmp_path, sim_report):
    rep, _ = _run(tmp_path, "virtual", {"imu_frame_loss": 0.05})
    assert rep["complete"]
    n_samples = 3 * 1000 * (DURATION + SHORT["controller"]["calibration_s"])
    dropped = rep["health"]["imu_frames_dropped"]
    assert 0.03 * n_samples < dropped < 0.07 * n_samples
    assert _paper(rep) <= 1.2 * _paper(sim_report)


def test_vanished_port_keeps_recording_and_partial_report(tmp_path):
    rep, run_dir = _run(tmp_path, "virtual", {"disconnect_after_s": 1.5})
    assert rep["complete"] is False
    assert "vanished" in rep["stop_reason"]
    on_disk = json.loads((run_dir / "report.json").read_text())
    assert on_disk["complete"] is False
    for name in ("imu.f64", "motors.f64", "truth.f64", "recording.json"):
        assert (run_dir / name).exists(), name
    # About 1.5 s of samples were recorded before the port went (9 float64 per IMU row).
    rows = (run_dir / "imu.f64").stat().st_size / (9 * 8)
    assert 3 * 1000 * 1.3 < rows < 3 * 1000 * 1.6


# --------------------------------------------------------------------------- CLI


def _lines(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.strip()]


def test_ports_lists_or_says_none(monkeypatch, capsys):
    import controller.cli.ports as ports

    fake = [SimpleNamespace(device="/dev/ttyACM0", description="STM32 Virtual ComPort",
                            hwid="USB VID:PID=0483:5740 SER=1234"),
            SimpleNamespace(device="/dev/ttyS0", description="n/a", hwid="n/a")]
    monkeypatch.setattr(ports.list_ports, "comports", lambda include_links=False: fake)
    assert main(["ports"]) == 0
    out = _lines(capsys.readouterr().out)
    assert out[0].split() == ["device", "description", "hwid"]
    assert out[1].startswith("/dev/ttyACM0") and "0483:5740" in out[1] and len(out) == 2
    assert main(["ports", "--all"]) == 0
    assert any(ln.startswith("/dev/ttyS0") for ln in capsys.readouterr().out.splitlines())
    monkeypatch.setattr(ports.list_ports, "comports", lambda include_links=False: [])
    assert main(["ports"]) == 0
    assert "no serial ports found" in capsys.readouterr().out


def test_bridge_check_reports_rates(desc, capsys):
    with VirtualBridge(desc, lockstep=False) as b:
        assert b.port is not None
        rc = main(["bridge-check", "--port", b.port, "--seconds", "0.6", "--min-rate", "0.3"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "device: protocol 1, 3 IMUs at 1000 Hz, 6 motors" in out
    for i in range(3):
        row = next(ln for ln in out.splitlines() if ln.startswith(f"IMU {i}"))
        frames, _rate, announced, dev_rate, missing = row.split()[2:]
        assert int(frames) > 150 and announced == "1000" and missing == "0"
        assert float(dev_rate) == pytest.approx(1000.0, rel=0.01)  # device clock: exact
    assert "0 frames lost" in out and "result: OK" in out


def test_bridge_check_fails_on_a_lossy_link(capsys):
    rc = main(["bridge-check", "--port", "virtual", "--seconds", "0.6",
               "--fault", "imu_frame_loss=0.5"])
    out = capsys.readouterr().out
    assert rc == 1, out
    assert "result: FAIL" in out
    lost = int(out.split(" frames lost")[0].rsplit(" ", 1)[-1])
    assert lost > 100


def _pty():
    m, s = os.openpty()
    tty.setraw(s)
    return os.ttyname(s), (m, s)


@pytest.fixture
def exp_file(tmp_path):
    p = tmp_path / "short_circle.toml"
    p.write_text(tomli_w.dumps(SHORT))
    return p


def _one_line_error(capsys, rc: int, cmd: str, *fragments: str) -> str:
    err = capsys.readouterr().err
    lines = _lines(err)
    assert rc == 2, err
    assert len(lines) == 1, err
    assert lines[0].startswith(f"tdcr {cmd}: error: ")
    for f in fragments:
        assert f in lines[0], lines[0]
    return lines[0]


def test_bad_ports_give_one_clear_line(desc, tmp_path, exp_file, capsys):
    plain = tmp_path / "plain"
    plain.write_text("")
    common = ["--out", str(tmp_path / "runs"), "--no-progress", "--no-telemetry"]
    run = ["run", str(exp_file), "--backend", "serial"]
    cases = [
        (["/dev/tdcr-nope"], ["cannot open serial port /dev/tdcr-nope", "no such device"]),
        ([str(plain)], [str(plain), "not a serial device"]),
        (["/dev/null"], ["/dev/null", "not a serial device"]),
    ]
    for port, fragments in cases:
        rc = main(run + ["--port", *port] + common)
        _one_line_error(capsys, rc, "run", *fragments)
        rc = main(["bridge-check", "--port", *port])
        _one_line_error(capsys, rc, "bridge-check", *fragments)
    # A tty with nothing behind it (no device).
    port, (m, s) = _pty()
    try:
        rc = main(["bridge-check", "--port", port, "--hello-timeout", "0.3"])
        _one_line_error(capsys, rc, "bridge-check", f"no HELLO from {port} within 0.3 s")
    finally:
        os.close(m)
        os.close(s)
    # No --port at all.
    rc = main(run + common)
    _one_line_error(capsys, rc, "run", "--port")


def test_wrong_protocol_version_gives_one_clear_line(desc, tmp_path, exp_file, capsys):
    with VirtualBridge(desc, version=2, hello_period_s=0.05) as b:
        assert b.port is not None
        rc = main(["bridge-check", "--port", b.port])
        _one_line_error(capsys, rc, "bridge-check", "protocol version 2", "version 1")
        rc = main(["run", str(exp_file), "--backend", "serial", "--port", b.port,
                   "--out", str(tmp_path / "runs"), "--no-progress", "--no-telemetry"])
        _one_line_error(capsys, rc, "run", "protocol version 2", "version 1")


def test_faults_need_the_virtual_backend(tmp_path, exp_file, capsys):
    rc = main(["run", str(exp_file), "--set", "faults.imu_frame_loss=0.05",
               "--out", str(tmp_path / "runs"), "--no-progress", "--no-telemetry"])
    _one_line_error(capsys, rc, "run", "faults", "--backend virtual")
    rc = main(["run", str(exp_file), "--backend", "virtual", "--set", "faults.frame_loss=0.05",
               "--out", str(tmp_path / "runs"), "--no-progress", "--no-telemetry"])
    _one_line_error(capsys, rc, "run", "faults.frame_loss")
