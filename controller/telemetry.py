"""Rerun telemetry of a run: the ``.rrd`` in the run directory, optionally live.

This is the only module of tdcr that imports rerun. The entity tree is stable
and documented in ``docs/telemetry.md``; :data:`ENTITY_TREE` lists it in code.

Cost model (rerun-sdk 0.41, measured in ``bench/telemetry_cost.py``): one
``rr.log`` costs tens of microseconds, and so does every chunk sent (about
35 us plus a few tens of nanoseconds per row), so nothing is logged per tick
and chunks are few. Scalars go into Python lists (an append costs tens of
nanoseconds, a numpy item assignment hundreds) that become arrays once per
send; shapes go into preallocated numpy buffers. Every ``batch_ticks`` ticks
the motors and the timing are sent once each with ``send_columns``; everything
else (raw IMU, errors, attitude, shapes and tips, the command) about every
``slow_s`` seconds (:data:`FILE_CADENCE_S`, or :data:`LIVE_CADENCE_S` with a
viewer). Shapes are computed at no more than ``shape_hz`` by one compiled
CasADi function per estimator. Arrow arrays are built directly from fresh
arrays, so the buffers are reused at once.

Memory: the buffers are bounded (one slow period of data). A file sink that
writes the ``.rrd`` footer (the manifest ``rerun rrd verify`` needs) keeps an
index entry of about 2.5 kB per chunk until the file is closed: about 18 MB per
1000 s of run at the file cadence. So the run writes the file without the
footer (``FileSink(write_footer=False)``: constant memory) and :meth:`Telemetry.close`
adds it afterwards with ``rerun rrd migrate`` in a child process (a few seconds
for the ~0.8 GB of an 1800 s run). Until then, or if that fails, the viewer
still opens the file; ``rerun rrd verify`` refuses it.

Timeline ``time`` is the reference time [s] given by the control loop (negative
during calibration and settling). Values are SI unless the entity name says
otherwise (``_mm``, ``_deg``).

Listening and connecting: ``spawn`` starts a viewer bound to 127.0.0.1 only
(the viewer's own default binds 0.0.0.0, so it is started here with
``--bind 127.0.0.1``); ``connect`` accepts loopback URLs only (use an SSH
tunnel to watch from another machine).
"""

from __future__ import annotations

import math
import os
import re
import shutil
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple
from urllib.parse import urlsplit

import casadi as ca
import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

# rerun warns about every FileSink without a footer; close() adds it (set before the import)
os.environ.setdefault("RUST_LOG", "warn,re_log_encoding::rrd::file_sink=error")
import rerun as rr  # noqa: E402
import rerun.blueprint as rrb  # noqa: E402

from estimation.compiled import FastFunction
from estimation.imu_ekf import native
from estimation.kinematics import Kinematics, section_transform
from hardware.errors import ConfigError, DataError, LinkError
from hardware.messages import GroundTruth, ImuSample

Array = NDArray[np.float64]

TIMELINE = "time"
DEFAULT_PORT = 9876
DEFAULT_URL = f"rerun+http://127.0.0.1:{DEFAULT_PORT}/proxy"
LOOPBACK = ("127.0.0.1", "localhost", "::1")
RESERVED = ("truth", "reference")
BACKBONE_POINTS_PER_SECTION = 10
TRAIL_S = 2.0  # trail length behind each tip [s]
TRAIL_HZ = 15.0  # largest rate of trail points [Hz]
_EPS_T = 1e-9  # slack on the shape period against float rounding [s]
# Send cadence [s]: (batch: motors and timing, slow: everything else, a whole number of
# batches). Every chunk sent costs tens of microseconds, so a file-only run sends few,
# large chunks (about 7 a second); a live viewer gets fresher data.
FILE_CADENCE_S = (0.5, 8.0)
LIVE_CADENCE_S = (0.1, 0.4)
FOOTER_TIMEOUT_S = 600.0  # longest wait for `rerun rrd migrate` to add the footer [s]
_RAD2DEG = 180.0 / math.pi

#: The entity tree: (path, what is logged there, unit, rate). ``<est>`` is an
#: estimator name, ``<src>`` an estimator or ``truth``, ``<i>`` an IMU index and
#: ``<j>`` a motor index. Rates: ``tick`` (every control tick), ``mocap`` (every
#: ground-truth sample), ``shape`` (at most shape_hz), ``sample`` (every IMU
#: sample), ``change`` (when the value changes), ``static`` (once).
ENTITY_TREE: tuple[tuple[str, str, str, str], ...] = (
    ("world", "ViewCoordinates, right-handed, z up (against gravity)", "-", "static"),
    ("world/robot", "Transform3D, robot base frame -> world (from the mounting)", "-", "static"),
    ("world/robot/base", "Boxes3D, the base plate", "m", "static"),
    ("world/robot/<src>", "LineStrips3D [backbone, tip trail], Boxes3D disks, Points3D tip",
     "m", "shape"),
    ("world/robot/reference", "LineStrips3D [tip trail], Points3D tip", "m", "shape"),
    ("errors/tip_mm/<est>", "Scalars, |tip(est) - tip(truth)|, truth interpolated", "mm",
     "shape"),
    ("errors/tracking_mm", "Scalars, |tip(truth) - reference|", "mm", "mocap"),
    ("attitude/roll_deg/reference", "Scalars, commanded tip roll", "deg", "shape"),
    ("attitude/roll_deg/truth", "Scalars, actual tip roll", "deg", "mocap"),
    ("attitude/roll_deg/estimates", "Scalars, one series per estimator", "deg", "shape"),
    ("attitude/pitch_deg/reference", "Scalars, commanded tip pitch", "deg", "shape"),
    ("attitude/pitch_deg/truth", "Scalars, actual tip pitch", "deg", "mocap"),
    ("attitude/pitch_deg/estimates", "Scalars, one series per estimator", "deg", "shape"),
    ("control/q_cmd", "Scalars, series u1x, u1y, u2x, ...", "rad", "shape"),
    ("motors", "Scalars, series m<j> command (thick), m<j> measured (thin, same colour)",
     "rad", "tick"),
    ("imu/<i>/gyro", "Scalars, series x, y, z (IMU frame)", "rad/s", "sample"),
    ("imu/<i>/acc", "Scalars, series x, y, z (IMU frame, gravity included)", "m/s^2", "sample"),
    ("health/qp_status", "Scalars, IK solver status code, as steps", "-", "change"),
    ("health/time_s", "Scalars, series qp_solve (IK solve), tick (controller)", "s", "tick"),
)

