"""PNG figures of a run, in the layout of the seed paper's figures.

Pure functions: each takes arrays in SI units, draws one figure with
matplotlib's Agg canvas (no pyplot, no global backend switch, no display) and
writes one PNG, returning its path. Axes show millimetres, degrees and grams,
as their labels say.

- :func:`error_boxplot`: tip error per estimator (Fig. 7c).
- :func:`trajectory_overlay`: reference, truth and estimates in 3-D and in
  three planar projections (Fig. 8).
- :func:`error_vs_payload`: tip RMSE against payload, optionally beside the
  paper's hardware figures (Fig. 10).
- :func:`attitude_per_cycle`: roll and pitch against the command, each cycle
  overlaid (Fig. 6).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from numpy.typing import ArrayLike, NDArray

from hardware.errors import DataError

Array = NDArray[np.float64]

DPI = 120
#: Fixed colours of the stack's estimators (others cycle through the rest).
ESTIMATOR_COLORS = {"tendon": "#e6781e", "paper": "#2a6edc", "fused": "#1eaa50"}
_OTHER_COLORS = ("#aa3cc8", "#c8283c", "#8c564b", "#17becf", "#7f7f7f")
TRUTH_COLOR = "#d62728"
REF_COLOR = "#404040"


def estimator_color(name: str, index: int = 0) -> str:
    """The colour used for an estimator in every figure."""
    return ESTIMATOR_COLORS.get(name, _OTHER_COLORS[index % len(_OTHER_COLORS)])


def _figure(width_in: float, height_in: float) -> Figure:
    fig = Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    return path


def _array(name: str, a: ArrayLike, shape_tail: tuple[int, ...], n: int | None = None) -> Array:
    """``a`` as float64 with trailing shape ``shape_tail`` (and ``n`` rows), or DataError."""
    arr = np.asarray(a, dtype=float)
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
        want = "(N" + "".join(f", {s}" for s in shape_tail) + ")"
        raise DataError(f"plots: {name} has shape {arr.shape}; expected {want}")
    if n is not None and arr.shape[0] != n:
        raise DataError(f"plots: {name} has {arr.shape[0]} rows; expected {n} (as t)")
    return arr


def _rmse(x: Array) -> float:
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if x.size else math.nan


def error_boxplot(errors_m: Mapping[str, ArrayLike], path: Path, title: str) -> Path:
    """Box plot of the tip error of each estimator (the paper's Fig. 7c).

    Args:
        errors_m: Per estimator, tip error samples against the truth [m]
            (NaN samples are dropped).
        path: PNG to write.
        title: Figure title.

    Returns:
        ``path``.

    Raises:
        DataError: No estimator, or an estimator without a finite sample.
    """
    if not errors_m:
        raise DataError("plots: error_boxplot got no estimator")
    data: list[Array] = []
    labels: list[str] = []
    for name, e in errors_m.items():
        mm = 1e3 * np.asarray(e, dtype=float).ravel()
        mm = mm[np.isfinite(mm)]
        if not mm.size:
            raise DataError(f"plots: estimator {name!r} has no finite error sample")
        data.append(mm)
        labels.append(f"{name}\nRMSE {_rmse(mm):.1f} mm")
    fig = _figure(1.6 + 1.5 * len(data), 4.2)
    ax = fig.add_subplot()
    box = ax.boxplot(data, patch_artist=True, widths=0.55, showmeans=True,
                     flierprops={"markersize": 2, "alpha": 0.5},
                     meanprops={"marker": "D", "markerfacecolor": "white",
                                "markeredgecolor": "black", "markersize": 4},
                     medianprops={"color": "black"})
    for i, (patch, name) in enumerate(zip(box["boxes"], errors_m, strict=True)):
        patch.set_facecolor(estimator_color(name, i))
        patch.set_alpha(0.75)
    ax.set_xticks(range(1, len(labels) + 1), labels)
    ax.set_ylabel("tip error [mm]")
    ax.set_ylim(bottom=0.0)
    ax.grid(axis="y", alpha=0.3)
    ax.set_title(title)
    return _save(fig, path)


def trajectory_overlay(t: ArrayLike, ref: ArrayLike, truth: ArrayLike,
                       est: Mapping[str, ArrayLike], path: Path, title: str) -> Path:
    """Tip trajectories: 3-D view and the XY, XZ, YZ projections (the paper's Fig. 8).

    Args:
        t: Sample times (N,) [s].
        ref: Reference tip positions (N, 3) [m]; NaN rows (or all NaN, for an
            attitude task) are not drawn.
        truth: Ground-truth tip positions (N, 3) [m].
        est: Per estimator, estimated tip positions (N, 3) [m].
        path: PNG to write.
        title: Figure title.

    Returns:
        ``path``.

    Raises:
        DataError: Shapes that do not match, or no sample.
    """
    tt = np.asarray(t, dtype=float).ravel()
    n = tt.size
    if n == 0:
        raise DataError("plots: trajectory_overlay got no sample")
    r = 1e3 * _array("ref", ref, (3,), n)
    g = 1e3 * _array("truth", truth, (3,), n)
    es = {k: 1e3 * _array(f"est[{k!r}]", v, (3,), n) for k, v in est.items()}
    curves: list[tuple[str, Array, dict[str, Any]]] = []
    if np.isfinite(r).any():
        curves.append(("reference", r, {"color": REF_COLOR, "ls": "--", "lw": 1.4}))
    curves.append(("truth", g, {"color": TRUTH_COLOR, "lw": 1.8}))
    for i, (k, v) in enumerate(es.items()):
        curves.append((k, v, {"color": estimator_color(k, i), "lw": 1.1}))
    fig = _figure(11.0, 8.0)
    ax3 = fig.add_subplot(2, 2, 1, projection="3d")
    for name, c, style in curves:
        ax3.plot(c[:, 0], c[:, 1], c[:, 2], label=name, **style)
    ax3.set_xlabel("x [mm]")
    ax3.set_ylabel("y [mm]")
    ax3.set_zlabel("z [mm]")
    ax3.set_title("3-D")
    for slot, (i, j, name) in enumerate(((0, 1, "XY (top)"), (0, 2, "XZ (front)"),
                                         (1, 2, "YZ (side)"))):
        ax = fig.add_subplot(2, 2, slot + 2)
        for label, c, style in curves:
            ax.plot(c[:, i], c[:, j], label=label, **style)
        ax.set_xlabel("xyz"[i] + " [mm]")
        ax.set_ylabel("xyz"[j] + " [mm]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        ax.set_title(name)
    lines = [f"{k}: RMSE {_rmse(np.linalg.norm(v - g, axis=1)):.1f} mm vs truth"
             for k, v in es.items()]
    if np.isfinite(r).any():
        lines.insert(0, f"truth: RMSE {_rmse(np.linalg.norm(g - r, axis=1)):.1f} mm vs reference")
    fig.axes[1].legend(loc="best", fontsize=8)
    half = (len(lines) + 1) // 2  # two lines of figures, so four estimators fit the width
    fig.suptitle(f"{title}  ({tt[-1] - tt[0]:.1f} s)\n" + "; ".join(lines[:half]) + "\n"
                 + "; ".join(lines[half:]), fontsize=9)
    return _save(fig, path)


def error_vs_payload(payload_kg: Sequence[float], rmse_mm: Mapping[str, Sequence[float]],
                     path: Path, title: str,
                     paper: Mapping[str, Sequence[float]] | None = None) -> Path:
    """Tip RMSE against payload per estimator (the paper's Fig. 10).

    Args:
        payload_kg: Payloads [kg] (shown in grams).
        rmse_mm: Per estimator, tip RMSE at each payload [mm].
        path: PNG to write.
        title: Figure title.
        paper: Optional published hardware figures at the same payloads [mm],
            per label (e.g. ``{"Ours (paper)": [...], "Conv (paper)": [...]}``),
            drawn dashed.

    Returns:
        ``path``.

    Raises:
        DataError: No payload, or a series whose length differs from the payloads.
    """
    x = 1e3 * np.asarray(payload_kg, dtype=float).ravel()
    if x.size == 0:
        raise DataError("plots: error_vs_payload got no payload")
    series = [(k, np.asarray(v, dtype=float).ravel(), False) for k, v in rmse_mm.items()]
    series += [(k, np.asarray(v, dtype=float).ravel(), True) for k, v in (paper or {}).items()]
    for k, v, _ in series:
        if v.size != x.size:
            raise DataError(f"plots: series {k!r} has {v.size} values for {x.size} payloads")
    fig = _figure(6.4, 4.4)
    ax = fig.add_subplot()
    order = np.argsort(x)
    n_published = 0
    for i, (k, v, published) in enumerate(series):
        if published:
            ax.plot(x[order], v[order], ls="--", lw=1.2, marker="s^vD"[n_published % 4],
                    mfc="none", color=("0.2", "0.55")[n_published % 2], label=k)
            n_published += 1
        else:
            ax.plot(x[order], v[order], marker="o", lw=1.8, color=estimator_color(k, i),
                    label=k)
    ax.set_xlabel("payload [g]")
    ax.set_ylabel("tip RMSE [mm]")
    ax.set_ylim(bottom=0.0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title)
    return _save(fig, path)


def attitude_per_cycle(t: ArrayLike, ref_rp: ArrayLike, truth_rp: ArrayLike, cycle_s: float,
                       path: Path, title: str) -> Path:
    """Roll and pitch against the command, every cycle overlaid (the paper's Fig. 6).

    Args:
        t: Sample times (N,) [s]; cycle k spans [t0 + k cycle_s, t0 + (k + 1) cycle_s).
        ref_rp: Commanded roll and pitch (N, 2) [rad].
        truth_rp: Actual roll and pitch (N, 2) [rad].
        cycle_s: Cycle period [s].
        path: PNG to write.
        title: Figure title.

    Returns:
        ``path``.

    Raises:
        DataError: Shapes that do not match, no sample, or cycle_s <= 0.
    """
    tt = np.asarray(t, dtype=float).ravel()
    n = tt.size
    if n == 0:
        raise DataError("plots: attitude_per_cycle got no sample")
    if not (math.isfinite(cycle_s) and cycle_s > 0):
        raise DataError(f"plots: cycle_s = {cycle_s!r}; expected a period > 0 s")
    ref = np.degrees(_array("ref_rp", ref_rp, (2,), n))
    act = np.degrees(_array("truth_rp", truth_rp, (2,), n))
    rel = tt - tt[0]
    cycle = np.floor(rel / cycle_s + 1e-9).astype(int)
    tau = rel - cycle * cycle_s
    n_cycles = int(cycle.max()) + 1
    cmap = _cycle_colors(n_cycles)
    fig = _figure(9.0, 6.0)
    axes: list[Axes] = [fig.add_subplot(2, 1, k + 1) for k in range(2)]
    for a, (ax, name) in enumerate(zip(axes, ("roll", "pitch"), strict=True)):
        rms = []
        for c in range(n_cycles):
            m = cycle == c
            ax.plot(tau[m], act[m, a], color=cmap[c], lw=0.9, alpha=0.85)
            rms.append(_rmse(act[m, a] - ref[m, a]))
        m0 = cycle == 0
        ax.plot(tau[m0], ref[m0, a], color="black", ls="--", lw=1.6, label="cmd")
        ax.plot([], [], color=cmap[0], label="actual, cycle 1")
        if n_cycles > 1:
            ax.plot([], [], color=cmap[-1], label=f"actual, cycle {n_cycles}")
        finite = [v for v in rms if math.isfinite(v)]
        span = f"{min(finite):.2f}-{max(finite):.2f}" if finite else "n/a"
        ax.set_ylabel(f"{name} [deg]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
        ax.set_title(f"{name}: per-cycle RMS error {span} deg over {n_cycles} cycles",
                     fontsize=10)
    axes[-1].set_xlabel("time in cycle [s]")
    fig.suptitle(title)
    return _save(fig, path)


def _cycle_colors(n: int) -> list[tuple[float, float, float, float]]:
    from matplotlib import colormaps

    cm = colormaps["viridis"]
    return [cm(0.9 * k / max(1, n - 1)) for k in range(n)]
