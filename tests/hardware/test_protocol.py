"""The bridge wire protocol: round trips, rejections, resync, bandwidth, fuzz."""

from __future__ import annotations

import importlib.util
import math
import re
import struct
import sys
import types
import zlib
from pathlib import Path

import numpy as np
import pytest
from cobs import cobs
from hypothesis import given, settings
from hypothesis import strategies as st

from hardware import protocol as P
from hardware.errors import TdcrError
from hardware.messages import ImuSample

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "protocol.md"


def _load_fuzz() -> types.ModuleType:
    spec = importlib.util.spec_from_file_location(
        "fuzz_protocol", ROOT / "bench" / "fuzz_protocol.py"
    )
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["fuzz_protocol"] = mod  # dataclasses look the module up
    spec.loader.exec_module(mod)
    return mod


fuzz = _load_fuzz()


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def same(a: P.Received, b: P.Received) -> bool:
    return a.seq == b.seq and type(a.frame) is type(b.frame) and a.frame == b.frame


# --------------------------------------------------------------------------- strategies

u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFFFFFF)
i16 = st.integers(-(2**15), 2**15 - 1)
angle = st.integers(-P.MAX_ANGLE_URAD, P.MAX_ANGLE_URAD)


def scale(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi).map(f32).filter(lambda x: lo <= x <= hi)


@st.composite
def frames(draw: st.DrawFn) -> tuple[P.Frame, int, int]:
    """A valid frame with the IMU and motor counts it belongs to."""
    n_imus = draw(st.integers(1, P.MAX_IMUS))
    n = draw(st.integers(1, P.MAX_MOTORS))
    kind = draw(st.sampled_from(list(P.FrameType)))
    f: P.Frame
    if kind is P.FrameType.HELLO:
        f = P.HelloFrame(
            P.PROTOCOL_VERSION,
            n_imus,
            n,
            draw(st.integers(*P.RATE_RANGE_HZ)),
            draw(st.integers(*P.RATE_RANGE_HZ)),
            draw(st.integers(*P.WATCHDOG_RANGE_MS)),
            draw(st.integers(1, P.MAX_ANGLE_URAD)),
            draw(scale(*P.ACCEL_SCALE_RANGE)),
            draw(scale(*P.GYRO_SCALE_RANGE)),
            draw(scale(*P.CURRENT_SCALE_RANGE)),
        )
    elif kind is P.FrameType.IMU_SAMPLE:
        f = P.ImuSampleFrame(
            draw(u32),
            draw(st.integers(0, n_imus - 1)),
            draw(st.tuples(i16, i16, i16)),
            draw(st.tuples(i16, i16, i16)),
        )
    elif kind is P.FrameType.MOTOR_STATE:
        f = P.MotorStateFrame(
            draw(u32),
            draw(u16),
            tuple(draw(st.lists(angle, min_size=n, max_size=n))),
            tuple(draw(st.lists(i16, min_size=n, max_size=n))),
            tuple(draw(st.lists(st.integers(0, P.STATUS_MASK), min_size=n, max_size=n))),
        )
    elif kind is P.FrameType.MOTOR_COMMAND:
        f = P.MotorCommandFrame(
            draw(st.sampled_from([0, 1])), tuple(draw(st.lists(angle, min_size=n, max_size=n)))
        )
    elif kind is P.FrameType.HEARTBEAT:
        f = P.HeartbeatFrame(draw(u32), draw(u32))
    else:
        code = draw(st.sampled_from(list(P.FaultCode)))
        if code is P.FaultCode.IMU_NOT_RESPONDING:
            unit = draw(st.integers(0, n_imus - 1))
        elif code in (
            P.FaultCode.MOTOR_OVERLOAD,
            P.FaultCode.MOTOR_NOT_RESPONDING,
            P.FaultCode.COMMAND_OUT_OF_RANGE,
        ):
            unit = draw(st.integers(0, n - 1))
        else:
            unit = P.NO_INDEX
        f = P.FaultFrame(draw(u32), int(code), unit, draw(u16))
    return f, n_imus, n


# --------------------------------------------------------------------------- round trips


