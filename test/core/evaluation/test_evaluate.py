"""``gpv-pose eval``: table, JSON, plots, and running an estimator over a NOCS-layout dataset."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from gpv_pose_core.categories import CATEGORIES, category_by_id, category_by_name
from gpv_pose_core.estimator import FrameResult, ObjectPose
from gpv_pose_core.evaluation import evaluate as ev
from gpv_pose_core.evaluation.nocs_metrics import evaluate_results, make_result_entry
from gpv_pose_core.evaluation.result_io import load_results, save_results
from gpv_pose_ros.cli import main as cli_main

TABLE1_KEYS = {
    "iou25", "iou50", "iou75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm", "10deg10cm"
}


def _rot_y(degrees: float) -> np.ndarray:
    a = np.radians(degrees)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def _results() -> list[dict]:
    """Two images: camera and mug predicted well, a bottle 1 cm off, one false positive (can)."""
    out = []
    for k in range(2):
        t = np.array([[0.0, 0.0, 0.8], [0.3, 0.0, 0.9], [-0.3, 0.1, 1.0]])
        sizes = np.array([c.mean_size_m for c in CATEGORIES])[[2, 5, 0]]
        gt_rts = np.tile(np.eye(4), (3, 1, 1))
        gt_rts[:, :3, 3] = t
        pred_rts = gt_rts.copy()
        pred_rts[2, :3, 3] += [0.01, 0, 0]
        pred_rts[1, :3, :3] = _rot_y(3.0 * k)
        out.append(
            make_result_entry(
                gt_class_ids=[3, 6, 1],
                gt_RTs=gt_rts,
                gt_scales=sizes,
                gt_handle_visibility=[1, 1, 1],
                pred_class_ids=[3, 6, 1, 4],
                pred_RTs=np.concatenate([pred_rts, np.eye(4)[None]]),
                pred_scales=np.concatenate([sizes, [[0.07, 0.15, 0.07]]]),
                pred_scores=[0.9, 0.8, 0.7, 0.3],
            )
        )
    return out


def test_cli_results_mode_prints_table_and_writes_json_and_plots(tmp_path, capsys):
    results = _results()
    pkl = save_results(tmp_path / "res.pkl", results)
    out_json = tmp_path / "m.json"
    plots = tmp_path / "plots"
    code = cli_main(
        ["eval", "--results", str(pkl), "--json", str(out_json), "--plots", str(plots)]
    )
    assert code == 0
    printed = capsys.readouterr().out
    for title in ("3D25", "3D50", "3D75", "5°2cm", "5°5cm", "10°2cm", "10°5cm", "10°10cm"):
        assert title in printed
    assert "NOCS reference IoU" in printed
    metrics = json.loads(out_json.read_text())
    assert set(metrics) == {c.name for c in CATEGORIES} | {"mean"}
    expected = evaluate_results(results)
    for name, values in metrics.items():
        assert set(values) == TABLE1_KEYS
        for key, value in values.items():
            if np.isnan(expected[name][key]):
                assert value is None  # categories without ground truth
            else:
                assert value == pytest.approx(expected[name][key])
    assert metrics["camera"]["10deg2cm"] == pytest.approx(100.0)
    assert metrics["can"]["iou25"] is None
    # The mean row of the table is the JSON mean.
    mean_line = next(line for line in printed.splitlines() if line.startswith("mean"))
    assert float(mean_line.split()[1]) == pytest.approx(metrics["mean"]["iou25"], abs=0.05)
    names = sorted(p.name for p in plots.iterdir())
    assert names == sorted(["ap_vs_iou.png", "ap_vs_rotation.png", "ap_vs_translation.png"])
    for name in names:
        image = cv2.imread(str(plots / name))
        assert image is not None and image.shape[0] > 100 and image.shape[1] > 100


def test_cli_corrected_iou_and_bad_input(tmp_path, capsys):
    pkl = save_results(tmp_path / "res.pkl", _results())
    assert cli_main(["eval", "--results", str(pkl), "--corrected-iou"]) == 0
    assert "corrected IoU" in capsys.readouterr().out
    assert cli_main(["eval", "--results", str(tmp_path / "nope.pkl")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert cli_main(["eval", "--results", str(pkl), "--checkpoint", "x.safetensors"]) == 2
    assert "needs --data" in capsys.readouterr().err
    assert cli_main(["eval", "--results", str(pkl), "--samples", "3"]) == 2
    assert "--samples needs --data" in capsys.readouterr().err
    assert cli_main(["eval", "--results", str(pkl), "--no-refine-box"]) == 2
    assert "--no-refine-box needs --data" in capsys.readouterr().err
    assert cli_main(["eval", "--results", str(pkl), "--no-refine-handle"]) == 2
    assert "--no-refine-handle needs --data" in capsys.readouterr().err
    assert cli_main(["eval", "--results", str(pkl), "--no-refine-faces"]) == 2
    assert "--no-refine-faces needs --data" in capsys.readouterr().err
    assert cli_main(["eval", "--results", str(pkl), "--no-refine-laptop"]) == 2
    assert "--no-refine-laptop needs --data" in capsys.readouterr().err


def test_format_table_rows_and_missing_values():
    summary = evaluate_results(_results())
    table = ev.format_table(summary, [0, 0, 2, 0, 0, 2]).splitlines()
    assert table[0].split()[0] == "category"
    assert [line.split()[0] for line in table[1:]] == [c.name for c in CATEGORIES] + ["mean"]
    can = table[1 + category_by_name("can").index].split()
    assert can[1:9] == ["-"] * 8 and can[9] == "0"
    assert table[-1].split()[-1] == "4"


def test_mask_bbox_and_instances_from_detections():
    mask = np.zeros((10, 12), bool)
    mask[2:5, 3:9] = True
    assert ev.mask_bbox(mask).tolist() == [2, 3, 5, 9]
    assert ev.mask_bbox(np.zeros((4, 4), bool)).tolist() == [0, 0, 0, 0]
    masks = np.zeros((2, 10, 12), bool)
    masks[0, 0:6, 0:6] = True
    masks[1, 4:10, 4:10] = True
    labels = ev.instances_from_detections(np.array([1, 6]), np.array([0.2, 0.9]), masks)
    # The mug (score 0.9) comes first (k = 1) and keeps the overlap; the bottle is k = 2.
    assert labels[5, 5] == 6001
    assert labels[0, 0] == 1002
    assert labels[9, 9] == 6001
    assert (labels == 0).sum() == 120 - 36 - 36 + 4


def test_find_detection_file_spd_naming(tmp_path):
    det = tmp_path / "det"
    (det / "real_test").mkdir(parents=True)
    target = det / "real_test" / "results_test_scene_1_0007.pkl"
    target.write_bytes(b"")
    assert ev.find_detection_file(det, "real_test/scene_1/0007") == target
    own = det / "test" / "scene_0000"
    own.mkdir(parents=True)
    (own / "0003.pkl").write_bytes(b"")
    assert ev.find_detection_file(det, "test/scene_0000/0003") == own / "0003.pkl"
    with pytest.raises(FileNotFoundError, match="no detection file"):
        ev.find_detection_file(det, "test/scene_0000/0004")


# ------------------------------------------------------------------ a tiny NOCS-layout dataset

H, W = 60, 80
K = np.array([[70.0, 0, 40.0], [0, 70.0, 30.0], [0, 0, 1]])


def _write_dataset(root: Path) -> list[dict]:
    """Two images with two objects each; returns the labels written."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "camera.json").write_text(
        json.dumps({"fx": 70.0, "fy": 70.0, "cx": 40.0, "cy": 30.0, "width": W, "height": H})
    )
    objects = [
        [(3, (5, 5, 30, 35), 0.0), (6, (25, 40, 55, 75), 30.0)],
        [(1, (10, 10, 50, 30), 10.0), (2, (8, 45, 40, 78), 50.0)],
    ]
    labels, prefixes = [], []
    for k, frame_objects in enumerate(objects):
        prefix = f"test/scene_{k:04d}/0000"
        prefixes.append(prefix)
        (root / prefix).parent.mkdir(parents=True, exist_ok=True)
        depth = np.zeros((H, W), np.uint16)
        mask = np.full((H, W), 255, np.uint8)
        label = {"instance_ids": [], "class_ids": [], "bboxes": [], "scales": [],
                 "rotations": [], "translations": [], "model_list": [],
                 "handle_visibility": [], "sizes": []}
        for i, (cid, (y1, x1, y2, x2), yaw) in enumerate(frame_objects, start=1):
            depth[y1:y2, x1:x2] = 700 + 100 * i
            mask[y1:y2, x1:x2] = i
            z = (700 + 100 * i) / 1000 + 0.05
            centre = np.array([((x1 + x2) / 2 - 40) * z / 70, ((y1 + y2) / 2 - 30) * z / 70, z])
            size = np.array(category_by_id(cid).mean_size_m)
            label["instance_ids"].append(i)
            label["class_ids"].append(cid)
            label["bboxes"].append([y1, x1, y2, x2])
            label["scales"].append(float(np.linalg.norm(size)))
            label["rotations"].append(_rot_y(yaw).astype(np.float32))
            label["translations"].append(centre.astype(np.float32))
            label["model_list"].append(f"model_{cid}")
            label["handle_visibility"].append(1)
            label["sizes"].append(size.astype(np.float32))
        label = {k2: (np.array(v) if k2 != "model_list" else v) for k2, v in label.items()}
        cv2.imwrite(str(root / f"{prefix}_depth.png"), depth)
        cv2.imwrite(str(root / f"{prefix}_mask.png"), mask)
        with open(root / f"{prefix}_label.pkl", "wb") as handle:
            pickle.dump(label, handle)
        labels.append(label)
    (root / "test_list.txt").write_text("\n".join(prefixes) + "\n")
    return labels


