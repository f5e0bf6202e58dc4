"""Object poses (``gpv_pose_core.estimator.ObjectPose``) -> ``geometry_msgs`` poses, and back.

Conventions: ``rotation`` is the object -> camera rotation acting on column vectors
(``p_cam = R @ p_obj + t``), ``translation`` is in metres in the camera optical frame of the
input header, quaternions are ROS ``(x, y, z, w)``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np
from geometry_msgs.msg import Pose, PoseArray, PoseStamped
from std_msgs.msg import Header

from gpv_pose_core.rotations import matrix_to_quaternion_xyzw, quaternion_xyzw_to_matrix
from msg_adapters.errors import AdapterError

__all__ = [
    "PoseLike",
    "matrix_to_pose",
    "pose_to_matrix",
    "object_pose_to_pose_stamped",
    "object_poses_to_pose_array",
    "object_poses_to_poses",
]


class PoseLike(Protocol):
    """What the adapters read from an object pose (``ObjectPose`` of the estimator fits)."""

    @property
    def category(self) -> str: ...  # category name

    @property
    def instance_label(self) -> int: ...  # category_id * 1000 + instance_number

    @property
    def rotation(self) -> np.ndarray: ...  # (3, 3) object -> camera

    @property
    def translation(self) -> np.ndarray: ...  # (3,) metres, camera frame

    @property
    def size(self) -> np.ndarray: ...  # (3,) metres, full extents


def _rotation_translation(rotation: np.ndarray, translation: np.ndarray):
    R = np.asarray(rotation, dtype=np.float64)
    t = np.asarray(translation, dtype=np.float64).reshape(-1)
    if R.shape != (3, 3) or t.shape != (3,):
        raise AdapterError(
            f"a pose needs a (3, 3) rotation and a (3,) translation, got {R.shape} and {t.shape}"
        )
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise AdapterError("a pose has non-finite rotation or translation values")
    return R, t


def matrix_to_pose(rotation: np.ndarray, translation: np.ndarray) -> Pose:
    """``(3, 3)`` rotation and ``(3,)`` translation (metres) -> ``geometry_msgs/Pose``.

    Raises:
        AdapterError: wrong shapes or non-finite values.
    """
    R, t = _rotation_translation(rotation, translation)
    q = matrix_to_quaternion_xyzw(R)
    pose = Pose()
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in t)
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = (
        float(v) for v in q
    )
    return pose


def pose_to_matrix(pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """``geometry_msgs/Pose`` -> (rotation ``(3, 3)`` float64, translation ``(3,)`` metres).

    Raises:
        AdapterError: a zero quaternion.
    """
    q = np.array(
        [pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w]
    )
    try:
        R = quaternion_xyzw_to_matrix(q)
    except ValueError as err:
        raise AdapterError(f"pose orientation is not a rotation: {err}") from None
    t = np.array([pose.position.x, pose.position.y, pose.position.z], dtype=np.float64)
    return R, t


def object_poses_to_poses(poses: Sequence[PoseLike]) -> list[Pose]:
    """The ``Pose`` of each object, in the given order (all quaternions in one batched call)."""
    if len(poses) == 0:
        return []
    Rs = np.stack([np.asarray(p.rotation, dtype=np.float64) for p in poses])
    ts = np.stack([np.asarray(p.translation, dtype=np.float64).reshape(-1) for p in poses])
    if Rs.shape[1:] != (3, 3) or ts.shape[1:] != (3,):
        raise AdapterError(
            f"poses need (3, 3) rotations and (3,) translations, got {Rs.shape[1:]}, "
            f"{ts.shape[1:]}"
        )
    if not (np.all(np.isfinite(Rs)) and np.all(np.isfinite(ts))):
        raise AdapterError("a pose has non-finite rotation or translation values")
    qs = matrix_to_quaternion_xyzw(Rs)
    out = []
    for t, q in zip(ts.tolist(), qs.tolist(), strict=True):
        pose = Pose()
        pose.position.x, pose.position.y, pose.position.z = t
        pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = q
        out.append(pose)
    return out


def object_pose_to_pose_stamped(obj: PoseLike, header: Header) -> PoseStamped:
    """One object -> ``PoseStamped`` carrying ``header`` (the input image's stamp and frame)."""
    msg = PoseStamped()
    msg.header = header
    msg.pose = matrix_to_pose(obj.rotation, obj.translation)
    return msg


def object_poses_to_pose_array(
    poses: Sequence[PoseLike], header: Header, pose_msgs: Sequence[Pose] | None = None
) -> PoseArray:
    """All objects -> ``PoseArray`` carrying ``header``; ``poses[i]`` becomes ``msg.poses[i]``.

    Args:
        pose_msgs: already converted ``Pose`` messages to reuse (from ``object_poses_to_poses``).
    """
    msg = PoseArray()
    msg.header = header
    msg.poses = list(pose_msgs) if pose_msgs is not None else object_poses_to_poses(poses)
    return msg
