"""The pyserial backend of the robot interface: the host side of the bridge link.

:class:`SerialLink` owns the port: it opens it (a bad port gives one
:class:`~hardware.errors.LinkError` line naming the port and the cause), runs a
reader thread that decodes the byte stream (:class:`hardware.protocol.StreamDecoder`)
into a bounded queue, stamps every frame with the host's monotonic clock beside
the device's own time, counts sequence gaps (frames lost on the link) and the
IMU samples missing from each IMU's stream, and keeps the latest MOTOR_STATE.

:class:`SerialRobot` is the :class:`~hardware.interface.Robot` on top of it:

- ``connect`` waits for HELLO, checks the protocol version and the IMU and
  motor counts against the robot description, waits for the first MOTOR_STATE
  and leaves the device as it booted: latched, motors held
  (``docs/protocol.md`` section 6). The first ``write`` re-arms it with HOLD
  and the next ones TRACK, so nothing is armed (and no watchdog can trip)
  while the application builds its controller.
- ``read`` is non-blocking: it drains the queue into a :class:`SensorFrame`.
  Times are seconds of device time since the first ``read`` (what came before
  it is the hand-over and is discarded); the host receive time of each sample
  is kept in :attr:`SerialRobot.host_times`. ``dropped`` counts the IMU samples
  found missing since the previous read.
- ``write`` clamps (stroke, and the device's announced target limit) and sends
  MOTOR_COMMAND. The **host watchdog**: if no IMU frame has arrived for 20 ms,
  ``write`` sends HOLD instead (so the motors are held within one tick),
  counts the trip and records a :class:`LinkEvent`; TRACK resumes one tick
  after the IMU stream is back. A device watchdog trip (FAULT
  WATCHDOG_FIRED) is counted too and answered with a re-arming HOLD.
- A port that vanishes (the reader or a write fails) raises ``LinkError``
  from the next ``read``/``write``; the control loop then ends the run with
  its recording and a partial report.

Sequence numbers are shared by every frame type of a direction, so a gap says
how many frames were lost but not which; each IMU's own time stamps (one every
1/imu_rate_hz) say which IMU samples they were. Both are counted.
"""

from __future__ import annotations

import errno
import math
import threading
import time
from collections import deque
from typing import Any, NamedTuple

import numpy as np
import serial
from numpy.typing import NDArray

from hardware.description import RobotDescription
from hardware.errors import LinkError
from hardware.interface import Robot
from hardware.messages import GroundTruth, ImuSample, MotorCommand, SensorFrame
from hardware.protocol import (
    DEVICE_TO_HOST,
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
    ProtocolError,
    StreamDecoder,
    encode,
)

Array = NDArray[np.float64]

#: Host watchdog: no IMU frame for this long holds the motors [s].
WATCHDOG_S = 0.020
#: How long to wait for HELLO (the device repeats it every second) [s].
HELLO_TIMEOUT_S = 2.5
#: How long to wait for the first MOTOR_STATE after HELLO [s].
STATE_TIMEOUT_S = 1.0
#: Host HEARTBEAT period (docs/protocol.md section 4.5) [s].
HEARTBEAT_PERIOD_S = 0.1
#: Reader wake-up period when nothing arrives (to notice a stop) [s].
READ_TIMEOUT_S = 0.05
#: A write that cannot be handed to the OS within this is a dead link [s].
WRITE_TIMEOUT_S = 0.5
#: Samples held between two reads before the oldest are dropped (and counted) [s].
QUEUE_SECONDS = 10.0
#: Default baud rate: 3 Mbaud (docs/protocol.md section 9; ignored by USB CDC) [bit/s].
DEFAULT_BAUD = 3_000_000

_MASK32 = 0xFFFFFFFF
_HALF32 = 0x80000000


class LinkEvent(NamedTuple):
    """Something the link reports (a watchdog, a device fault, a lost port).

    Attributes:
        t: Host time since the port was opened [s].
        kind: Short name, e.g. ``host_watchdog``, ``device_fault``.
        detail: One readable line.
    """

    t: float
    kind: str
    detail: str


