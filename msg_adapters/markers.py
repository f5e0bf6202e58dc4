"""Object poses -> ``visualization_msgs/MarkerArray`` in the project's marker convention, and back.

The convention (other tools, e.g. bag ground truth on ``/ground_truth/markers``, rely on it):

1. the first marker of every array is a ``DELETEALL`` (clears objects that disappeared);
2. then per object, in the order of the poses:
   - a ``CUBE``: ``ns`` = category name, ``id`` = the instance label value
     (``category_id * 1000 + instance_number``), ``pose`` = the object pose in the header's
     frame (object -> camera), ``scale`` = the box size (full extents x, y, z, metres);
   - a ``LINE_LIST`` of the 12 box edges (24 points in the object frame, same pose and id),
     ``ns`` = ``<category>/edges``, ``scale.x`` = line width;
   - a ``TEXT_VIEW_FACING`` label, ``ns`` = ``<category>/label``, same id, placed above the box
     (along the object's +y, the canonical "up").

Every marker carries the input header (stamp and frame_id) and lives until the next array.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from geometry_msgs.msg import Point, Pose
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from gpv_pose_core.categories import CATEGORIES
from msg_adapters.errors import AdapterError
from msg_adapters.poses import PoseLike, object_poses_to_poses, pose_to_matrix

__all__ = [
    "CATEGORY_COLORS_RGB",
    "EDGE_SUFFIX",
    "LABEL_SUFFIX",
    "MarkerObject",
    "box_corners",
    "BOX_EDGES",
    "object_poses_to_marker_array",
    "marker_array_to_objects",
]

EDGE_SUFFIX = "/edges"
LABEL_SUFFIX = "/label"

# One colour per category name (r, g, b in 0..1); unknown names get grey.
CATEGORY_COLORS_RGB: dict[str, tuple[float, float, float]] = {
    c.name: rgb
    for c, rgb in zip(
        CATEGORIES,
        (
            (0.12, 0.47, 0.71),
            (1.00, 0.50, 0.05),
            (0.17, 0.63, 0.17),
            (0.84, 0.15, 0.16),
            (0.58, 0.40, 0.74),
            (0.55, 0.34, 0.29),
        ),
        strict=True,
    )
}
_GREY = (0.6, 0.6, 0.6)

# Corner i has signs (bit 0 -> x, bit 1 -> y, bit 2 -> z); edges join corners differing in 1 bit.
_SIGNS = np.array([[(i >> a) & 1 for a in range(3)] for i in range(8)], dtype=np.float64) * 2 - 1
BOX_EDGES: tuple[tuple[int, int], ...] = tuple(
    (i, i | (1 << a)) for i in range(8) for a in range(3) if not i & (1 << a)
)


class MarkerObject(NamedTuple):
    """One object read back from a MarkerArray (its CUBE marker).

    rotation ``(3, 3)`` object -> frame, translation ``(3,)`` metres, size ``(3,)`` metres.
    """

    category: str
    instance_label: int
    rotation: np.ndarray
    translation: np.ndarray
    size: np.ndarray


def box_corners(size: np.ndarray) -> np.ndarray:
    """The 8 corners ``(8, 3)`` of an axis-aligned box of full extents ``size`` ``(3,)``, centred.

    Corner ``i`` has the sign of axis ``a`` given by bit ``a`` of ``i`` (0 = negative).
    """
    return _SIGNS * (np.asarray(size, dtype=np.float64).reshape(1, 3) / 2.0)


def _color(category: str, alpha: float) -> ColorRGBA:
    r, g, b = CATEGORY_COLORS_RGB.get(category, _GREY)
    return ColorRGBA(r=r, g=g, b=b, a=float(alpha))


def object_poses_to_marker_array(
    poses: Sequence[PoseLike],
    header: Header,
    line_width_m: float = 0.004,
    text_height_m: float = 0.03,
    cube_alpha: float = 0.35,
    pose_msgs: Sequence[Pose] | None = None,
) -> MarkerArray:
    """Build the MarkerArray of the module convention for ``poses`` (may be empty).

    Args:
        poses: objects with category, instance_label, rotation, translation, size.
        header: the input image's header, copied into every marker.
        pose_msgs: already converted ``Pose`` of each object (saves recomputing quaternions).

    Raises:
        AdapterError: a non-positive or non-finite size, or bad rotation/translation.
    """
    if pose_msgs is None:
        pose_msgs = object_poses_to_poses(poses)
    clear = Marker()
    clear.header = header
    clear.action = Marker.DELETEALL
    markers = [clear]
    for obj, pose in zip(poses, pose_msgs, strict=True):
        size = np.asarray(obj.size, dtype=np.float64).reshape(-1)
        if size.shape != (3,) or not np.all(np.isfinite(size)) or np.any(size <= 0):
            raise AdapterError(f"object size must be 3 positive metres, got {size.tolist()}")
        label = int(obj.instance_label)
        cube = Marker(header=header, ns=obj.category, id=label, type=Marker.CUBE)
        cube.action = Marker.ADD
        cube.pose = pose
        cube.scale.x, cube.scale.y, cube.scale.z = (float(v) for v in size)
        cube.color = _color(obj.category, cube_alpha)

        edges = Marker(header=header, ns=obj.category + EDGE_SUFFIX, id=label)
        edges.type = Marker.LINE_LIST
        edges.action = Marker.ADD
        edges.pose = pose
        edges.scale.x = float(line_width_m)
        edges.color = _color(obj.category, 1.0)
        corners = box_corners(size).tolist()
        edges.points = [
            Point(x=c[0], y=c[1], z=c[2]) for i, j in BOX_EDGES for c in (corners[i], corners[j])
        ]

        R = np.asarray(obj.rotation, dtype=np.float64)
        top = R @ np.array([0.0, size[1] / 2.0 + text_height_m, 0.0]) + np.asarray(
            obj.translation, dtype=np.float64
        ).reshape(3)
        text = Marker(header=header, ns=obj.category + LABEL_SUFFIX, id=label)
        text.type = Marker.TEXT_VIEW_FACING
        text.action = Marker.ADD
        text.pose.position.x, text.pose.position.y, text.pose.position.z = (
            float(v) for v in top
        )
        text.pose.orientation.w = 1.0
        text.scale.z = float(text_height_m)
        text.color = ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0)
        text.text = f"{obj.category} {label}"
        markers.extend((cube, edges, text))
    return MarkerArray(markers=markers)


def marker_array_to_objects(msg: MarkerArray) -> list[MarkerObject]:
    """Read the objects (the CUBE markers) back from a MarkerArray of the module convention.

    A ``DELETEALL`` discards the objects before it; ``DELETE`` of a CUBE removes that object;
    the edge and label namespaces are ignored.

    Raises:
        AdapterError: a CUBE marker with a zero quaternion or a non-positive size.
    """
    objects: dict[tuple[str, int], MarkerObject] = {}
    for marker in msg.markers:
        if marker.action == Marker.DELETEALL:
            objects.clear()
            continue
        if marker.type != Marker.CUBE:
            continue
        key = (marker.ns, int(marker.id))
        if marker.action == Marker.DELETE:
            objects.pop(key, None)
            continue
        R, t = pose_to_matrix(marker.pose)
        size = np.array([marker.scale.x, marker.scale.y, marker.scale.z], dtype=np.float64)
        if not np.all(size > 0):
            raise AdapterError(
                f"CUBE marker {marker.ns}/{marker.id} has a non-positive scale {size.tolist()}"
            )
        objects[key] = MarkerObject(marker.ns, int(marker.id), R, t, size)
    return list(objects.values())