@settings(max_examples=400, deadline=None)
@given(frames(), u16, st.data())
def test_every_frame_type_round_trips_whole_and_in_pieces(
    fr: tuple[P.Frame, int, int], seq: int, data: st.DataObject
) -> None:
    f, n_imus, n = fr
    wire = P.encode(f, seq)
    assert wire[0] == 0 and wire[-1] == 0 and 0 not in wire[1:-1]
    assert len(wire) == P.wire_bytes(P.FrameType(cobs.decode(wire[1:-1])[0]), n)
    dec = P.StreamDecoder(n_imus, n)
    (got,) = dec.feed(wire)
    assert same(got, P.Received(seq, f))
    # The same bytes cut at arbitrary points decode to the same frame.
    cuts = sorted(data.draw(st.lists(st.integers(0, len(wire)), max_size=6)))
    dec2 = P.StreamDecoder(n_imus, n)
    out: list[P.Received] = []
    for a, b in zip([0, *cuts], [*cuts, len(wire)], strict=True):
        out += dec2.feed(memoryview(wire)[a:b])
    assert len(out) == 1 and same(out[0], got)
    assert dec.rejected == 0 and dec2.rejected == 0 and dec2.buffered == 0


def test_hello_is_remembered_and_direction_filter_applies() -> None:
    hello = doc_vectors()[0][1]
    assert isinstance(hello, P.HelloFrame)
    host = P.StreamDecoder(3, 6, accept=P.DEVICE_TO_HOST)
    host.feed(P.encode(hello, 0))
    assert host.hello == hello
    cmd = P.command_from_angles([0.0] * 6)
    assert host.feed(P.encode(cmd, 1)) == []  # a host never receives commands
    assert host.range_errors == 1
    device = P.StreamDecoder(3, 6, accept=P.HOST_TO_DEVICE)
    assert device.feed(P.encode(hello, 0)) == [] and device.range_errors == 1
    assert same(device.feed(P.encode(cmd, 1))[0], P.Received(1, cmd))


# --------------------------------------------------------------------------- the spec page


TYPE_OF = {cls: t for t, cls in P.FRAME_CLASSES.items()}


def doc_vectors() -> list[tuple[int, P.Frame, bytes, bytes]]:
    """(seq, frame, frame bytes, wire bytes) of every test vector in docs/protocol.md."""
    text = DOC.read_text()
    found = re.findall(
        r"^([A-Z_]+) seq=(\d+) (.*)\nframe ((?:[0-9a-f]{2} ?)+)\nwire  ((?:[0-9a-f]{2} ?)+)$",
        text,
        re.M,
    )
    out = []
    for name, seq, fields, fr, wire in found:
        cls = P.FRAME_CLASSES[P.FrameType[name]]
        kw: dict[str, object] = {}
        for item in fields.split():
            k, v = item.split("=")
            if "," in v:
                kw[k] = tuple(int(x) for x in v.split(","))
            elif "." in v or "e" in v:
                kw[k] = f32(float(v))
            else:
                kw[k] = int(v)
        out.append((int(seq), cls(**kw), bytes.fromhex(fr), bytes.fromhex(wire)))
    return out


def test_doc_vectors_cover_every_type_and_match_the_codec() -> None:
    vectors = doc_vectors()
    assert {type(f) for _, f, _, _ in vectors} == set(P.FRAME_CLASSES.values())
    dec = P.StreamDecoder(3, 6)
    for seq, f, fr, wire in vectors:
        assert P.encode(f, seq) == wire
        assert cobs.decode(wire[1:-1]) == fr
        # The CRC is zlib.crc32 of type, seq and payload, little-endian.
        assert fr[-4:] == zlib.crc32(fr[:-4]).to_bytes(4, "little")
        assert fr[0] == TYPE_OF[type(f)]
        assert int.from_bytes(fr[1:3], "little") == seq
        (got,) = dec.feed(wire)
        assert same(got, P.Received(seq, f))


