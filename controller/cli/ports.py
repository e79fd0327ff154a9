"""``tdcr ports``: list the serial ports (pyserial's ``comports``)."""

from __future__ import annotations

import argparse

from serial.tools import list_ports

NAME = "ports"
HELP = "list serial ports (device, description, hardware id)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the command's arguments."""
    p.add_argument("--all", action="store_true",
                   help="also ports without a known device behind them (e.g. bare /dev/ttyS*)")


def run(args: argparse.Namespace) -> int:
    """Run the command."""
    ports = sorted(list_ports.comports(include_links=False), key=lambda p: p.device)
    if not args.all:
        # Linux lists every legacy UART slot; keep those a driver actually claims.
        ports = [p for p in ports if p.hwid not in ("", "n/a") or p.description not in ("", "n/a")]
    if not ports:
        print("no serial ports found" + ("" if args.all else " (--all lists bare UART slots too)")
              + "; the virtual bridge needs none: --backend virtual")
        return 0
    rows = [(p.device, p.description or "-", p.hwid or "-") for p in ports]
    w0 = max(len("device"), *(len(r[0]) for r in rows))
    w1 = max(len("description"), *(len(r[1]) for r in rows))
    print(f"{'device':<{w0}}  {'description':<{w1}}  hwid")
    for dev, desc, hwid in rows:
        print(f"{dev:<{w0}}  {desc:<{w1}}  {hwid}")
    return 0
