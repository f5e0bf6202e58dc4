"""Training data, config and loop: tiny fixtures made here, a short run, exact resume."""

from __future__ import annotations

import argparse
import csv
import pickle

import cv2
import numpy as np
import pytest
import torch

from gpv_pose_core.training.config import TrainConfigError, load_train_config
from gpv_pose_core.training.data import (
    ObjectSamples,
    StepBatchDataset,
    TrainDataError,
    extract_object_samples,
    load_or_extract_samples,
    sample_draw_probability,
)

FX = FY = 500.0
CX, CY = 32.0, 24.0


def _render_box_scene(root, prefix, boxes):
    """Depth of axis-aligned boxes seen from the front (the visible face only), their masks and
    NOCS labels; boxes: list of (class_id, centre (3,), size (3,))."""
    height, width = 48, 64
    depth = np.zeros((height, width), dtype=np.uint16)
    mask = np.full((height, width), 255, dtype=np.uint8)
    v, u = np.mgrid[0:height, 0:width]
    for instance, (_, centre, size) in enumerate(boxes, start=1):
        z_front = centre[2] - size[2] / 2
        x = (u - CX) * z_front / FX
        y = (v - CY) * z_front / FY
        inside = (np.abs(x - centre[0]) <= size[0] / 2) & (np.abs(y - centre[1]) <= size[1] / 2)
        depth[inside] = np.round(z_front * 1000).astype(np.uint16)
        mask[inside] = instance
    base = root / prefix
    base.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(f"{base}_depth.png", depth)
    cv2.imwrite(f"{base}_mask.png", mask)
    n = len(boxes)
    label = {
        "instance_ids": list(range(1, n + 1)),
        "class_ids": [c for c, _, _ in boxes],
        "bboxes": np.zeros((n, 4), dtype=np.int32),
        "scales": np.array([np.linalg.norm(s) for _, _, s in boxes], dtype=np.float32),
        "rotations": np.stack([np.eye(3)] * n).astype(np.float32),
        "translations": np.array([c for _, c, _ in boxes], dtype=np.float32),
        "model_list": [f"m{i}" for i in range(n)],
        "handle_visibility": np.ones(n, dtype=np.int64),
        "sizes": np.array([s for _, _, s in boxes], dtype=np.float32),
    }
    with open(f"{base}_label.pkl", "wb") as f:
        pickle.dump(label, f)


def _dataset(root, frames=3):
    import json

    root.mkdir(parents=True, exist_ok=True)
    (root / "camera.json").write_text(json.dumps(
        {"fx": FX, "fy": FY, "cx": CX, "cy": CY, "width": 64, "height": 48}))
    prefixes = []
    for i in range(frames):
        prefix = f"train/scene_0000/{i:04d}"
        boxes = [
            (1 + i % 6, np.array([-0.05, 0.0, 0.6 + 0.02 * i]), np.array([0.06, 0.12, 0.06])),
            (3, np.array([0.06, 0.01, 0.7]), np.array([0.08, 0.08, 0.1])),
            (4, np.array([0.0, -0.2, 0.7]), np.array([0.001, 0.001, 0.05])),  # too small
        ]
        _render_box_scene(root, prefix, boxes)
        prefixes.append(prefix)
    (root / "train_list.txt").write_text("\n".join(prefixes) + "\n")
    return prefixes


def test_extracted_samples_match_the_rendered_geometry(tmp_path):
    _dataset(tmp_path)
    samples = extract_object_samples(tmp_path, "train", cache_points=200, min_points=20)
    # Two objects per frame are big enough; the tiny one is skipped.
    assert len(samples) == 6 and samples.skipped == 3
    assert samples.points.shape == (6, 200, 3)
    for i in range(len(samples)):
        pts = samples.points[i]
        centre, size = samples.translation[i], samples.size[i]
        # Every point lies on the front face of its box (1 mm depth quantisation).
        np.testing.assert_allclose(pts[:, 2], centre[2] - size[2] / 2, atol=1e-3)
        assert np.all(np.abs(pts[:, 0] - centre[0]) <= size[0] / 2 + 2e-3)
        assert np.all(np.abs(pts[:, 1] - centre[1]) <= size[1] / 2 + 2e-3)
    np.testing.assert_array_equal(samples.category_index[::2], [0, 1, 2])
    np.testing.assert_array_equal(samples.category_index[1::2], [2, 2, 2])


