"""3D-GCN building blocks (Lin et al., CVPR 2020) as GPV-Pose uses them.

All tensors are batched: points ``(B, N, 3)`` (any length unit; the network feeds centred
metres), features ``(B, N, C)``, neighbour indices ``(B, N, K)`` long.

Conventions that change numbers and therefore follow the authors' release exactly:

- Neighbourhoods are the ``k`` nearest vertices by squared Euclidean distance computed as
  ``-2 * <p, q> + |q|^2 + |p|^2``; the ``k + 1`` nearest are taken and the first (normally the
  vertex itself) is dropped. The authors rank with ``torch.topk``; we rank with
  ``reference.smallest_k``, which is ``torch.topk``'s answer wherever the distances differ and
  orders equal distances by vertex index (``torch.topk`` leaves that order unspecified).
- Directions are normalised with ``F.normalize`` (eps 1e-12): neighbour directions over the last
  axis, the learned support directions over axis 0.
- Pooling takes the maximum over each vertex's 4 neighbours (self excluded), then keeps the
  vertices ``torch.randperm(N)[:int(N / 4)]`` drawn on the default CPU generator (one draw
  shared by the whole batch).
- Going back from pooled vertices to all points uses each point's single nearest pooled vertex.

The torch reference of each row operation and distance is in ``reference``; the fused native
row kernels, and the dispatch between them and the reference, in ``gcn3d_kernels``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gpv_pose_core.model.ops import gcn3d_kernels
from gpv_pose_core.model.ops.neighbor_max import neighbor_max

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


def neighbor_indices(points: Tensor, k: int) -> Tensor:
    """Indices ``(B, N, k)`` of each vertex's ``k`` nearest other vertices.

    Args:
        points: ``(B, N, 3)`` vertex coordinates.
        k: neighbour count; ``k + 1 <= N``.

    Returns:
        ``(B, N, k)`` long, nearest first; the nearest of the ``k + 1`` (the vertex itself) is
        dropped. The selection is ``reference.smallest_k``'s over ``reference.self_sq_dist``'s
        table (equal distances by vertex index; ``gcn3d_kernels.knn``: on fp32 CPU tensors
        natively, without the table, with the same answer).
    """
    return gcn3d_kernels.knn(points, points, k + 1, same=True)[:, :, 1:]


def nearest_indices(target: Tensor, source: Tensor) -> Tensor:
    """Index ``(B, V1)`` of the nearest ``source`` vertex for every ``target`` vertex.

    Args:
        target: ``(B, V1, 3)``.
        source: ``(B, V2, 3)``.

    The selection is ``reference.smallest_k``'s over ``reference.cross_sq_dist``'s table (see
    ``neighbor_indices``).
    """
    return gcn3d_kernels.knn(target, source, 1, same=False)[:, :, 0]


def gather_rows(tensor: Tensor, index: Tensor) -> Tensor:
    """Batched row gather: ``out[b, i, ..., :] = tensor[b, index[b, i, ...], :]``.

    Args:
        tensor: ``(B, V, C)``.
        index: ``(B, *S)`` long with values in ``[0, V)``.

    Returns:
        ``(B, *S, C)``.
    """
    batch, vertices, channels = tensor.shape
    if channels < 16:  # narrow rows (points): the element-wise gather is faster
        flat = index.reshape(batch, -1)
        rows = torch.gather(tensor, 1, flat.unsqueeze(-1).expand(batch, flat.shape[1], channels))
        return rows.reshape(*index.shape, channels)
    # Wide rows: index_select on (B * V, C) (backward: index_add_ of whole rows), the same
    # values 2-4x faster forward + backward than the element-wise gather at (16, 1028, 1024).
    offsets = torch.arange(batch, device=index.device).view(batch, 1) * vertices
    flat = (index.reshape(batch, -1) + offsets).reshape(-1)
    rows = tensor.reshape(batch * vertices, channels).index_select(0, flat)
    return rows.reshape(*index.shape, channels)


def neighbor_directions(points: Tensor, index: Tensor) -> Tensor:
    """Unit directions ``(B, N, K, 3)`` from each vertex to its neighbours ``index (B, N, K)``."""
    neighbors = gather_rows(points, index)
    return F.normalize(neighbors - points.unsqueeze(2), dim=-1)


def pool_sample_indices(
    vertex_count: int, device: torch.device | str = "cpu",
    generator: torch.Generator | None = None,
) -> Tensor:
    """The pooled vertex subset ``(int(vertex_count / 4),)``, drawn on ``generator`` (a CPU
    generator; default: torch's default CPU generator).

    This is the one random draw of a pooling layer; the network makes two (pool_1, then pool_2).
    """
    keep = int(vertex_count / GraphPool.pooling_rate)
    return torch.randperm(vertex_count, generator=generator)[:keep].to(device)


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
        dirs = neighbor_directions(points, index)
        support = F.normalize(self.directions, dim=0)
        return neighbor_max(dirs, support, support_num=self.support_num)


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
        # The centre and support parts as two products with the bias fused: the same sums as
        # slicing ``X @ W + b``, but the backward writes each part's gradient once instead of
        # two zero-filled full-width tensors added up (4 passes over (B, N, (S + 1) * C) fewer).
        rows = features.reshape(batch * count, -1)
        c = self.out_channel
        centre = torch.addmm(self.bias[:c], rows, self.weights[:, :c]).view(batch, count, c)
        parts = torch.addmm(self.bias[c:], rows, self.weights[:, c:]).view(batch, count, -1)
        return centre + neighbor_max(dirs, support, parts, index, support_num=self.support_num)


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
        keep = pool_sample_indices(points.shape[1], points.device)
        # Only the kept quarter's maxima are used: gather and reduce just those rows (the
        # same values and winners as pooling every vertex and then keeping, 4x less work).
        pooled = gather_rows(features, index[:, keep]).max(dim=2)[0]
        return points[:, keep, :], pooled


# --------------------------------------------------------------------------------------------
# Inference kernels: the same operations restructured for speed (no autograd needed).
#
