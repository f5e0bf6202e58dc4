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
  ``~/detections`` (``vision_msgs/Detection3DArray``, :mod:`msg_adapters.detections`; empty when
  a frame has no objects), ``~/markers`` (``visualization_msgs/MarkerArray``, convention in
  :mod:`msg_adapters.markers`), ``~/overlay`` (``sensor_msgs/Image`` bgr8; only when
  ``publish_overlay`` is true or it has subscribers), ``/tf`` (``tf2_msgs/TFMessage``: one frame
  per object, :mod:`msg_adapters.transforms`; ``publish_tf``, ``tf_prefix``) and
  ``/diagnostics`` (``diagnostic_msgs/DiagnosticArray``, see
  :mod:`gpv_pose_ros.node.diagnostics`). Every output carries the depth image's header (stamp and
  frame_id; poses are in that camera optical frame). Without the ``vision_msgs`` / ``tf2_msgs``
  Python packages the node runs without ``~/detections`` / ``/tf`` and says so once at start.

Threading: the subscription callbacks only synchronise (:mod:`gpv_pose_ros.node.sync`) and put the
newest complete frame into a one-slot mailbox; a worker thread (``workers`` of them, default 1,
each with its share of torch's threads; :mod:`gpv_pose_ros.node.workers`) takes frames from it,
converts, runs the estimator (one, shared) and publishes. A frame that arrives while every
worker is busy replaces the waiting one (counted as dropped), so nothing queues without bound;
with several workers a result older than one already published (a later frame finished first)
is dropped too, so every output moves forward in time.

Large images: with Fast DDS's default transports a 640x480 16-bit image does not fit the
shared-memory segment and is fragmented over UDP, where fragments get lost (frames lost with best
effort, 3 s stalls with reliable). Run every process of the pipeline with
``FASTRTPS_DEFAULT_PROFILES_FILE=config/fastdds_large_data.xml`` (the launch file does). When
camera info keeps arriving but the images do not, or at a fraction of its rate, the node warns
and says so in ``/diagnostics`` (:mod:`gpv_pose_ros.node.input_monitor`).

Bad input never stops the node: every problem (wrong encoding, size mismatch, bad camera info,
missing camera info, duplicate / out-of-order stamps, objects skipped by the estimator) gives a
warning rate-limited per kind (``warning_throttle_s``) and a ``/diagnostics`` entry. Stamps that
jump back by more than 2 s (a bag played again, ``--loop``, a simulator reset) are not out of
order: the node says so once and starts over from them.

The model is loaded and one warm-up forward run (kernels built) before the subscriptions are
created and the node logs ready, so a client that sees them matched is talking to a ready node
and the first frame is as fast as the others. ``GpvPoseLifecycleNode`` (``--lifecycle``) is the
same node managed through the ROS 2 lifecycle: configure loads the model and warms up, activate
creates the publishers and subscriptions, deactivate removes them, cleanup frees the model.
"""

from __future__ import annotations

import re
import threading
import time
import traceback
from typing import TYPE_CHECKING, Any

import rclpy
import torch
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray, PoseStamped
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.logging import get_logger
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image
from visualization_msgs.msg import MarkerArray

from gpv_pose_core.estimator import EstimatorInputError, PoseEstimator
from gpv_pose_core.model.checkpoints import (
    CheckpointError,
    packaged_model_path,
    packaged_name,
)
from gpv_pose_core.model.network import HEAD_WIDTH
from gpv_pose_ros.node.diagnostics import NodeStats, WarningThrottle, snapshot_to_diagnostics
from gpv_pose_ros.node.input_monitor import InputMonitor
from gpv_pose_ros.node.params import NodeParams, ParameterError, declare_node_parameters
from gpv_pose_ros.node.sync import FrameSynchronizer, LatestMailbox, SyncedFrame, SyncProblem
from gpv_pose_ros.node.usage import UsageError, parse_node_args, usage_error_text, usage_text
from gpv_pose_ros.node.workers import OrderedGate, WorkerPlan, plan_workers
from msg_adapters import (
    AdapterError,
    camera_info_to_K,
    check_camera_info_size,
    depth_image_to_array,
    depth_scale_of,
    label_image_to_array,
    object_poses_to_marker_array,
    object_poses_to_poses,
    object_poses_to_transforms,
    overlay_image_msg,
)

__all__ = ["GpvPoseLifecycleNode", "GpvPoseNode", "main", "NODE_NAME"]

NODE_NAME = "gpv_pose"
_OUTPUT_QOS_DEPTH = 10
#: Seconds between the lifecycle shutdown transition's answer and the process exit.
_EXIT_AFTER_FINALIZE_S = 2.0
#: /tf as tf2_ros' TransformBroadcaster publishes it.
_TF_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                     reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
_MISSING_MESSAGES_HINT = (
    "build them with `make setup` (scripts/build_interfaces.sh), or on a full ROS install "
    "`apt install ros-jazzy-vision-msgs ros-jazzy-tf2-msgs`"
)


def _optional_outputs() -> tuple[Any, Any, Any, list[str]]:
    """(Detection3DArray or None, TFMessage or None, the detection adapter or None, what is
    missing) — ``vision_msgs`` / ``tf2_msgs`` may not be installed."""
    missing = []
    detection_type = tf_type = to_detections = None
    try:
        from vision_msgs.msg import Detection3DArray

        from msg_adapters.detections import object_poses_to_detection_array

        detection_type, to_detections = Detection3DArray, object_poses_to_detection_array
    except ImportError:
        missing.append("~/detections (vision_msgs/Detection3DArray: vision_msgs not installed)")
    try:
        from tf2_msgs.msg import TFMessage

        tf_type = TFMessage
    except ImportError:
        missing.append("/tf (tf2_msgs/TFMessage: tf2_msgs not installed)")
    return detection_type, tf_type, to_detections, missing


def _stamp_ns(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def _reason_kind(reason: str) -> str:
    """A throttling key for a free-text reason: digits folded, first words kept."""
    return re.sub(r"\d+(\.\d+)?", "#", reason)[:48]


def _check_device(device: str) -> None:
    """Raise ParameterError unless ``device`` names a torch device that is available here."""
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


if TYPE_CHECKING:
    _NodeBase = Node  # what the mixin may call on its host (for the type checker only)
else:
    _NodeBase = object


class _PoseServing(_NodeBase):
    """The pose pipeline of both node classes: load + warm up, start / stop serving, free.

    The host class is an rclpy ``Node`` (or ``LifecycleNode``); ``_init_serving`` runs in its
    constructor (parameters are declared there, read-only), then the lifecycle steps
    ``_configure`` (model), ``_activate`` (publishers, subscriptions, worker), ``_deactivate``
    and ``_cleanup`` run in that order, each undoing the one before it.
    """

    def _init_serving(self, estimator: PoseEstimator | None) -> None:
        self.params: NodeParams = declare_node_parameters(self)
        self._category_map = self.params.category_map
        self.stats = NodeStats()
        self.inputs = InputMonitor()
        self._throttle = WarningThrottle(self.params.warning_throttle_s)
        self._given_estimator = estimator
        self.estimator: PoseEstimator | None = None
        self._sync_lock = threading.Lock()
        self._stop = threading.Event()
        self._workers: list[threading.Thread] = []
        self._torch_threads = torch.get_num_threads()  # before this node sets any
        self.worker_plan = WorkerPlan(1, 1)
        self._gate = OrderedGate()
        self._serving_publishers: list[Any] = []
        self._serving_subscriptions: list[Any] = []
        self._serving = False
        self._detection_type, self._tf_type, self._to_detections, missing = _optional_outputs()
        if not self.params.publish_tf:
            self._tf_type = None
            missing = [m for m in missing if not m.startswith("/tf")]
        if missing:
            self.get_logger().warning(
                "not publishing " + "; ".join(missing) + ": " + _MISSING_MESSAGES_HINT)

    # -- lifecycle steps -------------------------------------------------------------------

    def _configure(self) -> None:
        """Load the model (unless one was given) and run one warm-up forward."""
        self.estimator = (self._given_estimator if self._given_estimator is not None
                          else self._load_estimator())
        self.worker_plan = plan_workers(
            self.params.workers, self.params.threads_per_worker, self._torch_threads)
        if self.worker_plan.threads != torch.get_num_threads():
            torch.set_num_threads(self.worker_plan.threads)
        seconds = self.estimator.warm_up()
        self.get_logger().info(f"model loaded and warmed up ({seconds:.2f} s); "
                               f"{self.worker_plan.describe()}")

    def _activate(self) -> None:
        """Create the publishers, the worker and (last) the subscriptions."""
        if self.estimator is None:
            raise RuntimeError("activate before configure")
        self._sync = FrameSynchronizer(self.params.sync_slop_s, self.params.sync_queue_size)
        self._mailbox: LatestMailbox[tuple[SyncedFrame, float, int]] = LatestMailbox()
        self._stop.clear()
        pub = self.create_publisher
        self._pub_poses = pub(PoseArray, "~/poses", _OUTPUT_QOS_DEPTH)
        self._pub_pose = pub(PoseStamped, "~/pose", _OUTPUT_QOS_DEPTH)
        self._pub_markers = pub(MarkerArray, "~/markers", _OUTPUT_QOS_DEPTH)
        self._pub_overlay = pub(Image, "~/overlay", _OUTPUT_QOS_DEPTH)
        self._pub_diagnostics = pub(DiagnosticArray, "/diagnostics", _OUTPUT_QOS_DEPTH)
        self._pub_detections = (None if self._detection_type is None
                                else pub(self._detection_type, "~/detections", _OUTPUT_QOS_DEPTH))
        self._pub_tf = None if self._tf_type is None else pub(self._tf_type, "/tf", _TF_QOS)
        self._diagnostics_timer = self.create_timer(
            self.params.diagnostics_period_s, self._publish_diagnostics)
        self._serving_publishers = [p for p in (
            self._pub_poses, self._pub_pose, self._pub_markers, self._pub_overlay,
            self._pub_diagnostics, self._pub_detections, self._pub_tf) if p is not None]

        self._gate = OrderedGate()
        self._workers = [
            threading.Thread(target=self._work, name=f"gpv_pose_worker_{i}", daemon=True)
            for i in range(self.worker_plan.workers)
        ]
        for worker in self._workers:
            worker.start()

        qos = self._input_qos()
        info_qos = qos
        if self.params.camera_info_latched:
            info_qos = QoSProfile(
                history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                durability=DurabilityPolicy.TRANSIENT_LOCAL)
        sub = self.create_subscription
        self._sub_depth = sub(Image, "depth/image", self._on_depth, qos)
        self._sub_info = sub(CameraInfo, "depth/camera_info", self._on_camera_info, info_qos)
        self._sub_labels = sub(Image, "instances", self._on_labels, qos)
        self._serving_subscriptions = [self._sub_depth, self._sub_info, self._sub_labels]
        self._serving = True
        samples = getattr(self.estimator, "samples", 1)
        draws = f" ({samples} draws averaged)" if samples > 1 else ""
        self.get_logger().info(
            f"ready: model {self._model_description()}, {self.estimator.num_points} points per "
            f"object{draws}, device {self.estimator.device}, "
            f"precision {self.estimator.precision}, {self.estimator.refinements_text()}, "
            f"{self.worker_plan.describe()}; listening on {self._sub_depth.topic_name}, "
            f"{self._sub_info.topic_name}, {self._sub_labels.topic_name}"
        )

    def _deactivate(self) -> None:
        """Stop serving: subscriptions first, then the worker, then the publishers."""
        if not self._serving:
            return
        self._serving = False
        for subscription in self._serving_subscriptions:
            self.destroy_subscription(subscription)
        self.stop_worker()
        self.destroy_timer(self._diagnostics_timer)
        for publisher in self._serving_publishers:
            self.destroy_publisher(publisher)
        self._serving_publishers, self._serving_subscriptions = [], []

    def _cleanup(self) -> None:
        """Free the model (a later configure loads it again)."""
        self._deactivate()
        self.estimator = None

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
            samples=p.samples,
            refine_box=p.refine_box,
            refine_handle=p.refine_handle,
            refine_faces=p.refine_faces,
            refine_laptop=p.refine_laptop,
            refine_axis=p.refine_axis,
            refine_heading=p.refine_heading,
            refine_up=p.refine_up,
            handle_network=p.handle_network,
        )

    def _model_description(self) -> str:
        if self._given_estimator is not None:
            return "(estimator given by the caller)"
        name = packaged_name(self.params.checkpoint)
        text = (f"{name} (packaged, {packaged_model_path(name).name})" if name is not None
                else self.params.checkpoint)
        width = getattr(getattr(self.estimator, "network", None), "head_width", HEAD_WIDTH)
        return text if width == HEAD_WIDTH else f"{text}, pose heads pruned to {width} channels"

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
            if problem.kind == "time_jump_back":  # the message was used: outputs start over
                with self._gate.lock:
                    self._gate.start_over()
            else:
                self.stats.record_rejected()
            self.warn(problem.kind, problem.message)

    # -- callbacks (thin: synchronise and hand over) ---------------------------------------

    def _on_depth(self, msg: Image) -> None:
        self.inputs.record("depth", time.monotonic())
        with self._sync_lock:
            result = self._sync.add_depth(_stamp_ns(msg), msg.header.frame_id, msg)
        self._handle(result.frame, result.problems)

    def _on_labels(self, msg: Image) -> None:
        self.inputs.record("instances", time.monotonic())
        with self._sync_lock:
            result = self._sync.add_labels(_stamp_ns(msg), msg.header.frame_id, msg)
        self._handle(result.frame, result.problems)

    def _on_camera_info(self, msg: CameraInfo) -> None:
        self.inputs.record("camera_info", time.monotonic())
        with self._sync_lock:
            self._sync.add_camera_info(_stamp_ns(msg), msg.header.frame_id, msg)

    def _handle(self, frame: SyncedFrame | None, problems: list[SyncProblem]) -> None:
        if problems:
            self._report_sync_problems(problems)
        if frame is None:
            return
        self.stats.record_input()
        if self._mailbox.put((frame, time.monotonic(), self._gate.generation)):
            self.stats.record_dropped_stale()

    # -- the worker ------------------------------------------------------------------------

    def _work(self) -> None:
        while not self._stop.is_set():
            item = self._mailbox.get(timeout_s=0.2)
            if item is None:
                continue
            frame, arrival_s, generation = item
            try:
                self._process(frame, arrival_s, generation)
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

    def _process(self, frame: SyncedFrame, arrival_s: float, generation: int = 0) -> None:
        header = frame.depth.msg.header
        estimator = self.estimator
        if estimator is None:
            return
        try:
            depth, depth_scale, labels, K = self._convert(frame)
            result = estimator.estimate_frame(depth, labels, K, depth_scale=depth_scale)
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
        outgoing = self._output_messages(header, poses, depth, depth_scale, K)
        with self._gate.lock:  # one worker's outputs at a time, and only forward in time
            if not self._gate.admit(frame.depth.stamp_ns, generation):
                # a later frame was published first, or the input's time jumped back since
                self.stats.record_dropped_stale()
                return
            for publisher, msg in outgoing:
                publisher.publish(msg)
        now_s = time.monotonic()
        stamp_age_s = (self.get_clock().now().nanoseconds - frame.depth.stamp_ns) * 1e-9
        self.stats.record_processed(
            now_s - arrival_s, len(poses), len(result.skipped), stamp_age_s, now_s,
            estimator_ms=result.timings_ms.get("total"))

    def _output_messages(
        self, header: Any, poses: list[Any], depth: Any, depth_scale: float, K: Any
    ) -> list[tuple[Any, Any]]:
        """``(publisher, message)`` of every output of one frame, in publishing order."""
        pose_msgs = object_poses_to_poses(poses)
        out: list[tuple[Any, Any]] = [
            (self._pub_poses, PoseArray(header=header, poses=pose_msgs)),
            (self._pub_markers, object_poses_to_marker_array(poses, header, pose_msgs=pose_msgs)),
        ]
        out += [(self._pub_pose, PoseStamped(header=header, pose=m)) for m in pose_msgs]
        if self._pub_detections is not None and self._to_detections is not None:
            out.append((self._pub_detections, self._to_detections(poses, header, pose_msgs)))
        if self._pub_tf is not None and self._tf_type is not None and poses:
            try:
                transforms = object_poses_to_transforms(
                    poses, header, self.params.tf_prefix, pose_msgs)
            except AdapterError as err:
                self.warn("no_tf", f"no TF frames for this frame: {err}")
            else:
                out.append((self._pub_tf, self._tf_type(transforms=transforms)))
        if self.params.publish_overlay or self._pub_overlay.get_subscription_count() > 0:
            out.append((self._pub_overlay,
                        overlay_image_msg(depth, poses, K, header, depth_scale)))
        return out

    def _publish_diagnostics(self) -> None:
        now_s = time.monotonic()
        for problem in self.inputs.problems(now_s):
            self.warn(problem.kind, problem.message)
        snap = self.stats.snapshot(now_s)
        with self._sync_lock:
            unmatched = self._sync.unmatched
        extra = {"messages_unmatched": str(unmatched), "workers": self.worker_plan.describe()}
        extra.update({f"{stream}_rate_hz": f"{hz:.2f}"
                      for stream, hz in self.inputs.rates_hz(now_s).items()})
        estimator = self.estimator
        hardware = "none" if estimator is None else f"{estimator.device}/{estimator.precision}"
        msg = snapshot_to_diagnostics(
            snap, self.get_clock().now().to_msg(), self.get_fully_qualified_name(), hardware,
            extra_values=extra)
        self._pub_diagnostics.publish(msg)

    # -- shutdown --------------------------------------------------------------------------

    def stop_worker(self, timeout_s: float = 10.0) -> None:
        """Stop the worker threads (waits for the frames in progress, up to ``timeout_s``)."""
        self._stop.set()
        if not self._workers:
            return
        self._mailbox.close()
        deadline = time.monotonic() + timeout_s
        for worker in self._workers:
            if worker.is_alive() and threading.current_thread() is not worker:
                worker.join(max(0.0, deadline - time.monotonic()))
        self._workers = []


class GpvPoseNode(_PoseServing, Node):
    """The pose estimation node (module docstring: topics, threading, warnings): loads and
    warms up the model, then serves, all in the constructor.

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
        self._init_serving(estimator)
        self._configure()
        self._activate()

    def destroy_node(self) -> None:
        """Stop the worker, then destroy the node's interfaces."""
        self.stop_worker()
        super().destroy_node()


class GpvPoseLifecycleNode(_PoseServing, LifecycleNode):
    """The same node, managed: ``configure`` loads the model and warms up, ``activate`` creates
    the publishers and subscriptions, ``deactivate`` removes them, ``cleanup`` frees the model,
    ``shutdown`` (from any state) does what is left and ends the process (``gpv-pose-node
    --lifecycle`` exits 0). Drive it through the standard lifecycle services
    (``~/change_state``, ``~/get_state``, ...). Arguments as :class:`GpvPoseNode`.
    """

    def __init__(
        self, estimator: PoseEstimator | None = None, node_name: str = NODE_NAME, **kwargs: Any
    ) -> None:
        super().__init__(node_name, **kwargs)
        self._init_serving(estimator)
        self.get_logger().info("unconfigured: waiting for the configure transition")

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self._configure()
        except (ParameterError, CheckpointError, EstimatorInputError) as err:
            self.get_logger().error(f"configure failed: {type(err).__name__}: {err}")
            return TransitionCallbackReturn.FAILURE
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._activate()
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._deactivate()
        self.get_logger().info("inactive: not serving")
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._cleanup()
        self.get_logger().info("unconfigured: model freed")
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._cleanup()
        self.get_logger().info("finalized: exiting")
        # A finalized node has nothing left to do: end the process once the transition's
        # answer is out (shutting the context down inside this callback would drop it).
        timer = threading.Timer(_EXIT_AFTER_FINALIZE_S, self.context.try_shutdown)
        timer.daemon = True
        timer.start()
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._cleanup()
        return TransitionCallbackReturn.SUCCESS

    def destroy_node(self) -> None:
        """Stop the worker, then destroy the node's interfaces."""
        self.stop_worker()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Console script ``gpv-pose-node``: run the node until Ctrl-C / SIGTERM.

    ``--help`` prints the usage (topics, parameters) and returns 0; an unknown flag outside
    ``--ros-args`` prints the usage and returns 2. Returns 0 after a clean shutdown, 1 when the
    node could not start (bad parameter or model).
    """
    import sys

    argv = list(sys.argv if args is None else args)
    try:
        options = parse_node_args(argv[1:])
    except UsageError as err:
        print(usage_error_text(str(err)), file=sys.stderr)
        return 2
    if options.help:
        print(usage_text())
        return 0
    rclpy.init(args=argv)
    node: GpvPoseNode | GpvPoseLifecycleNode | None = None
    code = 0
    try:
        node = GpvPoseLifecycleNode() if options.lifecycle else GpvPoseNode()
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
