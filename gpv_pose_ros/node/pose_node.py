"""``GpvPoseNode``: depth + instance labels + camera info in, 6D object poses out.

Interfaces (relative names; remap them with ``--ros-args -r depth/image:=/camera/depth ...``):

- subscribes ``depth/image`` (``sensor_msgs/Image``, 16UC1 millimetres or 32FC1 metres),
  ``depth/camera_info`` (``sensor_msgs/CameraInfo`` of the depth image; may be latched/sparse),
  ``instances`` (``sensor_msgs/Image``, 16UC1 panoptic ``category_id * 1000 + instance`` or
  8-bit, see the ``label_8bit_mode`` parameter), all with the ``sensor_data`` QoS by default
  (best effort, keep last 5, volatile; ``qos_reliability``, ``qos_depth``; with
  ``camera_info_latched`` the camera info is subscribed reliable + transient local);
- publishes ``~/poses`` (``geometry_msgs/PoseArray``; objects sorted by instance label, the order
  of the CUBE markers), ``~/pose`` (one ``geometry_msgs/PoseStamped`` per object),
  ``~/markers`` (``visualization_msgs/MarkerArray``, convention in :mod:`msg_adapters.markers`),
  ``~/overlay`` (``sensor_msgs/Image`` bgr8; only when ``publish_overlay`` is true or it has
  subscribers) and ``/diagnostics`` (``diagnostic_msgs/DiagnosticArray``, see
  :mod:`gpv_pose_ros.node.diagnostics`). Every output carries the depth image's header (stamp and
  frame_id; poses are in that camera optical frame).

Threading: the subscription callbacks only synchronise (:mod:`gpv_pose_ros.node.sync`) and put the
newest complete frame into a one-slot mailbox; one worker thread converts, runs the estimator
and publishes. A frame that arrives while the worker is busy replaces the waiting one (counted
as dropped), so nothing queues without bound.

Large images: with Fast DDS's default transports a 640x480 16-bit image does not fit the
shared-memory segment and is fragmented over UDP, where fragments get lost (frames lost with best
effort, 3 s stalls with reliable). Run every process of the pipeline with
``FASTRTPS_DEFAULT_PROFILES_FILE=config/fastdds_large_data.xml`` (the launch file does).

Bad input never stops the node: every problem (wrong encoding, size mismatch, bad camera info,
missing camera info, duplicate / out-of-order stamps, objects skipped by the estimator) gives a
warning rate-limited per kind (``warning_throttle_s``) and a ``/diagnostics`` entry.

The node's subscriptions are created only after the model has loaded, so a client that sees
them matched is talking to a ready node.
"""

from __future__ import annotations

import re
import threading
import time
import traceback
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray, PoseStamped
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.logging import get_logger
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image
from visualization_msgs.msg import MarkerArray

from gpv_pose_core.estimator import EstimatorInputError, PoseEstimator
from gpv_pose_core.model.checkpoints import CheckpointError
from gpv_pose_ros.node.diagnostics import NodeStats, WarningThrottle, snapshot_to_diagnostics
from gpv_pose_ros.node.params import NodeParams, ParameterError, declare_node_parameters
from gpv_pose_ros.node.sync import FrameSynchronizer, LatestMailbox, SyncedFrame, SyncProblem
from msg_adapters import (
    AdapterError,
    camera_info_to_K,
    check_camera_info_size,
    depth_image_to_array,
    depth_scale_of,
    label_image_to_array,
    object_poses_to_marker_array,
    object_poses_to_poses,
    overlay_image_msg,
)

__all__ = ["GpvPoseNode", "main", "NODE_NAME"]

NODE_NAME = "gpv_pose"
_OUTPUT_QOS_DEPTH = 10