_PALETTE = (
    (230, 120, 20),  # orange
    (40, 110, 220),  # blue
    (30, 170, 80),  # green
    (170, 60, 200),  # purple
    (200, 40, 60),  # crimson
)
_MOTOR_PALETTE = (
    (230, 60, 60), (240, 150, 30), (200, 200, 40), (60, 180, 80), (50, 140, 230), (160, 80, 220),
)
_TRUTH_COLOR = (235, 235, 235)
_REF_COLOR = (230, 30, 30)


# Arrow plumbing -------------------------------------------------------------------
_F64 = pa.float64()
_F32 = pa.float32()
_NS = pa.duration("ns")


class _Descr(NamedTuple):
    """A rerun component descriptor, the arrow type of one instance, and of a row."""

    descriptor: Any
    item_type: pa.DataType
    row_type: pa.DataType


def _describe(cols: Iterable[Any], component: str) -> _Descr:
    for c in cols:
        d = c.component_descriptor()
        if d.component == component:
            t = c.as_arrow_array().type
            return _Descr(d, t.value_type, t)
    raise LookupError(component)  # only if rerun renamed a component


def _components() -> dict[str, _Descr]:
    """Descriptors and arrow types taken from rerun itself, so they follow the SDK."""
    z3 = np.zeros((1, 3))
    boxes = list(rr.Boxes3D.columns(centers=z3, quaternions=np.array([[0.0, 0.0, 0.0, 1.0]])))
    return {
        "scalars": _describe(rr.Scalars.columns(scalars=[0.0]), "Scalars:scalars"),
        "backbone": _describe(rr.LineStrips3D.columns(strips=[z3]), "LineStrips3D:strips"),
        "points": _describe(rr.Points3D.columns(positions=z3), "Points3D:positions"),
        "centers": _describe(boxes, "Boxes3D:centers"),
        "quaternions": _describe(boxes, "Boxes3D:quaternions"),
    }


_OFFSETS: dict[int, tuple[int, pa.Buffer]] = {}


def _offsets(step: int, n: int) -> pa.Buffer:
    """Arrow offsets 0, step, 2 step, ... (at least n + 1 of them), cached (read-only)."""
    hit = _OFFSETS.get(step)
    if hit is None or hit[0] < n + 1:
        a = np.arange(0, step * max(2 * n + 1, 1025), step, dtype=np.int32)
        a.flags.writeable = False
        hit = (len(a), pa.py_buffer(a))
        _OFFSETS[step] = hit
    return hit[1]


class _Column(rr.ComponentColumn):
    """A component column already in arrow form (one list of instances per row).

    Built straight from numpy buffers: rerun's own converters cost tens of
    microseconds per column, which is most of a batch otherwise.
    """

    def __init__(self, d: _Descr, rows: int, per_row: int, values: pa.Array) -> None:
        # Deliberately not calling super().__init__: the arrow array is final.
        self.descriptor = d.descriptor
        self._array = pa.Array.from_buffers(d.row_type, rows, [None, _offsets(per_row, rows)],
                                            children=[values])

    def as_arrow_array(self) -> pa.Array:
        return self._array


def _scalars(d: _Descr, values: Array) -> _Column:
    """Rows of k scalars (n, k), a fresh float64 array (kept alive by arrow)."""
    n, k = values.shape
    v = np.ascontiguousarray(values)  # fancy indexing may hand back Fortran order
    return _Column(d, n, k, pa.Array.from_buffers(_F64, n * k, [None, pa.py_buffer(v)]))


