"""``gpv-pose replay BAG``: run the pose estimator over every synchronised frame of a bag.

Two modes:

- offline (default): no DDS. Depth, camera info and instance labels are read from the bag,
  paired with the node's approximate-time synchroniser (:mod:`gpv_pose_ros.sync`) and fed to
  :class:`gpv_pose_core.estimator.PoseEstimator` as fast as it goes (tqdm progress bar).
- ``--live``: the bag's three input topics are published over DDS into a running ``gpv_pose``
  node at the recorded rate times ``--rate-factor``, and what the node publishes
  (``~/poses``, ``~/pose``, ``~/markers``, ``~/overlay``, ``/diagnostics``) is recorded.
  Header stamps are shifted by one offset so the first frame is stamped "now" (a node ignores
  stamps older than those it has seen; ``--keep-stamps`` turns this off); JSON lines and errors
  use the bag's own stamps, the output bag holds what the node published.

Outputs: ``--output OUT_BAG`` (the node's topics, or in offline mode the same topics built from
the estimator's poses), ``--json OUT.jsonl`` with one line per answered frame::

    {"stamp": sec.nanosec as float, "frame_id": str,
     "objects": [{"category": str, "instance_label": int,
                  "rotation": 3x3 list (object -> camera),
                  "translation": [x, y, z] (m, camera frame),
                  "size": [x, y, z] (m, full extents)}]}

When the bag has ``/ground_truth/markers`` (see :mod:`gpv_pose_ros.synth_bag`), predictions are
matched to ground truth per frame by instance label and per-category rotation (degrees; the
y-axis angle for bottle, bowl, can and a mug without a visible handle), translation (cm) and size
(cm, per-axis absolute difference, mean) errors are printed, followed by the NOCS metrics of
:mod:`gpv_pose_core.nocs_metrics`.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gpv_pose_core.categories import (
    CATEGORIES,
    UnknownCategoryError,
    category_by_name,
    is_rotationally_symmetric,
)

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


# --- errors against ground truth ---------------------------------------------------------------


def rotation_error_deg(
    r_pred: np.ndarray, r_gt: np.ndarray, category: str, handle_visible: bool | None = None
) -> float:
    """Rotation error in degrees with the NOCS symmetry rule.

    Bottle, bowl, can, and a mug whose handle is not visible: the angle between the two rotated y
    axes (``R[:, 1]``); otherwise the geodesic angle ``arccos((trace(R_p R_g^T) - 1) / 2)``.
    Both ``(3, 3)`` rotations map object to camera coordinates.
    """
    from gpv_pose_core.nocs_metrics import pose_errors

    cid = category_by_name(category).id
    y_only = is_rotationally_symmetric(cid, True if handle_visible is None else handle_visible)
    transforms = np.tile(np.eye(4), (2, 1, 1))
    transforms[0, :3, :3] = r_pred
    transforms[1, :3, :3] = r_gt
    return float(pose_errors(transforms[:1], transforms[1:], np.array([y_only]))[0, 0, 0])


@dataclass(frozen=True)
class ObjectError:
    """Errors of one matched prediction (rotation degrees, translation and size centimetres)."""

    category: str
    rotation_deg: float
    translation_cm: float
    size_cm: float


def match_frame(
    predicted: Sequence[ObjectRecord], truth: Sequence[ObjectRecord]
) -> tuple[list[ObjectError], int, int]:
    """Match predictions to ground truth of one frame by instance label (same category only).

    Returns:
        (errors of the matched pairs, number of ground truth objects without a prediction,
        number of predictions without ground truth).
    """
    by_label = {(t.category, t.instance_label): t for t in truth}
    errors: list[ObjectError] = []
    used: set[tuple[str, int]] = set()
    extra = 0
    for p in predicted:
        key = (p.category, p.instance_label)
        t = by_label.get(key)
        if t is None or key in used:
            extra += 1
            continue
        used.add(key)
        errors.append(
            ObjectError(
                category=p.category,
                rotation_deg=rotation_error_deg(
                    p.rotation, t.rotation, t.category, t.handle_visible
                ),
                translation_cm=100.0 * float(np.linalg.norm(p.translation - t.translation)),
                size_cm=100.0 * float(np.mean(np.abs(p.size - t.size))),
            )
        )
    return errors, len(truth) - len(used), extra


@dataclass
class ErrorSummary:
    """Per-category error statistics over a run."""

    errors: list[ObjectError] = field(default_factory=list)
    missed: int = 0
    extra: int = 0
    frames: int = 0

    def add(self, predicted: Sequence[ObjectRecord], truth: Sequence[ObjectRecord]) -> None:
        """Match one frame and accumulate its errors."""
        errors, missed, extra = match_frame(predicted, truth)
        self.errors.extend(errors)
        self.missed += missed
        self.extra += extra
        self.frames += 1

    def per_category(self) -> dict[str, dict[str, float]]:
        """Category name (and "all") -> count, mean and median rotation/translation/size errors."""
        groups: dict[str, list[ObjectError]] = defaultdict(list)
        for e in self.errors:
            groups[e.category].append(e)
            groups["all"].append(e)
        out: dict[str, dict[str, float]] = {}
        order = [c.name for c in CATEGORIES] + ["all"]
        for name in order:
            if name not in groups:
                continue
            rot = np.array([e.rotation_deg for e in groups[name]])
            tra = np.array([e.translation_cm for e in groups[name]])
            siz = np.array([e.size_cm for e in groups[name]])
            out[name] = {
                "count": float(len(rot)),
                "rotation_deg_mean": float(rot.mean()),
                "rotation_deg_median": float(np.median(rot)),
                "translation_cm_mean": float(tra.mean()),
                "translation_cm_median": float(np.median(tra)),
                "size_cm_mean": float(siz.mean()),
                "size_cm_median": float(np.median(siz)),
            }
        return out

    def format_table(self) -> str:
        """A printable table of :meth:`per_category`, plus matched/missed/extra counts."""
        lines = [
            f"{'category':<8} {'n':>4} {'rot deg mean/med':>18} {'trans cm mean/med':>19} "
            f"{'size cm mean/med':>18}"
        ]
        for name, s in self.per_category().items():
            lines.append(
                f"{name:<8} {int(s['count']):>4} "
                f"{s['rotation_deg_mean']:>9.1f}/{s['rotation_deg_median']:<8.1f}"
                f"{s['translation_cm_mean']:>10.2f}/{s['translation_cm_median']:<8.2f}"
                f"{s['size_cm_mean']:>9.2f}/{s['size_cm_median']:<8.2f}"
            )
        lines.append(
            f"frames {self.frames}, matched {len(self.errors)}, ground truth without prediction "
            f"{self.missed}, predictions without ground truth {self.extra}"
        )
        return "\n".join(lines)


def nocs_result_entry(predicted: Sequence[ObjectRecord], truth: Sequence[ObjectRecord]) -> dict:
    """One frame in the NOCS result format (``gpv_pose_core.nocs_metrics.make_result_entry``).

    RTs are ``(n, 4, 4)`` metric poses without scale; scales are full extents in metres.
    """
    from gpv_pose_core.nocs_metrics import make_result_entry

    def rts(objs: Sequence[ObjectRecord]) -> np.ndarray:
        out = np.tile(np.eye(4), (len(objs), 1, 1))
        for i, o in enumerate(objs):
            out[i, :3, :3] = o.rotation
            out[i, :3, 3] = o.translation
        return out

    def sizes(objs: Sequence[ObjectRecord]) -> np.ndarray:
        return np.array([o.size for o in objs], dtype=np.float64).reshape(-1, 3)

    return make_result_entry(
        gt_class_ids=np.array([t.category_id for t in truth], dtype=np.int64),
        gt_RTs=rts(truth),
        gt_scales=sizes(truth),
        gt_handle_visibility=np.array(
            [1 if t.handle_visible is None else int(t.handle_visible) for t in truth],
            dtype=np.int64,
        ),
        pred_class_ids=np.array([p.category_id for p in predicted], dtype=np.int64),
        pred_RTs=rts(predicted),
        pred_scales=sizes(predicted),
        pred_scores=np.array([p.score for p in predicted], dtype=np.float64),
    )


def nocs_metrics_text(entries: list[dict]) -> str:
    """The NOCS metrics of result entries as a printable table (or why they are unavailable)."""
    try:
        from gpv_pose_core.nocs_metrics import evaluate_results
    except ImportError as err:
        return f"NOCS metrics unavailable: gpv_pose_core.nocs_metrics not importable ({err})"
    if not entries:
        return "NOCS metrics: no frames with ground truth"
    metrics = evaluate_results(entries)
    keys = ["iou25", "iou50", "iou75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm", "10deg10cm"]
    lines = [f"{'NOCS AP %':<8} " + " ".join(f"{k:>9}" for k in keys)]
    for name, values in metrics.items():
        cells = " ".join(f"{float(values.get(k, float('nan'))):>9.1f}" for k in keys)
        lines.append(f"{name:<8} {cells}")
    return "\n".join(lines)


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
    from gpv_pose_ros.bag_io import stamp_to_ns

    for m in markers_msg.markers:
        stamp = stamp_to_ns(m.header.stamp)
        if stamp:
            return stamp
    return fallback_ns


# --- reading the bag's frames -----------------------------------------------------------------


@dataclass(frozen=True)
class InputTopics:
    """The three camera topics of a bag (defaults: those written by ``gpv-pose synth-bag``)."""

    depth: str = "/depth/image"
    info: str = "/depth/camera_info"
    instances: str = "/instances"

    def as_tuple(self) -> tuple[str, str, str]:
        return (self.depth, self.info, self.instances)


def read_ground_truth(
    bag_path: str | Path, topic: str = GROUND_TRUTH_TOPIC
) -> dict[int, list[ObjectRecord]]:
    """Ground truth per header stamp (ns) from a bag's MarkerArray topic ({} if it is absent)."""
    from gpv_pose_ros.bag_io import BagReader

    out: dict[int, list[ObjectRecord]] = {}
    with BagReader(bag_path) as bag:
        if not bag.has_topic(topic):
            return out
        for m in bag.messages([topic]):
            msg = m.to_message()
            out[markers_stamp_ns(msg, m.timestamp_ns)] = records_from_markers(msg)
    return out


