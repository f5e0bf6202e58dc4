"""msg_adapters: ROS 2 messages <-> numpy arrays and gpv_pose_core types (no node logic).

Pure, typed functions in the style of ``sensor_msgs_py.point_cloud2``; every bad message raises
``AdapterError`` with what was wrong. Modules: ``image`` (Image <-> numpy), ``camera_info``
(CameraInfo <-> K), ``poses`` (object poses <-> Pose/PoseStamped/PoseArray), ``markers``
(object poses <-> MarkerArray in the project's marker convention), ``overlay`` (the overlay
image), ``transforms`` (object poses -> TF frames), and ``detections`` (object poses ->
``vision_msgs/Detection3DArray``; imported on its own, since ``vision_msgs`` may be absent).
"""

from __future__ import annotations

from msg_adapters.camera_info import camera_info_to_K, check_camera_info_size, make_camera_info
from msg_adapters.errors import AdapterError
from msg_adapters.image import (
    depth_image_to_array,
    depth_scale_of,
    image_to_numpy,
    label_image_to_array,
    numpy_to_image,
)
from msg_adapters.markers import (
    MarkerObject,
    marker_array_to_objects,
    object_poses_to_marker_array,
)
from msg_adapters.overlay import overlay_image_msg, render_overlay
from msg_adapters.poses import (
    matrix_to_pose,
    object_pose_to_pose_stamped,
    object_poses_to_pose_array,
    object_poses_to_poses,
    pose_to_matrix,
)
from msg_adapters.transforms import object_frame_id, object_poses_to_transforms

__all__ = [
    "AdapterError",
    "MarkerObject",
    "camera_info_to_K",
    "check_camera_info_size",
    "depth_image_to_array",
    "depth_scale_of",
    "image_to_numpy",
    "label_image_to_array",
    "make_camera_info",
    "marker_array_to_objects",
    "matrix_to_pose",
    "numpy_to_image",
    "object_frame_id",
    "object_pose_to_pose_stamped",
    "object_poses_to_marker_array",
    "object_poses_to_pose_array",
    "object_poses_to_poses",
    "object_poses_to_transforms",
    "overlay_image_msg",
    "pose_to_matrix",
    "render_overlay",
]
