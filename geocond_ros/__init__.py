"""GeoCond-ROS: thin rclpy nodes over :mod:`geocond_core` (ROS 2 Jazzy).

Importing this package first checks the environment's pins (see :mod:`geocond_ros.envcheck`),
so a wrong ROS 2 distro fails here with a clear message instead of at some later import.
"""

from geocond_ros.envcheck import _import_time_check

_import_time_check()

__version__ = "0.1.0"
