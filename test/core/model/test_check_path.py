"""The check networks' fast path: fp32 against the modules' forward, int8 against an
independent emulation of its quantisation and near fp32, the cache, the fallbacks."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gpv_pose_core.model import check_path
from gpv_pose_core.model.check_path import check_forward, int8_applies
from gpv_pose_core.model.heading_net import HeadingNet, load_heading_net, packaged_heading_path
from gpv_pose_core.model.ops import gcn3d_kernels
from gpv_pose_core.model.up_net import UpNet, load_up_net, packaged_up_path


def _trained_like(net: nn.Module, seed: int) -> nn.Module:
    """``net`` in eval mode with BatchNorm statistics and affine terms far from their
    defaults, so that a wrong fold shows."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in net.modules():
            if isinstance(module, nn.BatchNorm1d):
                n = module.num_features
                module.running_mean.copy_(torch.randn(n, generator=generator) * 0.5)
                module.running_var.copy_(torch.rand(n, generator=generator) * 2 + 0.1)
                module.weight.copy_(torch.rand(n, generator=generator) + 0.5)
                module.bias.copy_(torch.randn(n, generator=generator) * 0.3)
    return net.eval()


def _nets(widths: tuple[int, ...]) -> list[nn.Module]:
    torch.manual_seed(3)
    return [_trained_like(HeadingNet(bins=12, widths=widths, hidden=16), 1),
            _trained_like(UpNet(widths=widths, hidden=16), 2)]


@pytest.mark.parametrize("widths", [(8, 16), (16, 32, 64), (8, 16, 32, 48)])
@pytest.mark.parametrize("index", [0, 1])
def test_fp32_equals_the_modules_forward(widths, index) -> None:
    net = _nets(widths)[index]
    points = torch.randn(3, 53, 3)  # 3 clouds, a point count not a multiple of 4
    with torch.inference_mode():
        expected = net(points)
    torch.testing.assert_close(check_forward(net, points), expected, rtol=1e-5, atol=1e-5)


def _fold(conv: nn.Conv1d | nn.Linear, bn: nn.BatchNorm1d | None) -> tuple[Tensor, Tensor]:
    """Independent fold, in float64: ``y = x @ w + b``."""
    w = conv.weight.detach().double().reshape(conv.weight.shape[0], -1)
    b = conv.bias.detach().double()
    if bn is not None:
        gain = bn.weight.detach().double() / torch.sqrt(bn.running_var.double() + bn.eps)
        w = w * gain[:, None]
        b = (b - bn.running_mean.double()) * gain + bn.bias.detach().double()
    return w.t(), b


def _q_rows(x: Tensor) -> Tensor:
    """7-bit rows (non-negative), dequantised: ``round(x / s) * s``, ``s = max / 127``."""
    s = x.amax(dim=1, keepdim=True) / 127
    s = torch.where(s > 0, s, torch.ones_like(s))
    return torch.round(x / s).clamp(0, 127) * s


def _q_columns(w: Tensor) -> Tensor:
    """7-bit weights per output column, dequantised: ``s = max |w| / 63``."""
    s = w.abs().amax(dim=0, keepdim=True) / 63
    s = torch.where(s > 0, s, torch.ones_like(s))
    return torch.round(w / s).clamp(-63, 63) * s


def _emulated_int8(net: nn.Module, points: Tensor) -> Tensor:
    """The int8 path's arithmetic in float64: first layer exact, every later per-point product
    of 7-bit rows and 7-bit columns, the max over points before the last bias."""
    mods = list(net.points)
    layers = [_fold(mods[i], mods[i + 1]) for i in range(0, len(mods), 3)]
    batch, count, _ = points.shape
    x = points.double().reshape(-1, 3)
    w, b = layers[0]
    x = (x @ w + b).clamp(min=0)
    for w, b in layers[1:-1]:
        x = (_q_rows(x) @ _q_columns(w) + b).clamp(min=0)
    w, b = layers[-1]
    pooled = (_q_rows(x) @ _q_columns(w)).reshape(batch, count, -1).amax(dim=1)
    pooled = (pooled + b).clamp(min=0)
    w, b = _fold(net.head[0], net.head[1])
    hidden = (pooled @ w + b).clamp(min=0)
    w, b = _fold(net.head[-1], None)
    out = hidden @ w + b
    if isinstance(net, UpNet):
        out = F.normalize(out + net.upright.double(), dim=-1)
    return out.float()