def test_samples_use_each_images_own_camera(tmp_path):
    """A frame with its own PREFIX_camera.json (mixed-camera synthetic data) is back-projected
    with that camera, not the root's."""
    import json

    prefixes = _dataset(tmp_path)
    # Frame 1's pixels are the same as frame 0's for the second box (same place in every
    # frame); declaring twice the focal length for frame 1 must halve its points' x and y.
    fx = 2 * FX
    (tmp_path / f"{prefixes[1]}_camera.json").write_text(
        json.dumps({"fx": fx, "fy": fx, "cx": CX, "cy": CY, "width": 64, "height": 48}))
    samples = extract_object_samples(tmp_path, "train", cache_points=200, min_points=20)
    second = samples.category_index == 2
    root_pts = samples.points[second & (samples.frame_index == 0)][0]
    own_pts = samples.points[second & (samples.frame_index == 1)][0]
    np.testing.assert_allclose(own_pts[:, 2], root_pts[:, 2].mean(), atol=1e-3)
    scaled = own_pts[:, :2] * fx / FX  # back to the root camera's geometry
    lo, hi = root_pts[:, :2].min(axis=0), root_pts[:, :2].max(axis=0)
    assert np.all((scaled >= lo - 1e-3) & (scaled <= hi + 1e-3))
    assert own_pts[:, 0].max() < 0.75 * root_pts[:, 0].max()


def test_cache_round_trip_and_staleness(tmp_path):
    _dataset(tmp_path / "data")
    cache = tmp_path / "cache.npz"
    first = load_or_extract_samples(tmp_path / "data", "train", cache, cache_points=128,
                                    min_points=20)
    assert cache.exists()
    again = load_or_extract_samples(tmp_path / "data", "train", cache, cache_points=128,
                                    min_points=20)
    np.testing.assert_array_equal(first.points, again.points)
    with pytest.raises(TrainDataError, match="other frames"):
        ObjectSamples.load(cache, fingerprint="something else")
    # Other settings rebuild instead of reusing the stale file.
    other = load_or_extract_samples(tmp_path / "data", "train", cache, cache_points=64,
                                    min_points=20)
    assert other.points.shape[1] == 64


def test_cache_writers_at_the_same_time_do_not_collide(tmp_path, monkeypatch):
    """Two runs extracting to one cache path at once, the second finishing while the first is
    between writing and renaming: neither fails, and the file left is a whole cache."""
    import threading

    from gpv_pose_core.training import data as data_module

    _dataset(tmp_path / "data", frames=2)
    samples = extract_object_samples(tmp_path / "data", "train", cache_points=64, min_points=20)
    cache = tmp_path / "cache.npz"
    real_savez = data_module.np.savez
    first_written, second_done = threading.Event(), threading.Event()

    def savez_then_wait(file, **arrays):  # the first writer pauses before its rename
        real_savez(file, **arrays)
        if not first_written.is_set():
            first_written.set()
            second_done.wait(timeout=30)

    monkeypatch.setattr(data_module.np, "savez", savez_then_wait)
    errors: list[BaseException] = []

    def first_writer() -> None:
        try:
            samples.save(cache, fingerprint="fp")
        except BaseException as err:  # noqa: BLE001 - collected for the assertion
            errors.append(err)

    writer = threading.Thread(target=first_writer)
    writer.start()
    assert first_written.wait(timeout=30)
    samples.save(cache, fingerprint="fp")  # the second run, start to end
    second_done.set()
    writer.join(timeout=30)
    assert errors == []
    np.testing.assert_array_equal(ObjectSamples.load(cache, "fp").points, samples.points)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache.npz", "data"]


def test_a_failed_cache_write_leaves_no_partial_file(tmp_path, monkeypatch):
    from gpv_pose_core.training import data as data_module

    _dataset(tmp_path / "data", frames=2)
    samples = extract_object_samples(tmp_path / "data", "train", cache_points=64, min_points=20)

    def savez_then_fail(file, **arrays):  # e.g. the disk filled up half-way
        with open(file, "wb") as fh:
            fh.write(b"partial")
        raise OSError("No space left on device")

    monkeypatch.setattr(data_module.np, "savez", savez_then_fail)
    with pytest.raises(OSError, match="No space"):
        samples.save(tmp_path / "cache.npz", fingerprint="fp")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]


