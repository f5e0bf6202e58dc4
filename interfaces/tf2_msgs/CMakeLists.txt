# tf2_msgs (Jazzy, geometry2 0.36.x) interfaces with the same fields as upstream,
# built here because Jazzy has no PyPI wheel for it: see ../README.md.
cmake_minimum_required(VERSION 3.16)
project(tf2_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  msg/TF2Error.msg
  msg/TFMessage.msg
  srv/FrameGraph.srv
  action/LookupTransform.action
  DEPENDENCIES builtin_interfaces geometry_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
