"""``tdcr run EXPERIMENT``: run one experiment on the sim (default) or the robot."""

from __future__ import annotations

import argparse
import signal
import threading
from pathlib import Path

from controller.experiments import load_experiment
from controller.runner import BACKENDS, RunOptions, run_experiment

NAME = "run"
HELP = "run an experiment (a name under config/experiments/ or a TOML path)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the command's arguments."""
    p.add_argument("experiment", metavar="EXPERIMENT")
    p.add_argument("--backend", choices=BACKENDS, default="sim")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="reference time to run [s] (default: the experiment's)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a dotted key of the experiment, e.g. payload.mass_kg=0.2")
    p.add_argument("--seed", type=int, default=None, metavar="N")
    p.add_argument("--out", type=Path, default=Path("runs"), metavar="DIR",
                   help="parent folder of the run dir (default: runs)")
    p.add_argument("--json", type=Path, default=None, metavar="PATH",
                   help="also copy report.json to PATH")
    p.add_argument("--port", default=None, help="serial port (--backend serial)")
    p.add_argument("--baud", type=int, default=3_000_000,
                   help="baud rate (--backend serial; the protocol needs >= 2.5 Mbaud)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-telemetry", action="store_true", help="write no rerun recording")
    p.add_argument("--spawn", action="store_true",
                   help="open a rerun viewer on the live run (bound to 127.0.0.1)")
    p.add_argument("--connect", default=None, metavar="URL|PORT",
                   help="stream to a running rerun viewer on this machine")


def run(args: argparse.Namespace) -> int:
    """Run the command."""
    if threading.current_thread() is threading.main_thread():
        # Ctrl-C must stop a run even when started where SIGINT is inherited as
        # ignored (a background job of a non-interactive shell): partial report
        signal.signal(signal.SIGINT, signal.default_int_handler)
    sets = list(args.set)
    if args.seed is not None:
        sets.append(f"seed={args.seed}")
    exp = load_experiment(args.experiment, sets)
    opts = RunOptions(backend=args.backend, duration=args.duration, out=args.out,
                      json_path=args.json, port=args.port, baud=args.baud,
                      progress=not args.no_progress, telemetry=not args.no_telemetry,
                      spawn=args.spawn, connect=args.connect)
    report, _ = run_experiment(exp, opts)
    return 0 if report["complete"] else 1
