<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>tf2_msgs</name>
  <version>0.36.4</version>
  <description>
    tf2 interfaces (TFMessage for /tf and /tf_static, TF2Error, FrameGraph,
    LookupTransform). Same definitions as upstream tf2_msgs of ROS 2 Jazzy
    (geometry2 0.36.x), built locally for the gpv_pose virtual environment.
  </description>
  <maintainer email="maintainers@gpv-pose.invalid">gpv-pose maintainers</maintainer>
  <license>BSD</license>
  <url type="repository">https://github.com/ros2/geometry2</url>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>

  <depend>builtin_interfaces</depend>
  <depend>geometry_msgs</depend>

  <exec_depend>rosidl_default_runtime</exec_depend>

  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
