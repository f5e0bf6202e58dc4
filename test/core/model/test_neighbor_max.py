"""neighbor_max: values and gradients equal to plain autograd over the full (B, N, K, W) tensor."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from gpv_pose_core.model.ops import gcn3d
from gpv_pose_core.model.ops.neighbor_max import neighbor_max


def _inputs(seed: int, with_features: bool):
    gen = torch.Generator().manual_seed(seed)
    batch, count, rows, k, width = 2, 7, 9, 4, 5
    dirs = F.normalize(torch.randn(batch, count, k, 3, generator=gen, dtype=torch.float64), dim=-1)
    unit = F.normalize(torch.randn(3, width, generator=gen, dtype=torch.float64), dim=0)
    feats = torch.randn(batch, rows, width, generator=gen, dtype=torch.float64)
    index = torch.randint(0, rows, (batch, count, k), generator=gen)
    dirs.requires_grad_(True)
    unit.requires_grad_(True)
    feats.requires_grad_(True)
    return dirs, unit, (feats if with_features else None), (index if with_features else None)


def _plain(dirs, unit, feats, index):
    theta = torch.relu(dirs @ unit)
    if feats is not None:
        theta = theta * gcn3d.gather_rows(feats, index)
    return theta.max(dim=2)[0]


@pytest.mark.parametrize("with_features", [True, False])
def test_values_and_gradients_equal_plain_autograd(with_features: bool) -> None:
    inputs = _inputs(3, with_features)
    weight = torch.randn(2, 7, 5, dtype=torch.float64)
    ours = neighbor_max(*inputs)
    ref = _plain(*inputs)
    assert torch.equal(ours, ref)
    leaves = [t for t in inputs[:3] if t is not None]
    got = torch.autograd.grad((ours * weight).sum(), leaves)
    want = torch.autograd.grad((ref * weight).sum(), leaves)
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("with_features", [True, False])
def test_gradcheck(with_features: bool) -> None:
    dirs, unit, feats, index = _inputs(5, with_features)
    # A winner margin far above the finite-difference step: distinct, well-separated values.
    assert torch.autograd.gradcheck(
        lambda d, u, f: neighbor_max(d, u, f, index),
        (dirs, unit, feats),
        eps=1e-7,
        atol=1e-6,
    )


def test_graph_conv_weight_gradients_match_plain_formulation() -> None:
    torch.manual_seed(0)
    conv = gcn3d.GraphConv(4, 6, 3).double()
    points = torch.randn(2, 20, 3, dtype=torch.float64)
    feats = torch.randn(2, 20, 4, dtype=torch.float64, requires_grad=True)
    index = gcn3d.neighbor_indices(points, 5)
    out = conv(index, points, feats)
    # The plain formulation with every intermediate kept by autograd.
    dirs = gcn3d.neighbor_directions(points, index)
    theta = torch.relu(dirs @ F.normalize(conv.directions, dim=0))
    y = feats @ conv.weights + conv.bias
    act = theta * gcn3d.gather_rows(y[:, :, 6:], index)
    ref = y[:, :, :6] + act.reshape(2, 20, 5, 3, 6).max(dim=2)[0].sum(dim=2)
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    params = [conv.weights, conv.bias, conv.directions, feats]
    got = torch.autograd.grad(out.square().sum(), params)
    want = torch.autograd.grad(ref.square().sum(), params)
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w, rtol=1e-10, atol=1e-12)


def test_needs_features_and_index_together() -> None:
    dirs, unit, feats, _ = _inputs(1, True)
    with pytest.raises(ValueError, match="both"):
        neighbor_max(dirs, unit, feats, None)


def test_under_autocast_the_maximum_runs_in_fp32() -> None:
    """bf16 training (autocast): bf16 support features come in, the maximum is taken in fp32
    (the value of the plain fp32 computation on those features) and gradients reach them."""
    gen = torch.Generator().manual_seed(3)
    batch, count, rows, k, width = 2, 30, 40, 10, 70
    dirs = F.normalize(torch.randn(batch, count, k, 3, generator=gen), dim=-1)
    unit = F.normalize(torch.randn(3, width, generator=gen), dim=0)
    feats = torch.randn(batch, rows, width, generator=gen).bfloat16().requires_grad_(True)
    index = torch.randint(0, rows, (batch, count, k), generator=gen)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        ours = neighbor_max(dirs, unit, feats, index)
    assert ours.dtype == torch.float32
    ref = _plain(dirs, unit, feats.detach().float(), index)
    torch.testing.assert_close(ours, ref, rtol=1e-5, atol=1e-6)
    ours.sum().backward()
    assert feats.grad is not None and feats.grad.dtype == torch.bfloat16
    assert torch.count_nonzero(feats.grad) > 0


@pytest.mark.parametrize("with_features", [True, False])
@pytest.mark.parametrize("width", [64, 96, 37])
def test_native_argmax_winner_is_the_first_of_equal_values(with_features: bool,
                                                          width: int) -> None:
    """Neighbours repeated (same direction, same feature row) give exactly equal values: the
    native forward's winner is the first of them in every column, on every vector path."""
    from gpv_pose_core.model.ops.gcn3d_kernels import native_kernels, neighbor_argmax

    if native_kernels() is None:
        pytest.skip("native kernels unavailable here (no C compiler)")
    gen = torch.Generator().manual_seed(7)
    rows = 23  # k = 6 neighbours: three, then the same three again
    base = F.normalize(torch.randn(rows, 3, 3, generator=gen), dim=-1)
    dirs = torch.cat([base, base], dim=1).contiguous()  # neighbour j and j + 3 are equal
    unit = F.normalize(torch.randn(3, width, generator=gen), dim=0)
    table = torch.randn(rows, width, generator=gen)
    index = torch.randint(0, rows, (rows, 3), generator=gen)
    index = torch.cat([index, index], dim=1).contiguous() if with_features else None
    out = neighbor_argmax(dirs, index, table if with_features else None, unit)
    assert out is not None
    best, arg, theta_won, feat_won = out
    # Independent: float64 values per neighbour, the first index reaching the maximum.
    theta = torch.relu(dirs.double() @ unit.double())  # (rows, k, width)
    values = theta * table.double()[index] if index is not None else theta
    first = (values == values.amax(dim=1, keepdim=True)).double().argmax(dim=1)
    assert arg.dtype == torch.uint8
    assert torch.all(arg.long() < 3)  # never the later copy
    assert torch.equal(arg.long(), first)
    torch.testing.assert_close(best.double(), values.amax(dim=1), rtol=1e-5, atol=1e-6)
    won = theta.gather(1, arg.long().unsqueeze(1)).squeeze(1)
    torch.testing.assert_close(theta_won.double(), won, rtol=1e-5, atol=1e-6)
    if index is not None:
        assert feat_won is not None
        assert torch.equal(feat_won, table.gather(0, index.gather(1, arg.long())))


