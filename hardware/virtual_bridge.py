"""The bridge firmware emulated on a pseudo-terminal, over the MuJoCo plant.

:class:`VirtualBridge` opens a pseudo-terminal (``os.openpty``) and, in a
thread, plays the device of ``docs/protocol.md`` on its master side: it boots
latched (motors HOLDING), sends HELLO at boot and every second, streams
IMU_SAMPLE (every IMU at the IMU rate), MOTOR_STATE (every control period) and
HEARTBEAT (10 Hz), range-checks every MOTOR_COMMAND (an out-of-range one is
refused whole, with FAULT COMMAND_OUT_OF_RANGE), reports receive errors and
transmit overflows, and keeps the **device watchdog**: 20 ms without a valid
command holds the motors where they are, sends FAULT WATCHDOG_FIRED and
latches until a valid HOLD re-arms it. The slave side is a tty any serial
client opens by path (pyserial, ``screen``, ``tdcr bridge-check``).

Time, two modes:

- ``lockstep=True`` (``--backend virtual``): each MOTOR_COMMAND received
  advances the plant one control period, and that period's frames go out.
  The emulated device's clock stands still until the first command (it has
  sent HELLO and its boot MOTOR_STATE) and while it waits for the next one,
  so a run is deterministic and runs as fast as host and plant allow, whatever
  the load on the machine. When no command has come for
  ``LOCKSTEP_PATIENCE_S`` (0.5 s of wall time) the host is taken as gone: the
  device's clock runs by itself in real time, the last target still applied,
  and the watchdog, which counts device time since the last valid command,
  fires 20 ms later and holds the motors.
  :class:`VirtualRobot` waits after each command until the bridge has
  finished that period and every byte of it has been read
  (:meth:`VirtualBridge.wait_acked`): a Python-side barrier, not on the wire.
- ``lockstep=False`` (``python -m hardware.virtual_bridge``, ``tdcr
  bridge-check --port virtual``): the plant runs in real time at the control
  rate and commands only change its targets, like the real device.

Ground truth (motion capture) is not on the wire: the real mocap is a separate
system too. :class:`VirtualRobot` takes it from the plant out of band, as it
does payload changes and pushes.

Fault injection (the experiment's ``[faults]`` table, :func:`parse_faults`),
device to host only, seeded from the experiment seed:

- ``imu_frame_loss``: probability that an IMU_SAMPLE frame is lost after its
  sequence number was assigned (the host sees the gap);
- ``byte_corruption``: probability that a byte on the wire is corrupted
  (XOR with a random non-zero byte); the host's CRC and COBS checks drop the
  frames hit;
- ``latency_s`` and ``jitter_s``: every frame leaves ``latency_s`` plus a
  uniform ``[0, jitter_s]`` of device time after it was made, in order (a
  serial link does not reorder);
- ``disconnect_after_s``: after this much device time since boot the pty is
  closed, as if the USB cable were pulled.
"""

from __future__ import annotations

import argparse
import math
import os
import random
import select
import sys
import threading
import time
import tty
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from hardware.description import RobotDescription
from hardware.errors import LinkError
from hardware.messages import GroundTruth, MotorCommand, SensorFrame
from hardware.protocol import (
    HOST_TO_DEVICE,
    NO_INDEX,
    PROTOCOL_VERSION,
    URAD,
    CommandMode,
    FaultCode,
    FaultFrame,
    Frame,
    HeartbeatFrame,
    HelloFrame,
    ImuSampleFrame,
    MotorCommandFrame,
    MotorStateFrame,
    MotorStatus,
    StreamDecoder,
    encode,
)
from hardware.schema import Table
from hardware.serial_link import DEFAULT_BAUD, HELLO_TIMEOUT_S, WATCHDOG_S, SerialRobot
from hardware.sim.config import SimConfig, load_sim_config
from hardware.sim.plant import Push, SimRobot

Array = NDArray[np.float64]
T = TypeVar("T")