def test_doc_size_table_matches_the_codec() -> None:
    text = DOC.read_text()
    rows = re.findall(
        r"^\| 0x0(\d) \| ([A-Z_]+) \| [^|]+ \| ([^|]+) \| ([^|]+) \| ([^|]+) \|$", text, re.M
    )
    assert len(rows) == 6

    def size(expr: str, n: int) -> int:
        m = re.fullmatch(r"\s*(\d+)(?: \+ (\d+) n_motors)?\s*", expr)
        assert m, expr
        return int(m[1]) + int(m[2] or 0) * n

    for code, name, payload, frame, wire in rows:
        t = P.FrameType[name]
        assert int(code) == t
        for n in (1, 6, P.MAX_MOTORS):
            assert size(frame, n) == P.frame_bytes(t, n)
            assert size(payload, n) == P.frame_bytes(t, n) - 7
            assert size(wire, n) == P.wire_bytes(t, n)


def _num(s: str) -> float:
    return float(s.replace(",", ""))


def test_bandwidth_figures_on_the_doc_page_are_the_functions() -> None:
    b = P.bandwidth()
    text = DOC.read_text()
    sect = text[text.index("## 9. Bandwidth") : text.index("## 10.")]
    rows = re.findall(
        r"^\| (device → host|host → device) \| ([A-Z_]+) \| (\d+) \| (\d+) \| ([\d,]+) \|$",
        sect,
        re.M,
    )
    per_dir = {"device → host": 0.0, "host → device": 0.0}
    for direction, name, size, rate, load in rows:
        assert int(size) == P.wire_bytes(P.FrameType[name], 6)
        assert _num(load) == int(size) * int(rate)
        per_dir[direction] += _num(load)
    assert len(rows) == 6
    assert per_dir["device → host"] == b.device_to_host
    assert per_dir["host → device"] == b.host_to_device
    figures = [_num(x) for x in re.findall(r"\*\*([\d,.]+) (?:B/s|bit/s|baud|%)\*\*", sect)]
    assert figures == [
        b.device_to_host,
        b.host_to_device,
        b.bits_per_second,
        round(b.required_baud),
        b.min_standard_baud,
        round(100 * b.usb_fs_fraction, 1),
    ]


def test_bandwidth_is_the_sum_of_encoded_frame_sizes() -> None:
    hello = doc_vectors()[0][1]
    imu = P.ImuSampleFrame(0, 0, (1, 2, 3), (4, 5, 6))
    state = P.MotorStateFrame(0, 0, (1,) * 6, (2,) * 6, (1,) * 6)
    cmd = P.command_from_angles([0.5] * 6)
    hb = P.HeartbeatFrame(1, 2)
    size = {
        k: len(P.encode(f, 1))
        for k, f in {"hello": hello, "imu": imu, "state": state, "cmd": cmd, "hb": hb}.items()
    }
    b = P.bandwidth(
        n_imus=3,
        n_motors=6,
        imu_rate_hz=1000,
        motor_rate_hz=500,
        command_rate_hz=250,
        heartbeat_rate_hz=5,
        hello_rate_hz=2,
        margin=2.0,
    )
    d2h = 3000 * size["imu"] + 500 * size["state"] + 5 * size["hb"] + 2 * size["hello"]
    h2d = 250 * size["cmd"] + 5 * size["hb"]
    assert (b.device_to_host, b.host_to_device) == (d2h, h2d)
    assert b.bits_per_second == 10 * d2h and b.required_baud == 20 * d2h
    assert b.min_standard_baud >= b.required_baud
    smaller = [r for r in P.STANDARD_BAUDS if r < b.min_standard_baud]
    assert all(r < b.required_baud for r in smaller)


# --------------------------------------------------------------------------- rejections


