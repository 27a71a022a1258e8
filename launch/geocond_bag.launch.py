"""GeoCond graph replaying an MCAP bag, for a real ROS 2 install (``launch`` / ``launch_ros`` needed).

    ros2 launch geocond_ros geocond_bag.launch.py bag:=bags/demo [config:=PATH] [record:=OUT]
        [rate:=1.0] [frontend:=true|false] [assessor:=false] [managed:=false] [exit_when_done:=true]
        [drain:=5.0]

The nodes come from :func:`geocond_ros.supervisor.build_graph` (shared with ``geocond launch
--bag``), chosen from the bag's topics: precomputed ``/geocond/backbone_output`` -> predictor +
pose_graph + bag_player; image batches only -> + frontend; raw ``sensor_msgs/Image`` -> +
batcher; ``assessor:=true`` adds the ``/geocond/assess_edges`` service node; ``managed:=true`` starts
frontend, predictor and pose_graph as lifecycle nodes that configure and activate themselves
(``autostart``; a respawned one does so again). The player waits for the graph's subscriptions before replaying. With
``exit_when_done`` (default) the launch shuts down ``drain`` seconds after the player exits
(``geocond launch --exit-when-done`` instead waits for the outputs to drain on /diagnostics and
stops the recorder last).
"""

from __future__ import annotations

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, OpaqueFunction, RegisterEventHandler, TimerAction
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration

from geocond_ros.supervisor import build_graph, to_launch_nodes


def _truthy(text: str) -> bool:
    return text.strip().lower() in ("1", "true", "yes", "on")


def _graph(context, *_args, **_kwargs):
    value = lambda name: LaunchConfiguration(name).perform(context)  # noqa: E731
    if not value("bag"):
        raise RuntimeError("geocond_bag.launch.py: give the bag, e.g. bag:=bags/demo")
    specs = build_graph(value("bag"), record=value("record") or None, frontend=_truthy(value("frontend")),
                        rate=float(value("rate")) if value("rate") else None, journal=value("journal") or None,
                        assessor=_truthy(value("assessor")), managed=_truthy(value("managed")), autostart=True)
    nodes = to_launch_nodes(specs, value("config"))
    actions = list(nodes)
    if _truthy(value("exit_when_done")):
        for spec, node in zip(specs, nodes):
            if spec.oneshot:
                actions.append(RegisterEventHandler(OnProcessExit(
                    target_action=node,
                    on_exit=[TimerAction(period=float(value("drain")),
                                         actions=[EmitEvent(event=Shutdown(reason="bag replayed"))])])))
    return actions


def generate_launch_description() -> LaunchDescription:
    config = os.path.join(get_package_share_directory("geocond_ros"), "config", "geocond.yaml")
    return LaunchDescription([
        DeclareLaunchArgument("bag", description="MCAP rosbag2 bag to replay (folder or .mcap)"),
        DeclareLaunchArgument("config", default_value=config, description="ROS 2 params file of every node"),
        DeclareLaunchArgument("record", default_value="", description="record the outputs into this new bag"),
        DeclareLaunchArgument("rate", default_value="", description="replay rate ('' = the params file's)"),
        DeclareLaunchArgument("frontend", default_value="true",
                              description="run the front-end when the bag has no backbone outputs"),
        DeclareLaunchArgument("journal", default_value="", description="pose-graph edge journal file"),
        DeclareLaunchArgument("assessor", default_value="false", description="serve /geocond/assess_edges too"),
        DeclareLaunchArgument("managed", default_value="false",
                              description="frontend, predictor, pose_graph as lifecycle nodes that configure and "
                                          "activate themselves (autostart); later transitions: ros2 lifecycle set"),
        DeclareLaunchArgument("exit_when_done", default_value="true",
                              description="shut down after the player finished"),
        DeclareLaunchArgument("drain", default_value="5.0",
                              description="seconds between the player's exit and the shutdown"),
        OpaqueFunction(function=_graph),
    ])
