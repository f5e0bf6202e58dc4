"""NOCS-layout writer and the synth CLI: files, keys, shapes, round trips, disjoint splits."""

from __future__ import annotations

import argparse
import dataclasses
import json
import pickle

import cv2
import numpy as np
import pytest

from gpv_pose_core.data.synth import SceneConfig, SynthError, generate_scene
from gpv_pose_core.data.synth.cli import add_arguments, run, split_seeds
from gpv_pose_core.data.synth.nocs_writer import image_prefix, write_nocs_dataset

SMALL = SceneConfig(objects_min=2, objects_max=3, distractors_max=1)
LABEL_KEYS = {
    "handle_pixels",
    "instance_ids",
    "class_ids",
    "bboxes",
    "scales",
    "rotations",
    "translations",
    "model_list",
    "handle_visibility",
    "sizes",
}


def test_written_split_matches_the_generated_scenes(tmp_path):
    seeds = [5, 8]
    summary = write_nocs_dataset(tmp_path, "train", seeds, SMALL, workers=1, progress=False)
    assert summary.prefixes == [image_prefix("train", 0), image_prefix("train", 1)]
    assert (tmp_path / "train_list.txt").read_text().split() == summary.prefixes
    camera = json.loads((tmp_path / "camera.json").read_text())
    assert (camera["fx"], camera["fy"], camera["cx"], camera["cy"]) == SMALL.intrinsics
    assert (camera["width"], camera["height"]) == (640, 480)
    with open(tmp_path / "obj_models" / "train.pkl", "rb") as f:
        models = pickle.load(f)
    for prefix, seed in zip(summary.prefixes, seeds, strict=True):
        scene = generate_scene(seed, SMALL)
        depth = cv2.imread(str(tmp_path / f"{prefix}_depth.png"), cv2.IMREAD_UNCHANGED)
        mask = cv2.imread(str(tmp_path / f"{prefix}_mask.png"), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16 and mask.dtype == np.uint8
        np.testing.assert_array_equal(depth, scene.depth_mm)
        with open(tmp_path / f"{prefix}_label.pkl", "rb") as f:
            label = pickle.load(f)
        assert set(label) == LABEL_KEYS
        n = len(scene.objects)
        assert label["instance_ids"] == list(range(1, n + 1))
        assert label["class_ids"] == [o.category_id for o in scene.objects]
        assert label["bboxes"].shape == (n, 4) and label["scales"].shape == (n,)
        assert label["rotations"].shape == (n, 3, 3) and label["translations"].shape == (n, 3)
        assert label["sizes"].shape == (n, 3) and label["handle_visibility"].shape == (n,)
        assert label["model_list"] == [o.model_name for o in scene.objects]
        assert set(np.unique(mask)) == set(label["instance_ids"]) | {255}
        for i, obj in enumerate(scene.objects):
            pixels = scene.instances == obj.instance_label
            np.testing.assert_array_equal(mask == label["instance_ids"][i], pixels)
            rows, cols = np.nonzero(pixels)
            y1, x1, y2, x2 = label["bboxes"][i]
            assert (y1, x1, y2, x2) == (rows.min(), cols.min(), rows.max() + 1, cols.max() + 1)
            np.testing.assert_allclose(label["sizes"][i], obj.size, rtol=1e-6)
            assert label["scales"][i] == pytest.approx(np.linalg.norm(obj.size), rel=1e-6)
            np.testing.assert_allclose(label["rotations"][i], obj.rotation, atol=1e-6)
            np.testing.assert_allclose(label["translations"][i], obj.translation, atol=1e-6)
            assert label["handle_visibility"][i] == int(obj.handle_visible)
            assert label["handle_pixels"][i] == obj.handle_pixels
            assert obj.handle_pixels == 0 or obj.category_id == 6
            # The normalised model times the NOCS scale spans the box.
            points = models[obj.model_name] * label["scales"][i]
            extents = np.ptp(points, axis=0)
            if obj.category_id == 6:
                extents[0] = 2 * np.abs(points[:, 0]).max()
            np.testing.assert_allclose(extents, obj.size, rtol=1e-5)


def test_loader_reads_the_written_frames(tmp_path):
    nocs_data = pytest.importorskip("gpv_pose_core.data.nocs")
    write_nocs_dataset(tmp_path, "test", [3], SMALL, progress=False)
    (prefix,) = nocs_data.list_frames(tmp_path, "test")
    frame = nocs_data.load_frame(tmp_path, prefix)
    scene = generate_scene(3, dataclasses.replace(SMALL, split="test"))
    np.testing.assert_array_equal(frame.depth_mm, scene.depth_mm)
    np.testing.assert_allclose(frame.K, scene.K)
    labels = frame.panoptic_labels()
    for i, obj in enumerate(scene.objects):
        np.testing.assert_array_equal(
            labels == frame.class_ids[i] * 1000 + frame.instance_ids[i],
            scene.instances == obj.instance_label,
        )


def test_two_workers_write_the_same_files_as_one(tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    write_nocs_dataset(one, "test", [1, 2, 3], SMALL, workers=1, progress=False)
    write_nocs_dataset(two, "test", [1, 2, 3], SMALL, workers=2, progress=False)
    for prefix in (one / "test_list.txt").read_text().split():
        for suffix in ("_depth.png", "_mask.png", "_label.pkl"):
            assert (one / f"{prefix}{suffix}").read_bytes() == (
                two / f"{prefix}{suffix}"
            ).read_bytes()


def test_cli_writes_disjoint_splits(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(
        [
            str(tmp_path),
            "--train",
            "2",
            "--test",
            "2",
            "--seed",
            "4",
            "--workers",
            "1",
            "--objects-min",
            "1",
            "--objects-max",
            "2",
            "--no-progress",
        ]
    )
    assert run(args) == 0
    assert "scenes/s" in capsys.readouterr().out
    train = json.loads((tmp_path / "synth_train.json").read_text())
    test = json.loads((tmp_path / "synth_test.json").read_text())
    assert train["seeds"] == [4, 5] and test["seeds"] == [6, 7]
    with open(tmp_path / "obj_models" / "train.pkl", "rb") as f:
        train_models = set(pickle.load(f))
    with open(tmp_path / "obj_models" / "test.pkl", "rb") as f:
        test_models = set(pickle.load(f))
    assert train_models and test_models and train_models.isdisjoint(test_models)
    assert all("_train_" in m for m in train_models)
    assert all("_test_" in m for m in test_models)


def test_split_seeds_are_disjoint():
    train, test = split_seeds(10, 100, 50)
    assert len(train) == 100 and len(test) == 50
    assert set(train).isdisjoint(test)


@pytest.mark.parametrize(
    ("split", "seeds", "match"),
    [("val", [1], "split"), ("train", [1, 1], "repeat"), ("train", [-2], "non-negative")],
)
def test_writer_rejects_bad_input(tmp_path, split, seeds, match):
    with pytest.raises(SynthError, match=match):
        write_nocs_dataset(tmp_path, split, seeds, progress=False)


def test_writer_refuses_other_intrinsics_in_the_same_root(tmp_path):
    write_nocs_dataset(tmp_path, "train", [0], SMALL, progress=False)
    other = SceneConfig(intrinsics=(577.5, 577.5, 319.5, 239.5), objects_min=1, objects_max=2)
    with pytest.raises(SynthError, match="intrinsics"):
        write_nocs_dataset(tmp_path, "test", [1], other, progress=False)
