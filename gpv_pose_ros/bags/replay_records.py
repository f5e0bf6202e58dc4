"""What ``gpv-pose replay`` reads and writes per frame: topic names, pose records, JSON lines.

- :class:`InputTopics`, the bag's three camera topics, and :data:`GROUND_TRUTH_TOPIC`;
- :class:`ObjectRecord`, one object of one frame, predicted or ground truth (rotation object ->
  camera, translation in metres in the camera optical frame, size = full extents in metres), and
  :class:`FrameRecord`, the objects of one frame keyed by its input header (stamp in integer
  nanoseconds, frame_id);
- records from estimator ``ObjectPose`` objects and from MarkerArrays in the project's marker
  convention (ground truth written by ``gpv-pose synth-bag`` marks a mug's handle visibility with
  :data:`HANDLE_TEXT_PREFIX`);
- the ``--json`` format, one line per answered frame::

    {"stamp": sec.nanosec as float, "frame_id": str,
     "objects": [{"category": str, "instance_label": int,
                  "rotation": 3x3 list (object -> camera),
                  "translation": [x, y, z] (m, camera frame),
                  "size": [x, y, z] (m, full extents)}]}
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gpv_pose_core.categories import UnknownCategoryError, category_by_name

#: Topic of the ground truth MarkerArray in bags written by ``gpv-pose synth-bag``.
GROUND_TRUTH_TOPIC = "/ground_truth/markers"

#: Text prefix in a mug's CUBE marker ``text`` field that records whether its handle is visible
#: (``"handle_visible: 1"`` / ``"handle_visible: 0"``); RViz ignores ``text`` for CUBE markers.
HANDLE_TEXT_PREFIX = "handle_visible:"


@dataclass(frozen=True)
class ObjectRecord:
    """One object of one frame, predicted or ground truth.

    Attributes:
        category: category name ("mug", ...).
        instance_label: panoptic label value ``category_id * 1000 + instance_number``.
        rotation: ``(3, 3)`` float64, object -> camera (columns = object axes in camera frame).
        translation: ``(3,)`` float64 metres, camera optical frame.
        size: ``(3,)`` float64 metres, full box extents along the object's x, y, z.
        handle_visible: for ground truth mugs, whether the handle is visible (None = unknown,
            treated as visible as in the NOCS protocol).
        score: detection score of a prediction (1.0 when unknown).
    """

    category: str
    instance_label: int
    rotation: np.ndarray
    translation: np.ndarray
    size: np.ndarray
    handle_visible: bool | None = None
    score: float = 1.0

    @property
    def category_id(self) -> int:
        """NOCS category id (1..6)."""
        return category_by_name(self.category).id

    def to_json(self) -> dict:
        """The JSON object of this pose (the ``objects`` entries of a JSON line)."""
        return {
            "category": self.category,
            "instance_label": int(self.instance_label),
            "rotation": np.asarray(self.rotation, dtype=float).tolist(),
            "translation": np.asarray(self.translation, dtype=float).tolist(),
            "size": np.asarray(self.size, dtype=float).tolist(),
        }


@dataclass
class FrameRecord:
    """The poses of one answered frame, keyed by the input header."""

    stamp_ns: int
    frame_id: str
    objects: list[ObjectRecord] = field(default_factory=list)


def stamp_float(stamp_ns: int) -> float:
    """``sec.nanosec`` as a float (the JSON ``stamp``), from integer nanoseconds."""
    return stamp_ns / 1e9


def frame_to_json_line(frame: FrameRecord) -> str:
    """One JSON line (no trailing newline) for a frame, in the format of the module docstring."""
    return json.dumps(
        {
            "stamp": stamp_float(frame.stamp_ns),
            "frame_id": frame.frame_id,
            "objects": [o.to_json() for o in frame.objects],
        }
    )


def records_from_object_poses(poses: Iterable[Any]) -> list[ObjectRecord]:
    """Estimator ``ObjectPose`` objects (contract 5) -> records (score = min(conf_y, conf_x))."""
    out = []
    for p in poses:
        out.append(
            ObjectRecord(
                category=str(p.category),
                instance_label=int(p.instance_label),
                rotation=np.asarray(p.rotation, dtype=np.float64),
                translation=np.asarray(p.translation, dtype=np.float64),
                size=np.asarray(p.size, dtype=np.float64),
                score=float(min(p.conf_y, p.conf_x)),
            )
        )
    return out


def records_from_markers(markers_msg: Any) -> list[ObjectRecord]:
    """A MarkerArray in the project's marker convention -> records of its known categories.

    Objects are read with :func:`msg_adapters.markers.marker_array_to_objects` (CUBE markers:
    ``ns`` = category, ``id`` = instance label, pose, scale = size); a mug CUBE's ``text`` may
    carry :data:`HANDLE_TEXT_PREFIX` (ground truth written by ``gpv-pose synth-bag``).
    """
    from msg_adapters.markers import marker_array_to_objects

    handles: dict[tuple[str, int], bool] = {}
    for m in markers_msg.markers:
        text = str(m.text).strip()
        if m.type == m.CUBE and text.startswith(HANDLE_TEXT_PREFIX):
            value = text[len(HANDLE_TEXT_PREFIX) :].strip().lower()
            handles[(m.ns, int(m.id))] = value not in ("0", "false")
    out: list[ObjectRecord] = []
    for obj in marker_array_to_objects(markers_msg):
        try:
            category_by_name(obj.category)
        except UnknownCategoryError:
            continue
        out.append(
            ObjectRecord(
                category=obj.category,
                instance_label=int(obj.instance_label),
                rotation=np.asarray(obj.rotation, dtype=np.float64),
                translation=np.asarray(obj.translation, dtype=np.float64),
                size=np.asarray(obj.size, dtype=np.float64),
                handle_visible=handles.get((obj.category, int(obj.instance_label))),
            )
        )
    return out


def markers_stamp_ns(markers_msg: Any, fallback_ns: int) -> int:
    """Header stamp (ns) of a MarkerArray: that of its first marker, else ``fallback_ns``."""
    from gpv_pose_ros.bags.bag_io import stamp_to_ns

    for m in markers_msg.markers:
        stamp = stamp_to_ns(m.header.stamp)
        if stamp:
            return stamp
    return fallback_ns


@dataclass(frozen=True)
class InputTopics:
    """The three camera topics of a bag (defaults: those written by ``gpv-pose synth-bag``)."""

    depth: str = "/depth/image"
    info: str = "/depth/camera_info"
    instances: str = "/instances"

    def as_tuple(self) -> tuple[str, str, str]:
        return (self.depth, self.info, self.instances)


def write_json_lines(path: str | Path, frames: Iterable[FrameRecord]) -> int:
    """Write one JSON line per frame (format of the module docstring); returns the count."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    n = 0
    with path.open("w", encoding="utf-8") as fh:
        for f in frames:
            fh.write(frame_to_json_line(f) + "\n")
            n += 1
    return n
