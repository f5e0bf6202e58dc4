"""Pruning with least-squares reconstruction (gpv_pose_core.model.pruning): the calibration sums,
the channel choice and the refitted second layer, each against an independent computation."""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from gpv_pose_core.model import network as network_module
from gpv_pose_core.model.network import GPVNet
from gpv_pose_core.model.pruning import (
    HeadStatistics,
    collect_head_statistics,
    prune_heads,
    prune_heads_reconstructed,
    reconstruct_head,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))  # test/core/model: trained_like

from trained_like import trained_like_network  # noqa: E402

HEADS = ("rot_green", "rot_red", "ts")


def _batches(count: int = 2, batch: int = 2, points: int = 128, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(count):
        p = torch.randn(batch, points, 3, generator=g) * 0.05 + torch.tensor([0.0, 0.0, 0.6])
        out.append((p, torch.randint(0, 6, (batch,), generator=g)))
    return out


def _explicit_rows(net: GPVNet, batches, seed: int = 0) -> dict[str, tuple]:
    """Each head's hidden activations and second-layer outputs, from the full forward (its
    ``forward_after_conv1`` input captured) with torch's own batch_norm, float64."""
    rows: dict[str, list] = {name: [] for name in HEADS}
    original = network_module.PoseHead.forward_after_conv1

    def capture(head, first):
        name = next(n for n in HEADS if getattr(net.posenet, n) is head)
        bn = head.bn1
        a = F.relu(F.batch_norm(first.reshape(-1, first.shape[-1]).double(),
                                bn.running_mean.double(), bn.running_var.double(),
                                bn.weight.double(), bn.bias.double(), False, 0.0, bn.eps))
        y = a @ head.conv2.weight[:, :, 0].double().t() + head.conv2.bias.double()
        rows[name].append((a.numpy(), y.numpy()))
        return original(head, first)

    network_module.PoseHead.forward_after_conv1 = capture
    try:
        torch.manual_seed(seed)
        with torch.no_grad():
            for points, category in batches:
                net(points, category)
    finally:
        network_module.PoseHead.forward_after_conv1 = original
    return {n: (np.concatenate([a for a, _ in r]), np.concatenate([y for _, y in r]))
            for n, r in rows.items()}


def _statistics(a: np.ndarray, y: np.ndarray) -> HeadStatistics:
    stats = HeadStatistics(a.shape[1], y.shape[1])
    stats.add(torch.from_numpy(a), torch.from_numpy(y))
    return stats


def test_statistics_are_the_sums_of_the_full_forwards_rows():
    net = trained_like_network(64)
    batches = _batches()
    stats = collect_head_statistics(net, batches, seed=3)
    explicit = _explicit_rows(net, batches, seed=3)
    for name in HEADS:
        a, y = explicit[name]
        s = stats[name]
        assert s.rows == a.shape[0] == 2 * 2 * 128
        np.testing.assert_allclose(s.sum_hidden.numpy(), a.sum(0), rtol=1e-4, atol=1e-3)
        np.testing.assert_allclose(s.hidden_products.numpy(), a.T @ a, rtol=1e-4, atol=1e-2)
        np.testing.assert_allclose(s.cross_products.numpy(), a.T @ y, rtol=1e-4, atol=1e-2)
        np.testing.assert_allclose(s.output_squares.numpy(), (y * y).sum(0), rtol=1e-4)


def test_collecting_leaves_the_callers_random_state_and_mode():
    net = trained_like_network(64).train()
    torch.manual_seed(11)
    expected = torch.rand(3)
    torch.manual_seed(11)
    collect_head_statistics(net, _batches(count=1))
    torch.testing.assert_close(torch.rand(3), expected)
    assert net.training


def _correlated_rows(rows: int, hidden: int, outputs: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    mix = rng.normal(size=(hidden, hidden)) * 0.5 + np.eye(hidden)
    a = np.maximum(rng.normal(size=(rows, hidden)) @ mix + 0.3, 0.0)
    w = rng.normal(size=(outputs, hidden))
    y = a @ w.T + rng.normal(size=outputs) + 0.05 * rng.normal(size=(rows, outputs))
    return a, y, w


def test_refitted_layer_is_the_least_squares_solution_on_the_kept_channels():
    a, y, w = _correlated_rows(500, 12, 5)
    result = reconstruct_head(_statistics(a, y), torch.from_numpy(w), None, 6, ridge=0.0)
    keep = result.keep.numpy()
    design = np.hstack([a[:, keep], np.ones((a.shape[0], 1))])
    solution = np.linalg.lstsq(design, y, rcond=None)[0]
    np.testing.assert_allclose(result.weight.numpy(), solution[:-1].T, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(result.bias.numpy(), solution[-1], rtol=1e-6, atol=1e-8)
    residual = design @ solution - y
    variance = ((y - y.mean(0)) ** 2).sum(1).mean()
    assert result.error == pytest.approx((residual ** 2).sum(1).mean() / variance, rel=1e-6)
    plain = a[:, keep] @ w[:, keep].T - y  # the kept columns unchanged (the bias 0 here)
    assert result.plain_error == pytest.approx((plain ** 2).sum(1).mean() / variance, rel=1e-6)
    assert result.error < result.plain_error


def test_channel_choice_is_backward_elimination_by_least_squares_error():
    """Against a naive elimination that refits every candidate subset with numpy's lstsq."""
    a, y, w = _correlated_rows(300, 8, 3, seed=4)

    def error(subset):
        design = np.hstack([a[:, subset], np.ones((a.shape[0], 1))])
        solution = np.linalg.lstsq(design, y, rcond=None)[0]
        return ((design @ solution - y) ** 2).sum()

    keep = list(range(8))
    while len(keep) > 3:
        keep.remove(min(keep, key=lambda j: error([k for k in keep if k != j])))
    result = reconstruct_head(_statistics(a, y), torch.from_numpy(w), None, 3, ridge=0.0)
    assert result.keep.tolist() == keep
    # and no worse than 1 % above the best subset of that size
    best = min(error(list(c)) for c in itertools.combinations(range(8), 3))
    assert error(keep) <= 1.01 * best


def _duplicated_network(width: int = 64) -> GPVNet:
    """Heads whose channels ``width/2 ..`` repeat channels ``0 .. width/2`` exactly (conv1 and
    bn1), with the second layer's weights on each pair split at random: pruning to ``width/2``
    loses nothing when the pairs' columns are summed."""
    net = trained_like_network(width)
    half = width // 2
    g = torch.Generator().manual_seed(9)
    for name in HEADS:
        head = getattr(net.posenet, name)
        for tensor in (head.conv1.weight, head.conv1.bias, head.bn1.weight, head.bn1.bias,
                       head.bn1.running_mean, head.bn1.running_var):
            tensor.data[half:] = tensor.data[:half]
        share = torch.rand(256, half, generator=g)
        total = head.conv2.weight.data[:, :half, 0] + head.conv2.weight.data[:, half:, 0]
        head.conv2.weight.data[:, :half, 0] = total * share
        head.conv2.weight.data[:, half:, 0] = total * (1 - share)
    return net


def test_pruning_duplicated_channels_reproduces_the_full_network():
    net = _duplicated_network()
    stats = collect_head_statistics(net, _batches(count=3))
    pruned, heads = prune_heads_reconstructed(net, 32, stats, ridge=1e-9)
    assert pruned.head_width == 32
    for name, result in heads.items():
        kept = set(result.keep.tolist())
        live = torch.diagonal(stats[name].moments()[2])[:32] > 1e-9  # (a pair may never fire)
        assert all((c in kept) or (c + 32 in kept) for c in range(32) if live[c]), name
        assert result.error < 1e-4  # (float32 products in the sums)
        assert result.plain_error > 0.01
    points, category = _batches(count=1, seed=5)[0]
    with torch.no_grad():
        torch.manual_seed(2)
        full = net(points, category)
        torch.manual_seed(2)
        small = pruned(points, category)
    for field in ("rot_y", "rot_x", "conf_y", "conf_x", "translation", "size_residual"):
        torch.testing.assert_close(getattr(small, field), getattr(full, field), rtol=1e-4,
                                   atol=1e-4, msg=field)
    # the encoder and the other heads are copies
    for key, value in net.state_dict().items():
        if not any(key.startswith(f"posenet.{h}.conv1") or key.startswith(f"posenet.{h}.bn1")
                   or key.startswith(f"posenet.{h}.conv2") for h in HEADS):
            torch.testing.assert_close(pruned.state_dict()[key], value, msg=key)


def test_reconstruction_is_closer_to_the_full_network_than_plain_pruning():
    """On points it was not calibrated on, the pose outputs of the reconstructed heads are
    nearer the full network's than those of importance pruning."""
    net = trained_like_network(128)
    stats = collect_head_statistics(net, _batches(count=4, batch=4, seed=6))
    rebuilt, _ = prune_heads_reconstructed(net, 64, stats)
    plain = prune_heads(net, 64)
    points, category = _batches(count=1, batch=4, seed=7)[0]

    def outputs(model):
        torch.manual_seed(4)
        with torch.no_grad():
            o = model(points, category)
        return torch.cat([o.rot_y, o.rot_x, o.translation, o.size_residual], dim=1)

    full = outputs(net)
    assert (outputs(rebuilt) - full).norm() < 0.5 * (outputs(plain) - full).norm()


def test_errors_name_what_is_wrong():
    net = trained_like_network(64)
    stats = collect_head_statistics(net, _batches(count=1))
    with pytest.raises(ValueError, match="exceeds"):
        prune_heads_reconstructed(net, 96, stats)
    with pytest.raises(ValueError, match="multiple of 32"):
        prune_heads_reconstructed(net, 40, stats)
    with pytest.raises(ValueError, match="no statistics for head 'ts'"):
        prune_heads_reconstructed(net, 32, {k: v for k, v in stats.items() if k != "ts"})
    wide = collect_head_statistics(trained_like_network(96), _batches(count=1))
    with pytest.raises(ValueError, match="96 hidden channels"):
        prune_heads_reconstructed(net, 32, wide)
    with pytest.raises(ValueError, match="fewer than 2"):
        reconstruct_head(HeadStatistics(64), torch.zeros(256, 64), None, 32)
    a, y, w = _correlated_rows(50, 8, 3)
    with pytest.raises(ValueError, match="width must be in 1..8"):
        reconstruct_head(_statistics(a, y), torch.from_numpy(w), None, 9)
    with pytest.raises(ValueError, match="do not vary"):
        reconstruct_head(_statistics(a, np.zeros_like(y)), torch.from_numpy(w), None, 4)
