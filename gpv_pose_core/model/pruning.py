"""Narrower pose heads: keep each head's most important hidden channels of a trained network.

The three pose heads (``rot_green``, ``rot_red``, ``ts``) hold ~80 % of the network's arithmetic
(their first per-point layer, 1,289 -> 1,024 channels, and the second, 1,024 -> 256, at every
point). Two ways to narrow them to ``width`` hidden channels, everything else copied:

- :func:`prune_heads`: the channels :func:`head_channel_importance` ranks highest, the second
  layer's weights on them kept as they are. No data needed, but accuracy drops (measured on
  `fast`, hard split 10°5cm 81.2 -> 71.6 at 512 channels): a starting point for fine-tuning
  (``gpv-pose train --init fast --head-width 512``), not a model by itself.
- :func:`prune_heads_reconstructed`: channel pruning with least-squares reconstruction (He,
  Zhang and Sun 2017, "Channel pruning for accelerating very deep neural networks"; Luo et al.
  2017, ThiNet). Over calibration points (:func:`collect_head_statistics`: each head's hidden
  activations ``a = relu(bn1(conv1 x))`` and second-layer outputs ``y = conv2 a``, kept as
  sums of products, so any number of points fits in ``(H, H)`` memory), the channels are chosen
  by backward elimination, each time dropping the one whose loss the others can best make up
  for, and the second layer is refitted to reproduce ``y`` from the kept channels (ridge least
  squares; its bias absorbs the means). ``bn2`` and everything after it then see nearly what
  the full head gave them: no training needed (`gpv-pose prune`).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor

from gpv_pose_core.model.network import HEAD_WIDTH_STEP, GPVNet, PoseHead
from gpv_pose_core.model.ops.batch_norm_relu import batch_norm_relu
from gpv_pose_core.model.outputs import validate_inputs

__all__ = [
    "HeadReconstruction",
    "HeadStatistics",
    "collect_head_statistics",
    "head_channel_importance",
    "prune_heads",
    "prune_heads_reconstructed",
    "reconstruct_head",
]

#: The pose heads' module names under ``GPVNet.posenet``.
_HEADS = ("rot_green", "rot_red", "ts")


def head_channel_importance(head: PoseHead) -> Tensor:
    """``(H,)`` how much each hidden channel of ``head``'s first layer can move its second layer
    (eval mode): the channel's BatchNorm scale ``|gamma| / sqrt(running_var + eps)`` (the size of
    its normalised activation per unit of the first layer's output) times the norm of the second
    layer's weights on it."""
    bn = head.bn1
    if bn.running_var is None:
        raise ValueError("head_channel_importance: the head's bn1 keeps no running statistics")
    scale = bn.weight.detach().abs() / torch.sqrt(bn.running_var.detach() + bn.eps)
    return scale * head.conv2.weight.detach()[:, :, 0].norm(dim=0)


def prune_heads(network: GPVNet, width: int) -> GPVNet:
    """A copy of ``network`` whose three pose heads keep their ``width`` most important hidden
    channels (:func:`head_channel_importance`, in their original order); the encoder, the other
    heads and every other layer are copied unchanged. On ``network``'s device and dtype, in eval
    mode; ``width`` equal to ``network.head_width`` gives an exact copy.

    Raises:
        ValueError: ``width`` above ``network.head_width``, or not a positive multiple of
            ``HEAD_WIDTH_STEP``.
    """
    check_prune_width(network, width, "prune_heads")
    keeps = {name: torch.sort(torch.topk(head_channel_importance(getattr(network.posenet, name)),
                                         int(width)).indices).values for name in _HEADS}
    return _pruned_network(network, int(width), keeps, {})


