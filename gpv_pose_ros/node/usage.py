"""``gpv-pose-node``'s own command line: ``--help``, ``--lifecycle``, and the usage text.

Everything after ``--ros-args`` belongs to ROS (remappings, parameters, ``--params-file``);
before it only this module's flags are accepted, so a typo is an error, not silently ignored.
"""

from __future__ import annotations

import argparse
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass, fields

from gpv_pose_ros.node.params import PARAMETER_DESCRIPTIONS, NodeParams

__all__ = ["NodeArgs", "UsageError", "parse_node_args", "usage_error_text", "usage_text"]


class UsageError(ValueError):
    """A command line this program does not accept; the message says what and shows usage."""


@dataclass(frozen=True)
class NodeArgs:
    """What the command line asked for."""

    help: bool = False
    lifecycle: bool = False


_TOPICS = """\
topics (relative names: remap with -r NAME:=/your/topic):
  in   depth/image          sensor_msgs/Image        16UC1 (mm) or 32FC1 (m), aligned depth
  in   depth/camera_info    sensor_msgs/CameraInfo   intrinsics of the depth image
  in   instances            sensor_msgs/Image        16UC1 panoptic category_id*1000+instance,
                                                     or 8UC1/mono8 (see label_8bit_mode)
  out  ~/poses              geometry_msgs/PoseArray
  out  ~/pose               geometry_msgs/PoseStamped            one per object
  out  ~/detections         vision_msgs/Detection3DArray         class, score, pose, box
  out  ~/markers            visualization_msgs/MarkerArray       boxes, edges, labels
  out  ~/overlay            sensor_msgs/Image                    when subscribed/publish_overlay
  out  /tf                  tf2_msgs/TFMessage                   <tf_prefix><category>_<n>
  out  /diagnostics         diagnostic_msgs/DiagnosticArray"""


def usage_text(prog: str = "gpv-pose-node") -> str:
    """The ``--help`` text: synopsis, flags, topics, every parameter with default and meaning."""
    defaults = NodeParams()
    params = []
    for f in fields(NodeParams):
        value = getattr(defaults, f.name)
        shown = repr(list(value)) if isinstance(value, tuple) else repr(value)
        meaning = textwrap.fill(PARAMETER_DESCRIPTIONS[f.name], width=96,
                                initial_indent="      ", subsequent_indent="      ")
        params.append(f"  {f.name} (default {shown})\n{meaning}")
    return f"""\
usage: {prog} [--lifecycle] [--ros-args [-r FROM:=TO ...] [-p NAME:=VALUE ...] \
[--params-file FILE]]
       {prog} --help

GPV-Pose category-level 6D object pose and size estimation as a ROS 2 node: depth image,
camera info and instance masks in; each object's pose, metric box size, class and score out.

options:
  -h, --help     show this message and exit
  --lifecycle    run as a managed (lifecycle) node: configure loads the model and warms up,
                 activate starts serving, deactivate stops, cleanup frees the model

{_TOPICS}

parameters (-p NAME:=VALUE, or a YAML file with --params-file; read once at start-up):
{chr(10).join(params)}

examples:
  {prog} --ros-args -r depth/image:=/camera/aligned_depth_to_color/image_raw \\
      -r depth/camera_info:=/camera/aligned_depth_to_color/camera_info \\
      -r instances:=/segmenter/instances --params-file config/gpv_pose.yaml
  {prog} --ros-args -p precision:=fp32 -p publish_tf:=false -r __ns:=/robot1

Large images need the Fast DDS profile config/fastdds_large_data.xml in every process:
  export FASTRTPS_DEFAULT_PROFILES_FILE=<path>/fastdds_large_data.xml
"""


def usage_error_text(error: str, prog: str = "gpv-pose-node") -> str:
    """What a rejected command line prints: the synopsis, the error, where to read more."""
    synopsis = "\n".join(usage_text(prog).splitlines()[:2])
    return f"{synopsis}\n{prog}: error: {error}\n(run {prog} --help for topics and parameters)"


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        raise UsageError(message)


def parse_node_args(argv: Sequence[str]) -> NodeArgs:
    """Parse the flags outside ``--ros-args ... [--]`` (``argv`` without the program name).

    Raises:
        UsageError: an unknown flag or a stray argument outside the ROS arguments.
    """
    own: list[str] = []
    in_ros = False
    for arg in argv:  # drop each "--ros-args ... [--]" section (rcl's own syntax)
        if arg == "--ros-args":
            in_ros = True
        elif in_ros and arg == "--":
            in_ros = False
        elif not in_ros:
            own.append(arg)
    parser = _Parser(add_help=False, prog="gpv-pose-node")
    parser.add_argument("-h", "--help", action="store_true")
    parser.add_argument("--lifecycle", action="store_true")
    known = parser.parse_args(own)
    return NodeArgs(help=known.help, lifecycle=known.lifecycle)
