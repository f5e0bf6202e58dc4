"""``gpv-pose replay --live``: publish a bag's camera topics into a running node over DDS.

The bag's three input topics are sent as raw CDR (no decode) in record-time order at the
recorded rate times ``rate_factor``, once the node's subscriptions and its ``~/poses`` publisher
are discovered; what the node publishes (``~/poses``, ``~/pose``, ``~/markers``, ``~/overlay``,
``/diagnostics``) is recorded with its receipt times (wall clock ns, monotonic s). Header stamps
are shifted by one offset so the first frame is stamped "now" (a node ignores stamps older than
those it has seen); :class:`LiveResult` reports the bag's own stamps.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gpv_pose_ros.bags.replay_records import (
    FrameRecord,
    InputTopics,
    markers_stamp_ns,
    records_from_markers,
)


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
        from gpv_pose_ros.bags.bag_io import cdr_to_message

        out = []
        for r in self.of_topic("markers"):
            msg = cdr_to_message(r.raw, r.msgtype)
            stamp = markers_stamp_ns(msg, 0) - self.stamp_offset_ns
            frame_id = next((m.header.frame_id for m in msg.markers), "")
            out.append(FrameRecord(stamp, frame_id, records_from_markers(msg)))
        return out

    def latency_ms(self) -> dict[int, float]:
        """Stamp -> milliseconds from sending the frame's last input to receiving ``~/poses``."""
        from gpv_pose_ros.bags.bag_io import cdr_header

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
        from gpv_pose_ros.bags.bag_io import cdr_to_message

        diags = [r for r in self.received if r.topic == DIAGNOSTICS_TOPIC]
        return cdr_to_message(diags[-1].raw, DIAGNOSTICS_TYPE) if diags else None

    def diagnostics_while_streaming(self) -> Any:
        """The ``DiagnosticArray`` whose rates describe the replay: the last one received
        while the node was answering (at or before its last ``~/poses``) that counts processed
        frames; else the first one after the last answer (its rate window still covers the
        replay; later ones fall to 0 as the window empties); else the last one received while
        answering, or the first one; None without any. (A node that published its status
        after the first inputs arrived but before it finished a frame reports 0 processed: on
        a slow machine that can be every status sent while a short replay ran.)"""
        from gpv_pose_ros.bags.bag_io import cdr_to_message

        diags = [r for r in self.received if r.topic == DIAGNOSTICS_TOPIC]
        answers = [r.mono_s for r in self.of_topic("poses")]
        if not diags:
            return None
        messages = [cdr_to_message(r.raw, DIAGNOSTICS_TYPE) for r in diags]
        last_answer = answers[-1] if answers else float("-inf")
        during = [m for r, m in zip(diags, messages, strict=True) if r.mono_s <= last_answer]
        after = [m for r, m in zip(diags, messages, strict=True) if r.mono_s > last_answer]
        counted = [m for m in during if _frames_processed(m) > 0]
        if counted:
            return counted[-1]
        if after and answers:
            return after[0]
        return during[-1] if during else messages[0]

    def write_bag(self, writer: Any) -> None:
        """Write the received messages into an open BagWriter at their receipt (wall) times."""
        for r in self.received:
            writer.write_raw(r.topic, r.msgtype, r.raw, r.wall_ns)


def _frames_processed(diag: Any) -> int:
    """``frames_processed`` of the node's status in a ``DiagnosticArray`` (0 if absent)."""
    for status in diag.status:
        for kv in status.values:
            if kv.key == "frames_processed":
                try:
                    return int(kv.value)
                except ValueError:
                    return 0
    return 0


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

    from gpv_pose_ros.bags.bag_io import BagReader, cdr_header, cdr_with_stamp, message_class
    from gpv_pose_ros.tools.node_bench import use_large_message_dds_profile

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

    from gpv_pose_ros.bags.bag_io import cdr_header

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
