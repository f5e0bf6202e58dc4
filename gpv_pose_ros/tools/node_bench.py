"""``gpv-pose bench --node``: the ROS node end to end over DDS, and the node as a process.

The benchmark starts the node as its own process (:class:`NodeProcess`), publishes 640x480
synthetic frames (depth 16UC1 mm, camera info, panoptic labels; ``--node-objects`` objects) at
``--node-rate`` Hz for ``--node-duration`` seconds after a warm-up, and measures:

- sustained output rate: ``~/poses`` messages received per second of the measured window;
- latency: receipt time of ``~/poses`` minus the input header stamp (the wall clock at
  publishing), p50 / p95 / max in milliseconds;
- dropped frames: sent minus answered, and the node's own ``frames_dropped_stale`` counter from
  ``/diagnostics`` (stale frames are dropped by the node, never queued);
- memory: the node process's resident set size (``VmRSS`` of ``/proc/PID/status``) sampled once
  a second; growth = mean of the last minute minus mean of the first minute (a third of the
  run each for runs shorter than three minutes).

The frames are a few pre-rendered scenes cycled with fresh stamps; each message is serialized
once and only its header stamp bytes are rewritten, so the publisher costs almost no CPU.

``add_arguments`` adds only ``--node``-prefixed options to ``gpv-pose bench``'s parser; the
core bench calls :func:`run` when ``args.node`` is set.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gpv_pose_core.evaluation.refinement_flags import refinement_options

#: The package root (so the node process imports this checkout, also when not pip-installed).
_PACKAGE_ROOT = Path(__file__).resolve().parents[2]


_PROFILE_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"
_SHIPPED_PROFILE = "fastdds_large_data.xml"


def large_message_dds_env(env: Mapping[str, str] | None = None) -> dict[str, str]:
    """``env`` (default ``os.environ``) plus a Fast DDS profile for large images.

    Sets ``FASTRTPS_DEFAULT_PROFILES_FILE`` to the package's ``config/fastdds_large_data.xml``
    (16 MiB shared-memory segments: with Fast DDS's default 512 KiB segments a 640x480 16-bit
    image falls back to fragmented UDP, where best-effort readers lose every image here) --
    unless the user already chose a profile or another RMW.

    Raises:
        FileNotFoundError: no installed copy of the profile was found (see
            :func:`large_message_profile_path`).
    """
    out = dict(os.environ if env is None else env)
    rmw = out.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    if _PROFILE_ENV in out or "FASTDDS_DEFAULT_PROFILES_FILE" in out or "fastrtps" not in rmw:
        return out
    out[_PROFILE_ENV] = str(large_message_profile_path(out))
    return out


def profile_search_paths(env: Mapping[str, str] | None = None) -> list[Path]:
    """Where ``config/fastdds_large_data.xml`` is looked for, in order: this source checkout,
    the Python prefix's ``share/gpv_pose`` (pip installs) and every ``AMENT_PREFIX_PATH``
    prefix's ``share/gpv_pose`` (colcon installs)."""
    env = os.environ if env is None else env
    shares = [Path(sys.prefix) / "share" / "gpv_pose"]
    shares += [Path(prefix) / "share" / "gpv_pose"
               for prefix in env.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if prefix]
    return [_PACKAGE_ROOT / "config" / _SHIPPED_PROFILE] + [
        share / "config" / _SHIPPED_PROFILE for share in shares
    ]


def large_message_profile_path(env: Mapping[str, str] | None = None) -> Path:
    """The shipped Fast DDS large-image profile (first of :func:`profile_search_paths`)."""
    candidates = profile_search_paths(env)
    for shipped in candidates:
        if shipped.is_file():
            return shipped
    raise FileNotFoundError(
        f"the Fast DDS profile {_SHIPPED_PROFILE} was not found in "
        f"{', '.join(str(c) for c in candidates)}: reinstall gpv_pose, or point "
        "FASTRTPS_DEFAULT_PROFILES_FILE at a profile with large shared-memory segments"
    )


