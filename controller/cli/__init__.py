"""The ``tdcr`` command line: one module per command.

Each command module exposes ``NAME``, ``HELP``, ``add_arguments(parser)`` and
``run(args) -> int``. Errors derived from :class:`~hardware.errors.TdcrError`
print one clear line and exit non-zero.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from collections.abc import Sequence

from hardware.errors import TdcrError

#: Command modules, in help order. A module not present yet is not offered.
COMMANDS = (
    "run",
    "replay",
    "report",
    "compare",
    "workspace",
    "plant_check",
    "imu_bench",
    "ports",
    "bridge_check",
)


def build_parser() -> argparse.ArgumentParser:
    """Build the argument parser with every command registered."""
    parser = argparse.ArgumentParser(
        prog="tdcr", description="Tendon-driven continuum robot stack (sim and hardware)."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for mod_name in COMMANDS:
        if importlib.util.find_spec(f"controller.cli.{mod_name}") is None:
            continue
        mod = importlib.import_module(f"controller.cli.{mod_name}")
        p = sub.add_parser(mod.NAME, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``tdcr`` script.

    Args:
        argv: Arguments without the program name (default: ``sys.argv[1:]``).

    Returns:
        The process exit code.
    """
    args = build_parser().parse_args(argv)
    try:
        return int(args._run(args))
    except TdcrError as exc:
        print(f"tdcr {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"tdcr {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
