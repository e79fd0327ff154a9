"""PNG figures of a run dir, from its ``report.json`` and ``trace.npz``.

:func:`render_run` reads what ``tdcr run`` wrote and draws the figures that
apply to the run (``tdcr report`` calls it again at will):

- ``errors_box.png``, always: tip error of every estimator against the truth
  (the paper's Fig. 7c), from every trace sample.
- ``trajectory.png``, for a position reference: reference, truth and
  estimates (Fig. 8).
- ``error_vs_payload.png``, when the report's stages carry different
  payloads: per-estimator tip RMSE per stage (from the report, at the full
  motion-capture rate), beside the paper's hardware figures (Fig. 10). The
  paper's text gives only the end points of its curves (tendon model 29 ->
  210 mm, multi-IMU method 13 -> 28 mm, from 80 to 480 g); only those are
  drawn, and the legend says so.
- ``attitude_cycles.png``, for an attitude reference scored in cycles:
  roll and pitch against the command, every cycle overlaid (Fig. 6).

Long traces are thinned by a uniform stride for the line figures (the box
plot uses every sample), so a 1800 s run renders in about the time of a
short one.
"""

from __future__ import annotations

import json
import math
import re
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller import plots
from hardware.errors import DataError

Array = NDArray[np.float64]

REPORT_FILE = "report.json"
TRACE_FILE = "trace.npz"
BOX_PNG = "errors_box.png"
TRAJECTORY_PNG = "trajectory.png"
PAYLOAD_PNG = "error_vs_payload.png"
ATTITUDE_PNG = "attitude_cycles.png"

#: The estimators in the order every figure shows them (others follow, sorted).
ESTIMATOR_ORDER = ("tendon", "paper", "tdcr", "fused")
#: Most samples a line figure draws; longer traces are thinned by a stride [-].
MAX_LINE_POINTS = 6000
#: Fewest samples per cycle the attitude figure keeps when thinning [-].
MIN_CYCLE_POINTS = 250
#: Paper hardware figures under payload (Peng et al. 2024, Sec. IV, Fig. 10 text):
#: only the end points are given, at 80 and 480 g [kg] -> tip error [mm].
PAPER_PAYLOAD_KG = (0.08, 0.48)
PAPER_PAYLOAD_MM = {
    "tendon model (Conv)": (29.0, 210.0),
    "multi-IMU (Ours)": (13.0, 28.0),
}

_CYCLE_NAME = re.compile(r"^cycle \d+$")

# Keys summary_table and compare read; a report without them is malformed.
_REQUIRED: dict[str, tuple[str, ...]] = {
    "": ("experiment", "backend", "complete", "stop_reason", "feedback", "payload_kg",
         "tracking", "estimation", "timing", "health"),
    "tracking": ("tip_rmse_mm", "tip_max_mm", "roll_rms_deg", "pitch_rms_deg", "roll_max_deg",
                 "pitch_max_deg", "tip_rmse_vs_estimate_mm"),
    "timing": ("tick_us_median", "tick_us_p99", "tick_us_max", "overruns", "real_time_factor"),
}


@dataclass(frozen=True)
class RunTrace:
    """The decimated series of a run (``trace.npz``), SI units.

    Attributes:
        t: Reference time (N,) [s].
        ref: Reference tip position (N, 3) [m]; NaN rows without one.
        ref_rp: Reference tip roll/pitch (N, 2) [rad]; NaN rows without one.
        truth: Truth tip position (N, 3) [m].
        truth_rp: Truth tip roll/pitch (N, 2) [rad].
        payload_kg: Payload at each sample (N,) [kg].
        est: Per estimator, tip position (N, 3) [m].
        err: Per estimator, tip error against the truth (N,) [m].
    """

    t: Array
    ref: Array
    ref_rp: Array
    truth: Array
    truth_rp: Array
    payload_kg: Array
    est: Mapping[str, Array]
    err: Mapping[str, Array]

    @property
    def n(self) -> int:
        """Number of samples [-]."""
        return int(self.t.size)


@dataclass(frozen=True)
class Stage:
    """A payload stage of a run, as scored in its report.

    Attributes:
        name: Stage label.
        payload_kg: Payload in force during the stage [kg].
        rmse_mm: Per estimator, tip RMSE against the truth [mm] (NaN: no sample).
        samples: Per estimator, scored samples [-].
    """

    name: str
    payload_kg: float
    rmse_mm: Mapping[str, float]
    samples: Mapping[str, int]