def _vectors(item_type: pa.DataType, values: NDArray[Any]) -> pa.Array:
    """Fixed-size vectors (..., w) as one arrow array of float32 vectors (a copy)."""
    v = values.astype(np.float32, order="C")  # always a fresh array: arrow keeps it
    flat = pa.Array.from_buffers(_F32, v.size, [None, pa.py_buffer(v)])
    return pa.Array.from_buffers(item_type, v.size // v.shape[-1], [None], children=[flat])


def _instances(d: _Descr, values: NDArray[Any]) -> _Column:
    """(n, N, w): n rows of N vectors each (points, box centres, quaternions)."""
    return _Column(d, values.shape[0], values.shape[1], _vectors(d.item_type, values))


def _strips(d: _Descr, points: NDArray[Any], point_offsets: NDArray[np.int32],
            per_row: int) -> _Column:
    """``per_row`` line strips per row; strip s is points[point_offsets[s]:point_offsets[s + 1]]."""
    vec = _vectors(d.item_type.value_type, points)
    n = len(point_offsets) - 1
    strips = pa.Array.from_buffers(d.item_type, n, [None, pa.py_buffer(point_offsets)],
                                   children=[vec])
    return _Column(d, n // per_row, per_row, strips)


class _Times:
    """A duration index column (``rr.TimeColumnLike``) from seconds."""

    __slots__ = ("array", "name")

    def __init__(self, name: str, seconds: Array) -> None:
        self.name = name
        ns = np.rint(seconds * 1e9).astype(np.int64)
        self.array = pa.Array.from_buffers(_NS, len(ns), [None, pa.py_buffer(ns)])

    def timeline_name(self) -> str:
        return self.name

    def as_arrow_array(self) -> pa.Array:
        return self.array


# Buffers --------------------------------------------------------------------------
class _ScalarEntity(NamedTuple):
    path: str
    cols: NDArray[np.intp]
    scale: float


class _ScalarGroup:
    """Rows of scalars sharing one time column, sent entity by entity.

    Rows go into two Python lists (times, and the values of every row end to
    end): an append costs tens of nanoseconds where a numpy item assignment
    costs hundreds, and the lists become arrays once per send. A group is sent
    by its schedule, or early when it holds ``capacity`` rows.
    """

    __slots__ = ("capacity", "entities", "t", "v", "width")

    def __init__(self, capacity: int, width: int, entities: Sequence[_ScalarEntity]) -> None:
        self.capacity = capacity
        self.width = width
        self.t: list[float] = []
        self.v: list[float] = []
        self.entities = tuple(entities)

    @property
    def n(self) -> int:
        """Rows held [-]."""
        return len(self.t)

    def flush(self, tel: Telemetry) -> None:
        n = len(self.t)
        if n == 0:
            return
        # fromiter: about a third faster than np.array on a list of floats.
        times = np.fromiter(self.t, dtype=np.float64, count=n)
        block = np.fromiter(self.v, dtype=np.float64, count=len(self.v)).reshape(n, self.width)
        self.t.clear()
        self.v.clear()
        indexes = [_Times(TIMELINE, times)]
        d = tel._c["scalars"]
        for e in self.entities:
            vals = block[:, e.cols]  # fancy indexing: a fresh copy
            if e.scale != 1.0:
                vals *= e.scale
            tel._send(e.path, indexes, [_scalars(d, vals)])


class _Trail:
    """The last positions of one tip, oldest first, in a ring."""

    def __init__(self, length: int, every: int) -> None:
        self.ring = np.zeros((length, 3))
        self.count = 0
        self.head = 0
        self.every = every
        self.calls = 0

    def push(self, p: Array) -> None:
        """Offer a position; one in ``every`` is kept."""
        self.calls += 1
        if (self.calls - 1) % self.every:
            return
        self.ring[self.head] = p
        self.head = (self.head + 1) % len(self.ring)
        self.count = min(self.count + 1, len(self.ring))

    def copy_into(self, out: Array, tip: Array) -> int:
        """Write the trail, oldest first, then ``tip`` into ``out``; return the length."""
        c, h, ln = self.count, self.head, len(self.ring)
        if c < ln:
            out[:c] = self.ring[:c]
        else:
            out[: ln - h] = self.ring[h:]
            out[ln - h : ln] = self.ring[:h]
        out[c] = tip
        return c + 1


class _ShapeGroup:
    """Shape frames of one source (an estimator, the truth, or the reference)."""

    def __init__(self, name: str, capacity: int, n_backbone: int, n_disks: int,
                 trail: tuple[int, int]) -> None:
        self.name = name
        self.capacity = capacity
        self.t = np.zeros(capacity)
        self.backbone = np.zeros((capacity, n_backbone, 3))
        self.centers = np.zeros((capacity, n_disks, 3))
        self.quats = np.zeros((capacity, n_disks, 4))
        self.tip = np.zeros((capacity, 3))
        self.trail = np.zeros((capacity, trail[0] + 1, 3))
        self.trail_n = np.zeros(capacity, dtype=np.int32)
        self.ring = _Trail(*trail)
        self.n = 0

    def add(self, t: float, tip: Array) -> int:
        """Start a frame at ``t`` with the tip (and its trail); return its row."""
        i = self.n
        self.t[i] = t
        self.tip[i] = tip
        self.ring.push(tip)
        self.trail_n[i] = self.ring.copy_into(self.trail[i], tip)
        self.n = i + 1
        return i

    def flush(self, tel: Telemetry) -> None:
        n = self.n
        if n == 0:
            return
        self.n = 0
        c = tel._c
        lens = self.trail_n[:n]
        k = self.backbone.shape[1]
        if k:  # per row two strips: the backbone, then the tip's trail
            parts = []
            for r in range(n):
                parts += [self.backbone[r], self.trail[r, : lens[r]]]
            strip_len = np.empty(2 * n, dtype=np.int32)
            strip_len[0::2] = k
            strip_len[1::2] = lens
        else:
            parts = [self.trail[r, : lens[r]] for r in range(n)]
            strip_len = lens
        offs = np.zeros(len(strip_len) + 1, dtype=np.int32)
        np.cumsum(strip_len, out=offs[1:])
        cols = [_strips(c["backbone"], np.concatenate(parts), offs, 2 if k else 1),
                _instances(c["points"], self.tip[:n, None, :])]
        if self.centers.shape[1]:
            cols += [_instances(c["centers"], self.centers[:n]),
                     _instances(c["quaternions"], self.quats[:n])]
        tel._send(f"world/robot/{self.name}", [_Times(TIMELINE, self.t[:n])], cols)


# Compiled shape of the PCC model ------------------------------------------------------
def _qmul(a: ca.SX, b: ca.SX) -> ca.SX:
    """Hamilton product of (w, x, y, z) quaternions."""
    return ca.vertcat(
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    )


def _arc_quat(u: ca.SX) -> ca.SX:
    """Quaternion (w, x, y, z) of exp([w]x), w = (-u_y, u_x, 0), theta = |u|."""
    t2 = u[0] ** 2 + u[1] ** 2
    small = 1e-6
    t = ca.sqrt(ca.fmax(t2, small))
    cw = ca.if_else(t2 < small, 1.0 - t2 / 8.0 + t2**2 / 384.0, ca.cos(t / 2.0))
    sv = ca.if_else(t2 < small, 0.5 - t2 / 48.0 + t2**2 / 3840.0, ca.sin(t / 2.0) / t)
    return ca.vertcat(cw, -sv * u[1], sv * u[0], 0.0)


def shape_function(kin: Kinematics, per_section: int = BACKBONE_POINTS_PER_SECTION) -> ca.Function:
    """Everything drawn for one configuration, as one CasADi function.

    Args:
        kin: Kinematics of the robot.
        per_section: Backbone points per section (the base point is added) [-].

    Returns:
        q -> (B 3xK backbone points [m], C 3xN disk centres [m], Q 4xN disk
        quaternions (x, y, z, w), p 3 tip position [m], rp 2 tip roll/pitch [rad]),
        with the same maths and conventions as :class:`Kinematics`.
    """
    desc = kin.desc
    q = ca.SX.sym("q", kin.n_q)
    rot = ca.SX.eye(3)
    quat = ca.SX.zeros(4)
    quat[0] = 1.0
    pos = ca.SX.zeros(3)
    backbone = [pos]
    centers: list[ca.SX] = []
    quats: list[ca.SX] = []
    for i, sec in enumerate(desc.sections):
        u = q[2 * i : 2 * i + 2]
        for j in range(1, per_section + 1):
            f = j / per_section
            _, p_f = section_transform(f * u, f * sec.length)
            backbone.append(pos + rot @ p_f)
        for f in sec.disk_fractions:
            _, p_f = section_transform(f * u, f * sec.length)
            centers.append(pos + rot @ p_f)
            qd = _qmul(quat, _arc_quat(f * u))
            quats.append(ca.vertcat(qd[1], qd[2], qd[3], qd[0]))
        r_e, p_e = section_transform(u, sec.length)
        pos = pos + rot @ p_e
        rot = rot @ r_e
        quat = _qmul(quat, _arc_quat(u))
    tip = pos + rot @ ca.vertcat(0, 0, desc.tool_offset)
    roll = ca.atan2(rot[2, 1], rot[2, 2])
    pitch = ca.asin(ca.fmin(ca.fmax(-rot[2, 0], -1.0), 1.0))
    return ca.Function(
        "shape", [q],
        [ca.horzcat(*backbone), ca.horzcat(*centers), ca.horzcat(*quats), tip,
         ca.vertcat(roll, pitch)],
        ["q"], ["B", "C", "Q", "p", "rp"], {"cse": True},
    )


# Viewer links ---------------------------------------------------------------------------
def loopback_url(connect: str) -> str:
    """The gRPC URL for ``--connect``, refusing anything but loopback.

    Args:
        connect: ``""`` or ``"default"`` (the default viewer), a port number,
            or a URL ``rerun+http://127.0.0.1:PORT/proxy`` (localhost and ::1
            also accepted).

    Returns:
        The URL to stream to.

    Raises:
        ConfigError: For a malformed URL or a host that is not loopback.
    """
    s = connect.strip()
    if s in ("", "default"):
        return DEFAULT_URL
    if s.isdigit():
        port = int(s)
        if not 0 < port < 65536:
            raise ConfigError("telemetry", "connect", connect, "a port in 1..65535")
        return f"rerun+http://127.0.0.1:{port}/proxy"
    allowed = "rerun+http://127.0.0.1:PORT/proxy (loopback only: 127.0.0.1, localhost, ::1)"
    parts = urlsplit(s)
    try:
        port_ok = parts.port is not None
    except ValueError:
        port_ok = False
    if (parts.scheme not in ("rerun", "rerun+http", "rerun+https") or parts.hostname not in
            LOOPBACK or not port_ok or parts.path != "/proxy"):
        raise ConfigError("telemetry", "connect", connect, allowed)
    return s


def _port_open(port: int, host: str = "127.0.0.1") -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.2):
            return True
    except OSError:
        return False


def viewer_command(port: int = DEFAULT_PORT) -> list[str]:
    """The command line that starts a viewer listening on 127.0.0.1:``port`` only."""
    return [_viewer_executable(), "--bind", "127.0.0.1", "--port", str(port),
            "--expect-data-soon"]


def _viewer_executable() -> str:
    path = os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])
    exe = shutil.which("rerun", path=path)
    if exe is None:
        raise ConfigError("telemetry", "spawn", True,
                          "a 'rerun' viewer executable next to python or on PATH "
                          "(it ships with rerun-sdk)")
    return exe


