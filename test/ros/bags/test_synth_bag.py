"""``gpv-pose synth-bag``: what a camera would publish, plus ground truth markers."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from gpv_pose_core.categories import category_by_id
from gpv_pose_core.data.synth import SceneConfig, generate_scene
from gpv_pose_ros.bags import synth_bag
from gpv_pose_ros.bags.bag_io import BagError, BagReader, stamp_to_ns
from gpv_pose_ros.bags.replay_records import HANDLE_TEXT_PREFIX, records_from_markers

SEED = 11
FRAMES = 2
RATE_HZ = 4.0


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("synth") / "bag"
    summary = synth_bag.write_synth_bag(path, frames=FRAMES, rate_hz=RATE_HZ, objects=3, seed=SEED)
    return path, summary


def _messages(path):
    with BagReader(path) as reader:
        topics = reader.topics
        msgs = [(m.topic, m.timestamp_ns, m.to_message()) for m in reader.messages()]
    return topics, msgs


def test_topics_types_and_stamps(bag):
    path, summary = bag
    topics, msgs = _messages(path)
    assert topics == {
        "/depth/image": "sensor_msgs/msg/Image",
        "/depth/camera_info": "sensor_msgs/msg/CameraInfo",
        "/instances": "sensor_msgs/msg/Image",
        "/ground_truth/markers": "visualization_msgs/msg/MarkerArray",
    }
    expected = [synth_bag.DEFAULT_START_NS + i * int(1e9 / RATE_HZ) for i in range(FRAMES)]
    assert list(summary.stamps_ns) == expected
    for topic in topics:
        stamps = [t for name, t, _ in msgs if name == topic]
        assert stamps == expected, topic
    for name, t, msg in msgs:
        headers = [mk.header for mk in msg.markers] if name.endswith("markers") else [msg.header]
        for header in headers:
            assert stamp_to_ns(header.stamp) == t
            assert header.frame_id == synth_bag.DEFAULT_FRAME_ID


def test_contents_equal_the_generated_scenes(bag):
    path, summary = bag
    _, msgs = _messages(path)
    for i, stamp in enumerate(summary.stamps_ns):
        scene = generate_scene(SEED + i, SceneConfig(split="test", objects_min=3, objects_max=3))
        frame = {name: msg for name, t, msg in msgs if t == stamp}
        depth, labels = frame["/depth/image"], frame["/instances"]
        info = frame["/depth/camera_info"]
        assert depth.encoding == "16UC1" and labels.encoding == "16UC1"
        assert (depth.height, depth.width) == scene.depth_mm.shape
        got_depth = np.frombuffer(bytes(depth.data), "<u2").reshape(depth.height, depth.width)
        np.testing.assert_array_equal(got_depth, scene.depth_mm)
        got_labels = np.frombuffer(bytes(labels.data), "<u2").reshape(labels.height, labels.width)
        np.testing.assert_array_equal(got_labels, scene.instances)
        np.testing.assert_allclose(np.array(info.k).reshape(3, 3), scene.K)
        assert (info.width, info.height) == (depth.width, depth.height)

        truth = {r.instance_label: r for r in records_from_markers(frame["/ground_truth/markers"])}
        assert sorted(truth) == sorted(o.instance_label for o in scene.objects)
        assert summary.objects_per_frame[i] == len(scene.objects)
        for obj in scene.objects:
            rec = truth[obj.instance_label]
            assert rec.category == category_by_id(obj.category_id).name
            assert obj.instance_label // 1000 == obj.category_id
            np.testing.assert_allclose(rec.rotation, obj.rotation, atol=1e-6)
            np.testing.assert_allclose(rec.translation, obj.translation, atol=1e-9)
            np.testing.assert_allclose(rec.size, obj.size, atol=1e-9)
            if rec.category == "mug":
                assert rec.handle_visible == bool(obj.handle_visible)
            else:
                assert rec.handle_visible is None
        # every labelled pixel belongs to a listed object
        present = set(np.unique(scene.instances).tolist()) - {0}
        assert present <= set(truth)


def test_marker_convention(bag):
    path, _ = bag
    _, msgs = _messages(path)
    markers = next(msg for name, _, msg in msgs if name == "/ground_truth/markers").markers
    assert markers[0].action == markers[0].DELETEALL
    cubes = [m for m in markers if m.type == m.CUBE]
    for cube in cubes:
        ns = {(m.ns, m.type) for m in markers if m.id == cube.id}
        assert (cube.ns + "/edges", cube.LINE_LIST) in ns
        assert (cube.ns + "/label", cube.TEXT_VIEW_FACING) in ns
        if cube.ns == "mug":
            assert cube.text.startswith(HANDLE_TEXT_PREFIX)


def test_cli_sqlite3_custom_topics(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    synth_bag.add_arguments(parser)
    out = tmp_path / "cli_bag"
    args = parser.parse_args(
        [str(out), "--frames", "1", "--objects", "2", "--storage", "sqlite3",
         "--depth-topic", "/cam/depth", "--instances-topic", "/seg/labels"]
    )
    assert synth_bag.run(args) == 0
    assert "wrote 1 frames" in capsys.readouterr().out
    with BagReader(out) as reader:
        assert reader.storage == "sqlite3"
        assert set(reader.topics) == {
            "/cam/depth", "/depth/camera_info", "/seg/labels", "/ground_truth/markers"
        }
    assert synth_bag.run(args) == 1  # exists already: a clear error, not a traceback
    assert "exists already" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [({"frames": 0}, "--frames"), ({"rate_hz": 0.0}, "--rate"), ({"objects": 0}, "--objects")],
)
def test_bad_arguments(tmp_path, kwargs, message):
    with pytest.raises(BagError, match=message):
        synth_bag.write_synth_bag(tmp_path / "b", **kwargs)


def test_through_the_gpv_pose_dispatcher(tmp_path, capsys):
    from gpv_pose_ros.cli import main

    out = tmp_path / "b"
    assert main(["synth-bag", str(out), "--frames", "2", "--rate", "20", "--objects", "1"]) == 0
    assert "wrote 2 frames" in capsys.readouterr().out
    with BagReader(out) as reader:
        stamps = [m.timestamp_ns for m in reader.messages(["/depth/image"])]
    assert stamps[1] - stamps[0] == 50_000_000
