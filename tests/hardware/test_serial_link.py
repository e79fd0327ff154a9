"""The host side of the bridge link over a pseudo-terminal: handshake, timestamps, gaps,
watchdogs, a vanishing port and every bad-port case."""

from __future__ import annotations

import errno
import os
import threading
import time
import tty

import numpy as np
import pytest
import serial

from hardware.errors import LinkError
from hardware.messages import MotorCommand
from hardware.protocol import CommandMode, MotorCommandFrame
from hardware.serial_link import WATCHDOG_S, SerialRobot, describe_open_error, open_port
from hardware.virtual_bridge import FaultConfig, VirtualBridge, VirtualRobot
from tests.conftest import make_robot

STEP = 0.3  # [rad] a step every motor is commanded to in the round trip


def run_ticks(robot, n, angles=None, t0=0.0):
    """The loop's order: read, then write; returns the frames read."""
    frames = []
    a = np.zeros(robot.desc.n_motors) if angles is None else angles
    for k in range(n):
        frames.append(robot.read())
        robot.write(MotorCommand(t0 + (k + 1) * 1e-3, a))
    return frames


@pytest.fixture
def robot(desc):
    r = VirtualRobot(desc, seed=5)
    r.connect()
    yield r
    r.close()


def test_round_trip_through_pyserial(robot, desc):
    frames = run_ticks(robot, 400, np.full(desc.n_motors, STEP))
    b = robot.bridge
    # The device booted latched: the first write re-armed it with HOLD, then TRACK.
    assert b.modes[0] == CommandMode.HOLD and set(b.modes[1:]) == {CommandMode.TRACK}
    assert not b.latched and not b.holding
    assert len(frames[0].imu) == 0  # the first read starts the run
    for f in frames[1:]:
        assert len(f.imu) == desc.n_imus and f.dropped == 0
    # SI units via the HELLO scales: upright at rest the accelerometers read about +1 g.
    acc = np.array([s.acc for s in frames[1].imu])  # the HOLD period: still at rest
    np.testing.assert_allclose(np.linalg.norm(acc, axis=1), 9.81, atol=0.5)
    # Device time in seconds since the first read, one sample per IMU per period.
    t = np.array([[s.t for s in f.imu] for f in frames[2:]])
    np.testing.assert_allclose(np.diff(t, axis=0), 1e-3, atol=5e-5)  # 5 us stamp jitter
    assert frames[-1].t == pytest.approx(399e-3, abs=1e-6)
    # Host receive times are kept beside the device times, in order.
    assert len(robot.host_times) == desc.n_imus
    assert robot.host_times[0] > 0.0
    # The encoders follow the step (sent as micro-radians, read back as radians).
    assert np.all(np.abs(frames[-1].motor_angles - STEP) < 0.05)
    assert robot.watchdog_trips == 0 and robot.events == []
    robot.close()
    robot.close()  # safe twice


def test_device_clock_wraps(desc):
    r = VirtualRobot(desc, seed=1, clock_offset_us=2**32 - 150_000)  # wraps 0.15 s in
    r.connect()
    try:
        frames = run_ticks(r, 300)
    finally:
        r.close()
    t = np.array([[s.t for s in f.imu] for f in frames[2:]])
    np.testing.assert_allclose(np.diff(t, axis=0), 1e-3, atol=5e-5)


def test_lost_imu_frames_are_counted_from_the_gaps(desc):
    r = VirtualRobot(desc, seed=2, faults=FaultConfig(imu_frame_loss=0.2))
    r.connect()
    try:
        frames = run_ticks(r, 500)
        lost = r.bridge.imu_frames_lost
        assert r.link is not None
        stats = r.link.stats()
    finally:
        r.close()
    dropped = sum(f.dropped for f in frames)
    got = sum(len(f.imu) for f in frames)
    assert lost > 50
    # Every loss is seen except, per IMU, a tail not yet followed by another sample.
    assert lost - desc.n_imus <= dropped <= lost
    assert stats["frames_lost"] == lost  # sequence gaps: every lost frame, whatever its type
    assert got + dropped == pytest.approx(499 * desc.n_imus, abs=desc.n_imus)


