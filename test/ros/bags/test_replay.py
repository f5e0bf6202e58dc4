"""``gpv-pose replay``: offline over a small synthetic bag, error maths, JSON lines format."""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np
import pytest
import torch

from gpv_pose_core.categories import category_by_name
from gpv_pose_core.model.checkpoints import save_checkpoint
from gpv_pose_core.model.network import GPVNet
from gpv_pose_ros.bags import replay, replay_live, synth_bag
from gpv_pose_ros.bags.bag_io import BagReader, cdr_header
from gpv_pose_ros.bags.replay_errors import (
    ErrorSummary,
    match_frame,
    nocs_metrics_text,
    nocs_result_entry,
    rotation_error_deg,
)
from gpv_pose_ros.bags.replay_live import DIAGNOSTICS_TOPIC, DIAGNOSTICS_TYPE, ReceivedMessage
from gpv_pose_ros.bags.replay_records import (
    FrameRecord,
    InputTopics,
    ObjectRecord,
    frame_to_json_line,
)
from gpv_pose_ros.tools.node_bench import use_large_message_dds_profile

# Fast DDS reads its profile once per process, at the first participant: set it at collection,
# before any test of any module creates one, so 640x480 images reach best-effort readers.
use_large_message_dds_profile()

# Known network outputs: zero last-layer weights, chosen biases (rotation = identity,
# translation = point mean + T_BIAS_M, size = category mean size + SIZE_BIAS_M).
T_BIAS_M = np.array([0.01, -0.02, 0.03])
SIZE_BIAS_M = np.array([0.005, 0.010, -0.004])


def known_output_checkpoint(path) -> None:
    """A GPVNet checkpoint whose pose outputs do not depend on the points (see module top)."""
    torch.manual_seed(0)
    net = GPVNet().eval()
    with torch.no_grad():
        heads = net.posenet
        for head, axis in ((heads.rot_green, [0.0, 1.0, 0.0]), (heads.rot_red, [1.0, 0.0, 0.0])):
            head.conv4.weight.zero_()
            head.conv4.bias.copy_(torch.tensor([3.0, *axis]))
        heads.ts.conv4.weight.zero_()
        heads.ts.conv4.bias.copy_(torch.tensor([*T_BIAS_M, *SIZE_BIAS_M], dtype=torch.float32))
    save_checkpoint(path, net)


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory):
    root = tmp_path_factory.mktemp("replay")
    bag = root / "bag"
    synth_bag.write_synth_bag(bag, frames=2, rate_hz=5.0, objects=2, seed=5)
    checkpoint = root / "known.safetensors"
    known_output_checkpoint(checkpoint)
    return root, bag, checkpoint


def _parse(argv):
    parser = argparse.ArgumentParser()
    replay.add_arguments(parser)
    return parser.parse_args([str(a) for a in argv])


def _bag_frames(bag):
    """stamp -> (depth mm, labels, K) decoded independently of replay's code."""
    out = {}
    with BagReader(bag) as reader:
        msgs = [m for m in reader.messages(["/depth/image", "/instances", "/depth/camera_info"])]
    for m in msgs:
        msg = m.to_message()
        entry = out.setdefault(m.timestamp_ns, {})
        if m.topic == "/depth/camera_info":
            entry["K"] = np.array(msg.k).reshape(3, 3)
        else:
            arr = np.frombuffer(bytes(msg.data), "<u2").reshape(msg.height, msg.width)
            entry["depth" if m.topic == "/depth/image" else "labels"] = arr
    return out


