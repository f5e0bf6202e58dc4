"""The heading check's network: its shapes, its file format and the packaged files."""

from __future__ import annotations

import pytest
import torch

from gpv_pose_core.model.checkpoints import CheckpointError, save_checkpoint
from gpv_pose_core.model.heading_net import (
    HEADING_CATEGORIES,
    HEADING_MODEL,
    HeadingNet,
    load_heading_net,
    packaged_heading_path,
)
from gpv_pose_core.model.network import GPVNet


def _save(path, net: HeadingNet, **meta):
    return save_checkpoint(path, net, {"model": HEADING_MODEL, "category": "camera",
                                       **net.config(), **meta})


def test_logits_per_bin_and_the_points_order_does_not_matter() -> None:
    torch.manual_seed(0)
    net = HeadingNet(bins=12, widths=(8, 16), hidden=8).eval()
    points = torch.randn(3, 50, 3)
    with torch.inference_mode():
        logits = net(points)
        shuffled = net(points[:, torch.randperm(50)])
    assert logits.shape == (3, 12)
    torch.testing.assert_close(logits, shuffled)  # a max over the points
    with pytest.raises(ValueError, match="bins"):
        HeadingNet(bins=2)


def test_a_saved_network_loads_back_with_its_configuration(tmp_path) -> None:
    torch.manual_seed(1)
    net = HeadingNet(bins=24, widths=(8, 16), hidden=8).eval()
    path = _save(tmp_path / "h.safetensors", net)
    loaded = load_heading_net(path, "camera")
    assert loaded.config() == {"bins": 24, "widths": [8, 16], "hidden": 8}
    assert not loaded.training
    points = torch.randn(2, 30, 3)
    with torch.inference_mode():
        torch.testing.assert_close(loaded(points), net(points))


def test_wrong_files_are_refused_with_what_they_are(tmp_path) -> None:
    net = HeadingNet(bins=12, widths=(8,), hidden=8)
    camera = _save(tmp_path / "camera.safetensors", net)
    with pytest.raises(CheckpointError, match="of cameras, not of mugs"):
        load_heading_net(camera, "mug")
    pose_model = save_checkpoint(tmp_path / "gpv.safetensors", GPVNet(64), {"model": "fast"})
    with pytest.raises(CheckpointError, match="not a heading network"):
        load_heading_net(pose_model)
    odd = _save(tmp_path / "odd.safetensors", net, category="teapot")
    with pytest.raises(CheckpointError, match="no known category"):
        load_heading_net(odd)
    unconfigured = save_checkpoint(tmp_path / "bare.safetensors", net,
                                   {"model": HEADING_MODEL, "category": "camera"})
    with pytest.raises(CheckpointError, match="configuration"):
        load_heading_net(unconfigured)
    truncated = tmp_path / "cut.safetensors"
    truncated.write_bytes(camera.read_bytes()[:200])
    with pytest.raises(CheckpointError):
        load_heading_net(truncated)
    with pytest.raises(CheckpointError, match="no packaged heading network"):
        packaged_heading_path("bowl")


@pytest.mark.parametrize("category", HEADING_CATEGORIES)
def test_packaged_heading_network_is_small_half_precision_and_says_what_it_is(
        category: str) -> None:
    path = packaged_heading_path(category)
    if not path.is_file():
        pytest.skip(f"no packaged heading network for {category} in this checkout")
    assert path.stat().st_size <= 1 * 2**20
    net = load_heading_net(path, category)
    from gpv_pose_core.model.checkpoints import read_metadata

    meta = read_metadata(path)
    assert meta["dtype"] == "float16" and meta["model"] == HEADING_MODEL
    assert meta["category"] == category and meta["bins"] == net.bins
    assert meta["training"]["category"] == category
    assert meta["objects"] > 0 and meta["trained_on"]