@dataclass
class SyncedBagFrame:
    """One synchronised frame of a bag, still serialized (decode with :meth:`decode`)."""

    stamp_ns: int
    frame_id: str
    depth_raw: bytes
    info_raw: bytes
    labels_raw: bytes

    def decode(self) -> tuple[Any, Any, Any]:
        """-> (depth Image, CameraInfo, labels Image) rclpy messages."""
        from gpv_pose_ros.bag_io import cdr_to_message

        return (
            cdr_to_message(self.depth_raw, "sensor_msgs/msg/Image"),
            cdr_to_message(self.info_raw, "sensor_msgs/msg/CameraInfo"),
            cdr_to_message(self.labels_raw, "sensor_msgs/msg/Image"),
        )


def synchronised_frames(
    bag_path: str | Path,
    topics: InputTopics,
    slop_s: float = 0.02,
    problems: list[str] | None = None,
) -> list[SyncedBagFrame]:
    """Pair depth, labels and camera info of a bag with the node's synchroniser.

    Headers are read from the CDR bytes without decoding the images. Camera info is treated as
    latched: the first one of each frame_id is known from the start (a recording may begin with
    images before the first camera info), later ones replace it as they come.

    Args:
        problems: if given, receives a text per message the synchroniser rejected.

    Raises:
        BagError: a topic is missing (the message lists the bag's topics) or the bag is corrupt.
    """
    from gpv_pose_ros.bag_io import BagReader, cdr_header
    from gpv_pose_ros.sync import FrameSynchronizer

    sync = FrameSynchronizer(slop_s=slop_s, queue_size=10)
    frames: list[SyncedBagFrame] = []
    with BagReader(bag_path) as bag:
        bag.require_topics(topics.as_tuple())
        for m in bag.messages([topics.info]):
            stamp, frame_id = cdr_header(m.raw)
            sync.add_camera_info(stamp, frame_id, m.raw)
            break
        for m in bag.messages(list(topics.as_tuple())):
            stamp, frame_id = cdr_header(m.raw)
            if m.topic == topics.info:
                result = sync.add_camera_info(stamp, frame_id, m.raw)
            elif m.topic == topics.depth:
                result = sync.add_depth(stamp, frame_id, m.raw)
            else:
                result = sync.add_labels(stamp, frame_id, m.raw)
            if problems is not None:
                problems.extend(p.message for p in result.problems)
            if result.frame is not None:
                f = result.frame
                frames.append(
                    SyncedBagFrame(
                        f.depth.stamp_ns, f.depth.frame_id, f.depth.msg, f.camera_info.msg,
                        f.labels.msg,
                    )
                )
    return frames


