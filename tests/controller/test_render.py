"""PNG rendering of a run dir from report.json + trace.npz (synthetic run dirs)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from matplotlib import image

from controller import render
from controller.evaluation import Trace
from controller.report import summary_table, write_report
from controller.runner import save_trace
from hardware.errors import DataError

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
NAMES = ("tendon", "paper", "tdcr", "fused")
#: Tip error offsets of the synthetic estimators [m].
OFFSET = {"tendon": 0.03, "paper": 0.012, "tdcr": 0.008, "fused": 0.004}


def _block(rmse_mm: float, samples: int) -> dict[str, Any]:
    return {"tip_rmse_mm": rmse_mm, "tip_max_mm": 1.5 * rmse_mm, "inclination_rms_deg": 1.0,
            "samples": samples}


def make_report(name: str, kind: str, duration: float, payload_kg: float = 0.0,
                segments: list[dict[str, Any]] | None = None, **over: Any) -> dict[str, Any]:
    """A report.json with every key build_report writes."""
    attitude = kind == "attitude"
    rep: dict[str, Any] = {
        "experiment": name,
        "backend": "sim",
        "complete": True,
        "stop_reason": "",
        "duration_s": duration,
        "run_dir": "runs/x",
        "feedback": "paper",
        "seed": 1,
        "payload_kg": payload_kg,
        "tracking": {
            "tip_rmse_mm": None if attitude else 3.2, "tip_max_mm": None if attitude else 7.5,
            "roll_rms_deg": 0.8 if attitude else None, "pitch_rms_deg": 0.9 if attitude else None,
            "roll_max_deg": 2.0 if attitude else None, "pitch_max_deg": 2.1 if attitude else None,
            "tip_rmse_vs_estimate_mm": None if attitude else 1.1,
            "roll_rms_vs_estimate_deg": None, "pitch_rms_vs_estimate_deg": None,
            "samples": 1000,
        },
        "estimation": {k: _block(1e3 * OFFSET[k], 1000) for k in NAMES},
        "timing": {"tick_us_median": 48.0, "tick_us_p99": 290.0, "tick_us_max": 800.0,
                   "overruns": 0, "real_time_factor": 9.5, "wall_s": 1.0, "ticks": 1000},
        "health": {"qp_failures": 0, "watchdog_trips": 0, "imu_frames_dropped": 2,
                   "samples_rejected": 3, "limit_clamps": 0},
        "ik": {}, "smoothing": {}, "peak_tip_speed_mm_s": 50.0,
        "max_bend_deg": {k: [10.0, 12.0, 14.0] for k in NAMES},
    }
    if segments is not None:
        cycles = bool(segments) and str(segments[0]["name"]).startswith("cycle")
        rep["cycles" if cycles else "stages"] = segments
    rep.update(over)
    return rep


def make_trace(kind: str, duration: float, rate_hz: float = 50.0,
               payload_at: list[tuple[float, float]] | None = None,
               cycle_s: float = 6.0) -> Trace:
    """A Trace as the evaluator fills it: a circle, or an attitude sequence."""
    rng = np.random.default_rng(7)
    t = np.arange(0.0, duration, 1.0 / rate_hz)
    tr = Trace(NAMES)
    w = 2 * math.pi / 12.0
    for ti in t:
        if kind == "attitude":
            rp = np.array([0.3 * math.sin(2 * math.pi * ti / cycle_s),
                           0.2 * math.cos(2 * math.pi * ti / cycle_s)])
            ref = np.full(3, np.nan)
            truth = np.array([0.4 * math.sin(rp[1]), -0.4 * math.sin(rp[0]), 0.38])
            truth_rp = rp + rng.normal(0.0, 0.01, 2)
        else:
            rp = np.full(2, np.nan)
            ref = np.array([0.04 * math.cos(w * ti), 0.04 * math.sin(w * ti), 0.41])
            truth = ref + rng.normal(0.0, 0.002, 3)
            truth_rp = np.zeros(2)
        kg = 0.0
        for start, m in payload_at or []:
            if ti >= start:
                kg = m
        est = {k: truth + OFFSET[k] * (1 + 5 * kg) * np.array([1.0, 0.0, 0.0])
               + rng.normal(0, 0.001, 3) for k in NAMES}
        tr.add(float(ti), ref, rp, truth, truth_rp, kg, est,
               {k: float(np.linalg.norm(est[k] - truth)) for k in NAMES})
    return tr


def write_trace(tr: Trace, path: Path) -> None:
    """Write a trace with the runner's own writer."""
    save_trace(SimpleNamespace(trace=tr), path)  # type: ignore[arg-type]