def check_prune_width(network: GPVNet, width: int, caller: str) -> None:
    """Raise ``ValueError`` (naming ``caller``) unless ``width`` is a positive multiple of
    ``HEAD_WIDTH_STEP`` no wider than ``network``'s pose heads."""
    width = int(width)
    if width > network.head_width:
        raise ValueError(f"{caller}: width {width} exceeds the network's head width "
                         f"{network.head_width}; pruning only removes channels")
    if width < HEAD_WIDTH_STEP or width % HEAD_WIDTH_STEP:
        raise ValueError(f"{caller}: width must be a positive multiple of {HEAD_WIDTH_STEP}, "
                         f"got {width}")


def _pruned_network(network: GPVNet, width: int, keeps: Mapping[str, Tensor],
                    second_layers: Mapping[str, tuple[Tensor, Tensor]]) -> GPVNet:
    """``network`` with each head's hidden channels ``keeps[name]`` (ascending indices) and, where
    ``second_layers`` names the head, its conv2 ``(weight (256, width), bias (256,))`` replaced;
    elsewhere conv2's columns on the kept channels."""
    state = {key: value.detach().clone() for key, value in network.state_dict().items()}
    for name in _HEADS:
        keep = keeps[name].to(device=state[f"posenet.{name}.conv1.weight"].device)
        prefix = f"posenet.{name}."
        for key in ("conv1.weight", "conv1.bias", "bn1.weight", "bn1.bias", "bn1.running_mean",
                    "bn1.running_var"):
            state[prefix + key] = state[prefix + key].index_select(0, keep)
        if name in second_layers:
            weight, bias = second_layers[name]
            old = state[prefix + "conv2.weight"]
            state[prefix + "conv2.weight"] = weight.to(old)[:, :, None]
            state[prefix + "conv2.bias"] = bias.to(state[prefix + "conv2.bias"])
        else:
            state[prefix + "conv2.weight"] = state[prefix + "conv2.weight"].index_select(1, keep)
    reference = next(iter(network.parameters()))
    pruned = GPVNet(width).to(device=reference.device, dtype=reference.dtype)
    pruned.load_state_dict(state, strict=True)
    return pruned.eval()


@dataclass
class HeadStatistics:
    """Float64 sums over calibration rows (one row per point) of one pose head: its hidden
    activations ``a`` ``(H,)`` (``relu(bn1(conv1 x))``, eval mode) and second-layer outputs
    ``y`` ``(256,)`` (``conv2 a``, before ``bn2``). ``rows``: how many were added."""

    width: int
    outputs: int = 256
    rows: int = 0
    sum_hidden: Tensor = field(init=False)
    sum_output: Tensor = field(init=False)
    hidden_products: Tensor = field(init=False)  # (H, H) sum a a^T
    cross_products: Tensor = field(init=False)  # (H, 256) sum a y^T
    output_squares: Tensor = field(init=False)  # (256,) sum y * y

    def __post_init__(self) -> None:
        f64 = torch.float64
        self.sum_hidden = torch.zeros(self.width, dtype=f64)
        self.sum_output = torch.zeros(self.outputs, dtype=f64)
        self.hidden_products = torch.zeros(self.width, self.width, dtype=f64)
        self.cross_products = torch.zeros(self.width, self.outputs, dtype=f64)
        self.output_squares = torch.zeros(self.outputs, dtype=f64)

    def add(self, hidden: Tensor, output: Tensor) -> None:
        """Add rows: ``hidden`` ``(R, H)``, ``output`` ``(R, 256)`` (any float dtype; the
        products are taken in it and summed in float64)."""
        hidden, output = hidden.detach().cpu(), output.detach().cpu()
        self.rows += int(hidden.shape[0])
        self.sum_hidden += hidden.sum(0, dtype=torch.float64)
        self.sum_output += output.sum(0, dtype=torch.float64)
        self.hidden_products += (hidden.t() @ hidden).double()
        self.cross_products += (hidden.t() @ output).double()
        self.output_squares += (output * output).sum(0, dtype=torch.float64)

    def moments(self) -> tuple[Tensor, Tensor, Tensor, Tensor, float]:
        """``(mean a, mean y, cov(a, a) (H, H), cov(a, y) (H, 256), total variance of y)``."""
        if self.rows < 2:
            raise ValueError("HeadStatistics: fewer than 2 calibration rows")
        n = float(self.rows)
        mean_a, mean_y = self.sum_hidden / n, self.sum_output / n
        cov_aa = self.hidden_products / n - torch.outer(mean_a, mean_a)
        cov_ay = self.cross_products / n - torch.outer(mean_a, mean_y)
        variance = float((self.output_squares / n - mean_y * mean_y).sum())
        return mean_a, mean_y, cov_aa, cov_ay, variance