#: Device command watchdog announced in HELLO [ms].
WATCHDOG_MS = 20
#: Device transmit queue; beyond it whole frames are dropped (TX_OVERFLOW) [bytes].
TX_CAPACITY = 65536
#: Period of HEARTBEAT, fault reports and repeats [us of device time].
REPORT_US = 100_000
#: HELLO repetition period [us of device time].
HELLO_US = 1_000_000
#: IMU_NOT_RESPONDING after this many missed sample periods [-].
IMU_SILENT_PERIODS = 5
#: Current scale announced in HELLO (the plant models no motor current) [A per count].
CURRENT_SCALE = 0.001
#: Lockstep: how long the device waits for the next command before its clock
#: runs by itself (real time, watchdog counting) [s of wall time].
LOCKSTEP_PATIENCE_S = 0.5
#: How long a host waits for the bridge to finish a lockstep period [s].
ACK_TIMEOUT_S = 5.0
_MASK32 = 0xFFFFFFFF


# --------------------------------------------------------------------------- faults


@dataclass(frozen=True)
class FaultConfig:
    """Faults injected on the device-to-host direction (all off by default).

    Attributes:
        imu_frame_loss: Probability of losing each IMU_SAMPLE frame [-].
        byte_corruption: Probability of corrupting each byte [-].
        latency_s: Delay of every frame [s of device time].
        jitter_s: Extra uniform delay in ``[0, jitter_s]`` [s].
        disconnect_after_s: Close the port after this much device time since
            boot [s], or None.
    """

    imu_frame_loss: float = 0.0
    byte_corruption: float = 0.0
    latency_s: float = 0.0
    jitter_s: float = 0.0
    disconnect_after_s: float | None = None

    @property
    def active(self) -> bool:
        """Whether any fault is on."""
        return self != FaultConfig()


def parse_faults(raw: Mapping[str, Any] | None, source: str) -> FaultConfig:
    """Read an experiment's ``[faults]`` table strictly.

    Args:
        raw: The raw table (``exp.extra["faults"]``), or None.
        source: File it came from, for messages.

    Returns:
        The faults (all off for None).

    Raises:
        ConfigError: Naming the key, value and allowed range, or an unknown key.
    """
    if raw is None:
        return FaultConfig()
    t = Table(raw, source, "faults")
    cfg = FaultConfig(
        imu_frame_loss=t.number("imu_frame_loss", 0.0, lo=0.0, hi=0.99),
        byte_corruption=t.number("byte_corruption", 0.0, lo=0.0, hi=0.1),
        latency_s=t.number("latency_s", 0.0, lo=0.0, hi=1.0),
        jitter_s=t.number("jitter_s", 0.0, lo=0.0, hi=1.0),
        disconnect_after_s=(t.number("disconnect_after_s", lo=0.0, lo_open=True, hi=1e6)
                            if t.has("disconnect_after_s") else None),
    )
    t.finish()
    return cfg


# --------------------------------------------------------------------------- bridge