def test_offline_replay_json_and_output_bag(small_bag, capsys):
    root, bag, checkpoint = small_bag
    out_json, out_bag = root / "poses.jsonl", root / "out_bag"
    # the known network's poses exactly: --no-refine-box / -handle / -faces / -laptop / -axis
    # / -heading / -up (the refinements have their own tests)
    args = _parse([bag, "--checkpoint", checkpoint, "--precision", "fp32", "--samples", "2",
                   "--no-refine-box", "--no-refine-handle", "--no-refine-faces",
                   "--no-refine-laptop", "--no-refine-axis", "--no-refine-heading",
                   "--no-refine-up", "--json", out_json, "--output", out_bag])
    assert replay.run(args) == 0
    printed = capsys.readouterr().out
    assert "2 synchronised frames" in printed
    assert "errors against ground truth" in printed and "NOCS AP" in printed

    lines = out_json.read_text().splitlines()
    frames = _bag_frames(bag)
    assert len(lines) == len(frames) == 2
    for line, (stamp_ns, data) in zip(lines, sorted(frames.items()), strict=True):
        record = json.loads(line)
        assert set(record) == {"stamp", "frame_id", "objects"}
        assert record["stamp"] == pytest.approx(stamp_ns / 1e9, abs=1e-6)
        assert record["frame_id"] == synth_bag.DEFAULT_FRAME_ID
        labels = data["labels"]
        present = [int(v) for v in np.unique(labels) if v]
        assert sorted(o["instance_label"] for o in record["objects"]) == present
        K, depth_m = data["K"], data["depth"].astype(np.float64) / 1000.0
        for obj in record["objects"]:
            assert set(obj) == {"category", "instance_label", "rotation", "translation", "size"}
            category = category_by_name(obj["category"])
            assert obj["instance_label"] // 1000 == category.id
            np.testing.assert_allclose(obj["rotation"], np.eye(3), atol=1e-5)
            np.testing.assert_allclose(
                obj["size"], np.array(category.mean_size_m) + SIZE_BIAS_M, atol=1e-5
            )
            # translation = mean of the object's back-projected depth points + bias
            v, u = np.nonzero((labels == obj["instance_label"]) & (depth_m > 0))
            z = depth_m[v, u]
            points = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], 1)
            np.testing.assert_allclose(
                obj["translation"], points.mean(0) + T_BIAS_M, atol=0.01
            )

    with BagReader(out_bag) as reader:
        assert set(reader.topics) == {"/gpv_pose/poses", "/gpv_pose/pose", "/gpv_pose/markers"}
        poses = list(reader.messages(["/gpv_pose/poses"]))
    assert [cdr_header(m.raw)[0] for m in poses] == sorted(frames)
    first = poses[0].to_message()
    assert len(first.poses) == len(json.loads(lines[0])["objects"])


def test_offline_without_packaged_model_says_so(small_bag, capsys, monkeypatch, tmp_path):
    _, bag, _ = small_bag
    from gpv_pose_core.model import checkpoints

    monkeypatch.setattr(checkpoints, "WEIGHTS_DIR", tmp_path / "no_weights")
    assert replay.run(_parse([bag])) == 2
    assert "--checkpoint" in capsys.readouterr().err


def test_missing_topic_is_reported(small_bag, capsys):
    _, bag, checkpoint = small_bag
    assert replay.run(_parse([bag, "--checkpoint", checkpoint, "--depth-topic", "/nope"])) == 1
    err = capsys.readouterr().err
    assert "/nope" in err and "/depth/image [sensor_msgs/msg/Image]" in err


def test_synchronised_frames_pair_by_stamp(small_bag):
    _, bag, _ = small_bag
    frames = replay.synchronised_frames(bag, InputTopics())
    assert [f.stamp_ns for f in frames] == sorted(_bag_frames(bag))
    for f in frames:
        assert cdr_header(f.depth_raw)[0] == cdr_header(f.labels_raw)[0] == f.stamp_ns