def use_large_message_dds_profile() -> None:
    """Apply :func:`large_message_dds_env` to this process (call before ``rclpy.init``).

    Without an installed profile this warns on stderr and leaves the environment as it is
    (640x480 images may then be lost between processes).
    """
    try:
        os.environ.update(large_message_dds_env())
    except FileNotFoundError as err:
        print(f"gpv-pose: warning: {err}", file=sys.stderr)


class NodeProcessError(RuntimeError):
    """The node process could not be started, or died; the message includes its last output."""


def _param_text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


class NodeProcess:
    """The ``gpv_pose`` node (``python -m gpv_pose_ros.node.pose_node``) as a child process.

    Args:
        params: ROS parameters, passed as ``-p name:=value``.
        node_name: the node's name (``-r __node:=``); its outputs are ``/<node_name>/...``.
        remaps: topic remappings ``{from: to}``.
        log_path: file receiving the node's stdout and stderr (default: a temporary file).

    Use as a context manager, or ``start()`` / ``stop()``; ``stop()`` sends SIGINT, then SIGTERM,
    then SIGKILL, each after a timeout, so the node never outlives its user.
    """

    def __init__(
        self,
        params: Mapping[str, Any] | None = None,
        node_name: str = "gpv_pose",
        remaps: Mapping[str, str] | None = None,
        log_path: str | os.PathLike[str] | None = None,
    ) -> None:
        self.node_name = node_name
        self.command = [sys.executable, "-m", "gpv_pose_ros.node.pose_node", "--ros-args",
                        "-r", f"__node:={node_name}"]
        for src, dst in (remaps or {}).items():
            self.command += ["-r", f"{src}:={dst}"]
        for name, value in (params or {}).items():
            self.command += ["-p", f"{name}:={_param_text(value)}"]
        self.log_path = Path(log_path) if log_path else None
        self.process: subprocess.Popen[bytes] | None = None
        self._log: Any = None

    def start(self) -> NodeProcess:
        """Start the process (returns at once; the node is ready when its topics appear)."""
        if self.log_path is None:
            fd, name = tempfile.mkstemp(prefix="gpv_pose_node_", suffix=".log")
            os.close(fd)
            self.log_path = Path(name)
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        env = large_message_dds_env()
        path = env.get("PYTHONPATH", "")
        env["PYTHONPATH"] = str(_PACKAGE_ROOT) + (os.pathsep + path if path else "")
        env["PYTHONUNBUFFERED"] = "1"
        self._log = open(self.log_path, "wb")  # noqa: SIM115 - closed in stop()
        try:
            self.process = subprocess.Popen(
                self.command, stdout=self._log, stderr=subprocess.STDOUT, env=env
            )
        except OSError as err:
            self._log.close()
            raise NodeProcessError(f"could not start the node: {err}") from None
        return self

    @property
    def pid(self) -> int | None:
        return None if self.process is None else self.process.pid

    def alive(self) -> bool:
        """Whether the process is running."""
        return self.process is not None and self.process.poll() is None

    def log_text(self, tail_chars: int | None = None) -> str:
        """What the node printed so far (the last ``tail_chars`` characters if given)."""
        if self.log_path is None or not self.log_path.exists():
            return ""
        text = self.log_path.read_text(errors="replace")
        return text if tail_chars is None else text[-tail_chars:]

    def rss_bytes(self) -> int | None:
        """Resident set size of the process (``VmRSS``), or None if it is gone."""
        if not self.alive():
            return None
        try:
            with open(f"/proc/{self.pid}/status", encoding="ascii") as fh:
                for line in fh:
                    if line.startswith("VmRSS:"):
                        return int(line.split()[1]) * 1024
        except (OSError, ValueError, IndexError):
            return None
        return None

    def cpu_seconds(self) -> float | None:
        """User + system CPU time of the process so far (``/proc/PID/stat``), or None."""
        if not self.alive():
            return None
        try:
            with open(f"/proc/{self.pid}/stat", encoding="ascii") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, ValueError, IndexError):
            return None

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGINT, then SIGTERM, then SIGKILL (each after ``timeout_s``); the exit code."""
        if self.process is None:
            return None
        try:
            for sig in (signal.SIGINT, signal.SIGTERM):
                if self.process.poll() is not None:
                    break
                self.process.send_signal(sig)
                try:
                    self.process.wait(timeout=timeout_s)
                except subprocess.TimeoutExpired:
                    continue
            if self.process.poll() is None:
                self.process.kill()
                self.process.wait(timeout=timeout_s)
            return self.process.returncode
        finally:
            if self._log is not None:
                self._log.close()
                self._log = None

    def __enter__(self) -> NodeProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def ensure_checkpoint(path: str | os.PathLike[str] | None, workdir: Path) -> tuple[Path, str]:
    """The checkpoint to run: ``path`` (a file or a packaged model name), else the packaged
    ``default`` model, else random weights.

    Returns:
        (file, description) where description says which one it is (for the printout).
    """
    from gpv_pose_core.model.checkpoints import (
        CheckpointError,
        default_checkpoint_path,
        packaged_name,
        resolve_checkpoint,
    )

    name = packaged_name(path)
    if name is None:
        return Path(str(path)), f"checkpoint {path}"
    try:
        packaged = resolve_checkpoint(name)
        return packaged, f"packaged model {name!r} ({packaged})"
    except CheckpointError:
        if path is not None:
            raise
        packaged = default_checkpoint_path()
    import torch

    from gpv_pose_core.model.checkpoints import save_checkpoint
    from gpv_pose_core.model.network import GPVNet

    torch.manual_seed(0)
    out = workdir / "random_weights.safetensors"
    save_checkpoint(out, GPVNet().eval(), metadata={"note": "random weights (timing only)"})
    return out, (
        f"RANDOM WEIGHTS (no packaged model at {packaged}; timing is the same as for a trained "
        "model, poses are meaningless)"
    )


def node_checkpoint_parameter(spec: str | os.PathLike[str] | None, file: Path) -> str:
    """The node's ``checkpoint`` parameter for the ``file`` that ``ensure_checkpoint`` chose
    for ``spec``: a packaged model by its name, as a user passes it (the node's start-up line
    then names the model), anything else (a file, random weights) by its path."""
    from gpv_pose_core.model.checkpoints import packaged_model_path, packaged_name

    name = packaged_name(spec) or "default"
    return name if Path(file) == packaged_model_path(name) else str(file)


# --- synthetic frames with rewritable stamps ---------------------------------------------------


@dataclass
class SerializedFrame:
    """One frame's three messages, serialized; :meth:`restamp` rewrites their header stamps."""

    depth: bytearray
    info: bytearray
    labels: bytearray
    objects: int

    def restamp(self, stamp_ns: int) -> tuple[bytes, bytes, bytes]:
        """Copies of the three payloads with header stamp ``stamp_ns`` (CDR bytes 4..12)."""
        out = []
        for raw in (self.depth, self.info, self.labels):
            order = "<" if raw[1] == 1 else ">"
            struct.pack_into(order + "iI", raw, 4, stamp_ns // 1_000_000_000,
                             stamp_ns % 1_000_000_000)
            out.append(bytes(raw))
        return out[0], out[1], out[2]


