"""Telemetry: the .rrd verifies, batching, shape rate, partial batches, values, links."""

from __future__ import annotations

import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader
from scipy.spatial.transform import Rotation

import controller.telemetry as T
from controller.telemetry import ENTITY_TREE, Telemetry, loopback_url, shape_function
from estimation.kinematics import Kinematics
from hardware.errors import ConfigError, DataError, LinkError
from hardware.messages import GroundTruth, ImuSample, Pose

ROOT = Path(__file__).resolve().parents[2]
ESTS = ("tendon", "paper", "fused")
RATE = 1000.0
MOCAP_EVERY = 4  # 250 Hz


@pytest.fixture(scope="module")
def kin(desc):
    return Kinematics(desc)


def _wxyz(r):
    x, y, z, w = Rotation.from_matrix(r).as_quat()
    return (float(w), float(x), float(y), float(z))


def q_of(t: float, k: int) -> np.ndarray:
    """A smooth configuration per estimator k (estimators differ by an offset)."""
    return 0.4 * np.sin(0.7 * t + np.arange(6)) + 0.02 * k


def truth_of(kin, t: float) -> GroundTruth:
    q = q_of(t, 0) * 1.05
    p, r = kin.disk_frames(q)
    tp, tr = kin.tip(q)
    return GroundTruth(t, Pose(tuple(tp), _wxyz(tr)),
                       tuple(Pose(tuple(pi), _wxyz(ri)) for pi, ri in zip(p, r, strict=True)))


def session(kin, tmp_path: Path, ticks: int, t0: float = -0.5, truth: bool = True,
            close: bool = True, **kw) -> Telemetry:
    """Drive a telemetry session with synthetic ticks (1 kHz) and truth (250 Hz)."""
    tel = Telemetry(tmp_path / "run", kin, ESTS, rate_hz=RATE, **kw)
    qs = {e: np.zeros(6) for e in ESTS}
    for k in range(ticks):
        t = t0 + k / RATE
        for j, e in enumerate(ESTS):
            qs[e][:] = q_of(t, j)
        imu = tuple(ImuSample(i, t + 10.0, (0.01 * i, 0.02, math.sin(t)), (0.0, 0.1 * i, 9.81))
                    for i in range(3))
        alpha = kin.motor_matrix @ qs["fused"]
        status = 1 if k < ticks // 2 else 2  # one change of the QP status, half way
        tel.tick(t, qs, qs["fused"], np.array([0.05, 0.01 * t, 0.4]),
                 np.array([0.1 * t, -0.05]), imu, alpha, alpha + 0.001, status, 1e-5 * k, 2e-5)
        if truth and k % MOCAP_EVERY == 0:
            tel.truth(truth_of(kin, t), t)
    if close:
        tel.close()
    return tel


def chunks(path: Path) -> list:
    return RrdReader(path).store().stream().to_chunks()


def rows_by_entity(path: Path) -> dict[str, int]:
    out: dict[str, int] = {}
    for c in chunks(path):
        if not c.is_static:
            out[c.entity_path] = out.get(c.entity_path, 0) + c.num_rows
    return out


def column(path: Path, entity: str, component: str) -> tuple[np.ndarray, list]:
    """Times [s] and values of one component of one entity, in time order."""
    ts: list[float] = []
    vals: list = []
    for c in chunks(path):
        if c.entity_path != entity or c.is_static:
            continue
        rb = c.to_record_batch()
        ts += [v / 1e9 for v in rb.column("time").cast("int64").to_pylist()]
        vals += rb.column(component).to_pylist()
    order = np.argsort(ts, kind="stable")
    return np.asarray(ts)[order], [vals[i] for i in order]


@pytest.fixture(scope="module")
def recorded(kin, tmp_path_factory):
    """A 3000-tick session (3 s) at the live cadence (0.1 s, 0.4 s), closed."""
    tmp = tmp_path_factory.mktemp("tel")
    tel = session(kin, tmp, 3000, batch_ticks=100, slow_s=0.4)
    return tel


