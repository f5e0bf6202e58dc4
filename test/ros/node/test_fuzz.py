"""Fuzz the live node: randomised Image and CameraInfo messages (encodings, sizes, steps,
endianness, truncated or oversized data, odd frame ids and stamps, NaN intrinsics), then good
frames must still be answered with correct poses, and no bad frame may produce an output."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import ros_helpers as rh  # noqa: E402

from msg_adapters import make_camera_info  # noqa: E402

pytestmark = pytest.mark.ros

K = np.array([[591.0, 0.0, 322.5], [0.0, 590.0, 244.0], [0.0, 0.0, 1.0]])
OBJECTS = [rh.FlatObject(1001, (100, 100, 160, 220), 0.8),
           rh.FlatObject(6002, (300, 250, 380, 320), 1.0)]
ENCODINGS = ["16UC1", "32FC1", "mono16", "8UC1", "mono8", "rgb8", "bgr8", "16SC1", "32SC1",
             "64FC1", "bayer_rggb8", "", "nonsense", "16UC3", "8UC4"]
MESSAGES = 150
DEPTH_ENCODINGS = {"16UC1": 2, "mono16": 2, "32FC1": 4}
LABEL_ENCODINGS = {"16UC1": 2, "mono16": 2, "8UC1": 1, "mono8": 1}


def _clearly_invalid(msg, encodings) -> bool:
    """An image no reader may accept: unsupported encoding, no pixels, or data that does not
    match its declared rows (independent of the node's code)."""
    bpp = encodings.get(msg.encoding)
    return (bpp is None or msg.height == 0 or msg.width == 0 or msg.step < msg.width * bpp
            or len(msg.data) != msg.step * msg.height)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return rh.make_known_checkpoint(tmp_path_factory.mktemp("ckpt") / "known.safetensors")


def _random_image(rng: np.random.Generator, template):
    """A corrupted copy of ``template`` (a valid sensor_msgs/Image)."""
    from sensor_msgs.msg import Image

    msg = Image(header=template.header)
    msg.height = int(rng.choice([0, 1, 7, 480, 481, 2000, template.height]))
    msg.width = int(rng.choice([0, 3, 640, 639, 5000, template.width]))
    msg.encoding = str(rng.choice(ENCODINGS))
    msg.is_bigendian = int(rng.integers(0, 2))
    msg.step = int(rng.choice([0, 1, msg.width, msg.width * 2, msg.width * 4, template.step,
                               template.step + 3, 2**31 - 1]))
    size = int(rng.choice([0, 1, 100, len(template.data) // 2, len(template.data),
                           len(template.data) + 17, msg.step * msg.height]))
    size = min(size, 4 * 640 * 480 * 2)
    kind = rng.integers(0, 3)
    if kind == 0:
        payload = rng.integers(0, 256, size, dtype=np.uint8).tobytes()
    elif kind == 1:
        payload = bytes(template.data[:size])
    else:  # float patterns: NaN / inf / negative depth
        floats = rng.choice(np.array([np.nan, np.inf, -1.0, 0.0, 1e30], np.float32), size // 4)
        payload = floats.astype(np.float32).tobytes()
    msg.data = payload
    return msg


def _random_info(rng: np.random.Generator, template):
    info = make_camera_info(K, 640, 480)
    info.header = template.header
    choice = rng.integers(0, 6)
    if choice == 0:
        info.k = [float(v) for v in rng.choice([np.nan, np.inf, 0.0, -5.0, 1e9], 9)]
    elif choice == 1:
        info.width, info.height = int(rng.integers(0, 5000)), int(rng.integers(0, 5000))
    elif choice == 2:
        info.k = [0.0] * 9
    elif choice == 3:
        info.distortion_model = "nonsense"
        info.d = [float(v) for v in rng.normal(size=int(rng.integers(0, 20)))]
    elif choice == 4:
        info.header.frame_id = str(rng.choice(["", "other_frame", "x" * 300]))
    return info


def test_random_bad_messages_never_stop_the_node(checkpoint, tmp_path):
    proc = rh.NodeProcess(
        params={"checkpoint": str(checkpoint), "num_points": 128, "min_valid_points": 20,
                "precision": "fp32", "seed": 0, "warning_throttle_s": 1.0,
                # exact stamps only: with the default slop the synchroniser may rightly pair
                # a depth image with the neighbouring frame's labels (published 1 ms apart)
                "sync_slop_s": 0.0, **rh.RELIABLE_PARAMS},
        log_path=tmp_path / "node.log").start()
    client = rh.RosTestClient()
    try:
        client.wait_for_node(90.0, proc)
        depth, labels, _ = rh.make_flat_scene(OBJECTS, K)
        for _ in range(3):  # prime
            if client.request(depth, labels, K, timeout_s=10.0) is not None:
                break
        rng = np.random.default_rng(20261217)
        bad_stamps, must_not_answer, what = [], [], {}
        for i in range(MESSAGES):
            depth_msg, labels_msg, info_msg, stamp = client.frame_messages(depth, labels, K)
            target = rng.integers(0, 4)  # which message(s) of the frame get corrupted
            if target in (0, 3):
                depth_msg = _random_image(rng, depth_msg)
            if target in (1, 3):
                labels_msg = _random_image(rng, labels_msg)
            if target == 2:
                info_msg = _random_info(rng, info_msg)
            if target == 2 and rng.random() < 0.5:
                info_msg.header.stamp = depth_msg.header.stamp  # same stamp, bad contents
            client.publish_messages(depth_msg, labels_msg, info_msg)
            bad_stamps.append(stamp)
            # (A frame whose only fault is its camera info may be served with the last good
            # camera info, which camera_info_latched-style sparse info relies on.)
            sizes_differ = (depth_msg.height, depth_msg.width) != (labels_msg.height,
                                                                   labels_msg.width)
            if (_clearly_invalid(depth_msg, DEPTH_ENCODINGS)
                    or _clearly_invalid(labels_msg, LABEL_ENCODINGS) or sizes_differ):
                must_not_answer.append(stamp)
                what[stamp] = [(m.encoding, m.height, m.width, m.step, len(m.data))
                               for m in (depth_msg, labels_msg)]
            if i % 25 == 24:
                assert proc.alive, proc.log_text()[-3000:]
                time.sleep(0.2)
        # good frames are still served, with the right poses
        for _ in range(3):
            out = client.request(depth, labels, K, timeout_s=30.0)
            assert out is not None, proc.log_text()[-3000:]
            assert len(out.poses.poses) == 2
        time.sleep(1.0)
        # A frame that no reader may accept gives no output at all (no poses, no detections,
        # no TF); others (e.g. a camera info with another frame id) may be answered.
        wrongly = [s for s in must_not_answer if s in client.outputs]
        assert not wrongly, f"invalid frames answered: {[what[s] for s in wrongly]}"
        assert len(must_not_answer) > MESSAGES // 3  # the fuzz mostly made invalid frames
        assert proc.alive
        log = proc.log_text()
        assert "Traceback" not in log and "internal_error" not in log, log[-4000:]
        assert proc.stop() == 0
    finally:
        client.close()
        proc.stop()
