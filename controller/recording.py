"""The raw sensor recording of a run, for ``tdcr replay``.

Every IMU sample, every motor encoder reading and every motion-capture tip
pose goes to flat binary files in the run dir, appended chunk by chunk, so a
run of any length keeps constant memory and an interrupted run keeps all it
recorded. ``recording.json`` describes the columns.

Files (float64 rows, little-endian):

- ``imu.f64``: tick, imu, t [s], gyro x y z [rad/s], acc x y z [m/s^2]
- ``motors.f64``: tick, t [s], dropped [-], motor angles... [rad]
- ``truth.f64``: tick, t [s], tip x y z [m], tip quaternion w x y z, then the
  quaternion w x y z of each recorded disk (the end disks: the bends they
  imply score each estimator's shape; NaN when the capture has no disks)
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np
from numpy.typing import NDArray

from hardware.errors import DataError
from hardware.messages import SensorFrame

Array = NDArray[np.float64]
FORMAT_VERSION = 1


class _Chunked:
    """Rows appended into a preallocated chunk, flushed to a file when full."""

    def __init__(self, path: Path, width: int, chunk: int) -> None:
        self.path = path
        self.width = width
        self.buf = np.zeros((chunk, width))
        self.n = 0
        self.rows = 0
        self.fh: BinaryIO | None = path.open("wb")

    def row(self) -> Array:
        if self.n == self.buf.shape[0]:
            self.flush()
        r = self.buf[self.n]
        self.n += 1
        self.rows += 1
        return r

    def flush(self) -> None:
        if self.fh is not None and self.n:
            self.fh.write(self.buf[: self.n].astype("<f8").tobytes())
            self.fh.flush()
        self.n = 0

    def close(self) -> None:
        self.flush()
        if self.fh is not None:
            self.fh.close()
            self.fh = None


class SensorRecorder:
    """Appends sensor frames to the run dir.

    Args:
        run_dir: The run's folder.
        n_imus: IMUs [-].
        n_motors: Motors [-].
        meta: Extra facts for the manifest (rates, calibration time...).
        chunk: Rows held in memory per file before a write [-].
        truth_disks: Indices of the disks whose captured orientation is
            recorded too (the end disks) [-].
    """

    def __init__(self, run_dir: Path, n_imus: int, n_motors: int,
                 meta: dict[str, object] | None = None, chunk: int = 8192,
                 truth_disks: Sequence[int] = ()) -> None:
        self.run_dir = run_dir
        self.n_imus = n_imus
        self.n_motors = n_motors
        self.meta = dict(meta or {})
        self.truth_disks = tuple(int(j) for j in truth_disks)
        self.imu = _Chunked(run_dir / "imu.f64", 9, chunk)
        self.motors = _Chunked(run_dir / "motors.f64", 3 + n_motors, chunk)
        self.truth = _Chunked(run_dir / "truth.f64", 9 + 4 * len(self.truth_disks),
                              max(256, chunk // 4))
        self.closed = False
        self._write_manifest(complete=False)

    def frame(self, tick: int, frame: SensorFrame) -> None:
        """Record one sensor frame read at ``tick``."""
        for s in frame.imu:
            r = self.imu.row()
            r[0] = tick
            r[1] = s.imu
            r[2] = s.t
            r[3:6] = s.gyro
            r[6:9] = s.acc
        m = self.motors.row()
        m[0] = tick
        m[1] = frame.t
        m[2] = frame.dropped
        m[3:] = frame.motor_angles
        for gt in frame.truth:
            r = self.truth.row()
            r[0] = tick
            r[1] = gt.t
            r[2:5] = gt.tip.position
            r[5:9] = gt.tip.quat
            nd = len(gt.disks)
            for i, j in enumerate(self.truth_disks):
                r[9 + 4 * i : 13 + 4 * i] = gt.disks[j].quat if j < nd else math.nan

    def _write_manifest(self, complete: bool) -> None:
        doc = {
            "format": FORMAT_VERSION,
            "complete": complete,
            "n_imus": self.n_imus,
            "n_motors": self.n_motors,
            "files": {
                "imu.f64": ["tick", "imu", "t", "gx", "gy", "gz", "ax", "ay", "az"],
                "motors.f64": ["tick", "t", "dropped"] + [f"m{i}" for i in range(self.n_motors)],
                "truth.f64": ["tick", "t", "x", "y", "z", "qw", "qx", "qy", "qz"]
                + [f"d{j}{c}" for j in self.truth_disks for c in ("qw", "qx", "qy", "qz")],
            },
            "truth_disks": list(self.truth_disks),
            "rows": {"imu.f64": self.imu.rows, "motors.f64": self.motors.rows,
                     "truth.f64": self.truth.rows},
            "meta": self.meta,
        }
        (self.run_dir / "recording.json").write_text(json.dumps(doc, indent=2) + "\n")

    def close(self) -> None:
        """Flush everything and finalise the manifest. Safe to call twice."""
        if self.closed:
            return
        for f in (self.imu, self.motors, self.truth):
            f.close()
        self._write_manifest(complete=True)
        self.closed = True


@dataclass(frozen=True)
class Recording:
    """A loaded sensor recording.

    Attributes:
        imu: (K, 9) rows of imu.f64.
        motors: (T, 3 + m) rows of motors.f64.
        truth: (G, 9 + 4 d) rows of truth.f64.
        meta: The manifest's meta block.
        truth_disks: Disks whose orientations follow the tip in ``truth`` [-].
        n_imus: IMUs [-].
        n_motors: Motors [-].
    """

    imu: Array
    motors: Array
    truth: Array
    meta: dict[str, object]
    n_imus: int
    n_motors: int
    truth_disks: tuple[int, ...] = ()


def load_recording(run_dir: Path) -> Recording:
    """Load the sensor recording of a run dir.

    Raises:
        DataError: If the manifest or a file is missing or malformed.
    """
    man = run_dir / "recording.json"
    if not man.exists():
        raise DataError(f"{run_dir}: no recording.json; is this a tdcr run dir?")
    doc = json.loads(man.read_text())
    if doc.get("format") != FORMAT_VERSION:
        raise DataError(f"{man}: recording format {doc.get('format')!r}; expected {FORMAT_VERSION}")
    out = {}
    for name, cols in doc["files"].items():
        p = run_dir / name
        if not p.exists():
            raise DataError(f"{run_dir}: recording file {name} is missing")
        a = np.fromfile(p, dtype="<f8")
        w = len(cols)
        a = a[: (a.size // w) * w]  # a torn last row (killed run) is dropped
        out[name] = a.reshape(-1, w)
    return Recording(out["imu.f64"], out["motors.f64"], out["truth.f64"], doc.get("meta", {}),
                     int(doc["n_imus"]), int(doc["n_motors"]),
                     tuple(int(j) for j in doc.get("truth_disks", ())))