def test_rrd_exists_and_rerun_verifies_it(recorded):
    assert recorded.path.name == "recording.rrd" and recorded.path.stat().st_size > 10_000
    exe = shutil.which("rerun", path=str(Path(sys.executable).parent))
    if exe is None:
        pytest.skip("the rerun CLI is not installed next to python")
    out = subprocess.run([exe, "rrd", "verify", str(recorded.path)], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr


def test_every_recorded_entity_is_documented_and_every_documented_one_recorded(recorded):
    srcs = "|".join((*ESTS, "truth"))
    pats = {path: re.compile("^/" + path.replace("<est>", f"({'|'.join(ESTS)})")
                             .replace("<src>", f"({srcs})").replace("<i>", r"\d+") + "$")
            for path, *_ in ENTITY_TREE}
    entities = {c.entity_path for c in chunks(recorded.path) if c.entity_path != "/__properties"}
    undocumented = [e for e in entities if not any(p.match(e) for p in pats.values())]
    assert not undocumented
    missing = [path for path, p in pats.items() if not any(p.match(e) for e in entities)]
    assert not missing
    doc = (ROOT / "docs" / "telemetry.md").read_text()
    assert all(f"`{path}`" in doc for path, *_ in ENTITY_TREE)


def test_blueprint_is_in_the_recording(recorded):
    reader = RrdReader(recorded.path)
    entries = reader.blueprints()
    assert [s.kind for s in entries] == ["blueprint"]
    fields: dict[str, dict[str, list]] = {}
    for c in reader.store(store=entries[0]).stream().to_chunks():
        rb = c.to_record_batch()
        for name in rb.schema.names:
            if ":" in name:
                fields.setdefault(c.entity_path.lstrip("/"), {})[name.split(":")[1]] = (
                    rb.column(name).to_pylist()[-1])
    views = {v["space_origin"][0]: v["class_identifier"][0]
             for v in fields.values() if "class_identifier" in v}
    assert views["world"] == "3D"
    for origin in ("errors/tip_mm", "attitude/roll_deg", "attitude/pitch_deg", "motors"):
        assert views[origin] == "TimeSeries"
    # The root is horizontal: the 3-D view first, then a column of plots starting with errors.
    roots = [v for v in fields.values() if v.get("container_kind") == [2]]
    assert len(roots) == 1
    first, column = roots[0]["contents"]
    assert fields[first]["space_origin"] == ["world"]
    assert fields[column]["container_kind"] == [3]
    assert fields[fields[column]["contents"][0]]["space_origin"] == ["errors/tip_mm"]


def chunk_rows(path: Path, entity: str) -> list[int]:
    return [c.num_rows for c in chunks(path) if c.entity_path == entity and not c.is_static]


def test_entities_are_batched_one_chunk_per_batch(recorded):
    # Motors and timing: one chunk of batch_ticks rows per batch, nothing per tick.
    assert chunk_rows(recorded.path, "/motors") == [100] * 30
    assert chunk_rows(recorded.path, "/health/time_s") == [100] * 30
    # Everything else: one chunk every slow_batches batches (the first one may be shorter:
    # the slow groups take turns, a share per batch).
    assert recorded.slow_batches == round(0.4 * RATE / 100)
    slow = 100 * recorded.slow_batches
    for entity, per_tick in (("/imu/2/gyro", 1.0), ("/attitude/roll_deg/truth", 1 / MOCAP_EVERY),
                             ("/world/robot/paper", 1 / 20), ("/errors/tip_mm/fused", 1 / 20)):
        rows = chunk_rows(recorded.path, entity)
        assert all(r == round(slow * per_tick) for r in rows[1:-1]), (entity, rows)
        assert len(rows) <= 3000 // slow + 2  # first share early, remainder at close
    assert sum(chunk_rows(recorded.path, "/imu/2/gyro")) == 3000
    assert recorded.sends <= 30 * 2 + (3000 // slow + 1) * 25


def test_qp_status_is_recorded_as_steps(recorded):
    t, vals = column(recorded.path, "/health/qp_status", "Scalars:scalars")
    assert [v[0] for v in vals] == [1.0, 1.0, 2.0]
    assert t[0] == pytest.approx(-0.5) and t[1] == pytest.approx(0.999)
    assert t[2] == pytest.approx(1.0)


def test_no_rr_log_per_tick(kin, tmp_path, monkeypatch):
    tel = Telemetry(tmp_path / "run", kin, ESTS)
    calls = []
    monkeypatch.setattr(tel.stream, "log", lambda *a, **k: calls.append(a))
    sends: list[str] = []
    orig = tel.stream.send_columns
    monkeypatch.setattr(tel.stream, "send_columns",
                        lambda *a, **k: (sends.append(a[0]), orig(*a, **k)))
    qs = {e: np.zeros(6) for e in ESTS}
    n_batches = 2 * tel.slow_batches
    b = tel.batch_ticks
    for k in range(b * n_batches):
        tel.tick(k / RATE, qs, qs["paper"], None, None, (), np.zeros(6), np.zeros(6), 0, 0.0,
                 0.0)
    assert calls == []
    assert sends.count("motors") == n_batches and sends.count("health/time_s") == n_batches
    slow = set(sends) - {"motors", "health/time_s", "health/qp_status"}
    assert slow == {"control/q_cmd", "attitude/roll_deg/estimates",
                    "attitude/pitch_deg/estimates", *(f"world/robot/{e}" for e in ESTS)}
    assert all(sends.count(e) == 2 for e in slow)  # every slow_batches batches
    assert sends.count("health/qp_status") == 1  # one row (the first status), sent once
    tel.close()  # sends what is pending
    assert sends.count("motors") == n_batches  # nothing was pending there
    assert all(2 <= sends.count(e) <= 3 for e in slow)
    assert rows_by_entity(tel.path)["/control/q_cmd"] == b * n_batches // 20


def test_cadence_defaults_file_only_and_live(kin, tmp_path):
    # A file-only run sends few, large chunks; a live viewer gets the faster cadence.
    tel = Telemetry(tmp_path / "file", kin, ESTS, rate_hz=RATE)
    assert tel.batch_ticks == round(T.FILE_CADENCE_S[0] * RATE)
    assert tel.slow_batches == round(T.FILE_CADENCE_S[1] * RATE / tel.batch_ticks)
    tel.close()
    tel = Telemetry(tmp_path / "slow", kin, ESTS, rate_hz=200.0, batch_ticks=7, slow_s=0.35)
    assert tel.batch_ticks == 7 and tel.slow_batches == 10
    tel.close()
    assert T.LIVE_CADENCE_S[0] < T.FILE_CADENCE_S[0] and T.LIVE_CADENCE_S[1] < T.FILE_CADENCE_S[1]


def test_file_cadence_sends_few_chunks(kin, tmp_path):
    # A few chunks a second at the file cadence (each holds ~1 kB of footer index in the
    # file sink until close), where the live cadence sends about 75.
    tel = session(kin, tmp_path, 16000, t0=0.0)
    batch_s, slow_s = T.FILE_CADENCE_S
    # 2 entities per batch, 23 slow ones per slow period, and the partial ones at close.
    assert tel.sends <= 16.0 * (2 / batch_s + 23 / slow_s) + 25
    rows = rows_by_entity(tel.path)
    assert rows["/motors"] == 16000 and rows["/imu/0/gyro"] == 16000


def _verify(paths: list[Path]) -> None:
    exe = shutil.which("rerun", path=str(Path(sys.executable).parent))
    if exe is None:
        pytest.skip("the rerun CLI is not installed next to python")
    out = subprocess.run([exe, "rrd", "verify", *map(str, paths)], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr


def test_the_file_is_written_without_footer_and_given_one_at_close(kin, tmp_path, monkeypatch):
    # A file sink writing the footer keeps an index entry per chunk for the whole run
    # (~18 MB per 1000 s): the run writes none, close() adds it with `rerun rrd migrate`.
    made = []
    real = rr.FileSink

    def spy(path, **kw):
        made.append(kw)
        return real(path, **kw)

    monkeypatch.setattr(rr, "FileSink", spy)
    tel = session(kin, tmp_path, 1500, close=False)
    assert made == [{"write_footer": False}]
    tel.stream.flush(timeout_sec=10.0)
    with pytest.warns(Warning, match="no footer"), pytest.raises(RuntimeError, match="footer"):
        RrdReader(tel.path).store()  # no footer yet
    tel.close()
    assert tel.footer_error == ""
    _verify([tel.path])
    assert sorted(p.name for p in tel.path.parent.iterdir()) == ["recording.rrd"]  # no backup
    assert rows_by_entity(tel.path)["/motors"] == 1500


def test_a_failed_footer_keeps_the_recording_as_written(kin, tmp_path, monkeypatch):
    monkeypatch.setattr(T, "_viewer_executable", lambda: "/bin/false")
    tel = session(kin, tmp_path, 600)
    assert "exited with 1" in tel.footer_error
    assert sorted(p.name for p in tel.path.parent.iterdir()) == ["recording.rrd"]
    assert tel.path.stat().st_size > 10_000
    tel.close()  # idempotent
    monkeypatch.setattr(T, "_viewer_executable", lambda: "/nonexistent/rerun")
    assert "rerun rrd migrate" in T.add_footer(tel.path)
    monkeypatch.undo()
    assert T.add_footer(tel.path) == ""  # adding it later works
    _verify([tel.path])


def test_shapes_are_at_most_shape_hz(recorded):
    for src in (*ESTS, "truth"):
        t, _ = column(recorded.path, f"/world/robot/{src}", "Points3D:positions")
        assert len(t) >= 0.9 * 3.0 * 50.0
        assert np.diff(t).min() >= 1.0 / 50.0 - 1e-6
    # The per-tick scalars are at the tick rate.
    t, _ = column(recorded.path, "/motors", "Scalars:scalars")
    assert np.allclose(np.diff(t), 1e-3)


def test_shape_rate_follows_shape_hz(kin, tmp_path):
    tel = session(kin, tmp_path, 1000, shape_hz=20.0, truth=False)
    t, _ = column(tel.path, "/world/robot/paper", "Points3D:positions")
    assert 19 <= len(t) <= 21 and np.diff(t).min() >= 0.05 - 1e-6


def test_close_twice_keeps_a_partial_batch(kin, tmp_path):
    tel = session(kin, tmp_path, 250, t0=0.0)  # 2 full batches + 50 ticks
    tel.close()  # second close: no error, nothing lost
    rows = rows_by_entity(tel.path)
    assert rows["/motors"] == 250
    t, vals = column(tel.path, "/health/time_s", "Scalars:scalars")
    assert t[-1] == pytest.approx(0.249)
    assert vals[-1][0] == pytest.approx(1e-5 * 249)  # qp_solve_s of the last tick
    assert rows["/imu/2/acc"] == 250
    with pytest.raises(DataError, match="after close"):
        tel.tick(1.0, {e: np.zeros(6) for e in ESTS}, np.zeros(6), None, None, (),
                 np.zeros(6), np.zeros(6), 0, 0.0, 0.0)
    exe = shutil.which("rerun", path=str(Path(sys.executable).parent))
    if exe is not None:
        out = subprocess.run([exe, "rrd", "verify", str(tel.path)], capture_output=True,
                             timeout=120)
        assert out.returncode == 0


def test_close_without_a_full_batch_keeps_everything(kin, tmp_path):
    tel = session(kin, tmp_path, 37, t0=0.0)
    rows = rows_by_entity(tel.path)
    assert rows["/motors"] == 37 and rows["/attitude/roll_deg/truth"] == 10
    assert rows["/errors/tip_mm/paper"] == 1  # at t = 0.02; at t = 0 there was no truth yet
    assert rows["/world/robot/paper"] == 2 and rows["/control/q_cmd"] == 2  # t = 0, 0.02


def test_recorded_values(recorded, kin):
    path = recorded.path
    # Tip error per estimator in mm at each shape frame, against the truth extrapolated from
    # the two latest samples (4 and 8 ticks before the frame; a frame's own sample comes after).
    t, vals = column(path, "/errors/tip_mm/tendon", "Scalars:scalars")
    assert np.allclose(np.diff(t), 0.02)
    for i in (0, 50, len(t) - 1):
        p1 = np.asarray(truth_of(kin, t[i] - 0.004).tip.position)
        p0 = np.asarray(truth_of(kin, t[i] - 0.008).tip.position)
        p, _ = kin.tip(q_of(t[i], 0))
        assert vals[i][0] == pytest.approx(1e3 * np.linalg.norm(p - (2 * p1 - p0)), abs=1e-6)
        exact = 1e3 * np.linalg.norm(p - truth_of(kin, t[i]).tip.position)
        assert vals[i][0] == pytest.approx(exact, abs=0.01)  # interpolation error << 0.01 mm
    # Truth roll/pitch in degrees, as Kinematics.f_rp defines them.
    t, vals = column(path, "/attitude/pitch_deg/truth", "Scalars:scalars")
    rp = np.asarray(kin.f_rp(q_of(t[50], 0) * 1.05)[0]).ravel()
    assert vals[50][0] == pytest.approx(math.degrees(rp[1]), abs=1e-7)
    # Reference roll in degrees at shape rate.
    t, vals = column(path, "/attitude/roll_deg/reference", "Scalars:scalars")
    assert vals[10][0] == pytest.approx(math.degrees(0.1 * t[10]))
    assert np.allclose(np.diff(t), 0.02)
    # Motors: command and measured interleaved per motor.
    t, vals = column(path, "/motors", "Scalars:scalars")
    alpha = kin.motor_matrix @ q_of(t[7], 2)
    assert np.allclose(vals[7][0::2], alpha) and np.allclose(vals[7][1::2], alpha + 0.001)
    # Raw IMU, one sample per tick, at the tick's time.
    t, vals = column(path, "/imu/1/acc", "Scalars:scalars")
    assert np.allclose(np.diff(t), 1e-3) and vals[0] == [0.0, 0.1, 9.81]
    t, vals = column(path, "/imu/2/gyro", "Scalars:scalars")
    assert vals[5] == pytest.approx([0.02, 0.02, math.sin(t[5])])
    # Tracking error against the reference.
    t, vals = column(path, "/errors/tracking_mm", "Scalars:scalars")
    gt = truth_of(kin, t[3])
    ref = np.array([0.05, 0.01 * t[3], 0.4])
    assert vals[3][0] == pytest.approx(1e3 * np.linalg.norm(ref - gt.tip.position), abs=1e-6)


def test_estimated_shape_is_the_kinematics(recorded, kin):
    if shutil.which("cc") or shutil.which("gcc"):
        assert recorded.shape_native  # the values below then come from the compiled C
    t, strips = column(recorded.path, "/world/robot/fused", "LineStrips3D:strips")
    _, centers = column(recorded.path, "/world/robot/fused", "Boxes3D:centers")
    i = 20
    q = q_of(t[i], 2)
    backbone = np.asarray(strips[i][0])
    assert np.allclose(backbone, kin.backbone(q, T.BACKBONE_POINTS_PER_SECTION), atol=1e-6)
    assert np.allclose(np.asarray(centers[i]), kin.disk_frames(q)[0], atol=1e-6)
    trail = np.asarray(strips[i][1])
    assert np.allclose(trail[-1], kin.tip(q)[0], atol=1e-6)  # the trail ends at the tip
    # Trail points: one frame in `every` (at most TRAIL_HZ), over the last TRAIL_S.
    every = math.ceil(50.0 / T.TRAIL_HZ)
    _, tips = column(recorded.path, "/world/robot/fused", "Points3D:positions")
    j = len(t) - 3
    trail = np.asarray(strips[j][1])
    assert len(trail) == round(T.TRAIL_S * 50.0 / every) + 1
    kept = [r for r in range(j + 1) if r % every == 0][-(len(trail) - 1):]
    assert np.allclose(trail[:-1], np.asarray([tips[r][0] for r in kept]), atol=1e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_shape_function_against_kinematics(kin, seed):
    rng = np.random.default_rng(seed)
    f = shape_function(kin, 7)
    for q in (np.zeros(6), 1e-5 * rng.standard_normal(6), rng.uniform(-1.2, 1.2, 6)):
        b, c, qd, p, rp = (np.asarray(v) for v in f(q))
        assert np.allclose(b.T, kin.backbone(q, 7), atol=1e-12)
        pd, rd = kin.disk_frames(q)
        assert np.allclose(c.T, pd, atol=1e-12)
        assert np.allclose(np.linalg.norm(qd, axis=0), 1.0)
        assert np.allclose(Rotation.from_quat(qd.T).as_matrix(), rd, atol=1e-9)
        assert np.allclose(p.ravel(), kin.tip(q)[0], atol=1e-12)
        assert np.allclose(rp.ravel(), np.asarray(kin.f_rp(q)[0]).ravel(), atol=1e-12)


def test_truth_with_wrong_disk_count_is_rejected_and_counted(kin, tmp_path):
    tel = Telemetry(tmp_path / "run", kin, ESTS)
    gt = truth_of(kin, 0.0)
    tel.truth(GroundTruth(0.0, gt.tip, gt.disks[:3]), 0.0)
    tel.close()
    assert tel.truth_rejected == 1 and tel.truths == 1


def test_bad_configuration_is_refused(kin, tmp_path):
    with pytest.raises(ConfigError, match="estimators"):
        Telemetry(tmp_path / "a", kin, ("paper", "truth"))
    with pytest.raises(ConfigError, match="estimators"):
        Telemetry(tmp_path / "b", kin, ("a/b",))
    with pytest.raises(ConfigError, match="batch_ticks"):
        Telemetry(tmp_path / "c", kin, ESTS, batch_ticks=0)
    with pytest.raises(ConfigError, match="slow_s"):
        Telemetry(tmp_path / "c", kin, ESTS, slow_s=math.inf)
    with pytest.raises(ConfigError, match="shape_hz"):
        Telemetry(tmp_path / "d", kin, ESTS, shape_hz=0.0)
    with pytest.raises(ConfigError, match="spawn/connect"):
        Telemetry(tmp_path / "e", kin, ESTS, spawn=True, connect="9876")
    tel = Telemetry(tmp_path / "f", kin, ESTS)
    with pytest.raises(DataError, match="fused"):
        tel.tick(0.0, {"tendon": np.zeros(6), "paper": np.zeros(6)}, np.zeros(6), None, None,
                 (), np.zeros(6), np.zeros(6), 0, 0.0, 0.0)
    tel.close()


@pytest.mark.parametrize("url", ["rerun+http://127.0.0.1:9876/proxy",
                                 "rerun+http://localhost:9000/proxy", "rerun://[::1]:9876/proxy"])
def test_loopback_urls_are_accepted(url):
    assert loopback_url(url) == url


def test_default_and_port_forms():
    assert loopback_url("") == "rerun+http://127.0.0.1:9876/proxy"
    assert loopback_url("9000") == "rerun+http://127.0.0.1:9000/proxy"


@pytest.mark.parametrize("url", ["rerun+http://0.0.0.0:9876/proxy",
                                 "rerun+http://192.168.1.20:9876/proxy",
                                 "rerun+http://example.com:9876/proxy",
                                 "http://127.0.0.1:9876/proxy", "rerun+http://127.0.0.1:9876/x",
                                 "rerun+http://127.0.0.1/proxy", "70000"])
def test_non_loopback_or_malformed_urls_are_refused(url):
    with pytest.raises(ConfigError, match="connect"):
        loopback_url(url)


def test_spawned_viewer_binds_loopback_only():
    exe = shutil.which("rerun", path=str(Path(sys.executable).parent))
    if exe is None:
        pytest.skip("the rerun CLI is not installed next to python")
    cmd = T.viewer_command(9123)
    i = cmd.index("--bind")
    assert cmd[i + 1] == "127.0.0.1" and cmd[cmd.index("--port") + 1] == "9123"


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_connect_without_a_viewer_fails_fast(kin, tmp_path):
    with pytest.raises(LinkError, match="no rerun viewer"):
        Telemetry(tmp_path / "run", kin, ESTS, connect=str(_free_port()))


def test_connect_streams_to_a_local_server_and_still_writes_the_file(kin, tmp_path):
    exe = shutil.which("rerun", path=str(Path(sys.executable).parent))
    if exe is None:
        pytest.skip("the rerun CLI is not installed next to python")
    port = _free_port()
    # Its own process group: .venv/bin/rerun is a wrapper that runs the real binary as a child.
    server = subprocess.Popen([exe, "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              env={"RERUN_APP_ONLY": "true", "PATH": ""}, start_new_session=True)
    try:
        deadline = time.monotonic() + 20.0
        while not T._port_open(port):
            if server.poll() is not None or time.monotonic() > deadline:
                pytest.skip("the rerun gRPC server did not start here")
            time.sleep(0.05)
        tel = session(kin, tmp_path, 300, connect=str(port))
        assert tel.url == f"rerun+http://127.0.0.1:{port}/proxy"
        assert tel.link_error == ""
        assert rows_by_entity(tel.path)["/motors"] == 300
        _verify([tel.path])
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=10)


def test_static_styling_is_logged_once(kin, tmp_path):
    tel = Telemetry(tmp_path / "run", kin, ESTS)
    tel.close()
    statics = [c.entity_path for c in chunks(tel.path) if c.is_static]
    assert "/world" in statics and "/world/robot" in statics
    assert "/errors/tip_mm/paper" in statics  # series name and colour
    temporal = [c.entity_path for c in chunks(tel.path) if not c.is_static]
    assert temporal == []  # no tick, no temporal data


def test_recording_stream_is_not_the_global_one(kin, tmp_path):
    tel = Telemetry(tmp_path / "run", kin, ESTS)
    assert rr.get_global_data_recording() is not tel.stream
    tel.close()


def test_inputs_are_copied_not_referenced(kin, tmp_path):
    tel = Telemetry(tmp_path / "run", kin, ESTS)
    qa = {e: q_of(0.3, j) for j, e in enumerate(ESTS)}
    expected = qa["paper"].copy()
    q_cmd = np.full(6, 0.1)
    motors = np.full(6, 0.2)
    tip_ref = np.array([0.0, 0.0, 0.4])
    tel.tick(0.0, qa, q_cmd, tip_ref, None, (), motors, motors, 0, 0.0, 0.0)
    for v in (*qa.values(), q_cmd, motors, tip_ref):
        v[:] = 0.0  # the caller reuses its buffers
    gt = truth_of(kin, 0.3)
    tel.truth(gt, 0.0)
    tel.close()
    _, tips = column(tel.path, "/world/robot/paper", "Points3D:positions")
    assert np.allclose(tips[0][0], kin.tip(expected)[0], atol=1e-6)
    _, qc = column(tel.path, "/control/q_cmd", "Scalars:scalars")
    assert qc[0] == [0.1] * 6
    _, mv = column(tel.path, "/motors", "Scalars:scalars")
    assert mv[0] == [0.2] * 12
    _, tr = column(tel.path, "/errors/tracking_mm", "Scalars:scalars")
    assert tr[0][0] == pytest.approx(1e3 * np.linalg.norm(gt.tip.position - np.array([0, 0, 0.4])))


def test_imu_samples_of_one_tick_keep_their_spacing(kin, tmp_path):
    tel = Telemetry(tmp_path / "run", kin, ESTS)
    qs = {e: np.zeros(6) for e in ESTS}
    burst = (ImuSample(0, 5.000, (1.0, 0.0, 0.0), (0.0, 0.0, 9.8)),
             ImuSample(1, 5.001, (2.0, 0.0, 0.0), (0.0, 0.0, 9.8)),
             ImuSample(0, 5.002, (3.0, 0.0, 0.0), (0.0, 0.0, 9.8)),
             ImuSample(7, 5.002, (4.0, 0.0, 0.0), (0.0, 0.0, 9.8)))  # no IMU 7
    tel.tick(0.5, qs, np.zeros(6), None, None, burst, np.zeros(6), np.zeros(6), 0, 0.0, 0.0)
    tel.close()
    assert tel.imu_rejected == 1
    t, vals = column(tel.path, "/imu/0/gyro", "Scalars:scalars")
    assert np.allclose(t, [0.498, 0.5]) and [v[0] for v in vals] == [1.0, 3.0]
    t, _ = column(tel.path, "/imu/1/gyro", "Scalars:scalars")
    assert np.allclose(t, [0.499])