def describe_open_error(port: str, exc: BaseException) -> str:
    """One line saying why ``port`` could not be opened.

    Args:
        port: The port as given.
        exc: What pyserial (or the OS) raised.
    """
    code = getattr(exc, "errno", None)
    text = str(exc)
    if code is None:  # pyserial wraps some OS errors without errno, e.g. "(25, '...')"
        for c in (errno.ENOTTY, errno.ENOENT, errno.EACCES, errno.EBUSY, errno.EIO):
            if f"({c}," in text or f"[Errno {c}]" in text:
                code = c
                break
    if code == errno.ENOENT:
        cause = "no such device (is it plugged in? 'tdcr ports' lists the serial ports)"
    elif code in (errno.EACCES, errno.EPERM):
        cause = ("permission denied (on Linux add your user to the 'dialout' group, "
                 "then log in again)")
    elif code == errno.ENOTTY:
        cause = "not a serial device (the path is not a tty)"
    elif code == errno.EISDIR:
        cause = "is a directory, not a serial device"
    elif code == errno.EBUSY:
        cause = "busy (another program has it open)"
    elif code == errno.EIO:
        cause = "input/output error (the device is not responding)"
    elif isinstance(exc, ValueError):
        cause = f"invalid setting: {text}"
    else:
        cause = text or type(exc).__name__
    return f"cannot open serial port {port}: {cause}"


def open_port(port: str, baud: int, *, timeout: float = READ_TIMEOUT_S,
              write_timeout: float = WRITE_TIMEOUT_S) -> serial.SerialBase:
    """Open a serial port (a path, or a pyserial URL such as ``socket://host:port``).

    Args:
        port: Device path or URL.
        baud: Baud rate [bit/s] (ignored by USB CDC and pseudo-terminals).
        timeout: Read timeout [s].
        write_timeout: Write timeout [s].

    Returns:
        The open port.

    Raises:
        LinkError: One line naming the port and the cause (missing, permission,
            not a tty, busy, bad setting).
    """
    if not port:
        raise LinkError("no serial port given (--port P; 'tdcr ports' lists them)")
    try:
        if "://" in port:
            return serial.serial_for_url(port, baudrate=baud, timeout=timeout,
                                         write_timeout=write_timeout)
        return serial.Serial(port, baud, timeout=timeout, write_timeout=write_timeout)
    except (serial.SerialException, OSError, ValueError) as exc:
        raise LinkError(describe_open_error(port, exc)) from None


class _Unwrap:
    """Unwraps the device's u32 microsecond clock (small backward steps allowed)."""

    def __init__(self) -> None:
        self.last_raw: int | None = None
        self.last = 0
        self.latest = 0  # largest unwrapped value seen

    def __call__(self, raw: int) -> int:
        if self.last_raw is None:
            v = raw
        else:
            d = (raw - self.last_raw) & _MASK32
            if d >= _HALF32:
                d -= 1 << 32
            v = self.last + d
        self.last_raw = raw
        self.last = v
        if v > self.latest:
            self.latest = v
        return v


