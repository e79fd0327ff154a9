"""``tdcr imu-bench`` on synthetic HDF5 files, its errors, and one real BROAD check."""

from __future__ import annotations

import json
import math
from pathlib import Path

import h5py
import numpy as np
import pytest

from controller import cli
from controller.cli import main
from controller.cli.imu_bench import FILTERS, inclination_rmse_deg, load_trial
from estimation import quaternion as quat
from estimation.imu_ekf import TdcrFilter
from hardware.errors import DataError

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
BROAD_02 = DATA / "broad" / "02_undisturbed_slow_rotation_B.hdf5"
RATE = 285.7142857142857  # BROAD's [Hz]


@pytest.fixture(autouse=True)
def only_this_command(monkeypatch: pytest.MonkeyPatch) -> None:
    """Register only imu-bench, so other commands' imports cannot affect these tests."""
    monkeypatch.setattr(cli, "COMMANDS", ("imu_bench",))


def write_trial(path: Path, seconds: float = 12.0, drop: tuple[str, ...] = (),
                rate: float | None = RATE) -> Path:  # fmt: skip
    """A BROAD-format file: 2 s at rest, then a constant body rate (exact truth)."""
    n = int(seconds * RATE)
    t = np.arange(n) / RATE
    w = np.where((t >= 2.0)[:, None], np.array([0.4, -0.3, 0.5]), 0.0)
    q0 = quat.from_axis_angle([1.0, 0.0, 0.0], 0.2)
    q = np.empty((n, 4))
    qk = q0
    for k in range(n):
        qk = quat.multiply(qk, quat.exp(w[k] / RATE))
        q[k] = qk
    acc = np.einsum("nji,j->ni", quat.to_matrix(q), [0.0, 0.0, 9.81])
    rng = np.random.default_rng(0)
    acc += 0.02 * rng.normal(size=acc.shape)
    gyr = w + 0.002 * rng.normal(size=w.shape)
    q_opt = q.copy()
    q_opt[1000:1010] = np.nan  # marker occlusion
    data = {"imu_gyr": gyr, "imu_acc": acc, "imu_mag": np.zeros_like(acc), "opt_quat": q_opt,
            "opt_pos": np.zeros_like(acc), "movement": t >= 3.0}  # fmt: skip
    with h5py.File(path, "w") as h:
        for k, v in data.items():
            if k not in drop:
                h[k] = v
        if rate is not None:
            h.attrs["sampling_rate"] = rate
    return path


def test_cli_json_shape(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a = write_trial(tmp_path / "trial_a.hdf5")
    b = write_trial(tmp_path / "trial_b.hdf5", seconds=8.0)
    out = tmp_path / "bench.json"
    assert main(["imu-bench", str(a), str(b), "--json", str(out), "--no-progress"]) == 0
    report = json.loads(out.read_text())
    assert set(report) == {"trials", "mean"}
    assert set(report["trials"]) == {"trial_a", "trial_b"}
    for row in [*report["trials"].values(), report["mean"]]:
        assert set(row) == set(FILTERS) == {"paper", "tdcr", "vqf"}
        for cell in row.values():
            assert set(cell) == {"inclination_rmse_deg", "us_per_sample"}
            assert all(math.isfinite(v) and v >= 0.0 for v in cell.values())
    for f in FILTERS:
        for key in ("inclination_rmse_deg", "us_per_sample"):
            mean = np.mean([report["trials"][t][f][key] for t in ("trial_a", "trial_b")])
            assert report["mean"][f][key] == pytest.approx(mean)
    # Exact gyro, no linear acceleration: every filter is accurate here.
    assert report["mean"]["tdcr"]["inclination_rmse_deg"] < 0.5
    assert report["mean"]["vqf"]["inclination_rmse_deg"] < 0.5
    text = capsys.readouterr().out
    assert "trial_a" in text and "trial_b" in text and "mean" in text


def test_nan_truth_is_skipped(tmp_path: Path) -> None:
    trial = load_trial(write_trial(tmp_path / "t.hdf5"))
    assert np.isnan(trial.quat_true).any()
    q = TdcrFilter().update_batch(trial.gyr, trial.acc, trial.dt)
    assert math.isfinite(inclination_rmse_deg(q, trial.quat_true, trial.movement))
    assert trial.dt == pytest.approx(1.0 / RATE)
    assert math.isnan(inclination_rmse_deg(q, trial.quat_true, np.zeros_like(trial.movement)))


def test_missing_datasets_are_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = write_trial(tmp_path / "bad.hdf5", seconds=1.0, drop=("opt_quat", "movement"))
    with pytest.raises(DataError, match="missing datasets: opt_quat, movement"):
        load_trial(bad)
    assert main(["imu-bench", str(bad), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "bad.hdf5" in err and "opt_quat" in err and "movement" in err
    assert "imu_gyr" not in err.split("missing datasets:")[1].split("(")[0]


def test_missing_rate_and_unreadable_file(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="sampling_rate"):
        load_trial(write_trial(tmp_path / "norate.hdf5", seconds=1.0, rate=None))
    junk = tmp_path / "junk.hdf5"
    junk.write_text("not hdf5")
    with pytest.raises(DataError, match="junk.hdf5"):
        load_trial(junk)


@pytest.mark.skipif(not BROAD_02.exists(), reason=f"BROAD data not found at {BROAD_02}")
def test_tdcr_on_real_broad_trial() -> None:
    """The first 20 s of movement of BROAD trial 02 (slow rotation).

    Movement starts after 40 s of rest. Measured on these 20 s: tdcr 0.39 deg,
    VQF 0.39 deg, the paper's EKF 0.97 deg. The bound, 0.6 deg, leaves 50 %
    margin and still fails a filter as poor as the published one.
    """
    trial = load_trial(BROAD_02)
    n = int(np.argmax(trial.movement)) + int(round(20.0 / trial.dt))
    q = TdcrFilter().update_batch(trial.gyr[:n], trial.acc[:n], trial.dt)
    rmse = inclination_rmse_deg(q, trial.quat_true[:n], trial.movement[:n])
    assert rmse < 0.6