def collect_head_statistics(
    network: GPVNet,
    batches: Iterable[tuple[Tensor, Tensor]],
    seed: int = 0,
) -> dict[str, HeadStatistics]:
    """:class:`HeadStatistics` of the three pose heads over calibration batches.

    Args:
        network: the network to prune (run in eval mode here; its mode is restored after).
        batches: ``(points (B, N, 3) metres camera frame, category_index (B,))`` pairs, as
            ``GPVNet.forward`` takes them (e.g. objects of synthetic training scenes).
        seed: the seed of the encoder's two pooling draws (``torch.randperm``), drawn on a
            forked default generator (the caller's random state is left as it was).

    Returns:
        ``{"rot_green" | "rot_red" | "ts": HeadStatistics}``.
    """
    posenet = network.posenet
    stats = {name: HeadStatistics(network.head_width) for name in _HEADS}
    was_training = network.training
    network.eval()
    param = next(network.parameters())
    try:
        with torch.no_grad(), torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            for points, category_index in batches:
                validate_inputs(points, category_index)
                points = points.to(device=param.device, dtype=param.dtype)
                category_index = category_index.to(param.device)
                centred = points - points.mean(dim=1, keepdim=True)
                enc = posenet.face_recon.encode(centred)
                for name in _HEADS:
                    head: PoseHead = getattr(posenet, name)
                    first = posenet.head_first_layer(name, enc, centred, category_index)
                    hidden = batch_norm_relu(first.reshape(-1, first.shape[-1]), head.bn1)
                    output = F.linear(hidden, head.conv2.weight[:, :, 0], head.conv2.bias)
                    stats[name].add(hidden, output)
    finally:
        network.train(was_training)
    return stats


@dataclass(frozen=True)
class HeadReconstruction:
    """Result of :func:`reconstruct_head`: ``keep`` ``(width,)`` ascending hidden-channel
    indices, the refitted second layer ``weight`` ``(256, width)`` and ``bias`` ``(256,)``
    (float64), and the relative error ``E||y_hat - y||^2 / E||y - E y||^2`` on the calibration
    rows of the refitted layer (``error``) and of the kept columns unchanged
    (``plain_error``)."""

    keep: Tensor
    weight: Tensor
    bias: Tensor
    error: float
    plain_error: float


