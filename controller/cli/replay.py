"""``tdcr replay RUN_DIR``: re-run the estimators over a run's recorded sensor data."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from controller.replay import replay
from hardware.errors import DataError

NAME = "replay"
HELP = "re-run the estimators over a run's recorded raw sensor data and compare"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the command's arguments."""
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    p.add_argument("--json", type=Path, default=None, metavar="PATH",
                   help="write the replayed metrics to PATH")


def run(args: argparse.Namespace) -> int:
    """Run the command; exit 1 if the replay does not reproduce the run."""
    out = replay(args.run_dir)
    rep_path = args.run_dir / "report.json"
    if not rep_path.exists():
        raise DataError(f"{args.run_dir}: no report.json to compare with")
    orig = json.loads(rep_path.read_text()).get("estimation", {})
    same = True
    print(f"{'estimator':10s} {'run RMSE mm':>14s} {'replay RMSE mm':>15s} {'run max mm':>12s}"
          f" {'replay max mm':>14s} {'run bend mrad':>14s} {'replay bend':>12s}")
    for name, e in out["estimation"].items():
        o = orig.get(name, {})
        match = all(o.get(k) == e[k] for k in ("tip_rmse_mm", "tip_max_mm"))
        # reports from before the bend metric have none to compare
        match &= "bend_rmse_mrad" not in o or o["bend_rmse_mrad"] == e["bend_rmse_mrad"]
        same &= match
        print(f"{name:10s} {_f(o.get('tip_rmse_mm')):>14s} {_f(e['tip_rmse_mm']):>15s} "
              f"{_f(o.get('tip_max_mm')):>12s} {_f(e['tip_max_mm']):>14s}"
              f" {_f(o.get('bend_rmse_mrad')):>14s} {_f(e['bend_rmse_mrad']):>12s}"
              f"  {'exact' if match else 'DIFFERS'}")
    print(f"{out['ticks']} ticks replayed; {'reproduced exactly' if same else 'NOT reproduced'}")
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0 if same else 1


def _f(x: float | None) -> str:
    return "-" if x is None else f"{x:.4f}"