def load_report(run_dir: Path) -> dict[str, Any]:
    """Read and check a run dir's ``report.json``.

    Args:
        run_dir: A run dir written by ``tdcr run``.

    Returns:
        The report.

    Raises:
        DataError: Naming the dir, when the file is missing, not JSON, or lacks
            a key the summary needs.
    """
    run_dir = Path(run_dir)
    path = run_dir / REPORT_FILE
    if not run_dir.is_dir():
        raise DataError(f"{run_dir}: not a directory; expected a run dir written by tdcr run")
    if not path.is_file():
        raise DataError(f"{run_dir}: no {REPORT_FILE}; is this a run dir written by tdcr run?")
    try:
        report = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: malformed report, not valid JSON ({exc})") from None
    if not isinstance(report, dict):
        raise DataError(f"{path}: malformed report, a JSON {type(report).__name__} "
                        "instead of an object")
    for block, keys in _REQUIRED.items():
        table = report if not block else report[block]
        if not isinstance(table, dict):
            raise DataError(f"{path}: malformed report, '{block}' is not an object")
        for key in keys:
            if key not in table:
                where = f"{block}.{key}" if block else key
                raise DataError(f"{path}: malformed report, key '{where}' is missing")
    for name, e in report["estimation"].items():
        if not isinstance(e, dict) or "tip_rmse_mm" not in e or "tip_max_mm" not in e:
            raise DataError(f"{path}: malformed report, 'estimation.{name}' lacks "
                            "tip_rmse_mm / tip_max_mm")
    if not isinstance(report["health"], dict):
        raise DataError(f"{path}: malformed report, 'health' is not an object")
    segs = _segments(report)
    if not isinstance(segs, list) or not all(isinstance(s, dict) and {"name", "start_s", "end_s"}
                                             <= set(s) for s in segs):
        raise DataError(f"{path}: malformed report, 'segments' must be a list of objects "
                        "with name, start_s, end_s")
    return report


def load_trace(run_dir: Path) -> RunTrace:
    """Read and check a run dir's ``trace.npz``.

    Args:
        run_dir: A run dir written by ``tdcr run``.

    Returns:
        The trace.

    Raises:
        DataError: Naming the file, when it is missing, unreadable, or a key is
            missing or has the wrong shape.
    """
    path = Path(run_dir) / TRACE_FILE
    if not path.is_file():
        raise DataError(f"{run_dir}: no {TRACE_FILE}; the run dir predates the trace or "
                        "the run stopped before writing it")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: np.asarray(z[k], dtype=float) for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise DataError(f"{path}: unreadable trace ({exc})") from None

    def get(key: str, tail: tuple[int, ...], n: int | None) -> Array:
        if key not in data:
            raise DataError(f"{path}: key '{key}' is missing")
        a = data[key]
        if a.ndim != 1 + len(tail) or a.shape[1:] != tail or (n is not None and len(a) != n):
            want = "(N" + "".join(f", {s}" for s in tail) + ")"
            extra = f" with N = {n} (as 't')" if n is not None else ""
            raise DataError(f"{path}: key '{key}' has shape {a.shape}; expected {want}{extra}")
        return a

    t = get("t", (), None)
    n = t.size
    names = _ordered([k[4:] for k in data if k.startswith("est_")]
                     + [k[4:] for k in data if k.startswith("err_")])
    if not names:
        raise DataError(f"{path}: no estimator (keys est_NAME / err_NAME)")
    return RunTrace(
        t=t,
        ref=get("ref", (3,), n),
        ref_rp=get("ref_rp", (2,), n),
        truth=get("truth", (3,), n),
        truth_rp=get("truth_rp", (2,), n),
        payload_kg=get("payload_kg", (), n),
        est={k: get(f"est_{k}", (3,), n) for k in names},
        err={k: get(f"err_{k}", (), n) for k in names},
    )


def payload_stages(report: Mapping[str, Any]) -> list[Stage]:
    """The report's payload stages (segments that are not cycles), in order.

    A stage payload below zero means "keep the payload" (see
    :func:`controller.runner.build_segments`); it is resolved to the one in force.

    Args:
        report: A run report.

    Returns:
        The stages with their payload and per-estimator RMSE.
    """
    current = float(report.get("payload_kg") or 0.0)
    out: list[Stage] = []
    for s in _segments(report):
        if _CYCLE_NAME.match(str(s["name"])):
            continue
        kg = s.get("payload_kg")
        if kg is not None and float(kg) >= 0.0:
            current = float(kg)
        est = s.get("estimation") or {}
        out.append(Stage(
            name=str(s["name"]),
            payload_kg=current,
            rmse_mm={k: _num(e.get("tip_rmse_mm")) for k, e in est.items()},
            samples={k: int(e.get("samples") or 0) for k, e in est.items()},
        ))
    return out


def cycle_segments(report: Mapping[str, Any]) -> list[tuple[float, float]]:
    """(start, end) [s] of the report's cycles (segments named ``cycle N``)."""
    return [(float(s["start_s"]), float(s["end_s"])) for s in _segments(report)
            if _CYCLE_NAME.match(str(s["name"]))]


