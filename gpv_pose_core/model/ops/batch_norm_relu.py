"""``ReLU(BatchNorm1d(x))`` over rows ``(R, C)``, fused natively while training.

Every BatchNorm of the network is followed by a ReLU and, in the row layout the training
forward uses, normalises the columns of a contiguous ``(R, C)`` matrix (``R = B * N`` points).
torch runs that as separate passes (statistics, normalisation, ReLU; in the backward the ReLU
mask, then two batch-norm passes) over tensors of up to ``(16 * 1028, 1024)``; the native
version (``native/gcn3d_kernels.c``, ``gpv_bn_*``) takes two passes each way, sums the
statistics in double and keeps no ReLU output or mask for the backward pass (it recomputes
the mask from ``x``). The reference is torch's own ``F.relu(bn(x))``; the two agree to float
rounding (tested against float64), running statistics included.

Used in training mode only, for fp32 CPU rows of a plain ``nn.BatchNorm1d`` with affine
parameters; everything else (evaluation mode, other dtypes or devices, ``SyncBatchNorm``,
no native kernels) runs the reference.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from gpv_pose_core.model.ops.gcn3d_kernels import native_kernels

__all__ = ["batch_norm_relu", "batch_norm_relu_reference", "native_batch_norm_relu_applies"]


def batch_norm_relu_reference(x: Tensor, bn: nn.BatchNorm1d) -> Tensor:
    """``F.relu(bn(x))``: the torch reference (updates ``bn``'s running statistics in
    training mode, as the module does)."""
    return F.relu(bn(x))


def native_batch_norm_relu_applies(x: Tensor, bn: nn.BatchNorm1d) -> bool:
    """Whether ``batch_norm_relu`` takes the native kernels for these rows and this module."""
    return (
        bn.training
        and type(bn) is nn.BatchNorm1d
        and bn.weight is not None
        and bn.bias is not None
        and x.dim() == 2
        and x.shape[0] > 1
        and x.shape[1] == bn.num_features
        and x.device.type == "cpu"
        and x.dtype == torch.float32
        and bn.weight.dtype == torch.float32
        and x.is_contiguous()
        and not torch.is_autocast_enabled("cpu")
        and native_kernels() is not None
    )


def batch_norm_relu(x: Tensor, bn: nn.BatchNorm1d) -> Tensor:
    """``ReLU(BatchNorm1d(x))`` for rows ``x (R, C)`` (C = ``bn.num_features``).

    In training mode with batch statistics, natively where ``native_batch_norm_relu_applies``
    (same values, gradients and running-statistics update as the reference to float rounding);
    otherwise ``batch_norm_relu_reference``.
    """
    weight, bias = bn.weight, bn.bias
    if weight is None or bias is None or not native_batch_norm_relu_applies(x, bn):
        return batch_norm_relu_reference(x, bn)
    y, mean, var = _BatchNormReLURows.apply(x, weight, bias, bn.eps)
    _update_running_stats(bn, mean, var, x.shape[0])
    return y


def _update_running_stats(bn: nn.BatchNorm1d, mean: Tensor, var: Tensor, rows: int) -> None:
    """What ``nn.BatchNorm1d.forward`` does to the running statistics in training mode (the
    running variance takes the unbiased batch variance)."""
    if not bn.track_running_stats or bn.running_mean is None or bn.running_var is None:
        return
    momentum = 0.0 if bn.momentum is None else bn.momentum
    if bn.num_batches_tracked is not None:
        bn.num_batches_tracked.add_(1)
        if bn.momentum is None:
            momentum = 1.0 / float(bn.num_batches_tracked)
    with torch.no_grad():
        bn.running_mean.mul_(1.0 - momentum).add_(mean.to(bn.running_mean.dtype), alpha=momentum)
        unbiased = var * (rows / (rows - 1))
        bn.running_var.mul_(1.0 - momentum).add_(unbiased.to(bn.running_var.dtype), alpha=momentum)


def _partials(threads: int, width: int) -> Tensor:
    return torch.zeros(threads, 2, width, dtype=torch.float64)


class _BatchNormReLURows(torch.autograd.Function):
    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any, x: Tensor, weight: Tensor, bias: Tensor, eps: float
    ) -> tuple[Tensor, Tensor, Tensor]:
        lib = native_kernels()
        if lib is None:  # native_batch_norm_relu_applies checked it
            raise RuntimeError("the native kernels are not loaded")
        rows, width = x.shape
        threads = torch.get_num_threads()
        x = x.detach()
        # Sums of x minus its first row (against cancellation in the sum of squares).
        centre = x[0].clone()
        partials = _partials(threads, width)
        if not lib.gpv_bn_sums(x.data_ptr(), centre.data_ptr(), rows, width,
                               partials.data_ptr(), threads):
            raise MemoryError("batch_norm_relu: the native kernels could not allocate")
        sums = partials.sum(0) / rows
        mean = centre.double() + sums[0]
        var = (sums[1] - sums[0] * sums[0]).clamp_min(0.0)
        invstd = (var + eps).rsqrt()
        scale64 = weight.detach().double() * invstd
        scale = scale64.float()
        shift = (bias.detach().double() - mean * scale64).float()
        y = torch.empty_like(x)
        lib.gpv_bn_relu_apply(
            x.data_ptr(), scale.data_ptr(), shift.data_ptr(), y.data_ptr(), rows, width, threads
        )
        ctx.save_for_backward(x, scale, shift, mean, invstd)
        mean32, var32 = mean.float(), var.float()
        ctx.mark_non_differentiable(mean32, var32)
        return y, mean32, var32

    @staticmethod
    @once_differentiable
    def backward(  # type: ignore[override]
        ctx: Any, grad_y: Tensor, _grad_mean: Tensor, _grad_var: Tensor
    ) -> tuple[Tensor | None, Tensor | None, Tensor | None, None]:
        lib = native_kernels()
        if lib is None:
            raise RuntimeError("the native kernels are not loaded")
        x, scale, shift, mean, invstd = ctx.saved_tensors
        rows, width = x.shape
        threads = torch.get_num_threads()
        grad_y = grad_y.contiguous()
        centre = mean.float()
        partials = _partials(threads, width)
        if not lib.gpv_bn_relu_grad_sums(
            grad_y.data_ptr(), x.data_ptr(), scale.data_ptr(), shift.data_ptr(),
            centre.data_ptr(), rows, width, partials.data_ptr(), threads,
        ):
            raise MemoryError("batch_norm_relu: the native kernels could not allocate")
        sum_g, sum_gc = partials.sum(0)  # sums of m * g and of m * g * (x - centre)
        # sum over rows of m * g * x_hat, with x_hat = (x - mean) * invstd
        sum_g_xhat = invstd * (sum_gc + (centre.double() - mean) * sum_g)
        grad_weight = sum_g_xhat.float() if ctx.needs_input_grad[1] else None
        grad_bias = sum_g.float() if ctx.needs_input_grad[2] else None
        grad_x = None
        if ctx.needs_input_grad[0]:
            scale64 = scale.double()
            # dx = scale * (m * g - mean(m * g) - x_hat * mean(m * g * x_hat))
            #    = m * g * scale + k1 + k2 * (x - centre)
            k2 = -scale64 * invstd * sum_g_xhat / rows
            k1 = (-scale64 * sum_g / rows - k2 * (mean - centre.double())).float()
            k2 = k2.float()
            grad_x = torch.empty_like(x)
            lib.gpv_bn_relu_grad_input(
                grad_y.data_ptr(), x.data_ptr(), scale.data_ptr(), shift.data_ptr(),
                centre.data_ptr(), k1.data_ptr(), k2.data_ptr(), grad_x.data_ptr(), rows, width,
                threads,
            )
        return grad_x, grad_weight, grad_bias, None
