"""The ``geocond`` command-line tool.

Each subcommand lives in its own module exposing ``register(subparsers)``; core modules are
listed in ``CORE_COMMANDS``. Packages outside the core (``geocond_ros``) add subcommands
through the ``geocond.commands`` entry-point group, so the core never imports ROS.

Errors: a known error (:class:`geocond_core.errors.GeoCondError` and its subclasses -- bad scene
folder, refused checkpoint, damaged bag, bad table --, an ``OSError`` or ``ValueError`` from the
input's path, a ``SystemExit`` with a message) becomes one line
``geocond <command>: error: <what and where>`` on stderr and exit status 2; ``--debug`` (anywhere
before ``--ros-args``) prints the traceback too. Every option's help shows its default
(:class:`HelpFormatter`).
"""

from __future__ import annotations

import argparse
import importlib
import sys
import traceback
from importlib.metadata import entry_points
from typing import Sequence

from geocond_core import __version__
from geocond_core.errors import GeoCondError

#: Exceptions reported as one line with exit status 2 (anything else is a bug: traceback).
KNOWN_ERRORS: tuple[type[BaseException], ...] = (GeoCondError, OSError, ValueError, MemoryError, RecursionError)


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows every option's default: ``(default: X)`` unless the help text already names it;
    flags read ``(default: off)``, unset options ``(default: not set)``, required ones ``(required)``."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" in text.lower() or action.default is argparse.SUPPRESS or not action.option_strings:
            return text
        if getattr(action, "required", False):
            return f"{text} (required)"
        if action.nargs == 0 and action.default in (False, None):
            return f"{text} (default: off)"
        if action.default is None or action.default == []:
            return f"{text} (default: not set)"
        return f"{text} (default: %(default)s)"


class GeoCondParser(argparse.ArgumentParser):
    """``ArgumentParser`` whose subparsers (nested too) inherit :class:`HelpFormatter`."""

    def __init__(self, *args, **kwargs) -> None:  # noqa: ANN002, ANN003 - argparse's own signature
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)


#: Modules of ``geocond_core.cli`` that define subcommands, in ``--help`` order.
CORE_COMMANDS: tuple[str, ...] = ("render", "importer", "dataset", "train", "eval", "control", "covariance")


def build_parser() -> argparse.ArgumentParser:
    """Return the ``geocond`` parser with every core and plugin subcommand registered."""
    parser = GeoCondParser(
        prog="geocond",
        description="GeoCond: pose-level reliability for feed-forward 3D reconstruction.",
    )
    parser.add_argument("--version", action="version", version=f"geocond {__version__}")
    parser.add_argument("--debug", action="store_true",
                        help="show the Python traceback of an error (also accepted after the command)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in CORE_COMMANDS:
        importlib.import_module(f"geocond_core.cli.{name}").register(sub)
    load_plugins(sub)
    return parser


def load_plugins(sub: argparse._SubParsersAction) -> dict[str, str]:
    """Register the subcommands of every ``geocond.commands`` entry point; returns the plugins that
    could not be loaded (entry-point name -> why, one line).

    A plugin that fails to import or register (``geocond_ros`` without rclpy, a broken install)
    does not take the core commands down: the failure is registered as a subcommand of the entry
    point's name (``geocond ros``) that exits 2 with one line naming why (its ``--help`` and the
    top-level ``--help`` show why too).
    """
    failed: dict[str, str] = {}
    for ep in sorted(entry_points(group="geocond.commands"), key=lambda e: e.name):
        try:
            ep.load()(sub)
        except Exception as exc:  # noqa: BLE001 - any broken plugin: the core CLI keeps working
            why = f"plugin {ep.value} could not be loaded: {type(exc).__name__}: {one_line(exc)}"
            failed[ep.name] = why
            if ep.name not in sub.choices:
                p = sub.add_parser(ep.name, help=f"unavailable ({why})", description=f"Unavailable: {why}.")
                p.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
                p.set_defaults(func=_unavailable(ep.name, why))
    return failed


def _unavailable(name: str, why: str):  # noqa: ANN202 - a command's func
    def run(_args: argparse.Namespace) -> int:
        raise SystemExit(f"the {name!r} commands are unavailable: {why}")

    return run


def _split_debug(argv: Sequence[str]) -> tuple[list[str], bool]:
    """``argv`` without ``--debug`` (before any ``--ros-args``) and whether it was there."""
    argv = list(argv)
    stop = argv.index("--ros-args") if "--ros-args" in argv else len(argv)
    head = [a for a in argv[:stop] if a != "--debug"]
    return head + argv[stop:], len(head) != stop


def command_name(parser: argparse.ArgumentParser, args: argparse.Namespace) -> str:
    """The chosen (sub)command path, e.g. ``eval`` or ``dataset build``."""
    words: list[str] = []
    p: argparse.ArgumentParser | None = parser
    while p is not None:
        subs = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]  # noqa: SLF001
        if not subs or getattr(args, subs[0].dest, None) is None:
            break
        word = getattr(args, subs[0].dest)
        words.append(str(word))
        p = subs[0].choices.get(word)
    return " ".join(words)


def one_line(exc: BaseException) -> str:
    """The error's message on one line (``OSError``: strerror and file name)."""
    if isinstance(exc, OSError) and exc.strerror and exc.filename is not None:
        text = f"{exc.filename}: {exc.strerror}"
    elif isinstance(exc, MemoryError):
        text = f"out of memory ({exc})" if str(exc) else "out of memory"
    elif isinstance(exc, RecursionError):
        text = f"input nested too deeply ({exc})"
    else:
        text = str(exc) or type(exc).__name__
    if isinstance(exc, KeyError) and text.startswith("'") and text.endswith("'"):
        text = text[1:-1]
    return " ".join(text.split())


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``geocond``; returns the process exit status (2 for a known error)."""
    argv, debug = _split_debug(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    debug = debug or bool(getattr(args, "debug", False))
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 0
    name = command_name(parser, args) or "geocond"
    prefix = f"geocond {name}: error: "
    try:
        if getattr(args, "report", None) is not None:  # every --report is an output folder: checked before any work
            from geocond_core.safe_io import prepare_output_dir

            prepare_output_dir(args.report, "--report")
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"geocond {name}: interrupted", file=sys.stderr)
        return 130
    except SystemExit as exc:
        if not isinstance(exc.code, str):
            raise
        if debug:
            traceback.print_exc()
        text = " ".join(exc.code.split())
        if text.startswith("geocond "):  # "geocond eval: ..." from a command's own check
            _, _, rest = text.partition(": ")
            text = rest[len("error: "):] if rest.startswith("error: ") else rest
        print(prefix + text, file=sys.stderr)
        return 2
    except KNOWN_ERRORS as exc:
        if debug:
            traceback.print_exc()
        print(prefix + one_line(exc), file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