# --- offline replay ---------------------------------------------------------------------------


@dataclass
class OfflineResult:
    """What an offline replay produced: answered frames, skipped-object reasons, timings."""

    frames: list[FrameRecord]
    skipped: list[str]
    sync_problems: list[str]
    estimate_ms: list[float]
    wall_s: float
    bad_frames: list[str] = field(default_factory=list)


def replay_offline(
    bag_path: str | Path,
    estimator: Any,
    topics: InputTopics | None = None,
    slop_s: float = 0.02,
    output_bag: Any = None,
    node_name: str = "/gpv_pose",
    progress: bool = True,
) -> OfflineResult:
    """Run ``estimator`` (a :class:`PoseEstimator`) over every synchronised frame of a bag.

    Args:
        output_bag: an open :class:`gpv_pose_ros.bag_io.BagWriter` receiving, per frame,
            ``<node_name>/poses`` (PoseArray), ``<node_name>/pose`` (PoseStamped per object)
            and ``<node_name>/markers`` (MarkerArray), stamped like the input (the topics a
            live node publishes); None to write nothing.

    Raises:
        BagError: missing topics or a corrupt bag.
    """
    import time

    from std_msgs.msg import Header

    from gpv_pose_core.estimator import EstimatorInputError
    from gpv_pose_ros.bag_io import ns_to_stamp
    from msg_adapters.camera_info import camera_info_to_K
    from msg_adapters.errors import AdapterError
    from msg_adapters.image import depth_image_to_array, depth_scale_of, label_image_to_array
    from msg_adapters.markers import object_poses_to_marker_array
    from msg_adapters.poses import object_pose_to_pose_stamped, object_poses_to_pose_array

    topics = topics or InputTopics()
    sync_problems: list[str] = []
    synced = synchronised_frames(bag_path, topics, slop_s, sync_problems)
    frames: list[FrameRecord] = []
    skipped: list[str] = []
    bad_frames: list[str] = []
    estimate_ms: list[float] = []
    iterator = synced
    if progress:
        from tqdm import tqdm

        iterator = tqdm(synced, desc="replay", unit="frame")
    start = time.perf_counter()
    for f in iterator:
        depth_msg, info_msg, labels_msg = f.decode()
        try:
            depth = depth_image_to_array(depth_msg)
            labels = label_image_to_array(labels_msg)
            K = camera_info_to_K(info_msg)
            t0 = time.perf_counter()
            result = estimator.estimate_frame(
                depth, labels, K, depth_scale=depth_scale_of(depth_msg)
            )
        except (AdapterError, EstimatorInputError) as err:
            # a bad frame (wrong encoding, size mismatch, bad K) is reported, not fatal
            bad_frames.append(f"{f.stamp_ns / 1e9:.3f}: {err}")
            continue
        estimate_ms.append(1000.0 * (time.perf_counter() - t0))
        skipped.extend(
            f"{f.stamp_ns / 1e9:.3f} label {s.instance_label}: {s.reason}" for s in result.skipped
        )
        frames.append(FrameRecord(f.stamp_ns, f.frame_id, records_from_object_poses(result.poses)))
        if output_bag is not None:
            header = Header(stamp=ns_to_stamp(f.stamp_ns), frame_id=f.frame_id)
            base = "/" + node_name.strip("/")
            output_bag.write(f"{base}/poses", object_poses_to_pose_array(result.poses, header))
            for p in result.poses:
                output_bag.write(f"{base}/pose", object_pose_to_pose_stamped(p, header))
            output_bag.write(
                f"{base}/markers", object_poses_to_marker_array(result.poses, header), f.stamp_ns
            )
    return OfflineResult(
        frames, skipped, sync_problems, estimate_ms, time.perf_counter() - start, bad_frames
    )