def render_run(run_dir: Path) -> list[Path]:
    """Draw the PNG figures of a run dir into it.

    Args:
        run_dir: A run dir with ``report.json`` and ``trace.npz``.

    Returns:
        The PNGs written, in the order above.

    Raises:
        DataError: A missing or malformed input file (named), or a trace
            without a finite error sample.
    """
    run_dir = Path(run_dir)
    report = load_report(run_dir)
    tr = load_trace(run_dir)
    if tr.n == 0:
        raise DataError(f"{run_dir / TRACE_FILE}: no sample (the run stopped before the "
                        "estimators were calibrated?)")
    name = str(report["experiment"])
    written: list[Path] = []

    errs = {k: v for k, v in tr.err.items() if np.isfinite(v).any()}
    if not errs:
        raise DataError(f"{run_dir / TRACE_FILE}: no finite tip error sample for any estimator")
    span = tr.t[-1] - tr.t[0]
    written.append(plots.error_boxplot(
        errs, run_dir / BOX_PNG,
        f"{name}: tip error vs truth ({report['backend']}, {span:.0f} s, "
        f"feedback {report['feedback']})"))

    if np.isfinite(tr.ref).any():
        s = _stride(tr.n)
        written.append(plots.trajectory_overlay(
            tr.t[::s], tr.ref[::s], tr.truth[::s], {k: v[::s] for k, v in tr.est.items()},
            run_dir / TRAJECTORY_PNG,
            f"{name}: tip trajectory ({report['backend']}, feedback {report['feedback']})"))

    stages = payload_stages(report)
    if len({st.payload_kg for st in stages}) > 1:
        written.append(_payload_figure(stages, run_dir / PAYLOAD_PNG,
                                       f"{name}: tip RMSE per payload stage"))

    cycles = cycle_segments(report)
    if cycles and np.isfinite(tr.ref_rp).any():
        periods = [b - a for a, b in cycles]
        cycle_s = float(np.median(periods))
        m = (tr.t >= cycles[0][0]) & (tr.t < cycles[-1][1])
        if m.any():
            # Each cycle keeps at least MIN_CYCLE_POINTS samples: the shape within a cycle matters.
            per_cycle = int(m.sum()) / len(cycles)
            idx = np.flatnonzero(m)[:: max(1, int(per_cycle // MIN_CYCLE_POINTS))]
            written.append(plots.attitude_per_cycle(
                tr.t[idx], tr.ref_rp[idx], tr.truth_rp[idx], cycle_s, run_dir / ATTITUDE_PNG,
                f"{name}: tip roll/pitch (truth vs command), {len(cycles)} cycles of "
                f"{cycle_s:g} s"))
    return written


def _payload_figure(stages: Sequence[Stage], path: Path, title: str) -> Path:
    """Tip RMSE against payload, with the paper's hardware end points.

    Stages with the same payload are pooled (RMS over their samples). Drawn
    here rather than by :func:`plots.error_vs_payload`, whose published series
    must share the run's payloads; the paper gives its figures at 80 and 480 g
    only.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    kgs = sorted({st.payload_kg for st in stages})
    names = _ordered([k for st in stages for k in st.rmse_mm])
    fig = Figure(figsize=(7.0, 4.6), dpi=plots.DPI, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for i, k in enumerate(names):
        y = [_pooled([(st.rmse_mm.get(k, math.nan), st.samples.get(k, 0)) for st in stages
                      if st.payload_kg == kg]) for kg in kgs]
        ax.plot(1e3 * np.asarray(kgs), y, marker="o", lw=1.8,
                color=plots.estimator_color(k, i), label=f"{k} (this run)")
    x_paper = 1e3 * np.asarray(PAPER_PAYLOAD_KG)
    for j, (label, mm) in enumerate(PAPER_PAYLOAD_MM.items()):
        ax.plot(x_paper, mm, ls="none", marker="sD"[j % 2], ms=8, mfc="none", mew=1.6,
                color=("0.15", "0.5")[j % 2],
                label=f"paper hardware, {label}: {mm[0]:g} -> {mm[1]:g} mm "
                      "(end points only)")
        for xv, yv in zip(x_paper, mm, strict=True):
            ax.annotate(f"{yv:g}", (xv, yv), textcoords="offset points", xytext=(7, -3),
                        fontsize=7, color=("0.15", "0.5")[j % 2])
    ax.set_xlabel("payload [g]")
    ax.set_ylabel("tip RMSE vs truth [mm]")
    ax.set_ylim(bottom=0.0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(title)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=plots.DPI)
    return path


def _pooled(parts: Sequence[tuple[float, int]]) -> float:
    """RMS over several stages' RMS values, weighted by their sample counts."""
    ok = [(r, n) for r, n in parts if math.isfinite(r)]
    if not ok:
        return math.nan
    w = [max(n, 1) for _, n in ok]
    return math.sqrt(sum(wi * r * r for (r, _), wi in zip(ok, w, strict=True)) / sum(w))


def _stride(n: int) -> int:
    return max(1, math.ceil(n / MAX_LINE_POINTS))


def _ordered(names: Sequence[str]) -> list[str]:
    uniq = set(names)
    return [k for k in ESTIMATOR_ORDER if k in uniq] + sorted(uniq - set(ESTIMATOR_ORDER))


def _num(x: Any) -> float:
    return math.nan if x is None else float(x)


def _segments(report: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The report's scored slices: payload ``stages`` or durability ``cycles``."""
    return list(report.get("stages", [])) + list(report.get("cycles", []))