def test_step_batches_are_deterministic_and_sharded(tmp_path):
    _dataset(tmp_path, frames=4)
    samples = extract_object_samples(tmp_path, "train", cache_points=150, min_points=20)
    a = StepBatchDataset(samples, batch_size=2, num_points=100, seed=3)
    b = StepBatchDataset(samples, batch_size=2, num_points=100, seed=3)
    for key in ("points", "rotation", "size", "sample_index"):
        torch.testing.assert_close(a[5][key], b[5][key], rtol=0, atol=0)
    assert a[5]["points"].shape == (2, 100, 3)
    # One epoch visits every sample once.
    seen = np.concatenate([a.sample_indices(s) for s in range(a.steps_per_epoch)])
    assert sorted(seen.tolist()) == list(range(len(samples)))
    # Two ranks split each global batch without overlap.
    r0 = StepBatchDataset(samples, 2, 100, seed=3, rank=0, world_size=2)
    r1 = StepBatchDataset(samples, 2, 100, seed=3, rank=1, world_size=2)
    assert not set(r0.sample_indices(1).tolist()) & set(r1.sample_indices(1).tolist())
    with pytest.raises(TrainDataError, match="fewer than one global batch"):
        StepBatchDataset(samples, batch_size=100, num_points=10)


def test_category_weights_set_each_categorys_share_of_the_draws():
    # 6 bottles (index 0), 2 mugs (index 5), 2 cans (index 3): with no weights each sample
    # is equally likely; {bottle: 1, mug: 2} (can: 1 unnamed) gives shares 1/4, 2/4, 1/4.
    category_index = np.array([0] * 6 + [5] * 2 + [3] * 2)
    assert sample_draw_probability(category_index, None) is None
    assert sample_draw_probability(category_index, {}) is None
    p = sample_draw_probability(category_index, {"bottle": 1.0, "mug": 2.0})
    np.testing.assert_allclose(p[:6], 0.25 / 6)
    np.testing.assert_allclose(p[6:8], 0.25)
    np.testing.assert_allclose(p[8:], 0.125)
    assert p.sum() == pytest.approx(1.0)
    with pytest.raises(TrainDataError, match="unknown category 'cup'"):
        sample_draw_probability(category_index, {"cup": 1.0})
    with pytest.raises(TrainDataError, match=">= 0"):
        sample_draw_probability(category_index, {"mug": -1.0})
    with pytest.raises(TrainDataError, match="weight 0"):
        sample_draw_probability(category_index, {"bottle": 0, "mug": 0, "can": 0})


def test_weighted_batches_follow_the_category_weights():
    n = 400
    rng = np.random.default_rng(0)
    category_index = np.array([0] * 300 + [5] * 100)
    samples = ObjectSamples(
        points=rng.normal(size=(n, 130, 3)).astype(np.float32) * 0.05 + [0, 0, 0.8],
        rotation=np.tile(np.eye(3, dtype=np.float32), (n, 1, 1)),
        translation=np.tile(np.float32([0, 0, 0.8]), (n, 1)),
        size=np.full((n, 3), 0.1, np.float32), category_index=category_index,
        handle_visible=np.ones(n, bool), frame_index=np.arange(n),
        object_index=np.zeros(n, np.int64), prefixes=[f"f{i}" for i in range(n)])
    weighted = StepBatchDataset(samples, batch_size=8, num_points=128, seed=1,
                                category_weights={"mug": 3.0})
    steps = range(3 * weighted.steps_per_epoch)
    drawn = np.concatenate([weighted.sample_indices(s) for s in steps])
    mug_share = np.mean(category_index[drawn] == 5)
    # Mugs are a quarter of the data; weight 3 against the bottles' 1 asks for three quarters.
    assert 0.70 < mug_share < 0.80
    again = StepBatchDataset(samples, batch_size=8, num_points=128, seed=1,
                             category_weights={"mug": 3.0})
    np.testing.assert_array_equal(again.sample_indices(7), weighted.sample_indices(7))
    plain = StepBatchDataset(samples, batch_size=8, num_points=128, seed=1)
    drawn = np.concatenate([plain.sample_indices(s) for s in range(plain.steps_per_epoch)])
    assert np.mean(category_index[drawn] == 5) == pytest.approx(0.25)


