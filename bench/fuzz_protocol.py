"""Fuzz the bridge wire decoder with mutated frames.

A stream alternates intact frames and mutated ones (bit flips, truncation, byte
loss, insertion, CRC-valid frames of the wrong length, broken COBS code bytes,
garbage runs, CRC-valid frames with out-of-range fields). It is cut into random
chunks, as a serial port delivers it, and fed to one ``StreamDecoder``.
Reported:

- crashes: exceptions raised by ``feed``;
- hangs: ``feed`` calls using more than ``--hang-ms`` of CPU time (and a SIGALRM
  guard on the whole run);
- accepted corrupted: decoded frames that differ from every frame sent there;
- resync failures: intact frames (each follows a mutated one) that did not decode;
- silent losses: mutated frames lost without any rejection being counted.

Usage: ``python bench/fuzz_protocol.py --frames 1000000``. The default suite
runs a short version (tests/hardware/test_protocol.py).
"""

from __future__ import annotations

import argparse
import random
import signal
import struct
import time
import traceback
from collections import Counter
from dataclasses import dataclass, field

from cobs import cobs

from hardware import protocol as P

N_IMUS = 3
N_MOTORS = 6
MAXU = P.MAX_ANGLE_URAD

KINDS = (
    "bitflip",
    "truncate",
    "delete",
    "insert",
    "bad_length",
    "bad_cobs",
    "garbage",
    "range",
)

# Payload layouts as docs/protocol.md states them, written out independently of
# hardware/protocol.py (as a firmware author would), to build invalid frames.
FMT_HELLO = "<HBBHHHifff"
FMT_IMU = "<IB3h3h"
FMT_STATE = f"<IH{N_MOTORS}i{N_MOTORS}h{N_MOTORS}B"
FMT_COMMAND = f"<B{N_MOTORS}i"
FMT_HEARTBEAT = "<II"
FMT_FAULT = "<IBBH"


