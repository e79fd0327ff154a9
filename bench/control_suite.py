"""Closed-loop benchmark: trajectories x payloads x feedback estimators on the sim.

Prints one row per run: truth tracking, control error, per-estimator tip RMSE,
tick timing and QP failures, and writes all reports to --json.

    .venv/bin/python bench/control_suite.py                       # issue-4 table
    .venv/bin/python bench/control_suite.py --feedback paper tendon fused \
        --experiments track_circle track_spiral track_figure8 --payloads 0 0.2
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from controller.experiments import load_experiment
from controller.runner import RunOptions, run_experiment


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--experiments", nargs="+",
                    default=["track_circle", "track_spiral", "track_figure8"])
    ap.add_argument("--payloads", nargs="+", type=float, default=[0.0, 0.2])
    ap.add_argument("--feedback", nargs="+", default=["paper", "tendon"])
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=None, help="run dirs (default: a temp dir)")
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="tdcr_bench_"))
    rows = []
    hdr = (f"{'experiment':18s} {'kg':>4s} {'feedback':8s} {'track mm':>9s} {'ctrl mm':>8s}"
           f" {'tendon':>7s} {'paper':>7s} {'tdcr':>7s} {'fused':>7s} {'tick med':>8s}"
           f" {'p99 us':>7s} {'qp fail':>7s}")
    print(hdr, flush=True)
    for name in args.experiments:
        for kg in args.payloads:
            for fb in args.feedback:
                sets = [f"payload.mass_kg={kg}", f"controller.feedback={fb}",
                        f"seed={args.seed}", *args.set]
                exp = load_experiment(name, sets)
                rep, _ = run_experiment(exp, RunOptions(duration=args.duration, out=out,
                                                        progress=False, quiet=True,
                                                        telemetry=False))
                rows.append(rep)
                e = rep["estimation"]
                tr = rep["tracking"]
                tm = rep["timing"]

                def f(x: float | None) -> str:
                    return "-" if x is None else f"{x:.2f}"

                print(f"{name:18s} {kg:4.2f} {fb:8s} {f(tr['tip_rmse_mm']):>9s} "
                      f"{f(tr['tip_rmse_vs_estimate_mm']):>8s} "
                      + " ".join(f"{f(e.get(k, {}).get('tip_rmse_mm')):>7s}"
                                 for k in ("tendon", "paper", "tdcr", "fused"))
                      + f" {f(tm['tick_us_median']):>8s} {f(tm['tick_us_p99']):>7s}"
                      f" {rep['health']['qp_failures']:>7d}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
