"""``gpv-pose train-up``: the spoiled batches and their targets, that it learns, the command."""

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
from gpv_pose_core.model.up_net import load_up_net
from gpv_pose_core.training import up as up_cli
from gpv_pose_core.training.heading import heading_samples
from gpv_pose_core.training.up import UpTrainConfig, spoiled_up_batch, train_up

sys.path.insert(0, str(Path(__file__).resolve().parent))
import toy_objects  # noqa: E402


def _run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    up_cli.add_arguments(parser)
    return up_cli.run(parser.parse_args(argv))


def test_the_target_is_the_true_up_axis_in_the_spoiled_frame() -> None:
    # Without shift and size noise, each input's points are the true-frame points seen in the
    # spoiled frame: x = p_true A / d for the spoil A = R_y T. The true frame's up axis is
    # A^T e_y there: the target, found here from the points themselves (the toy's block sticks
    # out along the true z, its box's top is at true y = 0.03).
    objects = heading_samples(toy_objects.toy_samples(6, 64), "camera")
    config = UpTrainConfig(batch_size=8, points=64, shift_m=0.0, size_log_sigma=0.0,
                           tilt_deg=10.0)
    inputs, up = spoiled_up_batch(objects, config, torch.Generator().manual_seed(0))
    assert inputs.shape == (8, 64, 3) and up.shape == (8, 3)
    torch.testing.assert_close(torch.linalg.vector_norm(up, dim=-1), torch.ones(8))
    diagonal = math.sqrt(0.08**2 + 0.06**2 + 0.1**2)
    tilts = np.degrees(np.arccos(np.clip(up[:, 1].numpy(), -1, 1)))
    assert 0.0 < tilts.max() < 45.0 and tilts.mean() > 1.0
    for x, u in zip(inputs.numpy(), up.numpy(), strict=True):
        # the height of each point along the target axis is its true y: within the toy's
        # box (-0.03 .. 0.03) for every point, and the box spans it
        height = x @ u * diagonal
        assert height.max() <= 0.03 + 1e-5 and height.min() >= -0.03 - 1e-5
        assert height.max() - height.min() > 0.04
    again, up_again = spoiled_up_batch(objects, config, torch.Generator().manual_seed(0))
    torch.testing.assert_close(again, inputs)
    torch.testing.assert_close(up_again, up)


def test_it_learns_the_up_axis_of_a_toy_shape() -> None:
    objects = heading_samples(toy_objects.toy_samples(64, 256, seed=1), "camera")
    config = UpTrainConfig(steps=300, batch_size=32, points=96, widths=(32, 64), hidden=32,
                           lr=5e-3, tilt_deg=12.0, seed=3)
    result = train_up(objects, config)
    assert not result.network.training and result.steps_per_s > 0
    assert result.losses[-1][1] < result.losses[0][1]
    # fresh spoiled objects: the network's up axis nearer the truth than "upright" is
    test = replace(config, batch_size=200, seed=99)
    inputs, up = spoiled_up_batch(objects, test, torch.Generator().manual_seed(123))
    with torch.inference_mode():
        predicted = result.network(inputs)
    error = torch.rad2deg(torch.acos((predicted * up).sum(-1).clamp(-1, 1)))
    upright = torch.rad2deg(torch.acos(up[:, 1].clamp(-1, 1)))
    assert float(error.median()) < 0.6 * float(upright.median())


def test_the_command_writes_an_up_network_the_estimator_can_load(tmp_path) -> None:
    root = tmp_path / "data"
    parser = argparse.ArgumentParser()
    synth_cli.add_arguments(parser)
    assert synth_cli.run(parser.parse_args(
        [str(root), "--train", "2", "--test", "0", "--seed", "5", "--categories", "3",
         "--workers", "1", "--no-progress"])) == 0
    out = tmp_path / "up.safetensors"
    argv = ["--data", str(root), "--category", "camera", "--out", str(out), "--steps", "3",
            "--batch-size", "4", "--points", "64", "--cache-points", "128", "--half",
            "--no-progress"]
    assert _run(argv) == 0
    net = load_up_net(out, "camera")
    meta = read_metadata(out)
    assert meta["dtype"] == "float16" and meta["category"] == "camera"
    assert meta["training"]["steps"] == 3 and meta["objects"] > 0
    assert str(root) in meta["trained_on"]
    with torch.inference_mode():
        assert net(torch.zeros(1, 10, 3)).shape == (1, 3)
    # errors: no such objects, one cache for two roots, a bad category or tilt
    assert _run([*argv[:2], "--category", "laptop", *argv[4:]]) == 1
    assert _run(["--data", str(root), str(root), "--cache-path", str(tmp_path / "c.npz"),
                 *argv[2:]]) == 2
    assert _run([*argv[:2], "--category", "teapot", *argv[4:]]) == 2
    assert _run([*argv, "--tilt-deg", "-1"]) == 2
    assert _run([*argv, "--widths", "16", "0", "32"]) == 2
    # another shape: the file says it and loads as it
    narrow = tmp_path / "narrow.safetensors"
    assert _run([*argv[:5], str(narrow), *argv[6:], "--widths", "8", "16", "32",
                 "--hidden", "24"]) == 0
    net = load_up_net(narrow, "camera")
    assert net.widths == (8, 16, 32) and net.hidden == 24
    assert read_metadata(narrow)["training"]["widths"] == [8, 16, 32]


def test_the_help_names_the_command() -> None:
    parser = argparse.ArgumentParser(prog="gpv-pose train-up")
    up_cli.add_arguments(parser)
    text = parser.format_help()
    assert "--tilt-deg" in text and "the up network" in text
    with pytest.raises(SystemExit):
        parser.parse_args([])
