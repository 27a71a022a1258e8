"""``geocond play`` / ``geocond record`` (bag player and recorder nodes) and ``geocond launch``.

Registered through the ``geocond.commands`` entry-point group (``register(subparsers)``), so
``geocond_core.cli`` never imports ROS::

    geocond play BAG [--rate 2] [--loop] [--start-offset 1.5] [--remap /a:=/b] [--topics ...]
    geocond record OUT --topic /geocond/edges [--topic /x:pkg/msg/T] [--all]
    geocond launch [--bag B] [--config C] [--record OUT] [--no-frontend] [--rate R] [--exit-when-done]
"""

from __future__ import annotations

import argparse

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``play``, ``record``, ``launch`` and ``demo`` subcommands."""
    from geocond_ros import supervisor
    from geocond_ros.nodes import bag_player, recorder

    p = subparsers.add_parser(
        "play", help="replay an MCAP rosbag2 bag into live ROS 2 topics",
        description=bag_player.__doc__.split("\n\n")[0] if bag_player.__doc__ else None)
    bag_player.add_arguments(p, positional_bag=True)
    p.set_defaults(func=bag_player.run)

    r = subparsers.add_parser(
        "record", help="record ROS 2 topics into a new MCAP rosbag2 bag (stop with Ctrl-C)",
        description=recorder.__doc__.split("\n\n")[0] if recorder.__doc__ else None)
    recorder.add_arguments(r, positional_output=True)
    r.set_defaults(func=recorder.run)

    la = subparsers.add_parser(
        "launch", help="run the node graph (live camera or --bag) as supervised processes",
        description=supervisor.__doc__.split("\n\n")[0] if supervisor.__doc__ else None)
    supervisor.add_arguments(la)
    la.set_defaults(func=supervisor.run)

    from geocond_ros import demo

    demo.register(subparsers)
