"""``gpv-pose replay BAG``: run the pose estimator over every synchronised frame of a bag.

Two modes:

- offline (default): no DDS. Depth, camera info and instance labels are read from the bag,
  paired with the node's approximate-time synchroniser (:mod:`gpv_pose_ros.node.sync`) and fed to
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

When the bag has ``/ground_truth/markers`` (see :mod:`gpv_pose_ros.bags.synth_bag`), predictions
are
matched to ground truth per frame by instance label and per-category rotation (degrees; the
y-axis angle for bottle, bowl, can and a mug without a visible handle), translation (cm) and size
(cm, per-axis absolute difference, mean) errors are printed, followed by the NOCS metrics of
:mod:`gpv_pose_core.evaluation.nocs_metrics`.

Record types and the JSON lines format: :mod:`gpv_pose_ros.bags.replay_records`; error maths and
reports: :mod:`gpv_pose_ros.bags.replay_errors`; the live replay:
:mod:`gpv_pose_ros.bags.replay_live`.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gpv_pose_core.evaluation.refinement_flags import (
    add_refinement_flags,
    refinement_options,
)
from gpv_pose_ros.bags.replay_errors import evaluation_text, percentile_text
from gpv_pose_ros.bags.replay_live import LiveReplayError, replay_live
from gpv_pose_ros.bags.replay_records import (
    GROUND_TRUTH_TOPIC,
    FrameRecord,
    InputTopics,
    ObjectRecord,
    markers_stamp_ns,
    records_from_markers,
    records_from_object_poses,
    write_json_lines,
)

# --- reading the bag's frames -----------------------------------------------------------------


def read_ground_truth(
    bag_path: str | Path, topic: str = GROUND_TRUTH_TOPIC
) -> dict[int, list[ObjectRecord]]:
    """Ground truth per header stamp (ns) from a bag's MarkerArray topic ({} if it is absent)."""
    from gpv_pose_ros.bags.bag_io import BagReader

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
        from gpv_pose_ros.bags.bag_io import cdr_to_message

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
        problems: if given, receives a text per message the synchroniser rejected, and one
            per jump back in time (pairing then starts over; the message is used).

    Raises:
        BagError: a topic is missing (the message lists the bag's topics) or the bag is corrupt.
    """
    from gpv_pose_ros.bags.bag_io import BagReader, cdr_header
    from gpv_pose_ros.node.sync import FrameSynchronizer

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
        output_bag: an open :class:`gpv_pose_ros.bags.bag_io.BagWriter` receiving, per frame,
            ``<node_name>/poses`` (PoseArray), ``<node_name>/pose`` (PoseStamped per object)
            and ``<node_name>/markers`` (MarkerArray), stamped like the input (the topics a
            live node publishes); None to write nothing.

    Raises:
        BagError: missing topics or a corrupt bag.
    """
    import time

    from std_msgs.msg import Header

    from gpv_pose_core.estimator import EstimatorInputError
    from gpv_pose_ros.bags.bag_io import ns_to_stamp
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


# --- the CLI ---------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``gpv-pose replay``."""
    from gpv_pose_ros.bags.bag_io import STORAGE_FORMATS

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
    parser.add_argument("--checkpoint",
                        help="offline: packaged model name (default, fast) or a model file "
                        "(default: the packaged default model)")
    parser.add_argument("--device", default="cpu", help="offline: torch device")
    parser.add_argument("--precision", default="auto", choices=("auto", "fp32", "bf16", "int8"),
                        help="offline: estimator precision (default auto)")
    parser.add_argument("--samples", type=int, default=1, metavar="S",
                        help="offline: point draws per object, their poses averaged (S times "
                        "the network's work; default 1)")
    add_refinement_flags(parser, "offline: ")
    parser.add_argument("--slop", type=float, default=0.02,
                        help="offline: sync slop between depth and labels in seconds")


def _make_estimator(args: argparse.Namespace) -> Any:
    from gpv_pose_core.estimator import PoseEstimator
    from gpv_pose_core.model.checkpoints import CheckpointError, resolve_checkpoint

    try:
        path = resolve_checkpoint(args.checkpoint)
    except CheckpointError as err:  # a packaged model this install lacks
        raise CheckpointError(f"{err} with --checkpoint FILE") from None
    return PoseEstimator.from_checkpoint(
        path, device=args.device, precision=args.precision, samples=args.samples,
        **refinement_options(args),
    )


def run(args: argparse.Namespace) -> int:
    """Run ``gpv-pose replay``; returns the exit status."""
    import sys

    from gpv_pose_ros.bags.bag_io import BagError, BagWriter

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
