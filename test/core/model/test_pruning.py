"""Pruned pose heads (gpv_pose_core.model.pruning) and networks of any head width."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

from gpv_pose_core.model.checkpoints import CheckpointError, load_network, save_checkpoint
from gpv_pose_core.model.network import HEAD_WIDTH, GPVNet
from gpv_pose_core.model.pruning import head_channel_importance, prune_heads

sys.path.insert(0, str(Path(__file__).resolve().parent))  # test/core/model: trained_like

from trained_like import trained_like_network  # noqa: E402

HEADS = ("rot_green", "rot_red", "ts")


def _points(batch: int = 3, count: int = 256, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    points = torch.randn(batch, count, 3, generator=g) * 0.05 + torch.tensor([0.0, 0.0, 0.6])
    return points, torch.tensor([0, 3, 5][:batch])


def test_importance_is_the_bn_scale_times_the_second_layers_column_norm():
    head = trained_like_network().posenet.rot_red
    got = head_channel_importance(head)
    bn, w2 = head.bn1, head.conv2.weight.detach()[:, :, 0]
    gamma = bn.weight.detach()
    for c in (0, 17, 511, HEAD_WIDTH - 1):
        scale = abs(float(gamma[c])) / (float(bn.running_var[c]) + bn.eps) ** 0.5
        norm = sum(float(w) ** 2 for w in w2[:, c]) ** 0.5
        assert float(got[c]) == pytest.approx(scale * norm, rel=1e-5)


def test_pruned_heads_keep_the_most_important_channels_in_order():
    net = trained_like_network()
    pruned = prune_heads(net, 128)
    assert pruned.head_width == 128
    for name in HEADS:
        full, small = getattr(net.posenet, name), getattr(pruned.posenet, name)
        importance = head_channel_importance(full)
        kept = [i for i in range(HEAD_WIDTH)
                if float(importance[i]) >= float(importance.sort(descending=True).values[127])]
        assert len(kept) == 128
        torch.testing.assert_close(small.conv1.weight, full.conv1.weight[kept])
        torch.testing.assert_close(small.bn1.running_var, full.bn1.running_var[kept])
        torch.testing.assert_close(small.conv2.weight, full.conv2.weight[:, kept])
        torch.testing.assert_close(small.conv4.weight, full.conv4.weight)
    # the encoder and the other heads untouched
    for key, value in net.state_dict().items():
        if not any(key.startswith(f"posenet.{h}.conv1") or key.startswith(f"posenet.{h}.bn1")
                   or key == f"posenet.{h}.conv2.weight" for h in HEADS):
            torch.testing.assert_close(pruned.state_dict()[key], value, msg=key)


def test_a_pruned_network_computes_the_full_one_without_the_dropped_channels():
    """Independent check: zeroing the dropped channels' second-layer weights in the full
    network gives the pruned network's outputs (every output, full forward)."""
    net = trained_like_network()
    pruned = prune_heads(net, 256)
    masked = trained_like_network()
    for name in HEADS:
        head = getattr(masked.posenet, name)
        importance = head_channel_importance(head)
        dropped = importance.argsort(descending=True)[256:]
        head.conv2.weight.data[:, dropped] = 0.0
    points, category = _points()
    with torch.inference_mode():
        torch.manual_seed(5)
        want = masked(points, category)
        torch.manual_seed(5)
        got = pruned(points, category)
    for field in ("rot_y", "rot_x", "conf_y", "conf_x", "translation", "size_residual",
                  "recon", "face_normal"):
        torch.testing.assert_close(getattr(got, field), getattr(want, field), rtol=1e-4,
                                   atol=1e-5, msg=field)


def test_pruning_to_the_same_width_is_an_exact_copy():
    net = trained_like_network()
    copy = prune_heads(net, HEAD_WIDTH)
    for key, value in net.state_dict().items():
        torch.testing.assert_close(copy.state_dict()[key], value, rtol=0, atol=0, msg=key)
    assert copy is not net