class VirtualBridge:
    """The bridge firmware on a pseudo-terminal, driving a :class:`SimRobot`.

    Args:
        desc: The robot description.
        sim_config: Plant configuration (default ``config/sim.toml``).
        seed: Seed of the plant (IMU and mocap noise) and of the faults [-].
        faults: Faults to inject.
        lockstep: One control period per command (see the module docstring),
            or real time.
        clock_offset_us: Device clock at plant time 0 [us] (e.g. near 2^32 to
            exercise the host's unwrapping).
        version: Protocol version announced in HELLO (another one emulates an
            incompatible firmware) [-].
        hello_period_s: HELLO repetition period [s] (1 s in the protocol).

    Attributes:
        port: Path of the slave side, once :meth:`open` ran.
        sim: The plant.
        hello: The HELLO announced.
        mute_imu: While True no IMU sample is sent (emulates dead IMUs; the
            device reports IMU_NOT_RESPONDING).
        commands_valid: Valid MOTOR_COMMANDs received [-].
        commands_rejected: MOTOR_COMMANDs refused for a target out of range [-].
        modes: Mode of every valid command, in order (for tests) [-].
        watchdog_trips: Device watchdog trips [-].
        imu_frames_lost: IMU frames removed by ``imu_frame_loss`` [-].
        bytes_corrupted: Bytes corrupted by ``byte_corruption`` [-].
        tx_dropped: Frames dropped because the transmit queue was full [-].
        latched: Whether the watchdog is latched (motors held until a HOLD).
        holding: Whether the motors hold (latched, or in HOLD mode).
        disconnected: Whether the pty was closed (fault or stop).
        error: What stopped the bridge thread, if it failed.
    """

    def __init__(self, desc: RobotDescription, sim_config: SimConfig | None = None,
                 seed: int = 0, faults: FaultConfig | None = None, *, lockstep: bool = True,
                 clock_offset_us: int = 0, version: int = PROTOCOL_VERSION,
                 hello_period_s: float = HELLO_US * 1e-6) -> None:
        self.desc = desc
        self.sim = SimRobot(desc, sim_config, seed)
        self.faults = faults if faults is not None else FaultConfig()
        self.lockstep = lockstep
        self.clock_offset_us = int(clock_offset_us)
        cfg = self.sim.cfg
        self.period = cfg.integration.control_period
        self.limit_urad = int(math.floor(desc.motors.stroke / URAD + 1e-6))
        self.hello = HelloFrame(
            version, desc.n_imus, desc.n_motors, int(round(cfg.imu.rate_hz)),
            int(round(1.0 / self.period)), WATCHDOG_MS, self.limit_urad,
            float(np.float32(cfg.imu.accel_lsb)), float(np.float32(cfg.imu.gyro_lsb)),
            float(np.float32(CURRENT_SCALE)))
        self._version = version
        self._hello_us = max(1, int(round(hello_period_s * 1e6)))
        self._inv_acc = 1.0 / self.hello.accel_scale
        self._inv_gyro = 1.0 / self.hello.gyro_scale
        self.port: str | None = None
        self.mute_imu = False
        self.commands_valid = 0
        self.commands_rejected = 0
        self.modes: list[int] = []
        self.watchdog_trips = 0
        self.imu_frames_lost = 0
        self.bytes_corrupted = 0
        self.tx_dropped = 0
        self.latched = True  # boots as if the watchdog had fired
        self.holding = True
        self.disconnected = False
        self.error: BaseException | None = None
        self._rng = random.Random(int(seed) * 7919 + 104729)
        self._corrupt_in = self._skip() if self.faults.byte_corruption > 0.0 else -1
        self._delayed: deque[tuple[float, bytes]] = deque()
        self._last_release = 0.0
        self._master = -1
        self._slave = -1
        self._wake_r = -1
        self._wake_w = -1
        self._thread: threading.Thread | None = None
        self._stop = False
        self._cond = threading.Condition()
        self._calls: deque[tuple[Callable[[], Any], list[Any], threading.Event]] = deque()
        self._truth: list[GroundTruth] = []
        self._truth_lock = threading.Lock()
        self._dec = StreamDecoder(desc.n_imus, desc.n_motors, accept=HOST_TO_DEVICE)
        self._tx = bytearray()
        self._seq = 0
        self._acked = 0
        self._queued_total = 0
        self._ack_bytes = 0
        self._ack_plant_t = 0.0
        self._n = desc.n_motors
        self._target = np.zeros(self._n)
        self._hold_target = np.zeros(self._n)
        self._encoder = np.zeros(self._n)
        self._cmd_seq = 0
        self._last_cmd_wall = -math.inf
        self._last_any_cmd = -math.inf
        self._last_cmd_us: int | None = None
        self.trip_times: list[float] = []
        self._host_hb_us = 0
        self._next_hb_us = 0
        self._next_hello_us = 0
        self._next_report_us = 0
        self._next_wd_repeat_us = 0
        self._next_imu_fault_us = 0
        self._last_imu_us = [0] * desc.n_imus
        self._rx_reported = 0
        self._tx_reported = 0
        self._t_cmd = 0.0

    # ----------------------------------------------------------------- life cycle
    def open(self) -> str:
        """Create the pseudo-terminal and build the plant (the device is not booted yet).

        Returns:
            The path a host opens.
        """
        if self.port is not None:
            return self.port
        m, s = os.openpty()
        tty.setraw(s)  # no line discipline: bytes pass unchanged
        os.set_blocking(m, False)
        self._master, self._slave = m, s
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        self.port = os.ttyname(s)
        self.sim.connect()
        self._encoder = self.sim.motors.encoder()
        self._hold_target = self._encoder.copy()
        self._target = self._encoder.copy()
        return self.port

    def start(self) -> str:
        """Boot the device: HELLO, then the streams (opens the pty first if needed).

        Returns:
            The path a host opens.
        """
        port = self.open()
        if self._thread is None:
            self._stop = False
            self._thread = threading.Thread(target=self._run, name="tdcr-virtual-bridge",
                                            daemon=True)
            self._thread.start()
        return port

    def stop(self) -> None:
        """Stop the device and close the pty. Safe to call twice."""
        self._stop = True
        self._wake()
        th = self._thread
        if th is not None and th is not threading.current_thread():
            th.join(timeout=5.0)
        self._thread = None
        self._close_fds()

    def __enter__(self) -> VirtualBridge:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ----------------------------------------------------------------- host-side access
    def call(self, fn: Callable[..., T], *args: Any) -> T:
        """Run ``fn(*args)`` in the bridge thread between two periods (plant access).

        Raises:
            LinkError: If the bridge stopped or does not answer.
        """
        if self._thread is None or not self._thread.is_alive():
            if self.disconnected or self.error is not None:
                raise LinkError("the virtual bridge has stopped")
            return fn(*args)
        box: list[Any] = []
        done = threading.Event()
        self._calls.append((lambda: fn(*args), box, done))
        self._wake()
        if not done.wait(ACK_TIMEOUT_S):
            raise LinkError("the virtual bridge did not answer a plant call")
        if box and isinstance(box[0], BaseException):
            raise box[0]
        return box[0] if box else None  # type: ignore[return-value]

    def take_truth(self) -> list[GroundTruth]:
        """Motion-capture truth since the previous call (plant time)."""
        with self._truth_lock:
            out, self._truth = self._truth, []
        return out

    def wait_acked(self, n: int, timeout: float = ACK_TIMEOUT_S) -> tuple[int, float] | None:
        """Wait until ``n`` commands have been handled (lockstep).

        Args:
            n: Commands the host has sent [-].
            timeout: How long to wait [s].

        Returns:
            (bytes queued for the wire up to that period, plant time after it
            [s]), or None if the bridge stopped or did not answer in time.
        """
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._acked < n:
                if self.disconnected or self._stop:
                    return None
                left = deadline - time.monotonic()
                if left <= 0.0:
                    return None
                self._cond.wait(left)
            return self._ack_bytes, self._ack_plant_t

    # ----------------------------------------------------------------- the device
    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as exc:  # noqa: BLE001 - reported to the host via error
            self.error = exc
        finally:
            self._close_fds()

    def _loop(self) -> None:
        m = self._master
        period = self.period
        wd = WATCHDOG_MS * 1e-3
        lockstep = self.lockstep
        # Lockstep: the clock stands still until the first command, and while the
        # next command comes within LOCKSTEP_PATIENCE_S.
        paused = lockstep
        next_due = time.monotonic()
        hello_every = self._hello_us * 1e-6
        next_hello = next_due  # while the clock waits for a first command: wall time
        booted = False
        while not self._stop:
            while self._calls:
                self._run_call(*self._calls.popleft())
            now = time.monotonic()
            if not booted or (lockstep and self._last_any_cmd == -math.inf
                              and now >= next_hello):
                # Boot; in lockstep repeated (wall clock) until the first command starts
                # the device's clock, which then sends HELLO itself.
                self._emit(self.hello)
                self._emit(self._state_frame(self._now_us(), self._target))
                self._next_hello_us = self._now_us() + self._hello_us
                next_hello = now + hello_every
                booted = True
                self._flush()
            if paused:
                timeout = min(self._last_any_cmd + LOCKSTEP_PATIENCE_S - now,
                              next_hello - now if self._last_any_cmd == -math.inf
                              else LOCKSTEP_PATIENCE_S)
            else:
                timeout = next_due - now
            if not lockstep and not self.latched:
                timeout = min(timeout, self._last_cmd_wall + wd - now)
            r, w, _ = select.select([m, self._wake_r], [m] if self._tx else [], [],
                                    max(0.0, timeout))
            if self._wake_r in r:
                try:
                    os.read(self._wake_r, 4096)
                except BlockingIOError:
                    pass
            if m in r:
                try:
                    data = os.read(m, 65536)
                except (BlockingIOError, InterruptedError):
                    data = b""
                except OSError:
                    data = b""  # EIO: no host has the slave open; nothing to read
                if data:
                    now = time.monotonic()
                    for seq, f in self._dec.feed(data):
                        if isinstance(f, MotorCommandFrame):
                            self._last_any_cmd = now
                            self._on_command(seq, f, now)
                            if self.disconnected:
                                return
                        elif isinstance(f, HeartbeatFrame):
                            self._host_hb_us = f.time_us
            if self._stop or self.disconnected:
                return
            if self._tx:
                self._flush()
            now = time.monotonic()
            if not lockstep and not self.latched and now - self._last_cmd_wall >= wd:
                self._fire()
            was_paused = paused
            paused = lockstep and (self._last_any_cmd == -math.inf
                                   or now - self._last_any_cmd < LOCKSTEP_PATIENCE_S)
            if paused:
                continue
            if was_paused:
                next_due = now  # the host went quiet: from now on the device runs by itself
            steps = 0
            while next_due <= now and steps < 20:
                self._step()
                if self.disconnected:
                    return
                next_due += period
                steps += 1
            if now - next_due > 0.2:
                next_due = now  # fell far behind real time: do not burst forever
            if self._tx:
                self._flush()

    def _run_call(self, fn: Callable[[], Any], box: list[Any], done: threading.Event) -> None:
        try:
            box.append(fn())
        except BaseException as exc:  # noqa: BLE001 - handed back to the caller
            box.append(exc)
        done.set()

    def _on_command(self, seq: int, f: MotorCommandFrame, now: float) -> None:
        lim = self.limit_urad
        bad = next((i for i, v in enumerate(f.targets_urad) if not -lim <= v <= lim), None)
        if bad is not None:
            # Refused whole (never clamped) and does not feed the watchdog.
            self.commands_rejected += 1
            self._fault(FaultCode.COMMAND_OUT_OF_RANGE, bad, 0)
        else:
            self.commands_valid += 1
            self.modes.append(f.mode)
            self._cmd_seq = seq
            if f.mode == CommandMode.HOLD:
                self._last_cmd_wall = now
                self._last_cmd_us = self._now_us()
                self.latched = False
                if not self.holding:
                    self.holding = True
                    self._hold_target = self._encoder.copy()
            elif self.latched:
                # Ignored until a HOLD re-arms; the fault repeats while TRACKs come.
                if self._now_us() >= self._next_wd_repeat_us:
                    self._report_watchdog()
            else:
                self._last_cmd_wall = now
                self._last_cmd_us = self._now_us()
                self.holding = False
                self._target = np.asarray(f.targets_urad, dtype=float) * URAD
        if self.lockstep:
            self._step()
            with self._cond:
                self._acked += 1
                self._ack_bytes = self._queued_total
                self._ack_plant_t = self.sim.time
                self._cond.notify_all()
            self._flush()

    def _fire(self) -> None:
        self.latched = True
        self.holding = True
        self._hold_target = self._encoder.copy()
        self.watchdog_trips += 1
        self.trip_times.append(self.sim.time)
        self._report_watchdog()

    def _report_watchdog(self) -> None:
        now_us = self._now_us()
        if self._last_cmd_us is None:
            ms = 65535
        elif self.lockstep:
            ms = min(65535, (now_us - self._last_cmd_us) // 1000)
        else:
            ms = min(65535, int((time.monotonic() - self._last_cmd_wall) * 1e3))
        self._fault(FaultCode.WATCHDOG_FIRED, NO_INDEX, ms)
        self._next_wd_repeat_us = now_us + REPORT_US

    def _now_us(self) -> int:
        return int(round(self.sim.time * 1e6)) + self.clock_offset_us

    def _step(self) -> None:
        """Advance the plant one control period and send its frames."""
        sim = self.sim
        tgt = self._hold_target if self.holding else self._target
        self._t_cmd += self.period
        sim.write(MotorCommand(self._t_cmd, tgt))
        fr = sim.read()
        self._encoder = fr.motor_angles
        off = self.clock_offset_us
        now_us = self._now_us()
        if (self.lockstep and not self.latched and self._last_cmd_us is not None
                and now_us - self._last_cmd_us >= WATCHDOG_MS * 1000):
            self._fire()  # device time without a valid command (lockstep clock)
        if self.mute_imu:
            if now_us >= self._next_imu_fault_us:
                for i in range(self.desc.n_imus):
                    silent = now_us - self._last_imu_us[i]
                    if silent > IMU_SILENT_PERIODS * 1e6 / self.hello.imu_rate_hz:
                        self._fault(FaultCode.IMU_NOT_RESPONDING, i, min(65535, silent // 1000))
                self._next_imu_fault_us = now_us + REPORT_US
        else:
            ia, ig = self._inv_acc, self._inv_gyro
            for s in fr.imu:
                t_us = int(round(s.t * 1e6)) + off
                self._last_imu_us[s.imu] = t_us
                self._emit(ImuSampleFrame(t_us & _MASK32, s.imu, _counts(s.acc, ia),
                                          _counts(s.gyro, ig)), imu=True)
        self._emit(self._state_frame(now_us, tgt))
        if fr.truth:
            with self._truth_lock:
                self._truth.extend(fr.truth)
        if now_us >= self._next_hb_us:
            self._emit(HeartbeatFrame(now_us & _MASK32, self._host_hb_us))
            self._next_hb_us = now_us + REPORT_US
        if now_us >= self._next_hello_us:
            self._emit(self.hello)
            self._next_hello_us = now_us + self._hello_us
        if now_us >= self._next_report_us:
            rej = self._dec.rejected
            if rej > self._rx_reported:
                n_rej = min(65535, rej - self._rx_reported)
                self._fault(FaultCode.RX_FRAME_ERRORS, NO_INDEX, n_rej)
                self._rx_reported = rej
            if self.tx_dropped > self._tx_reported:
                self._fault(FaultCode.TX_OVERFLOW, NO_INDEX,
                            min(65535, self.tx_dropped - self._tx_reported))
                self._tx_reported = self.tx_dropped
            self._next_report_us = now_us + REPORT_US
        if self._delayed:
            self._release(sim.time)
        dis = self.faults.disconnect_after_s
        if dis is not None and sim.time >= dis:
            self._flush()
            self._disconnect()

    def _state_frame(self, now_us: int, tgt: Array) -> MotorStateFrame:
        status = int(MotorStatus.ENABLED) | (int(MotorStatus.HOLDING) if self.holding else 0)
        lim = self.limit_urad
        pos = tuple([int(round(x / URAD)) for x in self._encoder.tolist()])
        st = tuple([status | (int(MotorStatus.AT_LIMIT) if abs(x) / URAD >= lim - 0.5 else 0)
                    for x in tgt.tolist()])
        return MotorStateFrame(now_us & _MASK32, self._cmd_seq, pos, (0,) * self._n, st)

    def _fault(self, code: FaultCode, unit: int, detail: int) -> None:
        self._emit(FaultFrame(self._now_us() & _MASK32, int(code), unit, int(detail)))

    def _emit(self, frame: Frame, imu: bool = False) -> None:
        """Assign a sequence number, encode, and pass the frame through the faults."""
        seq = self._seq
        self._seq = (seq + 1) & 0xFFFF
        if self._version != PROTOCOL_VERSION and isinstance(frame, HelloFrame):
            data = _raw_hello(frame, seq)
        else:
            data = encode(frame, seq)
        fc = self.faults
        if imu and fc.imu_frame_loss > 0.0 and self._rng.random() < fc.imu_frame_loss:
            self.imu_frames_lost += 1
            return
        if self._corrupt_in >= 0:
            data = self._corrupt(data)
        if (fc.latency_s > 0.0 or fc.jitter_s > 0.0) and self._last_any_cmd > -math.inf:
            rel = self.sim.time + fc.latency_s + fc.jitter_s * self._rng.random()
            rel = max(rel, self._last_release)  # FIFO: a serial link does not reorder
            self._last_release = rel
            self._delayed.append((rel, data))
            return
        self._queue(data)

    def _release(self, t: float) -> None:
        d = self._delayed
        while d and d[0][0] <= t + 1e-9:
            self._queue(d.popleft()[1])

    def _queue(self, data: bytes) -> None:
        if len(self._tx) + len(data) > TX_CAPACITY:
            self.tx_dropped += 1  # whole frames only; the host sees the seq gap
            return
        self._tx += data
        self._queued_total += len(data)

    def _skip(self) -> int:
        """Bytes until the next corrupted one (geometric)."""
        p = self.faults.byte_corruption
        u = self._rng.random()
        return int(math.log(1.0 - u) / math.log(1.0 - p))

    def _corrupt(self, data: bytes) -> bytes:
        n = len(data)
        if self._corrupt_in >= n:
            self._corrupt_in -= n
            return data
        buf = bytearray(data)
        i = self._corrupt_in
        while i < n:
            buf[i] ^= self._rng.randrange(1, 256)
            self.bytes_corrupted += 1
            i += 1 + self._skip()
        self._corrupt_in = i - n
        return bytes(buf)

    def _flush(self) -> None:
        if not self._tx or self._master < 0:
            return
        try:
            n = os.write(self._master, self._tx)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            return  # nobody reads yet; the queue fills and overflows frame by frame
        del self._tx[:n]

    def _wake(self) -> None:
        if self._wake_w >= 0:
            try:
                os.write(self._wake_w, b"x")
            except OSError:
                pass

    def _disconnect(self) -> None:
        self.disconnected = True
        self._close_fds()

    def _close_fds(self) -> None:
        with self._cond:
            self.disconnected = True
            for name in ("_master", "_slave", "_wake_r", "_wake_w"):
                fd = getattr(self, name)
                if fd >= 0:
                    try:
                        os.close(fd)
                    except OSError:
                        pass
                    setattr(self, name, -1)
            self._cond.notify_all()


def _counts(v: tuple[float, float, float], inv_scale: float) -> tuple[int, int, int]:
    """SI values to int16 counts, saturating like the sensor."""
    out = []
    for x in v:
        c = int(round(x * inv_scale)) if math.isfinite(x) else 0
        out.append(32767 if c > 32767 else -32768 if c < -32768 else c)
    return out[0], out[1], out[2]


def _raw_hello(f: HelloFrame, seq: int) -> bytes:
    """A HELLO of any version (``encode`` refuses versions other than this one)."""
    import struct

    from hardware.protocol import encode_raw

    payload = struct.pack("<HBBHHHifff", *f)
    return encode_raw(0x01, seq, payload)


# --------------------------------------------------------------------------- robot


class VirtualRobot(SerialRobot):
    """``--backend virtual``: a :class:`VirtualBridge` reached through pyserial.

    Everything goes over the real serial path (pty, pyserial, codec, reader
    thread, watchdogs); the bridge runs in lockstep, and :meth:`read` first
    waits until the bridge has finished the period of the last command and
    every byte of it has been read. Truth, payloads and pushes reach the plant
    out of band.

    Args:
        desc: The robot description.
        sim_config: Plant configuration.
        seed: Seed of the plant and the faults [-].
        faults: Faults the bridge injects.
        baud: Baud rate given to pyserial (a pty ignores it) [bit/s].
        clock_offset_us: Device clock at plant time 0 [us].
    """

    lockstep = True

    def __init__(self, desc: RobotDescription, sim_config: SimConfig | None = None,
                 seed: int = 0, faults: FaultConfig | None = None, baud: int = DEFAULT_BAUD,
                 clock_offset_us: int = 0) -> None:
        super().__init__(desc, "virtual", baud, hello_timeout_s=HELLO_TIMEOUT_S,
                         watchdog_s=WATCHDOG_S)
        self.bridge = VirtualBridge(desc, sim_config, seed, faults,
                                    clock_offset_us=clock_offset_us)
        self._plant_epoch = 0.0
        self._ack_plant_t = 0.0

    def connect(self) -> None:
        """Open the pty, connect pyserial to it, boot the bridge, handshake.

        Raises:
            LinkError: If the handshake fails.
        """
        self.port = self.bridge.open()
        self._open_link(self.port)
        try:
            self.bridge.start()  # after pyserial opened (it flushes input on open)
            self._handshake()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Hold, close the port and stop the bridge. Safe to call twice."""
        super().close()
        self.bridge.stop()

    def _sync(self) -> None:
        link = self.link
        assert link is not None
        got = self.bridge.wait_acked(link.commands_sent)
        if got is None:
            # The bridge stopped (disconnect fault, failure): the reader sees the port go.
            link.wait_bytes(1 << 62, 0.5)
            if self.bridge.error is not None:
                raise LinkError(f"the virtual bridge failed: {self.bridge.error}")
            link._raise_failure()
            raise LinkError(f"virtual bridge at {self.port} stopped answering")
        total, self._ack_plant_t = got
        if not link.wait_bytes(total, 5.0):
            link._raise_failure()
            raise LinkError(f"virtual bridge at {self.port}: {total - link.bytes_in} bytes "
                            "of the last period never arrived")

    def _epoch_now(self) -> int:
        ep = super()._epoch_now()
        # The host's unwrapped device clock is plant us + offset + k 2^32, k fixed by the
        # first frame it saw; the bridge's own clock gives k (exact even if it is running).
        b = self.bridge
        k = round((ep - b._now_us()) / 2**32)
        self._plant_epoch = (ep - k * 2**32 - b.clock_offset_us) * 1e-6
        return ep

    def read(self) -> SensorFrame:
        """The frames of the last period (waits for them), with out-of-band truth.

        Raises:
            LinkError: If the port vanished or the bridge stopped.
        """
        self._link()
        self._sync()
        return super().read()

    def _truth(self) -> tuple[GroundTruth, ...]:
        ep = self._plant_epoch
        return tuple([GroundTruth(gt.t - ep, gt.tip, gt.disks) for gt in self.bridge.take_truth()
                      if gt.t >= ep])

    # Out-of-band plant access, like the sim backend (the loop looks these up).
    def set_payload(self, kg: float) -> None:
        """Change the tip payload [kg] (out of band)."""
        self.bridge.call(self.bridge.sim.set_payload, kg)

    def push(self, disk: int, force_n: Array | tuple[float, float, float], start_s: float,
             duration_s: float) -> Push:
        """Schedule a push (times in seconds since the first read) [N, s]."""
        return self.bridge.call(self.bridge.sim.push, disk, force_n,
                                start_s + self._plant_epoch, duration_s)

    def truth(self) -> GroundTruth:
        """Exact current poses (out of band), time since the first read."""
        gt = self.bridge.call(self.bridge.sim.truth)
        return GroundTruth(gt.t - self._plant_epoch, gt.tip, gt.disks)


# --------------------------------------------------------------------------- standalone


def main(argv: list[str] | None = None) -> int:
    """``python -m hardware.virtual_bridge``: a real-time emulated bridge on a pty.

    Prints the port, then runs until Ctrl-C (or ``--seconds``); connect with
    ``tdcr bridge-check --port P`` or ``tdcr run ... --backend serial --port P``.
    """
    from hardware.description import load_description

    p = argparse.ArgumentParser(prog="python -m hardware.virtual_bridge",
                                description="The bridge firmware emulated on a pseudo-terminal.")
    p.add_argument("--seconds", type=float, default=None, help="stop after this long [s]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fault", action="append", default=[], metavar="KEY=VALUE",
                   help="inject a fault, e.g. imu_frame_loss=0.05 (see [faults])")
    args = p.parse_args(argv)
    try:
        faults = parse_faults(fault_table(args.fault), "--fault")
        bridge = VirtualBridge(load_description(), load_sim_config(), args.seed, faults,
                               lockstep=False)
        print(bridge.start(), flush=True)
        t_end = math.inf if args.seconds is None else time.monotonic() + args.seconds
        while time.monotonic() < t_end and not bridge.disconnected:
            time.sleep(0.05)
    except KeyboardInterrupt:
        pass
    except LinkError as exc:
        print(f"virtual bridge: error: {exc}", file=sys.stderr)
        return 2
    bridge.stop()
    return 0


def fault_table(items: list[str]) -> dict[str, Any] | None:
    """``KEY=VALUE`` strings as a raw ``[faults]`` table (values as numbers).

    Raises:
        ConfigError: If an item is not KEY=NUMBER.
    """
    from hardware.errors import ConfigError

    if not items:
        return None
    out: dict[str, Any] = {}
    for it in items:
        key, sep, val = it.partition("=")
        try:
            if not sep:
                raise ValueError
            out[key.strip()] = float(val)
        except ValueError:
            raise ConfigError("--fault", key.strip() or it, val or it, "KEY=NUMBER") from None
    return out


if __name__ == "__main__":
    sys.exit(main())
