"""Node parameters: validation, the YAML file in config/, and a node configured from YAML."""

from __future__ import annotations

import signal
import sys
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import ros_helpers as rh  # noqa: E402

from gpv_pose_ros.node.params import (  # noqa: E402
    PARAMETER_DESCRIPTIONS,
    NodeParams,
    ParameterError,
    parse_category_id_map,
)
from msg_adapters import marker_array_to_objects, pose_to_matrix  # noqa: E402

CONFIG = rh.REPO_ROOT / "config" / "gpv_pose.yaml"
K = np.array([[577.5, 0.0, 319.5], [0.0, 577.5, 239.5], [0.0, 0.0, 1.0]])


def test_config_yaml_holds_every_parameter_with_its_default():
    block = yaml.safe_load(CONFIG.read_text())["/**"]["ros__parameters"]
    names = {f.name for f in fields(NodeParams)}
    # category_id_map is documented (commented out) because an empty list has no ROS type
    assert set(block) == names - {"category_id_map"}
    assert NodeParams.from_mapping(block) == NodeParams()
    assert set(PARAMETER_DESCRIPTIONS) == names


def test_category_id_map_parsing():
    assert parse_category_id_map(["7:1", " 9:6 ", "3:0"]) == {7: 1, 9: 6, 3: 0}
    assert parse_category_id_map([]) == {} and parse_category_id_map(None) == {}
    for bad, words in ((["7-1"], "not 'from:to'"), (["a:1"], "not 'from:to'"),
                       (["0:1"], "ids must be"), (["7:1", "7:2"], "twice")):
        with pytest.raises(ParameterError, match=words):
            parse_category_id_map(bad)


@pytest.mark.parametrize(
    "values, words",
    [
        ({"precision": "fp64"}, "precision"),
        ({"qos_reliability": "sometimes"}, "qos_reliability"),
        ({"label_8bit_mode": "rgb"}, "label_8bit_mode"),
        ({"num_points": 64}, "num_points"),
        ({"max_objects": -1}, "max_objects"),
        ({"samples": 0}, "samples"),
        ({"samples": 17}, "samples"),
        ({"sync_slop_s": -0.1}, "sync_slop_s"),
        ({"diagnostics_period_s": 0.0}, "diagnostics_period_s"),
        ({"publish_overlay": 1}, "true or false"),
        ({"refine_box": "yes"}, "refine_box"),
        ({"refine_handle": 0}, "refine_handle"),
        ({"refine_faces": "no"}, "refine_faces"),
        ({"refine_laptop": 1.0}, "refine_laptop"),
        ({"num_points": 1.5}, "integer"),
        ({"bogus": 1}, "unknown parameters"),
    ],
)
def test_invalid_values_raise(values, words):
    with pytest.raises(ParameterError, match=words):
        NodeParams.from_mapping(values)


def test_integers_accepted_for_float_parameters():
    params = NodeParams.from_mapping({"sync_slop_s": 1, "category_id_map": ["7:1"]})
    assert params.sync_slop_s == 1.0 and isinstance(params.sync_slop_s, float)
    assert params.category_map == {7: 1}


@pytest.mark.ros
def test_node_configured_from_yaml_with_namespace_remaps_and_category_map(tmp_path):
    checkpoint = rh.make_known_checkpoint(tmp_path / "known.safetensors")
    params_file = tmp_path / "params.yaml"
    params_file.write_text(yaml.safe_dump({"/**": {"ros__parameters": {
        "checkpoint": str(checkpoint), "num_points": 128, "min_valid_points": 10,
        "precision": "fp32", "seed": 3, "category_id_map": ["7:1", "6:0"],
        "sync_slop_s": 0.05, "qos_depth": 3, "diagnostics_period_s": 0.5, "samples": 2,
        "refine_box": False, "refine_handle": False, "refine_faces": False,
        "refine_laptop": False, "refine_axis": False, "refine_heading": False,
        "refine_up": False, "handle_network": False,
    }}}))
    node = rh.NodeProcess(
        params_file=params_file, namespace="robot1",
        remaps={"depth/image": "/cam/depth", "instances": "/seg/labels"},
        log_path=tmp_path / "node.log").start()
    client = None
    try:
        # default QoS (best effort): the client publishes best effort too
        client = rh.RosTestClient(namespace="robot1", reliable=False,
                                  depth_topic="/cam/depth", instances_topic="/seg/labels")
        client.wait_for_node(90.0, node)
        got = client.get_parameters(
            ["checkpoint", "num_points", "category_id_map", "sync_slop_s", "qos_reliability",
             "qos_depth", "publish_overlay", "samples", "refine_box", "refine_handle",
             "refine_faces", "refine_laptop", "refine_axis", "refine_heading", "refine_up",
             "handle_network"])
        assert got == {
            "checkpoint": str(checkpoint), "num_points": 128, "category_id_map": ["7:1", "6:0"],
            "sync_slop_s": 0.05, "qos_reliability": "best_effort", "qos_depth": 3,
            "publish_overlay": False, "samples": 2, "refine_box": False,
            "refine_handle": False, "refine_faces": False, "refine_laptop": False,
            "refine_axis": False, "refine_heading": False, "refine_up": False,
            "handle_network": False,
        }
        assert "128 points per object (2 draws averaged)" in node.log_text()
        assert "box refinement off" in node.log_text()
        assert "mug handle refinement off" in node.log_text()
        assert "laptop refinement off" in node.log_text()
        assert "camera face refinement off" in node.log_text()
        assert "camera heading check off" in node.log_text()
        assert "up check off" in node.log_text()
        assert "bottle and can axis refinement off" in node.log_text()
        # parameters are read once: changing one at run time is refused with a reason
        (result,) = client.set_parameters({"max_objects": 2})
        assert not result.successful and "read-only" in result.reason
        assert client.get_parameters(["max_objects"]) == {"max_objects": 0}
        objects = [rh.FlatObject(7001, (100, 100, 180, 200), 0.7),
                   rh.FlatObject(6001, (300, 300, 360, 360), 0.9)]
        depth, labels, means = rh.make_flat_scene(objects, K)
        out = None
        for _ in range(5):  # best effort: allow a lost first frame
            out = client.request(depth, labels, K, timeout_s=10.0)
            if out is not None:
                break
        assert out is not None, node.log_text()[-3000:]
        # 7001 -> bottle 1001; the mug (6 -> 0) became background
        assert [(o.category, o.instance_label) for o in marker_array_to_objects(out.markers)] \
            == [("bottle", 1001)]
        R, t = pose_to_matrix(out.poses.poses[0])
        np.testing.assert_allclose(R, np.diag([1.0, -1.0, -1.0]), atol=1e-5)
        assert abs(t[2] - 0.7) < 1e-3
        assert np.linalg.norm(t[:2] - means[7001][:2]) < 0.02
        assert out.poses.header.frame_id == "camera"
    finally:
        if client is not None:
            client.close()
        assert node.stop(sig=signal.SIGINT) == 0, node.log_text()[-3000:]  # Ctrl-C