@pytest.mark.parametrize("widths", [(16, 32, 64), (8, 16, 32, 48)])
@pytest.mark.parametrize("index", [0, 1])
def test_int8_follows_its_quantisation_and_stays_near_fp32(widths, index) -> None:
    net = _nets(widths)[index]
    points = torch.randn(2, 101, 3)
    out = check_forward(net, points, "int8")
    torch.testing.assert_close(out, _emulated_int8(net, points), rtol=2e-4, atol=2e-4)
    fp32 = check_forward(net, points)
    assert not torch.equal(out, fp32)  # it is the int8 path
    assert (out - fp32).abs().max() < 0.05 * fp32.abs().max()


def test_int8_on_torch_equals_the_native_kernels(monkeypatch) -> None:
    net = _nets((16, 32, 64))[0]
    points = torch.randn(2, 64, 3)
    native = check_forward(net, points, "int8")
    monkeypatch.setattr(gcn3d_kernels, "native_kernels", lambda enable=True: None)
    torch.testing.assert_close(check_forward(net, points, "int8"), native,
                               rtol=1e-5, atol=1e-5)


def test_widths_the_kernel_cannot_take_run_fp32() -> None:
    assert int8_applies((64, 128, 256)) and int8_applies((8, 16, 32, 48))
    assert not int8_applies((8, 16)) and not int8_applies((16, 32, 40))
    assert not int8_applies((6, 16, 32))
    net = _nets((8, 16))[0]
    points = torch.randn(1, 40, 3)
    torch.testing.assert_close(check_forward(net, points, "int8"), check_forward(net, points))


def test_the_folded_weights_follow_changed_weights() -> None:
    net = _nets((16, 32, 64))[1]
    points = torch.randn(1, 30, 3)
    before = check_forward(net, points)
    assert isinstance(net._check_cache, check_path._FoldedCheckNet)
    with torch.no_grad():
        net.points[0].weight.mul_(-1.0)
    with torch.inference_mode():
        expected = net(points)
    assert not torch.allclose(expected, before)
    torch.testing.assert_close(check_forward(net, points), expected, rtol=1e-5, atol=1e-5)


def test_bad_inputs_say_what_was_wrong() -> None:
    net = _nets((8, 16))[0]
    with pytest.raises(ValueError, match="precision"):
        check_forward(net, torch.zeros(1, 4, 3), "bf16")  # type: ignore[arg-type]
    for shape in ((4, 3), (1, 4, 2), (1, 0, 3), (0, 4, 3)):
        with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
            check_forward(net, torch.zeros(shape))


def _box_cloud(generator: torch.Generator, n: int = 1024) -> Tensor:
    """Points on the surface of a random box, scaled by its diagonal (heading_input-like)."""
    extents = torch.rand(3, generator=generator) * 0.8 + 0.2
    points = (torch.rand(n, 3, generator=generator) - 0.5) * extents
    face = torch.randint(0, 3, (n,), generator=generator)
    side = torch.randint(0, 2, (n,), generator=generator).float() - 0.5
    points[torch.arange(n), face] = side * extents[face]
    return points / extents.norm()


def test_the_packaged_networks_in_int8_agree_with_fp32() -> None:
    """On box-like clouds: the heading networks' most probable turn is the same bin or a
    neighbour, their probabilities within 0.05; the up networks' axes within 1 degree."""
    generator = torch.Generator().manual_seed(5)
    clouds = torch.stack([_box_cloud(generator) for _ in range(8)])
    for category in ("camera", "mug"):
        net = load_heading_net(packaged_heading_path(category))
        p32 = torch.softmax(check_forward(net, clouds), dim=-1)
        p8 = torch.softmax(check_forward(net, clouds, "int8"), dim=-1)
        assert (p8 - p32).abs().max() < 0.05
        bins = p32.shape[1]
        gap = (p8.argmax(dim=1) - p32.argmax(dim=1)).abs()
        assert (torch.minimum(gap, bins - gap) <= 1).all()
    for category in ("camera", "bowl", "mug"):
        net = load_up_net(packaged_up_path(category))
        cos = (check_forward(net, clouds) * check_forward(net, clouds, "int8")).sum(dim=1)
        assert torch.rad2deg(torch.acos(cos.clamp(max=1.0))).max() < 1.0
