"""The fast inference path of the check networks (:class:`~.heading_net.HeadingNet`,
:class:`~.up_net.UpNet`): their eval-mode computation with BatchNorm folded into the layers.

Each network is a PointNet: per-point layers ``x @ W + b`` with ReLU (``pointnet_layers``), a
max over each cloud's points, two dense layers. Here, once per network (cached on the module,
rebuilt when its tensors change):

- every eval-mode BatchNorm is folded into the layer before it (``fast_path``'s folding);
- ``precision="fp32"``: the per-point layers are ``torch.addmm`` + ReLU over all clouds'
  points at once, equal to the module's forward to float rounding;
- ``precision="int8"``: the first layer (3 inputs) stays fp32, the middle ones are int8
  products (``gcn3d_kernels.i8_matmul``), and the last two per-point layers with the max over
  points are one native loop (``gcn3d_kernels.i8_heads``: 7-bit weights per output channel, 7-bit
  activations per point, exact int32 sums) that never writes the last layer's ``(N, C)``
  activations. The last layer's bias and ReLU come after the max (``max_n ReLU(z_n + b) =
  ReLU(max_n z_n + b)``: both are increasing). Networks whose widths the kernel cannot take
  (fewer than three per-point layers, widths not multiples of 4 / 16) run the fp32 path.

The dense layers after the max are fp32 in both. The modules themselves stay the reference
(training, and the tests of this path).
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gpv_pose_core.model.fast_path import _cache_key, _fold
from gpv_pose_core.model.heading_net import HeadingNet
from gpv_pose_core.model.ops import gcn3d_kernels
from gpv_pose_core.model.up_net import UpNet

__all__ = ["CheckPrecision", "check_forward", "int8_applies"]

#: The precisions of :func:`check_forward`.
CheckPrecision = Literal["fp32", "int8"]


class _Int8Trunk(NamedTuple):
    """The per-point layers after the first in int8: the middle ones for ``i8_matmul`` with
    their fp32 biases, the last two for ``i8_heads`` (``last_bias`` added after the max)."""

    middle: tuple[tuple[gcn3d_kernels.I8Weights, Tensor], ...]
    hidden: gcn3d_kernels.I8Weights
    hidden_bias: Tensor  # (1, H)
    last: gcn3d_kernels.I8Heads
    last_bias: Tensor  # (C,)


class _FoldedCheckNet(NamedTuple):
    key: tuple[object, ...]
    layers: tuple[tuple[Tensor, Tensor], ...]  # per-point (W (Cin, Cout), b (Cout,)), folded
    dense: tuple[Tensor, Tensor]  # the first dense layer with its BN folded, (C, H), (H,)
    out: tuple[Tensor, Tensor]  # the last dense layer, (H, outputs), (outputs,)
    int8: _Int8Trunk | None


def int8_applies(widths: tuple[int, ...]) -> bool:
    """Whether per-point layers of these widths take the int8 path (else fp32, module
    docstring): three or more layers, the inputs of every int8 product a multiple of 4
    channels, the last layer a multiple of 16."""
    return len(widths) >= 3 and all(w % 4 == 0 for w in widths[:-1]) and widths[-1] % 16 == 0


def _int8_trunk(layers: tuple[tuple[Tensor, Tensor], ...]) -> _Int8Trunk:
    middle = tuple((gcn3d_kernels.i8_quantize_weights(w), b) for w, b in layers[1:-2])
    hidden_w, hidden_b = layers[-2]
    last_w, last_b = layers[-1]
    return _Int8Trunk(
        middle=middle,
        hidden=gcn3d_kernels.i8_quantize_weights(hidden_w),
        hidden_bias=hidden_b[None].contiguous(),
        last=gcn3d_kernels.i8_stack_heads((gcn3d_kernels.i8_quantize_weights(last_w),)),
        last_bias=last_b,
    )


def _build(network: HeadingNet | UpNet, key: tuple[object, ...]) -> _FoldedCheckNet:
    modules = list(network.points)
    layers = []
    for index in range(0, len(modules), 3):  # Conv1d, BatchNorm1d, ReLU per width
        conv, bn = modules[index], modules[index + 1]
        if not isinstance(conv, nn.Conv1d) or not isinstance(bn, nn.BatchNorm1d):
            raise TypeError(f"check_forward: unexpected per-point layers {modules[index:]}")
        w, b = _fold(conv, bn)
        layers.append((w.float(), b.float()))
    first, norm, last = network.head[0], network.head[1], network.head[-1]
    if not (isinstance(first, nn.Linear) and isinstance(norm, nn.BatchNorm1d)
            and isinstance(last, nn.Linear)):
        raise TypeError(f"check_forward: unexpected dense layers {network.head}")
    dense = _fold(first, norm)
    out = _fold(last, None)
    folded = tuple(layers)
    return _FoldedCheckNet(
        key=key, layers=folded, dense=dense, out=out,
        int8=_int8_trunk(folded) if int8_applies(network.widths) else None)


def _folded(network: HeadingNet | UpNet) -> _FoldedCheckNet:
    key = _cache_key(network)
    cached = getattr(network, "_check_cache", None)
    if isinstance(cached, _FoldedCheckNet) and cached.key == key:
        return cached
    built = _build(network, key)
    network._check_cache = built  # type: ignore[assignment]
    return built


def _pooled_fp32(folded: _FoldedCheckNet, rows: Tensor, batch: int) -> Tensor:
    x = rows
    for w, b in folded.layers:
        x = torch.addmm(b, x, w).relu_()
    return x.view(batch, -1, x.shape[1]).amax(dim=1)


def _pooled_int8(folded: _FoldedCheckNet, trunk: _Int8Trunk, rows: Tensor, batch: int) -> Tensor:
    w0, b0 = folded.layers[0]
    x = torch.addmm(b0, rows, w0).relu_()
    for weights, bias in trunk.middle:
        xq, sx = gcn3d_kernels.i8_quantize_rows(x)
        x = gcn3d_kernels.i8_matmul(xq, sx, weights).add_(bias).relu_()
    xq, sx = gcn3d_kernels.i8_quantize_rows(x)
    m = xq.shape[0]
    hidden = trunk.hidden.q.shape[1]
    row = torch.zeros(m, dtype=torch.long)
    pooled = gcn3d_kernels.i8_heads(
        xq, sx, trunk.hidden, x.new_zeros(m, 3), x.new_zeros(3, hidden), trunk.hidden_bias,
        row, x.new_zeros(1, hidden), row, trunk.last, m // batch)[0]
    return pooled.add_(trunk.last_bias).relu_()


def check_forward(network: HeadingNet | UpNet, points_obj: Tensor,
                  precision: CheckPrecision = "fp32") -> Tensor:
    """The eval-mode output of a check network on ``points_obj`` ``(B, N, 3)`` (its input,
    ``refinement.heading.heading_input``): a :class:`HeadingNet`'s logits ``(B, bins)``, an
    :class:`UpNet`'s unit vectors ``(B, 3)``; fp32 on the CPU, without gradients.

    ``precision``: ``"fp32"`` (equal to ``network(points_obj)`` in eval mode to float rounding)
    or ``"int8"`` (module docstring; the fp32 path for widths it cannot take).

    Raises:
        ValueError: points not ``(B, N, 3)`` with ``B, N >= 1``, or another precision.
    """
    if precision not in ("fp32", "int8"):
        raise ValueError(f"check_forward: precision must be 'fp32' or 'int8', got {precision!r}")
    if points_obj.dim() != 3 or points_obj.shape[-1] != 3 or 0 in points_obj.shape:
        raise ValueError(
            f"check_forward: points must be (B, N, 3) with B, N >= 1, got "
            f"{tuple(points_obj.shape)}")
    with torch.inference_mode():
        folded = _folded(network)
        batch = points_obj.shape[0]
        rows = points_obj.detach().to("cpu", torch.float32).reshape(-1, 3).contiguous()
        if precision == "int8" and folded.int8 is not None:
            pooled = _pooled_int8(folded, folded.int8, rows, batch)
        else:
            pooled = _pooled_fp32(folded, rows, batch)
        hidden = torch.addmm(folded.dense[1], pooled, folded.dense[0]).relu_()
        out = torch.addmm(folded.out[1], hidden, folded.out[0])
        if isinstance(network, UpNet):
            out = F.normalize(out + network.get_buffer("upright").to(out), dim=-1)
        return out