def _support_sum(best: torch.Tensor, support_num: int) -> torch.Tensor:
    batch, count, width = best.shape
    return best.view(batch, count, support_num, width // support_num).sum(dim=2)


@pytest.mark.parametrize("with_features", [True, False])
def test_support_sum_equals_summing_the_plain_maxima(with_features: bool) -> None:
    """support_num = S: the maxima summed over the S support-major column groups, gradients
    included (torch path, float64)."""
    gen = torch.Generator().manual_seed(11)
    batch, count, rows, k, support_num, c_num = 2, 7, 9, 4, 3, 5
    width = support_num * c_num
    dirs = F.normalize(torch.randn(batch, count, k, 3, generator=gen, dtype=torch.float64), dim=-1)
    unit = F.normalize(torch.randn(3, width, generator=gen, dtype=torch.float64), dim=0)
    feats = torch.randn(batch, rows, width, generator=gen, dtype=torch.float64)
    index = torch.randint(0, rows, (batch, count, k), generator=gen)
    leaves = [dirs.requires_grad_(True), unit.requires_grad_(True)]
    if with_features:
        leaves.append(feats.requires_grad_(True))
    else:
        feats, index = None, None
    ours = neighbor_max(dirs, unit, feats, index, support_num=support_num)
    ref = _support_sum(_plain(dirs, unit, feats, index), support_num)
    assert ours.shape == (batch, count, c_num)
    torch.testing.assert_close(ours, ref, rtol=1e-12, atol=1e-12)
    weight = torch.randn(batch, count, c_num, generator=gen, dtype=torch.float64)
    got = torch.autograd.grad((ours * weight).sum(), leaves)
    want = torch.autograd.grad((ref * weight).sum(), leaves)
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("with_features", [True, False])
# (S, C), one support (S = 1): 5 scalar columns only; 64 whole vector blocks with and without
# features (AVX-512 and AVX2); 96 the AVX2 surface block, AVX-512 blocks plus 16-column
# blocks; 130 blocks + tail. Summed supports: vector blocks inside one support (4 x 16,
# 3 x 32), the network's 7 supports over 64 columns (the two threads' column ranges split a
# support), and 65 columns (tails, a support boundary inside a vector block).
@pytest.mark.parametrize(
    "supports", [(1, 5), (1, 64), (1, 96), (1, 130), (4, 16), (3, 32), (7, 64), (2, 65)]
)
def test_native_fp32_path_matches_plain_autograd(with_features: bool,
                                                 supports: tuple[int, int]) -> None:
    """fp32 CPU runs the native forward (uint8 winners; with S > 1 it sums the supports
    itself) and backward kernels (taking the (R, C) gradient of that sum); both against plain
    autograd over the (summed) maxima."""
    from gpv_pose_core.model.ops.gcn3d_kernels import native_kernels

    if native_kernels() is None:
        pytest.skip("native kernels unavailable here (no C compiler); the torch path is tested")
    support_num, c_num = supports
    width = support_num * c_num
    gen = torch.Generator().manual_seed(width)
    batch, count, rows, k = 3, 40, 50, 10
    dirs = F.normalize(torch.randn(batch, count, k, 3, generator=gen), dim=-1)
    dirs.requires_grad_(True)
    unit = F.normalize(torch.randn(3, width, generator=gen), dim=0).requires_grad_(True)
    table = torch.randn(batch, rows, width + 3, generator=gen).requires_grad_(True)
    # A column slice, as GraphConv passes it (row stride != width).
    feats = table[:, :, 3:] if with_features else None
    index = torch.randint(0, rows, (batch, count, k), generator=gen) if with_features else None
    weight = torch.randn(batch, count, c_num, generator=gen)
    ours = neighbor_max(dirs, unit, feats, index, support_num=support_num)
    ref = _support_sum(_plain(dirs, unit, feats, index), support_num)
    torch.testing.assert_close(ours, ref, rtol=1e-5, atol=1e-5)
    leaves = [dirs, unit] + ([table] if with_features else [])
    got = torch.autograd.grad((ours * weight).sum(), leaves)
    want = torch.autograd.grad((ref * weight).sum(), leaves)
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w, rtol=1e-4, atol=1e-4)


def test_support_num_must_divide_the_columns() -> None:
    dirs, unit, feats, index = _inputs(1, True)
    with pytest.raises(ValueError, match="supports do not divide"):
        neighbor_max(dirs, unit, feats, index, support_num=2)
