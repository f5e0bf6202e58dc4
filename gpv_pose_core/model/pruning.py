"""Narrower pose heads: keep each head's most important hidden channels of a trained network.

The three pose heads (``rot_green``, ``rot_red``, ``ts``) hold ~80 % of the network's arithmetic
(their first per-point layer, 1,289 -> 1,024 channels, and the second, 1,024 -> 256, at every
point). :func:`prune_heads` builds a network whose heads keep ``width`` of those hidden channels,
chosen per head by :func:`head_channel_importance`, everything else copied. Pruned without
training, accuracy drops (measured on `fast`, hard split 10°5cm 81.2 -> 71.6 at 512 channels):
the pruned network is a starting point for fine-tuning (``gpv-pose train --init fast --set
head_width=512``), not a model by itself.
"""

from __future__ import annotations

import torch
from torch import Tensor

from gpv_pose_core.model.network import HEAD_WIDTH_STEP, GPVNet, PoseHead

__all__ = ["head_channel_importance", "prune_heads"]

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
    width = int(width)
    if width > network.head_width:
        raise ValueError(f"prune_heads: width {width} exceeds the network's head width "
                         f"{network.head_width}; pruning only removes channels")
    if width < HEAD_WIDTH_STEP or width % HEAD_WIDTH_STEP:
        raise ValueError(f"prune_heads: width must be a positive multiple of {HEAD_WIDTH_STEP}, "
                         f"got {width}")
    state = {key: value.detach().clone() for key, value in network.state_dict().items()}
    for name in _HEADS:
        head = getattr(network.posenet, name)
        keep = torch.sort(torch.topk(head_channel_importance(head), width).indices).values
        prefix = f"posenet.{name}."
        for key in ("conv1.weight", "conv1.bias", "bn1.weight", "bn1.bias", "bn1.running_mean",
                    "bn1.running_var"):
            state[prefix + key] = state[prefix + key].index_select(0, keep)
        state[prefix + "conv2.weight"] = state[prefix + "conv2.weight"].index_select(1, keep)
    reference = next(iter(network.parameters()))
    pruned = GPVNet(width).to(device=reference.device, dtype=reference.dtype)
    pruned.load_state_dict(state, strict=True)
    return pruned.eval()