def test_config_file_overrides_and_errors(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(
        "steps: 12\nbatch_size: 3\nloss:\n  use_pc: false\naugment:\n  noise_m: 0.001\n"
    )
    config = load_train_config(path, ["steps=7", "loss.lambda_bb=2", "augment.enabled=false",
                                      "lr=3e-4"])
    assert config.steps == 7 and config.batch_size == 3 and config.lr == 3e-4
    assert config.loss.use_pc is False and config.loss.lambda_bb == 2.0
    assert config.augment.noise_m == 0.001 and config.augment.enabled is False
    with pytest.raises(TrainConfigError, match="unknown option"):
        load_train_config(path, ["stepz=3"])
    with pytest.raises(TrainConfigError, match="integer"):
        load_train_config(path, ["steps=1.5"])
    with pytest.raises(TrainConfigError, match="num_points"):
        load_train_config(path, ["num_points=64"])
    weighted = load_train_config(path, ["category_weights={mug: 2, laptop: 1.5}",
                                        "category_weights.camera=2"])
    assert weighted.category_weights == {"mug": 2.0, "laptop": 1.5, "camera": 2.0}
    assert weighted.to_dict()["category_weights"] == {"mug": 2.0, "laptop": 1.5, "camera": 2.0}
    with pytest.raises(TrainConfigError, match="unknown category 'cup'"):
        load_train_config(path, ["category_weights.cup=2"])
    with pytest.raises(TrainConfigError, match="must be a number"):
        load_train_config(path, ["category_weights.mug=lots"])
    with pytest.raises(TrainConfigError, match="mapping"):
        load_train_config(path, ["category_weights=2"])


def _tiny_config(data, out, steps, **extra):
    extra.setdefault("batch_size", 2)
    overrides = [f"data={data}", f"out={out}", f"steps={steps}",
                 "num_points=128", "cache_points=128", "min_points=20", "threads=1",
                 "log_every=1", "checkpoint_every=2", "seed=1"]
    overrides += [f"{k}={v}" for k, v in extra.items()]
    # An empty file: the dataclass defaults, independent of config/train_default.yaml.
    empty = out.parent / f"{out.name}_empty.yaml"
    empty.parent.mkdir(parents=True, exist_ok=True)
    empty.write_text("{}\n")
    return load_train_config(empty, overrides)


def test_exact_resume(tmp_path):
    from gpv_pose_core.model.checkpoints import load_network
    from gpv_pose_core.training.loop import train

    _dataset(tmp_path / "data")
    full = train(_tiny_config(tmp_path / "data", tmp_path / "full", 4), progress=False)
    assert full.step == 4
    half = train(_tiny_config(tmp_path / "data", tmp_path / "split", 4, checkpoint_every=2),
                 progress=False, stop_after=2)
    assert half.step == 2
    resumed = train(_tiny_config(tmp_path / "data", tmp_path / "split", 4), resume=True,
                    progress=False)
    assert resumed.step == 4
    a = load_network(tmp_path / "full" / "latest.safetensors").state_dict()
    b = load_network(tmp_path / "split" / "latest.safetensors").state_dict()
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)
    with open(tmp_path / "split" / "train_log.csv") as f:
        steps = [int(row["step"]) for row in csv.DictReader(f)]
    assert steps == [1, 2, 3, 4]


def test_short_run_reduces_the_loss(tmp_path):
    from gpv_pose_core.training.loop import train

    # Four samples, all in every batch: the run fits them.
    _dataset(tmp_path / "data", frames=2)
    config = _tiny_config(tmp_path / "data", tmp_path / "run", 24, lr=1e-2, batch_size=4,
                          **{"augment.enabled": "false", "checkpoint_every": 24,
                             "log_every": 4})
    result = train(config, progress=False)
    with open(tmp_path / "run" / "train_log.csv") as f:
        totals = [float(row["total"]) for row in csv.DictReader(f)]
    assert len(totals) == 6
    # Single 4-step windows are noisy (random pooling draws and point subsets): compare the
    # mean of the last two windows with the first.
    assert sum(totals[-2:]) / 2 < 0.9 * totals[0], totals
    assert result.last_loss == pytest.approx(totals[-1], rel=1e-4)


def test_cli_runs_end_to_end(tmp_path):
    from gpv_pose_core.training import loop as train_cli

    _dataset(tmp_path / "data")
    parser = argparse.ArgumentParser()
    train_cli.add_arguments(parser)
    args = parser.parse_args([
        "--data", str(tmp_path / "data"), "--out", str(tmp_path / "run"), "--steps", "2",
        "--batch-size", "2", "--num-points", "128", "--threads", "1", "--no-progress",
        "--set", "cache_points=128", "--set", "min_points=20",
    ])
    assert train_cli.run(args) == 0
    assert (tmp_path / "run" / "latest.safetensors").exists()
    assert (tmp_path / "run" / "train_state.pt").exists()
    # A second fresh start into the same folder is refused rather than overwriting it.
    assert train_cli.run(args) == 1