class GroundTruthEstimator:
    """Answers each labelled region with the pose of the ground-truth object it covers most.

    A test double that checks the evaluation pipeline (label images, result entries, matching)
    end to end: with it every category present must score 100.
    """

    def __init__(self, root: Path) -> None:
        from gpv_pose_core.data.nocs import list_frames, load_frame

        self.frames = [load_frame(root, p) for p in list_frames(root, "test")]
        self.calls = 0

    def estimate_frame(self, depth, instances, K, depth_scale=0.001):  # noqa: N803
        frame = next(f for f in self.frames if np.array_equal(f.depth_mm, depth))
        self.calls += 1
        poses = []
        for label in np.unique(instances[instances > 0]):
            region = instances == label
            overlap = [(region & frame.object_mask(i)).sum() for i in range(len(frame.class_ids))]
            i = int(np.argmax(overlap))
            poses.append(
                ObjectPose(
                    category=category_by_id(int(label) // 1000).name,
                    category_id=int(label) // 1000,
                    instance_label=int(label),
                    rotation=frame.rotations[i],
                    translation=frame.translations[i],
                    size=frame.sizes[i],
                    conf_y=0.9,
                    conf_x=0.7,
                    num_points=int(region.sum()),
                )
            )
        return FrameResult(poses=poses, skipped=[], timings_ms={})


def test_evaluate_dataset_with_ground_truth_masks_scores_perfectly(tmp_path):
    root = tmp_path / "data"
    labels = _write_dataset(root)
    oracle = GroundTruthEstimator(root)
    out = tmp_path / "ours.pkl"
    summary, evaluation, results = ev.evaluate_dataset(
        root, estimator=oracle, out=out, progress=False, return_evaluation=True
    )
    assert oracle.calls == 2
    present = {category_by_id(c).name for lab in labels for c in lab["class_ids"]}
    assert present == {"camera", "mug", "bottle", "bowl"}
    for name in present:
        assert summary[name] == pytest.approx(dict.fromkeys(TABLE1_KEYS, 100.0))
    assert summary["mean"] == pytest.approx(dict.fromkeys(TABLE1_KEYS, 100.0))
    assert np.isnan(summary["can"]["iou50"])
    # Our result pickle: pure-rotation RTs, metric sizes, score = mean rotation confidence.
    loaded = load_results(out)
    assert len(loaded) == 2
    first = loaded[0]
    np.testing.assert_allclose(first["gt_RTs"][:, :3, :3], labels[0]["rotations"], atol=1e-6)
    np.testing.assert_allclose(first["gt_RTs"][:, :3, 3], labels[0]["translations"], atol=1e-6)
    np.testing.assert_allclose(first["gt_scales"], labels[0]["sizes"], atol=1e-6)
    assert first["gt_bboxes"].tolist() == labels[0]["bboxes"].tolist()
    assert sorted(first["pred_class_ids"].tolist()) == sorted(labels[0]["class_ids"].tolist())
    np.testing.assert_allclose(first["pred_scores"], 0.8, atol=1e-6)
    assert first["image_path"] == "test/scene_0000/0000"
    assert evaluation.num_gt.sum() == 4


def test_evaluate_dataset_with_detection_masks(tmp_path):
    root = tmp_path / "data"
    labels = _write_dataset(root)
    det = tmp_path / "det"
    det.mkdir()
    for k, label in enumerate(labels):
        # SPD naming; the second image's first detection is a false class (a can).
        masks = np.zeros((H, W, len(label["class_ids"])), bool)
        for j, (y1, x1, y2, x2) in enumerate(label["bboxes"]):
            masks[y1:y2, x1:x2, j] = True
        class_ids = label["class_ids"].copy()
        if k == 1:
            class_ids[0] = 4
        payload = {"pred_class_ids": class_ids, "pred_scores": np.array([0.9, 0.8]),
                   "pred_masks": masks, "pred_bboxes": label["bboxes"]}
        with open(det / f"results_test_scene_{k:04d}_0000.pkl", "wb") as handle:
            pickle.dump(payload, handle)
    summary = ev.evaluate_dataset(root, estimator=GroundTruthEstimator(root), masks=det,
                                  progress=False)
    assert summary["camera"]["iou50"] == pytest.approx(100.0)
    assert summary["bowl"]["5deg2cm"] == pytest.approx(100.0)
    assert summary["bottle"]["iou25"] == 0.0  # detected as a can: the bottle is missed
    assert summary["can"]["iou25"] is not None and np.isnan(summary["can"]["iou25"])


def test_cli_data_mode_with_a_real_checkpoint(tmp_path, capsys):
    import torch

    from gpv_pose_core.model.checkpoints import save_checkpoint
    from gpv_pose_core.model.network import GPVNet

    root = tmp_path / "data"
    labels = _write_dataset(root)
    torch.manual_seed(0)
    ckpt = save_checkpoint(tmp_path / "net.safetensors", GPVNet().eval())
    out = tmp_path / "pred.pkl"
    code = cli_main(["eval", "--data", str(root), "--checkpoint", str(ckpt), "--out", str(out),
                     "--max-frames", "1", "--precision", "fp32", "--no-progress",
                     "--json", str(tmp_path / "m.json")])
    assert code == 0, capsys.readouterr().err
    results = load_results(out)
    assert len(results) == 1
    entry = results[0]
    assert entry["gt_class_ids"].tolist() == labels[0]["class_ids"].tolist()
    assert len(entry["pred_class_ids"]) == 2  # both objects have depth and a mask
    rotations = entry["pred_RTs"][:, :3, :3].astype(np.float64)
    np.testing.assert_allclose(rotations @ rotations.transpose(0, 2, 1),
                               np.broadcast_to(np.eye(3), (2, 3, 3)), atol=1e-4)
    assert np.all((entry["pred_scores"] > 0) & (entry["pred_scores"] < 1))
    assert np.all(entry["pred_scales"] > 0)
    metrics = json.loads((tmp_path / "m.json").read_text())
    assert set(metrics["mean"]) == TABLE1_KEYS
    assert metrics["mean"] == pytest.approx(evaluate_results(results)["mean"])
    # --samples 2: the same objects, each pose the average of two draws' (a different answer)
    out2 = tmp_path / "pred2.pkl"
    assert cli_main(["eval", "--data", str(root), "--checkpoint", str(ckpt), "--out", str(out2),
                     "--max-frames", "1", "--precision", "fp32", "--no-progress",
                     "--samples", "2"]) == 0
    entry2 = load_results(out2)[0]
    assert entry2["pred_class_ids"].tolist() == entry["pred_class_ids"].tolist()
    assert not np.allclose(entry2["pred_RTs"][:, :3, 3], entry["pred_RTs"][:, :3, 3], atol=1e-7)
    # --no-refine-box: the network's boxes; the refinement never touches the rotation
    out3 = tmp_path / "pred3.pkl"
    assert cli_main(["eval", "--data", str(root), "--checkpoint", str(ckpt), "--out", str(out3),
                     "--max-frames", "1", "--precision", "fp32", "--no-progress",
                     "--no-refine-box"]) == 0
    entry3 = load_results(out3)[0]
    np.testing.assert_array_equal(entry3["pred_RTs"][:, :3, :3], entry["pred_RTs"][:, :3, :3])
    from gpv_pose_core.estimator import PoseEstimator
    from gpv_pose_core.evaluation.evaluate import predict_dataset
    plain = predict_dataset(root, PoseEstimator.from_checkpoint(
        ckpt, precision="fp32", seed=0, refine_box=False), max_frames=1, progress=False)[0]
    np.testing.assert_array_equal(entry3["pred_scales"], plain["pred_scales"])
    # --no-refine-handle / -faces / -laptop / -axis / -heading / -up: the network's mug /
    # camera / laptop / bottle and can rotations, headings and up axes (refine_handle / ... =
    # False)
    for flag, argument in (("--no-refine-handle", "refine_handle"),
                           ("--no-refine-faces", "refine_faces"),
                           ("--no-refine-laptop", "refine_laptop"),
                           ("--no-refine-axis", "refine_axis"),
                           ("--no-refine-heading", "refine_heading"),
                           ("--no-refine-up", "refine_up"),
                           ("--no-handle-network", "handle_network")):
        out_flag = tmp_path / f"pred_{argument}.pkl"
        assert cli_main(["eval", "--data", str(root), "--checkpoint", str(ckpt), "--out",
                         str(out_flag), "--max-frames", "1", "--precision", "fp32",
                         "--no-progress", flag]) == 0
        expected = predict_dataset(root, PoseEstimator.from_checkpoint(
            ckpt, precision="fp32", seed=0, **{argument: False}), max_frames=1,
            progress=False)[0]
        np.testing.assert_array_equal(load_results(out_flag)[0]["pred_RTs"],
                                      expected["pred_RTs"])


def test_cli_reports_mugs_by_handle_visibility(tmp_path, capsys):
    """Image 0: a visible-handle mug predicted exactly; image 1: a hidden-handle mug predicted
    36 deg about y off (right: symmetric) and a visible one predicted 36 deg off (wrong)."""
    mug = category_by_name("mug")
    size = np.array(mug.mean_size_m)
    t = np.array([[0.0, 0.0, 0.8], [0.3, 0.0, 0.9]])
    gt = np.tile(np.eye(4), (2, 1, 1))
    gt[:, :3, 3] = t
    spun = gt.copy()
    spun[:, :3, :3] = _rot_y(36.0)
    results = [
        make_result_entry([6], gt[:1], size[None], [1], [6], gt[:1], size[None], [0.9]),
        make_result_entry(
            [6, 6], gt, np.stack([size, size]), [0, 1], [6, 6], spun, np.stack([size, size]),
            [0.8, 0.7],
        ),
    ]
    rows = ev.handle_rows(results)
    assert list(rows) == ["mug (handle visible)", "mug (handle hidden)"]
    assert rows["mug (handle visible)"]["num_gt"] == 2
    assert rows["mug (handle hidden)"]["num_gt"] == 1
    assert rows["mug (handle hidden)"]["5deg2cm"] == pytest.approx(100.0)
    assert rows["mug (handle visible)"]["5deg2cm"] == pytest.approx(50.0)
    pkl = save_results(tmp_path / "res.pkl", results)
    out_json = tmp_path / "m.json"
    assert cli_main(["eval", "--results", str(pkl), "--json", str(out_json)]) == 0
    printed = capsys.readouterr().out.splitlines()
    visible_line = next(line for line in printed if line.startswith("mug (handle visible)"))
    hidden_line = next(line for line in printed if line.startswith("mug (handle hidden)"))
    assert visible_line.split()[-1] == "2" and hidden_line.split()[-1] == "1"
    assert float(hidden_line.split()[3 + 3]) == pytest.approx(100.0)  # the 5°2cm column
    metrics = json.loads(out_json.read_text())
    assert metrics["mug (handle hidden)"]["num_gt"] == 1
    assert metrics["mug (handle visible)"]["5deg2cm"] == pytest.approx(50.0)
    assert set(metrics["mug (handle hidden)"]) == TABLE1_KEYS | {"num_gt"}
    # The mean stays the mean over the six categories.
    assert metrics["mean"] == pytest.approx(evaluate_results(results)["mean"], nan_ok=True)
    # Without a hidden-handle mug there are no extra rows.
    assert ev.handle_rows(results[:1]) == {}
