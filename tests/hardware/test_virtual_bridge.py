"""The emulated bridge: it speaks docs/protocol.md, keeps the device watchdog, injects faults."""

from __future__ import annotations

import time

import numpy as np
import pytest
import serial

from hardware.errors import ConfigError
from hardware.protocol import (
    DEVICE_TO_HOST,
    PROTOCOL_VERSION,
    URAD,
    CommandMode,
    FaultCode,
    FaultFrame,
    HelloFrame,
    ImuSampleFrame,
    MotorCommandFrame,
    MotorStateFrame,
    MotorStatus,
    StreamDecoder,
    encode,
)
from hardware.virtual_bridge import (
    LOCKSTEP_PATIENCE_S,
    WATCHDOG_MS,
    FaultConfig,
    VirtualBridge,
    fault_table,
    parse_faults,
)


class RawHost:
    """A host that speaks the protocol by hand (no SerialLink), for the device's duties."""

    def __init__(self, bridge: VirtualBridge) -> None:
        self.bridge = bridge
        port = bridge.open()
        self.ser = serial.Serial(port, timeout=0.02)  # before boot: pyserial flushes on open
        bridge.start()
        d = bridge.desc
        self.dec = StreamDecoder(d.n_imus, d.n_motors, accept=DEVICE_TO_HOST)
        self.seq = 0
        self.frames: list = []

    def send(self, mode: CommandMode, targets_rad) -> int:
        t = tuple(int(round(x / URAD)) for x in targets_rad)
        seq = self.seq
        self.ser.write(encode(MotorCommandFrame(int(mode), t), seq))
        self.seq += 1
        return seq

    def pump(self, until=None, timeout: float = 2.0) -> list:
        """Read frames until ``until(frame)`` holds for one of them (or the timeout)."""
        deadline = time.monotonic() + timeout
        new: list = []
        while time.monotonic() < deadline:
            got = [f for _, f in self.dec.feed(self.ser.read(self.ser.in_waiting or 1))]
            new += got
            if until is not None and any(until(f) for f in got):
                break
        self.frames += new
        return new

    def tick(self, mode: CommandMode, targets) -> MotorStateFrame:
        """One lockstep period: send a command, return the MOTOR_STATE acknowledging it."""
        seq = self.send(mode, targets)
        new = self.pump(lambda f: isinstance(f, MotorStateFrame) and f.cmd_seq == seq)
        states = [f for f in new if isinstance(f, MotorStateFrame) and f.cmd_seq == seq]
        assert states, "no MOTOR_STATE acknowledged the command"
        return states[-1]

    def close(self) -> None:
        self.ser.close()
        self.bridge.stop()


@pytest.fixture
def host(desc):
    h = RawHost(VirtualBridge(desc, seed=3))
    yield h
    h.close()


def _angles(f: MotorStateFrame) -> np.ndarray:
    return np.asarray(f.positions_urad, float) * URAD


def test_boots_with_hello_then_holding(host, desc):
    new = host.pump(lambda f: isinstance(f, MotorStateFrame))
    assert isinstance(new[0], HelloFrame)  # HELLO first, at boot
    h = new[0]
    assert (h.version, h.n_imus, h.n_motors) == (PROTOCOL_VERSION, desc.n_imus, desc.n_motors)
    assert h.watchdog_ms == WATCHDOG_MS == 20
    assert h.target_limit_urad * URAD == pytest.approx(desc.motors.stroke, abs=1e-6)
    imu = host.bridge.sim.cfg.imu  # the scales are those of the plant's IMU model
    assert h.gyro_scale == pytest.approx(imu.gyro_lsb, rel=1e-7)
    assert h.accel_scale == pytest.approx(imu.accel_lsb, rel=1e-7)
    st = [f for f in new if isinstance(f, MotorStateFrame)][-1]
    assert all(s & MotorStatus.HOLDING and s & MotorStatus.ENABLED for s in st.status)


def test_track_is_ignored_until_a_hold_rearms(host, desc):
    host.pump(lambda f: isinstance(f, MotorStateFrame))
    target = np.full(desc.n_motors, 0.5)
    for _ in range(30):
        st = host.tick(CommandMode.TRACK, target)
    # Booted latched: the TRACKs were refused (with WATCHDOG_FIRED) and nothing moved.
    assert np.max(np.abs(_angles(st))) < 0.01
    assert all(s & MotorStatus.HOLDING for s in st.status)
    assert any(isinstance(f, FaultFrame) and f.code == FaultCode.WATCHDOG_FIRED
               for f in host.frames)
    host.tick(CommandMode.HOLD, np.zeros(desc.n_motors))
    assert not host.bridge.latched
    for _ in range(300):
        st = host.tick(CommandMode.TRACK, target)
    assert not any(s & MotorStatus.HOLDING for s in st.status)
    assert np.all(_angles(st) > 0.25)  # moving toward 0.5 rad


