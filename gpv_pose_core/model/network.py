"""The GPV-Pose network (``GPVNet``): 3D-GCN encoder, pose heads, reconstruction and face voting.

The module tree mirrors the authors' release so that their ``.pth`` state dicts load with
``strict=True``: ``GPVNet.posenet`` holds ``rot_green``, ``rot_red``, ``face_recon`` and ``ts``
(REFERENCE §3; keys in ``official-state-dict.txt``).

Inputs are points ``(B, N, 3)`` in metres in the camera frame and the zero-based category index
``(B,)`` (NOCS id - 1). Everything inside the encoder sees the points minus their mean.

Two forward paths:

- ``GPVNet.forward`` is the authors' full forward (all heads), returning ``GPVOutput``.
- ``GPVNet.forward_pose`` computes only the pose outputs (``PoseOutput``) with a restructured,
  inference-only computation (``fast_path.fast_pose``: fused weights, native kernels). It
  draws the same two ``torch.randperm`` as ``forward`` in the same order, so with the same
  random state and in fp32 its pose fields equal ``forward``'s to float tolerance.

Sizes, the output types and the input checks are in ``outputs`` (re-exported here).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gpv_pose_core.model.fast_path import fast_pose
from gpv_pose_core.model.ops import gcn3d
from gpv_pose_core.model.ops.batch_norm_relu import batch_norm_relu
from gpv_pose_core.model.ops.row_pair_sum import row_pair_sum
from gpv_pose_core.model.outputs import (
    FEATURE_CHANNELS,
    MIN_POINTS,
    NEIGHBOR_NUM,
    NUM_CATEGORIES,
    NUM_POINTS,
    SUPPORT_NUM,
    GPVOutput,
    NetworkInputError,
    PoseOutput,
    pose_from_head_outputs,
    validate_inputs,
)

__all__ = [
    "HEAD_WIDTH",
    "HEAD_WIDTH_STEP",
    "NUM_CATEGORIES",
    "NUM_POINTS",
    "MIN_POINTS",
    "NetworkInputError",
    "GPVOutput",
    "PoseOutput",
    "PoseHead",
    "FaceRecon",
    "PoseNet",
    "GPVNet",
]


#: Hidden channels of each pose head's first per-point layer in the authors' network.
HEAD_WIDTH = 1024
#: A pruned head's width is a multiple of this (the int8 and AMX kernels' column blocks).
HEAD_WIDTH_STEP = 32


class PoseHead(nn.Module):
    """Per-point MLP, max over points, MLP: ``(B, in_channels, N) -> (B, out_channels)``.

    Conv1d->``hidden`` BN ReLU, Conv1d->256 BN ReLU, max over points, Conv1d->256 BN ReLU,
    Dropout(0.2), Conv1d->out_channels (the authors' ``Rot_green``/``Rot_red``/``Pose_Ts``,
    whose ``hidden`` is :data:`HEAD_WIDTH`; a narrower head is a pruned one, see
    ``gpv_pose_core.model.pruning``).
    """

    def __init__(self, in_channels: int, out_channels: int, hidden: int = HEAD_WIDTH) -> None:
        super().__init__()
        self.conv1 = nn.Conv1d(in_channels, hidden, 1)
        self.conv2 = nn.Conv1d(hidden, 256, 1)
        self.conv3 = nn.Conv1d(256, 256, 1)
        self.conv4 = nn.Conv1d(256, out_channels, 1)
        self.drop1 = nn.Dropout(0.2)
        self.bn1 = nn.BatchNorm1d(hidden)
        self.bn2 = nn.BatchNorm1d(256)
        self.bn3 = nn.BatchNorm1d(256)

    def forward(self, x: Tensor) -> Tensor:
        """Args: x ``(B, in_channels, N)``. Returns ``(B, out_channels)``."""
        x = F.relu(self.bn1(self.conv1(x)))
        x = F.relu(self.bn2(self.conv2(x)))
        x = torch.max(x, 2, keepdim=True)[0]
        x = F.relu(self.bn3(self.conv3(x)))
        x = self.drop1(x)
        return self.conv4(x).squeeze(2)

    def forward_after_conv1(self, first: Tensor) -> Tensor:
        """The head from ``conv1``'s output on, in row layout.

        Args:
            first: ``(B, N, hidden)`` the first 1x1 convolution's output (before ``bn1``).

        Returns ``(B, out_channels)``, what ``forward`` returns for the same input: BatchNorm
        over the ``B * N`` rows takes the same statistics as over ``(B, C, N)``.
        """
        batch, count, width = first.shape
        x = batch_norm_relu(first.reshape(batch * count, width), self.bn1)
        x = batch_norm_relu(_pointwise(self.conv2, x), self.bn2)
        x = x.view(batch, count, -1).max(dim=1)[0]
        x = batch_norm_relu(_pointwise(self.conv3, x), self.bn3)
        x = self.drop1(x)
        return _pointwise(self.conv4, x)


def _pointwise(conv: nn.Conv1d, rows: Tensor) -> Tensor:
    """A 1x1 ``Conv1d`` applied to rows ``(R, Cin) -> (R, Cout)`` (a matrix product)."""
    return F.linear(rows, conv.weight[:, :, 0], conv.bias)


def _pointwise_layers(layers: nn.Sequential, rows: Tensor, start: int = 0) -> Tensor:
    """Conv1d(1x1) / BatchNorm1d / ReLU layers from ``start`` on, applied to rows ``(R, C)``
    (a BatchNorm1d followed by a ReLU as one ``batch_norm_relu``)."""
    todo = list(layers)[start:]
    i = 0
    while i < len(todo):
        layer = todo[i]
        if isinstance(layer, nn.Conv1d):
            rows = _pointwise(layer, rows)
        elif (isinstance(layer, nn.BatchNorm1d) and i + 1 < len(todo)
              and isinstance(todo[i + 1], nn.ReLU)):
            rows = batch_norm_relu(rows, layer)
            i += 1
        else:
            rows = layer(rows)
        i += 1
    return rows


def _first_conv(layers: nn.Sequential) -> nn.Conv1d:
    first = layers[0]
    if not isinstance(first, nn.Conv1d):
        raise TypeError(f"expected a Conv1d first layer, got {type(first).__name__}")
    return first


def factored_first_layer(
    conv: nn.Conv1d, enc: EncoderFeatures, category_index: Tensor, centred: Tensor | None = None
) -> Tensor:
    """A 1x1 convolution over the per-point feature (``FaceRecon.point_features``, plus the
    centred points for ``ts``), ``(B, N, Cout)``, computed from the feature's parts.

    The level-1 (f2, f3) and level-2 (f4) parts are copies of a pooled vertex's features, so
    their products are taken at the N / 4 and N / 16 vertices; the one-hot part is one weight
    column per object, added to the level-2 rows (each point takes exactly one of its object's).
    Each point's two coarse rows are then summed in one pass (``row_pair_sum``) and the
    per-point product is accumulated onto that sum in place (``addmm_``): one full-size
    ``(B * N, Cout)`` tensor is written instead of five, forward, and two full-size gradient
    passes are saved backward. The same sums as the convolution over the concatenated
    feature, in another order (float rounding), at about a third of the multiply-adds.
    """
    weight = conv.weight.flatten(1)  # (Cout, Cin)
    batch, count, _ = enc.f0.shape
    out_channels = weight.shape[0]
    # One split (its backward writes the weight gradient once) rather than five slices (each
    # slice's backward zero-fills a full-size gradient and adds it up).
    w_f01, w_f23, w_f4, w_one_hot, w_centred = weight.split(
        [256, 512, 512, FEATURE_CHANNELS - 1280, weight.shape[1] - FEATURE_CHANNELS], dim=1
    )
    per_object = w_one_hot.t().index_select(0, category_index.long())
    if conv.bias is not None:
        per_object = per_object + conv.bias  # (B, Cout)
    level_1 = _level_1_features(enc) @ w_f23.t()  # (B, N1, Cout)
    level_2 = enc.f4 @ w_f4.t() + per_object.unsqueeze(1)  # (B, N2, Cout)
    table = torch.cat([level_1.reshape(-1, out_channels), level_2.reshape(-1, out_channels)])
    out = row_pair_sum(table, _coarse_rows(enc))  # (B * N, Cout)
    if centred is None:
        return out.addmm_(_point_rows(enc), w_f01.t()).view(batch, count, out_channels)
    rows = torch.cat([enc.f0, enc.f1, centred], dim=2).reshape(batch * count, -1)
    w_point = torch.cat([w_f01, w_centred], dim=1)
    return out.addmm_(rows, w_point.t()).view(batch, count, out_channels)


def _point_rows(enc: EncoderFeatures) -> Tensor:
    """``(B * N, 256)``: f0 and f1 side by side, one row per point."""
    if enc.point_rows is not None:
        return enc.point_rows
    return torch.cat([enc.f0, enc.f1], dim=2).reshape(-1, 256)


def _level_1_features(enc: EncoderFeatures) -> Tensor:
    """``(B, N1, 512)``: f2 and f3 side by side."""
    if enc.level_1 is not None:
        return enc.level_1
    return torch.cat([enc.f2, enc.f3], dim=2)


def _coarse_rows(enc: EncoderFeatures) -> Tensor:
    """``(B * N, 2)`` rows of each point's level-1 and level-2 vertex in the table
    ``[level_1 (B * N1 rows); level_2 (B * N2 rows)]`` of ``factored_first_layer``."""
    if enc.coarse_rows is not None:
        return enc.coarse_rows
    batch, count = enc.nearest_1.shape
    v1, v2 = enc.f2.shape[1], enc.f4.shape[1]
    offsets = torch.arange(batch, device=enc.nearest_1.device).view(batch, 1)
    row_1 = enc.nearest_1 + offsets * v1
    row_2 = enc.nearest_2 + offsets * v2 + batch * v1
    return torch.stack([row_1.reshape(-1), row_2.reshape(-1)], dim=1)


def _one_hot(category_index: Tensor, dtype: torch.dtype) -> Tensor:
    return F.one_hot(category_index.long(), NUM_CATEGORIES).to(dtype)


class EncoderFeatures(NamedTuple):
    """Intermediate encoder results of ``FaceRecon.encode`` (centred points)."""

    f0: Tensor  # (B, N, 128)
    f1: Tensor  # (B, N, 128)
    f2: Tensor  # (B, N1, 256) at pooled level 1
    f3: Tensor  # (B, N1, 256)
    f4: Tensor  # (B, N2, 512) at pooled level 2
    nearest_1: Tensor  # (B, N) index of each point's nearest level-1 vertex
    nearest_2: Tensor  # (B, N) index of each point's nearest level-2 vertex
    # The four heads' first layers (``factored_first_layer``) share these, made once by
    # ``FaceRecon.encode`` (None: each layer makes its own).
    point_rows: Tensor | None = None  # (B * N, 256) f0 | f1
    level_1: Tensor | None = None  # (B, N1, 512) f2 | f3
    coarse_rows: Tensor | None = None  # (B * N, 2) long, see _coarse_rows


class FaceRecon(nn.Module):
    """3D-GCN encoder plus the reconstruction and face-voting heads (the authors' ``FaceRecon``).

    The parameter names (``conv_0`` .. ``conv_4``, ``bn1`` .. ``bn3``, ``conv1d_block``,
    ``recon_head``, ``face_head``) are those of the release.
    """

    def __init__(self) -> None:
        super().__init__()
        self.neighbor_num = NEIGHBOR_NUM
        self.support_num = SUPPORT_NUM
        self.conv_0 = gcn3d.SurfaceConv(128, SUPPORT_NUM)
        self.conv_1 = gcn3d.GraphConv(128, 128, SUPPORT_NUM)
        self.pool_1 = gcn3d.GraphPool()
        self.conv_2 = gcn3d.GraphConv(128, 256, SUPPORT_NUM)
        self.conv_3 = gcn3d.GraphConv(256, 256, SUPPORT_NUM)
        self.pool_2 = gcn3d.GraphPool()
        self.conv_4 = gcn3d.GraphConv(256, 512, SUPPORT_NUM)
        self.bn1 = nn.BatchNorm1d(128)
        self.bn2 = nn.BatchNorm1d(256)
        self.bn3 = nn.BatchNorm1d(256)
        self.conv1d_block = nn.Sequential(
            nn.Conv1d(FEATURE_CHANNELS, 512, 1),
            nn.BatchNorm1d(512),
            nn.ReLU(inplace=True),
            nn.Conv1d(512, 512, 1),
            nn.BatchNorm1d(512),
            nn.ReLU(inplace=True),
            nn.Conv1d(512, 256, 1),
            nn.BatchNorm1d(256),
            nn.ReLU(inplace=True),
        )
        self.recon_head = nn.Sequential(
            nn.Conv1d(256, 128, 1),
            nn.BatchNorm1d(128),
            nn.ReLU(inplace=True),
            nn.Conv1d(128, 3, 1),
        )
        self.face_head = nn.Sequential(
            nn.Conv1d(512 + 256 + 3, 512, 1),
            nn.BatchNorm1d(512),
            nn.ReLU(inplace=True),
            nn.Conv1d(512, 256, 1),
            nn.BatchNorm1d(256),
            nn.ReLU(inplace=True),
            nn.Conv1d(256, 128, 1),
            nn.BatchNorm1d(128),
            nn.ReLU(inplace=True),
            nn.Conv1d(128, 6 * 5, 1),
        )

    @staticmethod
    def _bn_relu(bn: nn.BatchNorm1d, x: Tensor) -> Tensor:
        """ReLU(BatchNorm) over the channels of a ``(B, N, C)`` tensor (as rows)."""
        batch, count, width = x.shape
        return batch_norm_relu(x.reshape(batch * count, width), bn).view(batch, count, width)

    def encode(self, points: Tensor) -> EncoderFeatures:
        """Run the 3D-GCN encoder on centred points ``(B, N, 3)``; draws pool_1 then pool_2."""
        index = gcn3d.neighbor_indices(points, self.neighbor_num)
        f0 = F.relu(self.conv_0(index, points))
        f1 = self._bn_relu(self.bn1, self.conv_1(index, points, f0))
        v1, p1 = self.pool_1(points, f1)
        index = gcn3d.neighbor_indices(v1, min(self.neighbor_num, v1.shape[1] // 8))
        f2 = self._bn_relu(self.bn2, self.conv_2(index, v1, p1))
        f3 = self._bn_relu(self.bn3, self.conv_3(index, v1, f2))
        v2, p2 = self.pool_2(v1, f3)
        index = gcn3d.neighbor_indices(v2, min(self.neighbor_num, v2.shape[1] // 8))
        f4 = self.conv_4(index, v2, p2)
        enc = EncoderFeatures(
            f0=f0,
            f1=f1,
            f2=f2,
            f3=f3,
            f4=f4,
            nearest_1=gcn3d.nearest_indices(points, v1),
            nearest_2=gcn3d.nearest_indices(points, v2),
        )
        return enc._replace(
            point_rows=_point_rows(enc), level_1=_level_1_features(enc),
            coarse_rows=_coarse_rows(enc),
        )

    @staticmethod
    def point_features(enc: EncoderFeatures, category_index: Tensor) -> Tensor:
        """Per-point feature ``(B, N, 1286)``: f0, f1, f2, f3, f4 (upsampled), one-hot."""
        batch, count, _ = enc.f0.shape
        one_hot = _one_hot(category_index, enc.f0.dtype).unsqueeze(1).expand(batch, count, -1)
        return torch.cat(
            [
                enc.f0,
                enc.f1,
                gcn3d.gather_rows(enc.f2, enc.nearest_1),
                gcn3d.gather_rows(enc.f3, enc.nearest_1),
                gcn3d.gather_rows(enc.f4, enc.nearest_2),
                one_hot,
            ],
            dim=2,
        )

    def forward(
        self, points: Tensor, category_index: Tensor
    ) -> tuple[Tensor, Tensor, EncoderFeatures]:
        """Args: centred points ``(B, N, 3)``, category index ``(B,)``.

        Returns recon ``(B, N, 3)`` (centred), raw face output ``(B, N, 30)`` and the encoder
        features (the per-point feature is ``point_features`` of them).
        """
        enc = self.encode(points)
        return (*self.heads(enc, points, category_index), enc)

    def heads(
        self, enc: EncoderFeatures, points: Tensor, category_index: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Reconstruction ``(B, N, 3)`` (centred) and raw face output ``(B, N, 30)``.

        The authors' Conv1d stacks, run on ``(B * N, C)`` rows: the first layer from the
        feature's parts (``factored_first_layer``), and the face head's first layer with the
        global feature's product taken once per object.
        """
        batch, count, _ = points.shape
        first = factored_first_layer(_first_conv(self.conv1d_block), enc, category_index)
        h = _pointwise_layers(self.conv1d_block, first.reshape(batch * count, -1), start=1)
        recon = _pointwise_layers(self.recon_head, h)
        face_conv = _first_conv(self.face_head)
        # (512, 512 | 256 + 3): the global feature's columns, then h's and the points'
        w_global, w_point = face_conv.weight.flatten(1).split([512, 256 + 3], dim=1)
        global_feat = enc.f4.max(dim=1)[0]  # (B, 512)
        per_object = global_feat @ w_global.t()
        if face_conv.bias is not None:
            per_object = per_object + face_conv.bias
        # per-object rows, then the per-point product accumulated onto them in place
        face_first = per_object.repeat_interleave(count, dim=0).addmm_(
            torch.cat([h, points.reshape(batch * count, 3)], dim=1), w_point.t()
        )
        face = _pointwise_layers(self.face_head, face_first, start=1)
        return recon.view(batch, count, 3), face.view(batch, count, -1)


class PoseNet(nn.Module):
    """The authors' ``PoseNet9D``: children ``rot_green``, ``rot_red``, ``face_recon``, ``ts``
    (the three pose heads ``head_width`` hidden channels wide)."""

    def __init__(self, head_width: int = HEAD_WIDTH) -> None:
        super().__init__()
        self.rot_green = PoseHead(FEATURE_CHANNELS, 4, head_width)
        self.rot_red = PoseHead(FEATURE_CHANNELS, 4, head_width)
        self.face_recon = FaceRecon()
        self.ts = PoseHead(FEATURE_CHANNELS + 3, 6, head_width)

    def head_first_layer(
        self, name: str, enc: EncoderFeatures, centred: Tensor, category_index: Tensor
    ) -> Tensor:
        """``(B, N, hidden)`` the first 1x1 convolution of pose head ``name`` (``rot_green``,
        ``rot_red``, ``ts``) on the per-point feature of ``enc`` (``ts`` also sees the centred
        points ``(B, N, 3)``), from the feature's parts (``factored_first_layer``)."""
        head: PoseHead = getattr(self, name)
        return factored_first_layer(head.conv1, enc, category_index,
                                    centred if name == "ts" else None)

    def pose_heads(
        self, enc: EncoderFeatures, centred: Tensor, category_index: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Raw outputs ``(B, 4), (B, 4), (B, 6)`` of ``rot_green``, ``rot_red`` and ``ts``
        (:meth:`head_first_layer`, then the rest of each head)."""
        green, red, ts = (
            getattr(self, name).forward_after_conv1(
                self.head_first_layer(name, enc, centred, category_index))
            for name in ("rot_green", "rot_red", "ts")
        )
        return green, red, ts

    def forward(self, points: Tensor, category_index: Tensor) -> GPVOutput:
        """Full forward; see ``GPVNet.forward``."""
        batch, count, _ = points.shape
        mean = points.mean(dim=1, keepdim=True)
        centred = points - mean
        recon, face, enc = self.face_recon(centred, category_index)
        face_normal = face[:, :, :18].reshape(batch, count, 6, 3)
        face_normal = face_normal / torch.norm(face_normal, dim=-1, keepdim=True)
        green, red, ts = self.pose_heads(enc, centred, category_index)
        return GPVOutput(
            *pose_from_head_outputs(green, red, ts, mean[:, 0, :]),
            recon=recon + mean,
            face_normal=face_normal,
            face_distance=face[:, :, 18:24],
            face_confidence=torch.sigmoid(face[:, :, 24:]),
        )


class GPVNet(nn.Module):
    """GPV-Pose: points ``(B, N, 3)`` m camera frame + category index ``(B,)`` -> pose and more.

    The only child is ``posenet`` (``PoseNet``), so ``state_dict()`` keys are exactly the
    ``posenet.*`` keys of the authors' checkpoints. ``head_width``: hidden channels of the
    three pose heads (the authors' 1024; a pruned network has fewer, same keys, narrower
    tensors).

    ``forward_pose`` keeps a cache of fused, BN-folded weights. It is built lazily on the first
    ``forward_pose`` call in eval mode and dropped whenever ``train()``/``eval()`` is called,
    ``load_state_dict`` runs, or any parameter/buffer changes version, device or dtype (checked
    on every call), so it never goes stale. On CPU in fp32/bf16 it uses small fused C kernels
    compiled at first use (``gcn3d_kernels.native_kernels``; ``GPV_POSE_NATIVE_KERNELS=0`` disables
    them, and without a C compiler the torch implementation runs).
    """

    def __init__(self, head_width: int = HEAD_WIDTH) -> None:
        super().__init__()
        if int(head_width) < HEAD_WIDTH_STEP or int(head_width) % HEAD_WIDTH_STEP:
            raise ValueError(f"head_width must be a positive multiple of {HEAD_WIDTH_STEP} "
                             f"(the fast path's kernels take columns in blocks), got {head_width}")
        self.posenet = PoseNet(int(head_width))
        self._fast_cache: object | None = None

    @property
    def head_width(self) -> int:
        """Hidden channels of each pose head's first per-point layer (:data:`HEAD_WIDTH` in the
        authors' network; fewer in a pruned one)."""
        return int(self.posenet.rot_green.conv1.out_channels)

    def forward(self, points: Tensor, category_index: Tensor) -> GPVOutput:
        """The authors' full forward.

        Args:
            points: ``(B, N, 3)`` float, metres, camera frame (N = 1028 in the release).
            category_index: ``(B,)`` long, zero-based category (NOCS id - 1).

        Returns:
            ``GPVOutput``. Draws ``torch.randperm`` twice (pool_1, pool_2) on the default
            CPU generator.

        Raises:
            NetworkInputError: wrong shapes, dtypes or category indices.
        """
        validate_inputs(points, category_index)
        return self.posenet(points, category_index)

    def forward_pose(
        self, points: Tensor, category_index: Tensor, precision: str = "fp32",
        generator: torch.Generator | None = None,
    ) -> PoseOutput:
        """Pose outputs only, on the fast inference path (eval mode; no gradients needed).

        Same arguments, random draws and pose meanings as ``forward``; with the same random
        state its fp32 outputs equal ``forward``'s pose fields to float rounding.

        Args:
            points: ``(B, N, 3)`` float, metres, camera frame, on the network's device; cast
                to the network's dtype for the computation, outputs in the points' dtype.
            category_index: ``(B,)`` long, zero-based category.
            precision: ``"fp32"`` (everything in the network's dtype) or ``"bf16"`` (the
                heads' per-point first- and second-layer products in bfloat16 with fp32 sums;
                the level-2 first-layer term, kNN and graph convolutions stay in the
                network's dtype, and each head's max over points is recomputed in fp32 at the
                candidate points the bf16 products nominate; see the module's notes) or
                ``"int8"`` (the heads' per-point layers in int8: 7-bit activations with a scale
                per row, 7-bit weights with a scale per column, exact int32 sums; everything
                else fp32; ``gcn3d_kernels.i8_heads``).
            generator: the CPU generator of the two pooling draws (``torch.randperm``);
                None: torch's default CPU generator, as ``forward``. A generator of its own
                per caller makes seeded calls from several threads reproducible.

        In training mode it returns the pose fields of the straightforward computation
        (BatchNorm then uses, and updates, batch statistics as in ``forward``). Runs without
        autograd. The fused weights are cached on the module (see the class docstring).

        Raises:
            NetworkInputError: wrong shapes, dtypes, device, category indices or precision.
        """
        validate_inputs(points, category_index)
        if precision not in ("fp32", "bf16", "int8"):
            raise NetworkInputError(
                f"precision must be 'fp32', 'bf16' or 'int8', got {precision!r}")
        param = next(self.parameters())
        if points.device != param.device:
            raise NetworkInputError(
                f"points are on {points.device} but the network is on {param.device}; "
                "move one of them"
            )
        in_dtype = points.dtype
        points = points.to(param.dtype)
        category_index = category_index.to(points.device)
        with torch.no_grad():
            if not self.training:
                out = fast_pose(self, points, category_index, precision, generator)
            elif generator is None:
                out = reference_pose(self, points, category_index)
            else:  # the pooling layers draw on the default generator: lend it this state
                with torch.random.fork_rng(devices=[]):
                    torch.default_generator.set_state(generator.get_state())
                    out = reference_pose(self, points, category_index)
                    generator.set_state(torch.default_generator.get_state())
        if in_dtype != param.dtype:
            out = PoseOutput(*(t.to(in_dtype) for t in out))
        return out

    def train(self, mode: bool = True) -> GPVNet:
        """Switch mode; also drops the fast path's cached fused weights."""
        self._fast_cache = None
        return super().train(mode)

    def _load_from_state_dict(self, *args, **kwargs) -> None:  # type: ignore[no-untyped-def]
        self._fast_cache = None
        super()._load_from_state_dict(*args, **kwargs)


def reference_pose(net: GPVNet, points: Tensor, category_index: Tensor) -> PoseOutput:
    """Pose fields of the straightforward computation (no recon / face heads)."""
    posenet = net.posenet
    mean = points.mean(dim=1, keepdim=True)
    centred = points - mean
    enc = posenet.face_recon.encode(centred)
    green, red, ts = posenet.pose_heads(enc, centred, category_index)
    return pose_from_head_outputs(green, red, ts, mean[:, 0, :])
