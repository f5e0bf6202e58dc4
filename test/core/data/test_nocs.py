"""Tests of the NOCS-layout loader on fixtures generated here."""

from __future__ import annotations

import json
import os
import pickle

import cv2
import numpy as np
import pytest

from gpv_pose_core.data.nocs import (
    CAMERA25_K,
    REAL275_K,
    NocsDataError,
    list_frames,
    load_detections,
    load_frame,
    read_intrinsics,
    safe_load_pickle,
)


def _rotation_about_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _write_frame(root, prefix, *, with_sizes=True, label_overrides=None):
    base = root / prefix
    base.parent.mkdir(parents=True, exist_ok=True)
    depth = np.full((48, 64), 700, dtype=np.uint16)
    mask = np.full((48, 64), 255, dtype=np.uint8)
    mask[5:15, 5:20] = 3
    mask[20:40, 30:60] = 7
    cv2.imwrite(f"{base}_depth.png", depth)
    cv2.imwrite(f"{base}_mask.png", mask)
    label = {
        "instance_ids": [3, 7],
        "class_ids": [1, 6],
        "bboxes": np.array([[5, 5, 15, 20], [20, 30, 40, 60]], dtype=np.int32),
        "scales": np.array([0.25, 0.2], dtype=np.float32),
        "rotations": np.stack([np.eye(3), _rotation_about_y(0.3)]).astype(np.float32),
        "translations": np.array([[0.0, 0.0, 0.7], [0.1, -0.05, 0.8]], dtype=np.float32),
        "model_list": ["bottle_a", "mug_b"],
        "handle_visibility": np.array([1, 0]),
    }
    if with_sizes:
        label["sizes"] = np.array([[0.08, 0.2, 0.08], [0.12, 0.09, 0.1]], dtype=np.float32)
    label.update(label_overrides or {})
    with open(f"{base}_label.pkl", "wb") as f:
        pickle.dump(label, f)
    return depth, mask, label


def test_frame_round_trip_with_sizes(tmp_path):
    (tmp_path / "camera.json").write_text(
        json.dumps({"fx": 500.0, "fy": 501.0, "cx": 31.5, "cy": 23.5, "width": 64, "height": 48})
    )
    (tmp_path / "train_list.txt").write_text("train/scene_0000/0000\n\ntrain/scene_0000/0001\n")
    depth, mask, label = _write_frame(tmp_path, "train/scene_0000/0000")
    assert list_frames(tmp_path, "train") == ["train/scene_0000/0000", "train/scene_0000/0001"]

    frame = load_frame(tmp_path, "train/scene_0000/0000")
    np.testing.assert_array_equal(frame.depth_mm, depth)
    np.testing.assert_array_equal(frame.mask, mask)
    np.testing.assert_allclose(frame.K, [[500, 0, 31.5], [0, 501, 23.5], [0, 0, 1]])
    np.testing.assert_array_equal(frame.class_ids, [1, 6])
    np.testing.assert_allclose(frame.sizes, label["sizes"], rtol=1e-6)
    np.testing.assert_allclose(frame.rotations[1], label["rotations"][1], rtol=1e-6)
    np.testing.assert_array_equal(frame.handle_visibility, [True, False])
    labels = frame.panoptic_labels()
    assert labels[10, 10] == 1003 and labels[30, 40] == 6007 and labels[0, 0] == 0
    assert set(np.unique(labels).tolist()) == {0, 1003, 6007}


def test_size_from_object_models_when_sizes_absent(tmp_path):
    _write_frame(tmp_path, "a/0000", with_sizes=False)
    rng = np.random.default_rng(0)
    bottle = rng.uniform(-1.0, 1.0, (200, 3)) * np.array([0.15, 0.4, 0.2])
    mug = rng.uniform(-1.0, 1.0, (200, 3)) * np.array([0.3, 0.2, 0.25])
    mug[0] = [0.45, 0.0, 0.0]  # handle tip: |x| max is 0.45, min x is about -0.3
    (tmp_path / "obj_models").mkdir()
    with open(tmp_path / "obj_models" / "real_test.pkl", "wb") as f:
        pickle.dump({"bottle_a": bottle, "mug_b": mug}, f)
    frame = load_frame(tmp_path, "a/0000")
    expected_bottle = (bottle.max(0) - bottle.min(0)) * 0.25
    expected_mug = (mug.max(0) - mug.min(0)) * 0.2
    expected_mug[0] = 2 * 0.45 * 0.2
    np.testing.assert_allclose(frame.sizes[0], expected_bottle, rtol=1e-5)
    np.testing.assert_allclose(frame.sizes[1], expected_mug, rtol=1e-5)