def _flip_payload_bit(wire: bytes, bit: int) -> bytes:
    """Corrupt one bit of the frame and re-stuff it, so COBS stays valid."""
    raw = bytearray(cobs.decode(wire[1:-1]))
    raw[3 + bit // 8] ^= 1 << (bit % 8)
    return b"\x00" + cobs.encode(bytes(raw)) + b"\x00"


@pytest.mark.parametrize("bit", [0, 7, 40, 100])
def test_crc_rejection_is_counted(bit: int) -> None:
    f = P.ImuSampleFrame(5, 1, (100, -100, 8192), (1, 2, 3))
    bad = _flip_payload_bit(P.encode(f, 9), bit)
    dec = P.StreamDecoder(3, 6)
    assert dec.feed(bad) == []
    assert dec.crc_errors == 1 and dec.rejected == 1 and dec.frames_ok == 0
    assert dec.bytes_discarded == len(bad) - 2


def _raw(t: int, fmt: str, *v: object, seq: int = 3) -> bytes:
    return P.encode_raw(t, seq, struct.pack(fmt, *v))


Z6 = [0] * 6
RANGE_CASES = {
    "imu id": _raw(0x02, "<IB3h3h", 0, 3, *Z6),
    "unknown type": _raw(0x07, "<II", 0, 0),
    "type zero": _raw(0x00, "<II", 0, 0),
    "target beyond 100 rad": _raw(0x04, "<B6i", 1, 0, 0, P.MAX_ANGLE_URAD + 1, 0, 0, 0),
    "negative target beyond": _raw(0x04, "<B6i", 0, -(2**31), 0, 0, 0, 0, 0),
    "mode": _raw(0x04, "<B6i", 2, *Z6),
    "position beyond": _raw(0x03, "<IH6i6h6B", 0, 0, 2**31 - 1, *Z6[:5], *Z6, *Z6),
    "reserved status bit": _raw(0x03, "<IH6i6h6B", 0, 0, *Z6, *Z6, 0, 0, 0x20, 0, 0, 0),
    "fault code": _raw(0x06, "<IBBH", 0, 9, 255, 0),
    "fault motor unit": _raw(0x06, "<IBBH", 0, 2, 6, 0),
    "fault imu unit": _raw(0x06, "<IBBH", 0, 1, 3, 0),
    "fault general unit": _raw(0x06, "<IBBH", 0, 4, 0, 0),
    "hello version": _raw(0x01, "<HBBHHHifff", 2, 3, 6, 1000, 1000, 20, 10**7, 1e-3, 1e-3, 1e-3),
    "hello imus": _raw(0x01, "<HBBHHHifff", 1, 4, 6, 1000, 1000, 20, 10**7, 1e-3, 1e-3, 1e-3),
    "hello motors": _raw(0x01, "<HBBHHHifff", 1, 3, 8, 1000, 1000, 20, 10**7, 1e-3, 1e-3, 1e-3),
    "hello watchdog": _raw(0x01, "<HBBHHHifff", 1, 3, 6, 1000, 1000, 21, 10**7, 1e-3, 1e-3, 1e-3),
    "hello rate": _raw(0x01, "<HBBHHHifff", 1, 3, 6, 0, 1000, 20, 10**7, 1e-3, 1e-3, 1e-3),
    "hello nan": _raw(0x01, "<HBBHHHifff", 1, 3, 6, 1000, 1000, 20, 10**7, math.nan, 1e-3, 1e-3),
    "hello inf": _raw(0x01, "<HBBHHHifff", 1, 3, 6, 1000, 1000, 20, 10**7, 1e-3, math.inf, 1e-3),
    "hello negative": _raw(0x01, "<HBBHHHifff", 1, 3, 6, 1000, 1000, 20, 10**7, 1e-3, 1e-3, -1.0),
    "hello limit": _raw(0x01, "<HBBHHHifff", 1, 3, 6, 1000, 1000, 20, 0, 1e-3, 1e-3, 1e-3),
}


@pytest.mark.parametrize("case", sorted(RANGE_CASES))
def test_crc_valid_frame_with_a_field_out_of_range_is_rejected_and_counted(case: str) -> None:
    wire = RANGE_CASES[case]
    dec = P.StreamDecoder(3, 6)
    good = P.encode(P.HeartbeatFrame(1, 2), 4)
    out = dec.feed(wire + good)
    assert [r.seq for r in out] == [4]  # only the valid one
    assert dec.range_errors == 1 and dec.rejected == 1 and dec.crc_errors == 0
    assert dec.bytes_discarded == len(wire) - 2
    assert dec.last_rejection  # says why
    if case.startswith("hello"):
        assert dec.hello is None and dec.hello_mismatch is not None


def test_hello_version_mismatch_is_reported_not_silently_accepted() -> None:
    dec = P.StreamDecoder(3, 6)
    dec.feed(RANGE_CASES["hello version"])
    assert dec.hello is None
    assert dec.hello_mismatch is not None and dec.hello_mismatch.version == 2
    assert "version" in dec.last_rejection and "2" in dec.last_rejection


@pytest.mark.parametrize("delta", [-1, 1, -10, 40, 300])
def test_wrong_length_is_rejected_and_counted(delta: int) -> None:
    raw = cobs.decode(P.encode(P.command_from_angles([0.1] * 6), 5)[1:-1])
    payload = raw[3:-4]
    payload = payload[:delta] if delta < 0 else payload + bytes(1 + i % 255 for i in range(delta))
    dec = P.StreamDecoder(3, 6)
    assert dec.feed(P.encode_raw(raw[0], 5, payload)) == []
    assert dec.length_errors == 1 and dec.rejected == 1


def test_motor_frames_of_another_motor_count_are_length_errors() -> None:
    dec = P.StreamDecoder(3, 6)
    assert dec.feed(P.encode(P.command_from_angles([0.0] * 5), 1)) == []
    assert dec.feed(P.encode(P.MotorStateFrame(0, 0, (0,) * 7, (0,) * 7, (0,) * 7), 2)) == []
    assert dec.length_errors == 2


def test_short_frames_and_bad_cobs_are_counted() -> None:
    dec = P.StreamDecoder(3, 6)
    dec.feed(b"\x00" + cobs.encode(b"\x05\x01\x00\x02") + b"\x00")  # 4 bytes: no room for a CRC
    assert dec.length_errors == 1
    dec.feed(b"\x00\x09\x01\x02\x00")  # code byte points past the end
    assert dec.cobs_errors == 1
    assert dec.rejected == 2 and dec.frames_ok == 0


# --------------------------------------------------------------------------- resync, buffer


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=400), u16)
def test_resync_at_the_next_delimiter_after_garbage(garbage: bytes, seq: int) -> None:
    f = P.MotorStateFrame(7, 8, (1, -2, 3, -4, 5, -6), (0,) * 6, (1,) * 6)
    dec = P.StreamDecoder(3, 6)
    out = dec.feed(garbage + P.encode(f, seq))
    # Garbage can only yield a frame by a 2^-32 CRC accident; the frame itself must come.
    assert same(out[-1], P.Received(seq, f))
    assert dec.buffered == 0
    assert dec.bytes_discarded <= len(garbage)