def reconstruct_head(
    statistics: HeadStatistics,
    second_weight: Tensor,
    second_bias: Tensor | None,
    width: int,
    ridge: float = 1e-3,
) -> HeadReconstruction:
    """Choose ``width`` hidden channels and refit the second layer to them (module docstring).

    Backward elimination: from all channels, repeatedly drop the one whose removal raises the
    least-squares error least; for the inverse ``P`` of the kept channels' (ridged) covariance
    and the solution ``B = P cov(a, y)`` that rise is ``||B_j||^2 / P_jj``, and ``P`` and ``B``
    are downdated in place of a new solve. Then ``weight = solve(cov_SS, cov_Sy)^T`` and ``bias =
    mean y - weight mean a_S``.

    Args:
        statistics: the head's :class:`HeadStatistics`.
        second_weight: ``(256, H)`` the head's conv2 weight (for ``plain_error``).
        second_bias: ``(256,)`` its bias (or None).
        width: channels to keep (1 .. H).
        ridge: added to the covariance's diagonal, times its mean diagonal (dead channels,
            whose activation is always 0, would make it singular).
    """
    mean_a, mean_y, cov_aa, cov_ay, variance = statistics.moments()
    hidden = cov_aa.shape[0]
    if not 1 <= width <= hidden:
        raise ValueError(f"reconstruct_head: width must be in 1..{hidden}, got {width}")
    if variance <= 0.0:
        raise ValueError("reconstruct_head: the second layer's outputs do not vary over the "
                         "calibration rows")
    scale = float(torch.diagonal(cov_aa).mean())
    ridged = cov_aa + ridge * max(scale, 1e-12) * torch.eye(hidden, dtype=cov_aa.dtype)
    keep = list(range(hidden))
    inverse = torch.linalg.inv(ridged)
    solution = inverse @ cov_ay
    while len(keep) > width:
        rise = (solution * solution).sum(1) / torch.diagonal(inverse)
        j = int(torch.argmin(rise))
        column = inverse[:, j : j + 1]
        solution = solution - column @ solution[j : j + 1] / inverse[j, j]
        inverse = inverse - column @ column.t() / inverse[j, j]
        rest = torch.ones(len(keep), dtype=torch.bool)
        rest[j] = False
        inverse, solution = inverse[rest][:, rest], solution[rest]
        del keep[j]
    kept = torch.tensor(keep, dtype=torch.long)
    sub = ridged[kept][:, kept]
    weight = torch.linalg.solve(sub, cov_ay[kept]).t()  # (256, width)
    bias = mean_y - weight @ mean_a[kept]

    def relative_error(w: Tensor, b: Tensor) -> float:
        # E||w a_S + b - y||^2 = tr(w C_SS w^T) - 2 tr(w C_Sy) + var(y) + ||w m_S + b - m_y||^2
        offset = w @ mean_a[kept] + b - mean_y
        value = (torch.trace(w @ cov_aa[kept][:, kept] @ w.t())
                 - 2.0 * torch.trace(w @ cov_ay[kept]) + variance + float(offset @ offset))
        return max(float(value), 0.0) / variance

    plain_w = second_weight.detach().double().cpu()[:, kept]
    plain_b = (torch.zeros_like(mean_y) if second_bias is None
               else second_bias.detach().double().cpu())
    return HeadReconstruction(kept, weight, bias, relative_error(weight, bias),
                              relative_error(plain_w, plain_b))


def prune_heads_reconstructed(
    network: GPVNet,
    width: int,
    statistics: Mapping[str, HeadStatistics],
    ridge: float = 1e-3,
) -> tuple[GPVNet, dict[str, HeadReconstruction]]:
    """A copy of ``network`` whose three pose heads keep ``width`` hidden channels chosen and
    compensated by :func:`reconstruct_head` on ``statistics`` (:func:`collect_head_statistics`
    of this network); everything else copied unchanged. On ``network``'s device and dtype, in
    eval mode. Returns the network and each head's :class:`HeadReconstruction`.

    Raises:
        ValueError: ``width`` above ``network.head_width`` or not a positive multiple of
            ``HEAD_WIDTH_STEP``; statistics missing a head or of another width.
    """
    check_prune_width(network, width, "prune_heads_reconstructed")
    results: dict[str, HeadReconstruction] = {}
    for name in _HEADS:
        if name not in statistics:
            raise ValueError(f"prune_heads_reconstructed: no statistics for head {name!r}")
        if statistics[name].width != network.head_width:
            raise ValueError(
                f"prune_heads_reconstructed: statistics of {name!r} are for "
                f"{statistics[name].width} hidden channels, the network has "
                f"{network.head_width}")
        head: PoseHead = getattr(network.posenet, name)
        results[name] = reconstruct_head(statistics[name], head.conv2.weight[:, :, 0],
                                         head.conv2.bias, int(width), ridge)
    pruned = _pruned_network(network, int(width), {n: r.keep for n, r in results.items()},
                             {n: (r.weight, r.bias) for n, r in results.items()})
    return pruned, results