def _rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rot_x(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def test_rotation_error_symmetry_rule():
    spin = _rot_y(math.radians(70))
    tilt = _rot_x(math.radians(20))
    for name in ("bottle", "bowl", "can"):
        assert rotation_error_deg(spin, np.eye(3), name) == pytest.approx(0.0, abs=1e-6)
        assert rotation_error_deg(tilt, np.eye(3), name) == pytest.approx(20.0)
    assert rotation_error_deg(spin, np.eye(3), "camera") == pytest.approx(70.0)
    assert rotation_error_deg(spin, np.eye(3), "mug", True) == pytest.approx(70.0)
    assert rotation_error_deg(spin, np.eye(3), "mug", None) == pytest.approx(70.0)
    assert rotation_error_deg(spin, np.eye(3), "mug", False) == pytest.approx(0.0, abs=1e-6)


def _rec(category, label, t=(0, 0, 1), size=(0.1, 0.1, 0.1), rot=None, handle=None):
    return ObjectRecord(category, label, np.eye(3) if rot is None else rot,
                        np.array(t, float), np.array(size, float), handle)


def test_match_frame_and_summary():
    truth = [_rec("mug", 6001, handle=False), _rec("camera", 3001), _rec("can", 4001)]
    predicted = [
        _rec("mug", 6001, t=(0.03, 0, 1), rot=_rot_y(1.0)),  # handle hidden: spin is free
        _rec("camera", 3001, t=(0, 0.04, 1), size=(0.12, 0.1, 0.1), rot=_rot_x(0.1)),
        _rec("bowl", 2001),  # no such ground truth
    ]
    errors, missed, extra = match_frame(predicted, truth)
    assert (missed, extra) == (1, 1)
    by_cat = {e.category: e for e in errors}
    assert by_cat["mug"].rotation_deg == pytest.approx(0.0, abs=1e-6)
    assert by_cat["mug"].translation_cm == pytest.approx(3.0)
    assert by_cat["camera"].rotation_deg == pytest.approx(math.degrees(0.1))
    assert by_cat["camera"].size_cm == pytest.approx(2.0 / 3.0)
    summary = ErrorSummary()
    summary.add(predicted, truth)
    table = summary.per_category()
    assert table["all"]["count"] == 2
    assert table["all"]["translation_cm_mean"] == pytest.approx(3.5)
    assert "matched 2" in summary.format_table()


def test_json_line_format():
    frame = FrameRecord(1_700_000_000_250_000_000, "cam", [_rec("can", 4002, t=(1, 2, 3))])
    record = json.loads(frame_to_json_line(frame))
    assert record == {
        "stamp": pytest.approx(1_700_000_000.25),
        "frame_id": "cam",
        "objects": [{"category": "can", "instance_label": 4002,
                     "rotation": np.eye(3).tolist(), "translation": [1.0, 2.0, 3.0],
                     "size": [0.1, 0.1, 0.1]}],
    }


# --- live: the real node as its own process, fed over DDS --------------------------------------


@pytest.fixture(scope="module")
def live_node(small_bag):
    from gpv_pose_ros.tools.node_bench import NodeProcess

    root, _, checkpoint = small_bag
    node = NodeProcess({"checkpoint": str(checkpoint), "precision": "fp32", "refine_box": False,
                        "refine_handle": False, "refine_faces": False,
                        "refine_laptop": False, "refine_axis": False,
                        "refine_heading": False, "refine_up": False},
                       log_path=root / "node.log").start()
    yield node
    code = node.stop()
    assert code == 0, node.log_text(3000)


def test_live_replay_matches_known_outputs(small_bag, live_node, capsys):
    root, bag, _ = small_bag
    out_json, out_bag = root / "live.jsonl", root / "live_bag"
    args = _parse([bag, "--live", "--json", out_json, "--output", out_bag, "--timeout", "120"])
    assert replay.run(args) == 0, live_node.log_text(3000)
    printed = capsys.readouterr().out
    assert "answered 2" in printed and "latency" in printed and "NOCS AP" in printed

    frames = _bag_frames(bag)
    records = [json.loads(line) for line in out_json.read_text().splitlines()]
    assert [r["stamp"] for r in records] == pytest.approx([s / 1e9 for s in sorted(frames)])
    for record, (_, data) in zip(records, sorted(frames.items()), strict=True):
        labels, K = data["labels"], data["K"]
        depth_m = data["depth"].astype(np.float64) / 1000.0
        assert sorted(o["instance_label"] for o in record["objects"]) == [
            int(v) for v in np.unique(labels) if v
        ]
        for obj in record["objects"]:
            category = category_by_name(obj["category"])
            np.testing.assert_allclose(obj["rotation"], np.eye(3), atol=1e-5)
            np.testing.assert_allclose(
                obj["size"], np.array(category.mean_size_m) + SIZE_BIAS_M, atol=1e-5
            )
            v, u = np.nonzero((labels == obj["instance_label"]) & (depth_m > 0))
            z = depth_m[v, u]
            points = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], 1)
            np.testing.assert_allclose(obj["translation"], points.mean(0) + T_BIAS_M, atol=0.01)

    with BagReader(out_bag) as reader:
        topics = reader.topics
        counts = reader.message_counts()
        poses = list(reader.messages(["/gpv_pose/poses"]))
    for topic in ("/gpv_pose/poses", "/gpv_pose/pose", "/gpv_pose/markers", "/gpv_pose/overlay",
                  "/diagnostics"):
        assert topic in topics, topics
    assert counts["/gpv_pose/poses"] == 2
    assert counts["/gpv_pose/pose"] == sum(len(r["objects"]) for r in records)
    # the node's outputs carry the restamped (shifted to "now") input stamps
    stamps, original = [cdr_header(m.raw)[0] for m in poses], sorted(frames)
    assert [s - stamps[0] for s in stamps] == [o - original[0] for o in original]
    assert abs(stamps[0] - time.time_ns()) < 300 * 10**9


