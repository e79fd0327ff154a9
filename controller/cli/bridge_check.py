"""``tdcr bridge-check --port P``: handshake with a bridge and measure its link.

Opens the port, waits for HELLO (version and counts checked against the robot
description), then listens for ``--seconds`` and reports, per stream, the
frames received, the rate on the host clock and on the device clock, the
samples missing, the sequence gaps, every decoder rejection by cause, the
FAULTs, the arrival delays and the heartbeat echo. It sends only HEARTBEATs,
never a motor command, so the device stays as it booted: holding.

``--port virtual`` starts an emulated bridge (real time) in-process, with
optional ``--fault KEY=VALUE`` (the ``[faults]`` keys of an experiment).
Exit code 0 when every stream reaches ``--min-rate`` of its announced rate,
1 when not (or the port vanished), 2 when the handshake fails.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from hardware.description import load_description
from hardware.protocol import MotorStatus
from hardware.serial_link import DEFAULT_BAUD, HELLO_TIMEOUT_S, SerialLink

NAME = "bridge-check"
HELP = "handshake with the bridge on a serial port and report rates, gaps and faults"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the command's arguments."""
    p.add_argument("--port", required=True,
                   help="serial port (see 'tdcr ports'), or 'virtual' for an emulated bridge")
    p.add_argument("--baud", type=int, default=DEFAULT_BAUD, help="baud rate [bit/s]")
    p.add_argument("--seconds", type=float, default=2.0, metavar="S",
                   help="how long to listen [s] (default 2)")
    p.add_argument("--robot", type=Path, default=None, metavar="TOML",
                   help="robot description (default config/robot.toml): the counts to expect")
    p.add_argument("--hello-timeout", type=float, default=HELLO_TIMEOUT_S, metavar="S",
                   help=f"how long to wait for HELLO [s] (default {HELLO_TIMEOUT_S:g})")
    p.add_argument("--min-rate", type=float, default=0.9, metavar="F",
                   help="fail below this fraction of an announced rate (default 0.9)")
    p.add_argument("--fault", action="append", default=[], metavar="KEY=VALUE",
                   help="with --port virtual: inject a fault, e.g. imu_frame_loss=0.05")


class _Stream:
    """Counts of one stream over the listening window."""

    def __init__(self) -> None:
        self.n = 0
        self.first_us: int | None = None
        self.last_us = 0

    def add(self, t_us: int) -> None:
        if self.first_us is None:
            self.first_us = t_us
        self.n += 1
        self.last_us = t_us

    def device_rate(self) -> float:
        if self.first_us is None or self.n < 2 or self.last_us <= self.first_us:
            return float("nan")
        return (self.n - 1) / ((self.last_us - self.first_us) * 1e-6)


def run(args: argparse.Namespace) -> int:
    """Run the command."""
    from hardware.errors import ConfigError

    if args.seconds <= 0.0:
        raise ConfigError("--seconds", "seconds", args.seconds, "a duration > 0 s")
    desc = load_description(args.robot) if args.robot is not None else load_description()
    bridge: Any = None
    port = args.port
    if args.fault and port != "virtual":
        raise ConfigError("--fault", "fault", args.fault, "only with --port virtual")
    if port == "virtual":
        from hardware.sim.config import load_sim_config
        from hardware.virtual_bridge import VirtualBridge, fault_table, parse_faults

        faults = parse_faults(fault_table(args.fault), "--fault")
        bridge = VirtualBridge(desc, load_sim_config(), faults=faults, lockstep=False)
        port = bridge.open()
    link = SerialLink(port, args.baud, desc.n_imus, desc.n_motors, args.hello_timeout)
    try:
        link.open()
        if bridge is not None:
            bridge.start()
        hello = link.wait_hello()
        return _listen(link, hello, args, "virtual bridge " + port if bridge else port)
    finally:
        link.close()
        if bridge is not None:
            bridge.stop()


def _count(link: SerialLink, imu: list[_Stream], delays: list[float], t0: float,
           t_end: float) -> None:
    """Add the samples received in [t0, t_end] (host clock) to the per-IMU counts."""
    samples, _ = link.take()
    for i, tu, _g, _a, rx in samples:
        if t0 <= rx <= t_end:
            imu[i].add(tu)
            delays.append(rx * 1e6 - tu)


