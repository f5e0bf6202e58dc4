"""The fast inference path behind ``GPVNet.forward_pose``: the network's eval-mode computation
restructured for speed (fused and folded weights, row kernels, per-precision products), with
pose outputs equal to the full forward's to float rounding in fp32 (see the notes below).

The authors' architecture stays in ``network``; this module reads its weights (cached on the
module as ``_FastWeights``) and runs the operations of ``ops``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gpv_pose_core.model.ops import gcn3d, gcn3d_kernels, reference
from gpv_pose_core.model.outputs import (
    FEATURE_CHANNELS,
    NEIGHBOR_NUM,
    SUPPORT_NUM,
    NetworkInputError,
    PoseOutput,
    pose_from_head_outputs,
)

if TYPE_CHECKING:
    from gpv_pose_core.model.network import GPVNet

__all__ = ["fast_pose"]


# --------------------------------------------------------------------------------------------
# Fast inference path.
#
# What it changes against ``reference_pose`` (results equal to float rounding in fp32):
# - no conv1d_block / recon_head / face_head (poses do not need them);
# - both pooling draws are made up front (pool_1 then pool_2, nothing random in between in
#   eval mode); the pooling's 4-neighbour max is computed only at the kept vertices, with the
#   kNN distances of the level the pooling works on (the same values the reference recomputes);
# - the graph convolutions run on row chunks (``gcn3d.*_rows``), never materialising the
#   (B, N, K, S * C) tensors;
# - eval-mode BatchNorm is folded into the 1x1 convolutions; the three heads' first layers are
#   one product, split by input level: W F = W01 [f0 f1 p] + gather1(W23 [f2 f3]) at N / 4
#   + gather2(W4 f4 + W_onehot + b) at N / 16 (every point takes exactly one level-2 row, so
#   the one-hot column and bias ride along there), evaluated chunk by chunk together with the
#   heads' second layers so that the (rows, 3072) activations stay in cache.
# - on CPU in fp32 the surface/graph convolutions and the heads' gather-add-ReLU run as fused
#   C loops (``gcn3d_kernels``, built at first use; torch fallback otherwise), and the
#   k-nearest selections (kNN and nearest pooled vertex through ``gcn3d``, as the training
#   forward; pooling neighbours of the kept vertices only) use ``gcn3d_kernels.knn``:
#   each distance row computed natively in the reference's arithmetic (checked bit for bit
#   against the torch table once per process) and selected from at once, never a (B, V, V)
#   table (the same selection as ``reference.smallest_k``, equal distances by vertex index).
# ``precision="bf16"`` runs the per-point head products (first and second layers), the
# level-2 graph convolution's ``X @ W + b`` (``_BF16_CONVS``) and the level-2 first-layer
# product in bfloat16 with fp32 sums around them: the level-2 term's folded biases and
# one-hot column are added in fp32, and the graph convolution's neighbour products, maxima
# and sums are fp32 (``gcn3d_kernels.graph_rows`` widens the bf16 features). kNN, directions and
# conv_0 .. conv_3 stay in the network's dtype. The max over points of each second-layer channel is
# then refined (``_refined_max``): the bf16 products only nominate candidate (point, channel)
# pairs, whose values are recomputed with an fp32 sum of the first-layer terms and one fp32
# dot product each with the second-layer weights.
#
# Where the bf16 pose error comes from (random weights, 6 objects, 3 seeds; each source alone
# made bf16 while the rest stays fp32, largest angle of r_y / r_x against fp32, degrees):
# first-layer weights 0.08-0.12, its per-point inputs f0/f1 0.06-0.12, rounding the three
# first-layer partial products to bf16 before their sum 0.10-0.12, rounding the ReLU output
# (the second layer's input) 0.12-0.16, rounding the second layer's output before the max
# 0.08-0.11, second-layer weights 0.04-0.08, level-1/2 inputs f2/f3 0.03-0.05 and f4 0.01-0.02;
# all together 0.13-0.46. With partly trained weights (150 training steps) the rounding of the
# second layer's output before the max dominated (alone 3.4 mm translation and 0.09 degrees
# of the 4.4 mm / 0.16 degrees of everything), then the level-2 term f4 W4 + biases (1.7 mm).
# Refining the max and keeping the level-2 term in fp32 leave, on the same clouds, 0.19 mm
# and about 0.05 degrees. ``gpv-pose bench`` (seeded random weights, 1 / 5 / 10 objects,
# poses after rotation calibration) went from 0.82 / 0.68 / 0.44 to 0.44 / 0.30 / 0.40
# degrees with translation and size within 0.6 mm (before the graph convolutions went bf16).
# The torch CPU matmul has no bf16-in / fp32-out form, so its bf16 products stay rounded (the
# graph convolutions use the native AMX products where available, see below).
# The 256-wide tail layers, the heads' outputs and the rotation normalisation are fp32.
# ``precision="int8"`` runs every large product on the native u8 x s8 kernels with exact int32
# sums: the graph convolutions' ``X @ W`` (``_I8_CONVS``), the heads' level-1 and level-2
# first-layer terms, and both per-point head layers with their max (``gcn3d_kernels.i8_heads``);
# activations are quantised per row and frame (no calibration data), weights per column. kNN,
# directions, the neighbour maxima and sums, and the tail layers stay fp32.

#: int8: reorder the heads' rows by their nearest pooled vertices (see ``fast_pose``).
_GROUP_HEAD_ROWS = True
#: Rows per chunk of the heads' per-point layers. fp32: the (rows, 3072) activations stay in
#: cache. bf16: oneDNN's AMX products have a fixed per-call cost (weight packing), so larger
#: chunks win (measured 256 rows: 40 ms, 2048 rows: 20 ms per 5 objects, 1 thread).
_HEAD_ROWS_PER_CHUNK = 256
_HEAD_ROWS_PER_CHUNK_BF16 = 2048


#: Graph convolutions (0 = conv_1 .. 3 = conv_4) whose ``X @ W + b`` runs in bf16 at
#: ``precision="bf16"``; the others stay fp32. Measured with the packaged model at 1028 points
#: (final rotation bf16 vs fp32, largest over 150 training objects / on the 5-object bench
#: scene): conv_4 only 0.14 / 0.07 deg; conv_3-4 0.13 / 0.71; conv_2-4 0.28 / 0.43; all four
#: 0.42 deg on the objects. Rounding the level-0/1 features moves ill-conditioned objects
#: past the 0.5 degree budget, so only conv_4 (N / 16 rows, small error) is bf16 there.
#: Where the native kernels have AMX tile products (``gcn3d_kernels.amx_mm``: bf16 inputs, fp32
#: sums and result, no output rounding) all four run that way instead. Same model, 1028 points,
#: final rotation bf16 vs fp32 (symmetric rule) on 300 training objects: largest 0.39 deg, mean
#: 0.023 (conv_4-only torch bf16: 0.58 / 0.014); on another 150: 0.64 vs 3.79 deg largest.
_BF16_CONVS = frozenset({3})
#: Graph convolutions whose ``X @ W`` runs in int8 at ``precision="int8"`` (7-bit rows with a
#: scale per row, 7-bit weights with a scale per column, exact int32 sums; the neighbour
#: products, maxima and sums stay fp32), and whether the level-2 first-layer term ``f4 W4``
#: does (``f4`` is signed: rows over their own range, ``gcn3d_kernels.i8_matmul_affine``).
#: Measured on an AMD EPYC (Zen 3, AVX2 only, 2 threads, 5 objects, both packaged models):
#: all four and the level-2 term took the frame from 44.4 to 39.5 ms at 256 points and from
#: 138 to 125 ms at 1028 (medians, one process alternating), every NOCS mean of both test
#: splits staying within 0.5 of fp32 (docs/performance.md).
_I8_CONVS = frozenset({0, 1, 2, 3})
_I8_LEVEL2_TERM = True
_LOW_CONV = 6  # index of conv_1's weights in _FastWeights.low


class _FoldedHead(NamedTuple):
    w2: Tensor  # (H, 256) x @ w2 + b2, BN folded (H: the head's hidden width, 1024 unpruned)
    b2: Tensor
    w2t: Tensor  # (256, H) w2 transposed, contiguous (rows for ``gcn3d_kernels.pair_dots``)
    w3: Tensor  # (256, 256)
    b3: Tensor
    w4: Tensor  # (256, k)
    b4: Tensor


class _FastWeights(NamedTuple):
    key: tuple[object, ...]
    units: tuple[Tensor, ...]  # normalised support directions of conv_0 .. conv_4
    conv_w: tuple[Tensor, ...]  # weights of conv_1 .. conv_4, (Cin, (S + 1) * C)
    conv_b: tuple[Tensor, ...]
    bn_scale: tuple[Tensor, ...]  # face_recon bn1 .. bn3 as y = x * scale + shift
    bn_shift: tuple[Tensor, ...]
    w01p: Tensor  # (128 + 128 + 3, 3 H) first layers on f0, f1, centred points (3072 unpruned)
    w23: Tensor  # (512, 3 H) on f2, f3
    w4: Tensor  # (512, 3 H) on f4
    onehot_bias: Tensor  # (6, 3 H) one-hot column + folded bias, per category
    heads: tuple[_FoldedHead, ...]  # rot_green, rot_red, ts
    # bf16 copies: w01p, w23, w4, w2 of each head, then conv_1..4 weights and biases
    low: tuple[Tensor, ...] | None
    # bf16 w01p's column block of each head, contiguous (the refined max's products; None
    # when amx_heads replaces that path)
    low_w01p_heads: tuple[Tensor, ...] | None
    # bf16: conv_1..4 weights packed for gcn3d_kernels.amx_mm (fp32 results); None without AMX
    amx_conv: tuple[Tensor, ...] | None
    # bf16: (w01p padded, the heads' w2 one after another) packed for gcn3d_kernels.amx_heads
    amx_heads: tuple[Tensor, Tensor] | None
    # int8: the heads' first layer on [f0 f1] and each head's second layer, per-column int8
    i8_w01: gcn3d_kernels.I8Weights | None = None
    i8_w2: gcn3d_kernels.I8Heads | None = None
    # int8: the heads' level-1 term on [f2 f3] (post-ReLU, so 7-bit unsigned rows)
    i8_w23: gcn3d_kernels.I8Weights | None = None
    # int8: conv_1..4's X @ W for those in _I8_CONVS (None for the others; every graph
    # convolution's input is post-ReLU, so 7-bit unsigned rows)
    i8_conv: tuple[gcn3d_kernels.I8Weights | None, ...] | None = None
    # int8: the level-2 term's W4 on f4 (signed: rows over their own range) and its column sums
    i8_w4: gcn3d_kernels.I8Weights | None = None
    i8_w4_sums: Tensor | None = None


def _bn_affine(bn: nn.BatchNorm1d) -> tuple[Tensor, Tensor]:
    """Eval-mode BN as ``y = x * scale + shift``."""
    if bn.running_var is None or bn.running_mean is None:
        raise NetworkInputError("forward_pose needs BatchNorm running statistics")
    scale = torch.rsqrt(bn.running_var + bn.eps)
    if bn.weight is not None:
        scale = scale * bn.weight
    shift = -bn.running_mean * scale
    if bn.bias is not None:
        shift = shift + bn.bias
    return scale, shift


def _fold(layer: nn.Conv1d | nn.Linear, bn: nn.BatchNorm1d | None) -> tuple[Tensor, Tensor]:
    """A 1x1 Conv1d or a Linear (+ eval BN) as ``x @ w + b`` with ``w (Cin, Cout)``."""
    weight: Tensor = layer.weight if isinstance(layer, nn.Linear) else layer.weight[:, :, 0]
    bias: Tensor = layer.bias if layer.bias is not None else weight.new_zeros(weight.shape[0])
    if bn is not None:
        scale, shift = _bn_affine(bn)
        weight = weight * scale[:, None]
        bias = bias * scale + shift
    return weight.t().contiguous(), bias.contiguous()


def _cache_key(net: nn.Module) -> tuple[object, ...]:
    """What the cached weights were built from: each parameter's and buffer's storage, version
    (in-place changes bump it) and dtype, and the device. Walks the modules' own tensor dicts:
    ``nn.Module.parameters()`` costs ~1 ms a call on GPVNet (once per frame)."""
    tensors = [t for m in net.modules() for group in (m._parameters, m._buffers)
               for t in group.values() if t is not None]
    device = tensors[0].device if tensors else None
    return (device, *((t.data_ptr(), t._version, t.dtype) for t in tensors))


def _build_fast_weights(
    net: GPVNet, key: tuple[object, ...], low: bool, int8: bool = False
) -> _FastWeights:
    enc = net.posenet.face_recon
    convs = (enc.conv_1, enc.conv_2, enc.conv_3, enc.conv_4)
    units = tuple(F.normalize(c.directions, dim=0).contiguous() for c in (enc.conv_0, *convs))
    bn = [_bn_affine(b) for b in (enc.bn1, enc.bn2, enc.bn3)]
    heads_mod = (net.posenet.rot_green, net.posenet.rot_red, net.posenet.ts)
    first = [_fold(h.conv1, h.bn1) for h in heads_mod]
    # Stack the first layers: (1289, 3 H); rot heads see no point coordinates.
    w_rows = []
    for w, _ in first:
        if w.shape[0] == FEATURE_CHANNELS:
            w = torch.cat([w, w.new_zeros(3, w.shape[1])], dim=0)
        w_rows.append(w)
    w_all = torch.cat(w_rows, dim=1)  # (1289, 3 H)
    b_all = torch.cat([b for _, b in first])
    w01p = torch.cat([w_all[0:256], w_all[FEATURE_CHANNELS:]], dim=0).contiguous()
    w23 = w_all[256:768].contiguous()
    w4 = w_all[768:1280].contiguous()
    onehot_bias = (w_all[1280:FEATURE_CHANNELS] + b_all).contiguous()
    hidden = int(heads_mod[0].conv1.out_channels)  # each head's columns of the stacked layers
    heads = []
    for h in heads_mod:
        w2, b2 = _fold(h.conv2, h.bn2)
        w3, b3 = _fold(h.conv3, h.bn3)
        w4h, b4h = _fold(h.conv4, None)
        heads.append(_FoldedHead(w2, b2, w2.t().contiguous(), w3, b3, w4h, b4h))
    i8_w4 = gcn3d_kernels.i8_quantize_weights(w4) if int8 and _I8_LEVEL2_TERM else None
    low_copies = None
    amx_conv = None
    amx_heads = None
    if low:
        packed = [gcn3d_kernels.amx_pack(c.weights) for c in convs]
        if all(p is not None for p in packed):
            amx_conv = tuple(p for p in packed if p is not None)
        w01p_rows = torch.cat([w01p, w01p.new_zeros(_padded_k(w01p.shape[0]) - w01p.shape[0],
                                                    w01p.shape[1])])
        packed_w1 = gcn3d_kernels.amx_pack(w01p_rows)
        packed_w2 = [gcn3d_kernels.amx_pack(hd.w2) for hd in heads]
        if packed_w1 is not None and all(p is not None for p in packed_w2):
            amx_heads = (packed_w1, torch.cat([p for p in packed_w2 if p is not None]))
        bf = torch.bfloat16
        # w01p's 259 rows padded with zero rows to a multiple of 32 (the per-point inputs get
        # zero columns to match): oneDNN's AMX product is ~1.5x faster on such a K.
        w01p_low = torch.zeros(_padded_k(w01p.shape[0]), w01p.shape[1], dtype=bf)
        w01p_low[: w01p.shape[0]] = w01p
        low_copies = (
            w01p_low,
            w23.to(bf),
            w4.to(bf),
            *(hd.w2.to(bf) for hd in heads),
            # conv_1..4 (bf16 only those in _BF16_CONVS; the others are not used from here)
            *(c.weights.to(bf).contiguous() if i in _BF16_CONVS else c.weights
              for i, c in enumerate(convs)),
            *(c.bias.to(bf).contiguous() if i in _BF16_CONVS else c.bias
              for i, c in enumerate(convs)),
        )
    return _FastWeights(
        key=key,
        units=units,
        conv_w=tuple(c.weights.contiguous() for c in convs),
        conv_b=tuple(c.bias.contiguous() for c in convs),
        bn_scale=tuple(s for s, _ in bn),
        bn_shift=tuple(t for _, t in bn),
        w01p=w01p,
        w23=w23,
        w4=w4,
        onehot_bias=onehot_bias,
        heads=tuple(heads),
        low=low_copies,
        low_w01p_heads=None if low_copies is None or amx_heads is not None else tuple(
            low_copies[0][:, j * hidden : (j + 1) * hidden].contiguous()
            for j in range(len(heads))
        ),
        amx_conv=amx_conv,
        amx_heads=amx_heads,
        i8_w01=gcn3d_kernels.i8_quantize_weights(w01p[:256]) if int8 else None,
        i8_w2=gcn3d_kernels.i8_stack_heads(
            tuple(gcn3d_kernels.i8_quantize_weights(hd.w2) for hd in heads)) if int8 else None,
        i8_w23=gcn3d_kernels.i8_quantize_weights(w23) if int8 else None,
        i8_conv=tuple(
            gcn3d_kernels.i8_quantize_weights(c.weights) if i in _I8_CONVS else None
            for i, c in enumerate(convs)) if int8 else None,
        i8_w4=i8_w4,
        i8_w4_sums=None if i8_w4 is None else gcn3d_kernels.i8_column_sums(i8_w4),
    )


def _padded_k(k: int) -> int:
    """``k`` rounded up to a multiple of 32 (AMX tiles take 32 bf16 values per row)."""
    return -(-k // 32) * 32


def _fast_weights(net: GPVNet, low: bool, int8: bool = False) -> _FastWeights:
    key = (low, int8, *_cache_key(net))
    cached = net._fast_cache
    if isinstance(cached, _FastWeights) and cached.key == key:
        return cached
    built = _build_fast_weights(net, key, low, int8)
    net._fast_cache = built
    return built


def _graph_conv(
    fw: _FastWeights, i: int, directions: Tensor, row_index: Tensor, features: Tensor,
    bn: int | None = None,
) -> Tensor:
    """conv_{i+1} on flattened rows ``(R, Cin) -> (R, C)`` in the network's dtype, followed by
    face_recon's ``bn{bn+1}`` and ReLU when ``bn`` is given.

    The product ``X @ W`` runs in fp32, or at bf16 on AMX tiles (``fw.amx_conv``: bf16 inputs,
    fp32 sums and result); without those, bf16 weights (``fw.low``, conv_4 only) give a torch
    bf16 product with a bf16 result; at int8 (``fw.i8_conv``) 7-bit rows times 7-bit weights
    with int32 sums. The neighbour products, maxima and sums stay fp32.
    """
    out_c = fw.units[i + 1].shape[1] // SUPPORT_NUM
    if fw.amx_conv is None and fw.low is not None and i in _BF16_CONVS:
        weights, bias = fw.low[_LOW_CONV + i], fw.low[_LOW_CONV + 4 + i]
        y = torch.addmm(bias, features.to(weights.dtype), weights)
        act = gcn3d_kernels.graph_rows(
            directions, row_index, y[:, out_c:], fw.units[i + 1], SUPPORT_NUM
        )
        act.add_(y[:, :out_c])
        if bn is not None:
            act = torch.addcmul(fw.bn_shift[bn], act, fw.bn_scale[bn]).clamp_(min=0)
        return act
    # The product without its bias (addmm would first copy the broadcast bias into the whole
    # (R, (S + 1) * C) output); the support rows take their bias as they are read.
    bias = fw.conv_b[i]
    i8_weights = None if fw.i8_conv is None else fw.i8_conv[i]
    if fw.amx_conv is not None:
        y = gcn3d_kernels.amx_mm(features, fw.amx_conv[i])
    elif i8_weights is not None:
        y = gcn3d_kernels.i8_matmul(*gcn3d_kernels.i8_quantize_rows(features), i8_weights)
    else:
        y = torch.mm(features, fw.conv_w[i])
    act = gcn3d_kernels.graph_rows(
        directions, row_index, y[:, out_c:], fw.units[i + 1], SUPPORT_NUM, bias[out_c:]
    )
    # The centre term, its bias and the BatchNorm + ReLU in one pass.
    return gcn3d_kernels.centre_affine_relu(
        act, y[:, :out_c], bias[:out_c],
        None if bn is None else fw.bn_scale[bn], None if bn is None else fw.bn_shift[bn],
    )


def _pool_rows(points: Tensor, keep: Tensor, features: Tensor) -> Tensor:
    """Pooled features ``(B * V', C)`` at the kept vertices: max over their 4 neighbours.

    ``points (B, V, 3)`` the level's vertices, ``keep (V',)``, ``features (B * V, C)``.
    """
    batch, count, _ = points.shape
    nbr = gcn3d_kernels.knn(points, points, gcn3d.GraphPool.neighbor_num + 1, keep, same=True)
    idx = nbr[:, :, 1:] + torch.arange(batch, device=points.device).view(batch, 1, 1) * count
    gathered = features.index_select(0, idx.reshape(-1))
    return gathered.view(batch * keep.shape[0], -1, features.shape[1]).amax(dim=1)


class _FirstLayer(NamedTuple):
    """The heads' first-layer terms (see ``fast_pose``): per point ``x01p @ w01p``, plus rows
    ``up1`` of ``a1`` and ``up2`` of ``a2``; ``w01p_heads`` holds each head's column block of
    ``w01p``."""

    x01p: Tensor
    w01p_heads: tuple[Tensor, ...]
    a1: Tensor
    up1: Tensor
    a2: Tensor
    up2: Tensor


#: Points whose bf16 second-layer value is within this fraction of the bf16 maximum (per object
#: and channel) are recomputed in fp32: bf16 output rounding is at most 2^-8 relative, so the
#: true maximum's point is among them unless the first layer's rounding moves it further.
_REFINE_RELATIVE = 2.0**-7
#: Row bucket of the refinement's bf16 product (bounded number of product shapes).
_REFINE_ROW_BUCKET = 256


def _refined_max(
    second: Tensor, first: _FirstLayer, head: int, w2t: Tensor, batch: int, count: int
) -> Tensor:
    """Max over points of a head's second layer, ``(B, C)`` in ``w2t``'s dtype (fp32).

    ``second (B * N, C)``, the low-precision (bf16) products, only nominates the candidate
    points of each object and channel (within ``_REFINE_RELATIVE`` of its bf16 maximum;
    about 2 per channel and 15 % of the points in all with trained weights). At those points
    the hidden activation is recomputed with its three first-layer terms summed in fp32 (bf16
    products, no bf16 rounding of the sum), each candidate channel's value is one fp32 dot
    product with its row of ``w2t (C, H)`` (the second layer's weights, transposed), and
    the largest candidate value kept. Rounding the second layer's
    output before the max, and picking the point from it alone, were the largest bf16 errors
    with trained weights (several mm of translation: many points tie at bf16 resolution).
    """
    width = w2t.shape[0]
    # Candidate (point, channel) pairs, row-major; rows (U,) the candidate points of any channel.
    pair_row, pair_col = gcn3d_kernels.max_candidate_pairs(second, batch, _REFINE_RELATIVE)
    rows, local = torch.unique_consecutive(pair_row, return_inverse=True)
    hidden_width = w2t.shape[1]
    cols = slice(head * hidden_width, (head + 1) * hidden_width)
    # The candidate count U changes every call; oneDNN keeps a primitive (and the allocator a
    # block) per product shape, so the bf16 product runs on U rounded up to a bucket of rows
    # (repeating the first row) to keep the number of shapes, and the memory, bounded.
    used = rows.shape[0]
    padded = -(-used // _REFINE_ROW_BUCKET) * _REFINE_ROW_BUCKET
    product_rows = rows if padded == used else torch.cat([rows, rows[:1].expand(padded - used)])
    a0 = torch.mm(first.x01p.index_select(0, product_rows), first.w01p_heads[head])[:used]
    hidden = gcn3d_kernels.gather_add_relu_f32(
        a0,
        first.a1[:, cols],
        first.up1.index_select(0, rows),
        first.a2[:, cols],
        first.up2.index_select(0, rows),
    ).to(w2t.dtype)
    # Only the candidate (point, channel) pairs need the second layer: one dot product each
    # (about 2 per object and channel) instead of the full (U, C) product.
    values = gcn3d_kernels.pair_dots(hidden, local, w2t, pair_col)
    owner = torch.div(pair_row, count, rounding_mode="floor") * width + pair_col
    pooled = torch.empty(batch * width, dtype=w2t.dtype, device=w2t.device)
    # Every object and channel has at least its bf16 maximum among the candidates.
    pooled.scatter_reduce_(0, owner, values, reduce="amax", include_self=False)
    return pooled.view(batch, width)


def _head_second_layers(
    x01p: Tensor, w01p: Tensor, a1: Tensor, up1: Tensor, a2: Tensor, up2: Tensor,
    w2s: tuple[Tensor, ...],
) -> list[Tensor]:
    """Each head's second-layer products ``(R, C)`` in ``w01p``'s dtype (the max over points is
    exact in any dtype), from the first layer ``ReLU(x01p @ w01p + a1[up1] + a2[up2])`` (its
    columns ``H`` per head, ``w2s``' rows), in chunks of rows."""
    cdtype = w01p.dtype
    rows_total = x01p.shape[0]
    second = [torch.empty(rows_total, w2.shape[1], dtype=cdtype, device=x01p.device)
              for w2 in w2s]
    chunk = _HEAD_ROWS_PER_CHUNK_BF16 if cdtype == torch.bfloat16 else _HEAD_ROWS_PER_CHUNK
    chunk = min(chunk, rows_total)
    hidden = torch.empty(chunk, a1.shape[1], dtype=cdtype, device=x01p.device)
    for start in range(0, rows_total, chunk):
        stop = min(start + chunk, rows_total)
        h = hidden[: stop - start]
        a0 = torch.mm(x01p[start:stop], w01p)
        gcn3d_kernels.gather_add_relu(a0, a1, up1[start:stop], a2, up2[start:stop], out=h)
        for j, w2 in enumerate(w2s):
            width = w2.shape[0]
            torch.mm(h[:, j * width : (j + 1) * width], w2, out=second[j][start:stop])
    return second


def fast_pose(
    net: GPVNet, points: Tensor, category_index: Tensor, precision: str = "fp32",
    generator: torch.Generator | None = None,
) -> PoseOutput:
    """The restructured inference computation behind ``GPVNet.forward_pose`` (eval mode);
    the two pooling draws come from ``generator`` (default: torch's default CPU generator)."""
    low = precision == "bf16"
    int8 = precision == "int8"
    fw = _fast_weights(net, low, int8)
    batch, count, _ = points.shape
    device = points.device
    mean = points.mean(dim=1, keepdim=True)
    centred = points - mean
    keep1 = gcn3d.pool_sample_indices(count, device, generator)
    count1 = keep1.shape[0]
    keep2 = gcn3d.pool_sample_indices(count1, device, generator)
    count2 = keep2.shape[0]

    # Level 0: all points.
    idx0 = gcn3d.neighbor_indices(centred, NEIGHBOR_NUM)
    dirs0 = gcn3d.neighbor_directions(centred, idx0).reshape(batch * count, NEIGHBOR_NUM, 3)
    rows0 = reference.flat_neighbor_index(idx0)
    f0 = gcn3d_kernels.surface_rows(dirs0, fw.units[0], SUPPORT_NUM).clamp_(min=0)
    f1 = _graph_conv(fw, 0, dirs0, rows0, f0, bn=0)

    # Level 1.
    v1 = centred[:, keep1, :]
    p1 = _pool_rows(centred, keep1, f1)
    k1 = min(NEIGHBOR_NUM, count1 // 8)
    idx1 = gcn3d.neighbor_indices(v1, k1)
    dirs1 = gcn3d.neighbor_directions(v1, idx1).reshape(batch * count1, k1, 3)
    rows1 = reference.flat_neighbor_index(idx1)
    f2 = _graph_conv(fw, 1, dirs1, rows1, p1, bn=1)
    f3 = _graph_conv(fw, 2, dirs1, rows1, f2, bn=2)

    # Level 2.
    v2 = v1[:, keep2, :]
    p2 = _pool_rows(v1, keep2, f3)
    k2 = min(NEIGHBOR_NUM, count2 // 8)
    idx2 = gcn3d.neighbor_indices(v2, k2)
    dirs2 = gcn3d.neighbor_directions(v2, idx2).reshape(batch * count2, k2, 3)
    f4 = _graph_conv(fw, 3, dirs2, reference.flat_neighbor_index(idx2), p2)

    # Back to all points: each point's nearest pooled vertex, as flat rows.
    arange_b = torch.arange(batch, device=device).view(batch, 1)
    up1 = (gcn3d.nearest_indices(centred, v1) + arange_b * count1).reshape(-1)
    up2 = (gcn3d.nearest_indices(centred, v2) + arange_b * count2).reshape(-1)
    # The heads only need each object's max over its points, so their rows may come in any
    # order within an object: grouped by nearest level-2, then level-1 vertex, consecutive rows
    # gather the same rows of a1 / a2 (each 12 KB) from cache instead of memory. Measured
    # (AVX2 level, 1028 points, 5 objects): the int8 heads kernel alone 74 -> 50 ms, the frame
    # 212 -> 196 ms; the fp32 path gains nothing (242 -> 253 ms), so only int8 reorders.
    # Objects keep their blocks of rows (up2 grows with the object).
    point_rows = centred.reshape(batch * count, 3)
    if int8 and _GROUP_HEAD_ROWS:
        order = torch.argsort(up2 * (batch * count1) + up1)
        up1, up2 = up1.index_select(0, order), up2.index_select(0, order)
        f0, f1 = f0.index_select(0, order), f1.index_select(0, order)
        point_rows = point_rows.index_select(0, order)

    x23 = torch.cat([f2, f3], dim=1)
    onehot_bias = fw.onehot_bias.index_select(0, category_index.long())  # (B, 3 H)
    if low and fw.low is not None:
        bf = torch.bfloat16
        w01p, w23, w4 = fw.low[0], fw.low[1], fw.low[2]
        w2s = fw.low[3:_LOW_CONV]
        # [f0 f1 p] in bf16 with zero columns up to w01p's padded rows.
        c0, c1 = f0.shape[1], f0.shape[1] + f1.shape[1]
        x01p = torch.empty(batch * count, w01p.shape[0], dtype=bf, device=device)
        x01p[:, :c0] = f0
        x01p[:, c0:c1] = f1
        x01p[:, c1 : c1 + 3] = point_rows
        x01p[:, c1 + 3 :] = 0
        x23 = x23.to(bf)
        # The level-2 term carries the folded biases and the one-hot column (large values):
        # rounding that sum to bf16 was the largest remaining translation error with trained
        # weights, so only its product is bf16 and the sum stays fp32 (below).
        w4 = fw.low[2]
    else:
        # (int8 quantises [f0 f1] itself and takes the point term apart, below)
        x01p = point_rows if int8 else torch.cat([f0, f1, point_rows], dim=1)
        w01p, w23, w4 = fw.w01p, fw.w23, fw.w4
        w2s = tuple(h.w2 for h in fw.heads)
    # First layers: W F = [f0 f1 p] W01p + gather1(A1) + gather2(A2), then ReLU. In bf16 the
    # first two terms are bf16 products and A2 is fp32, summed in fp32 and rounded once.
    cdtype = w01p.dtype
    if int8 and fw.i8_w23 is not None:
        a1 = gcn3d_kernels.i8_matmul(*gcn3d_kernels.i8_quantize_rows(x23), fw.i8_w23)
    else:
        a1 = x23 @ w23  # (B * N1, 3 H)
    if int8 and fw.i8_w4 is not None and fw.i8_w4_sums is not None:
        q4, s4, low4 = gcn3d_kernels.i8_quantize_affine_rows(f4)
        a2 = gcn3d_kernels.i8_matmul_affine(q4, s4, low4, fw.i8_w4, fw.i8_w4_sums)
    elif w4.dtype == torch.bfloat16:
        a2 = (f4.to(torch.bfloat16) @ w4).float()
    else:
        a2 = f4 @ w4
    a2 = a2.view(batch, count2, -1).add_(onehot_bias.unsqueeze(1))
    a2 = a2.view(batch * count2, -1)

    if int8 and fw.i8_w01 is not None and fw.i8_w2 is not None:
        # Both per-point layers in int8 (7-bit activations with a scale per row, 7-bit weights
        # with a scale per column, exact int32 sums), the point term and the level-1/2 terms
        # in fp32, and the max over points, in one pass (gcn3d_kernels.i8_heads).
        xq, sx = gcn3d_kernels.i8_quantize_rows(torch.cat([f0, f1], dim=1))
        pooled_heads = list(gcn3d_kernels.i8_heads(
            xq, sx, fw.i8_w01, point_rows, fw.w01p[256:], a1, up1, a2,
            up2, fw.i8_w2, count,
        ).unbind(0))
    elif low and fw.amx_heads is not None:
        # Both layers and the max over points in one pass over blocks of rows on AMX tiles:
        # neither layer is written out, the first is summed in fp32 before its one rounding
        # and the second not rounded, so no refinement of the max is needed (as accurate as
        # the refined path below on 600 trained-model objects).
        pooled_heads = list(gcn3d_kernels.amx_heads(
            x01p, fw.amx_heads[0], a1, up1, a2, up2, fw.amx_heads[1], len(fw.heads), count
        ).unbind(0))
    else:
        second = _head_second_layers(x01p, w01p, a1, up1, a2, up2, w2s)
        if cdtype != points.dtype and fw.low_w01p_heads is not None:
            first = _FirstLayer(x01p, fw.low_w01p_heads, a1, up1, a2, up2)
            pooled_heads = [_refined_max(second[j], first, j, head.w2t, batch, count)
                            for j, head in enumerate(fw.heads)]
        else:
            pooled_heads = [sj.view(batch, count, -1).amax(dim=1) for sj in second]
    outs = []
    for head, pooled in zip(fw.heads, pooled_heads, strict=True):
        pooled = pooled.to(points.dtype)
        # max_n ReLU(x_n + b) == ReLU(max_n x_n + b): add bias and ReLU after the max.
        x = (pooled + head.b2).clamp_(min=0)
        x = torch.addmm(head.b3, x, head.w3).clamp_(min=0)
        outs.append(torch.addmm(head.b4, x, head.w4))
    return pose_from_head_outputs(outs[0], outs[1], outs[2], mean[:, 0, :])
