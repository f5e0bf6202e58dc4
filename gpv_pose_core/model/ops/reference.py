"""Torch reference implementations of the 3D-GCN distance and row operations.

Each function here is the one reference of its operation: the native kernels of
``gcn3d_kernels`` are tested against it and fall back to it, and the layers of ``gcn3d`` use it.
Distances keep the authors' operation order (it decides which distances come out exactly
equal), and ``smallest_k`` defines the neighbour selection. Pure torch; imports nothing else of
the package.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "cross_sq_dist",
    "flat_neighbor_index",
    "graph_conv_rows",
    "self_sq_dist",
    "smallest_k",
    "surface_conv_rows",
]


def self_sq_dist(points: Tensor) -> Tensor:
    """Squared distances ``(B, N, N)`` between all points, in the authors' operation order."""
    inner = torch.bmm(points, points.transpose(1, 2))
    sq_norm = torch.sum(points**2, dim=2)
    if torch.is_grad_enabled() and points.requires_grad:
        return inner * (-2) + sq_norm.unsqueeze(1) + sq_norm.unsqueeze(2)
    # Same operations in the same order, in place.
    return inner.mul_(-2).add_(sq_norm.unsqueeze(1)).add_(sq_norm.unsqueeze(2))


def cross_sq_dist(target: Tensor, source: Tensor) -> Tensor:
    """Squared distances ``(B, V1, V2)`` from ``target (B, V1, 3)`` to ``source (B, V2, 3)``,
    in the authors' operation order (``nearest_indices`` ranks these)."""
    inner = torch.bmm(target, source.transpose(1, 2))
    s_sq = torch.sum(source**2, dim=2)
    t_sq = torch.sum(target**2, dim=2)
    return s_sq.unsqueeze(1) + t_sq.unsqueeze(2) - 2 * inner


def smallest_k(dist: Tensor, k: int) -> Tensor:
    """Indices ``(..., k)`` of the ``k`` smallest entries along the last axis of ``dist``,
    nearest first; equal values in index order (the first ``k`` of a stable ascending sort),
    NaN after every number.

    This is the neighbour selection of the whole package. The authors rank with ``torch.topk``,
    which leaves the order of equal values unspecified (it differs between CPU and CUDA and
    between sizes); back-projected integer depth gives exactly equal distances on about a fifth
    of the rows (left and right pixel neighbours at the same depth). Where the ``k + 1``
    smallest are distinct numbers this is ``torch.topk``'s answer, and it is computed with it;
    the other rows are sorted.

    Args:
        dist: ``(..., W)`` distances (any unit), any float dtype and device.
        k: how many; ``k <= W``.
    """
    width = dist.shape[-1]
    if k >= width:
        return torch.sort(dist, dim=-1, stable=True)[1][..., :k]
    values, index = torch.topk(dist, k + 1, dim=-1, largest=False, sorted=True)
    ambiguous = (values[..., 1:] == values[..., :-1]).any(dim=-1) | values.isnan().any(dim=-1)
    if bool(ambiguous.any()):
        index[ambiguous] = torch.sort(dist[ambiguous], dim=-1, stable=True)[1][..., : k + 1]
    return index[..., :k]


# The reference formulation materialises (B, N, K, S * C) tensors (hundreds of MB for a batch
# of objects). These kernels flatten the batch into rows and walk over row chunks so that the
# neighbour x support x channel intermediate of one chunk stays in cache. They use
# max_j ReLU(x_j) == ReLU(max_j x_j) (exact in floating point) and compute the same products as
# the reference, so results agree to float rounding of the final sums.

_CHUNK_ELEMENTS = 1 << 18  # about 1 MiB of fp32 per chunk intermediate


def _chunk_rows(per_row: int, device: torch.device) -> int:
    """Rows per chunk: cache-sized on CPU; on accelerators (plenty of memory, launch-bound)
    up to 64x more."""
    budget = _CHUNK_ELEMENTS if device.type == "cpu" else _CHUNK_ELEMENTS * 64
    return max(1, budget // max(per_row, 1))


def flat_neighbor_index(index: Tensor) -> Tensor:
    """Turn per-cloud indices ``(B, V, K)`` (values in ``[0, V)``) into row indices
    ``(B * V, K)`` of the flattened ``(B * V, C)`` feature table (cloud b starts at row b * V).
    """
    batch, count, k = index.shape
    offsets = torch.arange(batch, device=index.device).view(batch, 1, 1) * count
    return (index + offsets).reshape(batch * count, k)


def surface_conv_rows(directions: Tensor, support_unit: Tensor, support_num: int) -> Tensor:
    """Surface convolution on flattened rows (same result as ``SurfaceConv``).

    Args:
        directions: ``(R, K, 3)`` unit neighbour directions per row (vertex).
        support_unit: ``(3, S * C)`` normalised support directions (support-major columns).
        support_num: S.

    Returns:
        ``(R, C)`` = sum over supports of max over neighbours of ReLU(d . s).
    """
    rows, k, _ = directions.shape
    width = support_unit.shape[1]
    out = directions.new_empty(rows, width)
    step = _chunk_rows(k * width, directions.device)
    for start in range(0, rows, step):
        theta = torch.matmul(directions[start : start + step], support_unit)
        torch.amax(theta, dim=1, out=out[start : start + step])
    out.clamp_(min=0)
    return out.view(rows, support_num, width // support_num).sum(dim=1)


def graph_conv_rows(
    directions: Tensor,
    row_index: Tensor,
    support_features: Tensor,
    support_unit: Tensor,
    support_num: int,
    support_bias: Tensor | None = None,
) -> Tensor:
    """Support part of ``GraphConv`` on flattened rows.

    Args:
        directions: ``(R, K, 3)`` unit neighbour directions per row.
        row_index: ``(R, K)`` long, rows of ``support_features`` that are each row's neighbours.
        support_features: ``(R', S * C)`` the support columns of ``X @ weights + bias``.
        support_unit: ``(3, S * C)`` normalised support directions.
        support_num: S.
        support_bias: optional ``(S * C,)`` added to every support row (the product's bias,
            when ``support_features`` is ``X @ W`` without it).

    Returns:
        ``(R, C)`` = sum over supports of max over neighbours of ReLU(d . s) * feature; add the
        centre part to get the graph convolution.
    """
    rows, k, _ = directions.shape
    width = support_unit.shape[1]
    out = directions.new_empty(rows, width)
    step = _chunk_rows(k * width, directions.device)
    for start in range(0, rows, step):
        stop = min(start + step, rows)
        theta = torch.matmul(directions[start:stop], support_unit).clamp_(min=0)
        gathered = support_features.index_select(0, row_index[start:stop].reshape(-1))
        if support_bias is not None:
            gathered += support_bias
        theta.mul_(gathered.view(stop - start, k, width))
        torch.amax(theta, dim=1, out=out[start:stop])
    return out.view(rows, support_num, width // support_num).sum(dim=1)
