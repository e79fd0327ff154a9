"""PNG figures: each function writes one readable PNG and refuses bad input."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib import image

from controller import plots
from hardware.errors import DataError

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def check_png(path, min_w: int, min_h: int) -> np.ndarray:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC
    assert 10_000 < len(data) < 5_000_000
    img = image.imread(path)
    h, w = img.shape[:2]
    assert w >= min_w and h >= min_h
    # Not blank: a figure has plenty of non-white pixels.
    ink = (img[..., :3] < 0.9).any(axis=-1).mean()
    assert 0.01 < ink < 0.9
    return img


@pytest.fixture
def rng():
    return np.random.default_rng(3)


def test_error_boxplot(tmp_path, rng):
    errs = {"tendon": np.abs(rng.normal(0.06, 0.02, 500)),
            "paper": np.abs(rng.normal(0.02, 0.01, 500)),
            "fused": np.r_[np.abs(rng.normal(0.008, 0.003, 500)), np.nan]}
    out = plots.error_boxplot(errs, tmp_path / "sub" / "box.png", "tip error")
    assert out == tmp_path / "sub" / "box.png"
    check_png(out, 500, 400)


def test_error_boxplot_refuses_empty_input(tmp_path):
    with pytest.raises(DataError, match="no estimator"):
        plots.error_boxplot({}, tmp_path / "a.png", "x")
    with pytest.raises(DataError, match="'paper'"):
        plots.error_boxplot({"paper": [np.nan]}, tmp_path / "a.png", "x")


def test_trajectory_overlay(tmp_path, rng):
    t = np.linspace(0.0, 10.0, 500)
    ref = np.stack([0.08 * np.cos(t), 0.08 * np.sin(t), 0.4 + 0 * t], axis=1)
    truth = ref + rng.normal(0, 0.002, ref.shape)
    est = {"tendon": truth + 0.02, "paper": truth + rng.normal(0, 0.004, ref.shape)}
    check_png(plots.trajectory_overlay(t, ref, truth, est, tmp_path / "t.png", "circle"),
              1000, 700)
    # Attitude tasks have no position reference: all NaN is drawn without it.
    check_png(plots.trajectory_overlay(t, np.full_like(ref, np.nan), truth, est,
                                       tmp_path / "t2.png", "attitude"), 1000, 700)


def test_trajectory_overlay_refuses_mismatched_shapes(tmp_path):
    t = np.arange(10.0)
    ok = np.zeros((10, 3))
    with pytest.raises(DataError, match="truth"):
        plots.trajectory_overlay(t, ok, np.zeros((9, 3)), {}, tmp_path / "a.png", "x")
    with pytest.raises(DataError, match="est"):
        plots.trajectory_overlay(t, ok, ok, {"paper": np.zeros((10, 2))}, tmp_path / "a.png",
                                 "x")


def test_error_vs_payload_with_the_paper_figures(tmp_path):
    kg = [0.08, 0.18, 0.28, 0.38, 0.48]
    ours = {"tendon": [30, 70, 110, 160, 210], "fused": [6, 8, 9, 11, 13]}
    paper = {"Ours (paper)": [13, 16, 20, 24, 28], "Conv (paper)": [29, 70, 120, 165, 210]}
    check_png(plots.error_vs_payload(kg, ours, tmp_path / "p.png", "payload", paper=paper),
              600, 400)
    with pytest.raises(DataError, match="Conv"):
        plots.error_vs_payload(kg, ours, tmp_path / "p.png", "x", paper={"Conv": [1, 2]})


def test_attitude_per_cycle(tmp_path, rng):
    t = np.arange(0.0, 45.0, 0.02)
    ref = np.stack([0.3 * np.sin(2 * np.pi * t / 4.5), 0.2 * np.cos(2 * np.pi * t / 4.5)], 1)
    act = ref + np.radians(rng.normal(0, 1.0, ref.shape))
    check_png(plots.attitude_per_cycle(t, ref, act, 4.5, tmp_path / "a.png", "attitude"),
              900, 600)
    with pytest.raises(DataError, match="cycle_s"):
        plots.attitude_per_cycle(t, ref, act, 0.0, tmp_path / "a.png", "x")
    with pytest.raises(DataError, match="truth_rp"):
        plots.attitude_per_cycle(t, ref, act[:, :1], 4.5, tmp_path / "a.png", "x")


def test_estimator_colours_are_stable():
    assert plots.estimator_color("paper") == plots.ESTIMATOR_COLORS["paper"]
    assert plots.estimator_color("other", 0) != plots.estimator_color("other", 1)
