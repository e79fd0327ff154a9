"""``tdcr imu-bench``: single-IMU orientation filters on BROAD recordings.

Runs three filters side by side on each BROAD HDF5 file (format in
shared/data/README.md): ``paper`` (the seed paper's Algorithm 1), ``tdcr``
(our :class:`~estimation.imu_ekf.TdcrFilter`) and ``vqf`` (VQF 6D, the
reference), and reports the inclination RMSE over the movement samples and
the cost per sample.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from estimation import quaternion as quat
from estimation.imu_ekf import PaperEkf, TdcrFilter
from hardware.errors import DataError

NAME = "imu-bench"
HELP = "Benchmark the paper's EKF, our filter and VQF on BROAD HDF5 recordings."

Array = NDArray[np.float64]

#: Datasets a BROAD file must hold for this benchmark.
REQUIRED_DATASETS = ("imu_gyr", "imu_acc", "opt_quat", "movement")
#: Filters, in table order.
FILTERS = ("paper", "tdcr", "vqf")
#: Samples per chunk between progress-bar updates.
_CHUNK = 5000


@dataclass(frozen=True)
class Trial:
    """One BROAD recording.

    Attributes:
        name: Trial name (the file stem).
        gyr: Angular rate (N, 3) [rad/s].
        acc: Specific force (N, 3) [m/s^2].
        quat_true: Optical orientation (N, 4), w x y z, IMU to ENU (may be NaN).
        movement: Samples that count for the metrics (N,).
        dt: Sample period [s].
    """

    name: str
    gyr: Array
    acc: Array
    quat_true: Array
    movement: NDArray[np.bool_]
    dt: float


def load_trial(path: Path) -> Trial:
    """Read one BROAD HDF5 file.

    Args:
        path: The file.

    Returns:
        The trial.

    Raises:
        DataError: if the file cannot be read, lacks datasets or the
            ``sampling_rate`` attribute, or has inconsistent shapes.
    """
    import h5py  # local: only this command needs it

    try:
        h = h5py.File(path, "r")
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: cannot open as HDF5 ({exc})") from exc
    with h:
        missing = [k for k in REQUIRED_DATASETS if k not in h]
        if missing:
            raise DataError(
                f"{path}: missing datasets: {', '.join(missing)} "
                f"(a BROAD file needs {', '.join(REQUIRED_DATASETS)})"
            )
        if "sampling_rate" not in h.attrs:
            raise DataError(f"{path}: missing attribute 'sampling_rate' [Hz]")
        rate = float(np.asarray(h.attrs["sampling_rate"]).reshape(-1)[0])
        gyr = np.ascontiguousarray(h["imu_gyr"][()], dtype=float)
        acc = np.ascontiguousarray(h["imu_acc"][()], dtype=float)
        q_true = np.asarray(h["opt_quat"][()], dtype=float)
        movement = np.asarray(h["movement"][()]).astype(bool).reshape(-1)
    n = gyr.shape[0]
    shapes = {"imu_gyr": (gyr.shape, (n, 3)), "imu_acc": (acc.shape, (n, 3)),
              "opt_quat": (q_true.shape, (n, 4)), "movement": (movement.shape, (n,))}  # fmt: skip
    bad = [f"{k} {got} (expected {want})" for k, (got, want) in shapes.items() if got != want]
    if bad:
        raise DataError(f"{path}: inconsistent dataset shapes: {'; '.join(bad)}")
    if not (np.isfinite(rate) and rate > 0.0):
        raise DataError(f"{path}: attribute 'sampling_rate' = {rate!r} Hz; allowed: > 0")
    return Trial(path.stem, gyr, acc, q_true, movement, 1.0 / rate)


def inclination_rmse_deg(q_est: Array, q_true: Array, movement: NDArray[np.bool_]) -> float:
    """Inclination RMSE over movement samples with finite truth and estimate [deg].

    Args:
        q_est: Estimated orientations (N, 4).
        q_true: True orientations (N, 4), NaN where occluded.
        movement: Samples that count (N,).

    Returns:
        The RMSE [deg]; NaN if no sample counts.
    """
    ok = movement & np.isfinite(q_true).all(axis=1) & np.isfinite(q_est).all(axis=1)
    if not ok.any():
        return float("nan")
    err = quat.inclination_error(q_est[ok], q_true[ok])
    return float(np.degrees(np.sqrt(np.mean(err**2))))


def _chunked(update: Callable[[Array, Array], Array], trial: Trial, bar: tqdm) -> Array:
    """Run a batch update over a trial in chunks, advancing the progress bar."""
    n = trial.gyr.shape[0]
    out = np.empty((n, 4))
    for i in range(0, n, _CHUNK):
        j = min(i + _CHUNK, n)
        out[i:j] = update(trial.gyr[i:j], trial.acc[i:j])
        bar.update(j - i)
    return out


def run_filter(name: str, trial: Trial, bar: tqdm) -> tuple[Array, float]:
    """Run one filter over a trial.

    Args:
        name: One of :data:`FILTERS`.
        trial: The recording.
        bar: Progress bar advanced by the number of samples.

    Returns:
        Quaternions (N, 4) and the wall time per sample [us].
    """
    t0 = time.perf_counter()
    if name == "paper":
        ekf = PaperEkf()
        q = _chunked(lambda g, a: ekf.update_batch(g, a, trial.dt), trial, bar)
    elif name == "tdcr":
        ours = TdcrFilter()
        q = _chunked(lambda g, a: ours.update_batch(g, a, trial.dt), trial, bar)
    elif name == "vqf":
        import vqf  # local: the reference is only needed here

        ref = vqf.VQF(trial.dt)
        q = _chunked(lambda g, a: ref.updateBatch(g, a)["quat6D"], trial, bar)
    else:
        raise DataError(f"unknown filter {name!r}; allowed: {', '.join(FILTERS)}")
    us = (time.perf_counter() - t0) / max(trial.gyr.shape[0], 1) * 1e6
    return q, us


def benchmark(paths: Sequence[Path], progress: bool = True) -> dict[str, dict]:
    """Run every filter on every file.

    Args:
        paths: BROAD HDF5 files; trial names are the file stems.
        progress: Show a progress bar on stderr (after 2 s).

    Returns:
        ``{"trials": {NAME: {FILTER: {"inclination_rmse_deg": x,
        "us_per_sample": y}}}, "mean": {FILTER: {...}}}``.

    Raises:
        DataError: if a file is unreadable or incomplete (checked for all
            files before any filter runs).
    """
    trials = [load_trial(Path(p)) for p in paths]
    total = sum(t.gyr.shape[0] for t in trials) * len(FILTERS)
    results: dict[str, dict[str, dict[str, float]]] = {}
    with tqdm(
        total=total, unit="sample", unit_scale=True, file=sys.stderr, delay=2.0,
        disable=not progress, desc=NAME, leave=False,
    ) as bar:  # fmt: skip
        for trial in trials:
            row: dict[str, dict[str, float]] = {}
            for name in FILTERS:
                q, us = run_filter(name, trial, bar)
                row[name] = {
                    "inclination_rmse_deg": inclination_rmse_deg(
                        q, trial.quat_true, trial.movement
                    ),
                    "us_per_sample": us,
                }
            results[trial.name] = row
    mean = {
        name: {
            key: float(np.mean([results[t][name][key] for t in results]))
            for key in ("inclination_rmse_deg", "us_per_sample")
        }
        for name in FILTERS
    }
    return {"trials": results, "mean": mean}


def format_table(report: dict[str, dict]) -> str:
    """The report as a fixed-width text table."""
    names = list(report["trials"]) + ["mean"]
    width = max(len(n) for n in names)
    head = " | ".join(f"{f + ' [deg]':>12}" for f in FILTERS)
    head_us = " | ".join(f"{f + ' [us]':>10}" for f in FILTERS)
    lines = [
        "inclination RMSE [deg] and cost [us per sample]",
        f"{'trial':<{width}} | {head} || {head_us}",
    ]
    lines.append("-" * len(lines[-1]))
    for n in names:
        row = report["mean"] if n == "mean" else report["trials"][n]
        if n == "mean":
            lines.append("-" * len(lines[1]))
        rmse = " | ".join(f"{row[f]['inclination_rmse_deg']:>12.3f}" for f in FILTERS)
        us = " | ".join(f"{row[f]['us_per_sample']:>10.2f}" for f in FILTERS)
        lines.append(f"{n:<{width}} | {rmse} || {us}")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments."""
    parser.add_argument("files", nargs="+", type=Path, metavar="FILE",
                        help="BROAD HDF5 files (trial name = file stem)")  # fmt: skip
    parser.add_argument("--json", type=Path, metavar="PATH", default=None,
                        help="also write the results as JSON to PATH")  # fmt: skip
    parser.add_argument("--no-progress", action="store_true", help="never show a progress bar")


def run(args: argparse.Namespace) -> int:
    """Run the benchmark, print the table, optionally write JSON."""
    report = benchmark(args.files, progress=not args.no_progress)
    print(format_table(report))
    if args.json is not None:
        try:
            args.json.write_text(json.dumps(report, indent=2) + "\n")
        except OSError as exc:
            raise DataError(f"{args.json}: cannot write JSON ({exc})") from exc
        print(f"wrote {args.json}")
    return 0
