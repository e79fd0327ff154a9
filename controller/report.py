"""The run report: ``report.json`` and the console summary.

Every figure carries its unit in its name where it is not SI (``_mm``,
``_deg``, ``_us``).
"""

from __future__ import annotations

import json
import math
import resource
from pathlib import Path
from typing import Any

import numpy as np

from controller.experiments import Experiment
from controller.loop import LoopResult
from controller.metrics import percentiles_us


def build_report(exp: Experiment, backend: str, run_dir: Path, res: LoopResult,
                 extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Assemble report.json from a loop result.

    Args:
        exp: The experiment.
        backend: ``sim``, ``virtual`` or ``serial``.
        run_dir: Where the run writes.
        res: What the loop measured.
        extra: Experiment-specific blocks merged in at the top level.

    Returns:
        The report as a JSON-ready dict.
    """
    tick = percentiles_us(res.tick_s)
    rtf = res.ticks / (exp.controller.rate_hz * res.wall_time) if res.wall_time > 0 else math.nan
    report: dict[str, Any] = {
        "experiment": exp.name,
        "backend": backend,
        "complete": res.complete,
        "stop_reason": res.stop_reason,
        "duration_s": round(max(res.sim_time, 0.0), 4),
        "run_dir": str(run_dir),
        "feedback": exp.controller.feedback,
        "seed": exp.seed,
        "payload_kg": exp.payload_kg,
        "tracking": res.stats.tracking_block(),
        "estimation": res.stats.estimation_block(),
        "model": res.stats.model_block(),
        "timing": {
            "tick_us_median": _r(tick["median"]),
            "tick_us_p99": _r(tick["p99"]),
            "tick_us_max": _r(tick["max"]),
            **{k: _r(v) for k, v in res.cycle_block().items()},
            "overruns": res.overruns,
            "real_time_factor": _r(rtf),
            "wall_s": _r(res.wall_time),
            "ticks": res.ticks,
            "peak_rss_mb": _r(peak_rss_mb()),
        },
        "health": res.health,
        "ik": res.ik_summary,
        "smoothing": res.smoothing_summary,
        "peak_tip_speed_mm_s": _r(1000.0 * res.peak_tip_speed),
        "max_bend_deg": {k: [_r(math.degrees(x)) for x in v] for k, v in
                         res.max_bend_rad.items()},
    }
    if res.segments:
        segs = [
            {
                "name": s.name,
                "start_s": s.start,
                "end_s": s.end,
                "payload_kg": s.payload_kg if s.payload_kg >= 0.0 else exp.payload_kg,
                "tracking": s.stats.tracking_block(),
                "estimation": s.stats.estimation_block(),
                "model": s.stats.model_block(),
            }
            for s in res.segments
        ]
        key = "cycles" if "cycles" in exp.extra else "stages"
        report[key] = segs
        if key == "cycles":
            report["trend"] = cycle_trend(segs)
    if extra:
        report.update(extra)
    return report


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far [MB] (Linux reports kB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def cycle_trend(cycles: list[dict[str, Any]]) -> dict[str, Any]:
    """Growth over repeated cycles: last/first ratio and slope per cycle.

    Args:
        cycles: The report's ``cycles`` entries.

    Returns:
        Per estimator (tip RMSE) and for tracking roll/pitch RMS: first, last,
        ``last_over_first`` and ``slope_per_cycle`` (least squares).
    """
    out: dict[str, Any] = {}
    series: dict[str, list[float | None]] = {}
    for c in cycles:
        for name, e in c["estimation"].items():
            series.setdefault(f"estimation.{name}.tip_rmse_mm", []).append(e["tip_rmse_mm"])
        for k in ("tip_rmse_mm", "roll_rms_deg", "pitch_rms_deg"):
            series.setdefault(f"tracking.{k}", []).append(c["tracking"][k])
    for key, vals in series.items():
        v = np.array([np.nan if x is None else x for x in vals], float)
        ok = np.isfinite(v)
        if ok.sum() < 2:
            continue
        idx = np.arange(len(v))[ok]
        slope = float(np.polyfit(idx, v[ok], 1)[0])
        first, last = float(v[ok][0]), float(v[ok][-1])
        out[key] = {"first": _r(first), "last": _r(last),
                    "last_over_first": _r(last / first) if first > 0 else None,
                    "slope_per_cycle": _r(slope)}
    return out


def _r(x: float) -> float | None:
    if x is None or not isinstance(x, (int, float, np.floating)) or x != x:
        return None
    return round(float(x), 4)


def write_report(report: dict[str, Any], path: Path) -> None:
    """Write a report as indented JSON (NaN written as null)."""
    path.write_text(json.dumps(_clean(report), indent=2) + "\n")


def _clean(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return None if not math.isfinite(float(x)) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    return x


def summary_table(report: dict[str, Any]) -> str:
    """A console table of the report's headline figures."""
    tr = report["tracking"]
    lines = [
        f"experiment {report['experiment']}  backend {report['backend']}  feedback "
        f"{report['feedback']}  payload {report['payload_kg']} kg  "
        f"{'complete' if report['complete'] else 'INCOMPLETE: ' + report['stop_reason']}",
        "",
        f"{'tracking (truth vs reference)':34s} {'RMSE':>10s} {'max':>10s}",
        f"{'  tip [mm]':34s} {_f(tr['tip_rmse_mm']):>10s} {_f(tr['tip_max_mm']):>10s}",
        f"{'  roll [deg]':34s} {_f(tr['roll_rms_deg']):>10s} {_f(tr['roll_max_deg']):>10s}",
        f"{'  pitch [deg]':34s} {_f(tr['pitch_rms_deg']):>10s} {_f(tr['pitch_max_deg']):>10s}",
        f"{'  control: estimate vs ref [mm]':34s} {_f(tr['tip_rmse_vs_estimate_mm']):>10s}",
        "",
        f"{'estimation (estimate vs truth)':34s} {'RMSE mm':>10s} {'max mm':>10s}"
        f" {'bend mrad':>10s}",
    ]
    for name, e in report["estimation"].items():
        lines.append(f"  {name:32s} {_f(e['tip_rmse_mm']):>10s} {_f(e['tip_max_mm']):>10s}"
                     f" {_f(e.get('bend_rmse_mrad')):>10s}")
    md = report.get("model")
    if md and md.get("samples"):
        lines.append(f"  {'PCC floor (true bends, PCC tip)':32s} {_f(md['pcc_tip_rmse_mm']):>10s}"
                     f" {_f(md['pcc_tip_max_mm']):>10s}")
    tm = report["timing"]
    h = report["health"]
    lines += [
        "",
        f"tick [us] median {_f(tm['tick_us_median'])}  p99 {_f(tm['tick_us_p99'])}  max "
        f"{_f(tm['tick_us_max'])}  overruns {tm['overruns']}  "
        f"real-time x{_f(tm['real_time_factor'])}",
        f"cycle [us] median {_f(tm.get('cycle_us_median'))}  p99 {_f(tm.get('cycle_us_p99'))}  "
        f"max {_f(tm.get('cycle_us_max'))}  (tick + side estimators + scoring)",
        "health " + "  ".join(f"{k} {v}" for k, v in h.items()),
    ]
    return "\n".join(lines)


def _f(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"
