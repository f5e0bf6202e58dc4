"""The node as its own process, fed over DDS: poses against known outputs, bad inputs, shutdown.

The node runs a known-output checkpoint (``ros_helpers.make_known_checkpoint``): rotation
``diag(1, -1, -1)`` (object up = camera -y), translation = point mean + offset, size = mean
size + residual; scenes are fronto-parallel rectangles whose point means are computed with the
pinhole formula here. One node serves the whole module (start-up takes seconds).
"""

from __future__ import annotations

import array
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import ros_helpers as rh  # noqa: E402

from gpv_pose_core.categories import category_by_id  # noqa: E402
from msg_adapters import make_camera_info, marker_array_to_objects, pose_to_matrix  # noqa: E402

pytestmark = pytest.mark.ros

K = np.array([[591.0125, 0.0, 322.525], [0.0, 590.16775, 244.11084], [0.0, 0.0, 1.0]])
OFFSET_M = np.array([0.01, -0.02, 0.03])
RESIDUAL_M = np.array([0.01, 0.02, -0.01])
EXPECTED_R = np.diag([1.0, -1.0, -1.0])
OBJECTS = [
    rh.FlatObject(1001, (100, 100, 160, 220), 0.8),  # bottle
    rh.FlatObject(6002, (300, 250, 380, 320), 1.0),  # mug
    rh.FlatObject(5001, (450, 300, 560, 380), 1.2),  # laptop
]
TIMEOUT_S = 30.0


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return rh.make_known_checkpoint(
        tmp_path_factory.mktemp("ckpt") / "known.safetensors",
        rot_y=(0.0, -1.0, 0.0), rot_x=(1.0, 0.0, 0.0),
        translation_offset_m=OFFSET_M, size_residual_m=RESIDUAL_M)


@pytest.fixture(scope="module")
def node(checkpoint, tmp_path_factory):
    proc = rh.NodeProcess(
        params={
            "checkpoint": str(checkpoint), "num_points": NUM_POINTS, "min_valid_points": 20,
            "precision": "fp32", "seed": 0, "warning_throttle_s": 0.0,
            "diagnostics_period_s": 0.25, "workers": 2, "threads_per_worker": 1,
            # the known network's poses exactly (the refinements have their own tests)
            "refine_box": False,
            "refine_handle": False,
            "refine_faces": False,
            "refine_laptop": False,
            "refine_axis": False,
            "refine_heading": False,
            "refine_up": False,
            **rh.RELIABLE_PARAMS,
        },
        log_path=tmp_path_factory.mktemp("log") / "node.log",
    ).start()
    yield proc
    proc.stop()


@pytest.fixture(scope="module")
def client(node):
    c = rh.RosTestClient()
    c.wait_for_node(90.0, node)
    # prime: the first frame may miss its camera info (topics are matched independently)
    scene = rh.make_flat_scene(OBJECTS[:1], K)
    for _ in range(3):
        if c.request(scene[0], scene[1], K, timeout_s=10.0) is not None:
            break
    yield c
    c.close()


NUM_POINTS = 128
_TOLERANCE_M: dict[int, np.ndarray] = {}


def _expected(objects, shape=(480, 640)):
    depth, labels, means = rh.make_flat_scene(objects, K, shape)
    # The node averages NUM_POINTS points drawn from each mask: allow 4 standard errors of that
    # mean (pinhole spread of the mask's points), plus 1 mm.
    for obj in objects:
        v, u = np.nonzero(labels == obj.label)
        spread = np.array([np.std((u - K[0, 2]) * obj.depth_m / K[0, 0]),
                           np.std((v - K[1, 2]) * obj.depth_m / K[1, 1]), 0.0])
        _TOLERANCE_M[obj.label] = 4 * spread / np.sqrt(NUM_POINTS) + 1e-3
    return depth, labels, means


def _check_pose(pose_msg, mean_m, label):
    R, t = pose_to_matrix(pose_msg)
    np.testing.assert_allclose(R, EXPECTED_R, atol=1e-5)
    error = np.abs(t - (mean_m + OFFSET_M))
    assert np.all(error <= _TOLERANCE_M[label]), (t, mean_m + OFFSET_M, _TOLERANCE_M[label])


def _assert_answers_good_frame(client, node):
    depth, labels, means = _expected(OBJECTS[:2])
    out = client.request(depth, labels, K, timeout_s=TIMEOUT_S)
    assert out is not None, f"node stopped answering; log:\n{node.log_text()[-3000:]}"
    assert len(out.poses.poses) == 2
    _check_pose(out.poses.poses[0], means[1001], 1001)
    assert node.alive