def test_out_of_range_command_is_refused_whole(host, desc):
    host.tick(CommandMode.HOLD, np.zeros(desc.n_motors))
    for _ in range(5):
        host.tick(CommandMode.TRACK, np.full(desc.n_motors, 0.2))
    bad = np.full(desc.n_motors, 0.2)
    bad[4] = desc.motors.stroke + 0.5  # inside the protocol's +-100 rad, beyond the device
    seq = host.send(CommandMode.TRACK, bad)
    new = host.pump(lambda f: isinstance(f, FaultFrame))
    faults = [f for f in host.frames if isinstance(f, FaultFrame)]
    assert [(f.code, f.unit) for f in faults] == [(FaultCode.COMMAND_OUT_OF_RANGE, 4)]
    assert host.bridge.commands_rejected == 1
    # MOTOR_STATE keeps reporting the last valid command.
    assert all(f.cmd_seq == seq - 1 for f in new if isinstance(f, MotorStateFrame))
    np.testing.assert_allclose(host.bridge._target, 0.2)  # never clamped, never applied


def test_device_watchdog_holds_after_20_ms_of_device_time(host, desc):
    host.tick(CommandMode.HOLD, np.zeros(desc.n_motors))
    target = np.full(desc.n_motors, 3.0)
    for _ in range(40):
        st = host.tick(CommandMode.TRACK, target)
    t_last = host.bridge.sim.time - host.bridge.period  # the last command's period began here
    moving = _angles(st)
    # The host goes quiet: the device's clock runs by itself and its watchdog fires.
    new = host.pump(lambda f: isinstance(f, FaultFrame), timeout=LOCKSTEP_PATIENCE_S + 2.0)
    fired = [f for f in new if isinstance(f, FaultFrame)]
    assert fired and fired[0].code == FaultCode.WATCHDOG_FIRED
    assert fired[0].detail == WATCHDOG_MS
    b = host.bridge
    assert b.watchdog_trips == 1 and b.latched and b.holding
    assert b.trip_times[0] - t_last == pytest.approx(WATCHDOG_MS * 1e-3, abs=1.5 * b.period)
    at_fire = b._hold_target.copy()
    new = host.pump(timeout=0.3)
    st = [f for f in new if isinstance(f, MotorStateFrame)][-1]
    assert all(s & MotorStatus.HOLDING for s in st.status)
    # Held where it was when the watchdog fired, far from the last target.
    np.testing.assert_allclose(_angles(st), at_fire, atol=0.05)
    assert np.all(_angles(st) < 3.0 - 1.0) and np.all(_angles(st) > moving - 0.05)


def test_device_watchdog_in_real_time_mode(desc):
    h = RawHost(VirtualBridge(desc, seed=1, lockstep=False))
    try:
        h.pump(lambda f: isinstance(f, MotorStateFrame))
        h.send(CommandMode.HOLD, np.zeros(desc.n_motors))
        for _ in range(50):
            h.send(CommandMode.TRACK, np.full(desc.n_motors, 1.0))
            time.sleep(0.002)
        new = h.pump(lambda f: isinstance(f, FaultFrame), timeout=2.0)
        fired = [f for f in new if isinstance(f, FaultFrame)]
        assert fired and fired[0].code == FaultCode.WATCHDOG_FIRED
        assert fired[0].detail >= WATCHDOG_MS
        assert h.bridge.latched and h.bridge.holding
    finally:
        h.close()


def test_dead_imus_are_reported_not_invented(host, desc):
    host.tick(CommandMode.HOLD, np.zeros(desc.n_motors))
    host.bridge.mute_imu = True
    for _ in range(120):
        host.tick(CommandMode.HOLD, np.zeros(desc.n_motors))
    late = host.frames[-400:]
    assert not any(isinstance(f, ImuSampleFrame) for f in late[50:])
    units = {f.unit for f in late if isinstance(f, FaultFrame)
             and f.code == FaultCode.IMU_NOT_RESPONDING}
    assert units == set(range(desc.n_imus))


def test_faults_table_is_strict():
    assert parse_faults(None, "x") == FaultConfig()
    assert not FaultConfig().active
    f = parse_faults({"imu_frame_loss": 0.05, "latency_s": 0.002, "disconnect_after_s": 3},
                     "exp.toml")
    assert f.imu_frame_loss == 0.05 and f.latency_s == 0.002 and f.disconnect_after_s == 3.0
    assert f.active
    with pytest.raises(ConfigError, match=r"exp.toml: key 'faults.frame_loss'"):
        parse_faults({"frame_loss": 0.1}, "exp.toml")
    with pytest.raises(ConfigError, match=r"faults.imu_frame_loss.*1\.5"):
        parse_faults({"imu_frame_loss": 1.5}, "exp.toml")
    with pytest.raises(ConfigError, match=r"faults.disconnect_after_s"):
        parse_faults({"disconnect_after_s": 0}, "exp.toml")
    assert fault_table(["jitter_s=0.001"]) == {"jitter_s": 0.001}
    with pytest.raises(ConfigError, match="KEY=NUMBER"):
        fault_table(["jitter_s"])
