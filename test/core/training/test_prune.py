"""``gpv-pose prune`` (gpv_pose_core.training.prune): calibration batches, the pruned checkpoint
and the command line, on a small synthetic training set made here."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
import torch

from gpv_pose_core.data.synth import cli as synth_cli
from gpv_pose_core.model.checkpoints import load_network, read_metadata, save_checkpoint
from gpv_pose_core.model.network import GPVNet
from gpv_pose_core.training import prune as prune_cli
from gpv_pose_core.training.data import ObjectSamples, load_or_extract_samples
from gpv_pose_core.training.prune import calibration_batches, prune_checkpoint


def _run(module, argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    return module.run(parser.parse_args(argv))


def main(argv: list[str]) -> int:
    """``gpv-pose synth|prune ARGS`` through the subcommand modules."""
    return _run({"synth": synth_cli, "prune": prune_cli}[argv[0]], argv[1:])


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("prune") / "data"
    assert main(["synth", str(root), "--train", "3", "--test", "0", "--seed", "5",
                 "--workers", "1", "--no-progress"]) == 0
    return root


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    torch.manual_seed(3)
    net = GPVNet(128)
    for module in net.modules():
        if isinstance(module, torch.nn.BatchNorm1d):
            module.running_var.uniform_(0.5, 2.0)
    path = tmp_path_factory.mktemp("model") / "wide.safetensors"
    return save_checkpoint(path, net, {"num_points_train": 160, "model": "test"})


def _samples(count: int = 10, points: int = 64) -> ObjectSamples:
    rng = np.random.default_rng(0)
    return ObjectSamples(
        points=(rng.normal(size=(count, points, 3)) * 0.05 + [0, 0, 0.7]).astype(np.float32),
        rotation=np.tile(np.eye(3, dtype=np.float32), (count, 1, 1)),
        translation=np.zeros((count, 3), np.float32), size=np.ones((count, 3), np.float32),
        category_index=np.arange(count) % 6, handle_visible=np.ones(count, bool),
        frame_index=np.arange(count), object_index=np.zeros(count, np.int64),
        prefixes=[f"f{i}" for i in range(count)])


def test_calibration_batches_draw_each_chosen_objects_own_points():
    samples = _samples()
    batches = list(calibration_batches(samples, 7, 32, batch_size=3, seed=1))
    assert [b[0].shape for b in batches] == [(3, 32, 3), (3, 32, 3), (1, 32, 3)]
    categories = torch.cat([c for _, c in batches]).numpy()
    chosen = np.sort(np.random.default_rng(1).choice(10, 7, replace=False))
    np.testing.assert_array_equal(categories, samples.category_index[chosen])
    for (points, _), start in zip(batches, (0, 3, 6), strict=True):
        for row, index in zip(points.numpy(), chosen[start:start + 3], strict=True):
            own = {tuple(p) for p in samples.points[index]}
            assert all(tuple(p) in own for p in row)  # each point one of its object's
            assert len({tuple(p) for p in row}) == 32  # no point twice (64 cached)
    # more points than cached: drawn with repeats, still the object's own
    more = next(calibration_batches(samples, 1, 100, seed=2))[0]
    assert more.shape == (1, 100, 3)
    # more objects than there are: all of them
    assert sum(len(c) for _, c in calibration_batches(samples, 50, 8)) == 10


def test_prune_checkpoint_writes_a_narrower_model_with_its_record(tmp_path, model):
    result = prune_checkpoint(model, _samples(count=6, points=200), 64, tmp_path / "p.safetensors",
                              objects=6, batch_size=4, description="six made-up objects")
    net = load_network(result.path)
    assert net.head_width == 64 and result.width == 64
    assert result.num_points == 160  # the model's own point count
    meta = read_metadata(result.path)
    assert meta["num_points_train"] == 160 and meta["model"] == "test"
    record = meta["pruning"]
    assert record["head_width"] == 64 and record["from_head_width"] == 128
    assert record["calibration_objects"] == 6 and record["calibration"] == "six made-up objects"
    assert set(record["relative_error"]) == {"rot_green", "rot_red", "ts"}
    for name, head in result.heads.items():
        assert head.error < head.plain_error, name
        assert record["relative_error"][name] == pytest.approx(head.error, abs=1e-6)


def test_cli_prunes_on_a_synthetic_training_set(tmp_path, dataset, model, capsys):
    out = tmp_path / "narrow.safetensors"
    cache = tmp_path / "cache.npz"
    code = main(["prune", "--checkpoint", str(model), "--data", str(dataset), "--width", "32",
                 "--out", str(out), "--objects", "5", "--points", "128", "--cache-points", "256",
                 "--cache-path", str(cache), "--half", "--no-progress"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "pose heads 32 channels" in printed and "5 objects x 128 points" in printed
    net = load_network(out)
    assert net.head_width == 32
    assert read_metadata(out)["dtype"] == "float16"
    assert cache.is_file()  # the samples were cached for the next run
    samples = load_or_extract_samples(dataset, "train", cache, 256, seed=0)
    assert len(samples) >= 5
    with torch.no_grad():
        pose = net.forward_pose(torch.from_numpy(samples.points[:2, :128].copy()),
                                torch.from_numpy(samples.category_index[:2]))
    assert torch.isfinite(pose.translation).all()


def test_cli_errors_say_what_was_wrong(tmp_path, dataset, model, capsys):
    common = ["prune", "--data", str(dataset), "--out", str(tmp_path / "x.safetensors"),
              "--objects", "2", "--no-progress"]
    assert main([*common, "--checkpoint", str(model), "--width", "40"]) == 1
    assert "multiple of 32" in capsys.readouterr().err
    assert main([*common, "--checkpoint", str(model), "--width", "256"]) == 1
    assert "exceeds the network's head width 128" in capsys.readouterr().err
    # the model's own width: refused before the data is read (that takes minutes)
    assert main(["prune", "--data", str(tmp_path / "nowhere"), "--checkpoint", str(model),
                 "--width", "128", "--out", str(tmp_path / "z.safetensors")]) == 1
    err = capsys.readouterr().err
    assert "already have 128 channels (nothing to prune)" in err and "nowhere" not in err
    assert not (tmp_path / "z.safetensors").exists()
    assert main([*common, "--checkpoint", str(tmp_path / "missing.safetensors"),
                 "--width", "32"]) == 1
    assert "missing.safetensors" in capsys.readouterr().err
    assert main(["prune", "--data", str(tmp_path / "nowhere"), "--checkpoint", str(model),
                 "--width", "32", "--out", str(tmp_path / "y.safetensors")]) == 1
    assert "nowhere" in capsys.readouterr().err
    assert main([*common, "--checkpoint", str(model), "--width", "32", "--objects", "0"]) == 2
    with pytest.raises(SystemExit):
        main(["prune", "--help"])
    assert "--width" in capsys.readouterr().out
