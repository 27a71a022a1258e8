# Environment of GeoCond-ROS: source me (the Makefile does) after scripts/setup.sh has run.
# Activates the project venv and keeps all DDS traffic on loopback.
_geocond_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
_geocond_venv="${GEOCOND_VENV:-$_geocond_root/.venv}"
. "$_geocond_venv/bin/activate"
export GEOCOND_ROOT="$_geocond_root"
# ament_index lookups and rosidl/cmake builds of msg_defs find the wheels and our messages here.
export AMENT_PREFIX_PATH="$_geocond_venv${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
export CMAKE_PREFIX_PATH="$_geocond_venv${CMAKE_PREFIX_PATH:+:$CMAKE_PREFIX_PATH}"
export RMW_IMPLEMENTATION=rmw_fastrtps_cpp
# Discovery via 127.0.0.1 only; the profile restricts data transports to loopback and SHM.
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export FASTRTPS_DEFAULT_PROFILES_FILE="${FASTRTPS_DEFAULT_PROFILES_FILE:-$_geocond_root/config/fastdds_localhost.xml}"
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-42}"
# LD_LIBRARY_PATH is not needed: the ros-wheels-bootstrapper .pth re-execs python with it set.
unset _geocond_root _geocond_venv