def make_frames(count: int, objects: int, seed: int = 100) -> list[SerializedFrame]:
    """``count`` distinct 640x480 synthetic frames with exactly ``objects`` visible objects."""
    from gpv_pose_core.data.synth import SceneConfig, generate_scene
    from gpv_pose_ros.bags.bag_io import message_to_cdr
    from gpv_pose_ros.bags.synth_bag import DEFAULT_FRAME_ID, scene_messages

    config = SceneConfig(split="test", objects_min=objects, objects_max=objects)
    frames: list[SerializedFrame] = []
    for s in range(seed, seed + 20 * count):
        scene = generate_scene(s, config)
        if len(scene.objects) != objects:
            continue
        depth, info, labels, _ = scene_messages(scene, 0, DEFAULT_FRAME_ID)
        frames.append(SerializedFrame(bytearray(message_to_cdr(depth)),
                                      bytearray(message_to_cdr(info)),
                                      bytearray(message_to_cdr(labels)), objects))
        if len(frames) == count:
            return frames
    raise RuntimeError(f"could not generate {count} scenes with {objects} visible objects")


# --- the benchmark ------------------------------------------------------------------------------


@dataclass
class NodeBenchResult:
    """The figures of one node benchmark run (times in ms, rates in Hz, memory in MiB)."""

    model: str
    input_rate_hz: float
    objects: int
    duration_s: float
    frames_sent: int
    frames_answered: int
    output_fps: float
    latency_p50_ms: float
    latency_p95_ms: float
    latency_max_ms: float
    dropped_frames: int
    node_dropped_stale: int | None
    rss_first_mib: float
    rss_last_mib: float
    rss_growth_mib: float
    rss_samples: int
    rss_mib: list[float] = field(default_factory=list)
    node_cpu_percent: float = float("nan")
    load_average_1min: float = float("nan")
    workers: str = "n/a"  # the node's worker plan, from its /diagnostics

    def format(self) -> str:
        """Human-readable summary."""
        dropped = "n/a" if self.node_dropped_stale is None else str(self.node_dropped_stale)
        return "\n".join([
            f"node benchmark: {self.objects} objects/frame, 640x480, input {self.input_rate_hz:g} "
            f"Hz for {self.duration_s:.0f} s; model: {self.model}; node: {self.workers}",
            f"  frames sent {self.frames_sent}, answered {self.frames_answered}, "
            f"not answered {self.dropped_frames} (node's stale-dropped counter, warm-up "
            f"included: {dropped})",
            f"  sustained output {self.output_fps:.1f} frames/s",
            f"  latency (input stamp -> ~/poses received): p50 {self.latency_p50_ms:.1f} ms, "
            f"p95 {self.latency_p95_ms:.1f} ms, max {self.latency_max_ms:.1f} ms",
            f"  node RSS: first window {self.rss_first_mib:.1f} MiB, last window "
            f"{self.rss_last_mib:.1f} MiB, growth {self.rss_growth_mib:+.1f} MiB "
            f"({self.rss_samples} samples)",
            f"  node CPU {self.node_cpu_percent:.0f} % of one core while measured; machine load "
            f"average (1 min) {self.load_average_1min:.1f} on {os.cpu_count()} CPUs",
        ])