def test_default_intrinsics_by_path(tmp_path):
    camera_root = tmp_path / "CAMERA"
    camera_root.mkdir()
    np.testing.assert_allclose(read_intrinsics(camera_root), CAMERA25_K)
    real_root = tmp_path / "Real"
    real_root.mkdir()
    np.testing.assert_allclose(read_intrinsics(real_root), REAL275_K)


def test_missing_and_corrupt_files_name_the_file(tmp_path):
    _write_frame(tmp_path, "f/0000")
    os.remove(tmp_path / "f/0000_depth.png")
    with pytest.raises(NocsDataError, match="0000_depth.png"):
        load_frame(tmp_path, "f/0000")
    _write_frame(tmp_path, "f/0001")
    (tmp_path / "f/0001_label.pkl").write_bytes(b"not a pickle at all")
    with pytest.raises(NocsDataError, match="0001_label.pkl"):
        load_frame(tmp_path, "f/0001")
    _write_frame(tmp_path, "f/0002")
    (tmp_path / "f/0002_mask.png").write_bytes(b"\x89PNG garbage")
    with pytest.raises(NocsDataError, match="0002_mask.png"):
        load_frame(tmp_path, "f/0002")
    with pytest.raises(NocsDataError, match="test_list.txt"):
        list_frames(tmp_path, "test")
    _write_frame(tmp_path, "f/0003", with_sizes=False)
    with pytest.raises(NocsDataError, match="bottle_a"):
        load_frame(tmp_path, "f/0003")
    _write_frame(tmp_path, "f/0004", label_overrides={"class_ids": [1, 9]})
    with pytest.raises(NocsDataError, match="outside 1..6"):
        load_frame(tmp_path, "f/0004")


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo should-not-run",))


def test_restricted_unpickler_refuses_code(tmp_path):
    path = tmp_path / "evil.pkl"
    with open(path, "wb") as f:
        pickle.dump({"x": _Evil()}, f)
    with pytest.raises(NocsDataError, match="refusing"):
        safe_load_pickle(path)
    ok = tmp_path / "ok.pkl"
    payload = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": [1, "x", (2.5,)],
               "c": np.float64(3.0)}
    with open(ok, "wb") as f:
        pickle.dump(payload, f)
    loaded = safe_load_pickle(ok)
    np.testing.assert_array_equal(loaded["a"], payload["a"])
    assert loaded["b"] == [1, "x", (2.5,)] and loaded["c"] == 3.0


def test_load_detections_both_mask_layouts(tmp_path):
    masks_hwm = np.zeros((8, 10, 2), dtype=bool)
    masks_hwm[1:3, 1:4, 0] = True
    masks_hwm[5:8, 2:9, 1] = True
    path = tmp_path / "results_test_scene_1_0000.pkl"
    with open(path, "wb") as f:
        pickle.dump({"pred_class_ids": np.array([2, 5]), "pred_scores": np.array([0.9, 0.4]),
                     "pred_masks": masks_hwm}, f)
    class_ids, scores, masks = load_detections(path)
    np.testing.assert_array_equal(class_ids, [2, 5])
    np.testing.assert_allclose(scores, [0.9, 0.4])
    assert masks.shape == (2, 8, 10)
    np.testing.assert_array_equal(masks[1], masks_hwm[:, :, 1])
    with open(path, "wb") as f:
        pickle.dump({"pred_class_ids": [1]}, f)
    with pytest.raises(NocsDataError, match="pred_scores"):
        load_detections(path)