# --- live replay over DDS ---------------------------------------------------------------------


class LiveReplayError(RuntimeError):
    """A live replay could not run: no node answered, the node died, or discovery timed out."""


#: Output topics of the node (relative to its name) and their types.
NODE_OUTPUTS: dict[str, str] = {
    "poses": "geometry_msgs/msg/PoseArray",
    "pose": "geometry_msgs/msg/PoseStamped",
    "markers": "visualization_msgs/msg/MarkerArray",
    "overlay": "sensor_msgs/msg/Image",
}
DIAGNOSTICS_TOPIC = "/diagnostics"
DIAGNOSTICS_TYPE = "diagnostic_msgs/msg/DiagnosticArray"


def node_output_topics(node_name: str = "/gpv_pose", overlay: bool = True) -> dict[str, str]:
    """Fully qualified output topic -> ROS type of a node called ``node_name``."""
    base = "/" + node_name.strip("/")
    out = {f"{base}/{k}": v for k, v in NODE_OUTPUTS.items() if overlay or k != "overlay"}
    out[DIAGNOSTICS_TOPIC] = DIAGNOSTICS_TYPE
    return out


@dataclass
class ReceivedMessage:
    """A message the replay received from the node: topic, type, receipt times, CDR payload."""

    topic: str
    msgtype: str
    wall_ns: int
    mono_s: float
    raw: bytes


