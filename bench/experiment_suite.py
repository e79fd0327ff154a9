"""The paper's experiment suite on the sim: every config, one table beside the paper's figures.

Runs each experiment in ``config/experiments/`` with ``tdcr run`` (telemetry
on), checks that the run wrote report.json, its PNG plots and a ``.rrd`` that
``rerun rrd verify`` accepts, and tabulates tracking and estimation RMSEs per
estimator next to the paper's hardware figures (Peng et al., RA-L 2024,
Section IV). By default each run is shortened to ``--duration 8`` except
payload_sweep (its stages need the whole run); durability is skipped unless
``--durability`` is given (1800 s, ~20 min wall).

    .venv/bin/python bench/experiment_suite.py [--duration 8] [--full] [--durability]
        [--only NAME ...] [--set KEY=VALUE ...] [--json PATH] [--markdown PATH]
    .venv/bin/python bench/experiment_suite.py --from-json PATH   # re-render a table

Exit status 1 if any run failed or missed an artefact.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
EXPERIMENTS = ROOT / "config" / "experiments"
ESTIMATORS = ("tendon", "paper", "tdcr", "fused")

#: The paper's hardware figures (Section IV), as text for the table.
PAPER = {
    "shape_deformation": "Fig. 7: ours 5-15 mm (max 25), conv 20-60 mm (max 110)",
    "track_waypoints3": "Fig. 8: ours ~20 mm RMSE, conv ~60 mm",
    "track_waypoints4": "Fig. 8: ours ~20 mm RMSE, conv ~60 mm",
    "track_circle": "Fig. 8: ours ~20 mm RMSE, conv ~60 mm",
    "track_spiral": "Fig. 8: ours ~20 mm RMSE, conv ~60 mm",
    "track_figure8": "Fig. 8: ours ~20 mm RMSE, conv ~60 mm",
    "track_spark": "Fig. 8: ours ~20 mm RMSE, conv ~60 mm",
    "track_circle_200g": "Fig. 11: ours 20-40 mm, conv 40-200 mm",
    "payload_sweep": "Fig. 10: ours 13 -> 28 mm, conv 29 -> 210 mm (80 -> 480 g)",
    "push_disturbance": "Fig. 9: qualitative (shapes follow the pushes)",
    "durability": "Fig. 6: roll/pitch error < 5 deg; >= 1800 s",
    "max_tip_velocity": "Fig. 5: 790 mm/s peak",
    "bending_range": "Fig. 3: 82.5 / 88.5 / 90.5 deg",
}


def _rerun() -> str | None:
    return shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")


def _verify_rrd(path: Path) -> bool:
    exe = _rerun()
    if exe is None:
        return False
    res = subprocess.run([exe, "rrd", "verify", str(path)], capture_output=True, text=True,
                         check=False)
    return res.returncode == 0


def run_one(name: str, duration: float | None, sets: list[str], out: Path) -> dict[str, Any]:
    """Run one experiment; return its report plus artefact checks."""
    rep_path = out / f"{name}.json"
    cmd = [sys.executable, "-m", "controller.cli", "run", name, "--out", str(out),
           "--json", str(rep_path), "--no-progress"]
    if duration is not None:
        cmd += ["--duration", f"{duration:g}"]
    for s in sets:
        cmd += ["--set", s]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    row: dict[str, Any] = {"experiment": name, "exit": res.returncode, "wall_s": round(wall, 1),
                           "command": " ".join(["tdcr", *cmd[3:]])}
    if not rep_path.exists():
        row["error"] = (res.stderr.strip().splitlines() or ["no report"])[-1]
        return row
    rep = json.loads(rep_path.read_text())
    run_dir = Path(rep["run_dir"])
    row["report"] = rep
    row["pngs"] = sorted(p.name for p in run_dir.glob("*.png"))
    rrds = sorted(run_dir.glob("*.rrd"))
    row["rrd_ok"] = bool(rrds) and all(_verify_rrd(p) for p in rrds)
    return row


def _f(v: Any, nd: int = 1) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def table(rows: list[dict[str, Any]]) -> str:
    """A markdown table of the suite."""
    head = ("| experiment | s | tracking tip RMSE [mm] | control [mm] | roll/pitch RMS [deg] | "
            + " | ".join(f"{e} [mm]" for e in ESTIMATORS)
            + " | bend " + "/".join(ESTIMATORS) + " [mrad] | PCC floor [mm]"
            + " | other | paper (hardware) |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        name = r["experiment"]
        rep = r.get("report")
        if rep is None:
            lines.append(f"| {name} | | FAILED: {r.get('error', '')} | | | | | | | | | | "
                         f"{PAPER.get(name, '')} |")
            continue
        tr = rep["tracking"]
        est = rep["estimation"]
        rp = (f"{_f(tr.get('roll_rms_deg'), 2)} / {_f(tr.get('pitch_rms_deg'), 2)}"
              if tr.get("roll_rms_deg") is not None else "-")
        other = []
        if "stages" in rep and name != "payload_sweep":
            other.append("peak error tendon/paper/fused [mm]: " + "; ".join(
                f"{s['name']} {_f(s['estimation']['tendon']['tip_max_mm'])}/"
                f"{_f(s['estimation']['paper']['tip_max_mm'])}/"
                f"{_f(s['estimation']['fused']['tip_max_mm'])}" for s in rep["stages"]))
        elif "stages" in rep:
            st = rep["stages"]
            other.append("stages tendon/paper/fused: " + "; ".join(
                f"{s['payload_kg'] * 1000:.0f} g {_f(s['estimation']['tendon']['tip_rmse_mm'])}/"
                f"{_f(s['estimation']['paper']['tip_rmse_mm'])}/"
                f"{_f(s['estimation']['fused']['tip_rmse_mm'])}" for s in st))
        if "cycles" in rep:
            c = rep["cycles"]
            other.append(f"{len(c)} cycles")
            if rep.get("trend"):
                other.append("trend " + json.dumps(rep["trend"])[:120])
        if name == "max_tip_velocity":
            other.append(f"peak {_f(rep.get('peak_tip_speed_mm_s'), 0)} mm/s")
        if name == "bending_range" and rep.get("max_bend_deg"):
            mb = rep["max_bend_deg"]
            other.append("max bend " + ", ".join(
                f"{k} " + "/".join(f"{x:.1f}" for x in v) for k, v in mb.items()
                if k in ("paper", "tdcr", "fused")))
        art = f"png {len(r['pngs'])}, rrd {'ok' if r['rrd_ok'] else 'MISSING/BAD'}"
        lines.append(
            f"| {name} | {_f(rep['duration_s'], 0)} | {_f(tr['tip_rmse_mm'])} | "
            f"{_f(tr.get('tip_rmse_vs_estimate_mm'))} | {rp} | "
            + " | ".join(_f(est.get(e, {}).get("tip_rmse_mm")) for e in ESTIMATORS)
            + " | " + "/".join(_f(est.get(e, {}).get("bend_rmse_mrad")) for e in ESTIMATORS)
            + f" | {_f(rep.get('model', {}).get('pcc_tip_rmse_mm'))}"
            + f" | {'; '.join(other + [art])} | {PAPER.get(name, '')} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=8.0,
                   help="reference time per run [s] (payload_sweep and durability run whole)")
    p.add_argument("--full", action="store_true", help="each experiment's own duration")
    p.add_argument("--durability", action="store_true", help="include the 1800 s durability run")
    p.add_argument("--only", nargs="*", default=None, help="run just these experiments")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="passed to every tdcr run")
    p.add_argument("--out", type=Path, default=None, help="parent of the run dirs")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--markdown", type=Path, default=None)
    p.add_argument("--from-json", type=Path, default=None, metavar="PATH",
                   help="re-render the table of an earlier --json (runs nothing)")
    a = p.parse_args(argv)
    if a.from_json is not None:
        print(table(json.loads(a.from_json.read_text())))
        return 0
    names = sorted(x.stem for x in EXPERIMENTS.glob("*.toml"))
    if a.only:
        names = [n for n in names if n in a.only]
    elif not a.durability:
        names = [n for n in names if n != "durability"]
    out = a.out or Path(tempfile.mkdtemp(prefix="tdcr_suite_"))
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    try:
        from tqdm import tqdm

        it = tqdm(names, desc="suite", unit="run")
    except ImportError:  # pragma: no cover
        it = names
    for n in it:
        whole = a.full or n in ("payload_sweep", "durability")
        rows.append(run_one(n, None if whole else a.duration, a.sets, out))
    md = table(rows)
    print(md)
    bad = [r["experiment"] for r in rows
           if r.get("report") is None or not r.get("rrd_ok") or not r.get("pngs")
           or not r["report"].get("complete")]
    print(f"\nrun dirs under {out}; failed or incomplete: {', '.join(bad) or 'none'}")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    if a.markdown:
        a.markdown.write_text(md + "\n")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
