"""``tdcr report RUN_DIR``: re-draw a run's PNG figures and print its summary."""

from __future__ import annotations

import argparse
from pathlib import Path

from controller.render import load_report, render_run
from controller.report import summary_table

NAME = "report"
HELP = "re-draw a run dir's PNG figures and print its summary"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the command's arguments."""
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR",
                   help="a run dir written by tdcr run (report.json + trace.npz)")


def run(args: argparse.Namespace) -> int:
    """Run the command: the summary first, then the figures (exit 2 if one cannot be drawn)."""
    report = load_report(args.run_dir)
    print(summary_table(report))
    paths = render_run(args.run_dir)
    print(f"\n{len(paths)} figures written to {args.run_dir}:")
    for p in paths:
        print(f"  {p.name}")
    return 0
