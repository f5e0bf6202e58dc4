"""batch_norm_relu: the native training-mode BatchNorm + ReLU against torch's in float64."""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

from gpv_pose_core.model.ops import batch_norm_relu as bnr
from gpv_pose_core.model.ops.gcn3d_kernels import native_kernels

needs_native = pytest.mark.skipif(native_kernels() is None, reason="no native kernels here")


def _module(width: int, seed: int, momentum: float | None = 0.1) -> nn.BatchNorm1d:
    gen = torch.Generator().manual_seed(seed)
    bn = nn.BatchNorm1d(width, momentum=momentum)
    with torch.no_grad():
        bn.weight.copy_(torch.randn(width, generator=gen))
        bn.bias.copy_(torch.randn(width, generator=gen))
        bn.running_mean.copy_(torch.randn(width, generator=gen))
        bn.running_var.copy_(torch.rand(width, generator=gen) + 0.5)
    return bn


def _relative(got: torch.Tensor, want: torch.Tensor) -> float:
    return float((got.detach().double() - want.detach()).abs().max() / want.detach().abs().max())


@needs_native
@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize(
    ("rows", "width", "offset"),
    [(1000, 64, 0.0), (333, 37, 5.0), (65, 1, -3.0), (4113, 1024, 20.0), (2, 5, 0.0)],
)
def test_values_gradients_and_running_stats_match_float64(rows, width, offset, threads):
    """Rows not a multiple of the 32-row blocks, widths not of the vector length, data far from
    zero mean (the sum of squares' cancellation), one and two threads."""
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        gen = torch.Generator().manual_seed(rows + width)
        bn = _module(width, seed=width)
        ref = copy.deepcopy(bn).double()
        x = (torch.randn(rows, width, generator=gen) * 2.0 + offset).requires_grad_(True)
        x64 = x.detach().double().requires_grad_(True)
        grad = torch.randn(rows, width, generator=gen)
        assert bnr.native_batch_norm_relu_applies(x, bn)
        y = bnr.batch_norm_relu(x, bn)
        want = torch.relu(ref(x64))
        y.backward(grad)
        want.backward(grad.double())
    finally:
        torch.set_num_threads(previous)
    assert y.dtype == torch.float32 and y.shape == (rows, width)
    assert _relative(y, want) < 1e-6
    assert bool((y >= 0).all())
    # Elements whose pre-activation is within float rounding of 0 may take the other side of
    # the ReLU in fp32 (as torch's own fp32 does): left out of the element-wise comparison.
    with torch.no_grad():
        pre = copy.deepcopy(bn).double().train()(x64.detach())  # same batch statistics
        clear = pre.abs() > 1e-5 * (1.0 + pre.abs().max())
    assert x.grad is not None and x64.grad is not None
    diff = (x.grad.double() - x64.grad).abs()[clear]
    if rows > 2:
        assert float(diff.max()) < 1e-5 * float(x64.grad.abs().max())
    else:  # x_hat is +-1 and the input gradient cancels: compare it to its terms' size
        assert float(diff.max()) < 1e-5 * float(grad.abs().max() * bn.weight.detach().abs().max())
    # The parameters' gradients sum over rows: an element on the other side of the ReLU may
    # move them by its own term (g * x_hat for the weight, g for the bias), no more.
    x_hat = (pre - ref.bias.detach()) / ref.weight.detach()
    g64 = grad.double()
    for got, want, term in ((bn.weight.grad, ref.weight.grad, g64 * x_hat),
                            (bn.bias.grad, ref.bias.grad, g64)):
        assert got is not None and want is not None
        slack = (term.abs() * ~clear).sum(0) + 1e-5 * float(want.abs().max())
        assert bool(((got.double() - want).abs() <= slack).all())
    assert _relative(bn.running_mean, ref.running_mean) < 1e-6
    assert _relative(bn.running_var, ref.running_var) < 1e-6
    assert int(bn.num_batches_tracked) == int(ref.num_batches_tracked) == 1


@needs_native
def test_dead_and_live_columns_get_the_reference_mask():
    """A column whose every value the ReLU clips passes no gradient to x; one that is never
    clipped passes all of it (the mask is recomputed from x in the backward pass)."""
    bn = _module(3, seed=1)
    with torch.no_grad():
        bn.weight.fill_(1.0)
        bn.bias.copy_(torch.tensor([-100.0, 100.0, 0.0]))
    x = torch.randn(200, 3, generator=torch.Generator().manual_seed(2)).requires_grad_(True)
    y = bnr.batch_norm_relu(x, bn)
    assert bool((y[:, 0] == 0).all()) and bool((y[:, 1] > 0).all())
    y.sum().backward()
    assert x.grad is not None
    assert bool((x.grad[:, 0] == 0).all())
    assert bn.weight.grad is not None and float(bn.weight.grad[0]) == 0.0
    # d/dx of sum(normalised x) over the column is zero (mean and scale absorb it)
    assert float(x.grad[:, 1].abs().max()) < 1e-5


@needs_native
def test_cumulative_momentum_and_untracked_statistics():
    x = torch.randn(50, 4, generator=torch.Generator().manual_seed(3)) + 1.0
    for momentum in (None, 0.3):
        bn = _module(4, seed=4, momentum=momentum)
        ref = copy.deepcopy(bn)
        for _ in range(3):
            bnr.batch_norm_relu(x, bn)
            torch.relu(ref(x))
        torch.testing.assert_close(bn.running_mean, ref.running_mean, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(bn.running_var, ref.running_var, rtol=1e-6, atol=1e-6)
        assert int(bn.num_batches_tracked) == int(ref.num_batches_tracked) == 3
    bn = nn.BatchNorm1d(4, track_running_stats=False)
    torch.testing.assert_close(bnr.batch_norm_relu(x, bn), torch.relu(bn(x)), rtol=1e-5,
                               atol=1e-5)
    assert bn.running_mean is None


def test_reference_wherever_the_native_kernels_do_not_apply():
    """Evaluation mode, float64, non-contiguous rows, 3-D input and BatchNorm subclasses take
    torch's own computation, bit for bit."""
    bn = _module(6, seed=5)
    x = torch.randn(40, 6, generator=torch.Generator().manual_seed(6))
    bn.eval()
    assert not bnr.native_batch_norm_relu_applies(x, bn)
    assert torch.equal(bnr.batch_norm_relu(x, bn), torch.relu(bn(x)))
    bn.train()
    cases = [
        (x.double(), copy.deepcopy(bn).double()),
        (torch.randn(6, 40).t(), copy.deepcopy(bn)),
        (x.view(4, 10, 6).transpose(1, 2), copy.deepcopy(bn)),
    ]
    for rows, module in cases:
        assert not bnr.native_batch_norm_relu_applies(rows, module)
        twin = copy.deepcopy(module)
        assert torch.equal(bnr.batch_norm_relu(rows, module), torch.relu(twin(rows)))
    sub = type("MyBatchNorm", (nn.BatchNorm1d,), {})(6)
    assert not bnr.native_batch_norm_relu_applies(x, sub)


def test_without_native_kernels_the_reference_runs(monkeypatch):
    monkeypatch.setattr(bnr, "native_kernels", lambda: None)
    bn = _module(5, seed=7)
    x = torch.randn(30, 5, generator=torch.Generator().manual_seed(8))
    assert not bnr.native_batch_norm_relu_applies(x, bn)
    twin = copy.deepcopy(bn)
    assert torch.equal(bnr.batch_norm_relu(x, bn), torch.relu(twin(x)))
    torch.testing.assert_close(bn.running_mean, twin.running_mean, rtol=0, atol=0)