def spawn_viewer(port: int = DEFAULT_PORT, timeout_s: float = 15.0) -> str:
    """Start a rerun viewer listening on 127.0.0.1 only, unless one already is.

    ``rr.spawn`` starts the viewer with its default bind address (0.0.0.0);
    this passes ``--bind 127.0.0.1`` instead.

    Args:
        port: TCP port [-].
        timeout_s: How long to wait for the viewer to listen [s].

    Returns:
        The viewer's gRPC URL.

    Raises:
        ConfigError: No viewer executable.
        LinkError: The viewer did not start listening in time.
    """
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    if _port_open(port):
        return url  # a viewer is already running there (rr.spawn does the same)
    env = dict(os.environ, RERUN_APP_ONLY="true")
    proc = subprocess.Popen(
        viewer_command(port), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL, env=env, start_new_session=True)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if _port_open(port):
            return url
        if proc.poll() is not None:
            raise LinkError(f"telemetry: the rerun viewer exited with code {proc.returncode} "
                            f"before listening on 127.0.0.1:{port} (is there a display?)")
        time.sleep(0.05)
    raise LinkError(f"telemetry: the rerun viewer did not listen on 127.0.0.1:{port} "
                    f"within {timeout_s} s")


# The blueprint ----------------------------------------------------------------------------
def default_blueprint(estimators: Sequence[str], n_imus: int) -> rrb.Blueprint:
    """The default layout: the 3-D view beside the error and attitude plots.

    Args:
        estimators: Estimator names [-].
        n_imus: IMUs [-].

    Returns:
        The blueprint (sent with every recording; "reset blueprint" restores it).
    """
    del estimators  # every estimator sits under the same origins
    details = rrb.Tabs(
        rrb.TimeSeriesView(origin="motors", name="motors: command (thick) vs measured [rad]"),
        rrb.TimeSeriesView(origin="/", name="raw gyro [rad/s]",
                           contents=[f"imu/{i}/gyro" for i in range(n_imus)]),
        rrb.TimeSeriesView(origin="/", name="raw acc [m/s^2]",
                           contents=[f"imu/{i}/acc" for i in range(n_imus)]),
        rrb.TimeSeriesView(origin="control", name="q command [rad]"),
        rrb.Vertical(
            rrb.TimeSeriesView(origin="health/time_s", name="QP solve and tick time [s]"),
            rrb.TimeSeriesView(origin="health/qp_status", name="QP status"),
            name="health",
        ),
        name="details",
    )
    plots = rrb.Vertical(
        rrb.TimeSeriesView(origin="errors/tip_mm", name="tip error per estimator [mm]"),
        rrb.TimeSeriesView(origin="errors/tracking_mm", name="tracking error, truth [mm]"),
        rrb.TimeSeriesView(origin="attitude/roll_deg", name="roll [deg]"),
        rrb.TimeSeriesView(origin="attitude/pitch_deg", name="pitch [deg]"),
        details,
        row_shares=[3, 2, 2, 2, 3],
    )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="robot (base frame, m)"),
            plots,
            column_shares=[3, 2],
        ),
        collapse_panels=False,
    )


def _rotation_to_up(g: tuple[float, float, float]) -> tuple[list[float], float]:
    """Axis and angle [rad] turning the base frame so -gravity is world +z."""
    up = -np.asarray(g, float) / np.linalg.norm(g)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(up, z)
    s = float(np.linalg.norm(axis))
    c = float(up @ z)
    if s < 1e-12:
        return [1.0, 0.0, 0.0], (0.0 if c > 0 else math.pi)
    return list(axis / s), math.atan2(s, c)


