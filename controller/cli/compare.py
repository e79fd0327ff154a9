"""``tdcr compare RUN_DIR...``: the headline figures of several runs side by side."""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from controller.render import ESTIMATOR_ORDER, load_report

NAME = "compare"
HELP = "compare the reports of several run dirs in one table (one column per run)"


@dataclass(frozen=True)
class Row:
    """One metric across the runs.

    Attributes:
        key: Dotted path in report.json (e.g. ``tracking.tip_rmse_mm``).
        label: What the table shows, unit included.
        values: One value per run (None: not in that report).
    """

    key: str
    label: str
    values: tuple[Any, ...]


#: (key, label, shown even when every run lacks it).
_HEAD = (
    ("experiment", "experiment", True),
    ("backend", "backend", True),
    ("feedback", "feedback", True),
    ("payload_kg", "payload [kg]", True),
    ("complete", "complete", True),
    ("stop_reason", "stop reason", False),
    ("duration_s", "duration [s]", True),
)
_TRACKING = (
    ("tracking.tip_rmse_mm", "tracking tip RMSE [mm]", True),
    ("tracking.tip_max_mm", "tracking tip max [mm]", True),
    ("tracking.roll_rms_deg", "tracking roll RMS [deg]", False),
    ("tracking.pitch_rms_deg", "tracking pitch RMS [deg]", False),
    ("tracking.tip_rmse_vs_estimate_mm", "control tip RMSE (est. vs ref) [mm]", True),
    ("tracking.roll_rms_vs_estimate_deg", "control roll RMS (est. vs ref) [deg]", False),
    ("tracking.pitch_rms_vs_estimate_deg", "control pitch RMS (est. vs ref) [deg]", False),
)
_TIMING = (
    ("timing.tick_us_median", "tick median [us]", True),
    ("timing.tick_us_p99", "tick p99 [us]", True),
    ("timing.overruns", "tick overruns", True),
    ("timing.real_time_factor", "real-time factor [-]", True),
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the command's arguments."""
    p.add_argument("run_dirs", type=Path, nargs="+", metavar="RUN_DIR",
                   help="run dirs written by tdcr run")
    p.add_argument("--json", type=Path, default=None, metavar="PATH",
                   help="also write the table to PATH as JSON")


def run(args: argparse.Namespace) -> int:
    """Run the command."""
    reports = [load_report(d) for d in args.run_dirs]
    names = column_names(args.run_dirs)
    rows = compare_rows(reports)
    print(format_table(names, rows))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(table_json(args.run_dirs, rows), indent=2) + "\n")
        print(f"\ntable written to {args.json}")
    return 0


def column_names(run_dirs: Sequence[Path]) -> list[str]:
    """Column headers: each dir's name, or its path where names repeat."""
    base = [Path(d).name or str(d) for d in run_dirs]
    return [b if base.count(b) == 1 else str(d) for b, d in zip(base, run_dirs, strict=True)]


def compare_rows(reports: Sequence[Mapping[str, Any]]) -> list[Row]:
    """The compared metrics, one value per report.

    Args:
        reports: Run reports (as :func:`controller.render.load_report` returns).

    Returns:
        Rows in display order: identity, tracking, control error, per-estimator
        tip RMSE, timing, health counters. Optional rows (attitude figures)
        that no report has are left out.
    """
    rows: list[Row] = []

    def add(key: str, label: str, always: bool) -> None:
        vals = tuple(_get(r, key) for r in reports)
        if always or any(v is not None for v in vals):
            rows.append(Row(key, label, vals))

    for key, label, always in _HEAD + _TRACKING:
        add(key, label, always)
    est = {k for r in reports for k in r["estimation"]}
    for k in [n for n in ESTIMATOR_ORDER if n in est] + sorted(est - set(ESTIMATOR_ORDER)):
        add(f"estimation.{k}.tip_rmse_mm", f"{k} tip RMSE vs truth [mm]", True)
    for key, label, always in _TIMING:
        add(key, label, always)
    health: list[str] = []
    for r in reports:
        health += [h for h in r["health"] if h not in health]
    for h in health:
        add(f"health.{h}", f"health: {h}", True)
    return rows


def format_table(columns: Sequence[str], rows: Sequence[Row]) -> str:
    """A fixed-width console table, one column per run."""
    cells = [[_fmt(r.key, v) for v in r.values] for r in rows]
    lw = max([len("run")] + [len(r.label) for r in rows])
    widths = [max([len(c)] + [len(row[i]) for row in cells]) for i, c in enumerate(columns)]
    lines = ["  ".join([f"{'run':{lw}s}"] + [f"{c:>{w}s}" for c, w in zip(columns, widths,
                                                                          strict=True)])]
    lines.append("-" * len(lines[0]))
    for r, row in zip(rows, cells, strict=True):
        lines.append("  ".join([f"{r.label:{lw}s}"] + [f"{c:>{w}s}" for c, w in
                                                       zip(row, widths, strict=True)]))
    return "\n".join(lines)


def table_json(run_dirs: Sequence[Path], rows: Sequence[Row]) -> dict[str, Any]:
    """The table as JSON: ``{"runs": [...], "metrics": {key: {"label", "values"}}}``."""
    return {"runs": [str(d) for d in run_dirs],
            "metrics": {r.key: {"label": r.label, "values": list(r.values)} for r in rows}}


def _get(report: Mapping[str, Any], key: str) -> Any:
    x: Any = report
    for part in key.split("."):
        if not isinstance(x, Mapping) or part not in x:
            return None
        x = x[part]
    return None if x == "" else x


def _fmt(key: str, v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3f}" if key == "payload_kg" else f"{v:.2f}"
    return str(v)