def f32(x: float) -> float:
    """Round to the nearest float32, as HELLO carries scales."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def _angle(rng: random.Random) -> int:
    r = rng.random()
    if r < 0.05:
        return rng.choice((-MAXU, MAXU, 0))
    return rng.randint(-MAXU, MAXU)


def random_frame(rng: random.Random, n_imus: int = N_IMUS, n_motors: int = N_MOTORS) -> P.Frame:
    """A valid frame of a random type with random fields over their whole ranges."""
    t = rng.randrange(6)
    u32 = rng.getrandbits
    if t == 0:
        return P.ImuSampleFrame(
            u32(32),
            rng.randrange(n_imus),
            (rng.randint(-32768, 32767), rng.randint(-32768, 32767), rng.randint(-32768, 32767)),
            (rng.randint(-32768, 32767), rng.randint(-32768, 32767), rng.randint(-32768, 32767)),
        )
    if t == 1:
        return P.MotorStateFrame(
            u32(32),
            u32(16),
            tuple(_angle(rng) for _ in range(n_motors)),
            tuple(rng.randint(-32768, 32767) for _ in range(n_motors)),
            tuple(u32(5) for _ in range(n_motors)),
        )
    if t == 2:
        return P.MotorCommandFrame(rng.randrange(2), tuple(_angle(rng) for _ in range(n_motors)))
    if t == 3:
        return P.HeartbeatFrame(u32(32), u32(32))
    if t == 4:
        code = rng.choice(list(P.FaultCode))
        if code == P.FaultCode.IMU_NOT_RESPONDING:
            unit = rng.randrange(n_imus)
        elif code in (
            P.FaultCode.MOTOR_OVERLOAD,
            P.FaultCode.MOTOR_NOT_RESPONDING,
            P.FaultCode.COMMAND_OUT_OF_RANGE,
        ):
            unit = rng.randrange(n_motors)
        else:
            unit = P.NO_INDEX
        return P.FaultFrame(u32(32), int(code), unit, u32(16))
    return P.HelloFrame(
        P.PROTOCOL_VERSION,
        n_imus,
        n_motors,
        rng.randint(*P.RATE_RANGE_HZ),
        rng.randint(*P.RATE_RANGE_HZ),
        rng.randint(*P.WATCHDOG_RANGE_MS),
        rng.randint(1, MAXU),
        f32(rng.uniform(1e-6, 0.1)),
        f32(rng.uniform(1e-6, 0.01)),
        f32(rng.uniform(1e-6, 1.0)),
    )


def range_violation(rng: random.Random, seq: int) -> bytes:
    """A frame with a valid CRC and length but a field out of range (or unknown type)."""
    r = rng.randrange(9)
    u32 = rng.getrandbits
    if r == 0:  # IMU id beyond the IMUs
        t, pl = 0x02, struct.pack(FMT_IMU, u32(32), rng.randint(N_IMUS, 255), *([0] * 6))
    elif r == 1:  # motor position beyond +-100 rad
        pos = [0] * N_MOTORS
        pos[rng.randrange(N_MOTORS)] = rng.choice((1, -1)) * rng.randint(MAXU + 1, 2**31 - 1)
        t, pl = 0x03, struct.pack(FMT_STATE, 0, 0, *pos, *([0] * N_MOTORS), *([0] * N_MOTORS))
    elif r == 2:  # reserved status bit
        st = [0] * N_MOTORS
        st[rng.randrange(N_MOTORS)] = rng.choice((0x20, 0x40, 0x80)) | u32(5)
        t, pl = 0x03, struct.pack(FMT_STATE, 0, 0, *([0] * N_MOTORS), *([0] * N_MOTORS), *st)
    elif r == 3:  # command target beyond +-100 rad
        tg = [0] * N_MOTORS
        tg[rng.randrange(N_MOTORS)] = rng.choice((1, -1)) * rng.randint(MAXU + 1, 2**31 - 1)
        t, pl = 0x04, struct.pack(FMT_COMMAND, 1, *tg)
    elif r == 4:  # unknown mode
        t, pl = 0x04, struct.pack(FMT_COMMAND, rng.randint(2, 255), *([0] * N_MOTORS))
    elif r == 5:  # unknown fault code or a unit that does not exist
        if rng.random() < 0.5:
            pl = struct.pack(FMT_FAULT, 0, rng.choice((0, *range(9, 256))), P.NO_INDEX, 0)
        else:
            pl = struct.pack(FMT_FAULT, 0, 2, rng.randint(N_MOTORS, 255), 0)
        t = 0x06
    elif r == 6:  # unknown frame type (with a plausible payload)
        t = rng.choice((0x00, *range(0x07, 0x100)))
        pl = struct.pack(FMT_HEARTBEAT, u32(32), u32(32))
    else:  # HELLO: other version, other counts, or NaN / inf / negative scale
        fields: list[float] = [1, N_IMUS, N_MOTORS, 1000, 1000, 20, 12_000_000, 6e-4, 1e-3, 1e-3]
        which = rng.randrange(5)
        if which == 0:
            fields[0] = rng.choice((0, *range(2, 65536)))
        elif which == 1:
            fields[1] = rng.choice([n for n in range(256) if n != N_IMUS])
        elif which == 2:
            fields[2] = rng.choice([n for n in range(256) if n != N_MOTORS])
        elif which == 3:
            fields[5] = rng.choice((0, *range(21, 65536)))
        else:
            fields[rng.randint(7, 9)] = rng.choice((float("nan"), float("inf"), -1e-3, 0.0, 5.0))
        t, pl = 0x01, struct.pack(FMT_HELLO, *fields)
    return P.encode_raw(t, seq, pl)


def bad_length(rng: random.Random, wire: bytes, seq: int) -> bytes:
    """A CRC-valid frame whose payload is shorter or longer than its type allows."""
    raw = cobs.decode(wire[1:-1])
    payload = raw[3:-4]
    if rng.random() < 0.5:
        payload = payload[: len(payload) - rng.randint(1, len(payload))]
    else:
        payload += rng.randbytes(rng.randint(1, 300))
    return P.encode_raw(raw[0], seq, payload)


def bad_cobs(rng: random.Random, wire: bytes) -> bytes:
    """Replace one COBS code byte by another non-zero value."""
    enc = bytearray(wire[1:-1])
    codes, pos = [], 0
    while pos < len(enc):
        codes.append(pos)
        pos += enc[pos]
    i = rng.choice(codes)
    enc[i] = rng.choice([v for v in range(1, 256) if v != enc[i]])
    return b"\x00" + bytes(enc) + b"\x00"


def mutate(rng: random.Random, kind: str, wire: bytes, seq: int) -> tuple[bytes, bool]:
    """Mutate one encoded frame.

    Returns:
        The mutated bytes, and whether the original frame may still legitimately
        decode from them (e.g. a zero inserted next to a delimiter).
    """
    n = len(wire)
    if kind == "bitflip":
        b = bytearray(wire)
        for _ in range(rng.randint(1, 8)):
            b[rng.randrange(n)] ^= 1 << rng.randrange(8)
        return bytes(b), True
    if kind == "truncate":
        return wire[: rng.randint(2, n - 1)], True
    if kind == "delete":
        i = rng.randrange(n)
        return wire[:i] + wire[i + rng.randint(1, 8) :], True
    if kind == "insert":
        i = rng.randrange(n + 1)
        return wire[:i] + rng.randbytes(rng.randint(1, 16)) + wire[i:], True
    if kind == "bad_length":
        return bad_length(rng, wire, seq), False
    if kind == "bad_cobs":
        return bad_cobs(rng, wire), False
    if kind == "garbage":
        if rng.random() < 0.5:  # a long run without a delimiter: exercises the overrun
            return rng.randbytes(rng.randint(60, 600)).replace(b"\x00", b"\x01"), False
        return rng.randbytes(rng.randint(1, 64)), False
    if kind == "range":
        return range_violation(rng, seq), False
    raise ValueError(kind)


def same(a: P.Received, b: P.Received) -> bool:
    """Equal sequence number, frame type and fields (NamedTuples alone compare as tuples)."""
    return a.seq == b.seq and type(a.frame) is type(b.frame) and a.frame == b.frame


@dataclass
class FuzzResult:
    """Figures of one fuzz run."""

    mutated: int = 0
    intact: int = 0
    crashes: int = 0
    hangs: int = 0
    accepted_corrupted: int = 0
    resync_checked: int = 0
    resync_failures: int = 0
    silent_losses: int = 0
    benign: int = 0
    slowest_feed_s: float = 0.0
    slowest_feed_cpu_s: float = 0.0
    elapsed_s: float = 0.0
    kinds: Counter[str] = field(default_factory=Counter)
    stats: P.DecoderStats | None = None
    first_crash: str = ""


def run_fuzz(
    frames: int,
    seed: int = 1,
    batch: int = 500,
    hang_s: float = 0.1,
    raise_errors: bool = False,
) -> FuzzResult:
    """Feed ``frames`` mutated frames, each followed by an intact one, to a decoder.

    Args:
        frames: Number of mutated frames.
        seed: Random seed.
        batch: Mutated frames per checked batch, at most 32,767 (seq must not repeat).
        hang_s: A ``feed`` call using more CPU time than this counts as a hang [s].
        raise_errors: Re-raise the first exception from ``feed`` (for tests).
    """
    if not 1 <= batch < P.SEQ_MODULO // 2:
        raise ValueError(f"batch = {batch}; allowed 1..{P.SEQ_MODULO // 2 - 1}")
    rng = random.Random(seed)
    dec = P.StreamDecoder(N_IMUS, N_MOTORS)
    res = FuzzResult()
    seq = 0
    t0 = time.perf_counter()
    done = 0
    while done < frames:
        k = min(batch, frames - done)
        seq0 = seq
        parts: list[bytes] = []
        # expected[j] = (Received | None, mandatory, mutated slot with content)
        expected: list[tuple[P.Received | None, bool, bool]] = []
        lost_possible = 0
        for _ in range(k):
            for mutated in (True, False):
                f = random_frame(rng)
                rec = P.Received(seq, f)
                wire = P.encode(f, seq)
                if mutated:
                    kind = KINDS[rng.randrange(len(KINDS))]
                    res.kinds[kind] += 1
                    wire, may_survive = mutate(rng, kind, wire, seq)
                    has_content = any(wire)
                    expected.append((rec if may_survive else None, False, has_content))
                else:
                    expected.append((rec, True, False))
                parts.append(wire)
                seq = P.next_seq(seq)
        stream = b"".join(parts)
        rejected_before = dec.rejected
        decoded: list[P.Received] = []
        i = 0
        while i < len(stream):
            n = rng.choice((1, 2, 7, 16, 64, 256, 1024))
            chunk = stream[i : i + rng.randint(1, n)]
            i += len(chunk)
            t1, c1 = time.perf_counter(), time.thread_time()
            try:
                decoded.extend(dec.feed(chunk))
            except Exception:
                if raise_errors:
                    raise
                res.crashes += 1
                res.first_crash = res.first_crash or traceback.format_exc()
            # A hang is judged on this thread's CPU time, which a busy machine's
            # preemption does not inflate; wall time is reported beside it.
            dc = time.thread_time() - c1
            res.slowest_feed_s = max(res.slowest_feed_s, time.perf_counter() - t1)
            res.slowest_feed_cpu_s = max(res.slowest_feed_cpu_s, dc)
            if dc > hang_s:
                res.hangs += 1
        # Match decoded frames, in order, against what was sent (seq is unique in a batch).
        where = {(seq0 + j) % P.SEQ_MODULO: j for j in range(len(expected))}
        p = 0
        got = [False] * len(expected)
        for d in decoded:
            j = where.get(d.seq, -1)
            e = expected[j][0] if j >= p else None
            if e is None or not same(e, d):
                res.accepted_corrupted += 1
                continue
            got[j] = True
            p = j + 1
        for j, (_, mandatory, content) in enumerate(expected):
            if mandatory:
                res.intact += 1
                res.resync_checked += 1  # every intact frame follows a mutated one
                res.resync_failures += not got[j]
            else:
                res.mutated += 1
                res.benign += got[j]
                lost_possible += content and not got[j]
        # Every lost mutated frame with content must have cost at least one rejection.
        res.silent_losses += max(0, lost_possible - (dec.rejected - rejected_before))
        done += k
    res.elapsed_s = time.perf_counter() - t0
    res.stats = dec.stats
    return res


def decode_cost(seconds: int = 5, chunk: int = 4096, seed: int = 1) -> tuple[float, float]:
    """Decoder CPU cost on the reference traffic (3 IMUs x 1 kHz, MOTOR_STATE at 1 kHz).

    Returns:
        (CPU time per frame [s], CPU fraction of one core spent decoding [-]).
    """
    rng = random.Random(seed)
    frames: list[P.Frame] = []
    for k in range(1000 * seconds):
        frames += [
            P.ImuSampleFrame(k, i, (rng.randint(-500, 500), 3, 8192), (1, -2, rng.randint(-9, 9)))
            for i in range(N_IMUS)
        ]
        frames.append(P.MotorStateFrame(k, k % 65536, (k, -k, 0, 5, -5, 7), (100,) * 6, (1,) * 6))
    stream = b"".join(P.encode(f, i % P.SEQ_MODULO) for i, f in enumerate(frames))
    dec = P.StreamDecoder(N_IMUS, N_MOTORS)
    c0 = time.process_time()
    n = sum(len(dec.feed(stream[i : i + chunk])) for i in range(0, len(stream), chunk))
    cpu = time.process_time() - c0
    assert n == len(frames)
    return cpu / n, cpu / seconds


def _alarm(signum: int, frame: object) -> None:
    raise TimeoutError("fuzz run exceeded its time guard: a hang")


def main(argv: list[str] | None = None) -> int:
    """Run the fuzz and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100_000, help="mutated frames (default 1e5)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--hang-ms", type=float, default=100.0, help="feed() using more CPU [ms] hangs")
    ap.add_argument("--guard-s", type=float, default=3600.0, help="SIGALRM guard on the run [s]")
    a = ap.parse_args(argv)
    signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, a.guard_s)
    try:
        r = run_fuzz(a.frames, a.seed, hang_s=a.hang_ms * 1e-3)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
    s = r.stats
    assert s is not None
    print(f"fuzz_protocol: seed {a.seed}, {N_IMUS} IMUs, {N_MOTORS} motors")
    print(f"  mutated frames        {r.mutated:>12,}  (+ {r.intact:,} intact, interleaved)")
    print("  by kind               " + ", ".join(f"{k} {r.kinds[k]:,}" for k in KINDS))
    print(f"  crashes               {r.crashes:>12,}")
    print(
        f"  hangs                 {r.hangs:>12,}  (slowest feed(): CPU "
        f"{r.slowest_feed_cpu_s * 1e3:.2f} ms, wall {r.slowest_feed_s * 1e3:.2f} ms;"
        f" threshold {a.hang_ms:g} ms CPU)"
    )
    print(f"  accepted corrupted    {r.accepted_corrupted:>12,}")
    print(
        f"  resync failures       {r.resync_failures:>12,}  (of {r.resync_checked:,} intact "
        "frames right after a mutated one)"
    )
    print(f"  silent losses         {r.silent_losses:>12,}")
    print(
        f"  mutations harmless    {r.benign:>12,}  (original decoded intact, e.g. a zero "
        "inserted beside a delimiter)"
    )
    print(
        f"  decoder: ok {s.frames_ok:,}, cobs {s.cobs_errors:,}, length {s.length_errors:,}, "
        f"crc {s.crc_errors:,}, range {s.range_errors:,}, overruns {s.overruns:,}, "
        f"bytes discarded {s.bytes_discarded:,}"
    )
    print(f"  elapsed               {r.elapsed_s:>12.1f} s")
    per_frame, share = decode_cost()
    print(
        f"decode cost on reference traffic (4000 frames/s, 4 kB reads): "
        f"{per_frame * 1e6:.2f} us CPU per frame, {100 * share:.1f} % of one core"
    )
    if r.first_crash:
        print(r.first_crash)
    bad = r.crashes or r.hangs or r.accepted_corrupted or r.resync_failures or r.silent_losses
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
