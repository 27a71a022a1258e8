"""The ``geocond`` command-line tool.

Each subcommand lives in its own module exposing ``register(subparsers)``; core modules are
listed in ``CORE_COMMANDS``. Packages outside the core (``geocond_ros``) add subcommands
through the ``geocond.commands`` entry-point group, so the core never imports ROS.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from importlib.metadata import entry_points
from typing import Sequence

from geocond_core import __version__

#: Modules of ``geocond_core.cli`` that define subcommands, in ``--help`` order.
CORE_COMMANDS: tuple[str, ...] = ("render", "dataset", "train", "eval", "control")


def build_parser() -> argparse.ArgumentParser:
    """Return the ``geocond`` parser with every core and plugin subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="geocond",
        description="GeoCond: pose-level reliability for feed-forward 3D reconstruction.",
    )
    parser.add_argument("--version", action="version", version=f"geocond {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in CORE_COMMANDS:
        importlib.import_module(f"geocond_core.cli.{name}").register(sub)
    for ep in sorted(entry_points(group="geocond.commands"), key=lambda e: e.name):
        ep.load()(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``geocond``; returns the process exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 0
    return int(args.func(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
