"""Object poses -> ``geometry_msgs/TransformStamped``: one TF frame per object.

Each transform goes from the input header's frame (the camera optical frame) to the child
frame ``<prefix><category>_<instance>`` (e.g. ``mug_2`` for label 6002, ``instance`` =
``label % 1000``), with the object pose as its translation (metres) and rotation, and the
input header's stamp. Publish them in a ``tf2_msgs/TFMessage`` on ``/tf``.
"""

from __future__ import annotations

from collections.abc import Sequence

from geometry_msgs.msg import Pose, TransformStamped
from std_msgs.msg import Header

from msg_adapters.errors import AdapterError
from msg_adapters.poses import PoseLike, object_poses_to_poses

__all__ = ["object_frame_id", "object_poses_to_transforms"]


def object_frame_id(category: str, instance_label: int, prefix: str = "") -> str:
    """``<prefix><category>_<instance>`` with ``instance = instance_label % 1000``."""
    return f"{prefix}{category}_{int(instance_label) % 1000}"


def object_poses_to_transforms(
    poses: Sequence[PoseLike],
    header: Header,
    prefix: str = "",
    pose_msgs: Sequence[Pose] | None = None,
) -> list[TransformStamped]:
    """One ``TransformStamped`` per object, parent = ``header.frame_id`` (module docstring).

    Raises:
        AdapterError: a non-finite pose, an empty parent frame, ``pose_msgs`` of another
            length, or two objects that would get the same child frame.
    """
    if not header.frame_id:
        raise AdapterError("the input header has no frame_id: TF needs the camera frame")
    msgs = list(object_poses_to_poses(poses) if pose_msgs is None else pose_msgs)
    if len(msgs) != len(poses):
        raise AdapterError(f"{len(poses)} objects but {len(msgs)} pose messages")
    out: list[TransformStamped] = []
    seen: set[str] = set()
    for obj, pose in zip(poses, msgs, strict=True):
        child = object_frame_id(obj.category, obj.instance_label, prefix)
        if child in seen:
            raise AdapterError(f"two objects map to the TF frame {child!r}")
        seen.add(child)
        tf = TransformStamped(header=header, child_frame_id=child)
        tf.transform.translation.x = pose.position.x
        tf.transform.translation.y = pose.position.y
        tf.transform.translation.z = pose.position.z
        tf.transform.rotation = pose.orientation
        out.append(tf)
    return out