@dataclass
class LiveResult:
    """What a live replay sent and received.

    Attributes:
        published_stamps_ns: header stamps of the depth images sent, in order.
        publish_mono_s: stamp -> monotonic time the last input message of that stamp was sent.
        received: every message received from the node, in arrival order.
        publish_s: seconds spent publishing (first to last message).
        node_topics: the output topics subscribed to (topic -> type).
        stamp_offset_ns: what was added to every input stamp when publishing (0 = none); the
            node's outputs carry the shifted stamps, :meth:`frames` and :meth:`latency_ms`
            report the bag's stamps.
    """

    published_stamps_ns: list[int]
    publish_mono_s: dict[int, float]
    received: list[ReceivedMessage]
    publish_s: float
    node_topics: dict[str, str]
    stamp_offset_ns: int = 0

    def of_topic(self, suffix: str) -> list[ReceivedMessage]:
        """Received messages whose topic ends with ``/suffix`` (e.g. ``"markers"``)."""
        return [r for r in self.received if r.topic.endswith("/" + suffix)]

    def frames(self) -> list[FrameRecord]:
        """The answered frames, from ``~/markers`` (one per processed input frame)."""
        from gpv_pose_ros.bag_io import cdr_to_message

        out = []
        for r in self.of_topic("markers"):
            msg = cdr_to_message(r.raw, r.msgtype)
            stamp = markers_stamp_ns(msg, 0) - self.stamp_offset_ns
            frame_id = next((m.header.frame_id for m in msg.markers), "")
            out.append(FrameRecord(stamp, frame_id, records_from_markers(msg)))
        return out

    def latency_ms(self) -> dict[int, float]:
        """Stamp -> milliseconds from sending the frame's last input to receiving ``~/poses``."""
        from gpv_pose_ros.bag_io import cdr_header

        out: dict[int, float] = {}
        for r in self.of_topic("poses"):
            stamp = cdr_header(r.raw)[0] - self.stamp_offset_ns
            sent = self.publish_mono_s.get(stamp)
            if sent is not None and stamp not in out:
                out[stamp] = 1000.0 * (r.mono_s - sent)
        return out

    def output_fps(self) -> float:
        """Answered frames per second between the first and the last ``~/poses`` (nan if < 2)."""
        times = [r.mono_s for r in self.of_topic("poses")]
        if len(times) < 2 or times[-1] <= times[0]:
            return float("nan")
        return (len(times) - 1) / (times[-1] - times[0])

    def last_diagnostics(self) -> Any:
        """The last ``DiagnosticArray`` received (rclpy message) or None."""
        from gpv_pose_ros.bag_io import cdr_to_message

        diags = [r for r in self.received if r.topic == DIAGNOSTICS_TOPIC]
        return cdr_to_message(diags[-1].raw, DIAGNOSTICS_TYPE) if diags else None

    def write_bag(self, writer: Any) -> None:
        """Write the received messages into an open BagWriter at their receipt (wall) times."""
        for r in self.received:
            writer.write_raw(r.topic, r.msgtype, r.raw, r.wall_ns)


def _qos_profiles() -> tuple[Any, Any]:
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    # Reliable + transient local offers every subscriber QoS (best effort or reliable,
    # volatile or latched); a best-effort volatile subscription accepts every publisher.
    offer = QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=5, reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )
    accept = QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.VOLATILE,
    )
    return offer, accept