def test_time_budget_shrinks_the_run_and_its_schedule(tmp_path):
    from gpv_pose_core.training.loop import train

    _dataset(tmp_path / "data")
    # A budget already spent after the 11 calibration steps: the run ends one step later,
    # with the cosine schedule ending there too (learning rate 0 at the last step).
    config = _tiny_config(tmp_path / "data", tmp_path / "run", 200, time_budget_min=0.0001,
                          log_every=4, checkpoint_every=100)
    result = train(config, progress=False)
    assert result.step == 12
    with open(tmp_path / "run" / "train_log.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [4, 8, 12]
    assert float(rows[-1]["lr"]) == pytest.approx(0.0, abs=1e-12)
    assert float(rows[0]["lr"]) == pytest.approx(1e-4)
    assert (tmp_path / "run" / "checkpoints" / "step_0000012.safetensors").exists()


def test_on_the_fly_source_resamples_from_the_frames(tmp_path):
    from gpv_pose_core.training.augment import AugmentConfig
    from gpv_pose_core.training.data import FrameObjectSource

    _dataset(tmp_path)
    samples = extract_object_samples(tmp_path, "train", cache_points=128, min_points=20)
    source = FrameObjectSource(tmp_path, samples, min_points=20)
    data = StepBatchDataset(samples, 2, 300, seed=0, augment_config=AugmentConfig(enabled=False),
                            source=source)
    batch = data[0]
    assert batch["points"].shape == (2, 300, 3)  # more points than the cache holds
    for k, i in enumerate(batch["sample_index"].tolist()):
        front = samples.translation[i, 2] - samples.size[i, 2] / 2
        np.testing.assert_allclose(batch["points"][k, :, 2].numpy(), front, atol=1e-3)


def test_init_checkpoint_starts_from_given_weights(tmp_path):
    from gpv_pose_core.model.checkpoints import load_network, save_checkpoint
    from gpv_pose_core.model.network import GPVNet
    from gpv_pose_core.training.loop import train

    _dataset(tmp_path / "data")
    torch.manual_seed(123)
    start = GPVNet()
    init = save_checkpoint(tmp_path / "init.safetensors", start)
    # lr ~0: the weights stay where they started, so the run must end with the init weights
    # (BN running statistics excepted: they move in train mode).
    config = _tiny_config(tmp_path / "data", tmp_path / "ft", 1, lr=1e-12,
                          init_checkpoint=str(init), save_half="false")
    train(config, progress=False)
    got = load_network(tmp_path / "ft" / "latest.safetensors").state_dict()
    for key, value in start.state_dict().items():
        if "running_" in key or "num_batches" in key:
            continue
        torch.testing.assert_close(got[key], value, msg=key)


def test_init_by_packaged_name(tmp_path, monkeypatch):
    """``--init fast`` (a packaged model's name, as ``--checkpoint`` takes elsewhere) starts
    from that model's weights; a working-folder file of that name does not shadow it."""
    from gpv_pose_core.model.checkpoints import load_network, resolve_checkpoint
    from gpv_pose_core.training.loop import train

    packaged = resolve_checkpoint("fast")  # skips nothing: the packaged models are in the repo
    _dataset(tmp_path / "data")
    monkeypatch.chdir(tmp_path)
    (tmp_path / "fast").write_text("not a model")
    config = _tiny_config(tmp_path / "data", tmp_path / "ft", 1, lr=1e-12,
                          init_checkpoint="fast", save_half="false")
    train(config, progress=False)
    got = load_network(tmp_path / "ft" / "latest.safetensors").state_dict()
    want = load_network(packaged).state_dict()
    for key in ("posenet.rot_green.conv1.weight", "posenet.face_recon.conv_1.weights"):
        torch.testing.assert_close(got[key], want[key], msg=key)


def test_ddp_under_torchrun_on_cpu(tmp_path):
    """Two ranks (gloo, CPU) under torchrun: both finish, rank 0 alone writes the run folder."""
    import socket
    import subprocess
    import sys

    _dataset(tmp_path / "data")
    with socket.socket() as sock:  # a free local port for the rendezvous
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
        "--master_addr", "127.0.0.1", "--master_port", str(port),
        "-m", "gpv_pose_ros.cli", "train",
        "--data", str(tmp_path / "data"), "--out", str(tmp_path / "run"), "--steps", "4",
        "--batch-size", "2", "--num-points", "128", "--threads", "1", "--no-progress",
        "--checkpoint-every", "2", "--log-every", "1",
        "--set", "cache_points=128", "--set", "min_points=20",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, check=False)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert proc.stdout.count("finished at step 4") == 2  # one line per rank
    run = tmp_path / "run"
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == [
        "step_0000002.safetensors", "step_0000004.safetensors"]
    with open(run / "train_log.csv") as f:
        assert [int(row["step"]) for row in csv.DictReader(f)] == [1, 2, 3, 4]
    from gpv_pose_core.model.checkpoints import load_network

    load_network(run / "latest.safetensors")  # a complete, loadable model


