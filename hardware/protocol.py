"""The bridge wire protocol: a pure, streaming encoder and decoder.

The normative specification is ``docs/protocol.md``; this module implements it
and nothing else (no I/O, no clock, no logging). On the wire every frame is::

    0x00 | COBS( type u8 | seq u16 | payload | crc32 u32 ) | 0x00

all little-endian, where ``crc32`` is :func:`zlib.crc32` over type, seq and
payload. The leading 0x00 costs one byte per frame and buys resynchronisation
within one frame even when the previous frame's trailing delimiter was lost.

Frames carry raw integers; the scales that turn them into SI units are
announced by the device in its HELLO frame, and the helpers at the end of the
module convert both ways (``imu_to_si``, ``motor_angles``, ``command_from_angles``
and so on). :class:`StreamDecoder` checks, in order: COBS, minimum length,
CRC, known type, exact length, field ranges; every rejection is counted.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable, Sequence
from enum import IntEnum, IntFlag
from typing import NamedTuple

import numpy as np
from cobs import cobs
from numpy.typing import NDArray

from hardware.errors import TdcrError
from hardware.messages import ImuSample

#: Version announced in HELLO; a peer speaking another version is refused.
PROTOCOL_VERSION = 1
#: Frame delimiter (COBS guarantees no other zero byte on the wire).
DELIMITER = b"\x00"
#: Limits on the counts a HELLO may announce [-].
MAX_IMUS = 16
MAX_MOTORS = 32
#: Motor positions and targets are int32 micro-radians within +-100 rad [urad].
URAD = 1e-6  # [rad per urad]
MAX_ANGLE_URAD = 100_000_000
#: FAULT unit for faults that concern no particular IMU or motor.
NO_INDEX = 0xFF
#: Sequence numbers are uint16 per direction and wrap.
SEQ_MODULO = 1 << 16
#: HELLO ranges: rates [Hz], watchdog [ms], scales [SI unit per count].
RATE_RANGE_HZ = (1, 10_000)
WATCHDOG_RANGE_MS = (1, 20)
ACCEL_SCALE_RANGE = (1e-9, 0.1)  # [m/s^2 per count]
GYRO_SCALE_RANGE = (1e-9, 0.01)  # [rad/s per count]
CURRENT_SCALE_RANGE = (1e-9, 1.0)  # [A per count]
INT16_RANGE = (-(1 << 15), (1 << 15) - 1)

_HEADER = "<BH"  # type, seq
_CRC_BYTES = 4
#: Smallest possible frame: type, seq and CRC with an empty payload [bytes].
MIN_FRAME_BYTES = 3 + _CRC_BYTES


class ProtocolError(TdcrError):
    """A frame cannot be encoded: a field is missing, of the wrong kind or out of range."""


class FrameType(IntEnum):
    """The type byte of each frame."""

    HELLO = 0x01
    IMU_SAMPLE = 0x02
    MOTOR_STATE = 0x03
    MOTOR_COMMAND = 0x04
    HEARTBEAT = 0x05
    FAULT = 0x06


class CommandMode(IntEnum):
    """MOTOR_COMMAND mode byte."""

    HOLD = 0  # hold the present position; also re-arms after a watchdog
    TRACK = 1  # move to the targets


class MotorStatus(IntFlag):
    """Per-motor status bits of MOTOR_STATE; the other bits must be zero."""

    ENABLED = 0x01
    HOLDING = 0x02
    OVERLOAD = 0x04
    AT_LIMIT = 0x08
    FAULT = 0x10


STATUS_MASK = int(
    MotorStatus.ENABLED
    | MotorStatus.HOLDING
    | MotorStatus.OVERLOAD
    | MotorStatus.AT_LIMIT
    | MotorStatus.FAULT
)
_NOT_STATUS = ~STATUS_MASK
_MODES = frozenset(int(m) for m in CommandMode)


class FaultCode(IntEnum):
    """FAULT error codes."""

    IMU_NOT_RESPONDING = 1  # unit: IMU
    MOTOR_OVERLOAD = 2  # unit: motor
    MOTOR_NOT_RESPONDING = 3  # unit: motor
    WATCHDOG_FIRED = 4  # unit: NO_INDEX; detail: ms since the last valid command
    COMMAND_OUT_OF_RANGE = 5  # unit: first offending motor
    RX_FRAME_ERRORS = 6  # unit: NO_INDEX; detail: frames rejected since the last report
    TX_OVERFLOW = 7  # unit: NO_INDEX; detail: frames dropped since the last report
    SUPPLY_VOLTAGE = 8  # unit: NO_INDEX; detail: supply voltage [mV]


_IMU_FAULTS = frozenset({int(FaultCode.IMU_NOT_RESPONDING)})
_MOTOR_FAULTS = frozenset(
    {
        int(FaultCode.MOTOR_OVERLOAD),
        int(FaultCode.MOTOR_NOT_RESPONDING),
        int(FaultCode.COMMAND_OUT_OF_RANGE),
    }
)
_FAULT_CODES = frozenset(int(c) for c in FaultCode)


# --------------------------------------------------------------------------- frames


class HelloFrame(NamedTuple):
    """HELLO (device to host): what the device is and the scales of its raw units.

    Attributes:
        version: Protocol version [-].
        n_imus: Number of IMUs [-].
        n_motors: Number of motors [-].
        imu_rate_hz: IMU_SAMPLE rate per IMU [Hz].
        motor_rate_hz: MOTOR_STATE rate [Hz].
        watchdog_ms: Command watchdog period of the device [ms].
        target_limit_urad: The device refuses targets beyond +- this [urad].
        accel_scale: Accelerometer scale, float32 [m/s^2 per count].
        gyro_scale: Gyro scale, float32 [rad/s per count].
        current_scale: Motor current (or load) scale, float32 [A per count].
    """

    version: int
    n_imus: int
    n_motors: int
    imu_rate_hz: int
    motor_rate_hz: int
    watchdog_ms: int
    target_limit_urad: int
    accel_scale: float
    gyro_scale: float
    current_scale: float


class ImuSampleFrame(NamedTuple):
    """IMU_SAMPLE (device to host): one raw 6-axis reading.

    Attributes:
        t_us: Device time, wraps at 2^32 [us].
        imu: IMU index, 0 most proximal [-].
        acc: Accelerometer (x, y, z) [counts of accel_scale].
        gyro: Gyro (x, y, z) [counts of gyro_scale].
    """

    t_us: int
    imu: int
    acc: tuple[int, int, int]
    gyro: tuple[int, int, int]


class MotorStateFrame(NamedTuple):
    """MOTOR_STATE (device to host): every motor at one instant.

    Attributes:
        t_us: Device time, wraps at 2^32 [us].
        cmd_seq: Sequence number of the last valid MOTOR_COMMAND received [-].
        positions_urad: Motor angles relative to the straight-pose zero [urad].
        currents: Motor currents or loads [counts of current_scale].
        status: :class:`MotorStatus` bits per motor.
    """

    t_us: int
    cmd_seq: int
    positions_urad: tuple[int, ...]
    currents: tuple[int, ...]
    status: tuple[int, ...]


class MotorCommandFrame(NamedTuple):
    """MOTOR_COMMAND (host to device): position targets.

    Attributes:
        mode: :class:`CommandMode`.
        targets_urad: Target angle of every motor [urad].
    """

    mode: int
    targets_urad: tuple[int, ...]


class HeartbeatFrame(NamedTuple):
    """HEARTBEAT (both directions): liveness and round-trip time.

    Attributes:
        time_us: Sender's clock [us].
        echo_us: ``time_us`` of the last HEARTBEAT received from the peer, 0 if none [us].
    """

    time_us: int
    echo_us: int


class FaultFrame(NamedTuple):
    """FAULT (device to host): an error event.

    Attributes:
        t_us: Device time [us].
        code: :class:`FaultCode`.
        unit: The IMU or motor concerned, or :data:`NO_INDEX` [-].
        detail: Code-specific detail [-].
    """

    t_us: int
    code: int
    unit: int
    detail: int


Frame = (
    HelloFrame | ImuSampleFrame | MotorStateFrame | MotorCommandFrame | HeartbeatFrame | FaultFrame
)

#: Frame class of each type byte.
FRAME_CLASSES: dict[FrameType, type] = {
    FrameType.HELLO: HelloFrame,
    FrameType.IMU_SAMPLE: ImuSampleFrame,
    FrameType.MOTOR_STATE: MotorStateFrame,
    FrameType.MOTOR_COMMAND: MotorCommandFrame,
    FrameType.HEARTBEAT: HeartbeatFrame,
    FrameType.FAULT: FaultFrame,
}

#: Which frames each side sends.
DEVICE_TO_HOST = frozenset(
    {
        FrameType.HELLO,
        FrameType.IMU_SAMPLE,
        FrameType.MOTOR_STATE,
        FrameType.HEARTBEAT,
        FrameType.FAULT,
    }
)
HOST_TO_DEVICE = frozenset({FrameType.MOTOR_COMMAND, FrameType.HEARTBEAT})


class Received(NamedTuple):
    """A decoded frame with the sender's sequence number.

    Attributes:
        seq: Sender's per-direction sequence number, uint16 [-].
        frame: The frame.
    """

    seq: int
    frame: Frame


# --------------------------------------------------------------------------- layouts

_HELLO = struct.Struct(_HEADER + "HBBHHHifff")
_IMU = struct.Struct(_HEADER + "IB3h3h")
_HEARTBEAT = struct.Struct(_HEADER + "II")
_FAULT = struct.Struct(_HEADER + "IBBH")
_STATE: dict[int, struct.Struct] = {}
_COMMAND: dict[int, struct.Struct] = {}


def _motor_state_struct(n: int) -> struct.Struct:
    s = _STATE.get(n)
    if s is None:
        s = _STATE[n] = struct.Struct(f"{_HEADER}IH{n}i{n}h{n}B")
    return s


def _motor_command_struct(n: int) -> struct.Struct:
    s = _COMMAND.get(n)
    if s is None:
        s = _COMMAND[n] = struct.Struct(f"{_HEADER}B{n}i")
    return s


def frame_bytes(frame_type: FrameType, n_motors: int) -> int:
    """Length of a frame before COBS: type, seq, payload and CRC [bytes].

    Args:
        frame_type: The frame type.
        n_motors: Number of motors (sizes MOTOR_STATE and MOTOR_COMMAND) [-].
    """
    s = {
        FrameType.HELLO: _HELLO,
        FrameType.IMU_SAMPLE: _IMU,
        FrameType.MOTOR_STATE: _motor_state_struct(n_motors),
        FrameType.MOTOR_COMMAND: _motor_command_struct(n_motors),
        FrameType.HEARTBEAT: _HEARTBEAT,
        FrameType.FAULT: _FAULT,
    }[frame_type]
    return s.size + _CRC_BYTES


def wire_bytes(frame_type: FrameType, n_motors: int) -> int:
    """Bytes one frame occupies on the wire, both delimiters included [bytes].

    COBS adds exactly one byte to frames of at most 254 bytes, which every frame
    of this protocol is (MOTOR_STATE with 32 motors: 237 bytes).
    """
    n = frame_bytes(frame_type, n_motors)
    return 2 + cobs.max_encoded_length(n)


def _max_piece(n_motors: int) -> int:
    """Longest COBS-encoded frame (delimiters excluded) a decoder can accept [bytes]."""
    return max(cobs.max_encoded_length(frame_bytes(t, n_motors)) for t in FrameType)


# --------------------------------------------------------------------------- range checks
# Each returns None when the frame is valid, else the reason. The encoder and the
# decoder use the same checks, so anything encodable decodes and vice versa.


def _in(v: float, lo: float, hi: float) -> bool:
    return lo <= v <= hi  # False for NaN


def _check_hello(f: HelloFrame, n_imus: int, n_motors: int) -> str | None:
    if f.version != PROTOCOL_VERSION:
        return f"HELLO version = {f.version!r}; this side speaks {PROTOCOL_VERSION}"
    if not _in(f.n_imus, 1, MAX_IMUS):
        return f"HELLO n_imus = {f.n_imus!r}; allowed 1..{MAX_IMUS}"
    if not _in(f.n_motors, 1, MAX_MOTORS):
        return f"HELLO n_motors = {f.n_motors!r}; allowed 1..{MAX_MOTORS}"
    for name in ("imu_rate_hz", "motor_rate_hz"):
        if not _in(getattr(f, name), *RATE_RANGE_HZ):
            return f"HELLO {name} = {getattr(f, name)!r}; allowed {RATE_RANGE_HZ} [Hz]"
    if not _in(f.watchdog_ms, *WATCHDOG_RANGE_MS):
        return f"HELLO watchdog_ms = {f.watchdog_ms!r}; allowed {WATCHDOG_RANGE_MS} [ms]"
    if not _in(f.target_limit_urad, 1, MAX_ANGLE_URAD):
        return f"HELLO target_limit_urad = {f.target_limit_urad!r}; allowed 1..{MAX_ANGLE_URAD}"
    for name, rng in (
        ("accel_scale", ACCEL_SCALE_RANGE),
        ("gyro_scale", GYRO_SCALE_RANGE),
        ("current_scale", CURRENT_SCALE_RANGE),
    ):
        if not _in(getattr(f, name), *rng):
            return f"HELLO {name} = {getattr(f, name)!r}; allowed {rng}"
    return None


def _check_imu(f: ImuSampleFrame, n_imus: int, n_motors: int) -> str | None:
    if not 0 <= f.imu < n_imus:
        return f"IMU_SAMPLE imu = {f.imu!r}; allowed 0..{n_imus - 1}"
    return None


def _check_angles(kind: str, name: str, v: Sequence[int], n_motors: int) -> str | None:
    if len(v) != n_motors:
        return f"{kind} {name} has {len(v)} motors; expected {n_motors}"
    # A NaN that slips past min/max is refused by struct when encoding.
    if not (-MAX_ANGLE_URAD <= min(v) and max(v) <= MAX_ANGLE_URAD):
        return f"{kind} {name} = {list(v)!r}; allowed +-{MAX_ANGLE_URAD} [urad]"
    return None


def _check_state(f: MotorStateFrame, n_imus: int, n_motors: int) -> str | None:
    bad = _check_angles("MOTOR_STATE", "positions_urad", f.positions_urad, n_motors)
    if bad:
        return bad
    if len(f.currents) != n_motors or len(f.status) != n_motors:
        return (
            f"MOTOR_STATE has {len(f.currents)} currents and {len(f.status)} status bytes; "
            f"expected {n_motors}"
        )
    for s in f.status:
        if s & _NOT_STATUS:  # also refuses negatives and values above 0xFF
            return f"MOTOR_STATE status = {list(f.status)!r}; allowed bits {STATUS_MASK:#04x}"
    return None


def _check_command(f: MotorCommandFrame, n_imus: int, n_motors: int) -> str | None:
    if f.mode not in _MODES:
        return f"MOTOR_COMMAND mode = {f.mode!r}; allowed 0 (HOLD) or 1 (TRACK)"
    return _check_angles("MOTOR_COMMAND", "targets_urad", f.targets_urad, n_motors)


def _check_heartbeat(f: HeartbeatFrame, n_imus: int, n_motors: int) -> str | None:
    return None


def _check_fault(f: FaultFrame, n_imus: int, n_motors: int) -> str | None:
    if f.code not in _FAULT_CODES:
        return f"FAULT code = {f.code!r}; allowed {sorted(_FAULT_CODES)}"
    if f.code in _IMU_FAULTS:
        ok, allowed = 0 <= f.unit < n_imus, f"an IMU 0..{n_imus - 1}"
    elif f.code in _MOTOR_FAULTS:
        ok, allowed = 0 <= f.unit < n_motors, f"a motor 0..{n_motors - 1}"
    else:
        ok, allowed = f.unit == NO_INDEX, f"{NO_INDEX} (none)"
    if not ok:
        return f"FAULT {FaultCode(f.code).name} unit = {f.unit!r}; allowed {allowed}"
    return None


# --------------------------------------------------------------------------- encoder


def encode_raw(frame_type: int, seq: int, payload: bytes) -> bytes:
    """Frame arbitrary bytes with a valid CRC and COBS, without any check.

    For tests, fuzzing and emulating broken firmware; use :func:`encode` otherwise.

    Args:
        frame_type: Type byte, 0..255.
        seq: Sequence number, 0..65535.
        payload: Payload bytes.

    Returns:
        ``0x00 + COBS(frame) + 0x00``.
    """
    body = bytes((frame_type,)) + seq.to_bytes(2, "little") + payload
    body += zlib.crc32(body).to_bytes(4, "little")
    return DELIMITER + cobs.encode(body) + DELIMITER


def encode(frame: Frame, seq: int) -> bytes:
    """Encode one frame for the wire.

    Args:
        frame: The frame; its fields are checked against the protocol's ranges.
        seq: Sender's sequence number, 0..65535 [-].

    Returns:
        ``0x00 + COBS(type | seq | payload | crc32) + 0x00``.

    Raises:
        ProtocolError: Naming the field, value and allowed range, for a field out
            of range, NaN/inf, a non-integer where an integer belongs, or a bad seq.
    """
    if not (isinstance(seq, int) and 0 <= seq < SEQ_MODULO):
        raise ProtocolError(f"seq = {seq!r} is out of range; allowed 0..{SEQ_MODULO - 1}")
    bad: str | None
    try:
        if isinstance(frame, ImuSampleFrame):
            bad = _check_imu(frame, MAX_IMUS, MAX_MOTORS)
            if bad is None and (len(frame.acc) != 3 or len(frame.gyro) != 3):
                bad = f"IMU_SAMPLE acc and gyro need 3 axes; got {frame.acc!r}, {frame.gyro!r}"
            if bad is None:
                packed = _IMU.pack(
                    FrameType.IMU_SAMPLE, seq, frame.t_us, frame.imu, *frame.acc, *frame.gyro
                )
        elif isinstance(frame, MotorStateFrame):
            n = len(frame.positions_urad)
            bad = None if 1 <= n <= MAX_MOTORS else f"MOTOR_STATE has {n} motors; allowed 1..32"
            bad = bad or _check_state(frame, MAX_IMUS, n)
            if bad is None:
                packed = _motor_state_struct(n).pack(
                    FrameType.MOTOR_STATE,
                    seq,
                    frame.t_us,
                    frame.cmd_seq,
                    *frame.positions_urad,
                    *frame.currents,
                    *frame.status,
                )
        elif isinstance(frame, MotorCommandFrame):
            n = len(frame.targets_urad)
            bad = None if 1 <= n <= MAX_MOTORS else f"MOTOR_COMMAND has {n} motors; allowed 1..32"
            bad = bad or _check_command(frame, MAX_IMUS, n)
            if bad is None:
                packed = _motor_command_struct(n).pack(
                    FrameType.MOTOR_COMMAND, seq, frame.mode, *frame.targets_urad
                )
        elif isinstance(frame, HelloFrame):
            bad = _check_hello(frame, MAX_IMUS, MAX_MOTORS)
            if bad is None:
                packed = _HELLO.pack(FrameType.HELLO, seq, *frame)
        elif isinstance(frame, HeartbeatFrame):
            bad = None
            packed = _HEARTBEAT.pack(FrameType.HEARTBEAT, seq, *frame)
        elif isinstance(frame, FaultFrame):
            bad = _check_fault(frame, MAX_IMUS, MAX_MOTORS)
            if bad is None:
                packed = _FAULT.pack(FrameType.FAULT, seq, *frame)
        else:
            allowed = [c.__name__ for c in FRAME_CLASSES.values()]
            raise ProtocolError(f"cannot encode a {type(frame).__name__}; allowed: {allowed}")
    except (struct.error, TypeError) as exc:
        # Kind and width errors: a float or NaN in an integer field, a uint16 overflow.
        raise ProtocolError(f"cannot encode {frame!r}: {exc}") from None
    if bad is not None:
        raise ProtocolError(bad)
    body = packed + zlib.crc32(packed).to_bytes(4, "little")
    return DELIMITER + cobs.encode(body) + DELIMITER


# --------------------------------------------------------------------------- decoder


class DecoderStats(NamedTuple):
    """Counters of a :class:`StreamDecoder`; each rejected piece counts once.

    Attributes:
        frames_ok: Frames accepted.
        cobs_errors: Pieces that were not valid COBS.
        length_errors: Frames shorter than a header plus CRC, or of the wrong
            length for their type.
        crc_errors: Frames whose CRC-32 did not match.
        range_errors: CRC-valid frames of an unknown or unexpected type, or with
            a field out of range (HELLO version or counts included).
        overruns: Runs of bytes without a delimiter longer than any frame, dropped.
        bytes_discarded: Bytes of every rejected piece and overrun.
    """

    frames_ok: int
    cobs_errors: int
    length_errors: int
    crc_errors: int
    range_errors: int
    overruns: int
    bytes_discarded: int


_Decode = Callable[[bytes], "Received | None"]


class StreamDecoder:
    """Streaming decoder: feed it bytes as they arrive, get whole frames back.

    It resynchronises at the next 0x00 after any garbage, never holds more than
    one maximal frame of undelimited bytes, and counts every rejection.

    Args:
        n_imus: Number of IMUs this side expects; an IMU id beyond it, or a HELLO
            announcing another count, is rejected [-].
        n_motors: Number of motors this side expects; fixes the MOTOR_STATE and
            MOTOR_COMMAND lengths [-].
        accept: Frame types this side accepts (e.g. :data:`DEVICE_TO_HOST` on the
            host); others are range errors. Default: all.

    Attributes:
        hello: The last accepted HELLO, or None.
        hello_mismatch: The last HELLO that passed its CRC but was refused (another
            version or other counts), so the link can say why; or None.
        last_rejection: Why the last frame was rejected (for diagnostics).
    """

    def __init__(
        self, n_imus: int, n_motors: int, accept: frozenset[FrameType] | None = None
    ) -> None:
        if not 1 <= n_imus <= MAX_IMUS:
            raise ProtocolError(f"n_imus = {n_imus!r} is out of range; allowed 1..{MAX_IMUS}")
        if not 1 <= n_motors <= MAX_MOTORS:
            raise ProtocolError(f"n_motors = {n_motors!r} is out of range; allowed 1..{MAX_MOTORS}")
        self.n_imus = n_imus
        self.n_motors = n_motors
        self.hello: HelloFrame | None = None
        self.hello_mismatch: HelloFrame | None = None
        self.last_rejection = ""
        self.frames_ok = 0
        self.cobs_errors = 0
        self.length_errors = 0
        self.crc_errors = 0
        self.range_errors = 0
        self.overruns = 0
        self.bytes_discarded = 0
        self._buf = b""
        self._skipping = False  # inside an overrun: drop until the next delimiter
        self._max_piece = _max_piece(n_motors)
        state = _motor_state_struct(n_motors)
        command = _motor_command_struct(n_motors)
        table: dict[int, tuple[int, _Decode]] = {
            FrameType.HELLO: (_HELLO.size + _CRC_BYTES, self._hello),
            FrameType.IMU_SAMPLE: (_IMU.size + _CRC_BYTES, self._imu),
            FrameType.MOTOR_STATE: (state.size + _CRC_BYTES, self._state),
            FrameType.MOTOR_COMMAND: (command.size + _CRC_BYTES, self._command),
            FrameType.HEARTBEAT: (_HEARTBEAT.size + _CRC_BYTES, self._heartbeat),
            FrameType.FAULT: (_FAULT.size + _CRC_BYTES, self._fault),
        }
        allowed = frozenset(FrameType) if accept is None else accept
        self._table = {int(t): v for t, v in table.items() if t in allowed}
        self._state_unpack = state.unpack_from
        self._command_unpack = command.unpack_from

    @property
    def stats(self) -> DecoderStats:
        """A snapshot of the counters."""
        return DecoderStats(
            self.frames_ok,
            self.cobs_errors,
            self.length_errors,
            self.crc_errors,
            self.range_errors,
            self.overruns,
            self.bytes_discarded,
        )

    @property
    def rejected(self) -> int:
        """Pieces rejected so far, all causes [-]."""
        return (
            self.cobs_errors
            + self.length_errors
            + self.crc_errors
            + self.range_errors
            + self.overruns
        )

    @property
    def buffered(self) -> int:
        """Undelimited bytes held for the next call [bytes]."""
        return len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Received]:
        """Consume bytes and return the frames they complete, in order.

        Args:
            data: Bytes as read from the link, cut anywhere.

        Returns:
            The frames accepted, with their sequence numbers.
        """
        out: list[Received] = []
        if not data:
            return out
        pieces = bytes(data).split(DELIMITER)
        tail = pieces.pop()  # after the last delimiter: an incomplete frame, maybe empty
        if pieces:
            first = self._buf + pieces[0]
            self._buf = b""
            if self._skipping:  # the end of an overrun
                self._skipping = False
                self.bytes_discarded += len(first)
            elif first:
                self._piece(first, out)
            for p in pieces[1:]:
                if p:  # empty pieces are delimiter runs: no error
                    self._piece(p, out)
        if self._skipping:
            self.bytes_discarded += len(tail)
            return out
        buf = self._buf + tail if self._buf else tail
        if len(buf) > self._max_piece:
            self.overruns += 1
            self.bytes_discarded += len(buf)
            self.last_rejection = f"{len(buf)} bytes without a delimiter"
            self._skipping = True
            buf = b""
        self._buf = buf
        return out

    def reset(self) -> None:
        """Drop any partial frame (e.g. after reopening the port); counters are kept."""
        self._buf = b""
        self._skipping = False

    def _reject(self, piece: bytes, why: str) -> None:
        self.bytes_discarded += len(piece)
        self.last_rejection = why

    def _piece(self, piece: bytes, out: list[Received]) -> None:
        """Decode one delimited piece and append it to ``out`` if it is valid."""
        if len(piece) > self._max_piece:
            self.length_errors += 1
            return self._reject(piece, f"piece of {len(piece)} bytes; at most {self._max_piece}")
        try:
            raw = cobs.decode(piece)
        except cobs.DecodeError as exc:
            self.cobs_errors += 1
            return self._reject(piece, f"bad COBS: {exc}")
        n = len(raw)
        if n < MIN_FRAME_BYTES:
            self.length_errors += 1
            return self._reject(piece, f"frame of {n} bytes; at least {MIN_FRAME_BYTES}")
        if zlib.crc32(raw[:-4]) != int.from_bytes(raw[-4:], "little"):
            self.crc_errors += 1
            return self._reject(piece, "CRC mismatch")
        entry = self._table.get(raw[0])
        if entry is None:
            self.range_errors += 1
            return self._reject(piece, f"frame type {raw[0]:#04x} unknown or not accepted here")
        size, decode = entry
        if n != size:
            self.length_errors += 1
            return self._reject(piece, f"{FrameType(raw[0]).name} of {n} bytes; expected {size}")
        got = decode(raw)
        if got is None:
            self.range_errors += 1
            return self._reject(piece, self.last_rejection)
        self.frames_ok += 1
        out.append(got)
        return None

    # Per-type decoders: unpack, range-check, build. None means rejected (reason in
    # last_rejection).

    def _hello(self, raw: bytes) -> Received | None:
        v = _HELLO.unpack_from(raw)
        f = HelloFrame(*v[2:])
        bad = _check_hello(f, self.n_imus, self.n_motors)
        if bad is None and (f.n_imus != self.n_imus or f.n_motors != self.n_motors):
            bad = (
                f"HELLO announces {f.n_imus} IMUs and {f.n_motors} motors; "
                f"this side expects {self.n_imus} and {self.n_motors}"
            )
        if bad is not None:
            self.hello_mismatch = f
            self.last_rejection = bad
            return None
        self.hello = f
        return Received(v[1], f)

    def _imu(self, raw: bytes) -> Received | None:
        _, seq, t, imu, ax, ay, az, gx, gy, gz = _IMU.unpack_from(raw)
        if imu >= self.n_imus:
            self.last_rejection = f"IMU_SAMPLE imu = {imu}; allowed 0..{self.n_imus - 1}"
            return None
        return Received(seq, ImuSampleFrame(t, imu, (ax, ay, az), (gx, gy, gz)))

    def _state(self, raw: bytes) -> Received | None:
        v = self._state_unpack(raw)
        n = self.n_motors
        f = MotorStateFrame(v[2], v[3], v[4 : 4 + n], v[4 + n : 4 + 2 * n], v[4 + 2 * n :])
        bad = _check_state(f, self.n_imus, n)
        if bad is not None:
            self.last_rejection = bad
            return None
        return Received(v[1], f)

    def _command(self, raw: bytes) -> Received | None:
        v = self._command_unpack(raw)
        f = MotorCommandFrame(v[2], v[3:])
        bad = _check_command(f, self.n_imus, self.n_motors)
        if bad is not None:
            self.last_rejection = bad
            return None
        return Received(v[1], f)

    def _heartbeat(self, raw: bytes) -> Received | None:
        _, seq, t, echo = _HEARTBEAT.unpack_from(raw)
        return Received(seq, HeartbeatFrame(t, echo))

    def _fault(self, raw: bytes) -> Received | None:
        v = _FAULT.unpack_from(raw)
        f = FaultFrame(*v[2:])
        bad = _check_fault(f, self.n_imus, self.n_motors)
        if bad is not None:
            self.last_rejection = bad
            return None
        return Received(v[1], f)


# --------------------------------------------------------------------------- raw <-> SI

Array = NDArray[np.float64]


def _finite(name: str, values: Sequence[float] | Array) -> Array:
    a = np.asarray(values, dtype=float)
    if not np.all(np.isfinite(a)):
        raise ProtocolError(f"{name} = {a.tolist()!r} holds NaN or inf; allowed: finite values")
    return a


def imu_to_si(frame: ImuSampleFrame, hello: HelloFrame, t: float | None = None) -> ImuSample:
    """Convert a raw IMU frame to SI units.

    Args:
        frame: The raw sample.
        hello: The device's HELLO (scales).
        t: Sample time [s]; default ``frame.t_us`` as seconds (not unwrapped).

    Returns:
        The sample with gyro [rad/s] and acc [m/s^2].
    """
    ga, gg = hello.accel_scale, hello.gyro_scale
    ax, ay, az = frame.acc
    gx, gy, gz = frame.gyro
    return ImuSample(
        frame.imu,
        frame.t_us * 1e-6 if t is None else t,
        (gx * gg, gy * gg, gz * gg),
        (ax * ga, ay * ga, az * ga),
    )


def _counts(name: str, values: Sequence[float] | Array, scale: float) -> tuple[int, ...]:
    a = _finite(name, values)
    # A real sensor saturates at full scale; so does the emulated one.
    c = np.clip(np.rint(a / scale), INT16_RANGE[0], INT16_RANGE[1])
    return tuple(int(x) for x in c)


def imu_from_si(sample: ImuSample, hello: HelloFrame, t_us: int) -> ImuSampleFrame:
    """Convert an SI IMU sample to raw counts (for an emulated bridge).

    Args:
        sample: Gyro [rad/s] and acc [m/s^2]; values beyond full scale saturate.
        hello: The device's HELLO (scales).
        t_us: Device time [us].

    Raises:
        ProtocolError: If the sample holds NaN or inf.
    """
    acc = _counts("acc", sample.acc, hello.accel_scale)
    gyro = _counts("gyro", sample.gyro, hello.gyro_scale)
    return ImuSampleFrame(t_us, sample.imu, (acc[0], acc[1], acc[2]), (gyro[0], gyro[1], gyro[2]))


def _urad(name: str, angles: Sequence[float] | Array) -> tuple[int, ...]:
    a = _finite(name, angles)
    u = np.rint(a / URAD)
    if np.any(np.abs(u) > MAX_ANGLE_URAD):
        raise ProtocolError(
            f"{name} = {a.tolist()!r} [rad] is out of range; allowed +-{MAX_ANGLE_URAD * URAD} rad"
        )
    return tuple(int(x) for x in u)


def command_from_angles(
    angles: Sequence[float] | Array, mode: CommandMode = CommandMode.TRACK
) -> MotorCommandFrame:
    """Build a MOTOR_COMMAND from target angles, refusing NaN/inf before anything is sent.

    Args:
        angles: Target of every motor [rad]; rounded to the nearest urad.
        mode: HOLD or TRACK.

    Raises:
        ProtocolError: On NaN/inf, or a target beyond +-100 rad.
    """
    return MotorCommandFrame(int(mode), _urad("motor command targets", angles))


def command_angles(frame: MotorCommandFrame) -> Array:
    """Targets of a MOTOR_COMMAND [rad]."""
    return np.asarray(frame.targets_urad, dtype=float) * URAD


def motor_angles(frame: MotorStateFrame) -> Array:
    """Motor angles of a MOTOR_STATE [rad]."""
    return np.asarray(frame.positions_urad, dtype=float) * URAD


def motor_currents(frame: MotorStateFrame, hello: HelloFrame) -> Array:
    """Motor currents (or loads) of a MOTOR_STATE [A]."""
    return np.asarray(frame.currents, dtype=float) * hello.current_scale


def motor_state_from_si(
    t_us: int,
    cmd_seq: int,
    angles: Sequence[float] | Array,
    currents: Sequence[float] | Array,
    status: Sequence[int],
    hello: HelloFrame,
) -> MotorStateFrame:
    """Build a MOTOR_STATE from SI values (for an emulated bridge).

    Args:
        t_us: Device time [us].
        cmd_seq: Sequence number of the last valid command [-].
        angles: Motor angles [rad].
        currents: Motor currents [A]; saturate at the int16 range.
        status: :class:`MotorStatus` bits per motor.
        hello: The device's HELLO (current scale).

    Raises:
        ProtocolError: On NaN/inf or an angle beyond +-100 rad.
    """
    return MotorStateFrame(
        t_us,
        cmd_seq,
        _urad("motor angles", angles),
        _counts("motor currents", currents, hello.current_scale),
        tuple(int(s) for s in status),
    )


# --------------------------------------------------------------------------- bandwidth

#: Baud rates Linux termios offers (B115200 .. B4000000) [bit/s].
STANDARD_BAUDS = (
    115_200,
    230_400,
    460_800,
    500_000,
    576_000,
    921_600,
    1_000_000,
    1_152_000,
    1_500_000,
    2_000_000,
    2_500_000,
    3_000_000,
    3_500_000,
    4_000_000,
)
#: UART 8N1: start bit, 8 data bits, stop bit [bit per byte].
BITS_PER_BYTE_8N1 = 10
#: USB full-speed bulk ceiling: 19 packets of 64 bytes per 1 ms frame [B/s].
USB_FS_BULK_BYTES_PER_S = 19 * 64 * 1000


class Bandwidth(NamedTuple):
    """Link load of one configuration (see :func:`bandwidth`).

    Attributes:
        imu_sample_bytes: Wire size of IMU_SAMPLE [bytes].
        motor_state_bytes: Wire size of MOTOR_STATE [bytes].
        motor_command_bytes: Wire size of MOTOR_COMMAND [bytes].
        heartbeat_bytes: Wire size of HEARTBEAT [bytes].
        hello_bytes: Wire size of HELLO [bytes].
        device_to_host: Device-to-host load [B/s].
        host_to_device: Host-to-device load [B/s].
        bits_per_second: Busier direction at 8N1, no margin [bit/s].
        margin: Headroom factor applied [-].
        required_baud: ``bits_per_second * margin`` [bit/s].
        min_standard_baud: Smallest of :data:`STANDARD_BAUDS` at or above
            ``required_baud``, 0 if none is.
        usb_fs_fraction: Device-to-host load over the USB full-speed bulk ceiling [-].
    """

    imu_sample_bytes: int
    motor_state_bytes: int
    motor_command_bytes: int
    heartbeat_bytes: int
    hello_bytes: int
    device_to_host: int
    host_to_device: int
    bits_per_second: int
    margin: float
    required_baud: float
    min_standard_baud: int
    usb_fs_fraction: float


def bandwidth(
    n_imus: int = 3,
    n_motors: int = 6,
    imu_rate_hz: int = 1000,
    motor_rate_hz: int = 1000,
    command_rate_hz: int = 1000,
    heartbeat_rate_hz: int = 10,
    hello_rate_hz: int = 1,
    margin: float = 1.5,
) -> Bandwidth:
    """Bytes per second on the link and the UART rate that carries them.

    FAULT frames are events, not streams, and are left to the margin.

    Args:
        n_imus: IMUs [-].
        n_motors: Motors [-].
        imu_rate_hz: IMU_SAMPLE rate per IMU [Hz].
        motor_rate_hz: MOTOR_STATE rate [Hz].
        command_rate_hz: MOTOR_COMMAND rate [Hz].
        heartbeat_rate_hz: HEARTBEAT rate, each direction [Hz].
        hello_rate_hz: HELLO repetition rate [Hz].
        margin: Headroom factor on the busier direction [-].
    """
    imu = wire_bytes(FrameType.IMU_SAMPLE, n_motors)
    state = wire_bytes(FrameType.MOTOR_STATE, n_motors)
    cmd = wire_bytes(FrameType.MOTOR_COMMAND, n_motors)
    hb = wire_bytes(FrameType.HEARTBEAT, n_motors)
    hello = wire_bytes(FrameType.HELLO, n_motors)
    d2h = n_imus * imu_rate_hz * imu + motor_rate_hz * state + heartbeat_rate_hz * hb
    d2h += hello_rate_hz * hello
    h2d = command_rate_hz * cmd + heartbeat_rate_hz * hb
    bps = max(d2h, h2d) * BITS_PER_BYTE_8N1
    need = bps * margin
    std = next((b for b in STANDARD_BAUDS if b >= need), 0)
    return Bandwidth(
        imu,
        state,
        cmd,
        hb,
        hello,
        d2h,
        h2d,
        bps,
        margin,
        need,
        std,
        d2h / USB_FS_BULK_BYTES_PER_S,
    )


def next_seq(seq: int) -> int:
    """The sequence number after ``seq`` (uint16, wrapping)."""
    return (seq + 1) % SEQ_MODULO


def seq_gap(prev: int, seq: int) -> int:
    """Frames missing between two consecutive receptions (0 if none), modulo 2^16 [-]."""
    return (seq - prev - 1) % SEQ_MODULO