def test_live_replay_without_node_fails_clearly(small_bag, capsys, monkeypatch):
    _, bag, _ = small_bag
    args = _parse([bag, "--live", "--node-name", "/nobody_here", "--timeout", "2"])
    assert replay.run(args) == 1
    err = capsys.readouterr().err
    assert "no gpv_pose node answered" in err and "/nobody_here/poses" in err


def test_sync_with_sparse_late_camera_info_and_jittered_labels(tmp_path):
    """As a recording: one camera info, recorded after the first images; labels 5 ms late."""
    from std_msgs.msg import Header

    from gpv_pose_ros.bags.bag_io import BagWriter, ns_to_stamp
    from msg_adapters.camera_info import make_camera_info
    from msg_adapters.image import numpy_to_image

    path = tmp_path / "rec"
    base = 50 * 10**9
    with BagWriter(path) as bag:
        for i in range(4):
            stamp = base + i * 100_000_000
            head = Header(stamp=ns_to_stamp(stamp), frame_id="cam")
            late = Header(stamp=ns_to_stamp(stamp + 5_000_000), frame_id="cam")
            bag.write("/depth/image", numpy_to_image(np.ones((4, 4), np.uint16), "16UC1", head),
                      stamp + 1_000_000)
            bag.write("/instances", numpy_to_image(np.zeros((4, 4), np.uint16), "16UC1", late),
                      stamp + 9_000_000)
            if i == 0:
                bag.write("/depth/camera_info", make_camera_info(np.diag([5.0, 5.0, 1.0]), 4, 4,
                                                                 head), stamp + 20_000_000)
    problems: list[str] = []
    frames = replay.synchronised_frames(path, InputTopics(), 0.02, problems)
    assert [f.stamp_ns for f in frames] == [base + i * 100_000_000 for i in range(4)]
    assert problems == []
    assert [cdr_header(f.labels_raw)[0] - f.stamp_ns for f in frames] == [5_000_000] * 4
    # with a slop below the 5 ms offset nothing pairs
    assert replay.synchronised_frames(path, InputTopics(), 0.001) == []


def test_settle_ends_when_answers_stop_despite_periodic_diagnostics():
    """Frames the node dropped are never answered; periodic /diagnostics must not keep the
    replay waiting."""
    import threading
    import time

    from geometry_msgs.msg import PoseArray

    from gpv_pose_ros.bags.bag_io import message_to_cdr, ns_to_stamp

    received: list = []
    lock = threading.Lock()
    answer = PoseArray()
    answer.header.stamp = ns_to_stamp(10)
    received.append(ReceivedMessage("/gpv_pose/poses", "geometry_msgs/msg/PoseArray",
                                    0, time.monotonic(), message_to_cdr(answer)))
    stop = threading.Event()

    def diagnostics():
        while not stop.is_set():
            with lock:
                received.append(ReceivedMessage(
                    DIAGNOSTICS_TOPIC, DIAGNOSTICS_TYPE, 0, time.monotonic(), b""))
            time.sleep(0.05)

    thread = threading.Thread(target=diagnostics, daemon=True)
    thread.start()
    start = time.monotonic()
    replay_live._settle(received, lock, {10, 20}, settle_s=0.5, node_alive=None)
    waited = time.monotonic() - start
    stop.set()
    thread.join()
    assert 0.4 < waited < 3.0
    start = time.monotonic()
    replay_live._settle(received, lock, {10}, settle_s=5.0, node_alive=None)  # all answered
    assert time.monotonic() - start < 1.0