def add_footer(path: Path, timeout_s: float = FOOTER_TIMEOUT_S) -> str:
    """Give an ``.rrd`` written without a footer its footer, in place.

    ``rerun rrd migrate`` rewrites the file with its manifest (footer) in a
    child process, keeping the old one as ``<stem>.backup.rrd``, which is
    removed once the new file is in place. Data are unchanged (``rerun rrd
    compare`` finds both equal).

    Args:
        path: The ``.rrd`` file.
        timeout_s: Longest wait [s].

    Returns:
        "" on success, else why not (the file is then left as it was: the
        viewer opens it, ``rerun rrd verify`` refuses it).
    """
    try:
        exe = _viewer_executable()
    except ConfigError as exc:
        return str(exc)
    backup = path.with_name(f"{path.stem}.backup{path.suffix}")
    why = "interrupted"
    try:
        res = subprocess.run([exe, "rrd", "migrate", str(path)], stdin=subprocess.DEVNULL,
                             capture_output=True, text=True, timeout=timeout_s)
        if res.returncode == 0:
            why = ""
        else:
            tail = (res.stderr or res.stdout).strip().splitlines()[-1:] or ["no output"]
            why = f"rerun rrd migrate {path} exited with {res.returncode}: {tail[0]}"
    except (OSError, subprocess.TimeoutExpired) as exc:
        why = f"rerun rrd migrate {path}: {exc}"
    finally:
        if backup.exists():
            if why:  # keep the recording as it was written, not a half-migrated one
                backup.replace(path)
            else:
                backup.unlink()
    return why