def test_resume_at_1028_points_from_the_command_line_is_exact(tmp_path):
    """A 1028-point run stopped after one step and continued with only ``--out RUN --resume``
    (the run's own config.yaml) ends with the same weights as an uninterrupted run."""
    from gpv_pose_core.model.checkpoints import load_network
    from gpv_pose_core.training.loop import add_arguments, run, train

    _dataset(tmp_path / "data")
    at_1028 = {"num_points": 1028, "cache_points": 1028}
    full = _tiny_config(tmp_path / "data", tmp_path / "full", 2, **at_1028)
    assert full.num_points == 1028
    assert train(full, progress=False).step == 2
    split = _tiny_config(tmp_path / "data", tmp_path / "split", 2, **at_1028)
    assert train(split, progress=False, stop_after=1).step == 1
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert run(parser.parse_args(["--out", str(tmp_path / "split"), "--resume",
                                  "--no-progress"])) == 0
    a = load_network(tmp_path / "full" / "latest.safetensors").state_dict()
    b = load_network(tmp_path / "split" / "latest.safetensors").state_dict()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)
    # a flag that contradicts the saved settings is refused, naming it
    assert run(parser.parse_args(["--out", str(tmp_path / "split"), "--resume",
                                  "--num-points", "256", "--no-progress"])) == 1


def test_sigterm_stops_the_cli_run_with_a_checkpoint_to_resume(tmp_path):
    """``kill`` (SIGTERM) during ``gpv-pose train``: it saves the last finished step and exits
    cleanly, and ``--resume`` continues from that step. Started as a background job of a
    non-interactive shell would be (SIGINT ignored), where SIGTERM is the only graceful stop."""
    import signal
    import subprocess
    import sys
    import time

    _dataset(tmp_path / "data")
    run_dir = tmp_path / "run"
    cmd = [
        sys.executable, "-m", "gpv_pose_ros.cli", "train",
        "--data", str(tmp_path / "data"), "--out", str(run_dir), "--steps", "30",
        "--batch-size", "2", "--num-points", "128", "--threads", "1", "--no-progress",
        "--log-every", "1", "--checkpoint-every", "1000",
        "--set", "cache_points=128", "--set", "min_points=20",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    log = run_dir / "train_log.csv"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if log.exists() and len(log.read_text().splitlines()) >= 3:  # header + 2 steps
            break
        time.sleep(0.2)
    assert proc.poll() is None, proc.communicate()[1][-2000:]
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err[-2000:]
    assert "interrupted; saving step" in err
    state = torch.load(run_dir / "train_state.pt", weights_only=True)
    stopped = int(state["step"])
    assert 2 <= stopped < 30
    assert f"finished at step {stopped};" in out
    # --resume continues from there to the end of the schedule
    cont = subprocess.run([sys.executable, "-m", "gpv_pose_ros.cli", "train", "--out",
                           str(run_dir), "--resume", "--no-progress"],
                          capture_output=True, text=True, timeout=240)
    assert cont.returncode == 0, cont.stderr[-2000:]
    assert "finished at step 30;" in cont.stdout
    with open(log) as f:
        steps = [int(row["step"]) for row in csv.DictReader(f)]
    assert steps == list(range(1, 31))


def test_head_width_prunes_the_init_checkpoint_and_resumes_exactly(tmp_path):
    """``head_width`` below the init checkpoint's: the run starts from its pruned heads
    (``prune_heads``), writes checkpoints of that width, and a run stopped half-way resumes to
    the same weights as one run through."""
    from gpv_pose_core.model.checkpoints import load_network, save_checkpoint
    from gpv_pose_core.model.network import GPVNet
    from gpv_pose_core.model.pruning import prune_heads
    from gpv_pose_core.training.loop import train

    _dataset(tmp_path / "data")
    torch.manual_seed(7)
    start = GPVNet()
    init = save_checkpoint(tmp_path / "init.safetensors", start)
    pruned = prune_heads(start, 64).state_dict()
    settings = dict(init_checkpoint=str(init), head_width=64, save_half="false")
    config = _tiny_config(tmp_path / "data", tmp_path / "first", 1, lr=1e-12, **settings)
    train(config, progress=False)
    first = load_network(tmp_path / "first" / "latest.safetensors")
    assert first.head_width == 64
    for key, value in pruned.items():
        if "running_" not in key and "num_batches" not in key:
            torch.testing.assert_close(first.state_dict()[key], value, msg=key)

    full = train(_tiny_config(tmp_path / "data", tmp_path / "full", 4, **settings),
                 progress=False)
    half = train(_tiny_config(tmp_path / "data", tmp_path / "split", 4, **settings),
                 progress=False, stop_after=2)
    assert (full.step, half.step) == (4, 2)
    train(_tiny_config(tmp_path / "data", tmp_path / "split", 4, **settings), resume=True,
          progress=False)
    a = load_network(tmp_path / "full" / "latest.safetensors").state_dict()
    b = load_network(tmp_path / "split" / "latest.safetensors").state_dict()
    assert a["posenet.ts.conv1.weight"].shape[0] == 64
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)


