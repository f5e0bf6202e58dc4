"""Helpers for tests that run the real node as its own process and talk to it over DDS.

Stable API (the bag/replay/demo tests reuse it):

- ``NodeProcess(params=None, params_file=None, remaps=None, node_name="gpv_pose",
  namespace=None, log_path=None, env=None, node_args=())``: ``.start()`` runs ``python -m
  gpv_pose_ros.node.pose_node
  --ros-args ...`` (``-p name:=value`` per entry of ``params``; lists/bools written as YAML;
  ``node_command(...)`` gives the same command line), ``.stop(timeout_s=15, sig=SIGTERM)`` sends
  the signal and returns the exit code (SIGKILL after the timeout), ``.wait_exit(timeout_s)``,
  ``.log_text()`` is its stdout+stderr so far, ``.log_path``, ``.alive``; also a context
  manager (start on enter, stop on exit).
- ``RosTestClient(node_name="gpv_pose", namespace="", reliable=True, depth_topic=
  "depth/image", info_topic="depth/camera_info", instances_topic="instances")``: an rclpy node
  in the test process with its own ``Context`` and a background executor thread. It publishes
  on those three topics (relative names take ``namespace``; match the node's remappings)
  and records everything the node publishes on ``~/poses``, ``~/pose``, ``~/markers``,
  ``~/overlay``, ``/diagnostics`` and, where the message packages exist, ``~/detections`` and
  ``/tf`` (``has_detections``, ``has_tf``). Main calls:
  ``wait_for_node(timeout_s, process=None, require_camera_info=True)`` (the node's input
  subscriptions are matched, i.e. the model is loaded; raises with the node's log if the
  process died), ``frame_messages(depth, instances, K, ...) -> (depth_msg, labels_msg,
  info_msg, stamp_ns)`` (build without publishing, e.g. to corrupt one),
  ``publish_frame(depth, instances, K, stamp_ns=None, frame_id="camera",
  depth_encoding=None, labels_encoding=None) -> stamp_ns``, ``publish_messages(depth_msg,
  labels_msg, info_msg)``, ``request(..., timeout_s) -> FrameOutputs`` (publish one frame and
  wait for the node's PoseArray and MarkerArray with that stamp), ``wait_for_outputs(stamp_ns,
  timeout_s)``, ``wait_for_diagnostics(predicate, timeout_s, fresh=False)``, ``close()``;
  ``get_parameters(names)`` / ``set_parameters({name: value})`` use the node's
  parameter services; ``diagnostic_values(msg)`` gives the
  node's diagnostics as ``{key: value}``.
  The client's QoS is reliable by default: start the node with ``qos_reliability:=reliable``
  (``RELIABLE_PARAMS``) so that no test frame is lost; ``reliable=False`` uses best effort.
- ``next_stamp_ns()``: strictly increasing wall-clock stamps (the node rejects repeats).
- ``make_known_checkpoint(path, ...)``: a real checkpoint (``save_checkpoint``) of a ``GPVNet``
  whose heads' last layers have zero weights and chosen biases, so its outputs are known:
  rotation axes ``rot_y``/``rot_x``, confidences, translation = point mean + offset,
  size = category mean size + residual.
- ``make_flat_scene(objects: list[FlatObject(label, box_px, depth_m)], K, shape)``: depth
  (uint16 mm) and panoptic labels (uint16) of fronto-parallel rectangles at given depths, and
  each object's expected back-projected point mean ``{label: (3,) metres}``.

Importing this module sets ``FASTRTPS_DEFAULT_PROFILES_FILE`` to ``config/fastdds_large_data.xml``
(unless already set) for this process and the nodes it starts: see ``use_large_data_profile``.
Import it from a test with ``sys.path.insert(0, str(Path(__file__).parent))`` then
``import ros_helpers`` (pytest runs with ``--import-mode=importlib``).

Everything takes generous timeouts: node start-up (imports, model load, DDS discovery) takes
a few seconds on the 2-core machine.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[2]
RELIABLE_PARAMS: dict[str, Any] = {"qos_reliability": "reliable"}
LARGE_DATA_PROFILE = REPO_ROOT / "config" / "fastdds_large_data.xml"


def use_large_data_profile() -> None:
    """Make this process and the nodes it starts use ``config/fastdds_large_data.xml``.

    Fast DDS reads the profile when the process creates its first participant, so this runs at
    import (before any test creates a Context). Without it, 600 KB images are fragmented over
    UDP and lost (see the profile's comment). A profile the user set is kept.
    """
    if LARGE_DATA_PROFILE.is_file():
        os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(LARGE_DATA_PROFILE))


use_large_data_profile()

_last_stamp_ns = 0
_stamp_lock = threading.Lock()


def next_stamp_ns() -> int:
    """A wall-clock stamp in nanoseconds, strictly greater than every earlier one."""
    global _last_stamp_ns
    with _stamp_lock:
        _last_stamp_ns = max(time.time_ns(), _last_stamp_ns + 1_000_000)
        return _last_stamp_ns


def _param_text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(f'"{v}"' if isinstance(v, str) else str(v) for v in value) + "]"
    if value == "":
        return "''"  # rcl parses override values as YAML; `name:=` alone is a parse error
    return str(value)


def node_command(
    params: Mapping[str, Any] | None = None,
    params_file: str | os.PathLike[str] | None = None,
    remaps: Mapping[str, str] | None = None,
    node_name: str = "gpv_pose",
    namespace: str | None = None,
    node_args: Sequence[str] = (),
) -> list[str]:
    """The command line that runs the node with these ROS arguments (``node_args``, e.g.
    ``["--lifecycle"]``, go before ``--ros-args``)."""
    cmd = [sys.executable, "-m", "gpv_pose_ros.node.pose_node", *node_args, "--ros-args"]
    cmd += ["-r", f"__node:={node_name}"]
    if namespace:
        cmd += ["-r", f"__ns:=/{namespace.lstrip('/')}"]
    for src, dst in (remaps or {}).items():
        cmd += ["-r", f"{src}:={dst}"]
    if params_file is not None:
        cmd += ["--params-file", str(params_file)]
    for name, value in (params or {}).items():
        cmd += ["-p", f"{name}:={_param_text(value)}"]
    return cmd


class NodeProcess:
    """The node as a separate process (see the module docstring)."""

    def __init__(
        self,
        params: Mapping[str, Any] | None = None,
        params_file: str | os.PathLike[str] | None = None,
        remaps: Mapping[str, str] | None = None,
        node_name: str = "gpv_pose",
        namespace: str | None = None,
        log_path: str | os.PathLike[str] | None = None,
        env: Mapping[str, str] | None = None,
        node_args: Sequence[str] = (),
    ) -> None:
        self.command = node_command(params, params_file, remaps, node_name, namespace, node_args)
        self.node_name = node_name
        self.namespace = namespace or ""
        self._log_path = Path(log_path) if log_path else None
        self._env = dict(os.environ if env is None else env)
        self._env.setdefault("PYTHONPATH", str(REPO_ROOT))
        if str(REPO_ROOT) not in self._env["PYTHONPATH"].split(os.pathsep):
            self._env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + self._env["PYTHONPATH"]
        self._env["PYTHONUNBUFFERED"] = "1"
        self._env.setdefault("RCUTILS_LOGGING_BUFFERED_STREAM", "0")
        self.process: subprocess.Popen[bytes] | None = None
        self._log_file: Any = None

    def start(self) -> NodeProcess:
        """Start the process (returns at once; use ``RosTestClient.wait_for_node``)."""
        if self._log_path is None:
            fd, name = tempfile.mkstemp(prefix="gpv_pose_node_", suffix=".log")
            os.close(fd)
            self._log_path = Path(name)
        self._log_file = open(self._log_path, "wb")  # noqa: SIM115 - closed in stop()
        self.process = subprocess.Popen(
            self.command, stdout=self._log_file, stderr=subprocess.STDOUT, env=self._env,
            cwd=REPO_ROOT)
        return self

    @property
    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    @property
    def log_path(self) -> Path | None:
        return self._log_path

    def log_text(self) -> str:
        """Everything the node printed so far."""
        if self._log_path is None or not self._log_path.exists():
            return ""
        return self._log_path.read_text(errors="replace")

    def wait_exit(self, timeout_s: float) -> int | None:
        """Wait for the process to end by itself; its exit code, or None on timeout."""
        if self.process is None:
            return None
        try:
            return self.process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, timeout_s: float = 15.0, sig: int = signal.SIGTERM) -> int | None:
        """Send ``sig`` (SIGTERM; SIGINT = Ctrl-C), wait up to ``timeout_s``, then SIGKILL.

        Returns the exit code.
        """
        if self.process is None:
            return None
        if self.process.poll() is None:
            self.process.send_signal(sig)
            try:
                self.process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(5.0)
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None
        return self.process.returncode

    def __enter__(self) -> NodeProcess:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()


@dataclass
class FrameOutputs:
    """What the node published for one input stamp."""

    stamp_ns: int
    poses: Any = None  # geometry_msgs/PoseArray
    markers: Any = None  # visualization_msgs/MarkerArray
    pose_stamped: list[Any] = field(default_factory=list)  # geometry_msgs/PoseStamped
    overlay: Any = None  # sensor_msgs/Image
    detections: Any = None  # vision_msgs/Detection3DArray (when vision_msgs is installed)
    transforms: list[Any] = field(default_factory=list)  # TransformStamped received on /tf


def _msg_stamp_ns(msg: Any) -> int:
    return stamp_of(msg.header)


def stamp_of(header: Any) -> int:
    """A header's stamp in nanoseconds."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


class RosTestClient:
    """Publishes camera data to the node and records its outputs (see the module docstring)."""

    def __init__(
        self,
        node_name: str = "gpv_pose",
        namespace: str = "",
        reliable: bool = True,
        client_name: str = "gpv_pose_test_client",
        depth_topic: str = "depth/image",
        info_topic: str = "depth/camera_info",
        instances_topic: str = "instances",
    ) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseArray, PoseStamped
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, Image
        from visualization_msgs.msg import MarkerArray

        self.context = Context()
        rclpy.init(context=self.context, args=[])
        self.node = Node(client_name, namespace=namespace or None, context=self.context)
        reliability = ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=reliability)
        self.pub_depth = self.node.create_publisher(Image, depth_topic, qos)
        self.pub_info = self.node.create_publisher(CameraInfo, info_topic, qos)
        self.pub_labels = self.node.create_publisher(Image, instances_topic, qos)
        prefix = "/".join(p for p in (namespace.strip("/"), node_name) if p)
        self.output_prefix = "/" + prefix
        self._lock = threading.Condition()
        self.outputs: dict[int, FrameOutputs] = {}
        self.poses_stamps: list[int] = []  # stamps of ~/poses in the order they arrived
        self.diagnostics: list[Any] = []
        out_qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=50, reliability=ReliabilityPolicy.RELIABLE)
        self.node.create_subscription(
            PoseArray, f"{self.output_prefix}/poses", self._on("poses"), out_qos)
        self.node.create_subscription(
            MarkerArray, f"{self.output_prefix}/markers", self._on_markers, out_qos)
        self.node.create_subscription(
            PoseStamped, f"{self.output_prefix}/pose", self._on("pose_stamped"), out_qos)
        self.node.create_subscription(
            DiagnosticArray, "/diagnostics", self._on_diagnostics, out_qos)
        self.has_detections = self.has_tf = False
        try:
            from vision_msgs.msg import Detection3DArray

            self.node.create_subscription(
                Detection3DArray, f"{self.output_prefix}/detections", self._on("detections"),
                out_qos)
            self.has_detections = True
        except ImportError:
            pass
        try:
            from tf2_msgs.msg import TFMessage

            tf_qos = QoSProfile(
                history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)
            self.node.create_subscription(TFMessage, "/tf", self._on_tf, tf_qos)
            self.has_tf = True
        except ImportError:
            pass
        self._overlay_sub = None
        self._image_type = Image
        self._out_qos = out_qos
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:  # context shut down in close()
            pass

    def subscribe_overlay(self) -> None:
        """Also record ``~/overlay`` (the node renders it only while someone subscribes)."""
        if self._overlay_sub is None:
            self._overlay_sub = self.node.create_subscription(
                self._image_type, f"{self.output_prefix}/overlay", self._on("overlay"),
                self._out_qos)

    def _entry(self, stamp_ns: int) -> FrameOutputs:
        entry = self.outputs.get(stamp_ns)
        if entry is None:
            entry = self.outputs[stamp_ns] = FrameOutputs(stamp_ns)
        return entry

    def _on(self, attribute: str) -> Callable[[Any], None]:
        def callback(msg: Any) -> None:
            with self._lock:
                entry = self._entry(_msg_stamp_ns(msg))
                if attribute == "pose_stamped":
                    entry.pose_stamped.append(msg)
                else:
                    if attribute == "poses":
                        self.poses_stamps.append(entry.stamp_ns)
                    setattr(entry, attribute, msg)
                self._lock.notify_all()

        return callback

    def _on_markers(self, msg: Any) -> None:
        if not msg.markers:
            return
        with self._lock:
            self._entry(_msg_stamp_ns(msg.markers[0])).markers = msg
            self._lock.notify_all()

    def _on_tf(self, msg: Any) -> None:
        with self._lock:
            for transform in msg.transforms:
                self._entry(_msg_stamp_ns(transform)).transforms.append(transform)
            self._lock.notify_all()

    def _on_diagnostics(self, msg: Any) -> None:
        with self._lock:
            self.diagnostics.append(msg)
            self._lock.notify_all()

    def wait_for_node(
        self, timeout_s: float = 60.0, process: NodeProcess | None = None,
        require_camera_info: bool = True,
    ) -> None:
        """Wait until the node's input subscriptions and our output subscriptions are matched.

        ``require_camera_info=False`` skips the camera-info match (for a node that subscribes
        it transient local, which our volatile camera-info publisher cannot match).

        Raises:
            RuntimeError: the node process died, or the timeout passed (the log is included).
        """
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if process is not None and not process.alive:
                raise RuntimeError(f"node exited early; its log:\n{process.log_text()}")
            if (
                self.pub_depth.get_subscription_count() >= 1
                and self.pub_labels.get_subscription_count() >= 1
                and (not require_camera_info or self.pub_info.get_subscription_count() >= 1)
                and self.node.count_publishers(f"{self.output_prefix}/poses") >= 1
                and self.node.count_publishers(f"{self.output_prefix}/markers") >= 1
            ):
                time.sleep(0.5)  # let the output subscriptions finish matching too
                return
            time.sleep(0.1)
        log = process.log_text() if process is not None else "(no process given)"
        raise RuntimeError(f"node not ready after {timeout_s} s; its log:\n{log}")

    def publish_messages(self, depth_msg: Any, labels_msg: Any, info_msg: Any = None) -> None:
        """Publish ready-made messages: camera info first, then labels, then depth."""
        if info_msg is not None:
            self.pub_info.publish(info_msg)
        if labels_msg is not None:
            self.pub_labels.publish(labels_msg)
        if depth_msg is not None:
            self.pub_depth.publish(depth_msg)

    def frame_messages(
        self,
        depth: np.ndarray,
        instances: np.ndarray,
        K: np.ndarray,
        stamp_ns: int | None = None,
        frame_id: str = "camera",
        depth_encoding: str | None = None,
        labels_encoding: str | None = None,
    ) -> tuple[Any, Any, Any, int]:
        """Build (depth, labels, camera info) messages with one header; returns them + stamp."""
        from builtin_interfaces.msg import Time
        from std_msgs.msg import Header

        from msg_adapters import make_camera_info, numpy_to_image

        stamp_ns = next_stamp_ns() if stamp_ns is None else int(stamp_ns)
        header = Header(frame_id=frame_id)
        header.stamp = Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
        if depth_encoding is None:
            depth_encoding = "32FC1" if depth.dtype == np.float32 else "16UC1"
        if labels_encoding is None:
            labels_encoding = "8UC1" if instances.dtype == np.uint8 else "16UC1"
        depth_msg = numpy_to_image(depth, depth_encoding, header=header)
        labels_msg = numpy_to_image(instances, labels_encoding, header=header)
        info_msg = make_camera_info(K, depth.shape[1], depth.shape[0], header=header)
        return depth_msg, labels_msg, info_msg, stamp_ns

    def publish_frame(self, depth: np.ndarray, instances: np.ndarray, K: np.ndarray,
                      **kwargs: Any) -> int:
        """Publish one frame (arrays converted with msg_adapters); returns its stamp (ns)."""
        depth_msg, labels_msg, info_msg, stamp_ns = self.frame_messages(
            depth, instances, K, **kwargs)
        self.publish_messages(depth_msg, labels_msg, info_msg)
        return stamp_ns

    def wait_for_outputs(
        self, stamp_ns: int, timeout_s: float = 30.0, need_pose_count: int | None = None,
        need_detections: bool = False, need_transforms: int = 0,
    ) -> FrameOutputs | None:
        """Wait until the PoseArray and MarkerArray of ``stamp_ns`` arrived (and, if given,
        ``need_pose_count`` PoseStamped, the Detection3DArray, ``need_transforms`` TF frames);
        None on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while True:
                entry = self.outputs.get(stamp_ns)
                if (
                    entry is not None and entry.poses is not None and entry.markers is not None
                    and (need_pose_count is None or len(entry.pose_stamped) >= need_pose_count)
                    and (not need_detections or entry.detections is not None)
                    and len(entry.transforms) >= need_transforms
                ):
                    return entry
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._lock.wait(min(left, 0.1))

    def request(self, depth: np.ndarray, instances: np.ndarray, K: np.ndarray,
                timeout_s: float = 30.0, **kwargs: Any) -> FrameOutputs | None:
        """Publish one frame and wait for the node's outputs with its stamp (None on timeout)."""
        stamp_ns = self.publish_frame(depth, instances, K, **kwargs)
        return self.wait_for_outputs(stamp_ns, timeout_s)

    def wait_for_diagnostics(
        self, predicate: Callable[[Any], bool], timeout_s: float = 10.0, fresh: bool = False
    ) -> Any | None:
        """The first DiagnosticArray that satisfies ``predicate``, among those already received
        (unless ``fresh``: only those that arrive after this call); None on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            seen = len(self.diagnostics) if fresh else 0
            while True:
                for msg in self.diagnostics[seen:]:
                    if predicate(msg):
                        return msg
                seen = len(self.diagnostics)
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._lock.wait(min(left, 0.1))

    def get_parameters(self, names: Sequence[str], timeout_s: float = 10.0) -> dict[str, Any]:
        """Read the node's parameters through its ``get_parameters`` service.

        Returns ``{name: python value}`` (None for a parameter that is not set).

        Raises:
            RuntimeError: the service did not answer within ``timeout_s``.
        """
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import parameter_value_to_python

        client = self.node.create_client(GetParameters, f"{self.output_prefix}/get_parameters")
        try:
            if not client.wait_for_service(timeout_sec=timeout_s):
                raise RuntimeError(f"{self.output_prefix}/get_parameters is not available")
            future = client.call_async(GetParameters.Request(names=list(names)))
            deadline = time.monotonic() + timeout_s
            while not future.done() and time.monotonic() < deadline:
                time.sleep(0.02)
            if not future.done():
                raise RuntimeError(f"{self.output_prefix}/get_parameters did not answer")
            values = future.result().values
            return {n: parameter_value_to_python(v) for n, v in zip(names, values, strict=True)}
        finally:
            self.node.destroy_client(client)

    def set_parameters(self, values: Mapping[str, Any], timeout_s: float = 10.0) -> list[Any]:
        """Try to set the node's parameters through its ``set_parameters`` service.

        Returns the ``rcl_interfaces/SetParametersResult`` of each (``successful``, ``reason``).

        Raises:
            RuntimeError: the service did not answer within ``timeout_s``.
        """
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        client = self.node.create_client(SetParameters, f"{self.output_prefix}/set_parameters")
        try:
            if not client.wait_for_service(timeout_sec=timeout_s):
                raise RuntimeError(f"{self.output_prefix}/set_parameters is not available")
            request = SetParameters.Request(
                parameters=[Parameter(n, value=v).to_parameter_msg() for n, v in values.items()])
            future = client.call_async(request)
            deadline = time.monotonic() + timeout_s
            while not future.done() and time.monotonic() < deadline:
                time.sleep(0.02)
            if not future.done():
                raise RuntimeError(f"{self.output_prefix}/set_parameters did not answer")
            return list(future.result().results)
        finally:
            self.node.destroy_client(client)

    def close(self) -> None:
        """Shut the client's context down and join its thread."""
        import rclpy

        self.executor.shutdown(timeout_sec=2.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        self._thread.join(5.0)


def diagnostic_values(msg: Any) -> dict[str, str]:
    """``{key: value}`` of the node's status in a DiagnosticArray ({} if not ours)."""
    for status in msg.status:
        if "pose estimation" in status.name:
            return {kv.key: kv.value for kv in status.values}
    return {}


# -- known-output checkpoints and analytic scenes -------------------------------------------


def _logit(p: float) -> float:
    return float(np.log(p / (1.0 - p)))


def make_known_checkpoint(
    path: str | os.PathLike[str],
    rot_y: Sequence[float] = (0.0, -1.0, 0.0),
    rot_x: Sequence[float] = (1.0, 0.0, 0.0),
    conf_y: float = 0.9,
    conf_x: float = 0.8,
    translation_offset_m: Sequence[float] = (0.0, 0.0, 0.0),
    size_residual_m: Sequence[float] = (0.0, 0.0, 0.0),
    seed: int = 0,
) -> Path:
    """Save a GPVNet whose pose outputs are known whatever the points.

    The last layers of ``rot_green``, ``rot_red`` and ``ts`` get zero weights, so their outputs
    are their biases: ``[logit(conf_y), *rot_y]``, ``[logit(conf_x), *rot_x]`` and
    ``[*translation_offset_m, *size_residual_m]``. The network then predicts rotation axes
    ``rot_y`` (R[:, 1]) and ``rot_x`` (R[:, 0]) (pass orthonormal ones for an exact rotation
    ``[rot_x, rot_y, rot_x x rot_y]``), translation = mean of the input points + offset, size =
    category mean size + residual (metres).
    """
    import torch

    from gpv_pose_core.model.checkpoints import save_checkpoint
    from gpv_pose_core.model.network import GPVNet

    torch.manual_seed(seed)
    net = GPVNet().eval()
    heads = {
        "rot_green": [_logit(conf_y), *rot_y],
        "rot_red": [_logit(conf_x), *rot_x],
        "ts": [*translation_offset_m, *size_residual_m],
    }
    with torch.no_grad():
        for name, bias in heads.items():
            conv = getattr(net.posenet, name).conv4
            conv.weight.zero_()
            conv.bias.copy_(torch.tensor(bias, dtype=conv.bias.dtype))
    return save_checkpoint(path, net, metadata={"purpose": "test: known outputs"})


@dataclass(frozen=True)
class FlatObject:
    """A fronto-parallel rectangle: label, pixel box ``(u0, v0, u1, v1)`` (end exclusive) and
    depth in metres."""

    label: int
    box_px: tuple[int, int, int, int]
    depth_m: float


def make_flat_scene(
    objects: Sequence[FlatObject],
    K: np.ndarray,
    shape: tuple[int, int] = (480, 640),
    background_depth_m: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, dict[int, np.ndarray]]:
    """Depth ``(H, W)`` uint16 mm, labels ``(H, W)`` uint16 and each label's expected point mean.

    The point mean is computed from the pinhole formula over the box's pixels (x = (u - cx) z /
    fx, y = (v - cy) z / fy), independently of the package's back-projection. Later objects
    are drawn over earlier ones; the mean uses the pixels that stay visible.
    """
    h, w = shape
    depth_mm = np.full((h, w), int(round(background_depth_m * 1000)), np.uint16)
    labels = np.zeros((h, w), np.uint16)
    for obj in objects:
        u0, v0, u1, v1 = obj.box_px
        depth_mm[v0:v1, u0:u1] = int(round(obj.depth_m * 1000))
        labels[v0:v1, u0:u1] = obj.label
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    means = {}
    for obj in objects:
        v, u = np.nonzero(labels == obj.label)
        z = depth_mm[v, u].astype(np.float64) / 1000.0
        means[obj.label] = np.array(
            [np.mean((u - cx) * z / fx), np.mean((v - cy) * z / fy), np.mean(z)])
    return depth_mm, labels, means
