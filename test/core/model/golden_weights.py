"""Deterministic weights and inputs for the comparison with the authors' network outputs.

``test/data/authors_forward_golden.json`` holds what the authors' own ``PoseNet9D`` (their public
release, network/fs_net_repo, fp32 CPU, eval mode) returned for these weights and inputs; it was
produced once outside this repository (their code is not part of it). The weights are drawn
here from a seeded generator in state-dict order, independent of how ``GPVNet`` initialises.
"""

from __future__ import annotations

import torch

from gpv_pose_core.model.network import GPVNet

SUPPORT_NUM = 7

GOLDEN_CASES = [
    {"batch": 2, "points": 300, "categories": [2, 5], "points_seed": 11, "forward_seed": 7},
    {"batch": 1, "points": 1028, "categories": [4], "points_seed": 12, "forward_seed": 8},
]


def golden_state_dict() -> dict[str, torch.Tensor]:
    """``GPVNet`` state dict (keys ``posenet.*``) filled from ``torch.Generator`` seed 2022,
    scaled so that activations and outputs stay of order one (confidences unsaturated)."""
    gen = torch.Generator().manual_seed(2022)
    state = {}
    for key, ref in GPVNet().state_dict().items():
        shape = ref.shape
        if key.endswith("num_batches_tracked"):
            value = torch.zeros_like(ref)
        elif key.endswith("running_var"):
            value = 0.5 + torch.rand(shape, generator=gen)
        elif key.endswith("running_mean") or key.endswith(".bias"):
            value = 0.1 * torch.randn(shape, generator=gen)
        elif ref.dim() == 1:  # BatchNorm weight
            value = 1.0 + 0.1 * torch.randn(shape, generator=gen)
        elif key.endswith("directions"):
            value = torch.randn(shape, generator=gen)
        elif ref.dim() == 3:  # Conv1d (out, in, 1)
            value = torch.randn(shape, generator=gen) / shape[1] ** 0.5
        else:  # graph-conv (in, (S + 1) * out): / S too, as each output sums S supports
            value = torch.randn(shape, generator=gen) / (shape[0] ** 0.5 * SUPPORT_NUM)
        state[key] = value.to(ref.dtype)
    return state


def golden_points(case: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """A case's points ``(B, N, 3)`` metres (a camera-frame blob) and category indices ``(B,)``."""
    gen = torch.Generator().manual_seed(case["points_seed"])
    points = torch.randn(case["batch"], case["points"], 3, generator=gen)
    points = points * torch.tensor([0.05, 0.08, 0.04]) + torch.tensor([0.02, -0.03, 0.7])
    return points, torch.tensor(case["categories"])