@pytest.mark.ros
def test_invalid_parameter_stops_start_up_with_a_clear_message(tmp_path):
    node = rh.NodeProcess(params={"qos_reliability": "sometimes"},
                          log_path=tmp_path / "bad.log").start()
    code = node.wait_exit(60.0)
    text = node.log_text()
    node.stop()
    assert code == 1, text
    assert "qos_reliability" in text and "best_effort" in text
    assert "Traceback" not in text


@pytest.mark.ros
def test_unusable_device_stops_start_up_with_a_clear_message(tmp_path):
    import torch

    device = "tpu" if torch.cuda.is_available() else "cuda:0"
    checkpoint = rh.make_known_checkpoint(tmp_path / "known.safetensors")
    node = rh.NodeProcess(params={"checkpoint": str(checkpoint), "device": device},
                          log_path=tmp_path / "bad.log").start()
    code = node.wait_exit(60.0)
    text = node.log_text()
    node.stop()
    assert code == 1, text
    assert f"device={device!r}" in text and "Traceback" not in text


@pytest.mark.ros
def test_missing_checkpoint_stops_start_up_with_a_clear_message(tmp_path):
    missing = tmp_path / "nope.safetensors"
    node = rh.NodeProcess(params={"checkpoint": str(missing)},
                          log_path=tmp_path / "bad.log").start()
    code = node.wait_exit(60.0)
    text = node.log_text()
    node.stop()
    assert code == 1, text
    assert "nope.safetensors" in text and "Traceback" not in text


@pytest.mark.ros
def test_latched_camera_info_published_once_before_the_images(tmp_path):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo

    from msg_adapters import make_camera_info

    checkpoint = rh.make_known_checkpoint(tmp_path / "known.safetensors")
    client = rh.RosTestClient(client_name="latched_client")
    latched = client.node.create_publisher(
        CameraInfo, "depth/camera_info",
        QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                   reliability=ReliabilityPolicy.RELIABLE,
                   durability=DurabilityPolicy.TRANSIENT_LOCAL))
    info = make_camera_info(K, 640, 480)
    info.header.frame_id = "camera"
    latched.publish(info)  # once, before the node exists
    node = rh.NodeProcess(
        params={"checkpoint": str(checkpoint), "num_points": 128, "precision": "fp32",
                "camera_info_latched": True, **rh.RELIABLE_PARAMS},
        log_path=tmp_path / "node.log").start()
    try:
        client.wait_for_node(90.0, node, require_camera_info=False)
        depth, labels, _ = rh.make_flat_scene([rh.FlatObject(4001, (200, 200, 260, 300), 0.6)], K)
        out = None
        for _ in range(3):
            d, lab, _, stamp = client.frame_messages(depth, labels, K)
            client.publish_messages(d, lab, None)  # images only: the info is the latched one
            out = client.wait_for_outputs(stamp, 15.0)
            if out is not None:
                break
        assert out is not None, node.log_text()[-3000:]
        assert [o.instance_label for o in marker_array_to_objects(out.markers)] == [4001]
    finally:
        client.close()
        assert node.stop() == 0, node.log_text()[-3000:]
