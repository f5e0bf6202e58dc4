"""``gpv-pose bench --node``: its pieces, and a short real run against the node process."""

from __future__ import annotations

import json
import os
import time

import numpy as np
import pytest

from gpv_pose_ros.bags.bag_io import cdr_header, cdr_to_message
from gpv_pose_ros.tools import node_bench
from gpv_pose_ros.tools.node_bench import use_large_message_dds_profile

# Fast DDS reads its profile once per process, at the first participant: set it at collection,
# before any test of any module creates one, so 640x480 images reach best-effort readers.
use_large_message_dds_profile()


def test_rss_growth_windows():
    samples = list(range(10))  # under three minutes of 1 s samples: thirds
    first, last = node_bench.rss_growth(samples)
    assert (first, last) == (np.mean([0, 1, 2]), np.mean([7, 8, 9]))
    long_run = [100.0] * 60 + [110.0] * 480 + [130.0] * 60
    assert node_bench.rss_growth(long_run) == (100.0, 130.0)
    assert all(np.isnan(v) for v in node_bench.rss_growth([]))


def test_restamp_changes_only_the_stamp():
    frames = node_bench.make_frames(1, 2, seed=3)
    frame = frames[0]
    before = [cdr_to_message(bytes(r), t) for r, t in (
        (frame.depth, "sensor_msgs/msg/Image"), (frame.labels, "sensor_msgs/msg/Image"))]
    depth, info, labels = frame.restamp(1_700_000_123_000_000_456)
    for raw in (depth, info, labels):
        assert cdr_header(raw)[0] == 1_700_000_123_000_000_456
    after = [cdr_to_message(depth, "sensor_msgs/msg/Image"),
             cdr_to_message(labels, "sensor_msgs/msg/Image")]
    for a, b in zip(before, after, strict=True):
        assert bytes(a.data) == bytes(b.data) and a.encoding == b.encoding
        assert a.header.frame_id == b.header.frame_id
    labels_img = np.frombuffer(bytes(after[1].data), "<u2")
    assert len(set(np.unique(labels_img).tolist()) - {0}) == 2  # exactly two objects
    assert (after[0].width, after[0].height) == (640, 480)


def test_dds_profile_env_respects_user_choice(tmp_path):
    env = node_bench.large_message_dds_env({"PATH": "/bin"})
    profile = env["FASTRTPS_DEFAULT_PROFILES_FILE"]
    assert "<segment_size>16777216</segment_size>" in open(profile).read()
    mine = {"FASTRTPS_DEFAULT_PROFILES_FILE": str(tmp_path / "mine.xml")}
    assert node_bench.large_message_dds_env(mine) == mine
    cyclone = {"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"}
    assert node_bench.large_message_dds_env(cyclone) == cyclone


def test_dds_profile_found_in_an_ament_prefix_or_a_clear_error(tmp_path, monkeypatch):
    share = tmp_path / "prefix" / "share" / "gpv_pose" / "config"
    share.mkdir(parents=True)
    (share / "fastdds_large_data.xml").write_text("<profiles/>")
    monkeypatch.setattr(node_bench, "_PACKAGE_ROOT", tmp_path / "no_checkout")
    monkeypatch.setattr(node_bench.sys, "prefix", str(tmp_path / "no_env"))
    env = {"AMENT_PREFIX_PATH": f"{tmp_path / 'other'}{os.pathsep}{tmp_path / 'prefix'}"}
    assert node_bench.large_message_profile_path(env) == share / "fastdds_large_data.xml"
    assert node_bench.large_message_dds_env(env)["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(
        share / "fastdds_large_data.xml")
    with pytest.raises(FileNotFoundError, match="FASTRTPS_DEFAULT_PROFILES_FILE"):
        node_bench.large_message_profile_path({})


def test_node_process_reports_a_failed_start(tmp_path):
    proc = node_bench.NodeProcess({"checkpoint": str(tmp_path / "missing.safetensors")},
                                  log_path=tmp_path / "node.log").start()
    deadline = time.monotonic() + 60
    while proc.alive() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not proc.alive()
    assert proc.stop() == 1
    assert "missing.safetensors" in proc.log_text()