@pytest.mark.parametrize("keep", [1, 2, 5, 20, 26])
def test_truncated_frame_costs_only_itself(keep: int) -> None:
    fa = P.ImuSampleFrame(1, 0, (1, 2, 3), (4, 5, 6))
    a = P.encode(fa, 10)
    b = P.ImuSampleFrame(2, 1, (7, 8, 9), (1, 1, 1))
    dec = P.StreamDecoder(3, 6)
    out = dec.feed(a[:keep] + P.encode(b, 11))
    assert same(out[-1], P.Received(11, b))
    if keep == len(a) - 1:
        # Only the trailing zero was lost: the next frame's leading zero ends it.
        assert len(out) == 2 and same(out[0], P.Received(10, fa)) and dec.rejected == 0
    else:
        assert len(out) == 1 and dec.rejected == (1 if keep > 1 else 0)


def test_buffer_is_bounded_and_overrun_is_counted() -> None:
    dec = P.StreamDecoder(3, 6)
    limit = max(P.wire_bytes(t, 6) for t in P.FrameType)
    junk = bytes((i % 255) + 1 for i in range(10_000))  # no zero anywhere
    for i in range(0, len(junk), 37):
        assert dec.feed(junk[i : i + 37]) == []
        assert dec.buffered <= limit
    assert dec.overruns == 1
    f = P.HeartbeatFrame(3, 4)
    out = dec.feed(P.encode(f, 1))
    assert same(out[0], P.Received(1, f))
    assert dec.bytes_discarded == len(junk) and dec.rejected == 1
    # One over-long piece delivered in a single read is refused as a length error.
    dec.feed(b"\x00" + junk[:500] + b"\x00")
    assert dec.length_errors == 1 and dec.buffered == 0


def test_delimiter_runs_are_not_errors() -> None:
    f = P.HeartbeatFrame(3, 4)
    dec = P.StreamDecoder(3, 6)
    out = dec.feed(b"\x00" * 50 + P.encode(f, 1) + b"\x00" * 50 + P.encode(f, 2))
    assert [x.seq for x in out] == [1, 2] and dec.rejected == 0 and dec.bytes_discarded == 0


