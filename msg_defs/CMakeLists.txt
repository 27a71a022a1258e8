cmake_minimum_required(VERSION 3.21)
project(msg_defs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(sensor_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/ImageBatch.msg"
  "msg/CameraHeadIteration.msg"
  "msg/BackboneOutput.msg"
  "msg/EdgeReliability.msg"
  "msg/EdgeReliabilityArray.msg"
  "msg/PoseGraphEstimate.msg"
  "msg/CaptureRequest.msg"
  "msg/FramePoses.msg"
  "srv/AssessEdges.srv"
  DEPENDENCIES builtin_interfaces std_msgs geometry_msgs sensor_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()

# --- Workaround for the PyPI ROS 2 Jazzy wheels ---------------------------------------------
# The *__rosidl_generator_py targets exported by the wheels (std_msgs, geometry_msgs, ...) carry
# include directories of the wheel build machine (/opt/python/cp311-cp311/...), which do not exist
# here and make CMake's generate step fail. Point them at this interpreter's headers instead.
find_package(Python3 REQUIRED COMPONENTS Interpreter Development.Module NumPy)
get_property(_imported_targets DIRECTORY PROPERTY IMPORTED_TARGETS)
foreach(_t IN LISTS _imported_targets)
  get_target_property(_inc ${_t} INTERFACE_INCLUDE_DIRECTORIES)
  if(_inc AND "${_inc}" MATCHES "/opt/python/")
    list(FILTER _inc EXCLUDE REGEX "^/opt/python/")
    list(APPEND _inc ${Python3_INCLUDE_DIRS} ${Python3_NumPy_INCLUDE_DIRS})
    set_target_properties(${_t} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_inc}")
  endif()
endforeach()