def test_cli_merges_node_options():
    from gpv_pose_ros.cli import build_parser

    argv = ["bench", "--node", "--node-duration", "3", "--node-rate", "7", "--node-objects", "2"]
    args = build_parser(argv).parse_args(argv)
    assert args.node and args.node_duration == 3 and args.node_rate == 7
    assert args.node_objects == 2 and args.node_json is None and args.node_workers is None
    argv += ["--node-workers", "2"]
    assert build_parser(argv).parse_args(argv).node_workers == 2


def test_packaged_models_go_to_the_node_by_name(tmp_path):
    from gpv_pose_core.model.checkpoints import PACKAGED_MODELS, packaged_model_path

    for spec in (None, "default", *PACKAGED_MODELS):
        file, description = node_bench.ensure_checkpoint(spec, tmp_path)
        expected = spec or "default"
        assert file == packaged_model_path(expected)
        assert description.startswith("packaged model")
        assert node_bench.node_checkpoint_parameter(spec, file) == expected
    mine = tmp_path / "mine.safetensors"
    file, _ = node_bench.ensure_checkpoint(mine, tmp_path)
    assert node_bench.node_checkpoint_parameter(mine, file) == str(mine)
    # random weights (no packaged model): by path
    random_file = tmp_path / "random_weights.safetensors"
    assert node_bench.node_checkpoint_parameter(None, random_file) == str(random_file)


def test_short_benchmark_against_the_node(tmp_path):
    from gpv_pose_core.model.checkpoints import save_checkpoint
    from gpv_pose_core.model.network import GPVNet

    checkpoint = tmp_path / "random.safetensors"
    save_checkpoint(checkpoint, GPVNet().eval())  # timing only
    args = type("Args", (), {})()
    args.node_duration, args.node_rate, args.node_objects = 3.0, 3.0, 2
    args.node_checkpoint, args.node_warmup = checkpoint, 1.0
    args.node_json, args.node_log = tmp_path / "bench.json", tmp_path / "node.log"
    args.node_workers, args.samples = 2, 2
    args.refine_box, args.refine_handle, args.refine_faces = False, False, False
    args.refine_laptop, args.refine_axis, args.refine_heading = False, False, False
    args.refine_up = False
    assert node_bench.run(args) == 0, args.node_log.read_text()
    result = json.loads(args.node_json.read_text())
    # ~3 Hz for 3 s; the publisher sleeps to the schedule, so 8..10 frames are sent
    assert 8 <= result["frames_sent"] <= 10
    assert 1 <= result["frames_answered"] <= result["frames_sent"]
    assert result["dropped_frames"] == result["frames_sent"] - result["frames_answered"]
    assert 0 < result["latency_p50_ms"] <= result["latency_p95_ms"] <= result["latency_max_ms"]
    assert result["rss_samples"] >= 2 and result["rss_first_mib"] > 50
    assert len(result["rss_mib"]) == result["rss_samples"]
    assert result["rss_first_mib"] == pytest.approx(np.mean(result["rss_mib"][:1]), abs=0.01)
    assert result["model"].startswith("checkpoint")
    assert 0 < result["node_cpu_percent"] < 100 * os.cpu_count() + 50
    assert result["load_average_1min"] >= 0
    assert result["workers"].startswith("2 workers x ")  # --node-workers reached the node
    assert "(2 draws averaged)" in args.node_log.read_text()  # and --samples
    assert "box refinement off" in args.node_log.read_text()  # and --no-refine-box
    assert "mug handle refinement off" in args.node_log.read_text()  # and --no-refine-handle
    assert "camera face refinement off" in args.node_log.read_text()  # and --no-refine-faces
    assert "laptop refinement off" in args.node_log.read_text()  # and --no-refine-laptop
    assert "axis refinement off" in args.node_log.read_text()  # and --no-refine-axis
