"""Launch the gpv_pose node (full ROS 2 installs with launch_ros; not importable in the venv).

Usage::

    ros2 launch gpv_pose gpv_pose.launch.py \
        depth_image:=/camera/depth/image_rect_raw \
        camera_info:=/camera/depth/camera_info \
        instances:=/segmenter/instances \
        params_file:=/path/to/my_gpv_pose.yaml checkpoint:=/path/to/model.safetensors

Arguments: ``namespace`` (default ""), ``params_file`` (default the package's
``config/gpv_pose.yaml``), ``checkpoint`` (overrides the file's value when not empty),
``depth_image``, ``camera_info``, ``instances`` (input topics, remapped onto the node's
``depth/image``, ``depth/camera_info`` and ``instances``), ``fastdds_profile`` (the Fast DDS
profile for large images, default the package's ``config/fastdds_large_data.xml``; "" keeps the
environment's). Outputs: ``~/poses``, ``~/pose``, ``~/markers``, ``~/overlay``, ``/diagnostics``.
"""

from __future__ import annotations

import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument, OpaqueFunction, SetEnvironmentVariable
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from launch import LaunchDescription

PACKAGE = "gpv_pose"


def _node(context, *args, **kwargs):
    share = get_package_share_directory(PACKAGE)
    params_file = LaunchConfiguration("params_file").perform(context) or os.path.join(
        share, "config", "gpv_pose.yaml")
    parameters: list = [params_file]
    checkpoint = LaunchConfiguration("checkpoint").perform(context)
    if checkpoint:
        parameters.append({"checkpoint": checkpoint})
    actions = []
    profile = LaunchConfiguration("fastdds_profile").perform(context)
    if profile == "default":
        profile = os.path.join(share, "config", "fastdds_large_data.xml")
    if profile:
        actions.append(SetEnvironmentVariable("FASTRTPS_DEFAULT_PROFILES_FILE", profile))
    actions.append(
        Node(
            package=PACKAGE,
            executable="gpv_pose_node",
            name="gpv_pose",
            namespace=LaunchConfiguration("namespace"),
            parameters=parameters,
            remappings=[
                ("depth/image", LaunchConfiguration("depth_image")),
                ("depth/camera_info", LaunchConfiguration("camera_info")),
                ("instances", LaunchConfiguration("instances")),
            ],
            output="screen",
            emulate_tty=True,
        )
    )
    return actions


def generate_launch_description() -> LaunchDescription:
    """The node with its parameters file, topic remappings and Fast DDS profile."""
    return LaunchDescription([
        DeclareLaunchArgument("namespace", default_value=""),
        DeclareLaunchArgument("params_file", default_value=""),
        DeclareLaunchArgument("checkpoint", default_value=""),
        DeclareLaunchArgument("depth_image", default_value="depth/image"),
        DeclareLaunchArgument("camera_info", default_value="depth/camera_info"),
        DeclareLaunchArgument("instances", default_value="instances"),
        DeclareLaunchArgument("fastdds_profile", default_value="default"),
        OpaqueFunction(function=_node),
    ])