def rss_growth(samples_mib: Sequence[float], period_s: float = 1.0) -> tuple[float, float]:
    """(mean of the first window, mean of the last window) of RSS samples taken every
    ``period_s``: windows of one minute, or a third of the run when it is under three minutes.
    """
    if not samples_mib:
        return float("nan"), float("nan")
    n = len(samples_mib)
    window = max(1, min(int(round(60.0 / period_s)), n // 3 or 1))
    return float(np.mean(samples_mib[:window])), float(np.mean(samples_mib[-window:]))


def _diagnostic_value(diag_msg, key: str) -> str | None:
    for status in diag_msg.status:
        for kv in status.values:
            if kv.key == key:
                return kv.value
    return None


def run_node_bench(
    duration_s: float = 60.0,
    rate_hz: float = 30.0,
    objects: int = 5,
    checkpoint: str | os.PathLike[str] | None = None,
    warmup_s: float = 10.0,
    scenes: int = 4,
    log_path: str | os.PathLike[str] | None = None,
    node_params: Mapping[str, Any] | None = None,
    progress: bool = False,
) -> NodeBenchResult:
    """Run the benchmark (module docstring) and return its figures.

    Raises:
        NodeProcessError: the node did not start, died, or never answered.
    """
    with tempfile.TemporaryDirectory(prefix="gpv_pose_node_bench_") as tmp:
        return _run_node_bench(Path(tmp), duration_s, rate_hz, objects, checkpoint, warmup_s,
                               scenes, log_path, node_params, progress)


def _run_node_bench(
    workdir: Path,
    duration_s: float,
    rate_hz: float,
    objects: int,
    checkpoint: str | os.PathLike[str] | None,
    warmup_s: float,
    scenes: int,
    log_path: str | os.PathLike[str] | None,
    node_params: Mapping[str, Any] | None,
    progress: bool,
) -> NodeBenchResult:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions
    from sensor_msgs.msg import CameraInfo, Image

    from gpv_pose_ros.bags.bag_io import cdr_header, cdr_to_message

    if not (duration_s > 0 and rate_hz > 0 and objects >= 1):
        raise ValueError("--node-duration and --node-rate must be > 0, --node-objects >= 1")
    ckpt, model = ensure_checkpoint(checkpoint, workdir)
    frames = make_frames(scenes, objects)
    params = {"checkpoint": node_checkpoint_parameter(checkpoint, ckpt),
              **(node_params or {})}
    node_proc = NodeProcess(params, log_path=log_path or workdir / "node.log")

    use_large_message_dds_profile()
    context = rclpy.Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    client = rclpy.create_node("gpv_pose_node_bench", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(client)
    lock = threading.Lock()
    receipts: list[tuple[int, int]] = []  # (stamp ns, receipt wall ns)
    diags: list[bytes] = []

    def on_poses(raw: bytes) -> None:
        now = time.time_ns()
        with lock:
            receipts.append((cdr_header(raw)[0], now))

    def on_diag(raw: bytes) -> None:
        with lock:
            diags.append(raw)

    best_effort = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
    # as a camera driver publishes (sensor_data: best effort), matching the node's default QoS
    camera = QoSProfile(depth=2, reliability=ReliabilityPolicy.BEST_EFFORT)
    pubs = [client.create_publisher(Image, "/depth/image", camera),
            client.create_publisher(CameraInfo, "/depth/camera_info", camera),
            client.create_publisher(Image, "/instances", camera)]
    client.create_subscription(PoseArray, f"/{node_proc.node_name}/poses", on_poses,
                               best_effort, raw=True)
    client.create_subscription(DiagnosticArray, "/diagnostics", on_diag, best_effort, raw=True)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    rss: list[float] = []
    sent: list[int] = []
    try:
        node_proc.start()
        deadline = time.monotonic() + 120.0
        while not (all(p.get_subscription_count() > 0 for p in pubs)
                   and client.count_publishers(f"/{node_proc.node_name}/poses") > 0):
            if not node_proc.alive():
                raise NodeProcessError(
                    "the node exited during start-up:\n" + node_proc.log_text(2000))
            if time.monotonic() > deadline:
                raise NodeProcessError("the node did not come up within 120 s:\n"
                                       + node_proc.log_text(2000))
            time.sleep(0.1)
        time.sleep(0.5)

        period = 1.0 / rate_hz
        t_start = time.monotonic()
        t_measure = t_start + warmup_s
        t_end = t_measure + duration_s
        next_rss = t_measure
        cpu_start: float | None = None
        cpu_end: float | None = None
        i = 0
        measure_start_ns = None
        while True:
            due = t_start + i * period
            now = time.monotonic()
            if due > t_end:
                break
            if due > now:
                time.sleep(due - now)
            if not node_proc.alive():
                raise NodeProcessError("the node died during the benchmark:\n"
                                       + node_proc.log_text(2000))
            stamp = time.time_ns()
            payloads = frames[i % len(frames)].restamp(stamp)
            # camera info first, so the pair always finds it
            pubs[1].publish(payloads[1])
            pubs[0].publish(payloads[0])
            pubs[2].publish(payloads[2])
            if time.monotonic() >= t_measure:
                if measure_start_ns is None:
                    measure_start_ns = stamp
                sent.append(stamp)
            if time.monotonic() >= next_rss:
                cpu_end = node_proc.cpu_seconds()
                if cpu_start is None:
                    cpu_start = cpu_end
                value = node_proc.rss_bytes()
                if value is not None:
                    rss.append(value / 2**20)
                next_rss += 1.0
                if progress:
                    print(f"\r  {time.monotonic() - t_measure:5.0f} s / {duration_s:.0f} s",
                          end="", file=sys.stderr, flush=True)
            i += 1
        load = os.getloadavg()[0]
        time.sleep(2.0)  # the last answers
        if progress:
            print(file=sys.stderr)
    finally:
        node_proc.stop()
        executor.shutdown(timeout_sec=1.0)
        spinner.join(timeout=5.0)
        client.destroy_node()
        context.try_shutdown()
    sent_set = set(sent)
    with lock:
        answered = {s: r for s, r in receipts if s in sent_set}
        last_diag = cdr_to_message(diags[-1], "diagnostic_msgs/msg/DiagnosticArray") if diags \
            else None
    if not answered:
        raise NodeProcessError(f"the node answered none of {len(sent)} frames:\n"
                               + node_proc.log_text(2000))
    lat = np.array([(r - s) / 1e6 for s, r in answered.items()])
    recv = sorted(answered.values())
    span_s = (recv[-1] - recv[0]) / 1e9
    fps = (len(recv) - 1) / span_s if span_s > 0 else float("nan")
    stale = _diagnostic_value(last_diag, "frames_dropped_stale") if last_diag else None
    first, last = rss_growth(rss)
    return NodeBenchResult(
        model=model, input_rate_hz=rate_hz, objects=objects, duration_s=duration_s,
        frames_sent=len(sent), frames_answered=len(answered), output_fps=float(fps),
        latency_p50_ms=float(np.percentile(lat, 50)), latency_p95_ms=float(np.percentile(lat, 95)),
        latency_max_ms=float(lat.max()), dropped_frames=len(sent) - len(answered),
        node_dropped_stale=int(stale) if stale is not None and stale.isdigit() else None,
        rss_first_mib=first, rss_last_mib=last, rss_growth_mib=last - first, rss_samples=len(rss),
        rss_mib=[round(v, 2) for v in rss],
        node_cpu_percent=(100.0 * (cpu_end - cpu_start) / max(len(rss) - 1, 1)
                          if cpu_start is not None and cpu_end is not None else float("nan")),
        load_average_1min=load,
        workers=(_diagnostic_value(last_diag, "workers") if last_diag else None) or "n/a",
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``--node``-prefixed options of ``gpv-pose bench``."""
    group = parser.add_argument_group("node benchmark (ROS 2 node end to end over DDS)")
    group.add_argument("--node", action="store_true",
                       help="benchmark the ROS node over DDS instead of the estimator")
    group.add_argument("--node-duration", type=float, default=60.0,
                       help="measured seconds (default 60; the issue's memory check: 600)")
    group.add_argument("--node-rate", type=float, default=30.0, help="input rate Hz (default 30)")
    group.add_argument("--node-objects", type=int, default=5, help="objects per frame (default 5)")
    group.add_argument("--node-checkpoint",
                       help="packaged model name (default, fast) or a model file (default: the "
                       "packaged default model, else random weights)")
    group.add_argument("--node-warmup", type=float, default=10.0,
                       help="seconds of input before measuring (default 10)")
    group.add_argument("--node-workers", type=int,
                       help="the node's workers parameter (frames at once; default: the "
                       "node's default, 1)")
    group.add_argument("--node-json", type=Path, help="write the figures as JSON here")
    group.add_argument("--node-log", type=Path, help="file for the node's output")


def run(args: argparse.Namespace) -> int:
    """Run the node benchmark (``gpv-pose bench --node``)."""
    node_params: dict[str, int | bool] = {}
    if getattr(args, "node_workers", None) is not None:
        node_params["workers"] = args.node_workers
    if getattr(args, "samples", 1) != 1:  # bench's --samples: the node's samples parameter
        node_params["samples"] = args.samples
    # bench's --no-refine-*: the node parameters of the same names
    node_params.update({name: False for name, on in refinement_options(args).items() if not on})
    try:
        result = run_node_bench(
            duration_s=args.node_duration, rate_hz=args.node_rate, objects=args.node_objects,
            checkpoint=args.node_checkpoint, warmup_s=args.node_warmup,
            log_path=getattr(args, "node_log", None), progress=sys.stderr.isatty(),
            node_params=node_params or None,
        )
    except (NodeProcessError, ValueError, RuntimeError) as err:
        print(f"gpv-pose bench --node: {err}", file=sys.stderr)
        return 1
    print(result.format())
    if args.node_json is not None:
        args.node_json.parent.mkdir(parents=True, exist_ok=True)
        args.node_json.write_text(json.dumps(asdict(result), indent=2) + "\n")
        print(f"wrote {args.node_json}")
    return 0