@pytest.mark.parametrize("precision", ["fp32", "int8"])
def test_the_fast_path_runs_a_pruned_network(precision):
    """forward_pose on 512-wide heads equals the full forward (fp32 to float rounding; int8
    within its usual bounds)."""
    net = prune_heads(trained_like_network(), 512)
    points, category = _points()
    with torch.inference_mode():
        torch.manual_seed(3)
        fast = net.forward_pose(points, category, precision=precision)
        torch.manual_seed(3)
        full = net(points, category)
    tolerance = 1e-4 if precision == "fp32" else 0.05
    for field in ("rot_y", "rot_x", "translation", "size_residual"):
        torch.testing.assert_close(getattr(fast, field), getattr(full, field), rtol=0,
                                   atol=tolerance, msg=field)


def test_a_pruned_checkpoint_loads_with_its_width(tmp_path):
    net = prune_heads(trained_like_network(), 320)
    path = save_checkpoint(tmp_path / "pruned.safetensors", net, half=True)
    loaded = load_network(path)
    assert loaded.head_width == 320
    points, category = _points(batch=2)
    with torch.inference_mode():
        torch.manual_seed(2)
        a = net(points, category)
        torch.manual_seed(2)
        b = loaded(points, category)
    torch.testing.assert_close(b.translation, a.translation, rtol=0, atol=2e-3)


def test_heads_of_different_widths_are_refused(tmp_path):
    net = trained_like_network()
    state = prune_heads(net, 64).state_dict()
    for key in ("conv1.weight", "conv1.bias", "bn1.weight", "bn1.bias", "bn1.running_mean",
                "bn1.running_var"):
        state[f"posenet.ts.{key}"] = net.state_dict()[f"posenet.ts.{key}"]
    state["posenet.ts.conv2.weight"] = net.state_dict()["posenet.ts.conv2.weight"]
    from safetensors.torch import save_file

    save_checkpoint(tmp_path / "ok.safetensors", net)  # for its metadata
    from safetensors import safe_open

    with safe_open(str(tmp_path / "ok.safetensors"), "pt") as handle:
        metadata = handle.metadata()
    save_file({k: v.contiguous() for k, v in state.items()}, str(tmp_path / "mixed.safetensors"),
              metadata=metadata)
    with pytest.raises(CheckpointError, match=r"rot_green 64, rot_red 64, ts 1024"):
        load_network(tmp_path / "mixed.safetensors")


def test_bad_widths_are_named():
    net = trained_like_network()
    with pytest.raises(ValueError, match="exceeds the network's head width 1024"):
        prune_heads(net, 2048)
    with pytest.raises(ValueError, match="multiple of 32"):
        prune_heads(net, 100)
    with pytest.raises(ValueError, match="multiple of 32"):
        GPVNet(head_width=0)


@pytest.mark.parametrize("amx", [False, True])
def test_bf16_runs_a_pruned_network(amx, monkeypatch):
    """bf16 on 256-wide heads: torch bf16 products (any CPU), and the AMX tile kernels where
    the CPU has them; within the bf16 bounds of the unpruned tests (0.5 degrees, 2 mm)."""
    from gpv_pose_core.model import hardware
    from gpv_pose_core.model.ops import gcn3d_kernels

    if amx and not (hardware.cpu_supports_amx_bf16() and gcn3d_kernels.amx_available()):
        pytest.skip("no AMX-BF16 products here")
    if not amx:
        monkeypatch.setattr(gcn3d_kernels, "amx_pack", lambda weights: None)
    net = prune_heads(trained_like_network(), 256)
    points, category = _points(batch=2)
    with torch.inference_mode():
        torch.manual_seed(4)
        ref = net.forward_pose(points, category)
        torch.manual_seed(4)
        low = net.forward_pose(points, category, precision="bf16")
    for a, b in ((ref.rot_y, low.rot_y), (ref.rot_x, low.rot_x)):
        a64, b64 = a.double(), b.double()
        angle = torch.atan2(torch.linalg.cross(a64, b64).norm(dim=1), (a64 * b64).sum(dim=1))
        assert float(torch.rad2deg(angle).max()) < 0.5
    torch.testing.assert_close(low.translation, ref.translation, rtol=0, atol=2e-3)