def test_corrupted_bytes_never_reach_the_estimators(desc):
    def run(faults):
        r = VirtualRobot(desc, seed=4, faults=faults)
        r.connect()
        try:
            frames = run_ticks(r, 400, np.full(desc.n_motors, 0.1))
            assert r.link is not None
            return frames, r.link.stats(), r.bridge.bytes_corrupted
        finally:
            r.close()

    clean, _, _ = run(None)
    bad, stats, n_corrupt = run(FaultConfig(byte_corruption=2e-4))
    assert n_corrupt > 10
    rej = stats["rejected"]
    assert rej["crc"] + rej["cobs"] + rej["length"] > 0
    ref = {(s.imu, round(s.t, 6)): s for f in clean for s in f.imu}
    got = [s for f in bad for s in f.imu]
    assert len(got) < len(ref)
    # Lockstep with scripted commands: the plant is the same, so every sample that got
    # through equals the clean run's sample of the same IMU and time.
    for s in got:
        c = ref[(s.imu, round(s.t, 6))]
        assert s.gyro == c.gyro and s.acc == c.acc
    assert sum(f.dropped for f in bad) == pytest.approx(len(ref) - len(got), abs=desc.n_imus)


def test_latency_delays_the_samples(desc):
    r = VirtualRobot(desc, seed=0, faults=FaultConfig(latency_s=0.005))
    r.connect()
    try:
        frames = run_ticks(r, 100)
    finally:
        r.close()
    assert all(len(f.imu) == 0 for f in frames[:5])
    for k, f in enumerate(frames[10:], start=10):
        assert max(s.t for s in f.imu) <= (k - 5) * 1e-3 + 1e-5


def test_host_watchdog_holds_within_one_tick(robot, desc):
    run_ticks(robot, 50, np.full(desc.n_motors, 0.2))
    assert robot.bridge.wait_acked(robot.link.commands_sent)
    n0 = len(robot.bridge.modes)
    robot.bridge.mute_imu = True
    log = []
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        robot.read()
        before = robot._silence  # the silence this tick's write acts on
        robot.write(MotorCommand(0.0, np.full(desc.n_motors, 0.2)))
        mode = robot.bridge.modes[-1] if robot.bridge.wait_acked(robot.link.commands_sent) \
            else None
        log.append((before, mode))
        if before > 3 * WATCHDOG_S:
            break
        time.sleep(0.001)
    assert len(robot.bridge.modes) - n0 == len(log)
    for silence, mode in log:
        # TRACK while the IMUs spoke within 20 ms, HOLD from the first tick after that.
        assert mode == (CommandMode.HOLD if silence >= WATCHDOG_S else CommandMode.TRACK)
    assert any(s >= WATCHDOG_S for s, _ in log)
    assert robot.host_watchdog_trips == 1 and robot.watchdog_trips == 1
    assert [e.kind for e in robot.events] == ["host_watchdog"]
    # The IMUs come back: one more HOLD, then tracking resumes.
    robot.bridge.mute_imu = False
    run_ticks(robot, 5, np.full(desc.n_motors, 0.2))
    assert robot.bridge.modes[-1] == CommandMode.TRACK
    assert robot.host_watchdog_trips == 1
    assert robot.events[-1].kind == "host_watchdog_cleared"


def test_device_watchdog_trip_is_reported_and_rearmed(robot, desc):
    run_ticks(robot, 30, np.full(desc.n_motors, 0.2))
    from hardware.virtual_bridge import LOCKSTEP_PATIENCE_S

    time.sleep(LOCKSTEP_PATIENCE_S)  # the host "hangs": the device fires
    deadline = time.monotonic() + 3.0
    while not robot.bridge.latched and time.monotonic() < deadline:
        time.sleep(0.01)
    assert robot.bridge.latched and robot.bridge.watchdog_trips == 1
    assert robot.bridge.wait_acked(robot.link.commands_sent)
    n0 = len(robot.bridge.modes)
    run_ticks(robot, 10, np.full(desc.n_motors, 0.2))
    assert robot.link.device_watchdog_trips == 1 and robot.watchdog_trips == 1
    assert any(e.kind == "device_watchdog" for e in robot.events)
    after = robot.bridge.modes[n0:]
    assert CommandMode.HOLD in after and after[-1] == CommandMode.TRACK
    assert not robot.bridge.latched and not robot.bridge.holding


