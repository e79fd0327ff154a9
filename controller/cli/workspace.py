"""``tdcr workspace``: the reachable workspace from the bend limits (paper Fig. 4)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from controller.workspace import MAX_SAMPLES, MIN_SAMPLES, compute_workspace, plot_workspace
from estimation.kinematics import Kinematics
from hardware.description import DEFAULT_ROBOT, load_description

NAME = "workspace"
HELP = "sample the reachable workspace from the bend limits; draw the Y-Z slice"

PNG_NAME = "workspace_yz.png"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Register the command's arguments."""
    p.add_argument("--robot", type=Path, default=Path(DEFAULT_ROBOT), metavar="FILE",
                   help="robot description TOML (default: the reference robot)")
    p.add_argument("--samples", type=int, default=20_000, metavar="N",
                   help=f"samples per set, Y-Z slice and 3-D cloud ({MIN_SAMPLES} to "
                        f"{MAX_SAMPLES}; default 20000)")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="sampling seed")
    p.add_argument("--out", type=Path, default=Path("runs/workspace"), metavar="DIR",
                   help=f"folder for {PNG_NAME} (default: runs/workspace)")
    p.add_argument("--json", type=Path, default=None, metavar="PATH",
                   help="also write the figures to PATH as JSON")


def run(args: argparse.Namespace) -> int:
    """Run the command."""
    desc = load_description(args.robot)
    kin = Kinematics(desc)
    ws = compute_workspace(desc, args.samples, args.seed, kin)
    png = plot_workspace(ws, kin, args.out / PNG_NAME)
    fig = ws.figures()
    print(f"workspace of {desc.name} ({desc.n_sections} sections, "
          f"{1e3 * desc.total_length:.0f} mm)")
    for key, label in (("reach_mm", "reach from the base [mm]"),
                       ("lateral_reach_mm", "lateral reach [mm]"),
                       ("min_tip_height_mm", "lowest tip [mm]"),
                       ("max_tip_height_mm", "highest tip [mm]")):
        print(f"  {label:28s} {fig[key]:10.1f}")
    print(f"  {'samples':28s} {fig['samples']:10d}  ({fig['plane_samples']} Y-Z slice + "
          f"{fig['cloud_samples']} 3-D)")
    print(f"figure: {png}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(fig, indent=2) + "\n")
        print(f"figures written to {args.json}")
    return 0
