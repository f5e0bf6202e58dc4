"""vision_msgs / tf2_msgs as built by ``scripts/build_interfaces.sh`` (``make setup``).

Checks that the messages import with upstream's fields, that their RIHS01 type hashes equal
upstream's (so they interoperate with a full ROS 2 Jazzy install), and that a Detection3DArray
and a TFMessage on ``/tf`` survive a round trip over real DDS between two processes.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

try:
    import tf2_msgs.msg
    import vision_msgs.msg
except ImportError as exc:  # pragma: no cover - only without the built interfaces
    pytest.skip(
        f"vision_msgs / tf2_msgs are not importable ({exc}): run `make setup` "
        "(it builds them with scripts/build_interfaces.sh)",
        allow_module_level=True,
    )

pytestmark = pytest.mark.ros

# Expected RIHS01 hashes of the upstream definitions: vision_msgs 4.1.1
# (ros-perception/vision_msgs tag 4.1.1) and tf2_msgs 0.36.4 (ros2/geometry2 tag 0.36.4, Jazzy),
# computed once from the untouched upstream .msg files in two independent ways that agreed:
# rosidl_generator_type_description 4.6.6 (the upstream CMakeLists.txt's
# `<pkg>__rosidl_generator_type_description` target) and rosbags' `Typestore.hash_rihs01` on the
# ROS2_JAZZY store with the upstream .msg texts registered.
EXPECTED_HASHES: dict[tuple[str, str], str] = {
    ("vision_msgs", "Detection3DArray"):
        "RIHS01_793f5eab9595ac1c0da07873cc859db42eae51f0ee76056db8562515d830e018",
    ("vision_msgs", "Detection3D"):
        "RIHS01_ddd703be132ab0b69d33121f1bb034132bfbb3b0ac5f9fb1516005ba1c8a265b",
    ("vision_msgs", "ObjectHypothesisWithPose"):
        "RIHS01_41c12344c0396c48b81df12467c192d99b2a0eb1463c5c37194e4223251c80bc",
    ("vision_msgs", "ObjectHypothesis"):
        "RIHS01_51da43cec11c01957a64d1e05a24acd18aae7745ec30b74348ad5f6d634f7f90",
    ("vision_msgs", "BoundingBox3D"):
        "RIHS01_bbb73a65c163d7f9bb29009c7bde9f7faa576bd2d23299c4511d19230dab4698",
    ("vision_msgs", "BoundingBox3DArray"):
        "RIHS01_a81938db9576b10c2eecd7c5a5da3eac496efd00221b25ed051dfbc81fb56da6",
    ("vision_msgs", "Detection2DArray"):
        "RIHS01_214274120007f4a683866481336b70310268cfa107aebe9d594a6acf75bda968",
    ("vision_msgs", "LabelInfo"):
        "RIHS01_3d37df4015cdf660cc851c51897f2acd957e1ca6205ba0a99aebffb9406b0783",
    ("vision_msgs", "VisionInfo"):
        "RIHS01_95d3116a17484ad91c9a2686e1d54890bbfc3ff6c6a2de137738c4950d45d284",
    ("tf2_msgs", "TFMessage"):
        "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
    ("tf2_msgs", "TF2Error"):
        "RIHS01_db2485e7d6a0ec75bf087e058ee45df682acc3a621ca7780503d10aac141809a",
}

EXPECTED_FIELDS: dict[tuple[str, str], dict[str, str]] = {
    ("vision_msgs", "Detection3DArray"): {
        "header": "std_msgs/Header",
        "detections": "sequence<vision_msgs/Detection3D>",
    },
    ("vision_msgs", "Detection3D"): {
        "header": "std_msgs/Header",
        "results": "sequence<vision_msgs/ObjectHypothesisWithPose>",
        "bbox": "vision_msgs/BoundingBox3D",
        "id": "string",
    },
    ("vision_msgs", "ObjectHypothesisWithPose"): {
        "hypothesis": "vision_msgs/ObjectHypothesis",
        "pose": "geometry_msgs/PoseWithCovariance",
    },
    ("vision_msgs", "ObjectHypothesis"): {"class_id": "string", "score": "double"},
    ("vision_msgs", "BoundingBox3D"): {
        "center": "geometry_msgs/Pose",
        "size": "geometry_msgs/Vector3",
    },
    ("tf2_msgs", "TFMessage"): {"transforms": "sequence<geometry_msgs/TransformStamped>"},
}

_MODULES = {"vision_msgs": vision_msgs.msg, "tf2_msgs": tf2_msgs.msg}


def _type(pkg: str, name: str) -> Any:
    return getattr(_MODULES[pkg], name)


def _domain_id() -> int:
    return int(os.environ.get("ROS_DOMAIN_ID", "0"))


# --- the messages the round trip sends (built the same way in both processes) ---------------

def detections_message(stamp_ns: int) -> vision_msgs.msg.Detection3DArray:
    from geometry_msgs.msg import Point, Pose, PoseWithCovariance, Quaternion, Vector3

    msg = vision_msgs.msg.Detection3DArray()
    msg.header.frame_id = "camera_color_optical_frame"
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    for i, (label, score) in enumerate((("mug", 0.91), ("bottle", 0.42))):
        pose = Pose(position=Point(x=0.1 * i, y=-0.25, z=0.8 + i),
                    orientation=Quaternion(x=0.0, y=0.0, z=0.38268343, w=0.92387953))
        det = vision_msgs.msg.Detection3D()
        det.header = msg.header
        det.id = f"track-{i}"
        hyp = vision_msgs.msg.ObjectHypothesisWithPose()
        hyp.hypothesis.class_id = label
        hyp.hypothesis.score = score
        hyp.pose = PoseWithCovariance(pose=pose)
        hyp.pose.covariance[0] = 0.01 * (i + 1)
        hyp.pose.covariance[35] = 0.5
        det.results.append(hyp)
        det.bbox.center = pose
        det.bbox.size = Vector3(x=0.08, y=0.09 + i, z=0.12)
        msg.detections.append(det)
    return msg


def tf_message(stamp_ns: int, token: str) -> tf2_msgs.msg.TFMessage:
    from geometry_msgs.msg import TransformStamped

    msg = tf2_msgs.msg.TFMessage()
    for i, child in enumerate(("mug", "bottle")):
        tf = TransformStamped()
        tf.header.frame_id = "camera_color_optical_frame"
        tf.header.stamp.sec, tf.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        tf.child_frame_id = f"{token}/{child}"
        tf.transform.translation.x = 0.1 * i
        tf.transform.translation.z = 0.8 + i
        tf.transform.rotation.z = 0.38268343
        tf.transform.rotation.w = 0.92387953
        msg.transforms.append(tf)
    return msg


def publisher_main(detections_topic: str, token: str, stamp_ns: int, timeout_s: float) -> int:
    """Run in the child process: publish both messages once a subscriber matched on each."""
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx, domain_id=_domain_id())
    try:
        node = rclpy.create_node("test_interfaces_publisher", context=ctx)
        det_pub = node.create_publisher(vision_msgs.msg.Detection3DArray, detections_topic, 10)
        tf_pub = node.create_publisher(tf2_msgs.msg.TFMessage, "/tf", 100)
        deadline = time.monotonic() + timeout_s
        while det_pub.get_subscription_count() == 0 or tf_pub.get_subscription_count() == 0:
            if time.monotonic() > deadline:
                print("no subscriber matched", file=sys.stderr)
                return 2
            time.sleep(0.05)
        # Re-publish until the receiver (which reads our stdin) says it has both, or we time out.
        import select

        while time.monotonic() < deadline:
            det_pub.publish(detections_message(stamp_ns))
            tf_pub.publish(tf_message(stamp_ns, token))
            ready, _, _ = select.select([sys.stdin], [], [], 0.3)
            if ready:
                return 0
        print("receiver never confirmed", file=sys.stderr)
        return 3
    finally:
        rclpy.shutdown(context=ctx)


_CHILD = (
    "import importlib.util, sys\n"
    "spec = importlib.util.spec_from_file_location('test_interfaces_child', sys.argv[1])\n"
    "mod = importlib.util.module_from_spec(spec)\n"
    "spec.loader.exec_module(mod)\n"
    "args = sys.argv[2:]\n"
    "sys.exit(mod.publisher_main(args[0], args[1], int(args[2]), float(args[3])))\n"
)


# --- tests -----------------------------------------------------------------------------------

@pytest.mark.parametrize("pkg,name", sorted(EXPECTED_FIELDS))
def test_fields_match_upstream(pkg: str, name: str) -> None:
    msg_type = _type(pkg, name)
    assert msg_type.get_fields_and_field_types() == EXPECTED_FIELDS[(pkg, name)]
    msg_type()  # default-constructible


def test_type_hashes_match_upstream() -> None:
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx, domain_id=_domain_id())
    try:
        node = rclpy.create_node(f"test_interfaces_hashes_{os.getpid()}", context=ctx)
        runtime: dict[tuple[str, str], str] = {}
        for pkg, name in EXPECTED_HASHES:
            # The hash compiled into the type support, as the middleware announces it.
            topic = f"/test_interfaces_{os.getpid()}/{pkg}_{name}"
            node.create_publisher(_type(pkg, name), topic, 1)
            (info,) = node.get_publishers_info_by_topic(topic)
            assert info.topic_type == f"{pkg}/msg/{name}"
            runtime[(pkg, name)] = str(info.topic_type_hash)
    finally:
        rclpy.shutdown(context=ctx)
    assert runtime == EXPECTED_HASHES

    # The installed type descriptions (PREFIX/share/<pkg>/msg/<Name>.json) say the same.
    for (pkg, name), expected in EXPECTED_HASHES.items():
        # PREFIX/lib/pythonX.Y/site-packages/<pkg>/msg/__init__.py
        share = Path(_MODULES[pkg].__file__).resolve().parents[5] / "share" / pkg
        if not share.is_dir():  # an install without the share/ tree: the runtime check suffices
            continue
        hashes = json.loads((share / "msg" / f"{name}.json").read_text())["type_hashes"]
        assert hashes[0] == {"type_name": f"{pkg}/msg/{name}", "hash_string": expected}


def test_round_trip_over_dds() -> None:
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    token = f"test_interfaces_{os.getpid()}_{time.monotonic_ns()}"
    detections_topic = f"/{token}/detections"
    stamp_ns = 1_700_000_000_123_456_789
    received: dict[str, Any] = {}

    ctx = Context()
    rclpy.init(context=ctx, domain_id=_domain_id())
    child = None
    try:
        node = rclpy.create_node("test_interfaces_receiver", context=ctx)

        def on_tf(msg: tf2_msgs.msg.TFMessage) -> None:
            # /tf is shared: keep only our own transforms.
            if msg.transforms and msg.transforms[0].child_frame_id.startswith(token + "/"):
                received["tf"] = msg

        node.create_subscription(vision_msgs.msg.Detection3DArray, detections_topic,
                                 lambda msg: received.setdefault("detections", msg), 10)
        node.create_subscription(tf2_msgs.msg.TFMessage, "/tf", on_tf, 100)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)

        env = {**os.environ, "ROS_DOMAIN_ID": str(_domain_id())}
        child = subprocess.Popen(
            [sys.executable, "-c", _CHILD, str(Path(__file__).resolve()), detections_topic,
             token, str(stamp_ns), "15"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            env=env, text=True,
        )
        deadline = time.monotonic() + 18
        while len(received) < 2 and time.monotonic() < deadline and child.poll() is None:
            executor.spin_once(timeout_sec=0.1)
        output = child.communicate(input="done\n", timeout=10)[0]  # tells it to stop
        assert set(received) == {"detections", "tf"}, (
            f"received {sorted(received)}; publisher exit {child.returncode}:\n{output}")
        assert child.returncode == 0, output
    finally:
        if child is not None and child.poll() is None:
            child.kill()
            child.wait()
        rclpy.shutdown(context=ctx)

    assert received["detections"] == detections_message(stamp_ns)
    assert received["tf"] == tf_message(stamp_ns, token)
    # Spot checks, so a broken __eq__ could not hide a loss of content.
    det = received["detections"].detections[1]
    assert det.results[0].hypothesis.class_id == "bottle"
    assert det.results[0].hypothesis.score == pytest.approx(0.42)
    assert det.bbox.size.y == pytest.approx(1.09)
    assert det.results[0].pose.covariance[35] == pytest.approx(0.5)
    assert received["tf"].transforms[1].child_frame_id == f"{token}/bottle"
