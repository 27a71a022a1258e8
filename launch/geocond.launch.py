"""GeoCond graph on a live camera, for a real ROS 2 install (``launch`` / ``launch_ros`` needed).

    ros2 launch geocond_ros geocond.launch.py [config:=PATH] [record:=OUT] [frontend:=true|false]
        [journal:=PATH] [assessor:=false] [managed:=false]

The nodes come from :func:`geocond_ros.supervisor.build_graph` -- the one graph description
shared with ``geocond launch`` (which runs the same graph where ``launch`` is not installed):
batcher -> frontend -> predictor -> pose_graph (+ recorder with ``record:=OUT``, + the
``/geocond/assess_edges`` service node with ``assessor:=true``); ``managed:=true`` starts frontend,
predictor and pose_graph as lifecycle nodes that configure and activate themselves (``autostart``;
a respawned one does so again; ``ros2 lifecycle set`` drives later transitions). Each node is a
console script of the ``geocond_ros`` package started with the params file ``config`` (default:
the package's ``config/geocond.yaml``); crashed nodes are respawned by launch. Remap the camera
with the params file (``batcher.image_topic`` / ``camera_info_topic``).
"""

from __future__ import annotations

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration

from geocond_ros.supervisor import build_graph, to_launch_nodes


def _truthy(text: str) -> bool:
    return text.strip().lower() in ("1", "true", "yes", "on")


def _graph(context, *_args, **_kwargs):
    value = lambda name: LaunchConfiguration(name).perform(context)  # noqa: E731
    specs = build_graph(None, record=value("record") or None, frontend=_truthy(value("frontend")),
                        journal=value("journal") or None, assessor=_truthy(value("assessor")),
                        managed=_truthy(value("managed")), autostart=True)
    return to_launch_nodes(specs, value("config"))


def generate_launch_description() -> LaunchDescription:
    config = os.path.join(get_package_share_directory("geocond_ros"), "config", "geocond.yaml")
    return LaunchDescription([
        DeclareLaunchArgument("config", default_value=config, description="ROS 2 params file of every node"),
        DeclareLaunchArgument("record", default_value="", description="record the outputs into this new bag"),
        DeclareLaunchArgument("frontend", default_value="true", description="run the backbone front-end"),
        DeclareLaunchArgument("journal", default_value="",
                              description="pose-graph edge journal (a respawned pose_graph restores from it)"),
        DeclareLaunchArgument("assessor", default_value="false", description="serve /geocond/assess_edges too"),
        DeclareLaunchArgument("managed", default_value="false",
                              description="frontend, predictor, pose_graph as lifecycle nodes that configure and "
                                          "activate themselves (autostart); later transitions: ros2 lifecycle set"),
        OpaqueFunction(function=_graph),
    ])