def replay_live(
    bag_path: str | Path,
    topics: InputTopics | None = None,
    node_name: str = "/gpv_pose",
    publish_topics: InputTopics | None = None,
    rate_factor: float = 1.0,
    record_overlay: bool = True,
    discovery_timeout_s: float = 60.0,
    settle_s: float = 5.0,
    node_alive: Callable[[], bool] | None = None,
    progress: bool = True,
    restamp: bool = True,
) -> LiveResult:
    """Publish a bag's camera topics into a running node and record what it publishes.

    Messages are sent in record-time order at the recorded rate times ``rate_factor`` (2.0 =
    twice as fast) as raw CDR (no decode). Before sending, the replay waits until the node's
    subscriptions and its ``~/poses`` publisher are discovered; after the last message it waits
    until every frame is answered or nothing arrived for ``settle_s`` seconds.

    Args:
        topics: the bag's topic names.
        node_name: the node's fully qualified name; outputs are ``<node_name>/poses`` etc.
        publish_topics: names to publish under (default: the bag's names), i.e. the node's
            input topics after remapping.
        record_overlay: subscribe to ``~/overlay`` too (this makes the node render overlays).
        node_alive: optional callable returning False once the node process has died.
        restamp: shift every header stamp by one offset so the first frame is stamped "now"
            (the node rejects stamps older than those it has seen, e.g. a bag replayed twice;
            it also makes the node's stamp-age diagnostics meaningful). Results are reported
            in the bag's own stamps (:attr:`LiveResult.stamp_offset_ns` is subtracted).

    Raises:
        LiveReplayError: discovery timed out or the node died.
        BagError: missing topics or a corrupt bag.
    """
    import threading
    import time

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    from gpv_pose_ros.bag_io import BagReader, cdr_header, cdr_with_stamp, message_class
    from gpv_pose_ros.node_bench import use_large_message_dds_profile

    if not rate_factor > 0:
        raise LiveReplayError(f"--rate-factor must be > 0, got {rate_factor}")
    topics = topics or InputTopics()
    publish_topics = publish_topics or topics
    rename = dict(zip(topics.as_tuple(), publish_topics.as_tuple(), strict=True))
    outputs = node_output_topics(node_name, overlay=record_overlay)
    offer, accept = _qos_profiles()

    use_large_message_dds_profile()  # 640x480 images over shared memory (see node_bench)
    context = rclpy.Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("gpv_pose_replay", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    received: list[ReceivedMessage] = []
    lock = threading.Lock()

    def make_callback(topic: str, msgtype: str) -> Callable[[bytes], None]:
        def callback(raw: bytes) -> None:
            item = ReceivedMessage(topic, msgtype, time.time_ns(), time.monotonic(), raw)
            with lock:
                received.append(item)

        return callback

    spinner = threading.Thread(target=executor.spin, name="replay-spin", daemon=True)
    try:
        with BagReader(bag_path) as bag:
            bag.require_topics(topics.as_tuple())
            types = bag.topics
            publishers = {
                t: node.create_publisher(message_class(types[t]), rename[t], offer)
                for t in topics.as_tuple()
            }
            for topic, msgtype in outputs.items():
                node.create_subscription(
                    message_class(msgtype), topic, make_callback(topic, msgtype), accept, raw=True
                )
            spinner.start()
            _wait_for_node(node, publishers, f"/{node_name.strip('/')}/poses",
                           discovery_timeout_s, node_alive)
            total = bag.message_counts()[topics.depth]
            published: list[int] = []
            publish_mono: dict[int, float] = {}
            bar = None
            if progress:
                from tqdm import tqdm

                bar = tqdm(total=total, desc="replay --live", unit="frame")
            start_mono = time.monotonic()
            first_ns: int | None = None
            offset_ns: int | None = None
            for m in _info_first(bag.messages(list(topics.as_tuple())), topics.info):
                if first_ns is None:
                    first_ns = m.timestamp_ns
                due = start_mono + (m.timestamp_ns - first_ns) / 1e9 / rate_factor
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                if node_alive is not None and not node_alive():
                    raise LiveReplayError("the node died during the replay")
                stamp, _ = cdr_header(m.raw)
                if restamp:
                    if offset_ns is None:
                        offset_ns = time.time_ns() - stamp
                    publishers[m.topic].publish(cdr_with_stamp(m.raw, stamp + offset_ns))
                else:
                    publishers[m.topic].publish(bytes(m.raw))
                publish_mono[stamp] = time.monotonic()
                if m.topic == topics.depth:
                    published.append(stamp)
                    if bar is not None:
                        bar.update(1)
            publish_s = time.monotonic() - start_mono
            if bar is not None:
                bar.close()
        _settle(received, lock, {p + (offset_ns or 0) for p in published}, settle_s, node_alive)
        _wait_for_diagnostics(received, lock, time.monotonic(), DIAGNOSTICS_WAIT_S, node_alive)
    finally:
        executor.shutdown(timeout_sec=1.0)
        if spinner.is_alive():
            spinner.join(timeout=5.0)
        node.destroy_node()
        context.try_shutdown()
    with lock:
        got = list(received)
    return LiveResult(published, publish_mono, got, publish_s, outputs, offset_ns or 0)


def _info_first(messages: Iterable[Any], info_topic: str) -> Iterator[Any]:
    """Yield bag messages in order, but camera info first among messages of one record time
    (so the node's synchroniser has it when the depth/label pair completes)."""
    group: list = []
    for m in messages:
        if group and m.timestamp_ns != group[0].timestamp_ns:
            yield from sorted(group, key=lambda g: g.topic != info_topic)
            group = []
        group.append(m)
    yield from sorted(group, key=lambda g: g.topic != info_topic)


def _wait_for_node(node, publishers: dict, poses_topic: str, timeout_s: float, node_alive) -> None:
    """Block until every publisher has a subscriber and the node's ~/poses has a publisher."""
    import time

    deadline = time.monotonic() + timeout_s
    while True:
        missing = [p.topic_name for p in publishers.values() if p.get_subscription_count() < 1]
        if node.count_publishers(poses_topic) < 1:
            missing.append(f"a publisher of {poses_topic}")
        if not missing:
            time.sleep(0.3)  # let the other side finish matching our endpoints too
            return
        if node_alive is not None and not node_alive():
            raise LiveReplayError("the node died before it was ready")
        if time.monotonic() > deadline:
            raise LiveReplayError(
                f"no gpv_pose node answered within {timeout_s:.0f} s (waiting for: "
                f"{', '.join(missing)}); start one (gpv-pose-node, same ROS_DOMAIN_ID) or pass "
                "its name with --node-name"
            )
        time.sleep(0.05)


#: Seconds a live replay waits after the last answer for one more ``/diagnostics`` message
#: (the node publishes them periodically, by default every second).
DIAGNOSTICS_WAIT_S = 2.5


def _wait_for_diagnostics(
    received: list, lock: Any, since_mono_s: float, timeout_s: float, node_alive: Any
) -> None:
    """Wait until a ``/diagnostics`` message arrives after ``since_mono_s`` (or timeout)."""
    import time

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with lock:
            if any(r.topic == DIAGNOSTICS_TOPIC and r.mono_s >= since_mono_s for r in received):
                return
        if node_alive is not None and not node_alive():
            return
        time.sleep(0.05)


def _settle(
    received: list, lock: Any, stamps: set[int], settle_s: float, node_alive: Any,
    max_wait_s: float = 120.0,
) -> None:
    """Wait until all ``stamps`` are answered on ~/poses, or no new ~/poses came for
    ``settle_s`` (frames the node dropped as stale are never answered), at most ``max_wait_s``.
    Periodic topics (``/diagnostics``) do not count as answers."""
    import time

    from gpv_pose_ros.bag_io import cdr_header

    answered: set[int] = set()
    seen = 0
    start = last_change = time.monotonic()
    while True:
        with lock:
            new = [r for r in received[seen:] if r.topic.endswith("/poses")]
            seen = len(received)
        if new:
            answered.update(cdr_header(r.raw)[0] for r in new)
            last_change = time.monotonic()
        if stamps <= answered:
            time.sleep(0.2)  # the rest of the frame's topics (markers, overlay) follow ~/poses
            return
        now = time.monotonic()
        if now - last_change > settle_s or now - start > max_wait_s:
            return
        if node_alive is not None and not node_alive():
            return
        time.sleep(0.05)


# --- reporting and the CLI --------------------------------------------------------------------


def evaluation_text(frames: Sequence[FrameRecord], truth: dict[int, list[ObjectRecord]]) -> str:
    """Per-category errors and NOCS metrics of answered frames against ground truth by stamp."""
    summary = ErrorSummary()
    entries = []
    for f in frames:
        gt = truth.get(f.stamp_ns)
        if gt is None:
            continue
        summary.add(f.objects, gt)
        entries.append(nocs_result_entry(f.objects, gt))
    if not summary.frames:
        return "ground truth: no answered frame has a ground truth stamp"
    parts = [
        "errors against ground truth (rotation: y-axis angle for bottle/bowl/can and a mug "
        "without visible handle):",
        summary.format_table(),
        nocs_metrics_text(entries),
    ]
    return "\n".join(parts)


def percentile_text(values_ms: Sequence[float], what: str) -> str:
    """``what: p50 x ms, p95 y ms, max z ms (n values)``."""
    if not values_ms:
        return f"{what}: no values"
    v = np.asarray(values_ms, dtype=float)
    return (
        f"{what}: p50 {np.percentile(v, 50):.1f} ms, p95 {np.percentile(v, 95):.1f} ms, "
        f"max {v.max():.1f} ms ({len(v)} frames)"
    )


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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``gpv-pose replay``."""
    from gpv_pose_ros.bag_io import STORAGE_FORMATS

    parser.add_argument("bag", type=Path, help="rosbag2 bag (directory, .mcap or .db3)")
    parser.add_argument("--depth-topic", default=InputTopics.depth,
                        help="bag topic of the depth images, 16UC1 mm or 32FC1 m "
                        "(default %(default)s)")
    parser.add_argument("--info-topic", default=InputTopics.info,
                        help="bag topic of the depth camera info (default %(default)s)")
    parser.add_argument("--instances-topic", default=InputTopics.instances,
                        help="bag topic of the instance label images (default %(default)s)")
    parser.add_argument("--ground-truth-topic", default=GROUND_TRUTH_TOPIC,
                        help="MarkerArray ground truth, used when present (default %(default)s)")
    parser.add_argument("--output", type=Path, help="bag to write the node's topics into")
    parser.add_argument("--storage", choices=STORAGE_FORMATS, default="mcap",
                        help="storage of --output (default mcap)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --output")
    parser.add_argument("--json", type=Path, help="write one JSON line per frame here")
    parser.add_argument("--live", action="store_true",
                        help="publish into a running node over DDS instead of running offline")
    parser.add_argument("--rate-factor", type=float, default=1.0,
                        help="--live: playback speed relative to the recorded rate (default 1)")
    parser.add_argument("--node-name", default="/gpv_pose",
                        help="--live: fully qualified name of the running node")
    parser.add_argument("--node-depth-topic", default=InputTopics.depth,
                        help="--live: publish the bag's depth images here (the node's input)")
    parser.add_argument("--node-info-topic", default=InputTopics.info,
                        help="--live: publish the bag's camera info here")
    parser.add_argument("--node-instances-topic", default=InputTopics.instances,
                        help="--live: publish the bag's label images here")
    parser.add_argument("--keep-stamps", action="store_true",
                        help="--live: publish the bag's header stamps unchanged (default: shift "
                        "them to the current time; the node ignores stamps older than seen)")
    parser.add_argument("--no-overlay", action="store_true",
                        help="--live: do not subscribe to (and so not record) ~/overlay")
    parser.add_argument("--timeout", type=float, default=60.0,
                        help="--live: seconds to wait for the node to appear")
    parser.add_argument("--checkpoint", type=Path,
                        help="offline: model file (default: the packaged model)")
    parser.add_argument("--device", default="cpu", help="offline: torch device")
    parser.add_argument("--precision", default="auto", help="offline: auto, fp32 or bf16")
    parser.add_argument("--slop", type=float, default=0.02,
                        help="offline: sync slop between depth and labels in seconds")


def _make_estimator(args: argparse.Namespace) -> Any:
    from gpv_pose_core.checkpoints import CheckpointError, default_checkpoint_path
    from gpv_pose_core.estimator import PoseEstimator

    path = args.checkpoint
    if path is None and not default_checkpoint_path().exists():
        raise CheckpointError(
            f"no packaged model at {default_checkpoint_path()}; pass --checkpoint FILE"
        )
    return PoseEstimator.from_checkpoint(path, device=args.device, precision=args.precision)


def run(args: argparse.Namespace) -> int:
    """Run ``gpv-pose replay``; returns the exit status."""
    import sys

    from gpv_pose_ros.bag_io import BagError, BagWriter

    topics = InputTopics(args.depth_topic, args.info_topic, args.instances_topic)
    progress = sys.stderr.isatty()
    if args.output is not None and args.output.exists() and not args.overwrite:
        print(f"gpv-pose replay: {args.output} exists already; choose a new --output or pass "
              "--overwrite", file=sys.stderr)
        return 1
    try:
        truth = read_ground_truth(args.bag, args.ground_truth_topic)
        if args.live:
            node_inputs = InputTopics(args.node_depth_topic, args.node_info_topic,
                                      args.node_instances_topic)
            live = replay_live(
                args.bag, topics, node_name=args.node_name, publish_topics=node_inputs,
                rate_factor=args.rate_factor,
                record_overlay=not args.no_overlay, discovery_timeout_s=args.timeout,
                restamp=not args.keep_stamps,
                progress=progress,
            )
            frames = live.frames()
            if not frames:
                print("gpv-pose replay: the node answered no frame", file=sys.stderr)
                return 1
            if args.output is not None:
                with BagWriter(args.output, args.storage, overwrite=args.overwrite) as out:
                    live.write_bag(out)
            print(
                f"sent {len(live.published_stamps_ns)} frames in {live.publish_s:.1f} s, "
                f"answered {len(frames)}; output {live.output_fps():.1f} frames/s"
            )
            print(percentile_text(list(live.latency_ms().values()), "latency (send -> ~/poses)"))
        else:
            try:
                estimator = _make_estimator(args)
            except (OSError, ValueError) as err:
                print(f"gpv-pose replay: {err}", file=sys.stderr)
                return 2
            writer = None
            if args.output is not None:
                writer = BagWriter(args.output, args.storage, overwrite=args.overwrite).open()
            try:
                offline = replay_offline(
                    args.bag, estimator, topics, slop_s=args.slop, output_bag=writer,
                    node_name=args.node_name, progress=progress,
                )
            finally:
                if writer is not None:
                    writer.close()
            frames = offline.frames
            print(
                f"{len(frames)} synchronised frames in {offline.wall_s:.1f} s "
                f"({len(frames) / max(offline.wall_s, 1e-9):.1f} frames/s)"
            )
            print(percentile_text(offline.estimate_ms, "estimate_frame"))
            for text in offline.sync_problems[:5]:
                print(f"sync: {text}")
            for text in offline.bad_frames[:5]:
                print(f"frame skipped: {text}")
            if len(offline.bad_frames) > 5:
                print(f"... {len(offline.bad_frames)} frames skipped in all")
            if offline.skipped:
                print(f"{len(offline.skipped)} objects skipped, e.g. {offline.skipped[0]}")
    except (BagError, LiveReplayError) as err:
        print(f"gpv-pose replay: {err}", file=sys.stderr)
        return 1
    if args.json is not None:
        n = write_json_lines(args.json, frames)
        print(f"wrote {n} JSON lines to {args.json}")
    if args.output is not None:
        print(f"wrote the node's topics to {args.output}")
    if truth:
        print(evaluation_text(frames, truth))
    return 0
