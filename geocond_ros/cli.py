"""The ROS 2 commands of ``geocond``: ``play`` / ``record`` (bag player and recorder nodes),
``launch`` (the supervised node graph) and ``demo``; each also as ``geocond ros <command>``.

Registered through the ``geocond.commands`` entry-point group (``register(subparsers)``), so
``geocond_core.cli`` never imports ROS::

    geocond play BAG [--rate 2] [--loop] [--start-offset 1.5] [--remap /a:=/b] [--topics ...]
    geocond record OUT --topic /geocond/edges [--topic /x:pkg/msg/T] [--all]
    geocond launch [--bag B] [--config C] [--record OUT] [--no-frontend] [--rate R] [--exit-when-done]
    geocond ros play BAG ...        # the same commands under one name

Registering imports no rclpy and checks nothing. When a command runs, the environment check
(:func:`geocond_ros.envcheck.check_ros_start`: the pins, then whether rclpy imports) runs first,
and a violated pin or an unimportable rclpy becomes one line and exit status 2 instead of a
traceback: ``play`` / ``record`` through :func:`geocond_ros.nodes.run_node`
(``bag_player: error: ...`` / ``recorder: error: ...``, like the nodes' other start-up errors),
``launch`` and ``demo`` as ``geocond launch: error: ...`` / ``geocond demo: error: ...``.
"""

from __future__ import annotations

import argparse
from typing import Any

__all__ = ["register", "ROS_COMMANDS"]

#: The subcommands this plugin adds, in ``--help`` order.
ROS_COMMANDS: tuple[str, ...] = ("play", "record", "launch", "demo")


def _add_commands(subparsers: argparse._SubParsersAction) -> None:
    from geocond_ros import demo, supervisor
    from geocond_ros.nodes import bag_player, recorder

    def first_paragraph(mod: Any) -> str | None:
        return mod.__doc__.split("\n\n")[0] if mod.__doc__ else None

    p = subparsers.add_parser("play", help="replay an MCAP rosbag2 bag into live ROS 2 topics",
                              description=first_paragraph(bag_player))
    bag_player.add_arguments(p, positional_bag=True)
    p.set_defaults(func=bag_player.run)

    r = subparsers.add_parser("record", help="record ROS 2 topics into a new MCAP rosbag2 bag (stop with Ctrl-C)",
                              description=first_paragraph(recorder))
    recorder.add_arguments(r, positional_output=True)
    r.set_defaults(func=recorder.run)

    la = subparsers.add_parser("launch", help="run the node graph (live camera or --bag) as supervised processes",
                               description=first_paragraph(supervisor))
    supervisor.add_arguments(la)
    la.set_defaults(func=supervisor.run)

    demo.register(subparsers)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``play``, ``record``, ``launch`` and ``demo`` subcommands, and ``ros`` holding them all."""
    _add_commands(subparsers)
    ros = subparsers.add_parser("ros", help="the ROS 2 commands (" + ", ".join(ROS_COMMANDS) + ") under one name",
                                description="The ROS 2 commands of geocond (the same as geocond play, record, "
                                            "launch and demo).")
    _add_commands(ros.add_subparsers(dest="ros_command", metavar="COMMAND", required=True))