class SerialLink:
    """The serial port, its reader thread and its counters.

    Args:
        port: Device path or pyserial URL.
        baud: Baud rate [bit/s].
        n_imus: IMUs the host expects (the robot description) [-].
        n_motors: Motors the host expects [-].
        hello_timeout_s: How long :meth:`wait_hello` waits [s].

    Attributes:
        hello: The device's HELLO once received.
        failure: Why the link died (port vanished, read error), or None.
        state: Latest MOTOR_STATE (unwrapped device time [us], frame), or None.
        last_imu_rx: Host monotonic time of the last IMU frame [s].
        frames_lost: Frames missing per the sequence numbers [-].
        seq_jumps: Sequence steps backwards or beyond half the range (a device
            restart or duplicated data) [-].
        imu_frames: IMU_SAMPLE frames received, per IMU [-].
        imu_missing: IMU samples missing per the IMU's time stamps, per IMU [-].
        state_frames: MOTOR_STATE frames received [-].
        state_missing: MOTOR_STATE frames missing per their time stamps [-].
        queue_overflow: IMU samples dropped because reads did not keep up [-].
        device_watchdog_trips: WATCHDOG_FIRED faults that began a new trip [-].
        rearm_needed: A device watchdog trip waits for a re-arming HOLD.
        events: Link events, in order.
        faults: FAULT frames received, by code name [-].
        echo_delays: Heartbeat echo delays, most recent last (RTT plus up to one
            device heartbeat period) [s].
        bytes_in: Bytes read and processed [-].
        commands_sent: MOTOR_COMMAND frames sent [-].
    """

    def __init__(self, port: str, baud: int, n_imus: int, n_motors: int,
                 hello_timeout_s: float = HELLO_TIMEOUT_S) -> None:
        self.port = port
        self.baud = baud
        self.n_imus = n_imus
        self.n_motors = n_motors
        self.hello_timeout_s = hello_timeout_s
        self.decoder = StreamDecoder(n_imus, n_motors, accept=DEVICE_TO_HOST)
        self.hello: HelloFrame | None = None
        self.failure: str | None = None
        self.state: tuple[int, MotorStateFrame] | None = None
        self.last_imu_rx = -math.inf
        self.frames_lost = 0
        self.seq_jumps = 0
        self.imu_frames = [0] * n_imus
        self.imu_missing = [0] * n_imus
        self.state_frames = 0
        self.state_missing = 0
        self.queue_overflow = 0
        self.device_watchdog_trips = 0
        self.rearm_needed = False
        self.events: list[LinkEvent] = []
        self.faults: dict[str, int] = {}
        self.echo_delays: deque[float] = deque(maxlen=200)
        self.bytes_in = 0
        self.commands_sent = 0
        self.heartbeats = 0
        self._ser: serial.SerialBase | None = None
        self._reader: threading.Thread | None = None
        self._stop = threading.Event()
        self._cond = threading.Condition()
        self._tx_lock = threading.Lock()
        self._clock = _Unwrap()
        self._last_seq: int | None = None
        self._imu_last_us: list[int | None] = [None] * n_imus
        self._state_last_us: int | None = None
        self._pending: deque[tuple[int, int, tuple[float, float, float],
                                   tuple[float, float, float], float]] = deque()
        self._pending_cap = 1
        self._missing_pending = 0
        self._imu_period_us = 1000.0
        self._state_period_us = 1000.0
        self._gyro_scale = 0.0
        self._acc_scale = 0.0
        self._seq = 0
        self._host0 = time.monotonic()
        self._next_heartbeat = 0.0
        self._device_hb_us = 0  # time_us of the device's last HEARTBEAT (echoed back)
        self._latched_seen = False  # a WATCHDOG_FIRED seen and not yet re-armed
        self._rearm_seq: int | None = None

    # ----------------------------------------------------------------- life cycle
    def open(self) -> None:
        """Open the port and start the reader thread (no handshake yet).

        Raises:
            LinkError: If the port cannot be opened.
        """
        self._ser = open_port(self.port, self.baud)
        self._host0 = time.monotonic()
        self._stop.clear()
        self._reader = threading.Thread(target=self._read_loop, name=f"tdcr-rx {self.port}",
                                        daemon=True)
        self._reader.start()

    def wait_hello(self) -> HelloFrame:
        """Wait for the device's HELLO and check it.

        Returns:
            The HELLO.

        Raises:
            LinkError: No HELLO in time (naming what did arrive), a HELLO of
                another protocol version or other counts, or a dead port.
        """
        deadline = time.monotonic() + self.hello_timeout_s
        with self._cond:
            while self.hello is None:
                bad = self.decoder.hello_mismatch
                if bad is not None:
                    raise LinkError(self._mismatch_line(bad))
                if self.failure is not None:
                    raise LinkError(f"serial port {self.port}: {self.failure}")
                left = deadline - time.monotonic()
                if left <= 0.0:
                    raise LinkError(self._no_hello_line())
                self._cond.wait(min(left, 0.05))
            hello = self.hello
        self._imu_period_us = 1e6 / hello.imu_rate_hz
        self._state_period_us = 1e6 / hello.motor_rate_hz
        self._gyro_scale = float(hello.gyro_scale)
        self._acc_scale = float(hello.accel_scale)
        self._pending_cap = max(1000, int(QUEUE_SECONDS * hello.imu_rate_hz * hello.n_imus))
        return hello

    def wait_state(self, timeout: float = STATE_TIMEOUT_S) -> MotorStateFrame:
        """Wait for a MOTOR_STATE (after HELLO).

        Raises:
            LinkError: None in time, or a dead port.
        """
        deadline = time.monotonic() + timeout
        with self._cond:
            while self.state is None:
                self._raise_failure()
                left = deadline - time.monotonic()
                if left <= 0.0:
                    raise LinkError(f"device at {self.port} sent HELLO but no MOTOR_STATE within "
                                    f"{timeout:g} s")
                self._cond.wait(min(left, 0.05))
            return self.state[1]

    def close(self) -> None:
        """Stop the reader and close the port. Safe to call twice."""
        self._stop.set()
        ser = self._ser
        if ser is not None:
            try:
                ser.cancel_read()
            except Exception:  # noqa: BLE001 - best effort on a dying port
                pass
        if self._reader is not None and self._reader is not threading.current_thread():
            self._reader.join(timeout=1.0)
        self._reader = None
        if ser is not None:
            try:
                ser.close()
            except Exception:  # noqa: BLE001 - the port may already be gone
                pass
        self._ser = None

    # ----------------------------------------------------------------- sending
    def send(self, frame: Frame) -> int:
        """Encode and send one frame.

        Returns:
            The sequence number used.

        Raises:
            LinkError: If the port is dead or the write fails or times out.
            ProtocolError: If the frame is out of range (nothing is sent).
        """
        self._raise_failure()
        ser = self._ser
        if ser is None:
            raise LinkError(f"serial port {self.port} is not open")
        with self._tx_lock:
            seq = self._seq
            data = encode(frame, seq)
            try:
                ser.write(data)
            except serial.SerialTimeoutException:
                self._fail(f"writing to {self.port} timed out after {WRITE_TIMEOUT_S:g} s "
                           "(the device stopped reading)")
                self._raise_failure()
            except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
                # TypeError/AttributeError: pyserial closed underneath (port gone)
                self._fail(f"write failed: {exc}")
                self._raise_failure()
            self._seq = (seq + 1) & 0xFFFF
            if isinstance(frame, MotorCommandFrame):
                self.commands_sent += 1
                if frame.mode == CommandMode.HOLD and self._latched_seen:
                    self._rearm_seq = seq
        return seq

    def send_heartbeat(self, now: float | None = None) -> None:
        """Send a HEARTBEAT if one is due (every 0.1 s)."""
        now = time.monotonic() if now is None else now
        if now < self._next_heartbeat:
            return
        self._next_heartbeat = now + HEARTBEAT_PERIOD_S
        us = int((now - self._host0) * 1e6) & _MASK32
        self.send(HeartbeatFrame(us, self._device_hb_us))
        self.heartbeats += 1

    # ----------------------------------------------------------------- receiving
    def take(self) -> tuple[list[tuple[int, int, tuple[float, float, float],
                                       tuple[float, float, float], float]], int]:
        """Everything queued since the previous take.

        Returns:
            (samples, missing): samples as (imu, device time [us, unwrapped],
            gyro [rad/s], acc [m/s^2], host receive time [s, monotonic]); and
            the IMU samples found missing meanwhile [-].
        """
        with self._cond:
            out = list(self._pending)
            self._pending.clear()
            missing = self._missing_pending
            self._missing_pending = 0
        return out, missing

    def wait_bytes(self, total: int, timeout: float) -> bool:
        """Wait until at least ``total`` bytes have been read and decoded.

        Returns:
            Whether they were (False on timeout or a dead port).
        """
        deadline = time.monotonic() + timeout
        with self._cond:
            while self.bytes_in < total:
                if self.failure is not None:
                    return False
                left = deadline - time.monotonic()
                if left <= 0.0:
                    return False
                self._cond.wait(left)
        return True

    @property
    def device_now_us(self) -> int:
        """Latest device time seen, unwrapped [us]."""
        return self._clock.latest

    def host_time(self, t: float) -> float:
        """A monotonic time as seconds since the port was opened [s]."""
        return t - self._host0

    def stats(self) -> dict[str, Any]:
        """The link's counters, for reports and ``tdcr bridge-check``."""
        d = self.decoder.stats
        return {
            "frames_lost": self.frames_lost,
            "seq_jumps": self.seq_jumps,
            "imu_frames": list(self.imu_frames),
            "imu_missing": list(self.imu_missing),
            "state_frames": self.state_frames,
            "state_missing": self.state_missing,
            "queue_overflow": self.queue_overflow,
            "device_watchdog_trips": self.device_watchdog_trips,
            "faults": dict(self.faults),
            "rejected": {"cobs": d.cobs_errors, "length": d.length_errors, "crc": d.crc_errors,
                         "range": d.range_errors, "overrun": d.overruns},
            "bytes_discarded": d.bytes_discarded,
            "bytes_in": self.bytes_in,
        }

    def _fail(self, why: str) -> None:
        with self._cond:
            if self.failure is None:
                self.failure = why
                self.events.append(LinkEvent(self.host_time(time.monotonic()), "link_lost", why))
            self._cond.notify_all()

    def _raise_failure(self) -> None:
        if self.failure is not None:
            raise LinkError(f"serial port {self.port} vanished or failed: {self.failure}")

    def _mismatch_line(self, bad: HelloFrame) -> str:
        if bad.version != PROTOCOL_VERSION:
            return (f"device at {self.port} speaks bridge protocol version {bad.version}; "
                    f"this host speaks version {PROTOCOL_VERSION} (update the firmware or tdcr)")
        if bad.n_imus != self.n_imus or bad.n_motors != self.n_motors:
            return (f"device at {self.port} has {bad.n_imus} IMUs and {bad.n_motors} motors; "
                    f"the robot description expects {self.n_imus} and {self.n_motors}")
        return f"device at {self.port} sent an invalid HELLO: {self.decoder.last_rejection}"

    def _no_hello_line(self) -> str:
        got = self.bytes_in
        ok = self.decoder.frames_ok
        line = f"no HELLO from {self.port} within {self.hello_timeout_s:g} s: "
        if got == 0:
            return line + "nothing received (is the bridge running and connected?)"
        if ok == 0:
            return line + (f"received {got} bytes, none a valid frame (is this the bridge? "
                           f"wrong baud rate? last rejection: {self.decoder.last_rejection})")
        return line + f"received {ok} valid frames but no HELLO (is the bridge running?)"

    def _read_loop(self) -> None:
        ser = self._ser
        assert ser is not None
        feed = self.decoder.feed
        try:
            while not self._stop.is_set():
                data = ser.read(ser.in_waiting or 1)
                if not data:
                    continue
                now = time.monotonic()
                frames = feed(data)
                with self._cond:
                    if frames:
                        self._handle(frames, now)
                    self.bytes_in += len(data)
                    self._cond.notify_all()
        except Exception as exc:  # noqa: BLE001 - any failure of the port ends the link
            if not self._stop.is_set():
                self._fail(f"read failed: {exc}")

    def _handle(self, frames: list[Any], now: float) -> None:
        """Process decoded frames (called with the condition held)."""
        clock = self._clock
        for seq, f in frames:
            last = self._last_seq
            if last is not None and self.hello is not None:  # counted from HELLO on
                gap = (seq - last - 1) & 0xFFFF
                if gap:
                    if gap < 0x8000:
                        self.frames_lost += gap
                    else:
                        self.seq_jumps += 1
            self._last_seq = seq
            kind = type(f)
            if kind is ImuSampleFrame:
                if self.hello is None:
                    continue  # scales unknown before HELLO
                tu = clock(f.t_us)
                i = f.imu
                prev = self._imu_last_us[i]
                if prev is not None:
                    n = round((tu - prev) / self._imu_period_us) - 1
                    if n > 0:
                        self.imu_missing[i] += n
                        self._missing_pending += n
                self._imu_last_us[i] = tu
                self.imu_frames[i] += 1
                g, a = self._gyro_scale, self._acc_scale
                gx, gy, gz = f.gyro
                ax, ay, az = f.acc
                if len(self._pending) >= self._pending_cap:
                    self._pending.popleft()
                    self.queue_overflow += 1
                    self._missing_pending += 1
                self._pending.append((i, tu, (gx * g, gy * g, gz * g), (ax * a, ay * a, az * a),
                                      now))
                self.last_imu_rx = now
            elif kind is MotorStateFrame:
                tu = clock(f.t_us)
                prev = self._state_last_us
                if prev is not None and self.hello is not None:
                    n = round((tu - prev) / self._state_period_us) - 1
                    if n > 0:
                        self.state_missing += n
                self._state_last_us = tu
                self.state = (tu, f)
                self.state_frames += 1
                rs = self._rearm_seq
                if rs is not None and ((f.cmd_seq - rs) & 0xFFFF) < 0x8000:
                    self._latched_seen = False  # the device has seen the re-arming HOLD
                    self._rearm_seq = None
            elif kind is HelloFrame:
                if self.hello is None:
                    self.hello = f
                elif f != self.hello:
                    self.events.append(LinkEvent(self.host_time(now), "hello_changed",
                                                 f"device announced {f} after {self.hello}"))
                    self.hello = f
            elif kind is FaultFrame:
                self._on_fault(f, now)
            elif kind is HeartbeatFrame:
                self._device_hb_us = f.time_us
                if f.echo_us:
                    host_us = int((now - self._host0) * 1e6) & _MASK32
                    self.echo_delays.append(((host_us - f.echo_us) & _MASK32) * 1e-6)

    def _on_fault(self, f: FaultFrame, now: float) -> None:
        try:
            name = FaultCode(f.code).name
        except ValueError:  # the decoder refuses unknown codes; defensive
            name = f"code {f.code}"
        self.faults[name] = self.faults.get(name, 0) + 1
        if f.code == FaultCode.WATCHDOG_FIRED:
            if self._latched_seen:
                return  # a repeat of the trip already counted
            self._latched_seen = True
            self.device_watchdog_trips += 1
            self.rearm_needed = True
            self.events.append(LinkEvent(self.host_time(now), "device_watchdog",
                                         f"device watchdog fired {f.detail} ms after the last "
                                         "valid command; motors held until a HOLD re-arms it"))
            return
        unit = "" if f.unit == 0xFF else f" unit {f.unit}"
        # Repeats of lasting conditions come every 100 ms: record only the first few.
        if self.faults[name] <= 20:
            self.events.append(LinkEvent(self.host_time(now), "device_fault",
                                         f"{name}{unit} detail {f.detail}"))


