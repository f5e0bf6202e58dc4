"""3D-GCN building blocks (Lin et al., CVPR 2020) as GPV-Pose uses them.

All tensors are batched: points ``(B, N, 3)`` (any length unit; the network feeds centred
metres), features ``(B, N, C)``, neighbour indices ``(B, N, K)`` long.

Conventions that change numbers and therefore follow the authors' release exactly:

- Neighbourhoods are the ``k`` nearest vertices by squared Euclidean distance computed as
  ``-2 * <p, q> + |q|^2 + |p|^2`` and ranked with ``torch.topk``; the ``k + 1`` nearest are
  taken and the first (normally the vertex itself) is dropped.
- Directions are normalised with ``F.normalize`` (eps 1e-12): neighbour directions over the last
  axis, the learned support directions over axis 0.
- Pooling takes the maximum over each vertex's 4 neighbours (self excluded), then keeps the
  vertices ``torch.randperm(N)[:int(N / 4)]`` drawn on the default CPU generator (one draw
  shared by the whole batch).
- Going back from pooled vertices to all points uses each point's single nearest pooled vertex.

The fused native row kernels (and their torch fallbacks' dispatch) live in ``gcn3d_kernels``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gpv_pose_core.gcn3d_grad import neighbor_max

__all__ = [
    "neighbor_indices",
    "nearest_indices",
    "gather_rows",
    "neighbor_directions",
    "pool_sample_indices",
    "SurfaceConv",
    "GraphConv",
    "GraphPool",
]


def _pairwise_sq_dist_self(points: Tensor) -> Tensor:
    """Squared distances ``(B, N, N)`` between all points, in the authors' operation order."""
    inner = torch.bmm(points, points.transpose(1, 2))
    sq_norm = torch.sum(points**2, dim=2)
    if torch.is_grad_enabled() and points.requires_grad:
        return inner * (-2) + sq_norm.unsqueeze(1) + sq_norm.unsqueeze(2)
    # Same operations in the same order, in place.
    return inner.mul_(-2).add_(sq_norm.unsqueeze(1)).add_(sq_norm.unsqueeze(2))


def neighbor_indices(points: Tensor, k: int) -> Tensor:
    """Indices ``(B, N, k)`` of each vertex's ``k`` nearest other vertices.

    Args:
        points: ``(B, N, 3)`` vertex coordinates.
        k: neighbour count; ``k + 1 <= N``.

    Returns:
        ``(B, N, k)`` long, nearest first; the nearest of the ``k + 1`` (the vertex itself) is
        dropped.
    """
    dist = _pairwise_sq_dist_self(points)
    return torch.topk(dist, k=k + 1, dim=-1, largest=False)[1][:, :, 1:]


def nearest_indices(target: Tensor, source: Tensor) -> Tensor:
    """Index ``(B, V1)`` of the nearest ``source`` vertex for every ``target`` vertex.

    Args:
        target: ``(B, V1, 3)``.
        source: ``(B, V2, 3)``.
    """
    return torch.topk(cross_sq_dist(target, source), k=1, dim=-1, largest=False)[1][:, :, 0]


def cross_sq_dist(target: Tensor, source: Tensor) -> Tensor:
    """Squared distances ``(B, V1, V2)`` from ``target (B, V1, 3)`` to ``source (B, V2, 3)``,
    in the authors' operation order (``nearest_indices`` ranks these)."""
    inner = torch.bmm(target, source.transpose(1, 2))
    s_sq = torch.sum(source**2, dim=2)
    t_sq = torch.sum(target**2, dim=2)
    return s_sq.unsqueeze(1) + t_sq.unsqueeze(2) - 2 * inner


def gather_rows(tensor: Tensor, index: Tensor) -> Tensor:
    """Batched row gather: ``out[b, i, ..., :] = tensor[b, index[b, i, ...], :]``.

    Args:
        tensor: ``(B, V, C)``.
        index: ``(B, *S)`` long with values in ``[0, V)``.

    Returns:
        ``(B, *S, C)``.
    """
    batch = tensor.shape[0]
    flat = index.reshape(batch, -1)
    rows = torch.gather(
        tensor, 1, flat.unsqueeze(-1).expand(batch, flat.shape[1], tensor.shape[2])
    )
    return rows.reshape(*index.shape, tensor.shape[2])


def neighbor_directions(points: Tensor, index: Tensor) -> Tensor:
    """Unit directions ``(B, N, K, 3)`` from each vertex to its neighbours ``index (B, N, K)``."""
    neighbors = gather_rows(points, index)
    return F.normalize(neighbors - points.unsqueeze(2), dim=-1)