def _listen(link: SerialLink, hello: Any, args: argparse.Namespace, name: str) -> int:
    print(f"bridge-check {name} at {args.baud} baud")
    print(f"device: protocol {hello.version}, {hello.n_imus} IMUs at {hello.imu_rate_hz} Hz, "
          f"{hello.n_motors} motors, MOTOR_STATE at {hello.motor_rate_hz} Hz, watchdog "
          f"{hello.watchdog_ms} ms, target limit +-{hello.target_limit_urad * 1e-6:.3f} rad")
    link.take()
    s0 = link.stats()
    lost0, state0 = link.frames_lost, link.state_frames
    st_first = link.state[0] if link.state is not None else None
    imu = [_Stream() for _ in range(hello.n_imus)]
    delays: list[float] = []
    missing = [0] * hello.n_imus
    miss0 = list(link.imu_missing)
    t0 = time.monotonic()
    t_end = t0 + args.seconds
    while True:
        now = time.monotonic()
        if now >= t_end or link.failure is not None:
            break
        try:
            link.send_heartbeat(now)
        except Exception:  # noqa: BLE001 - a dead port is reported below
            break
        time.sleep(min(0.05, max(0.0, t_end - now)))
        _count(link, imu, delays, t0, t_end)
    _count(link, imu, delays, t0, t_end)
    span = min(time.monotonic(), t_end) - t0
    s1 = link.stats()
    for i in range(hello.n_imus):
        missing[i] = link.imu_missing[i] - miss0[i]
    n_state = link.state_frames - state0
    st_last = link.state
    dev_state = float("nan")
    if st_first is not None and st_last is not None and n_state > 1:
        dev_state = n_state / ((st_last[0] - st_first) * 1e-6)

    print(f"listened {span:.2f} s")
    print(f"{'stream':<12} {'frames':>8} {'rate [Hz]':>10} {'announced':>10} "
          f"{'device-clock [Hz]':>18} {'missing':>8}")
    failures: list[str] = []
    rows = [(f"IMU {i}", s.n, s.device_rate(), hello.imu_rate_hz, missing[i])
            for i, s in enumerate(imu)]
    rows.append(("MOTOR_STATE", n_state, dev_state, hello.motor_rate_hz,
                 s1["state_missing"] - s0["state_missing"]))
    for label, n, dev_rate, announced, miss in rows:
        rate = n / span if span > 0 else float("nan")
        print(f"{label:<12} {n:>8d} {rate:>10.1f} {announced:>10d} {dev_rate:>18.1f} {miss:>8d}")
        if n == 0:
            failures.append(f"no {label} frame")
        elif rate < args.min_rate * announced:
            failures.append(f"{label} at {rate:.0f} Hz < {args.min_rate:g} x {announced} Hz")
    rej0, rej1 = s0["rejected"], s1["rejected"]
    rej = {k: rej1[k] - rej0[k] for k in rej1}
    print(f"link: {link.frames_lost - lost0} frames lost (sequence gaps), "
          f"{sum(rej.values())} rejected (" + ", ".join(f"{k} {v}" for k, v in rej.items())
          + f"), {s1['bytes_discarded'] - s0['bytes_discarded']} bytes discarded")
    if delays:
        d = np.asarray(delays)
        d -= d.min()
        print(f"arrival delay beyond the fastest sample [ms]: p50 {np.percentile(d, 50) / 1e3:.2f}"
              f"  p99 {np.percentile(d, 99) / 1e3:.2f}  max {d.max() / 1e3:.2f}")
    if link.echo_delays:
        e = np.asarray(link.echo_delays) * 1e3
        print(f"heartbeat echo [ms]: min {e.min():.2f}  median {np.median(e):.2f} "
              "(round trip plus up to one device heartbeat period)")
    else:
        print("heartbeat echo: none received")
    faults = {k: v - s0["faults"].get(k, 0) for k, v in s1["faults"].items()}
    faults = {k: v for k, v in faults.items() if v}
    print("faults: " + (", ".join(f"{k} x{v}" for k, v in faults.items()) if faults else "none"))
    if st_last is not None:
        bits = st_last[1].status
        holding = all(b & MotorStatus.HOLDING for b in bits)
        names = sorted({f.name for b in bits for f in MotorStatus if b & f and f.name})
        print(f"motors: {'HOLDING' if holding else 'not all holding'} (status {', '.join(names)};"
              " bridge-check sends no motor commands)")
    if link.failure is not None:
        failures.append(f"the port vanished: {link.failure}")
    if failures:
        print("result: FAIL: " + "; ".join(failures))
        return 1
    print("result: OK")
    return 0
