<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>vision_msgs</name>
  <version>4.1.1</version>
  <description>
    Messages for computer vision pipelines (detections, classifications, boxes).
    Same message definitions as the upstream vision_msgs 4.1.1 package, built
    locally for the gpv_pose virtual environment.
  </description>
  <maintainer email="maintainers@gpv-pose.invalid">gpv-pose maintainers</maintainer>
  <license>Apache License 2.0</license>
  <url type="repository">https://github.com/ros-perception/vision_msgs</url>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>

  <depend>std_msgs</depend>
  <depend>geometry_msgs</depend>

  <exec_depend>rosidl_default_runtime</exec_depend>

  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
