"""GeoCond-ROS: thin rclpy nodes over :mod:`geocond_core` (ROS 2 Jazzy).

Importing this package does no work (no rclpy import, no environment check): the pin check of
:mod:`geocond_ros.envcheck` runs when a node starts and when a ``geocond`` ROS command runs, so a
wrong ROS 2 distro fails there with a clear message instead of at some later import.
"""

__version__ = "0.1.0"