def test_vanished_port_raises_link_error_naming_it(desc):
    r = VirtualRobot(desc, seed=0, faults=FaultConfig(disconnect_after_s=0.05))
    r.connect()
    port = r.port
    with pytest.raises(LinkError, match=f"serial port {port} vanished"):
        run_ticks(r, 200)
    assert not os.path.exists(port)
    r.close()
    r.close()


# --------------------------------------------------------------------------- bad ports


def test_missing_port(desc):
    with pytest.raises(LinkError, match=r"^cannot open serial port /dev/tdcr-nope: no such device"):
        SerialRobot(desc, "/dev/tdcr-nope").connect()


def test_not_a_tty(desc, tmp_path):
    f = tmp_path / "plain"
    f.write_text("")
    with pytest.raises(LinkError, match="not a serial device"):
        SerialRobot(desc, str(f)).connect()
    with pytest.raises(LinkError, match="not a serial device"):
        SerialRobot(desc, "/dev/null").connect()
    with pytest.raises(LinkError, match="is a directory"):
        SerialRobot(desc, str(tmp_path)).connect()


def test_no_permission(desc, tmp_path):
    f = tmp_path / "locked"
    f.write_text("")
    f.chmod(0)
    if os.access(f, os.R_OK):
        pytest.skip("running as root: file permissions do not apply (the mapping is tested "
                    "in test_open_error_lines)")
    with pytest.raises(LinkError, match="permission denied"):
        SerialRobot(desc, str(f)).connect()


def test_open_error_lines(monkeypatch):
    cases = {
        errno.EACCES: "permission denied",
        errno.EBUSY: "busy",
        errno.ENOENT: "no such device",
        errno.EIO: "input/output error",
    }
    for code, text in cases.items():
        exc = serial.SerialException(code, f"could not open port /dev/ttyX: [Errno {code}] x")
        line = describe_open_error("/dev/ttyX", exc)
        assert line.startswith("cannot open serial port /dev/ttyX: ") and text in line
        assert "\n" not in line
    # pyserial's "Could not configure port: (25, ...)" carries no errno
    exc = serial.SerialException("Could not configure port: (25, 'Inappropriate ioctl')")
    assert "not a serial device" in describe_open_error("/dev/ttyX", exc)
    with pytest.raises(LinkError, match="no serial port given"):
        open_port("", 115200)


def test_wrong_protocol_version(desc):
    b = VirtualBridge(desc, version=2, hello_period_s=0.05)
    port = b.start()
    try:
        with pytest.raises(LinkError, match=r"speaks bridge protocol version 2; "
                                             r"this host speaks version 1"):
            SerialRobot(desc, port, hello_timeout_s=2.5).connect()
    finally:
        b.stop()


def test_wrong_counts(desc):
    b = VirtualBridge(desc, hello_period_s=0.05)
    port = b.start()
    try:
        other = make_robot(n_sections=2)
        with pytest.raises(LinkError, match=r"has 3 IMUs and 6 motors; the robot description "
                                             r"expects 2 and 4"):
            SerialRobot(other, port, hello_timeout_s=2.5).connect()
    finally:
        b.stop()


def _pty(garbage: bytes | None):
    m, s = os.openpty()
    tty.setraw(s)
    stop = threading.Event()

    def talk():
        while not stop.wait(0.01):
            if garbage:
                os.write(m, garbage)

    th = threading.Thread(target=talk, daemon=True)
    th.start()
    return os.ttyname(s), (m, s, stop, th)


def _close_pty(h):
    m, s, stop, th = h
    stop.set()
    th.join()
    os.close(m)
    os.close(s)


@pytest.mark.parametrize("garbage, text", [
    (None, "nothing received"),
    (b"\x00\x13\x37hello world\x00" * 4, "none a valid frame"),
])
def test_no_hello(desc, garbage, text):
    port, h = _pty(garbage)
    try:
        with pytest.raises(LinkError, match=f"no HELLO from {port} within 0.3 s: .*{text}"):
            SerialRobot(desc, port, hello_timeout_s=0.3).connect()
    finally:
        _close_pty(h)


def test_command_out_of_range_is_never_sent(robot, desc):
    link = robot.link
    n = link.commands_sent
    from hardware.protocol import ProtocolError

    with pytest.raises(ProtocolError):
        link.send(MotorCommandFrame(int(CommandMode.TRACK), (200_000_000,) * desc.n_motors))
    assert link.commands_sent == n
