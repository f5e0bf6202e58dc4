"""A random network with trained-looking BatchNorm layers, for the pruning tests."""

from __future__ import annotations

import torch

from gpv_pose_core.model.network import HEAD_WIDTH, GPVNet


def trained_like_network(width: int = HEAD_WIDTH, seed: int = 0) -> GPVNet:
    """A random ``GPVNet(width)`` (eval mode) whose BatchNorm layers have non-trivial statistics
    and affine terms, so that pruning has something to choose between."""
    torch.manual_seed(seed)
    net = GPVNet(width)
    for module in net.modules():
        if isinstance(module, torch.nn.BatchNorm1d):
            module.weight.data.uniform_(0.2, 1.5)
            module.bias.data.uniform_(-0.2, 0.2)
            module.running_mean.uniform_(-0.1, 0.1)
            module.running_var.uniform_(0.5, 2.0)
    return net.eval()