class SerialRobot(Robot):
    """The robot behind a bridge on a serial port.

    Args:
        desc: The robot description (IMU and motor counts are checked against HELLO).
        port: Device path (``/dev/ttyACM0``) or pyserial URL.
        baud: Baud rate [bit/s].
        hello_timeout_s: How long to wait for HELLO [s].
        watchdog_s: Host watchdog: IMU silence that holds the motors [s].

    Attributes:
        watchdog_trips: Host and device watchdog trips [-] (read by the loop).
        host_watchdog_trips: Host watchdog trips [-].
        host_times: Host receive time of each IMU sample of the last read,
            seconds since the port was opened [s].
        link: The link (after ``connect``).
    """

    lockstep = False

    def __init__(self, desc: RobotDescription, port: str, baud: int = DEFAULT_BAUD, *,
                 hello_timeout_s: float = HELLO_TIMEOUT_S,
                 watchdog_s: float = WATCHDOG_S) -> None:
        super().__init__(desc)
        self.port = port
        self.baud = baud
        self.hello_timeout_s = hello_timeout_s
        self.watchdog_s = watchdog_s
        self.host_watchdog_trips = 0
        self.host_times: tuple[float, ...] = ()
        self.link: SerialLink | None = None
        self.hello: HelloFrame | None = None
        self._limit = desc.motors.stroke
        self._epoch_us: int | None = None
        self._held: Array | None = None  # hold angles while the host watchdog holds
        self._armed_at = math.inf  # host watchdog start (the first read)
        self._silence: float | None = None  # IMU silence at the last read [s]
        self._last_angles = np.zeros(desc.n_motors)

    # ----------------------------------------------------------------- life cycle
    @property
    def watchdog_trips(self) -> int:
        """Host plus device watchdog trips [-]."""
        dev = self.link.device_watchdog_trips if self.link is not None else 0
        return self.host_watchdog_trips + dev

    @property
    def events(self) -> list[LinkEvent]:
        """Link events so far (watchdogs, device faults, a lost port)."""
        return list(self.link.events) if self.link is not None else []

    def connect(self) -> None:
        """Open the port, handshake, and hold the motors where they are.

        Raises:
            LinkError: One line naming the port and the cause.
        """
        self._open_link(self.port)
        try:
            self._handshake()
        except BaseException:
            self.close()
            raise

    def _open_link(self, port: str) -> SerialLink:
        SerialRobot.close(self)  # a previous link, if any (not a subclass's extras)
        self.link = SerialLink(port, self.baud, self.desc.n_imus, self.desc.n_motors,
                               self.hello_timeout_s)
        self.link.open()
        return self.link

    def _handshake(self) -> None:
        link = self.link
        assert link is not None
        hello = link.wait_hello()
        self.hello = hello
        self._limit = min(self.desc.motors.stroke, hello.target_limit_urad * URAD)
        state = link.wait_state()
        self._last_angles = np.asarray(state.positions_urad, dtype=float) * URAD
        # The device boots latched (holding): the first write re-arms it with HOLD,
        # so nothing is armed while the application builds its controller.
        link.rearm_needed = True
        self._epoch_us = None
        self._armed_at = math.inf
        self._held = None
        self.connected = True

    def close(self) -> None:
        """Hold the motors (best effort) and release the port. Safe to call twice."""
        link = self.link
        if link is not None:
            if link.failure is None and self.connected:
                try:
                    link.send(MotorCommandFrame(int(CommandMode.HOLD), _urad(self._last_angles)))
                except (LinkError, ProtocolError):
                    pass
            link.close()
        self.connected = False

    # ----------------------------------------------------------------- I/O
    def _link(self) -> SerialLink:
        link = self.link
        if link is None or not self.connected:
            raise LinkError(f"serial port {self.port} is not connected: call connect() first")
        link._raise_failure()
        return link

    def _epoch_now(self) -> int:
        """Device time [us, unwrapped] taken as t = 0 at the first read."""
        assert self.link is not None
        return self.link.device_now_us

    def _truth(self) -> tuple[GroundTruth, ...]:
        """Motion-capture truth since the previous read (none on the serial link)."""
        return ()

    def read(self) -> SensorFrame:
        """Everything received since the previous read (non-blocking).

        Raises:
            LinkError: If the port vanished or failed.
        """
        link = self._link()
        if self._epoch_us is None:
            link.take()  # the hand-over before the run: discarded
            self._epoch_us = self._epoch_now()
            self._armed_at = time.monotonic()  # the host watchdog counts from here
        samples, missing = link.take()
        self._silence = time.monotonic() - max(link.last_imu_rx, self._armed_at)
        ep = self._epoch_us
        self.host_times = tuple([s[4] - link._host0 for s in samples])
        imu = tuple([ImuSample(i, (tu - ep) * 1e-6, g, a) for i, tu, g, a, _ in samples])
        st = link.state
        if st is not None:
            self._last_angles = np.asarray(st[1].positions_urad, dtype=float) * URAD
        return SensorFrame(t=(link.device_now_us - ep) * 1e-6, imu=imu,
                           motor_angles=self._last_angles.copy(), truth=self._truth(),
                           dropped=missing)

    def write(self, cmd: MotorCommand) -> MotorCommand:
        """Send setpoints, or HOLD while the IMU stream is silent.

        Args:
            cmd: Motor setpoints [rad].

        Returns:
            The command applied: the clamped setpoints, or the held angles
            while the host watchdog holds (``clamped`` as requested).

        Raises:
            TdcrError: On NaN/inf or a wrong size.
            LinkError: If the port vanished or failed.
        """
        applied = self.clamp(cmd)
        a = applied.angles
        if self._limit < self.desc.motors.stroke:
            c = np.clip(a, -self._limit, self._limit)
            if np.any(c != a):
                clamped = tuple(bool(x or y) for x, y in zip(applied.clamped, c != a, strict=True))
                applied = MotorCommand(cmd.t, c, clamped)
                a = c
        link = self._link()
        now = time.monotonic()
        # IMU silence as judged at the read of this tick (a slow tick is no silence).
        silent = self._silence if self._silence is not None else (
            now - max(link.last_imu_rx, self._armed_at))
        self._silence = None
        if silent >= self.watchdog_s:
            if self._held is None:
                self._held = self._last_angles.copy()
                self.host_watchdog_trips += 1
                with link._cond:
                    link.events.append(LinkEvent(
                        link.host_time(now), "host_watchdog",
                        f"no IMU frame for {silent * 1e3:.1f} ms (limit "
                        f"{self.watchdog_s * 1e3:.0f} ms): motors held"))
            return self._hold(link, cmd, applied, now)
        if self._held is not None:
            # The IMU stream is back: one more HOLD (re-arms a latched device), then TRACK.
            with link._cond:
                link.events.append(LinkEvent(link.host_time(now), "host_watchdog_cleared",
                                             "IMU frames again: tracking resumes next tick"))
            out = self._hold(link, cmd, applied, now)
            self._held = None
            return out
        if link.rearm_needed:
            link.rearm_needed = False
            self._held = None
            return self._hold(link, cmd, applied, now, self._last_angles)
        link.send(MotorCommandFrame(int(CommandMode.TRACK), _urad(a)))
        link.send_heartbeat(now)
        return applied

    def _hold(self, link: SerialLink, cmd: MotorCommand, applied: MotorCommand, now: float,
              angles: Array | None = None) -> MotorCommand:
        held = self._held if angles is None else angles
        assert held is not None
        held = np.clip(held, -self._limit, self._limit)
        link.send(MotorCommandFrame(int(CommandMode.HOLD), _urad(held)))
        link.send_heartbeat(now)
        return MotorCommand(cmd.t, held.copy(), applied.clamped)

    def imu_silence(self) -> float:
        """Time since the last IMU frame arrived [s] (inf before any)."""
        return time.monotonic() - self.link.last_imu_rx if self.link is not None else math.inf

    def link_summary(self) -> dict[str, Any]:
        """Link counters and watchdog figures, for reports."""
        out: dict[str, Any] = self.link.stats() if self.link is not None else {}
        out["host_watchdog_trips"] = self.host_watchdog_trips
        out["events"] = [e._asdict() for e in self.events[:50]]
        return out


def _urad(angles: Array) -> tuple[int, ...]:
    """Angles [rad] as int32 micro-radians (finite, already clamped)."""
    return tuple([int(round(x / URAD)) for x in angles.tolist()])