def test_live_replay_publishes_renamed_topics_to_the_node_inputs(small_bag, live_node, capsys):
    root, _, _ = small_bag
    bag = root / "renamed"
    names = synth_bag.BagTopics("/cam/depth/image_rect_raw", "/cam/depth/camera_info",
                                "/seg/panoptic", "/ground_truth/markers")
    summary = synth_bag.write_synth_bag(bag, frames=1, objects=1, seed=9, topics=names)
    out_json = root / "renamed.jsonl"
    args = _parse([bag, "--live", "--depth-topic", names.depth, "--info-topic", names.info,
                   "--instances-topic", names.instances, "--json", out_json, "--no-overlay"])
    assert replay.run(args) == 0, live_node.log_text(3000)
    records = [json.loads(line) for line in out_json.read_text().splitlines()]
    assert [r["stamp"] for r in records] == pytest.approx([summary.stamps_ns[0] / 1e9])
    assert len(records[0]["objects"]) == summary.objects_per_frame[0]


def test_offline_bad_frame_is_reported_not_fatal(tmp_path):
    from std_msgs.msg import Header

    from gpv_pose_core.estimator import PoseEstimator
    from gpv_pose_ros.bags.bag_io import BagWriter, ns_to_stamp
    from msg_adapters.camera_info import make_camera_info
    from msg_adapters.image import numpy_to_image

    path = tmp_path / "bad"
    with BagWriter(path) as bag:
        for i, label_shape in enumerate([(6, 6), (8, 8)]):  # frame 0: labels do not fit depth
            stamp = 10**9 * (i + 1)
            head = Header(stamp=ns_to_stamp(stamp), frame_id="cam")
            bag.write("/depth/camera_info", make_camera_info(np.diag([9.0, 9.0, 1.0]), 8, 8, head))
            bag.write("/depth/image", numpy_to_image(np.full((8, 8), 500, np.uint16), "16UC1",
                                                     head))
            bag.write("/instances", numpy_to_image(np.zeros(label_shape, np.uint16), "16UC1",
                                                   head))
    estimator = PoseEstimator(GPVNet(), precision="fp32")
    result = replay.replay_offline(path, estimator, progress=False)
    assert [f.stamp_ns for f in result.frames] == [2 * 10**9]
    assert result.frames[0].objects == []
    assert len(result.bad_frames) == 1 and result.bad_frames[0].startswith("1.000:")


def test_nocs_entries_of_perfect_predictions_score_100():
    """Our conversion to the NOCS result format (RT without scale, metric extents): exact
    predictions give AP 100 at every threshold; a 3 cm shift fails the 2 cm ones only."""
    from gpv_pose_core.evaluation.nocs_metrics import evaluate_results

    spin = _rot_y(0.4) @ _rot_x(0.2)
    truth = [_rec("camera", 3001, t=(0.1, 0.0, 0.7), size=(0.1, 0.12, 0.15), rot=spin),
             _rec("mug", 6001, t=(-0.1, 0.05, 0.9), size=(0.14, 0.09, 0.11), handle=False)]
    perfect = evaluate_results([nocs_result_entry(truth, truth)])
    for name in ("camera", "mug"):
        for key in ("iou25", "iou50", "iou75", "5deg2cm", "5deg5cm", "10deg10cm"):
            assert perfect[name][key] == pytest.approx(100.0), (name, key)
    shifted = [ObjectRecord(t.category, t.instance_label, t.rotation,
                            t.translation + np.array([0.03, 0.0, 0.0]), t.size)
               for t in truth]
    scores = evaluate_results([nocs_result_entry(shifted, truth)])
    assert scores["camera"]["5deg2cm"] == pytest.approx(0.0)
    assert scores["camera"]["5deg5cm"] == pytest.approx(100.0)
    assert "100.0" in nocs_metrics_text([nocs_result_entry(truth, truth)])