# --------------------------------------------------------------------------- encoder refusals


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_nan_or_inf_command_raises_before_anything_is_sent(bad: float) -> None:
    angles = [0.0, 0.1, bad, 0.0, 0.0, 0.0]
    with pytest.raises(P.ProtocolError, match="NaN or inf"):
        P.command_from_angles(angles)
    with pytest.raises(TdcrError):
        P.encode(P.MotorCommandFrame(1, tuple(angles)), 0)  # type: ignore[arg-type]
    assert issubclass(P.ProtocolError, TdcrError)


@pytest.mark.parametrize(
    ("frame", "seq", "match"),
    [
        (P.MotorCommandFrame(1, (P.MAX_ANGLE_URAD + 1,) + (0,) * 5), 0, "targets_urad"),
        (P.MotorCommandFrame(3, (0,) * 6), 0, "mode"),
        (P.MotorCommandFrame(1, ()), 0, "motors"),
        (P.MotorCommandFrame(1, (0.5,) * 6), 0, "integer"),  # type: ignore[arg-type]
        (P.HeartbeatFrame(1, 2), 70000, "seq"),
        (P.HeartbeatFrame(-1, 2), 0, "HeartbeatFrame"),
        (P.ImuSampleFrame(0, 16, (0, 0, 0), (0, 0, 0)), 0, "imu"),
        (P.ImuSampleFrame(0, 0, (0, 0, 40000), (0, 0, 0)), 0, "ImuSampleFrame"),
        (P.ImuSampleFrame(0, 0, (0, 0), (0, 0, 0)), 0, "3 axes"),  # type: ignore[arg-type]
        (P.MotorStateFrame(0, 0, (0,) * 6, (0,) * 6, (0x40,) * 6), 0, "status"),
        (P.MotorStateFrame(0, 0, (0,) * 6, (0,) * 5, (0,) * 6), 0, "currents"),
        (P.FaultFrame(0, 99, 255, 0), 0, "code"),
        (P.FaultFrame(0, 4, 0, 0), 0, "unit"),
        (P.HelloFrame(2, 3, 6, 1000, 1000, 20, 1, 1e-3, 1e-3, 1e-3), 0, "version"),
        (P.HelloFrame(1, 3, 6, 1000, 1000, 20, 1, math.nan, 1e-3, 1e-3), 0, "accel_scale"),
        ("not a frame", 0, "cannot encode"),
    ],
)
def test_encoder_refuses_out_of_range_fields(frame: object, seq: int, match: str) -> None:
    with pytest.raises(P.ProtocolError, match=match):
        P.encode(frame, seq)  # type: ignore[arg-type]


def test_command_beyond_protocol_range_raises() -> None:
    with pytest.raises(P.ProtocolError, match="out of range"):
        P.command_from_angles([0.0, 100.001, 0, 0, 0, 0])


# --------------------------------------------------------------------------- raw <-> SI


HELLO = P.HelloFrame(
    1,
    3,
    6,
    1000,
    1000,
    20,
    12_000_000,
    f32(4 * 9.80665 / 32768),
    f32(math.radians(2000) / 32768),
    f32(0.001),
)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-1e4, 1e4), min_size=6, max_size=6))
def test_imu_si_round_trip_within_half_a_count_and_saturates(v: list[float]) -> None:
    s = ImuSample(
        2, 0.5, (v[0] * 1e-3, v[1] * 1e-3, v[2] * 1e-3), (v[3] * 1e-2, v[4] * 1e-2, v[5] * 1e-2)
    )
    raw = P.imu_from_si(s, HELLO, 500_000)
    back = P.imu_to_si(raw, HELLO)
    assert back.imu == 2 and back.t == pytest.approx(0.5)
    for x, y, sc in [
        *zip(s.acc, back.acc, [HELLO.accel_scale] * 3, strict=True),
        *zip(s.gyro, back.gyro, [HELLO.gyro_scale] * 3, strict=True),
    ]:
        full = 32767 * sc
        if abs(x) < full:
            assert abs(x - y) <= 0.5 * sc + 1e-12
        else:
            assert abs(y) >= full - sc and np.sign(y) == np.sign(x)