def pool_sample_indices(vertex_count: int, device: torch.device | str = "cpu") -> Tensor:
    """The pooled vertex subset ``(int(vertex_count / 4),)``, drawn on the default CPU generator.

    This is the one random draw of a pooling layer; the network makes two (pool_1, then pool_2).
    """
    keep = int(vertex_count / GraphPool.pooling_rate)
    return torch.randperm(vertex_count)[:keep].to(device)


class SurfaceConv(nn.Module):
    """3D-GCN surface convolution: a geometry-only feature ``(B, N, kernel_num)``.

    For every kernel and support direction s, ``ReLU(d_n . s)`` is maximised over the
    neighbour directions d_n and summed over the supports.

    Parameter: ``directions`` ``(3, support_num * kernel_num)`` (support-major columns).
    """

    def __init__(self, kernel_num: int, support_num: int) -> None:
        super().__init__()
        self.kernel_num = kernel_num
        self.support_num = support_num
        self.directions = nn.Parameter(torch.empty(3, support_num * kernel_num))
        bound = 1.0 / math.sqrt(support_num * kernel_num)
        nn.init.uniform_(self.directions, -bound, bound)

    def forward(self, index: Tensor, points: Tensor) -> Tensor:
        """Args: index ``(B, N, K)``, points ``(B, N, 3)``. Returns ``(B, N, kernel_num)``."""
        batch, count, _ = index.shape
        dirs = neighbor_directions(points, index)
        support = F.normalize(self.directions, dim=0)
        best = neighbor_max(dirs, support)  # (B, N, S * kernel_num)
        return best.view(batch, count, self.support_num, self.kernel_num).sum(dim=2)


class GraphConv(nn.Module):
    """3D-GCN graph convolution ``(B, N, in_channel) -> (B, N, out_channel)``.

    ``Y = X @ weights + bias`` splits into a centre part (first ``out_channel`` columns) and a
    support part (``support_num * out_channel``). Each neighbour's support part is multiplied by
    ``ReLU(d_n . s)``, maximised over neighbours, summed over supports and added to the centre.

    Parameters: ``weights`` ``(in_channel, (support_num + 1) * out_channel)``, ``bias``
    ``((support_num + 1) * out_channel,)``, ``directions`` ``(3, support_num * out_channel)``.
    """

    def __init__(self, in_channel: int, out_channel: int, support_num: int) -> None:
        super().__init__()
        self.in_channel = in_channel
        self.out_channel = out_channel
        self.support_num = support_num
        self.weights = nn.Parameter(torch.empty(in_channel, (support_num + 1) * out_channel))
        self.bias = nn.Parameter(torch.empty((support_num + 1) * out_channel))
        self.directions = nn.Parameter(torch.empty(3, support_num * out_channel))
        bound = 1.0 / math.sqrt(out_channel * (support_num + 1))
        nn.init.uniform_(self.weights, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)
        nn.init.uniform_(self.directions, -bound, bound)

    def forward(self, index: Tensor, points: Tensor, features: Tensor) -> Tensor:
        """Args: index ``(B, N, K)``, points ``(B, N, 3)``, features ``(B, N, in_channel)``.

        Returns ``(B, N, out_channel)``.
        """
        batch, count, _ = index.shape
        dirs = neighbor_directions(points, index)
        support = F.normalize(self.directions, dim=0)
        out = features @ self.weights + self.bias
        centre = out[:, :, : self.out_channel]
        best = neighbor_max(dirs, support, out[:, :, self.out_channel :], index)
        return centre + best.view(batch, count, self.support_num, self.out_channel).sum(dim=2)


class GraphPool(nn.Module):
    """3D-GCN max pooling: max over 4 neighbours, then keep a random quarter of the vertices."""

    pooling_rate = 4
    neighbor_num = 4

    def forward(self, points: Tensor, features: Tensor) -> tuple[Tensor, Tensor]:
        """Args: points ``(B, N, 3)``, features ``(B, N, C)``.

        Returns pooled points ``(B, N // 4, 3)`` and features ``(B, N // 4, C)``; draws one
        ``torch.randperm(N)``.
        """
        index = neighbor_indices(points, self.neighbor_num)
        pooled = gather_rows(features, index).max(dim=2)[0]
        keep = pool_sample_indices(points.shape[1], points.device)
        return points[:, keep, :], pooled[:, keep, :]


# --------------------------------------------------------------------------------------------
# Inference kernels: the same operations restructured for speed (no autograd needed).
#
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