def _warning_count(client, kind):
    counts = [
        int(rh.diagnostic_values(m).get(f"warnings/{kind}", "0")) for m in client.diagnostics
    ]
    return max(counts, default=0)


def _wait_warning(client, node, kind, before):
    msg = client.wait_for_diagnostics(
        lambda m: int(rh.diagnostic_values(m).get(f"warnings/{kind}", "0")) > before,
        timeout_s=TIMEOUT_S)
    assert msg is not None, f"no {kind} warning in diagnostics; log:\n{node.log_text()[-3000:]}"
    return rh.diagnostic_values(msg)


def test_poses_markers_and_headers_match_ground_truth(client, node):
    depth, labels, means = _expected(OBJECTS)
    stamp = client.publish_frame(depth, labels, K, frame_id="camera_depth_optical_frame")
    out = client.wait_for_outputs(stamp, TIMEOUT_S, need_pose_count=3)
    assert out is not None, node.log_text()[-3000:]
    # every output carries the input header
    assert out.poses.header.frame_id == "camera_depth_optical_frame"
    assert all(m.header.frame_id == "camera_depth_optical_frame" for m in out.markers.markers)
    assert all(p.header.frame_id == "camera_depth_optical_frame" for p in out.pose_stamped)
    # PoseArray: sorted by instance label, the order of the CUBE markers
    labels_sorted = sorted(o.label for o in OBJECTS)
    assert len(out.poses.poses) == 3
    for pose, label in zip(out.poses.poses, labels_sorted, strict=True):
        _check_pose(pose, means[label], label)
    objects = marker_array_to_objects(out.markers)
    assert [o.instance_label for o in objects] == labels_sorted
    for obj, pose in zip(objects, out.poses.poses, strict=True):
        category = category_by_id(obj.instance_label // 1000)
        assert obj.category == category.name
        np.testing.assert_allclose(obj.size, np.array(category.mean_size_m) + RESIDUAL_M,
                                   atol=1e-5)
        R, t = pose_to_matrix(pose)
        np.testing.assert_allclose(obj.rotation, R, atol=1e-9)
        np.testing.assert_allclose(obj.translation, t, atol=1e-9)
    # one PoseStamped per object, the same poses
    got = sorted(tuple(np.round(pose_to_matrix(p.pose)[1], 6)) for p in out.pose_stamped)
    want = sorted(tuple(np.round(pose_to_matrix(p)[1], 6)) for p in out.poses.poses)
    assert got == want


def test_detections_and_tf_frames_match_the_poses(client, node):
    if not (client.has_detections and client.has_tf):
        pytest.skip("vision_msgs / tf2_msgs not built: run `make setup`")
    depth, labels, means = _expected(OBJECTS)
    stamp = client.publish_frame(depth, labels, K, frame_id="camera_depth_optical_frame")
    out = client.wait_for_outputs(stamp, TIMEOUT_S, need_pose_count=3, need_detections=True,
                                  need_transforms=3)
    assert out is not None, node.log_text()[-3000:]
    det = out.detections
    assert det.header.frame_id == "camera_depth_optical_frame"
    assert rh.stamp_of(det.header) == stamp
    labels_sorted = sorted(o.label for o in OBJECTS)
    assert [d.id for d in det.detections] == [str(lab) for lab in labels_sorted]
    for d, pose, label in zip(det.detections, out.poses.poses, labels_sorted, strict=True):
        category = category_by_id(label // 1000)
        assert d.header == det.header
        (hyp,) = d.results
        assert hyp.hypothesis.class_id == category.name
        # the known checkpoint's confidences are 0.9 (y) and 0.8 (x)
        want = 0.9 if category.name in ("bottle", "bowl", "can") else (0.9 * 0.8) ** 0.5
        assert hyp.hypothesis.score == pytest.approx(want, abs=1e-5)
        assert hyp.pose.pose == pose and d.bbox.center == pose
        assert hyp.pose.covariance[0] == -1.0 and not any(hyp.pose.covariance[1:])
        size = np.array([d.bbox.size.x, d.bbox.size.y, d.bbox.size.z])
        np.testing.assert_allclose(size, np.array(category.mean_size_m) + RESIDUAL_M, atol=1e-5)
        _check_pose(hyp.pose.pose, means[label], label)
    frames = {tf.child_frame_id: tf for tf in out.transforms}
    assert sorted(frames) == ["bottle_1", "laptop_1", "mug_2"]
    for pose, label in zip(out.poses.poses, labels_sorted, strict=True):
        tf = frames[f"{category_by_id(label // 1000).name}_{label % 1000}"]
        assert tf.header.frame_id == "camera_depth_optical_frame"
        assert rh.stamp_of(tf.header) == stamp
        got = [tf.transform.translation.x, tf.transform.translation.y, tf.transform.translation.z]
        np.testing.assert_allclose(got, [pose.position.x, pose.position.y, pose.position.z])
        assert tf.transform.rotation == pose.orientation


def test_frame_without_objects_gives_empty_detections_and_no_tf(client, node):
    if not (client.has_detections and client.has_tf):
        pytest.skip("vision_msgs / tf2_msgs not built: run `make setup`")
    depth_mm, labels, _ = _expected(OBJECTS[:2])
    stamp = client.publish_frame(np.zeros_like(depth_mm), labels, K)
    out = client.wait_for_outputs(stamp, TIMEOUT_S, need_detections=True)
    assert out is not None, node.log_text()[-3000:]
    assert len(out.detections.detections) == 0 and len(out.poses.poses) == 0
    # a bad message gives nothing at all for its stamp
    depth_msg, labels_msg, info_msg, bad_stamp = client.frame_messages(depth_mm, labels, K)
    depth_msg.encoding = "rgb8"
    client.publish_messages(depth_msg, labels_msg, info_msg)
    _assert_answers_good_frame(client, node)
    time.sleep(0.5)
    assert bad_stamp not in client.outputs
    assert out.transforms == []


def test_float_metre_depth_and_8bit_category_labels(client, node):
    depth_mm, labels16, means = _expected(OBJECTS[:2])
    depth_m = depth_mm.astype(np.float32) / 1000.0
    labels8 = (labels16 // 1000).astype(np.uint8)  # 1 -> 1001, 6 -> 6001
    out = client.request(depth_m, labels8, K, timeout_s=TIMEOUT_S)
    assert out is not None, node.log_text()[-3000:]
    assert len(out.poses.poses) == 2
    _check_pose(out.poses.poses[0], means[1001], 1001)
    _check_pose(out.poses.poses[1], means[6002], 6002)
    assert [o.instance_label for o in marker_array_to_objects(out.markers)] == [1001, 6001]


def test_overlay_published_while_subscribed(client, node):
    client.subscribe_overlay()
    time.sleep(1.0)
    depth, labels, _ = _expected(OBJECTS[:1])
    stamp = client.publish_frame(depth, labels, K)
    deadline = time.monotonic() + TIMEOUT_S
    while time.monotonic() < deadline:
        entry = client.outputs.get(stamp)
        if entry is not None and entry.overlay is not None:
            break
        time.sleep(0.05)
    overlay = client.outputs[stamp].overlay
    assert overlay is not None
    assert (overlay.encoding, overlay.width, overlay.height) == ("bgr8", 640, 480)
    assert overlay.header.frame_id == "camera"
    assert overlay.header.stamp.sec * 10**9 + overlay.header.stamp.nanosec == stamp


def test_diagnostics_report_rates_latency_and_counts(client, node):
    for _ in range(3):
        depth, labels, _ = _expected(OBJECTS[:2])
        assert client.request(depth, labels, K, timeout_s=TIMEOUT_S) is not None
    msg = client.wait_for_diagnostics(
        lambda m: int(rh.diagnostic_values(m).get("frames_processed", "0")) >= 4, TIMEOUT_S)
    assert msg is not None
    values = rh.diagnostic_values(msg)
    for key in ("input_rate_hz", "processed_rate_hz", "frames_dropped_stale", "latency_p50_ms",
                "latency_p95_ms", "objects_per_frame", "messages_unmatched", "estimator_p50_ms"):
        assert key in values
    assert float(values["processed_rate_hz"]) > 0
    assert 0 < float(values["latency_p50_ms"]) <= float(values["latency_p95_ms"])
    assert msg.status[0].hardware_id == "cpu/fp32"


def _publish_bad_then_check(client, node, kind, publish):
    before = _warning_count(client, kind)
    stamp = publish()
    values = _wait_warning(client, node, kind, before)
    if stamp is not None:
        assert client.wait_for_outputs(stamp, 0.5) is None
    _assert_answers_good_frame(client, node)
    return values


def test_wrong_encoding_is_rejected_and_node_keeps_serving(client, node):
    depth, labels, _ = _expected(OBJECTS[:1])

    def publish():
        d, lab, info, stamp = client.frame_messages(depth, labels, K)
        d.encoding = "rgb16"  # unsupported
        client.publish_messages(d, lab, info)
        return stamp

    values = _publish_bad_then_check(client, node, "bad_message", publish)
    assert "rgb16" in values["last_warning/bad_message"]
    assert "depth image" in values["last_warning/bad_message"]


def test_inconsistent_image_data_is_rejected(client, node):
    depth, labels, _ = _expected(OBJECTS[:1])

    def publish():
        d, lab, info, stamp = client.frame_messages(depth, labels, K)
        lab.data = array.array("B", bytes(len(lab.data) - 2 * lab.width))  # one row short
        client.publish_messages(d, lab, info)
        return stamp

    values = _publish_bad_then_check(client, node, "bad_message", publish)
    assert "instance image" in values["last_warning/bad_message"]


def test_depth_label_size_mismatch(client, node):
    depth, labels, _ = _expected(OBJECTS[:1])
    small = labels[::2, ::2].copy()

    def publish():
        d, _, info, stamp = client.frame_messages(depth, labels, K)
        _, lab, _, _ = client.frame_messages(depth[::2, ::2].copy(), small, K, stamp_ns=stamp)
        client.publish_messages(d, lab, info)
        return stamp

    values = _publish_bad_then_check(client, node, "bad_message", publish)
    assert "320x240" in values["last_warning/bad_message"]
    assert "640x480" in values["last_warning/bad_message"]


def test_bad_camera_info(client, node):
    depth, labels, _ = _expected(OBJECTS[:1])

    def publish():
        d, lab, info, stamp = client.frame_messages(depth, labels, K)
        info.k = [0.0] * 9
        client.publish_messages(d, lab, info)
        return stamp

    values = _publish_bad_then_check(client, node, "bad_message", publish)
    assert "camera info" in values["last_warning/bad_message"]


def test_nan_and_zero_depth_give_empty_results_with_warnings(client, node):
    depth_mm, labels, _ = _expected(OBJECTS[:2])
    kind_prefix = "object_skipped"

    def skipped_total():
        return max((sum(int(v) for k, v in rh.diagnostic_values(m).items()
                        if k.startswith(f"warnings/{kind_prefix}")) for m in client.diagnostics),
                   default=0)

    before = skipped_total()
    nan_depth = np.full(depth_mm.shape, np.nan, np.float32)
    out = client.request(nan_depth, labels, K, timeout_s=TIMEOUT_S)
    assert out is not None and len(out.poses.poses) == 0
    assert [m.action for m in out.markers.markers] == [3]  # DELETEALL only
    zero = np.zeros_like(depth_mm)
    out = client.request(zero, labels, K, timeout_s=TIMEOUT_S)
    assert out is not None and len(out.poses.poses) == 0
    msg = client.wait_for_diagnostics(lambda m: skipped_total() >= before + 4, TIMEOUT_S)
    assert msg is not None, node.log_text()[-3000:]
    _assert_answers_good_frame(client, node)


def test_tiny_mask_and_unknown_category_are_skipped_others_served(client, node):
    objects = [*OBJECTS[:2], rh.FlatObject(3001, (10, 10, 13, 13), 0.9),
               rh.FlatObject(9001, (500, 50, 560, 100), 0.9)]
    depth, labels, means = _expected(objects)
    out = client.request(depth, labels, K, timeout_s=TIMEOUT_S)
    assert out is not None
    assert len(out.poses.poses) == 2
    _check_pose(out.poses.poses[0], means[1001], 1001)
    _check_pose(out.poses.poses[1], means[6002], 6002)
    text = node.log_text()
    deadline = time.monotonic() + 10
    while ("object 9001" not in text or "object 3001" not in text) and (
            time.monotonic() < deadline):
        time.sleep(0.2)
        text = node.log_text()
    assert "object 9001" in text and "object 3001" in text


def test_missing_camera_info_is_reported(client, node):
    depth, labels, _ = _expected(OBJECTS[:1])

    def publish():
        d, lab, _, stamp = client.frame_messages(depth, labels, K, frame_id="uncalibrated_cam")
        client.publish_messages(d, lab, None)
        return stamp

    values = _publish_bad_then_check(client, node, "missing_camera_info", publish)
    assert "uncalibrated_cam" in values["last_warning/missing_camera_info"]


def _one_served_frame(client):
    """Publish one single-object frame and wait for its answer: (depth, labels, the frame's
    messages (depth, labels, info) and its stamp)."""
    depth, labels, _ = _expected(OBJECTS[:1])
    d, lab, info, stamp = client.frame_messages(depth, labels, K)
    client.publish_messages(d, lab, info)
    assert client.wait_for_outputs(stamp, TIMEOUT_S) is not None
    return depth, labels, (d, lab, info), stamp


def test_duplicate_and_out_of_order_stamps(client, node):
    depth, labels, (d, lab, info), stamp = _one_served_frame(client)
    before_dup = _warning_count(client, "duplicate_stamp")
    before_old = _warning_count(client, "out_of_order")
    client.publish_messages(d, lab, info)  # same stamp again
    _wait_warning(client, node, "duplicate_stamp", before_dup)
    old, old_lab, old_info, _ = client.frame_messages(depth, labels, K, stamp_ns=stamp - 10**9)
    client.publish_messages(old, old_lab, old_info)
    _wait_warning(client, node, "out_of_order", before_old)
    _assert_answers_good_frame(client, node)


def test_stale_frames_are_dropped_not_queued(client, node):
    depth, labels, _ = _expected(OBJECTS)
    stamps = []
    for _ in range(12):  # faster than the node can finish 3 objects each
        stamps.append(client.publish_frame(depth, labels, K))
        time.sleep(0.005)
    assert client.wait_for_outputs(stamps[-1], TIMEOUT_S) is not None  # newest is served
    answered = sum(1 for s in stamps if client.wait_for_outputs(s, 0.01) is not None)
    msg = client.wait_for_diagnostics(lambda m: True, TIMEOUT_S, fresh=True)
    values = rh.diagnostic_values(msg)
    dropped = int(values["frames_dropped_stale"])
    assert answered < len(stamps) and dropped >= 1
    assert "camera info" not in node.log_text()[-200:]


def test_a_bag_played_again_is_served_after_its_jump_back_in_time(client, node):
    depth, labels, _, stamp = _one_served_frame(client)
    before = _warning_count(client, "time_jump_back")
    again, again_lab, again_info, again_stamp = client.frame_messages(
        depth, labels, K, stamp_ns=stamp - 30 * 10**9)
    client.publish_messages(again, again_lab, again_info)
    _wait_warning(client, node, "time_jump_back", before)
    assert client.wait_for_outputs(again_stamp, TIMEOUT_S) is not None
    _assert_answers_good_frame(client, node)


def test_two_workers_publish_only_forward_in_time(client, node):
    """Two workers (this module's node): a burst of frames is answered in stamp order, each
    answer complete, and the node says how it runs."""
    depth, labels, _ = _expected(OBJECTS[:2])
    first = len(client.poses_stamps)
    stamps = []
    for _ in range(10):
        stamps.append(client.publish_frame(depth, labels, K))
        time.sleep(0.02)
    assert client.wait_for_outputs(stamps[-1], TIMEOUT_S) is not None
    got = client.poses_stamps[first:]
    assert got and all(a < b for a, b in zip(got, got[1:], strict=False)), got
    assert set(got) <= set(stamps)
    for stamp in got:
        out = client.wait_for_outputs(stamp, 1.0)
        assert out is not None and len(out.poses.poses) == 2
    assert "2 workers x 1 torch thread" in node.log_text()
    msg = client.wait_for_diagnostics(lambda m: True, TIMEOUT_S, fresh=True)
    assert rh.diagnostic_values(msg)["workers"] == "2 workers x 1 torch thread"


def test_camera_info_without_images_is_reported_as_lost_images(client, node):
    from msg_adapters import make_camera_info

    before = _warning_count(client, "lost_depth_images")
    info = make_camera_info(K, 640, 480)
    deadline = time.monotonic() + 8.0
    while time.monotonic() < deadline:  # camera info at 20 Hz, no images
        info.header.stamp.sec, info.header.stamp.nanosec = divmod(rh.next_stamp_ns(), 10**9)
        client.pub_info.publish(info)
        time.sleep(0.05)
    values = _wait_warning(client, node, "lost_depth_images", before)
    text = values["last_warning/lost_depth_images"]
    assert "FASTRTPS_DEFAULT_PROFILES_FILE" in text and "every process" in text.lower()
    assert float(values["camera_info_rate_hz"]) > 5.0
    assert "lost_depth_images" in node.log_text()
    _assert_answers_good_frame(client, node)


def test_sigterm_shuts_down_cleanly(client, node):
    assert node.alive
    t0 = time.monotonic()
    code = node.stop(timeout_s=20.0)
    assert code == 0, node.log_text()[-3000:]
    assert time.monotonic() - t0 < 15.0
    assert "Traceback" not in node.log_text()


def test_make_camera_info_used_by_client_is_valid():
    # the helper's messages are what a camera driver sends: K round-trips
    info = make_camera_info(K, 640, 480)
    np.testing.assert_array_equal(np.asarray(info.k).reshape(3, 3), K)