def _stamp_ns(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def _reason_kind(reason: str) -> str:
    """A throttling key for a free-text reason: digits folded, first words kept."""
    return re.sub(r"\d+(\.\d+)?", "#", reason)[:48]


def _check_device(device: str) -> None:
    """Raise ParameterError unless ``device`` names a torch device that is available here."""
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise ParameterError(f"device={device!r} is not a torch device ({err}): use 'cpu' or "
                             "'cuda:N'") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ParameterError(f"device={device!r} but this torch has no usable CUDA device: "
                             "use 'cpu'")
    if dev.type not in ("cpu", "cuda"):
        raise ParameterError(f"device={device!r}: only 'cpu' and 'cuda[:N]' are supported")


class GpvPoseNode(Node):
    """The pose estimation node (module docstring: topics, threading, warnings).

    Args:
        estimator: use this estimator instead of loading ``checkpoint`` (for embedding).
        node_name: the node's name (default ``gpv_pose``; ``-r __node:=NAME`` also works).
        kwargs: passed to ``rclpy.node.Node`` (e.g. ``namespace``, ``parameter_overrides``).

    Raises:
        ParameterError: an invalid parameter value.
        CheckpointError: the checkpoint cannot be loaded.
        EstimatorInputError: invalid estimator settings (device, precision...).
    """

    def __init__(
        self, estimator: PoseEstimator | None = None, node_name: str = NODE_NAME, **kwargs: Any
    ) -> None:
        super().__init__(node_name, **kwargs)
        self.params: NodeParams = declare_node_parameters(self)
        self._category_map = self.params.category_map
        self.stats = NodeStats()
        self._throttle = WarningThrottle(self.params.warning_throttle_s)
        self._injected_estimator = estimator is not None
        self.estimator = estimator if estimator is not None else self._load_estimator()

        self._sync = FrameSynchronizer(self.params.sync_slop_s, self.params.sync_queue_size)
        self._sync_lock = threading.Lock()
        self._mailbox: LatestMailbox[tuple[SyncedFrame, float]] = LatestMailbox()
        self._stop = threading.Event()

        self._pub_poses = self.create_publisher(PoseArray, "~/poses", _OUTPUT_QOS_DEPTH)
        self._pub_pose = self.create_publisher(PoseStamped, "~/pose", _OUTPUT_QOS_DEPTH)
        self._pub_markers = self.create_publisher(MarkerArray, "~/markers", _OUTPUT_QOS_DEPTH)
        self._pub_overlay = self.create_publisher(Image, "~/overlay", _OUTPUT_QOS_DEPTH)
        self._pub_diagnostics = self.create_publisher(
            DiagnosticArray, "/diagnostics", _OUTPUT_QOS_DEPTH)
        self._diagnostics_timer = self.create_timer(
            self.params.diagnostics_period_s, self._publish_diagnostics)

        self._worker = threading.Thread(target=self._work, name="gpv_pose_worker", daemon=True)
        self._worker.start()

        qos = self._input_qos()
        info_qos = qos
        if self.params.camera_info_latched:
            info_qos = QoSProfile(
                history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self._sub_depth = self.create_subscription(Image, "depth/image", self._on_depth, qos)
        self._sub_info = self.create_subscription(
            CameraInfo, "depth/camera_info", self._on_camera_info, info_qos)
        self._sub_labels = self.create_subscription(Image, "instances", self._on_labels, qos)
        self.get_logger().info(
            f"ready: model {self._model_description()}, device {self.estimator.device}, "
            f"precision {self.estimator.precision}; listening on "
            f"{self._sub_depth.topic_name}, {self._sub_info.topic_name}, "
            f"{self._sub_labels.topic_name}"
        )

    # -- set-up ----------------------------------------------------------------------------

    def _load_estimator(self) -> PoseEstimator:
        p = self.params
        _check_device(p.device)
        return PoseEstimator.from_checkpoint(
            p.checkpoint or None,
            device=p.device,
            precision=p.precision,  # type: ignore[arg-type]  # validated by NodeParams
            num_points=p.num_points or None,
            min_points=p.min_valid_points,
            max_objects=p.max_objects or None,
            seed=None if p.seed < 0 else p.seed,
        )

    def _model_description(self) -> str:
        if self._injected_estimator:
            return "(estimator given by the caller)"
        return self.params.checkpoint or "packaged default"

    def _input_qos(self) -> QoSProfile:
        reliability = (
            ReliabilityPolicy.RELIABLE
            if self.params.qos_reliability == "reliable"
            else ReliabilityPolicy.BEST_EFFORT
        )
        return QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=self.params.qos_depth, reliability=reliability)

    # -- warnings --------------------------------------------------------------------------

    def warn(self, kind: str, message: str) -> None:
        """Count a problem of ``kind`` and log it, at most once per ``warning_throttle_s``."""
        self.stats.record_warning(kind, message)
        if self._throttle.allow(kind):
            self.get_logger().warning(f"[{kind}] {message}")

    def _report_sync_problems(self, problems: list[SyncProblem]) -> None:
        for problem in problems:
            self.stats.record_rejected()
            self.warn(problem.kind, problem.message)

    # -- callbacks (thin: synchronise and hand over) ---------------------------------------

    def _on_depth(self, msg: Image) -> None:
        with self._sync_lock:
            result = self._sync.add_depth(_stamp_ns(msg), msg.header.frame_id, msg)
        self._handle(result.frame, result.problems)

    def _on_labels(self, msg: Image) -> None:
        with self._sync_lock:
            result = self._sync.add_labels(_stamp_ns(msg), msg.header.frame_id, msg)
        self._handle(result.frame, result.problems)

    def _on_camera_info(self, msg: CameraInfo) -> None:
        with self._sync_lock:
            self._sync.add_camera_info(_stamp_ns(msg), msg.header.frame_id, msg)

    def _handle(self, frame: SyncedFrame | None, problems: list[SyncProblem]) -> None:
        if problems:
            self._report_sync_problems(problems)
        if frame is None:
            return
        self.stats.record_input()
        if self._mailbox.put((frame, time.monotonic())):
            self.stats.record_dropped_stale()

    # -- the worker ------------------------------------------------------------------------

    def _work(self) -> None:
        while not self._stop.is_set():
            item = self._mailbox.get(timeout_s=0.2)
            if item is None:
                continue
            frame, arrival_s = item
            try:
                self._process(frame, arrival_s)
            except Exception as err:  # never let one frame kill the worker
                if self._stop.is_set() or not rclpy.ok(context=self.context):
                    return
                self.stats.record_failed()
                self.warn("internal_error", f"{type(err).__name__}: {err}")
                self.get_logger().debug(traceback.format_exc())

    def _convert(self, frame: SyncedFrame):
        """Messages -> (depth, depth_scale, labels, K); raises AdapterError naming the problem."""
        depth_msg, labels_msg, info = frame.depth.msg, frame.labels.msg, frame.camera_info.msg
        try:
            depth = depth_image_to_array(depth_msg)
        except AdapterError as err:
            raise AdapterError(f"depth image: {err}") from None
        depth_scale = depth_scale_of(depth_msg)
        try:
            labels = label_image_to_array(
                labels_msg, self._category_map, self.params.label_8bit_mode)
        except AdapterError as err:
            raise AdapterError(f"instance image: {err}") from None
        if labels.shape != depth.shape:
            raise AdapterError(
                f"instance image is {labels.shape[1]}x{labels.shape[0]} but the depth image is "
                f"{depth.shape[1]}x{depth.shape[0]}: the labels must be aligned to the depth "
                "image (same size)"
            )
        try:
            K = camera_info_to_K(info)
            check_camera_info_size(info, depth.shape[1], depth.shape[0])
        except AdapterError as err:
            raise AdapterError(f"camera info: {err}") from None
        return depth, depth_scale, labels, K

    def _process(self, frame: SyncedFrame, arrival_s: float) -> None:
        header = frame.depth.msg.header
        try:
            depth, depth_scale, labels, K = self._convert(frame)
            result = self.estimator.estimate_frame(depth, labels, K, depth_scale=depth_scale)
        except AdapterError as err:
            self.stats.record_failed()
            self.warn("bad_message", str(err))
            return
        except EstimatorInputError as err:
            self.stats.record_failed()
            self.warn("bad_frame", str(err))
            return
        for skipped in result.skipped:
            self.warn(
                "object_skipped: " + _reason_kind(skipped.reason),
                f"object {skipped.instance_label} (category id {skipped.category_id}) "
                f"skipped: {skipped.reason}",
            )
        poses = sorted(result.poses, key=lambda p: p.instance_label)
        pose_msgs = object_poses_to_poses(poses)
        self._pub_poses.publish(PoseArray(header=header, poses=pose_msgs))
        self._pub_markers.publish(
            object_poses_to_marker_array(poses, header, pose_msgs=pose_msgs))
        for pose_msg in pose_msgs:
            self._pub_pose.publish(PoseStamped(header=header, pose=pose_msg))
        if self.params.publish_overlay or self._pub_overlay.get_subscription_count() > 0:
            self._pub_overlay.publish(overlay_image_msg(depth, poses, K, header, depth_scale))
        now_s = time.monotonic()
        stamp_age_s = (self.get_clock().now().nanoseconds - frame.depth.stamp_ns) * 1e-9
        self.stats.record_processed(
            now_s - arrival_s, len(poses), len(result.skipped), stamp_age_s, now_s,
            estimator_ms=result.timings_ms.get("total"))

    def _publish_diagnostics(self) -> None:
        snap = self.stats.snapshot()
        with self._sync_lock:
            unmatched = self._sync.unmatched
        msg = snapshot_to_diagnostics(
            snap, self.get_clock().now().to_msg(), self.get_fully_qualified_name(),
            f"{self.estimator.device}/{self.estimator.precision}",
            extra_values={"messages_unmatched": str(unmatched)})
        self._pub_diagnostics.publish(msg)

    # -- shutdown --------------------------------------------------------------------------

    def stop_worker(self, timeout_s: float = 10.0) -> None:
        """Stop the worker thread (waits for the frame in progress, up to ``timeout_s``)."""
        self._stop.set()
        self._mailbox.close()
        if self._worker.is_alive() and threading.current_thread() is not self._worker:
            self._worker.join(timeout_s)

    def destroy_node(self) -> None:
        """Stop the worker, then destroy the node's interfaces."""
        self.stop_worker()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Console script ``gpv-pose-node``: run the node until Ctrl-C / SIGTERM.

    Returns 0 after a clean shutdown, 1 when the node could not start (bad parameter or model).
    """
    rclpy.init(args=args)
    node: GpvPoseNode | None = None
    code = 0
    try:
        node = GpvPoseNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ParameterError, ParameterException, CheckpointError, EstimatorInputError) as err:
        get_logger(NODE_NAME).fatal(f"cannot start: {type(err).__name__}: {err}")
        code = 1
    except Exception:
        # SIGINT/SIGTERM shut the context down from the signal handler; if that lands while the
        # executor builds its wait set, spin raises RCLError ("context is not valid") instead
        # of ExternalShutdownException. With the context shut down that is a clean stop.
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    import sys

    sys.exit(main())
