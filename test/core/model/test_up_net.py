"""The up check's network: its output, its file format and the packaged file."""

from __future__ import annotations

import pytest
import torch

from gpv_pose_core.model.checkpoints import CheckpointError, read_metadata, save_checkpoint
from gpv_pose_core.model.heading_net import HEADING_MODEL, HeadingNet
from gpv_pose_core.model.up_net import (
    UP_CATEGORIES,
    UP_MODEL,
    UpNet,
    load_up_net,
    packaged_up_path,
)


def _save(path, net: UpNet, **meta):
    return save_checkpoint(path, net, {"model": UP_MODEL, "category": "camera", **net.config(),
                                       **meta})


def test_unit_vectors_upright_when_untrained_and_the_points_order_does_not_matter() -> None:
    torch.manual_seed(0)
    net = UpNet(widths=(8, 16), hidden=8).eval()
    points = torch.randn(3, 50, 3)
    with torch.inference_mode():
        up = net(points)
        shuffled = net(points[:, torch.randperm(50)])
        net.head[-1].weight.zero_()
        net.head[-1].bias.zero_()
        upright = net(points)
    assert up.shape == (3, 3)
    torch.testing.assert_close(torch.linalg.vector_norm(up, dim=-1), torch.ones(3))
    torch.testing.assert_close(up, shuffled)  # a max over the points
    torch.testing.assert_close(upright, torch.tensor([[0.0, 1.0, 0.0]] * 3))
    with pytest.raises(ValueError, match="widths"):
        UpNet(widths=())


def test_a_saved_network_loads_back_and_wrong_files_are_refused(tmp_path) -> None:
    torch.manual_seed(1)
    net = UpNet(widths=(8, 16), hidden=8).eval()
    path = _save(tmp_path / "up.safetensors", net)
    loaded = load_up_net(path, "camera")
    assert loaded.config() == {"widths": [8, 16], "hidden": 8} and not loaded.training
    points = torch.randn(2, 30, 3)
    with torch.inference_mode():
        torch.testing.assert_close(loaded(points), net(points))
    with pytest.raises(CheckpointError, match="of cameras, not of mugs"):
        load_up_net(path, "mug")
    heading = save_checkpoint(tmp_path / "h.safetensors", HeadingNet(12, (8,), 8),
                              {"model": HEADING_MODEL, "category": "camera", "bins": 12,
                               "widths": [8], "hidden": 8})
    with pytest.raises(CheckpointError, match="not an up network.*gpv-pose train-up"):
        load_up_net(heading)
    bare = save_checkpoint(tmp_path / "bare.safetensors", net,
                           {"model": UP_MODEL, "category": "camera"})
    with pytest.raises(CheckpointError, match="configuration"):
        load_up_net(bare)
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(path.read_bytes()[:200])
    with pytest.raises(CheckpointError):
        load_up_net(cut)
    with pytest.raises(CheckpointError, match="no packaged up network"):
        packaged_up_path("laptop")


@pytest.mark.parametrize("category", UP_CATEGORIES)
def test_packaged_up_network_is_small_half_precision_and_says_what_it_is(category: str) -> None:
    path = packaged_up_path(category)
    if not path.is_file():
        pytest.skip(f"no packaged up network for {category} in this checkout")
    assert path.stat().st_size <= 1 * 2**20
    load_up_net(path, category)
    meta = read_metadata(path)
    assert meta["dtype"] == "float16" and meta["model"] == UP_MODEL
    assert meta["category"] == category and meta["objects"] > 1000
    assert "train" in meta["trained_on"]