def test_imu_from_si_rejects_nan() -> None:
    with pytest.raises(P.ProtocolError, match="NaN or inf"):
        P.imu_from_si(ImuSample(0, 0.0, (0.0, math.nan, 0.0), (0.0, 0.0, 0.0)), HELLO, 0)


def test_gravity_reads_8192_counts_at_4g_full_scale() -> None:
    raw = P.imu_from_si(ImuSample(0, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 9.80665)), HELLO, 0)
    assert raw.acc == (0, 0, 8192)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.floats(-99.0, 99.0), min_size=6, max_size=6),
    st.lists(st.floats(-30.0, 30.0), min_size=6, max_size=6),
)
def test_motor_si_round_trips(angles: list[float], amps: list[float]) -> None:
    cmd = P.command_from_angles(angles)
    np.testing.assert_allclose(P.command_angles(cmd), angles, atol=0.5e-6 + 1e-12)
    st_ = P.motor_state_from_si(1, 2, angles, amps, [1] * 6, HELLO)
    dec = P.StreamDecoder(3, 6)
    (got,) = dec.feed(P.encode(st_, 0))
    assert isinstance(got.frame, P.MotorStateFrame)
    np.testing.assert_allclose(P.motor_angles(got.frame), angles, atol=0.5e-6 + 1e-12)
    np.testing.assert_allclose(
        P.motor_currents(got.frame, HELLO), amps, atol=0.5 * HELLO.current_scale + 1e-9
    )


def test_sequence_helpers_wrap() -> None:
    assert P.next_seq(65535) == 0 and P.next_seq(7) == 8
    assert P.seq_gap(65535, 0) == 0 and P.seq_gap(65534, 1) == 2 and P.seq_gap(5, 6) == 0


@pytest.mark.parametrize(("n_imus", "n_motors"), [(0, 6), (17, 6), (3, 0), (3, 33)])
def test_decoder_refuses_impossible_counts(n_imus: int, n_motors: int) -> None:
    with pytest.raises(P.ProtocolError):
        P.StreamDecoder(n_imus, n_motors)


# --------------------------------------------------------------------------- fuzz


@pytest.mark.timeout(120)
def test_short_fuzz_no_crash_no_hang_no_corrupted_accept_and_resync() -> None:
    # hang: a feed using over 1 s of CPU (a busy machine's GC pauses reached the
    # bench's 100 ms once); a real hang is caught by the SIGALRM guard anyway
    r = fuzz.run_fuzz(20_000, seed=7, raise_errors=True, hang_s=1.0)  # a crash raises
    assert r.mutated == 20_000 and r.intact == 20_000
    assert r.crashes == 0
    assert r.hangs == 0
    assert r.accepted_corrupted == 0
    assert r.resync_checked == 20_000 and r.resync_failures == 0
    assert r.silent_losses == 0
    s = r.stats
    assert s is not None and s.frames_ok == r.intact + r.benign
    # Every rejection path was exercised.
    assert min(s.cobs_errors, s.length_errors, s.crc_errors, s.range_errors, s.overruns) > 0
    assert set(r.kinds) == set(fuzz.KINDS)


def test_fuzz_catches_a_protocol_without_crc(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(P, "zlib", types.SimpleNamespace(crc32=lambda data: 0))
    r = fuzz.run_fuzz(2_000, seed=3)
    assert r.accepted_corrupted > 0


def test_fuzz_catches_a_decoder_without_range_checks(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(P, "_check_command", lambda f, n_imus, n_motors: None)
    r = fuzz.run_fuzz(2_000, seed=3)
    assert r.accepted_corrupted > 0


def test_fuzz_catches_framing_without_the_leading_delimiter(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    encode, mutate = P.encode, fuzz.mutate

    def trailing_only(f: P.Frame, seq: int) -> bytes:
        return encode(f, seq)[1:]

    def mutate_trailing_only(rng: object, kind: str, wire: bytes, seq: int) -> tuple[bytes, bool]:
        w, ok = mutate(rng, kind, b"\x00" + wire, seq)
        return (w[1:] if w[:1] == b"\x00" else w), ok

    monkeypatch.setattr(P, "encode", trailing_only)
    monkeypatch.setattr(fuzz, "mutate", mutate_trailing_only)
    r = fuzz.run_fuzz(2_000, seed=3)
    assert r.resync_failures > 0 and r.accepted_corrupted == 0