# Telemetry -----------------------------------------------------------------------------------
class Telemetry:
    """Everything a run shows in the rerun viewer, written to ``run_dir/recording.rrd``.

    Two cadences keep the number of rerun chunks low (each costs tens of
    microseconds whatever its size): the motors and the timing are sent
    every ``batch_ticks`` ticks; everything else (raw IMU, errors, attitude,
    shapes and tips, the command) every ``slow_batches`` batches (about
    ``slow_s``), an even share of it with each batch. The defaults are
    :data:`FILE_CADENCE_S` for a file-only run and :data:`LIVE_CADENCE_S` with
    a viewer. :meth:`close` and :meth:`flush` send everything.

    The file is written without its footer, which would keep an index entry
    per chunk in memory for the whole run; :meth:`close` adds the footer with
    ``rerun rrd migrate`` (:attr:`footer_error` says why if it could not).

    Args:
        run_dir: The run directory (created if missing).
        kin: Kinematics of the robot.
        estimators: Estimator names, in display order (entity-path safe).
        rate_hz: Control rate, to size the buffers [Hz].
        shape_hz: Largest rate of the 3-D shapes [Hz].
        batch_ticks: Ticks per batch of the motors and timing entities [-]
            (None: the cadence's batch period at ``rate_hz``).
        slow_s: Period of the other entities [s] (None: the cadence's).
        spawn: Start a viewer on 127.0.0.1 and stream to it.
        connect: Stream to a running viewer (loopback URL or port, see
            :func:`loopback_url`), or None.
        name: Application id of the recording.

    Attributes:
        path: The ``.rrd`` file.
        footer_error: Why the footer could not be added at close ("" if it was,
            or before close).
        cost_s: Wall time spent inside :meth:`tick` and :meth:`truth` [s].
        ticks: Ticks logged [-].
        truths: Ground-truth samples logged [-].
        sends: ``send_columns`` calls made [-].
        shape_frames: Estimated-shape frames logged [-].
        truth_rejected: Ground-truth samples whose disk count did not match [-].
        imu_rejected: IMU samples with an index outside the robot's IMUs [-].
        url: Where it streams live, or None.
        link_error: Why the live stream could not be drained at close ("" if it was).
        shape_native: Whether the shape function runs as compiled C.
        slow_batches: Batches between two sends of a slow entity [-].
    """

    def __init__(self, run_dir: Path, kin: Kinematics, estimators: Sequence[str],
                 rate_hz: float = 1000.0, shape_hz: float = 50.0, batch_ticks: int | None = None,
                 spawn: bool = False, connect: str | None = None, name: str = "tdcr",
                 slow_s: float | None = None) -> None:
        for key, v in (("rate_hz", rate_hz), ("shape_hz", shape_hz)):
            if not (math.isfinite(v) and v > 0.0):
                raise ConfigError("telemetry", key, v, "a finite rate > 0 Hz")
        cadence = LIVE_CADENCE_S if (spawn or connect is not None) else FILE_CADENCE_S
        if batch_ticks is None:
            batch_ticks = max(1, round(cadence[0] * rate_hz))
        if slow_s is None:
            slow_s = cadence[1]
        if not (math.isfinite(slow_s) and slow_s > 0.0):
            raise ConfigError("telemetry", "slow_s", slow_s, "a finite period > 0 s")
        if not isinstance(batch_ticks, int) or batch_ticks < 1:
            raise ConfigError("telemetry", "batch_ticks", batch_ticks, "an integer >= 1")
        names = tuple(estimators)
        for e in names:
            if not re.fullmatch(r"[A-Za-z0-9_]+", e) or e in RESERVED:
                raise ConfigError("telemetry", "estimators", e,
                                  f"names of letters, digits, '_', not {RESERVED}")
        if len(set(names)) != len(names):
            raise ConfigError("telemetry", "estimators", names, "distinct names")
        if spawn and connect is not None:
            raise ConfigError("telemetry", "spawn/connect", (spawn, connect), "one of the two")
        self.kin = kin
        desc = kin.desc
        self.estimators = names
        self.rate_hz = float(rate_hz)
        self.shape_hz = float(shape_hz)
        self.batch_ticks = batch_ticks
        self.slow_batches = max(1, round(slow_s * self.rate_hz / batch_ticks))
        self.n_q = kin.n_q
        self.n_motors = desc.n_motors
        self.n_imus = desc.n_imus
        self.n_disks = len(kin.disks)
        self.cost_s = 0.0
        self.ticks = 0
        self.truths = 0
        self.sends = 0
        self.shape_frames = 0
        self.truth_rejected = 0
        self.imu_rejected = 0
        self._closed = False
        self._c = _components()
        self._shape_dt = 1.0 / self.shape_hz
        self._last_shape_t = -math.inf
        self._last_truth_shape_t = -math.inf

        url = None
        if spawn:
            url = spawn_viewer()
        elif connect is not None:
            url = loopback_url(connect)
            parts = urlsplit(url)
            host, port = parts.hostname or "127.0.0.1", parts.port or DEFAULT_PORT
            if not _port_open(port, host):
                raise LinkError(f"telemetry: no rerun viewer listens at {url}; start one with "
                                f"'rerun --bind 127.0.0.1 --port {port}' or use --spawn")
        self.url = url
        self.link_error = ""
        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        self.path = run_dir / "recording.rrd"
        self.footer_error = ""
        self.stream = rr.RecordingStream(name, recording_id=uuid.uuid4(),
                                         make_default=False, make_thread_default=False)
        # No footer while running: its index would grow by a few kB per chunk (close adds it).
        sinks: list[Any] = [rr.FileSink(str(self.path), write_footer=False)]
        if url is not None:
            sinks.append(rr.GrpcSink(url))
        self.stream.set_sinks(*sinks)
        self.stream.send_recording_name(run_dir.name)
        self.blueprint = default_blueprint(names, self.n_imus)
        self.stream.send_blueprint(self.blueprint, make_active=True, make_default=True)

        self._build_buffers()
        self._log_static()
        # Compiled C when a compiler is there (about 3x faster), else CasADi's VM.
        shape_fn, self.shape_native = native(shape_function(kin))
        self._shape = FastFunction(shape_fn)
        k = 1 + BACKBONE_POINTS_PER_SECTION * desc.n_sections
        self._shape_views = (
            self._shape.out(0, (3, k)).T, self._shape.out(1, (3, self.n_disks)).T,
            self._shape.out(2, (4, self.n_disks)).T, self._shape.res[3], self._shape.res[4])
        # The last two truth tips (t [s], x, y, z [m]), to interpolate to a frame's time.
        self._gt_last: tuple[float, float, float, float] | None = None
        self._gt_prev: tuple[float, float, float, float] | None = None
        self._tip_ref: list[float] | None = None  # the latest reference tip [m]
        self._qp_status: float | None = None
        self._last_t = -math.inf

    # set-up -------------------------------------------------------------------------
    def _build_buffers(self) -> None:
        b = self.batch_ticks
        sb = self.slow_batches
        slow = sb * b
        n_q, m, ne = self.n_q, self.n_motors, len(self.estimators)
        ar = np.arange
        # Tick rate, sent every batch: motor_cmd | motor_meas | qp_solve_s, tick_s.
        interleaved = np.ravel(np.column_stack([ar(m), ar(m, 2 * m)]))
        self._g_tick = _ScalarGroup(b, 2 * m + 2, [
            _ScalarEntity("motors", interleaved, 1.0),
            _ScalarEntity("health/time_s", ar(2 * m, 2 * m + 2), 1.0)])
        # Slow groups, sent every slow_batches batches. Raw IMU samples may come several per
        # tick: room for 2 per tick, sent early if full.
        self._g_imu = [
            _ScalarGroup(2 * slow, 6, [_ScalarEntity(f"imu/{i}/gyro", ar(3), 1.0),
                                    _ScalarEntity(f"imu/{i}/acc", ar(3, 6), 1.0)])
            for i in range(self.n_imus)]
        self._g_status = _ScalarGroup(slow, 1, [_ScalarEntity("health/qp_status", ar(1), 1.0)])
        self._g_truth = _ScalarGroup(slow, 2, [
            _ScalarEntity("attitude/roll_deg/truth", np.array([0]), _RAD2DEG),
            _ScalarEntity("attitude/pitch_deg/truth", np.array([1]), _RAD2DEG)])
        self._g_track = _ScalarGroup(slow, 1, [_ScalarEntity("errors/tracking_mm", ar(1), 1e3)])
        cap = int(math.ceil(slow * self.shape_hz / self.rate_hz)) + 2
        # At shape rate: q_cmd | roll per estimator | pitch per estimator.
        self._g_frame = _ScalarGroup(cap, n_q + 2 * ne, [
            _ScalarEntity("control/q_cmd", ar(n_q), 1.0),
            _ScalarEntity("attitude/roll_deg/estimates", ar(n_q, n_q + ne), _RAD2DEG),
            _ScalarEntity("attitude/pitch_deg/estimates", ar(n_q + ne, n_q + 2 * ne), _RAD2DEG)])
        self._g_err = _ScalarGroup(cap, ne, [
            _ScalarEntity(f"errors/tip_mm/{e}", np.array([k]), 1e3)
            for k, e in enumerate(self.estimators)])
        self._g_rp_ref = _ScalarGroup(cap, 2, [
            _ScalarEntity("attitude/roll_deg/reference", np.array([0]), _RAD2DEG),
            _ScalarEntity("attitude/pitch_deg/reference", np.array([1]), _RAD2DEG)])
        every = max(1, math.ceil(self.shape_hz / TRAIL_HZ - 1e-9))
        trail = (max(2, int(round(TRAIL_S * self.shape_hz / every))), every)
        k = 1 + BACKBONE_POINTS_PER_SECTION * self.kin.desc.n_sections
        self._g_shape = {e: _ShapeGroup(e, cap, k, self.n_disks, trail) for e in self.estimators}
        self._g_truth_shape = _ShapeGroup("truth", cap, 1 + self.n_disks, self.n_disks, trail)
        self._g_ref_shape = _ShapeGroup("reference", cap, 0, 0, trail)
        self._fast_groups: list[_ScalarGroup | _ShapeGroup] = [self._g_tick]
        self._slow_groups: list[_ScalarGroup | _ShapeGroup] = [
            *self._g_imu, self._g_status, self._g_truth, self._g_track, self._g_frame,
            self._g_err, self._g_rp_ref, *self._g_shape.values(), self._g_truth_shape,
            self._g_ref_shape]
        # Slow group j is sent with batch b when b = j (mod slow_batches): each batch carries
        # an even share of them, and sends made back to back are cheaper than spread ones.
        self._shares = [self._slow_groups[j::sb] for j in range(sb)]
        self._batches = 0

    def _log_static(self) -> None:
        s = self.stream
        desc = self.kin.desc
        s.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        axis, angle = _rotation_to_up(desc.gravity_in_base)
        s.log("world/robot", rr.Transform3D(rotation=rr.RotationAxisAngle(axis=axis,
                                                                        radians=angle)),
              static=True)
        w = desc.disks.width
        s.log("world/robot/base", rr.Boxes3D(centers=[[0.0, 0.0, -0.005]],
                                             half_sizes=[[w, w, 0.005]],
                                             colors=[(120, 120, 120)], fill_mode="solid"),
              static=True)
        half = []
        for d in self.kin.disks:
            th = desc.disks.end_thickness if d.is_end else desc.disks.mid_thickness
            half.append([w / 2, w / 2, th / 2])
        colors = {e: _PALETTE[i % len(_PALETTE)] for i, e in enumerate(self.estimators)}
        for src, col in [*colors.items(), ("truth", _TRUTH_COLOR)]:
            s.log(f"world/robot/{src}",
                  rr.LineStrips3D.from_fields(colors=[col, col], radii=[0.002, 0.0008]),
                  rr.Points3D.from_fields(colors=[col], radii=[0.005]),
                  rr.Boxes3D.from_fields(half_sizes=half, colors=[(*col, 90)],
                                         fill_mode="solid"), static=True)
        s.log("world/robot/reference",
              rr.LineStrips3D.from_fields(colors=[_REF_COLOR], radii=[0.0008]),
              rr.Points3D.from_fields(colors=[_REF_COLOR], radii=[0.005]), static=True)
        for e, col in colors.items():
            s.log(f"errors/tip_mm/{e}", rr.SeriesLines(names=[e], colors=[col]), static=True)
        ests = list(self.estimators)
        for a in ("roll_deg", "pitch_deg"):
            s.log(f"attitude/{a}/estimates",
                  rr.SeriesLines(names=ests, colors=[colors[e] for e in ests]), static=True)
            s.log(f"attitude/{a}/truth", rr.SeriesLines(names=["truth"], colors=[_TRUTH_COLOR]),
                  static=True)
            s.log(f"attitude/{a}/reference",
                  rr.SeriesLines(names=["reference"], colors=[_REF_COLOR], widths=[2.0]),
                  static=True)
        s.log("errors/tracking_mm", rr.SeriesLines(names=["truth - reference"],
                                                   colors=[_TRUTH_COLOR]), static=True)
        names = [f"u{i // 2 + 1}{'xy'[i % 2]}" for i in range(self.n_q)]
        s.log("control/q_cmd", rr.SeriesLines(names=names), static=True)
        mcol = [_MOTOR_PALETTE[j % len(_MOTOR_PALETTE)] for j in range(self.n_motors)]
        s.log("motors", rr.SeriesLines(
            names=[f"m{j} {w}" for j in range(self.n_motors) for w in ("command", "measured")],
            colors=[c for c in mcol for _ in range(2)],
            widths=[3.0, 1.0] * self.n_motors), static=True)
        for i in range(self.n_imus):
            for kind in ("gyro", "acc"):
                s.log(f"imu/{i}/{kind}", rr.SeriesLines(
                    names=[f"imu{i} {kind} {a}" for a in "xyz"],
                    colors=[(220, 60, 60), (60, 180, 60), (60, 90, 220)]), static=True)
        s.log("health/qp_status", rr.SeriesLines(names=["qp_status"]), static=True)
        s.log("health/time_s", rr.SeriesLines(names=["qp_solve", "tick"],
                                              colors=[_PALETTE[1], _PALETTE[0]]), static=True)

    def _send(self, path: str, indexes: list[_Times], columns: list[_Column]) -> None:
        self.stream.send_columns(path, indexes=indexes, columns=columns)
        self.sends += 1

    # the 1 kHz path -------------------------------------------------------------------
    def tick(self, t: float, q: Mapping[str, Array], q_cmd: Array, tip_ref: Array | None,
             rp_ref: Array | None, imu: Sequence[ImuSample], motor_cmd: Array,
             motor_meas: Array, qp_status: int, qp_solve_s: float, tick_s: float) -> None:
        """Record one control tick into the buffers (nothing is sent per tick).

        Raw IMU samples are placed at ``t`` minus their age relative to the
        newest sample of the tick (``imu`` is in time order), so samples that
        arrive together keep their spacing. The QP status is recorded when it
        changes (as a step), the command, reference roll/pitch and shapes at
        ``shape_hz``.

        Args:
            t: Reference time [s].
            q: Per estimator, its configuration (2n,) [rad] (read during the call only).
            q_cmd: Commanded configuration (2n,) [rad].
            tip_ref: Reference tip position (3,) [m], or None.
            rp_ref: Reference tip roll/pitch (2,) [rad], or None.
            imu: The raw IMU samples of this tick, in time order.
            motor_cmd: Motor setpoints (m,) [rad].
            motor_meas: Measured motor angles (m,) [rad].
            qp_status: IK solver status code [-].
            qp_solve_s: IK solve time [s].
            tick_s: Controller time of the tick [s].

        Raises:
            DataError: After :meth:`close`, or when ``q`` lacks an estimator.
        """
        c0 = time.perf_counter()
        if self._closed:
            raise DataError("telemetry: tick() after close()")
        g = self._g_tick
        g.t.append(t)
        v = g.v
        v += motor_cmd.tolist()
        v += motor_meas.tolist()
        v.append(qp_solve_s)
        v.append(tick_s)
        if qp_status != self._qp_status:
            self._status_change(t, float(qp_status))
        self._last_t = t
        self._tip_ref = None if tip_ref is None else tip_ref.tolist()
        if imu:
            newest = imu[-1][1]
            gi = self._g_imu
            n_imus = self.n_imus
            for k, ts, gyro, acc in imu:  # unpacking beats NamedTuple attribute access
                if not 0 <= k < n_imus:
                    self.imu_rejected += 1
                    continue
                grp = gi[k]
                grp.t.append(t - (newest - ts))
                d = grp.v
                d += gyro
                d += acc
                if len(grp.t) == grp.capacity:
                    grp.flush(self)
        if t - self._last_shape_t >= self._shape_dt - _EPS_T:
            self._last_shape_t = t
            try:
                self._frame(t, q, q_cmd, rp_ref)
            except KeyError as exc:
                raise DataError(f"telemetry: tick() got no q for estimator {exc}; "
                                f"expected {list(self.estimators)}") from None
        self.ticks += 1
        if len(g.t) == g.capacity:
            self._batch()
        self.cost_s += time.perf_counter() - c0

    def _status_change(self, t: float, status: float) -> None:
        """Record a QP status change as a step (old value just before, new at t)."""
        g = self._g_status
        if self._qp_status is not None:
            g.t.append(self._last_t)
            g.v.append(self._qp_status)
        g.t.append(t)
        g.v.append(status)
        self._qp_status = status
        if len(g.t) >= g.capacity - 1:
            g.flush(self)

    def _truth_at(self, t: float) -> tuple[float, float, float] | None:
        """The truth tip [m] at ``t``, from the last two samples.

        Linear interpolation, or extrapolation by at most two sample periods;
        None without a recent enough sample.
        """
        last, prev = self._gt_last, self._gt_prev
        if last is None:
            return None
        if prev is None or last[0] <= prev[0]:
            return (last[1], last[2], last[3]) if abs(t - last[0]) < 0.05 else None
        period = last[0] - prev[0]
        if not -period <= t - last[0] <= 2.0 * period:
            return None
        a = (t - last[0]) / period
        return (last[1] + a * (last[1] - prev[1]), last[2] + a * (last[2] - prev[2]),
                last[3] + a * (last[3] - prev[3]))

    def _frame(self, t: float, q: Mapping[str, Array], q_cmd: Array,
               rp_ref: Array | None) -> None:
        """One shape frame: shapes, tips, roll/pitch, tip errors, command, reference."""
        fast = self._shape
        bb, cen, qt, tip, rp = self._shape_views
        ga = self._g_frame
        truth = self._truth_at(t)
        rolls: list[float] = []
        pitches: list[float] = []
        errs: list[float] = []
        for e in self.estimators:
            fast(q[e])
            g = self._g_shape[e]
            i = g.add(t, tip)
            g.backbone[i] = bb
            g.centers[i] = cen
            g.quats[i] = qt
            r, p = rp.tolist()
            rolls.append(r)
            pitches.append(p)
            if truth is not None:
                x, y, z = tip.tolist()
                dx, dy, dz = x - truth[0], y - truth[1], z - truth[2]
                errs.append(math.sqrt(dx * dx + dy * dy + dz * dz))
            if g.n == g.capacity:
                g.flush(self)
        ga.t.append(t)
        av = ga.v
        av += np.asarray(q_cmd, dtype=float).tolist()
        av += rolls
        av += pitches
        if len(ga.t) == ga.capacity:
            ga.flush(self)
        if truth is not None:
            ge = self._g_err
            ge.t.append(t)
            ge.v += errs
            if len(ge.t) == ge.capacity:
                ge.flush(self)
        self.shape_frames += 1
        if rp_ref is not None:
            gr = self._g_rp_ref
            gr.t.append(t)
            gr.v += np.asarray(rp_ref, dtype=float).tolist()
            if len(gr.t) == gr.capacity:
                gr.flush(self)
        if self._tip_ref is not None:
            gs = self._g_ref_shape
            gs.add(t, np.array(self._tip_ref))
            if gs.n == gs.capacity:
                gs.flush(self)

    def truth(self, gt: GroundTruth, t_ref: float) -> None:
        """Record one motion-capture sample: attitude and tracking error at mocap rate.

        The tracking error compares the sample with the latest reference tip.
        The truth shape is recorded at ``shape_hz``. Estimators' tip errors are
        computed at each shape frame, against the truth tip interpolated (or
        extrapolated by at most two samples) to the frame's time.

        Args:
            gt: The sample (tip and disk poses in the base frame).
            t_ref: Its reference time [s].

        Raises:
            DataError: After :meth:`close`.
        """
        c0 = time.perf_counter()
        if self._closed:
            raise DataError("telemetry: truth() after close()")
        px, py, pz = gt.tip.position
        self._gt_prev = self._gt_last
        self._gt_last = (t_ref, px, py, pz)
        g = self._g_truth
        g.t.append(t_ref)
        w, x, y, z = gt.tip.quat
        g.v.append(math.atan2(2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))
        g.v.append(math.asin(max(-1.0, min(1.0, -2 * (x * z - w * y)))))
        if len(g.t) == g.capacity:
            g.flush(self)
        r = self._tip_ref
        if r is not None:
            gk = self._g_track
            gk.t.append(t_ref)
            dx, dy, dz = r[0] - px, r[1] - py, r[2] - pz  # products: ** is slow on numpy scalars
            gk.v.append(math.sqrt(dx * dx + dy * dy + dz * dz))
            if len(gk.t) == gk.capacity:
                gk.flush(self)
        if t_ref - self._last_truth_shape_t >= self._shape_dt - _EPS_T:
            self._truth_shape(gt, t_ref)
        self.truths += 1
        self.cost_s += time.perf_counter() - c0

    def _truth_shape(self, gt: GroundTruth, t_ref: float) -> None:
        if len(gt.disks) != self.n_disks:
            self.truth_rejected += 1
            return
        self._last_truth_shape_t = t_ref
        g = self._g_truth_shape
        i = g.add(t_ref, np.asarray(gt.tip.position, dtype=float))
        bb = g.backbone[i]
        bb[0] = 0.0
        poses = np.array([p + r for p, r in gt.disks])  # x y z qw qx qy qz per disk
        bb[1:] = poses[:, :3]
        g.centers[i] = poses[:, :3]
        g.quats[i, :, :3] = poses[:, 4:]  # rerun wants (x, y, z, w)
        g.quats[i, :, 3] = poses[:, 3]
        if g.n == g.capacity:
            g.flush(self)

    # batches and the end ----------------------------------------------------------------
    def _batch(self) -> None:
        """Send the motors and timing, and this batch's share of the slow groups."""
        self._g_tick.flush(self)
        for group in self._shares[self._batches % self.slow_batches]:
            group.flush(self)
        self._batches += 1

    def _flush_all(self) -> None:
        for g in (*self._fast_groups, *self._slow_groups):
            g.flush(self)

    def flush(self) -> None:
        """Send every partial batch now (the viewer catches up; nothing is lost)."""
        c0 = time.perf_counter()
        if not self._closed:
            self._flush_all()
        self.cost_s += time.perf_counter() - c0

    def close(self, timeout_s: float = 10.0) -> None:
        """Send every buffer, finish the file and drop the viewer link; idempotent.

        Everything logged before the call is kept (this is also the Ctrl-C path).
        The file then gets its footer (:func:`add_footer`, a child process: a
        few seconds for a long run).

        Args:
            timeout_s: Longest wait for the sinks to drain [s].
        """
        if self._closed:
            return
        self._closed = True
        try:
            self._flush_all()
        finally:
            try:
                self.stream.flush(timeout_sec=timeout_s)
            except RuntimeError as exc:  # a live viewer went away; the file sink is complete
                self.link_error = str(exc)
            self.stream.disconnect()  # closes the file sink
            self.footer_error = add_footer(self.path, timeout_s=FOOTER_TIMEOUT_S)

    @property
    def us_per_tick(self) -> float:
        """Average telemetry cost per tick [us] (tick() and truth() together)."""
        return 1e6 * self.cost_s / self.ticks if self.ticks else math.nan

    def __enter__(self) -> Telemetry:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
