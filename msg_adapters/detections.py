"""Object poses -> ``vision_msgs/Detection3DArray`` (the ROS 2 detectors' standard output).

One ``Detection3D`` per object, in the given order:

- ``header``: the input header (stamp, camera optical frame); ``id``: the instance label as a
  decimal string (``category_id * 1000 + instance``, the value in the label image);
- ``results[0].hypothesis.class_id``: the category name (``"mug"``); ``score``: see
  :func:`detection_score`;
- ``results[0].pose.pose``: the object pose (object -> camera, metres); its covariance is
  unknown (the network gives none): ``covariance[0] = -1``, the rest 0, the convention
  ``sensor_msgs`` documents for an unknown covariance;
- ``bbox.center``: the box centre pose (the same pose: GPV-Pose's object frame is centred on
  its box), ``bbox.size``: the full box extents in metres along the object's x, y, z.

Needs the ``vision_msgs`` Python package (``make setup`` builds it where no ROS install has it).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol

from geometry_msgs.msg import Pose
from std_msgs.msg import Header
from vision_msgs.msg import (
    BoundingBox3D,
    Detection3D,
    Detection3DArray,
    ObjectHypothesisWithPose,
)

from gpv_pose_core.categories import is_rotationally_symmetric
from msg_adapters.errors import AdapterError
from msg_adapters.poses import PoseLike, object_poses_to_poses

__all__ = ["DetectionLike", "detection_score", "object_poses_to_detection_array"]


class DetectionLike(PoseLike, Protocol):
    """What a detection needs beyond a pose (``ObjectPose`` of the estimator fits)."""

    @property
    def category_id(self) -> int: ...  # NOCS id 1..6

    @property
    def conf_y(self) -> float: ...  # network confidence of the object's y axis, [0, 1]

    @property
    def conf_x(self) -> float: ...  # network confidence of the object's x axis, [0, 1]


def detection_score(category_id: int, conf_y: float, conf_x: float) -> float:
    """The detection's confidence in [0, 1], from the network's own axis confidences.

    GPV-Pose predicts a confidence for each of the two rotation axes it regresses (y and x).
    For categories symmetric about y (bottle, bowl, can) the x axis does not enter the pose, so
    the score is the y confidence; otherwise it is the geometric mean of both (low when either
    axis is uncertain). Non-finite confidences give 0.
    """
    y, x = float(conf_y), float(conf_x)
    if not (math.isfinite(y) and math.isfinite(x)):
        return 0.0
    y, x = min(max(y, 0.0), 1.0), min(max(x, 0.0), 1.0)
    if is_rotationally_symmetric(int(category_id)):
        return y
    return math.sqrt(y * x)


def object_poses_to_detection_array(
    poses: Sequence[DetectionLike], header: Header, pose_msgs: Sequence[Pose] | None = None
) -> Detection3DArray:
    """The ``Detection3DArray`` of ``poses`` (module docstring: fields and conventions).

    Args:
        poses: the objects, in the order the detections get.
        header: copied into the array and every detection.
        pose_msgs: the objects' ``Pose`` messages if already converted
            (:func:`msg_adapters.poses.object_poses_to_poses`), to convert only once.

    Raises:
        AdapterError: a non-finite pose or size, or ``pose_msgs`` of another length.
    """
    msgs = list(object_poses_to_poses(poses) if pose_msgs is None else pose_msgs)
    if len(msgs) != len(poses):
        raise AdapterError(f"{len(poses)} objects but {len(msgs)} pose messages")
    out = Detection3DArray(header=header)
    for obj, pose in zip(poses, msgs, strict=True):
        size = [float(v) for v in obj.size]
        if len(size) != 3 or not all(math.isfinite(v) and v >= 0.0 for v in size):
            raise AdapterError(f"object {obj.instance_label}: size {size} is not 3 extents >= 0")
        hypothesis = ObjectHypothesisWithPose()
        hypothesis.hypothesis.class_id = obj.category
        hypothesis.hypothesis.score = detection_score(obj.category_id, obj.conf_y, obj.conf_x)
        hypothesis.pose.pose = pose
        covariance = [0.0] * 36
        covariance[0] = -1.0
        hypothesis.pose.covariance = covariance
        box = BoundingBox3D(center=pose)
        box.size.x, box.size.y, box.size.z = size
        out.detections.append(Detection3D(
            header=header, results=[hypothesis], bbox=box, id=str(int(obj.instance_label))))
    return out