def make_run(root: Path, kind: str = "position", duration: float = 30.0,
             name: str | None = None, **report_over: Any) -> Path:
    """A run dir with report.json and trace.npz, like tdcr run writes.

    Kinds: ``position`` (circle), ``payload`` (circle with payload stages
    0, 80, 280, 480 g and a last stage that keeps the payload), ``attitude``
    (attitude sequence scored in 6 s cycles).
    """
    name = name or f"syn_{kind}"
    d = root / f"20260101T000000Z_{name}"
    d.mkdir(parents=True)
    segments: list[dict[str, Any]] | None = None
    payload_at: list[tuple[float, float]] | None = None
    cycle_s = 6.0
    if kind == "payload":
        kgs = [0.0, 0.08, 0.28, 0.48, -1.0]
        edges = np.linspace(0.0, duration, len(kgs) + 1)
        segments = []
        for i, kg in enumerate(kgs):
            eff = kg if kg >= 0 else kgs[i - 1]
            segments.append({
                "name": f"stage {i}", "start_s": float(edges[i]), "end_s": float(edges[i + 1]),
                "payload_kg": kg,
                "tracking": {"tip_rmse_mm": 3.0},
                "estimation": {k: _block(1e3 * OFFSET[k] * (1 + 5 * eff), 100) for k in NAMES},
            })
        payload_at = [(float(edges[i]), kg) for i, kg in enumerate(kgs) if kg >= 0]
    elif kind == "attitude":
        n_cycles = int(duration // cycle_s)
        segments = [{"name": f"cycle {i + 1}", "start_s": i * cycle_s,
                     "end_s": (i + 1) * cycle_s, "payload_kg": 0.0,
                     "tracking": {}, "estimation": {k: _block(5.0, 50) for k in NAMES}}
                    for i in range(n_cycles)]
    segments = report_over.pop("segments", segments)
    write_report(make_report(name, kind, duration, segments=segments, **report_over),
                 d / "report.json")
    write_trace(make_trace(kind, duration, payload_at=payload_at, cycle_s=cycle_s),
                d / "trace.npz")
    return d


def check_png(path: Path, min_w: int = 500, min_h: int = 350) -> None:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC
    assert len(data) > 10_000
    img = image.imread(path)
    assert img.shape[1] >= min_w and img.shape[0] >= min_h
    ink = (img[..., :3] < 0.9).any(axis=-1).mean()
    assert 0.01 < ink < 0.9


def test_position_run_gives_box_and_trajectory(tmp_path):
    d = make_run(tmp_path, "position")
    out = render.render_run(d)
    assert [p.name for p in out] == ["errors_box.png", "trajectory.png"]
    for p in out:
        assert p.parent == d
        check_png(p)
    assert not (d / "error_vs_payload.png").exists() and not (d / "attitude_cycles.png").exists()


def test_payload_stages_give_the_payload_figure(tmp_path):
    d = make_run(tmp_path, "payload")
    out = render.render_run(d)
    assert [p.name for p in out] == ["errors_box.png", "trajectory.png", "error_vs_payload.png"]
    check_png(d / "error_vs_payload.png")


def test_payload_stages_resolve_keep_and_pool_duplicates():
    rep = make_report("x", "position", 10.0, payload_kg=0.05, segments=[
        {"name": "a", "start_s": 0, "end_s": 1, "payload_kg": -1.0,
         "estimation": {"paper": _block(2.0, 10)}},
        {"name": "b", "start_s": 1, "end_s": 2, "payload_kg": 0.2,
         "estimation": {"paper": _block(4.0, 30)}},
        {"name": "c", "start_s": 2, "end_s": 3, "payload_kg": -1.0,
         "estimation": {"paper": {"tip_rmse_mm": None, "tip_max_mm": None, "samples": 0}}},
        {"name": "cycle 1", "start_s": 3, "end_s": 4, "payload_kg": 0.0, "estimation": {}},
    ])
    st = render.payload_stages(rep)
    assert [s.name for s in st] == ["a", "b", "c"]
    assert [s.payload_kg for s in st] == [0.05, 0.2, 0.2]
    assert st[0].rmse_mm["paper"] == 2.0 and math.isnan(st[2].rmse_mm["paper"])
    assert render._pooled([(2.0, 10), (4.0, 30)]) == pytest.approx(math.sqrt((40 + 480) / 40))
    assert render.cycle_segments(rep) == [(3.0, 4.0)]


def test_same_payload_everywhere_gives_no_payload_figure(tmp_path):
    d = make_run(tmp_path, "position", segments=[
        {"name": "s1", "start_s": 0.0, "end_s": 10.0, "payload_kg": 0.1, "estimation": {}},
        {"name": "s2", "start_s": 10.0, "end_s": 20.0, "payload_kg": -1.0, "estimation": {}}])
    assert "error_vs_payload.png" not in [p.name for p in render.render_run(d)]


def test_attitude_cycles_give_the_cycle_figure_and_no_trajectory(tmp_path):
    d = make_run(tmp_path, "attitude", duration=24.0)
    out = render.render_run(d)
    assert [p.name for p in out] == ["errors_box.png", "attitude_cycles.png"]
    check_png(d / "attitude_cycles.png")


def test_long_trace_is_thinned_for_lines_but_boxed_in_full(tmp_path, monkeypatch):
    d = make_run(tmp_path, "position", duration=20.0)
    seen: dict[str, int] = {}
    real_box, real_traj = render.plots.error_boxplot, render.plots.trajectory_overlay

    def box(errors_m, path, title):
        seen["box"] = len(next(iter(errors_m.values())))
        return real_box(errors_m, path, title)

    def traj(t, ref, truth, est, path, title):
        seen["traj"] = len(t)
        return real_traj(t, ref, truth, est, path, title)

    monkeypatch.setattr(render.plots, "error_boxplot", box)
    monkeypatch.setattr(render.plots, "trajectory_overlay", traj)
    monkeypatch.setattr(render, "MAX_LINE_POINTS", 300)
    render.render_run(d)
    assert seen["box"] == 1000
    assert 250 <= seen["traj"] <= 300


def test_trace_round_trip_through_the_runner_writer(tmp_path):
    tr = make_trace("position", 2.0)
    write_trace(tr, tmp_path / "trace.npz")
    back = render.load_trace(tmp_path)
    assert back.n == 100 and list(back.est) == list(NAMES)
    a = tr.arrays()
    np.testing.assert_array_equal(back.truth, a["truth"])
    np.testing.assert_array_equal(back.err["fused"], a["err"]["fused"])


def test_missing_files_are_named(tmp_path):
    d = make_run(tmp_path, "position")
    (d / "trace.npz").unlink()
    with pytest.raises(DataError, match=r"no trace\.npz"):
        render.render_run(d)
    (d / "report.json").unlink()
    with pytest.raises(DataError, match=r"no report\.json"):
        render.render_run(d)
    with pytest.raises(DataError, match="not a directory"):
        render.render_run(tmp_path / "nope")


def test_malformed_inputs_are_named(tmp_path):
    d = make_run(tmp_path, "position")
    rep = json.loads((d / "report.json").read_text())
    del rep["tracking"]["tip_max_mm"]
    (d / "report.json").write_text(json.dumps(rep))
    with pytest.raises(DataError, match=r"'tracking\.tip_max_mm' is missing"):
        render.load_report(d)
    (d / "report.json").write_text("{not json")
    with pytest.raises(DataError, match="not valid JSON"):
        render.load_report(d)
    (d / "report.json").write_text("[1, 2]")
    with pytest.raises(DataError, match="JSON list"):
        render.load_report(d)

    z = dict(np.load(d / "trace.npz"))
    bad = dict(z, ref=z["ref"][:, :2])
    np.savez(d / "trace.npz", **bad)
    with pytest.raises(DataError, match=r"key 'ref' has shape \(1500, 2\)"):
        render.load_trace(d)
    np.savez(d / "trace.npz", **{k: v for k, v in z.items() if k != "truth_rp"})
    with pytest.raises(DataError, match="key 'truth_rp' is missing"):
        render.load_trace(d)
    (d / "trace.npz").write_bytes(b"garbage")
    with pytest.raises(DataError, match="unreadable trace"):
        render.load_trace(d)


def test_empty_or_all_nan_trace_is_refused(tmp_path):
    d = make_run(tmp_path, "position")
    z = dict(np.load(d / "trace.npz"))
    np.savez(d / "trace.npz", **{k: v[:0] for k, v in z.items()})
    with pytest.raises(DataError, match="no sample"):
        render.render_run(d)
    np.savez(d / "trace.npz", **{k: (np.full_like(v, np.nan) if k.startswith("err_") else v)
                                 for k, v in z.items()})
    with pytest.raises(DataError, match="no finite tip error"):
        render.render_run(d)


def test_synthetic_report_is_complete_for_the_summary(tmp_path):
    # The synthetic report carries every key summary_table reads.
    d = make_run(tmp_path, "payload")
    assert "tracking (truth vs reference)" in summary_table(render.load_report(d))
