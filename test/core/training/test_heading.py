"""``gpv-pose train-heading``: the spoiled batches, the targets, that it learns, the command."""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from gpv_pose_core.data.synth import cli as synth_cli
from gpv_pose_core.model.checkpoints import read_metadata
from gpv_pose_core.model.heading_net import load_heading_net
from gpv_pose_core.refinement.heading import heading_input, read_turn
from gpv_pose_core.rotations import rotation_about_y
from gpv_pose_core.training import heading as heading_cli
from gpv_pose_core.training.data import TrainDataError
from gpv_pose_core.training.heading import (
    HeadingTrainConfig,
    heading_samples,
    spoiled_batch,
    train_heading,
    turn_targets,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))
import toy_objects  # noqa: E402


def _run(module, argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    return module.run(parser.parse_args(argv))


def test_heading_samples_keep_the_category_and_mugs_with_a_visible_handle() -> None:
    samples = toy_objects.toy_samples(8, 20)
    cameras = heading_samples(samples, "camera")
    assert cameras["points"].shape == (4, 20, 3)
    torch.testing.assert_close(cameras["rotation"], torch.from_numpy(samples.rotation[0::2]))
    mugs = heading_samples([samples, samples], "mug")  # two sets, joined
    assert mugs["points"].shape[0] == 2 * 2  # indices 3 and 7 of each (1 and 5 hidden)
    with pytest.raises(TrainDataError, match="no bowl objects"):
        heading_samples(samples, "bowl")


def test_the_batch_turn_undoes_the_spoiled_heading() -> None:
    # Without the tilt, shift and size noise, turning each input by its target turn gives the
    # points in the true frame (row vectors: (p - t) R_spoiled R_y(turn) = (p - t) R).
    objects = heading_samples(toy_objects.toy_samples(6, 64), "camera")
    config = HeadingTrainConfig(batch_size=5, points=32, tilt_deg=0.0, shift_m=0.0,
                                size_log_sigma=0.0, large_turn_fraction=1.0)
    inputs, turn = spoiled_batch(objects, config, torch.Generator().manual_seed(0))
    assert inputs.shape == (5, 32, 3) and turn.shape == (5,)
    assert float(turn.min()) >= 0.0 and float(turn.max()) < 2 * math.pi
    diagonal = math.sqrt(0.08**2 + 0.06**2 + 0.1**2)
    for x, a in zip(inputs.numpy(), turn.numpy(), strict=True):
        true_local = x @ rotation_about_y(float(a))
        # the true-frame points are the toy's: a box and a block toward +z
        assert np.abs(true_local[:, 0]).max() <= 0.04 / diagonal + 1e-5
        assert true_local[:, 2].max() <= 0.05 / diagonal + 1e-5
        assert true_local[:, 2].min() >= -0.05 / diagonal - 1e-5
    # the same generator state gives the same batch
    again, turn_again = spoiled_batch(objects, config, torch.Generator().manual_seed(0))
    torch.testing.assert_close(again, inputs)
    torch.testing.assert_close(turn_again, turn)


def test_targets_are_normals_about_the_turn_wrapped_round() -> None:
    turns = torch.tensor([0.0, math.radians(93.0), math.radians(359.0)], dtype=torch.float64)
    target = turn_targets(turns, 36, 10.0)
    torch.testing.assert_close(target.sum(-1), torch.ones(3, dtype=torch.float64))
    assert target.argmax(-1).tolist() == [0, 9, 0]
    assert float(target[2, 35]) > float(target[2, 1])  # 359° leans toward 350°
    assert float(target[0, 1]) == pytest.approx(float(target[0, 35]))


def test_it_learns_the_heading_of_a_toy_shape() -> None:
    objects = heading_samples(toy_objects.toy_samples(64, 256, seed=1), "camera")
    config = HeadingTrainConfig(steps=250, batch_size=32, points=96, bins=12, widths=(32, 64),
                                hidden=32, lr=5e-3, label_sigma_deg=20.0, seed=3)
    result = train_heading(objects, config)
    assert not result.network.training and result.steps_per_s > 0
    assert result.losses[-1][1] < result.losses[0][1] - 0.5
    # fresh spoiled objects of the same shapes: the turn read back within a bin of the truth
    test = replace(config, batch_size=200, seed=99)
    inputs, turn = spoiled_batch(objects, test, torch.Generator().manual_seed(123))
    with torch.inference_mode():
        probs = torch.softmax(result.network(inputs).double(), -1).numpy()
    read = np.array([read_turn(p)[0] for p in probs])
    apart = np.abs((read - turn.numpy() + math.pi) % (2 * math.pi) - math.pi)
    assert np.mean(apart < math.radians(30)) > 0.8


def test_the_command_writes_a_heading_network_the_estimator_can_load(tmp_path) -> None:
    root = tmp_path / "data"
    assert _run(synth_cli, [str(root), "--train", "2", "--test", "0", "--seed", "5",
                            "--categories", "3", "--workers", "1", "--no-progress"]) == 0
    out = tmp_path / "camera.safetensors"
    cache = tmp_path / "cache.npz"
    argv = ["--data", str(root), "--category", "camera", "--out", str(out), "--steps", "3",
            "--batch-size", "4", "--points", "64", "--cache-points", "128",
            "--cache-path", str(cache), "--half", "--no-progress"]
    assert _run(heading_cli, argv) == 0
    assert cache.is_file()
    net = load_heading_net(out, "camera")
    meta = read_metadata(out)
    assert meta["dtype"] == "float16" and meta["category"] == "camera"
    assert meta["training"]["steps"] == 3 and meta["objects"] > 0
    assert str(root) in meta["trained_on"]
    x = torch.from_numpy(heading_input(np.zeros((1, 10, 3)), np.eye(3)[None], np.zeros((1, 3)),
                                       np.ones((1, 3))))
    with torch.inference_mode():
        assert net(x).shape == (1, 36)
    # errors: no such objects, one cache for two roots, a bad category
    assert _run(heading_cli, [*argv[:2], "--category", "laptop", *argv[4:]]) == 1
    assert _run(heading_cli, ["--data", str(root), str(root), *argv[2:]]) == 2
    assert _run(heading_cli, [*argv[:2], "--category", "teapot", *argv[4:]]) == 2
    assert _run(heading_cli, [*argv, "--hidden", "0"]) == 2
    narrow = tmp_path / "narrow.safetensors"
    assert _run(heading_cli, [*argv[:5], str(narrow), *argv[6:], "--widths", "8", "16", "32",
                              "--hidden", "24"]) == 0
    net = load_heading_net(narrow, "camera")
    assert net.widths == (8, 16, 32) and net.hidden == 24
    assert read_metadata(narrow)["widths"] == [8, 16, 32]