def test_head_width_without_init_and_its_errors(tmp_path):
    from gpv_pose_core.model.checkpoints import load_network, save_checkpoint
    from gpv_pose_core.model.network import GPVNet
    from gpv_pose_core.training.loop import TrainError, train

    _dataset(tmp_path / "data")
    train(_tiny_config(tmp_path / "data", tmp_path / "fresh", 1, head_width=96), progress=False)
    assert load_network(tmp_path / "fresh" / "latest.safetensors").head_width == 96
    with pytest.raises(TrainConfigError, match="head_width must be a positive multiple of 32"):
        _tiny_config(tmp_path / "data", tmp_path / "bad", 1, head_width=100)
    narrow = save_checkpoint(tmp_path / "narrow.safetensors", GPVNet(64))
    with pytest.raises(TrainError, match="can only be pruned"):
        train(_tiny_config(tmp_path / "data", tmp_path / "wide", 1, head_width=128,
                           init_checkpoint=str(narrow)), progress=False)
    # resuming with another head width is refused, naming it
    with pytest.raises(TrainError, match="head_width"):
        train(_tiny_config(tmp_path / "data", tmp_path / "fresh", 2, head_width=64),
              resume=True, progress=False)


def test_a_wider_head_width_than_the_init_is_refused_before_the_samples_are_read(
        tmp_path, monkeypatch):
    """The refusal comes from the file's shapes, before minutes of sample extraction, and
    leaves torch's random state as it was."""
    import gpv_pose_core.training.data as training_data
    from gpv_pose_core.model.checkpoints import checkpoint_head_width, save_checkpoint
    from gpv_pose_core.model.network import GPVNet
    from gpv_pose_core.training.loop import TrainError, train

    _dataset(tmp_path / "data")
    narrow = save_checkpoint(tmp_path / "narrow.safetensors", GPVNet(64))
    assert checkpoint_head_width(narrow) == 64

    def no_samples(*args, **kwargs):
        raise AssertionError("the samples were read before the width was checked")

    monkeypatch.setattr(training_data, "load_or_extract_samples", no_samples)
    torch.manual_seed(5)
    before = torch.get_rng_state()
    with pytest.raises(TrainError, match="wider than .*64.*at most 64"):
        train(_tiny_config(tmp_path / "data", tmp_path / "wide", 1, head_width=128,
                           init_checkpoint=str(narrow)), progress=False)
    assert torch.equal(torch.get_rng_state(), before)
    # a width it can be pruned to gets past the check (to the samples)
    with pytest.raises(AssertionError, match="samples were read"):
        train(_tiny_config(tmp_path / "data", tmp_path / "ok", 1, head_width=32,
                           init_checkpoint=str(narrow)), progress=False)
