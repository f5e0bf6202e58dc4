"""The packaged models in the live node, against synthetic ground truth.

Each packaged model (``default``: 1028 points, ``fast``: 256 points) is loaded by name
(``checkpoint:=""`` and ``checkpoint:=fast``); skipped where this checkout lacks its file. The node
must say at start-up which model it runs, at how many points and in which precision, give the
same poses as the estimator run directly with the same seed, and be close to the ground truth.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import ros_helpers as rh  # noqa: E402

from gpv_pose_core.categories import is_rotationally_symmetric  # noqa: E402
from gpv_pose_core.model.checkpoints import packaged_model_path, read_metadata  # noqa: E402
from gpv_pose_core.model.network import HEAD_WIDTH  # noqa: E402
from msg_adapters import marker_array_to_objects  # noqa: E402

pytestmark = pytest.mark.ros

# Acceptance bounds for the packaged model on clean synthetic scenes (test split shapes).
MAX_MEDIAN_TRANSLATION_ERROR_M = 0.03
# The packaged model is short-trained: symmetric categories are a few degrees off, camera, laptop
# and mug often tens of degrees (README), so the bound is on the median over five scenes.
MAX_MEDIAN_ROTATION_ERROR_DEG = 30.0
MAX_MEDIAN_SIZE_ERROR = 0.25  # relative, per axis


def _rotation_error_deg(R_pred, R_gt, symmetric):
    if symmetric:
        cos = np.clip(np.dot(R_pred[:, 1], R_gt[:, 1]), -1.0, 1.0)
    else:
        cos = np.clip((np.trace(R_pred @ R_gt.T) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)))


@pytest.mark.parametrize("name, param", [("default", ""), ("fast", "fast")])
def test_packaged_model_in_live_node_against_ground_truth(tmp_path, name, param):
    from gpv_pose_core.data.synth import SceneConfig, generate_scene
    from gpv_pose_core.estimator import PoseEstimator

    path = packaged_model_path(name)
    if not path.is_file():
        pytest.skip(f"no packaged model {name!r} at {path} (written by the training workflow)")
    points = int(read_metadata(path)["num_points_train"])

    seeds = (101, 202, 303, 404, 505)
    scenes = [generate_scene(seed, SceneConfig(split="test")) for seed in seeds]
    node = rh.NodeProcess(
        params={"checkpoint": param, "precision": "fp32", "seed": 5, **rh.RELIABLE_PARAMS},
        log_path=tmp_path / "node.log").start()
    client = rh.RosTestClient()
    estimator = PoseEstimator.from_checkpoint(param or None, precision="fp32", seed=5)
    assert estimator.num_points == points
    width = estimator.network.head_width  # release 8's heads: 512 of the design's 1,024
    heads = "" if width == HEAD_WIDTH else f", pose heads pruned to {width} channels"
    t_err, r_err, s_err = [], [], []
    try:
        client.wait_for_node(120.0, node)
        assert (f"model {name} (packaged, {path.name}){heads}, {points} points per object"
                in node.log_text()), node.log_text()[-2000:]
        assert "precision fp32, box refinement on" in node.log_text()
        client.request(scenes[0].depth_mm, scenes[0].instances.astype(np.uint16),
                       scenes[0].K, timeout_s=60.0)  # the first may miss its camera info
        for scene in scenes:
            labels = scene.instances.astype(np.uint16)
            out = client.request(scene.depth_mm, labels, scene.K, timeout_s=60.0)
            assert out is not None, node.log_text()[-3000:]
            got = {o.instance_label: o for o in marker_array_to_objects(out.markers)}
            offline = {p.instance_label: p for p in
                       estimator.estimate(scene.depth_mm, labels, scene.K)}
            assert set(got) == set(offline)
            for label, pose in offline.items():  # same seed, same model: same result
                np.testing.assert_allclose(got[label].translation, pose.translation, atol=1e-4)
                np.testing.assert_allclose(got[label].rotation, pose.rotation, atol=1e-4)
                np.testing.assert_allclose(got[label].size, pose.size, atol=1e-4)
            for gt in scene.objects:
                if gt.instance_label not in got:
                    continue
                pred = got[gt.instance_label]
                t_err.append(np.linalg.norm(pred.translation - gt.translation))
                r_err.append(_rotation_error_deg(
                    pred.rotation, gt.rotation,
                    is_rotationally_symmetric(gt.category_id, gt.handle_visible)))
                s_err.extend(np.abs(pred.size - gt.size) / gt.size)
    finally:
        client.close()
        node.stop()
    assert len(t_err) >= 3, "too few objects were estimated"
    assert np.median(t_err) < MAX_MEDIAN_TRANSLATION_ERROR_M, t_err
    assert np.median(r_err) < MAX_MEDIAN_ROTATION_ERROR_DEG, r_err
    assert np.median(s_err) < MAX_MEDIAN_SIZE_ERROR, s_err


def test_a_pruned_model_file_in_the_live_node(tmp_path):
    """A model file whose pose heads were pruned (``gpv-pose prune``, ``train --head-width``)
    loads by path in the node, which says so at start-up and gives the estimator's poses."""
    from gpv_pose_core.data.synth import SceneConfig, generate_scene
    from gpv_pose_core.estimator import PoseEstimator
    from gpv_pose_core.model.checkpoints import load_network, save_checkpoint
    from gpv_pose_core.model.pruning import prune_heads

    source = packaged_model_path("fast")
    if not source.is_file():
        pytest.skip(f"no packaged model 'fast' at {source}")
    metadata = {k: v for k, v in read_metadata(source).items()
                if k in ("num_points_train", "model")}
    path = save_checkpoint(tmp_path / "pruned.safetensors",
                           prune_heads(load_network(source), 256), metadata, half=True)
    scene = generate_scene(101, SceneConfig(split="test"))
    labels = scene.instances.astype(np.uint16)
    node = rh.NodeProcess(
        params={"checkpoint": str(path), "precision": "fp32", "seed": 5, **rh.RELIABLE_PARAMS},
        log_path=tmp_path / "node.log").start()
    client = rh.RosTestClient()
    estimator = PoseEstimator.from_checkpoint(path, precision="fp32", seed=5)
    assert estimator.network.head_width == 256
    try:
        client.wait_for_node(120.0, node)
        assert f"model {path}, pose heads pruned to 256 channels, 256 points per object" in \
            node.log_text(), node.log_text()[-2000:]
        client.request(scene.depth_mm, labels, scene.K, timeout_s=60.0)  # camera info first
        out = client.request(scene.depth_mm, labels, scene.K, timeout_s=60.0)
        assert out is not None, node.log_text()[-3000:]
    finally:
        client.close()
        node.stop()
    got = {o.instance_label: o for o in marker_array_to_objects(out.markers)}
    offline = {p.instance_label: p for p in estimator.estimate(scene.depth_mm, labels, scene.K)}
    assert got and set(got) == set(offline)
    for label, pose in offline.items():
        np.testing.assert_allclose(got[label].translation, pose.translation, atol=1e-4)
        np.testing.assert_allclose(got[label].rotation, pose.rotation, atol=1e-4)
