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
"""

from __future__ import annotations

import ctypes
import hashlib
import math
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gpv_pose_core.hardware import cpu_flags, cpu_model_name

__all__ = [
    "neighbor_indices",
    "nearest_indices",
    "gather_rows",
    "neighbor_directions",
    "pool_sample_indices",
    "SurfaceConv",
    "GraphConv",
    "GraphPool",
    "surface_rows",
    "graph_rows",
    "gather_add_relu",
    "gather_add_relu_f32",
    "native_kernels",
    "native_kernels_status",
    "knn",
    "max_candidate_pairs",
    "pair_dots",
    "smallest_k",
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
        batch, count, k = index.shape
        dirs = neighbor_directions(points, index)
        support = F.normalize(self.directions, dim=0)
        theta = F.relu(dirs @ support)
        theta = theta.reshape(batch, count, k, self.support_num, self.kernel_num)
        return theta.max(dim=2)[0].sum(dim=2)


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
        batch, count, k = index.shape
        dirs = neighbor_directions(points, index)
        support = F.normalize(self.directions, dim=0)
        theta = F.relu(dirs @ support)
        out = features @ self.weights + self.bias
        centre = out[:, :, : self.out_channel]
        support_feat = gather_rows(out[:, :, self.out_channel :], index)
        act = (theta * support_feat).reshape(batch, count, k, self.support_num, self.out_channel)
        return centre + act.max(dim=2)[0].sum(dim=2)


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
) -> Tensor:
    """Support part of ``GraphConv`` on flattened rows.

    Args:
        directions: ``(R, K, 3)`` unit neighbour directions per row.
        row_index: ``(R, K)`` long, rows of ``support_features`` that are each row's neighbours.
        support_features: ``(R', S * C)`` the support columns of ``X @ weights + bias``.
        support_unit: ``(3, S * C)`` normalised support directions.
        support_num: S.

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
        theta.mul_(gathered.view(stop - start, k, width))
        torch.amax(theta, dim=1, out=out[start:stop])
    return out.view(rows, support_num, width // support_num).sum(dim=1)


# --------------------------------------------------------------------------------------------
# Optional native kernels: the two row kernels above as one fused C loop each, compiled at
# first use with the system C compiler (``cc``/``gcc``, -O3 -march=native, OpenMP) and loaded
# with ctypes. Per row they keep the (S * C) accumulator in L1 and never write the
# neighbour x support x channel products to memory. Used for contiguous fp32 CPU tensors when
# available; anything else (no compiler, other dtype or device, GPV_POSE_NATIVE_KERNELS=0) uses
# the torch implementations above. Results equal those to float rounding (the 3-term dot
# product may be contracted to FMAs).

_NATIVE_SOURCE = r"""
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#ifdef __AVX512F__
#include <immintrin.h>
#endif

static inline float bf16_to_f32(uint16_t h) {
    uint32_t u = (uint32_t)h << 16;
    float f;
    memcpy(&f, &u, 4);
    return f;
}

static inline uint16_t f32_to_bf16(float f) {  /* round to nearest even; finite input */
    uint32_t u;
    memcpy(&u, &f, 4);
    u += 0x7FFFu + ((u >> 16) & 1u);
    return (uint16_t)(u >> 16);
}

/* out[r] = ReLU(a0[r] + a1[i1[r]] + a2[i2[r]]), rows of `width` values (fp32). */
void gpv_gather_add_relu_f32(const float *a0, const float *a1, const int64_t *i1,
                             const float *a2, const int64_t *i2, float *out, int64_t rows,
                             int64_t width, int threads) {
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t r = 0; r < rows; ++r) {
        const float *x = a0 + r * width, *y = a1 + i1[r] * width, *z = a2 + i2[r] * width;
        float *o = out + r * width;
        #pragma omp simd
        for (int64_t w = 0; w < width; ++w) {
            float v = x[w] + y[w] + z[w];
            o[w] = v > 0.0f ? v : 0.0f;
        }
    }
}

#if defined(__AVX512F__) && defined(__AVX512BF16__)
#include <immintrin.h>
#define GPV_HAVE_AVX512BF16 1
static inline __m512 load_bf16x16(const uint16_t *p) {
    __m256i h = _mm256_loadu_si256((const __m256i *)p);
    return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(h), 16));
}
#endif

/* The same with bf16 a0, a1 and out and fp32 a2 (summed in fp32 in the same order, result
   rounded to nearest even bf16). Where the compiler targets AVX512-BF16, 16 columns at a time
   with the hardware rounding instruction (the same rounding as f32_to_bf16 for finite
   values). */
void gpv_gather_add_relu_bf16(const uint16_t *a0, const uint16_t *a1, const int64_t *i1,
                              const float *a2, const int64_t *i2, uint16_t *out,
                              int64_t rows, int64_t width, int threads) {
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t r = 0; r < rows; ++r) {
        const uint16_t *x = a0 + r * width, *y = a1 + i1[r] * width;
        const float *z = a2 + i2[r] * width;
        uint16_t *o = out + r * width;
        int64_t start = 0;
#ifdef GPV_HAVE_AVX512BF16
        const __m512 zero = _mm512_setzero_ps();
        for (; start + 16 <= width; start += 16) {
            __m512 v = _mm512_add_ps(load_bf16x16(x + start), load_bf16x16(y + start));
            v = _mm512_max_ps(_mm512_add_ps(v, _mm512_loadu_ps(z + start)), zero);
            __m256bh packed = _mm512_cvtneps_pbh(v);
            _mm256_storeu_si256((__m256i *)(o + start), (__m256i)packed);
        }
#endif
        for (int64_t w = start; w < width; ++w) {
            float v = bf16_to_f32(x[w]) + bf16_to_f32(y[w]) + z[w];
            o[w] = f32_to_bf16(v > 0.0f ? v : 0.0f);
        }
    }
}

/* out[r] = ReLU(a0[r] + a1[i1[r]] + a2[i2[r]]) from bf16 a0, a1 and fp32 a2 rows with row
   strides ld0, ld1, ld2 (column slices), summed in fp32 left to right and kept in fp32. */
void gpv_gather_add_relu_bf16_f32(const uint16_t *a0, int64_t ld0, const uint16_t *a1,
                                  int64_t ld1, const int64_t *i1, const float *a2,
                                  int64_t ld2, const int64_t *i2, float *out, int64_t rows,
                                  int64_t width, int threads) {
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t r = 0; r < rows; ++r) {
        const uint16_t *x = a0 + r * ld0, *y = a1 + i1[r] * ld1;
        const float *z = a2 + i2[r] * ld2;
        float *o = out + r * width;
        #pragma omp simd
        for (int64_t w = 0; w < width; ++w) {
            float v = bf16_to_f32(x[w]) + bf16_to_f32(y[w]) + z[w];
            o[w] = v > 0.0f ? v : 0.0f;
        }
    }
}

static inline void finish_row(const float *acc, float *out, int64_t c_num, int64_t s_num,
                              int relu) {
    for (int64_t c = 0; c < c_num; ++c) {
        float total = 0.0f;
        for (int64_t s = 0; s < s_num; ++s) {
            float v = acc[s * c_num + c];
            if (relu && v < 0.0f) v = 0.0f;
            total += v;
        }
        out[c] = total;
    }
}

/* Columns are processed in blocks of GPV_WB so that a block's running maxima stay in vector
   registers across all k neighbours (one load of the gathered row per vector and neighbour). */
#define GPV_WB 64

static inline void surface_block(const float *d, int64_t k, const float *u0, const float *u1,
                                 const float *u2, float *acc) {
    float a[GPV_WB];
    for (int w = 0; w < GPV_WB; ++w) a[w] = -INFINITY;
    for (int64_t j = 0; j < k; ++j) {
        const float d0 = d[3 * j], d1 = d[3 * j + 1], d2 = d[3 * j + 2];
        #pragma omp simd
        for (int w = 0; w < GPV_WB; ++w) {
            float t = d0 * u0[w] + d1 * u1[w] + d2 * u2[w];
            a[w] = t > a[w] ? t : a[w];
        }
    }
    for (int w = 0; w < GPV_WB; ++w) acc[w] = a[w];
}

void gpv_surface_rows(const float *dirs, const float *units, float *out, int64_t rows,
                      int64_t k, int64_t width, int64_t s_num, int threads) {
    const float *u0 = units, *u1 = units + width, *u2 = units + 2 * width;
    const int64_t c_num = width / s_num;
    const int64_t blocked = width - width % GPV_WB;
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t r = 0; r < rows; ++r) {
        float acc[width];
        const float *d = dirs + r * k * 3;
        for (int64_t w0 = 0; w0 < blocked; w0 += GPV_WB)
            surface_block(d, k, u0 + w0, u1 + w0, u2 + w0, acc + w0);
        for (int64_t w = blocked; w < width; ++w) acc[w] = -INFINITY;
        for (int64_t j = 0; j < k; ++j) {
            const float d0 = d[3 * j], d1 = d[3 * j + 1], d2 = d[3 * j + 2];
            for (int64_t w = blocked; w < width; ++w) {
                float t = d0 * u0[w] + d1 * u1[w] + d2 * u2[w];
                acc[w] = t > acc[w] ? t : acc[w];
            }
        }
        finish_row(acc, out + r * c_num, c_num, s_num, 1);
    }
}

static inline void graph_block(const float *d, const int64_t *ix, int64_t k,
                               const float *support, int64_t ld_support, const float *u0,
                               const float *u1, const float *u2, float *acc) {
    float a[GPV_WB];
    for (int w = 0; w < GPV_WB; ++w) a[w] = -INFINITY;
    for (int64_t j = 0; j < k; ++j) {
        const float d0 = d[3 * j], d1 = d[3 * j + 1], d2 = d[3 * j + 2];
        const float *row = support + ix[j] * ld_support;
        #pragma omp simd
        for (int w = 0; w < GPV_WB; ++w) {
            float t = d0 * u0[w] + d1 * u1[w] + d2 * u2[w];
            t = t > 0.0f ? t : 0.0f;
            float p = t * row[w];
            a[w] = p > a[w] ? p : a[w];
        }
    }
    for (int w = 0; w < GPV_WB; ++w) acc[w] = a[w];
}

void gpv_graph_rows(const float *dirs, const int64_t *index, const float *support,
                    int64_t ld_support, const float *units, float *out, int64_t rows,
                    int64_t k, int64_t width, int64_t s_num, int threads) {
    const float *u0 = units, *u1 = units + width, *u2 = units + 2 * width;
    const int64_t c_num = width / s_num;
    const int64_t blocked = width - width % GPV_WB;
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t r = 0; r < rows; ++r) {
        float acc[width];
        const float *d = dirs + r * k * 3;
        const int64_t *ix = index + r * k;
        for (int64_t w0 = 0; w0 < blocked; w0 += GPV_WB)
            graph_block(d, ix, k, support + w0, ld_support, u0 + w0, u1 + w0, u2 + w0,
                        acc + w0);
        for (int64_t w = blocked; w < width; ++w) acc[w] = -INFINITY;
        for (int64_t j = 0; j < k; ++j) {
            const float d0 = d[3 * j], d1 = d[3 * j + 1], d2 = d[3 * j + 2];
            const float *row = support + ix[j] * ld_support;
            for (int64_t w = blocked; w < width; ++w) {
                float t = d0 * u0[w] + d1 * u1[w] + d2 * u2[w];
                t = t > 0.0f ? t : 0.0f;
                float p = t * row[w];
                acc[w] = p > acc[w] ? p : acc[w];
            }
        }
        finish_row(acc, out + r * c_num, c_num, s_num, 0);
    }
}

/* gpv_graph_rows with bf16 support features (widened exactly, products and maxima in fp32):
   AVX-512 only (16 columns per vector, GPV_WB columns per block); elsewhere the caller
   widens to fp32 and uses gpv_graph_rows. Returns 0 when not built with AVX-512. */
int gpv_graph_rows_bf16(const float *dirs, const int64_t *index, const uint16_t *support,
                        int64_t ld_support, const float *units, float *out, int64_t rows,
                        int64_t k, int64_t width, int64_t s_num, int threads) {
#ifdef __AVX512F__
    if (width % GPV_WB != 0) return 0;
    const float *u0 = units, *u1 = units + width, *u2 = units + 2 * width;
    const int64_t c_num = width / s_num;
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t r = 0; r < rows; ++r) {
        float acc[width];
        const float *d = dirs + r * k * 3;
        const int64_t *ix = index + r * k;
        for (int64_t w0 = 0; w0 < width; w0 += GPV_WB) {
            __m512 a0 = _mm512_set1_ps(-INFINITY), a1 = a0, a2 = a0, a3 = a0;
            const __m512 zero = _mm512_setzero_ps();
            for (int64_t j = 0; j < k; ++j) {
                const __m512 d0 = _mm512_set1_ps(d[3 * j]), d1 = _mm512_set1_ps(d[3 * j + 1]);
                const __m512 d2 = _mm512_set1_ps(d[3 * j + 2]);
                const uint16_t *row = support + ix[j] * ld_support + w0;
#define GPV_BF16_STEP(ACC, OFF)                                                              \
                {                                                                            \
                    __m512 t = _mm512_mul_ps(d0, _mm512_loadu_ps(u0 + w0 + OFF));            \
                    t = _mm512_fmadd_ps(d1, _mm512_loadu_ps(u1 + w0 + OFF), t);              \
                    t = _mm512_fmadd_ps(d2, _mm512_loadu_ps(u2 + w0 + OFF), t);              \
                    t = _mm512_max_ps(t, zero);                                              \
                    __m256i h = _mm256_loadu_si256((const __m256i *)(row + OFF));            \
                    __m512 f = _mm512_castsi512_ps(                                          \
                        _mm512_slli_epi32(_mm512_cvtepu16_epi32(h), 16));                    \
                    ACC = _mm512_max_ps(ACC, _mm512_mul_ps(t, f));                           \
                }
                GPV_BF16_STEP(a0, 0)
                GPV_BF16_STEP(a1, 16)
                GPV_BF16_STEP(a2, 32)
                GPV_BF16_STEP(a3, 48)
#undef GPV_BF16_STEP
            }
            _mm512_storeu_ps(acc + w0, a0);
            _mm512_storeu_ps(acc + w0 + 16, a1);
            _mm512_storeu_ps(acc + w0 + 32, a2);
            _mm512_storeu_ps(acc + w0 + 48, a3);
        }
        finish_row(acc, out + r * c_num, c_num, s_num, 0);
    }
    return 1;
#else
    (void)dirs; (void)index; (void)support; (void)ld_support; (void)units; (void)out;
    (void)rows; (void)k; (void)width; (void)s_num; (void)threads;
    return 0;
#endif
}

/* Candidates of a max over points: second holds batch clouds of count rows of width bf16
   values; per cloud and column the maximum m (in fp32); the (row, column) pairs whose value
   is >= m - |m| * rel (in fp32) go, in row-major order, to pair_row / pair_col while fewer
   than capacity. Returns how many pairs there are (the caller retries with more room when
   that exceeds capacity), or -1 when out of memory. */
int64_t gpv_max_candidate_pairs(const uint16_t *second, int64_t batch, int64_t count,
                                int64_t width, float rel, int64_t *pair_row,
                                int64_t *pair_col, int64_t capacity, int threads) {
    float *lim = (float *)malloc((size_t)(batch * width) * sizeof(float));
    if (lim == NULL) return -1;
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t b = 0; b < batch; ++b) {
        const uint16_t *x = second + b * count * width;
        float *best = lim + b * width;
        for (int64_t c = 0; c < width; ++c) best[c] = -INFINITY;
        for (int64_t r = 0; r < count; ++r) {
            #pragma omp simd
            for (int64_t c = 0; c < width; ++c) {
                const float v = bf16_to_f32(x[r * width + c]);
                best[c] = v > best[c] ? v : best[c];
            }
        }
        for (int64_t c = 0; c < width; ++c) best[c] = best[c] - fabsf(best[c]) * rel;
    }
    int64_t total = 0;
    for (int64_t r = 0; r < batch * count; ++r) {
        const uint16_t *x = second + r * width;
        const float *l = lim + (r / count) * width;
        for (int64_t c = 0; c < width; ++c) {
            if (bf16_to_f32(x[c]) >= l[c]) {
                if (total < capacity) { pair_row[total] = r; pair_col[total] = c; }
                ++total;
            }
        }
    }
    free(lim);
    return total;
}

/* out[p] = dot(a[ia[p]], b[ib[p]]) over width fp32 values (row strides lda, ldb). */
void gpv_pair_dots(const float *a, int64_t lda, const int64_t *ia, const float *b,
                   int64_t ldb, const int64_t *ib, int64_t pairs, int64_t width, float *out,
                   int threads) {
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t p = 0; p < pairs; ++p) {
        const float *x = a + ia[p] * lda, *y = b + ib[p] * ldb;
        float total = 0.0f;
        #pragma omp simd reduction(+:total)
        for (int64_t w = 0; w < width; ++w) total += x[w] * y[w];
        out[p] = total;
    }
}

/* The k smallest entries of selected rows of a distance table, nearest first.
   dist: rows of n floats (row stride ld); sel[r] = row of dist to scan; out[r * k ...] gets
   the column indices. Blocks of 16 columns are first compared with the current k-th value at
   once; most blocks need no insertion. Only values strictly below the current k-th enter, so
   NaN and +inf never do.
   Rows whose answer could depend on how equal distances are ordered (another entry equal to
   the k-th, or the two nearest equal: callers drop the first) and rows that could not be
   filled get out[r * k + k - 1] = -1: the caller answers those rows with torch.topk, so the
   selection is always the one torch.topk makes. */
static inline void insert_sorted(float *best, int64_t *idx, int64_t k, float v, int64_t c) {
    int64_t p = k - 1;
    while (p > 0 && best[p - 1] > v) {
        best[p] = best[p - 1];
        idx[p] = idx[p - 1];
        --p;
    }
    best[p] = v;
    idx[p] = c;
}

/* The k smallest of row[0 .. n) into idx (nearest first); returns 0 where the answer could
   depend on how equal distances are ordered, or the row could not be filled (see above). */
#define GPV_LANES 32

static inline int select_k(const float *row, int64_t n, int64_t k, int64_t *idx) {
    float best[k];
    for (int64_t i = 0; i < k; ++i) { best[i] = INFINITY; idx[i] = -1; }
    /* Bound: the k-th smallest of the GPV_LANES column minima of the row read as
       (n / GPV_LANES, GPV_LANES) (distinct entries, so at least k entries are <= it and
       every one of the k smallest is too). Entries above the bound are skipped; the rest
       are visited in column order exactly as without the bound, so the selection is the
       same, with few scalar steps. */
    float bound = INFINITY;
    if (k <= GPV_LANES && n >= 4 * GPV_LANES) {
        float lane[GPV_LANES];
        for (int w = 0; w < GPV_LANES; ++w) lane[w] = row[w];
        for (int64_t c = GPV_LANES; c + GPV_LANES <= n; c += GPV_LANES) {
            #pragma omp simd
            for (int w = 0; w < GPV_LANES; ++w)
                lane[w] = row[c + w] < lane[w] ? row[c + w] : lane[w];
        }
        float mins[k];
        for (int64_t i = 0; i < k; ++i) mins[i] = INFINITY;
        for (int w = 0; w < GPV_LANES; ++w) {
            const float m = lane[w];
            if (m < mins[k - 1]) {
                int64_t q = k - 1;
                while (q > 0 && mins[q - 1] > m) { mins[q] = mins[q - 1]; --q; }
                mins[q] = m;
            }
        }
        if (mins[k - 1] == mins[k - 1]) bound = mins[k - 1];  /* NaN: no bound */
    }
    float worst = INFINITY;
    int64_t c0 = 0;
#ifdef __AVX512F__
    const __m512 vbound = _mm512_set1_ps(bound);
    for (; c0 + 16 <= n; c0 += 16) {
        const __m512 v = _mm512_loadu_ps(row + c0);
        unsigned m = _mm512_cmp_ps_mask(v, vbound, _CMP_LE_OQ) &
                     _mm512_cmp_ps_mask(v, _mm512_set1_ps(worst), _CMP_LT_OQ);
        while (m) {
            const int w = __builtin_ctz(m);
            m &= m - 1;
            const float x = row[c0 + w];
            if (x < worst) {
                insert_sorted(best, idx, k, x, c0 + w);
                worst = best[k - 1];
            }
        }
    }
#else
    for (; c0 + 16 <= n; c0 += 16) {
        int any = 0;
        #pragma omp simd reduction(|:any)
        for (int w = 0; w < 16; ++w) any |= (row[c0 + w] < worst) & (row[c0 + w] <= bound);
        if (!any) continue;
        for (int w = 0; w < 16; ++w) {
            const float v = row[c0 + w];
            if (v < worst) {
                insert_sorted(best, idx, k, v, c0 + w);
                worst = best[k - 1];
            }
        }
    }
#endif
    for (; c0 < n; ++c0) {
        const float v = row[c0];
        if (v < worst) {
            insert_sorted(best, idx, k, v, c0);
            worst = best[k - 1];
        }
    }
    int64_t within = 0;
    #pragma omp simd reduction(+:within)
    for (int64_t c = 0; c < n; ++c) within += row[c] <= worst;
    return !(within != k || (k > 1 && best[0] == best[1]));
}

void gpv_smallest_k(const float *dist, int64_t ld, const int64_t *sel, int64_t rows,
                    int64_t n, int64_t k, int64_t *out, int threads) {
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t r = 0; r < rows; ++r) {
        int64_t *idx = out + r * k;
        if (!select_k(dist + sel[r] * ld, n, k, idx)) idx[k - 1] = -1;
    }
}

/* Squared distances from target row `flat` (flat index b * n_target + i into target
   (B * n_target, 3)) to the n_source points of cloud b (source_soa: per cloud 3 rows x, y, z
   of n_source values), in the reference's arithmetic: inner = fma(t2, s2, fma(t1, s1,
   t0 * s0)) (the order torch.bmm takes for 3-term products; the caller checks it once with
   gpv_dist_rows); self_mode: (-2 * inner + s_sq[j]) + t_sq[i], else (s_sq[j] + t_sq[i]) -
   2 * inner. Doubling is exact, so contraction to an FMA cannot change either sum. */
static inline void dist_row(const float *target, const float *t_sq, int64_t flat,
                            int64_t n_target, const float *source_soa, const float *s_sq,
                            int64_t n_source, int self_mode, float *row) {
    const int64_t b = flat / n_target;
    const float t0 = target[3 * flat], t1 = target[3 * flat + 1], t2 = target[3 * flat + 2];
    const float tq = t_sq[flat];
    const float *sx = source_soa + b * 3 * n_source, *sy = sx + n_source, *sz = sy + n_source;
    const float *sq = s_sq + b * n_source;
    if (self_mode) {
        #pragma omp simd
        for (int64_t j = 0; j < n_source; ++j) {
            const float inner = fmaf(t2, sz[j], fmaf(t1, sy[j], t0 * sx[j]));
            row[j] = (-2.0f * inner + sq[j]) + tq;
        }
    } else {
        #pragma omp simd
        for (int64_t j = 0; j < n_source; ++j) {
            const float inner = fmaf(t2, sz[j], fmaf(t1, sy[j], t0 * sx[j]));
            row[j] = (sq[j] + tq) - 2.0f * inner;
        }
    }
}

/* The distance rows of sel into out (rows x n_source): lets the caller check once that they
   equal the torch tables bit for bit before trusting gpv_knn. */
void gpv_dist_rows(const float *target, const float *t_sq, const int64_t *sel, int64_t rows,
                   int64_t n_target, const float *source_soa, const float *s_sq,
                   int64_t n_source, int self_mode, float *out) {
    for (int64_t r = 0; r < rows; ++r)
        dist_row(target, t_sq, sel[r], n_target, source_soa, s_sq, n_source, self_mode,
                 out + r * n_source);
}

/* Fused distances + selection (gpv_smallest_k on dist_row): the (B, V, V) distance table
   is never written to memory. */
void gpv_knn(const float *target, const float *t_sq, const int64_t *sel, int64_t rows,
             int64_t n_target, const float *source_soa, const float *s_sq, int64_t n_source,
             int64_t k, int self_mode, int64_t *out, int threads) {
    #pragma omp parallel num_threads(threads)
    {
        float *row = (float *)malloc((size_t)n_source * sizeof(float));
        #pragma omp for schedule(static)
        for (int64_t r = 0; r < rows; ++r) {
            int64_t *idx = out + r * k;
            if (row == NULL) { idx[k - 1] = -1; continue; }
            dist_row(target, t_sq, sel[r], n_target, source_soa, s_sq, n_source, self_mode,
                     row);
            if (!select_k(row, n_source, k, idx)) idx[k - 1] = -1;
        }
        free(row);
    }
}
"""

_native_lock = threading.Lock()
_native_lib: ctypes.CDLL | None = None
_native_state = "untried"  # "untried" | "ready" | reason it is unavailable


def _native_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "gpv_pose" / "kernels"


#: Compiler flag sets tried in order; the first that compiles is used. ``-march=native`` makes the
#: build specific to this CPU (the cache key includes the CPU model and flags); 512-bit vectors
#: are only preferred, so CPUs without AVX-512 still build with the first set.
_FLAG_SETS = (
    ["-O3", "-march=native", "-mprefer-vector-width=512", "-fopenmp"],
    ["-O3", "-march=native", "-fopenmp"],
    ["-O3", "-fopenmp"],
    ["-O3"],
)


def _compile(compiler: str, flags: list[str], cache: Path) -> Path:
    machine = cpu_model_name() + " ".join(sorted(cpu_flags())) + platform.machine()
    tag = hashlib.sha256(
        (_NATIVE_SOURCE + " ".join(flags) + compiler + machine).encode()
    ).hexdigest()[:16]
    lib_path = cache / f"gcn3d_{tag}.so"
    if lib_path.is_file():
        return lib_path
    with tempfile.TemporaryDirectory(dir=cache) as tmp:
        src = os.path.join(tmp, "gcn3d.c")
        out = os.path.join(tmp, "gcn3d.so")
        with open(src, "w", encoding="utf-8") as fh:
            fh.write(_NATIVE_SOURCE)
        proc = subprocess.run(
            [compiler, *flags, "-shared", "-fPIC", "-std=c11", src, "-o", out, "-lm"],
            capture_output=True,
            text=True,
            timeout=180,
            check=False,
        )
        if proc.returncode != 0:
            raise OSError(f"compiling the gcn3d kernels failed: {proc.stderr[-500:]}")
        os.replace(out, lib_path)
    return lib_path


def _build_native() -> ctypes.CDLL:
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        raise OSError("no C compiler (cc/gcc) on PATH")
    cache = _native_cache_dir()
    try:
        cache.mkdir(parents=True, exist_ok=True)
    except OSError:
        cache = Path(tempfile.gettempdir()) / "gpv_pose_kernels"
        cache.mkdir(parents=True, exist_ok=True)
    errors = []
    lib_path = None
    for flags in _FLAG_SETS:
        try:
            lib_path = _compile(compiler, flags, cache)
            break
        except (OSError, subprocess.SubprocessError) as err:
            errors.append(str(err))
    if lib_path is None:
        raise OSError(errors[-1])
    lib = ctypes.CDLL(str(lib_path))
    i64, ptr, c_int = ctypes.c_int64, ctypes.c_void_p, ctypes.c_int
    lib.gpv_surface_rows.argtypes = [ptr, ptr, ptr, i64, i64, i64, i64, c_int]
    lib.gpv_surface_rows.restype = None
    lib.gpv_graph_rows.argtypes = [ptr, ptr, ptr, i64, ptr, ptr, i64, i64, i64, i64, c_int]
    lib.gpv_graph_rows.restype = None
    lib.gpv_graph_rows_bf16.argtypes = lib.gpv_graph_rows.argtypes
    lib.gpv_graph_rows_bf16.restype = c_int
    lib.gpv_gather_add_relu_bf16_f32.argtypes = [
        ptr, i64, ptr, i64, ptr, ptr, i64, ptr, ptr, i64, i64, c_int
    ]
    lib.gpv_gather_add_relu_bf16_f32.restype = None
    lib.gpv_smallest_k.argtypes = [ptr, i64, ptr, i64, i64, i64, ptr, c_int]
    lib.gpv_smallest_k.restype = None
    lib.gpv_knn.argtypes = [ptr, ptr, ptr, i64, i64, ptr, ptr, i64, i64, c_int, ptr, c_int]
    lib.gpv_knn.restype = None
    lib.gpv_max_candidate_pairs.argtypes = [
        ptr, i64, i64, i64, ctypes.c_float, ptr, ptr, i64, c_int
    ]
    lib.gpv_max_candidate_pairs.restype = i64
    lib.gpv_pair_dots.argtypes = [ptr, i64, ptr, ptr, i64, ptr, i64, i64, ptr, c_int]
    lib.gpv_pair_dots.restype = None
    lib.gpv_dist_rows.argtypes = [ptr, ptr, ptr, i64, i64, ptr, ptr, i64, c_int, ptr]
    lib.gpv_dist_rows.restype = None
    for name in ("gpv_gather_add_relu_f32", "gpv_gather_add_relu_bf16"):
        fn = getattr(lib, name)
        fn.argtypes = [ptr, ptr, ptr, ptr, ptr, ptr, i64, i64, c_int]
        fn.restype = None
    return lib


def native_kernels_status() -> str:
    """``"ready"``, ``"untried"``, ``"disabled ..."`` or why the native kernels are unavailable."""
    if os.environ.get("GPV_POSE_NATIVE_KERNELS", "1") == "0":
        return "disabled by GPV_POSE_NATIVE_KERNELS=0"
    return _native_state


def native_kernels(enable: bool = True) -> ctypes.CDLL | None:
    """The loaded native kernel library, building it on first use; None when unavailable.

    Disabled by ``enable=False`` or the environment variable ``GPV_POSE_NATIVE_KERNELS=0``.
    """
    global _native_lib, _native_state
    if not enable or os.environ.get("GPV_POSE_NATIVE_KERNELS", "1") == "0":
        return None
    if _native_state == "ready":
        return _native_lib
    if _native_state != "untried":
        return None
    with _native_lock:
        if _native_state == "untried":
            try:
                _native_lib = _build_native()
                _native_state = "ready"
            except (OSError, AttributeError, subprocess.SubprocessError) as err:
                _native_state = f"unavailable: {err}"
                _native_lib = None
    return _native_lib


def _native_ok(*tensors: Tensor) -> bool:
    return all(t.device.type == "cpu" and t.dtype == torch.float32 for t in tensors)


def gather_add_relu(
    a0: Tensor, a1: Tensor, index1: Tensor, a2: Tensor, index2: Tensor, out: Tensor
) -> Tensor:
    """``out = ReLU(a0 + a1[index1] + a2[index2])`` row-wise, written into ``out``.

    Args:
        a0: ``(R, W)``; a1 ``(R1, W)``; a2 ``(R2, W)``. fp32 throughout, or bf16 a0, a1 and
            out with a2 in bf16 or fp32 (the native kernels; the bf16 case sums in fp32, a2
            at full precision, and rounds once).
        index1, index2: ``(R,)`` long row indices into a1 and a2.
        out: ``(R, W)`` of a0's dtype.
    """
    dtype = a0.dtype
    same = a1.dtype == dtype and out.dtype == dtype
    if dtype == torch.bfloat16 and a2.dtype in (torch.bfloat16, torch.float32):
        a2_native: Tensor | None = a2.float()
    elif dtype == torch.float32 and a2.dtype == dtype:
        a2_native = a2
    else:
        a2_native = None
    lib = (
        native_kernels()
        if same and a2_native is not None and a0.device.type == "cpu"
        else None
    )
    if lib is None or a2_native is None:
        if dtype == torch.bfloat16:
            total = a0.float() + a1.index_select(0, index1).float()
            total += a2.index_select(0, index2).float()
            return out.copy_(total.clamp_(min=0))
        torch.add(a0, a1.index_select(0, index1), out=out)
        out.add_(a2.index_select(0, index2))
        return out.clamp_(min=0)
    a0, a1, a2c = a0.contiguous(), a1.contiguous(), a2_native.contiguous()
    i1, i2 = index1.to(torch.int64).contiguous(), index2.to(torch.int64).contiguous()
    if not out.is_contiguous():
        raise ValueError("gather_add_relu: out must be contiguous")
    fn = lib.gpv_gather_add_relu_f32 if dtype == torch.float32 else lib.gpv_gather_add_relu_bf16
    fn(
        a0.data_ptr(),
        a1.data_ptr(),
        i1.data_ptr(),
        a2c.data_ptr(),
        i2.data_ptr(),
        out.data_ptr(),
        a0.shape[0],
        a0.shape[1],
        torch.get_num_threads(),
    )
    return out


def smallest_k(dist: Tensor, k: int, rows: Tensor | None = None) -> Tensor:
    """Column indices ``(B, R, k)`` of the ``k`` smallest entries of rows of ``dist``, nearest
    first: the selection of ``torch.topk(dist[:, rows], k, largest=False)``.

    Args:
        dist: ``(B, V, W)`` distances (any unit).
        k: how many; ``k <= W``.
        rows: ``(R,)`` long row subset shared by the batch (None: all ``V`` rows).

    On contiguous fp32 CPU tensors a native partial selection runs (one pass per row); rows
    where equal distances could change the answer (a tie with the k-th, or the two nearest
    equal), rows with NaN, and other tensors go to ``torch.topk``, so the result is always
    ``torch.topk``'s (quantised depth gives exact ties; its tie order is its own).
    """
    batch, count, width = dist.shape
    lib = native_kernels() if _native_ok(dist) and dist.is_contiguous() else None
    if lib is None or k > width:
        sub = dist if rows is None else dist[:, rows, :]
        return torch.topk(sub, k=k, dim=-1, largest=False)[1]
    base = torch.arange(batch, device=dist.device).view(batch, 1) * count
    local = torch.arange(count, device=dist.device) if rows is None else rows.to(torch.int64)
    sel = (base + local.view(1, -1)).reshape(-1).contiguous()
    out = torch.empty(sel.shape[0], k, dtype=torch.int64)
    lib.gpv_smallest_k(
        dist.data_ptr(),
        width,
        sel.data_ptr(),
        sel.shape[0],
        width,
        k,
        out.data_ptr(),
        torch.get_num_threads(),
    )
    flagged = out[:, -1] < 0
    if bool(flagged.any()):
        # Ties (or NaN) in these rows: torch.topk decides, row by row as it would in one call.
        again = flagged.nonzero()[:, 0]
        table = dist.view(batch * count, width).index_select(0, sel.index_select(0, again))
        out[again] = torch.topk(table, k=k, dim=-1, largest=False)[1]
    return out.view(batch, -1, k)


def _knn_operands(
    target: Tensor, source: Tensor, rows: Tensor | None
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Contiguous operands of the native kNN: target, its squared norms, selected flat rows,
    source as per-cloud coordinate rows ``(B, 3, V2)`` and its squared norms."""
    batch, count, _ = target.shape
    t = target.contiguous()
    base = torch.arange(batch, device=t.device).view(batch, 1) * count
    local = torch.arange(count, device=t.device) if rows is None else rows.to(torch.int64)
    sel = (base + local.view(1, -1)).reshape(-1).contiguous()
    return (
        t,
        torch.sum(t**2, dim=2).contiguous(),
        sel,
        source.transpose(1, 2).contiguous(),
        torch.sum(source**2, dim=2).contiguous(),
    )


def _torch_sq_dist(target: Tensor, source: Tensor, same: bool) -> Tensor:
    return _pairwise_sq_dist_self(source) if same else cross_sq_dist(target, source)


_knn_exact: bool | None = None  # does the native distance arithmetic equal torch's here?


def _native_knn_exact(lib: ctypes.CDLL) -> bool:
    """Check once, bit for bit, that the native distance rows equal the torch tables (both
    modes, odd sizes, mixed magnitudes); otherwise ``knn`` keeps the torch tables."""
    global _knn_exact
    if _knn_exact is None:
        gen = torch.Generator().manual_seed(1234)
        cloud = torch.randn(2, 203, 3, generator=gen) * torch.tensor([0.05, 0.3, 2.0])
        other = cloud[:, torch.randperm(203, generator=gen)[:37], :] + 1e-3
        ok = True
        for target, source, same in ((cloud, cloud, True), (cloud, other, False)):
            t, t_sq, sel, soa, s_sq = _knn_operands(target, source, None)
            got = torch.empty(sel.shape[0], source.shape[1])
            lib.gpv_dist_rows(t.data_ptr(), t_sq.data_ptr(), sel.data_ptr(), sel.shape[0],
                              target.shape[1], soa.data_ptr(), s_sq.data_ptr(),
                              source.shape[1], int(same), got.data_ptr())
            want = _torch_sq_dist(target, source, same).reshape(-1, source.shape[1])
            ok = ok and torch.equal(got, want)
        _knn_exact = ok
    return _knn_exact


def knn(
    target: Tensor, source: Tensor, k: int, rows: Tensor | None = None, *, same: bool
) -> Tensor:
    """Indices ``(B, R, k)`` of the ``k`` nearest ``source`` vertices of each ``target``
    vertex (nearest first): ``smallest_k`` of the reference's distance table, the vertex
    itself included when ``same``.

    Args:
        target: ``(B, V1, 3)``; with ``same=True`` it must be ``source`` itself.
        source: ``(B, V2, 3)``.
        k: how many; ``k <= V2``.
        rows: ``(R,)`` long subset of target vertices shared by the batch (None: all).
        same: distances as ``_pairwise_sq_dist_self`` (True) or ``cross_sq_dist`` (False).

    On fp32 CPU tensors a native kernel computes each distance row in the reference's
    arithmetic (checked once, bit for bit, against the torch tables) and selects from it,
    without a ``(B, V1, V2)`` table; rows with ties fall back as in ``smallest_k``. Anything
    else builds the torch table.
    """
    batch, _, _ = target.shape
    width = source.shape[1]
    lib = native_kernels() if _native_ok(target, source) and k <= width else None
    if lib is None or not _native_knn_exact(lib):
        return smallest_k(_torch_sq_dist(target, source, same), k, rows)
    t, t_sq, sel, soa, s_sq = _knn_operands(target, source, rows)
    out = torch.empty(sel.shape[0], k, dtype=torch.int64)
    lib.gpv_knn(t.data_ptr(), t_sq.data_ptr(), sel.data_ptr(), sel.shape[0], target.shape[1],
                soa.data_ptr(), s_sq.data_ptr(), width, k, int(same), out.data_ptr(),
                torch.get_num_threads())
    flagged = out[:, -1] < 0
    if bool(flagged.any()):
        # Ties (or NaN): torch.topk decides these rows, on their distance rows (equal to the
        # reference table's, as checked above).
        again = flagged.nonzero()[:, 0]
        rows_again = sel.index_select(0, again).contiguous()
        table = torch.empty(rows_again.shape[0], width)
        lib.gpv_dist_rows(t.data_ptr(), t_sq.data_ptr(), rows_again.data_ptr(),
                          rows_again.shape[0], target.shape[1], soa.data_ptr(), s_sq.data_ptr(),
                          width, int(same), table.data_ptr())
        out[again] = torch.topk(table, k=k, dim=-1, largest=False)[1]
    return out.view(batch, -1, k)


def max_candidate_pairs(values: Tensor, batch: int, rel: float) -> tuple[Tensor, Tensor]:
    """The (row, column) pairs of ``values (B * N, C)`` (B clouds of N rows) within
    ``rel * |max|`` of their cloud and column's maximum (``v >= m - |m| * rel`` in fp32), in
    row-major order: two ``(P,)`` long tensors. Native for contiguous bf16 CPU tensors."""
    rows, width = values.shape
    lib = (
        native_kernels()
        if values.dtype == torch.bfloat16 and values.device.type == "cpu"
        and values.is_contiguous()
        else None
    )
    if lib is not None:
        capacity = max(4096, rows * width // 16)
        for _ in range(2):
            pair_row = torch.empty(capacity, dtype=torch.int64)
            pair_col = torch.empty(capacity, dtype=torch.int64)
            total = lib.gpv_max_candidate_pairs(
                values.data_ptr(), batch, rows // batch, width, rel, pair_row.data_ptr(),
                pair_col.data_ptr(), capacity, torch.get_num_threads()
            )
            if 0 <= total <= capacity:
                return pair_row[:total], pair_col[:total]
            if total < 0:
                break
            capacity = total
    v = values.float().view(batch, rows // batch, width)
    best = v.amax(dim=1, keepdim=True)
    mask = (v >= best - best.abs() * rel).view(rows, width)
    pair_row, pair_col = mask.nonzero().unbind(1)
    return pair_row, pair_col


def pair_dots(a: Tensor, index_a: Tensor, b: Tensor, index_b: Tensor) -> Tensor:
    """``out[p] = a[index_a[p]] . b[index_b[p]]``: ``(P,)`` from fp32 ``a (Ra, W)``,
    ``b (Rb, W)`` (unit column stride). Native on CPU; torch otherwise."""
    lib = (
        native_kernels()
        if _native_ok(a, b) and a.stride(1) == 1 and b.stride(1) == 1
        else None
    )
    if lib is None:
        return (a.index_select(0, index_a) * b.index_select(0, index_b)).sum(dim=1)
    ia, ib = index_a.to(torch.int64).contiguous(), index_b.to(torch.int64).contiguous()
    out = torch.empty(ia.shape[0], dtype=torch.float32)
    lib.gpv_pair_dots(a.data_ptr(), a.stride(0), ia.data_ptr(), b.data_ptr(), b.stride(0),
                      ib.data_ptr(), ia.shape[0], a.shape[1], out.data_ptr(),
                      torch.get_num_threads())
    return out


def gather_add_relu_f32(
    a0: Tensor, a1: Tensor, index1: Tensor, a2: Tensor, index2: Tensor
) -> Tensor:
    """``ReLU(a0 + a1[index1] + a2[index2])`` in fp32 from bf16 ``a0``, ``a1``: ``(R, W)``.

    Args:
        a0: ``(R, W)``; a1 ``(R1, W)`` (bf16); a2 ``(R2, W)`` (bf16 or fp32); column slices
            (unit column stride) are fine. CPU tensors run a native kernel; the sum is taken
            in fp32 left to right and not rounded back.
        index1, index2: ``(R,)`` long row indices into a1 and a2.
    """
    a2f = a2.float() if a2.dtype == torch.bfloat16 else a2
    lib = (
        native_kernels()
        if a0.dtype == torch.bfloat16
        and a1.dtype == torch.bfloat16
        and a2f.dtype == torch.float32
        and all(t.device.type == "cpu" and t.stride(1) == 1 for t in (a0, a1, a2f))
        else None
    )
    if lib is None:
        out = a0.float() + a1.index_select(0, index1).float()
        out += a2.index_select(0, index2).float()
        return out.clamp_(min=0)
    rows, width = a0.shape
    i1, i2 = index1.to(torch.int64).contiguous(), index2.to(torch.int64).contiguous()
    out = torch.empty(rows, width, dtype=torch.float32)
    lib.gpv_gather_add_relu_bf16_f32(
        a0.data_ptr(),
        a0.stride(0),
        a1.data_ptr(),
        a1.stride(0),
        i1.data_ptr(),
        a2f.data_ptr(),
        a2f.stride(0),
        i2.data_ptr(),
        out.data_ptr(),
        rows,
        width,
        torch.get_num_threads(),
    )
    return out


def surface_rows(directions: Tensor, support_unit: Tensor, support_num: int) -> Tensor:
    """``surface_conv_rows``, on the native kernel when it applies (see above)."""
    lib = native_kernels() if _native_ok(directions, support_unit) else None
    if lib is None:
        return surface_conv_rows(directions, support_unit, support_num)
    return surface_conv_rows_native(
        directions.contiguous(), support_unit.contiguous(), support_num, lib
    )


def graph_rows(
    directions: Tensor,
    row_index: Tensor,
    support_features: Tensor,
    support_unit: Tensor,
    support_num: int,
) -> Tensor:
    """``graph_conv_rows``, on the native kernel when it applies (see above).

    ``support_features`` may be fp32 or bf16 (bf16 values are widened exactly and the
    products and maxima taken in fp32); directions, units and the result are fp32.
    """
    low = support_features.dtype == torch.bfloat16 and support_features.device.type == "cpu"
    ok = _native_ok(directions, support_unit) and (low or _native_ok(support_features))
    lib = native_kernels() if ok else None
    if lib is None:
        return graph_conv_rows(
            directions,
            row_index,
            support_features.to(directions.dtype).contiguous(),
            support_unit,
            support_num,
        )
    if support_features.stride(1) != 1:
        support_features = support_features.contiguous()
    return graph_conv_rows_native(
        directions.contiguous(),
        row_index.to(torch.int64).contiguous(),
        support_features,
        support_unit.contiguous(),
        support_num,
        lib,
    )


def surface_conv_rows_native(
    directions: Tensor, support_unit: Tensor, support_num: int, lib: ctypes.CDLL
) -> Tensor:
    """``surface_conv_rows`` with the native kernel (fp32 contiguous CPU tensors)."""
    rows, k, _ = directions.shape
    width = support_unit.shape[1]
    out = directions.new_empty(rows, width // support_num)
    lib.gpv_surface_rows(
        directions.data_ptr(),
        support_unit.data_ptr(),
        out.data_ptr(),
        rows,
        k,
        width,
        support_num,
        torch.get_num_threads(),
    )
    return out


def graph_conv_rows_native(
    directions: Tensor,
    row_index: Tensor,
    support_features: Tensor,
    support_unit: Tensor,
    support_num: int,
    lib: ctypes.CDLL,
) -> Tensor:
    """``graph_conv_rows`` with the native kernel; ``support_features`` (fp32 or bf16) may be
    a column slice (rows contiguous, any row stride)."""
    rows, k, _ = directions.shape
    width = support_unit.shape[1]
    out = directions.new_empty(rows, width // support_num)
    args = (
        directions.data_ptr(),
        row_index.data_ptr(),
        support_features.data_ptr(),
        support_features.stride(0),
        support_unit.data_ptr(),
        out.data_ptr(),
        rows,
        k,
        width,
        support_num,
        torch.get_num_threads(),
    )
    if support_features.dtype == torch.bfloat16:
        if lib.gpv_graph_rows_bf16(*args):
            return out
        return graph_conv_rows_native(
            directions, row_index, support_features.float(), support_unit, support_num, lib
        )
    lib.gpv_graph_rows(*args)
    return out
