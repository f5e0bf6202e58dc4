"""The 3D-GCN neighbour maximum with a memory-light backward pass (used while training).

Both 3D-GCN convolutions reduce a ``(B, N, K, W)`` tensor over the K neighbours:
``max_k ReLU(d_k . u_j) * f[index_k, j]`` (graph convolution) or ``max_k ReLU(d_k . u_j)``
(surface convolution), for unit neighbour directions ``d``, normalised support directions ``u``
(one per column j) and support features ``f``. Plain autograd keeps the ReLU output, the
gathered features and their product (each ``(B, N, K, W)``) for the backward pass, and its
backward fills and scatters ``(B, N, K, W)`` zero tensors. Only the neighbour that won the
maximum receives a gradient, so ``neighbor_max`` keeps the winner's index, ReLU value and
feature (``(B, N, W)`` each) and computes the same gradients (the ones ``torch.max``'s backward
gives: all of it to the index the forward returned) from those.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from gpv_pose_core.model.ops.gcn3d_kernels import neighbor_argmax, neighbor_argmax_backward

__all__ = ["neighbor_max"]


#: Elements of one chunk's ``(rows, K, W)`` intermediates: small enough to stay in cache.
_CHUNK_ELEMENTS = 1 << 18


class _NeighborMax(torch.autograd.Function):
    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any,
        directions: Tensor,
        support_unit: Tensor,
        support_features: Tensor | None,
        index: Tensor | None,
        support_num: int,
    ) -> Tensor:
        batch, count, k, _ = directions.shape
        width = support_unit.shape[1]
        rows = batch * count
        dirs = directions.reshape(rows, k, 3)
        feature_rows = flat_index = None
        if support_features is not None and index is not None:
            vertices = support_features.shape[1]
            feature_rows = support_features.reshape(batch * vertices, width)
            offsets = torch.arange(batch, device=index.device).view(batch, 1, 1) * vertices
            flat_index = (index + offsets).reshape(rows, k)
        native = neighbor_argmax(dirs, flat_index, feature_rows, support_unit, support_num)
        if native is not None:
            best, arg, theta_won, feature_won = native  # best summed over the supports
            rows_done = rows
        else:
            best = dirs.new_empty(rows, width)
            arg = torch.empty(rows, width, dtype=torch.long, device=dirs.device)
            theta_won = dirs.new_empty(rows, width)
            feature_won = None if feature_rows is None else dirs.new_empty(rows, width)
            rows_done = 0
        # Accelerators: fewer, larger chunks (plenty of memory; launch-bound otherwise).
        budget = _CHUNK_ELEMENTS if dirs.device.type == "cpu" else _CHUNK_ELEMENTS * 64
        step = max(1, budget // max(k * width, 1))
        # Row chunks keep the (rows, K, W) intermediates in cache (they are never stored).
        for lo in range(rows_done, rows, step):
            hi = min(lo + step, rows)
            theta = torch.relu(dirs[lo:hi] @ support_unit)  # (c, K, W)
            if feature_rows is None:
                torch.max(theta, dim=1, out=(best[lo:hi], arg[lo:hi]))
            elif flat_index is not None and feature_won is not None:
                gathered = feature_rows.index_select(0, flat_index[lo:hi].reshape(-1))
                gathered = gathered.view(hi - lo, k, width)
                torch.max(theta * gathered, dim=1, out=(best[lo:hi], arg[lo:hi]))
                won = arg[lo:hi].unsqueeze(1)
                feature_won[lo:hi] = gathered.gather(1, won).squeeze(1)
            theta_won[lo:hi] = theta.gather(1, arg[lo:hi].unsqueeze(1)).squeeze(1)
        if native is None and support_num > 1:
            best = best.view(rows, support_num, width // support_num).sum(dim=1)
        ctx.shape = (batch, count, k, width)
        ctx.feature_shape = None if support_features is None else support_features.shape
        ctx.save_for_backward(dirs, support_unit, flat_index, arg, theta_won, feature_won)
        return best.view(batch, count, -1)

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        dirs, support_unit, flat_index, arg, theta_won, feature_won = ctx.saved_tensors
        batch, count, k, width = ctx.shape
        need_dirs, need_unit, need_features, _, _ = ctx.needs_input_grad
        rows = batch * count
        grad = grad.reshape(rows, -1)  # (rows, W / S): shared by the S columns it summed
        grad_dirs = grad_unit = grad_features = None
        feature_shape = ctx.feature_shape
        if arg.dtype == torch.uint8 and (need_unit or need_features):
            # The forward ran natively: so does this (threads own column blocks).
            grad_unit, grad_features = neighbor_argmax_backward(
                grad.float(), dirs.contiguous(), flat_index, arg, theta_won, feature_won,
                None if feature_shape is None else feature_shape[0] * feature_shape[1],
            )
            if grad_features is not None:
                grad_features = grad_features.view(feature_shape)
            if not need_unit:
                grad_unit = None
            if not need_features:
                grad_features = None
            need_unit = need_features = False
        if not (need_unit or need_dirs or need_features):
            return grad_dirs, grad_unit, grad_features, None, None
        if grad.shape[1] != width:
            grad = grad.unsqueeze(1).expand(rows, width // grad.shape[1], -1).reshape(rows, width)
        arg = arg.long()
        # d best / d theta at the winner, then through the ReLU (zero where it clipped).
        grad_theta = grad if feature_won is None else grad * feature_won
        grad_theta = grad_theta * (theta_won > 0)
        if need_unit:
            # d theta / d u_j = the winner's direction: sum over rows of grad * that direction.
            grad_unit = torch.stack(
                [(grad_theta * dirs[:, :, c].gather(1, arg)).sum(dim=0) for c in range(3)]
            )
        if need_dirs:
            per_neighbor = grad.new_zeros(batch * count, k, width)
            per_neighbor.scatter_(1, arg.unsqueeze(1), grad_theta.unsqueeze(1))
            grad_dirs = (per_neighbor @ support_unit.t()).view(batch, count, k, 3)
        if need_features and feature_shape is not None:
            winner_rows = flat_index.gather(1, arg)  # (rows, W): feature row of each winner
            grad_features = grad.new_zeros(feature_shape[0] * feature_shape[1], width)
            grad_features.scatter_add_(0, winner_rows, grad * theta_won)
            grad_features = grad_features.view(feature_shape)
        return grad_dirs, grad_unit, grad_features, None, None


def neighbor_max(
    directions: Tensor,
    support_unit: Tensor,
    support_features: Tensor | None = None,
    index: Tensor | None = None,
    support_num: int = 1,
) -> Tensor:
    """Maximum over neighbours of the 3D-GCN response, ``(B, N, W)``, or its sum over the
    supports, ``(B, N, W / support_num)``.

    Args:
        directions: ``(B, N, K, 3)`` unit directions from each vertex to its K neighbours.
        support_unit: ``(3, W)`` normalised support directions, one per output column.
        support_features: ``(B, V, W)`` support features of the V vertices the neighbours are
            drawn from (graph convolution), or None (surface convolution: the feature is 1).
        index: ``(B, N, K)`` long, the neighbours' rows of ``support_features`` (with it).
        support_num: S; with S > 1 (dividing W) the maxima of the support-major columns
            ``j = s * (W / S) + c`` are summed over s, as both convolutions do, without the
            ``(B, N, W)`` maxima ever being stored (native kernels) or their gradient expanded.

    Returns:
        ``max_k ReLU(d_k . u_j) * f[index_k, j]`` (or ``max_k ReLU(d_k . u_j)``), summed over
        the supports for S > 1: the values of the plain computation, with gradients for every
        floating input.
    """
    if (support_features is None) != (index is None):
        raise ValueError("neighbor_max needs both support_features and index, or neither")
    if support_num < 1 or support_unit.shape[1] % support_num:
        raise ValueError(
            f"neighbor_max: {support_num} supports do not divide {support_unit.shape[1]} columns"
        )
    device_type = directions.device.type
    if torch.is_autocast_enabled(device_type):
        # Under autocast (bf16 training) the maximum runs in fp32: the native kernels take
        # fp32, and the products feeding it were the only reduced-precision step.
        with torch.autocast(device_type, enabled=False):
            return _NeighborMax.apply(
                directions.float(),
                support_unit.float(),
                None if support_features is None else support_features.float(),
                index,
                support_num,
            )
    return _NeighborMax.apply(directions, support_unit, support_features, index, support_num)
