"""``gpv-pose synth-bag OUT``: a rosbag2 bag of synthetic scenes as a depth camera publishes them.

Per frame, all with the same header (stamp ``start + i / rate``, frame_id ``--frame-id``):

- ``/depth/image``: ``sensor_msgs/Image`` 16UC1, depth in millimetres (0 = no reading);
- ``/depth/camera_info``: ``sensor_msgs/CameraInfo`` of the same (undistorted pinhole) camera;
- ``/instances``: ``sensor_msgs/Image`` 16UC1 panoptic labels ``category_id * 1000 + instance``;
- ``/ground_truth/markers``: ``visualization_msgs/MarkerArray`` of the true poses in the project's
  marker convention (``DELETEALL``; per object a CUBE with ``ns`` = category, ``id`` = instance
  label, ``pose``, ``scale`` = size; ``<category>/edges`` LINE_LIST; ``<category>/label`` text).
  A mug's CUBE carries ``text = "handle_visible: 0|1"`` so replay can apply the NOCS symmetry rule.

The default topic names are those the ``gpv_pose`` node subscribes to in the root namespace
(``depth/image``, ``depth/camera_info``, ``instances``), so ``gpv-pose replay --live`` needs no
remapping. Scenes come from :func:`gpv_pose_core.data.synth.generate_scene` with seed ``--seed +
i``.
Bag record times equal the header stamps.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gpv_pose_ros.bags.bag_io import STORAGE_FORMATS, BagError, BagWriter, ns_to_stamp

#: Header stamp of the first frame of a synthetic bag (ns): 2023-11-14T22:13:20Z, fixed so that
#: the same arguments always give the same bag.
DEFAULT_START_NS = 1_700_000_000 * 1_000_000_000
DEFAULT_FRAME_ID = "camera_depth_optical_frame"


@dataclass(frozen=True)
class BagTopics:
    """Topic names of a camera bag (inputs of the node) and of its ground truth."""

    depth: str = "/depth/image"
    info: str = "/depth/camera_info"
    instances: str = "/instances"
    ground_truth: str = "/ground_truth/markers"


@dataclass(frozen=True)
class SynthBagSummary:
    """What :func:`write_synth_bag` wrote: the bag path, its storage and the frame stamps (ns)."""

    path: Path
    storage: str
    stamps_ns: tuple[int, ...]
    objects_per_frame: tuple[int, ...]


def _scene(seed: int, objects: int) -> Any:
    from gpv_pose_core.data.synth import SceneConfig, generate_scene

    # Held-out ("test") shape parameters; occluded objects below the visibility limit are dropped.
    config = SceneConfig(split="test", objects_min=objects, objects_max=objects)
    return generate_scene(seed, config)


def ground_truth_records(scene: Any) -> list[Any]:
    """The true poses of a synthetic scene as
    :class:`gpv_pose_ros.bags.replay_records.ObjectRecord`."""
    from gpv_pose_core.categories import category_by_id
    from gpv_pose_ros.bags.replay_records import ObjectRecord

    return [
        ObjectRecord(
            category=category_by_id(obj.category_id).name,
            instance_label=int(obj.instance_label),
            rotation=np.asarray(obj.rotation, dtype=np.float64),
            translation=np.asarray(obj.translation, dtype=np.float64),
            size=np.asarray(obj.size, dtype=np.float64),
            handle_visible=bool(obj.handle_visible),
        )
        for obj in scene.objects
    ]


def ground_truth_markers(records: list[Any], header: Any) -> Any:
    """MarkerArray of true poses (marker convention above, via msg_adapters.markers).

    Mug CUBE markers get ``text = "handle_visible: 0|1"``
    (:data:`replay_records.HANDLE_TEXT_PREFIX`).
    """
    from gpv_pose_ros.bags.replay_records import HANDLE_TEXT_PREFIX
    from msg_adapters.markers import object_poses_to_marker_array

    markers = object_poses_to_marker_array(records, header)
    handles = {int(r.instance_label): r.handle_visible for r in records}
    for m in markers.markers:
        if m.type == m.CUBE and m.ns == "mug" and handles.get(int(m.id)) is not None:
            m.text = f"{HANDLE_TEXT_PREFIX} {int(bool(handles[int(m.id)]))}"
    return markers


def scene_messages(scene: Any, stamp_ns: int, frame_id: str) -> tuple[Any, Any, Any, Any]:
    """(depth Image, CameraInfo, instances Image, ground truth MarkerArray) of one scene."""
    from std_msgs.msg import Header

    from msg_adapters.camera_info import make_camera_info
    from msg_adapters.image import numpy_to_image

    header = Header(stamp=ns_to_stamp(stamp_ns), frame_id=frame_id)
    depth_mm = np.asarray(scene.depth_mm)
    if depth_mm.dtype != np.uint16:
        raise BagError(f"synthetic depth must be uint16 millimetres, got {depth_mm.dtype}")
    labels = np.asarray(scene.instances)
    if labels.min() < 0 or labels.max() > np.iinfo(np.uint16).max:
        raise BagError("panoptic labels do not fit a 16UC1 image (0..65535)")
    height, width = depth_mm.shape
    depth_msg = numpy_to_image(depth_mm, "16UC1", header=header)
    K = np.asarray(scene.K, dtype=np.float64)
    info_msg = make_camera_info(K, width, height, header=header)
    labels_msg = numpy_to_image(labels.astype(np.uint16), "16UC1", header=header)
    truth = ground_truth_markers(ground_truth_records(scene), header)
    return depth_msg, info_msg, labels_msg, truth


def write_synth_bag(
    out: str | Path,
    frames: int = 10,
    rate_hz: float = 10.0,
    objects: int = 5,
    seed: int = 0,
    storage: str = "mcap",
    topics: BagTopics | None = None,
    frame_id: str = DEFAULT_FRAME_ID,
    start_ns: int = DEFAULT_START_NS,
    overwrite: bool = False,
    progress: bool = False,
) -> SynthBagSummary:
    """Write ``frames`` synthetic frames at ``rate_hz`` into a new bag at ``out``.

    Raises:
        BagError: bad arguments, ``out`` exists (unless ``overwrite``), or writing failed.
    """
    if frames < 1:
        raise BagError(f"--frames must be >= 1, got {frames}")
    if not rate_hz > 0:
        raise BagError(f"--rate must be > 0 Hz, got {rate_hz}")
    if objects < 1:
        raise BagError(f"--objects must be >= 1, got {objects}")
    topics = topics or BagTopics()
    period_ns = int(round(1e9 / rate_hz))
    stamps: list[int] = []
    counts: list[int] = []
    iterator = range(frames)
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, desc="synth-bag", unit="frame")
    with BagWriter(out, storage=storage, overwrite=overwrite) as bag:
        for i in iterator:
            scene = _scene(seed + i, objects)
            stamp_ns = start_ns + i * period_ns
            depth, info, labels, truth = scene_messages(scene, stamp_ns, frame_id)
            bag.write(topics.depth, depth, stamp_ns)
            bag.write(topics.info, info, stamp_ns)
            bag.write(topics.instances, labels, stamp_ns)
            bag.write(topics.ground_truth, truth, stamp_ns)
            stamps.append(stamp_ns)
            counts.append(len(scene.objects))
    return SynthBagSummary(Path(out), storage, tuple(stamps), tuple(counts))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``gpv-pose synth-bag``."""
    parser.add_argument("out", type=Path, help="bag directory to create")
    parser.add_argument("--frames", type=int, default=30, help="number of frames (default 30)")
    parser.add_argument("--rate", type=float, default=10.0, help="frame rate in Hz (default 10)")
    parser.add_argument("--objects", type=int, default=5, help="objects per scene (default 5)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first scene (default 0)")
    parser.add_argument("--storage", choices=STORAGE_FORMATS, default="mcap")
    parser.add_argument("--frame-id", default=DEFAULT_FRAME_ID, help="header frame_id")
    parser.add_argument("--depth-topic", default=BagTopics.depth,
                        help="depth image topic (default %(default)s)")
    parser.add_argument("--info-topic", default=BagTopics.info,
                        help="camera info topic (default %(default)s)")
    parser.add_argument("--instances-topic", default=BagTopics.instances,
                        help="panoptic label image topic (default %(default)s)")
    parser.add_argument("--ground-truth-topic", default=BagTopics.ground_truth,
                        help="ground truth MarkerArray topic (default %(default)s)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing OUT")


def run(args: argparse.Namespace) -> int:
    """Run ``gpv-pose synth-bag``; returns the exit status."""
    topics = BagTopics(args.depth_topic, args.info_topic, args.instances_topic,
                       args.ground_truth_topic)
    try:
        summary = write_synth_bag(
            args.out,
            frames=args.frames,
            rate_hz=args.rate,
            objects=args.objects,
            seed=args.seed,
            storage=args.storage,
            topics=topics,
            frame_id=args.frame_id,
            overwrite=args.overwrite,
            progress=sys.stderr.isatty(),
        )
    except BagError as err:
        print(f"gpv-pose synth-bag: {err}", file=sys.stderr)
        return 1
    print(
        f"wrote {len(summary.stamps_ns)} frames ({sum(summary.objects_per_frame)} objects) at "
        f"{args.rate:g} Hz to {summary.path} ({summary.storage}); topics {topics.depth}, "
        f"{topics.info}, {topics.instances}, {topics.ground_truth}"
    )
    return 0
