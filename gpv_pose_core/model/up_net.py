"""The up check's network: where an object's true up axis lies in its predicted frame.

GPV-Pose's up axis (y) of a camera, bowl or mug is a few degrees off on the hard split
(cameras: median 4.5°, one in ten over 10°; bowls and mugs ~3°), and nothing after the
network corrected it (a camera's face step finds no face on two in five there). :class:`UpNet`
is a small PointNet (the heading network's trunk: shared per-point layers, a max over the
points, two dense layers) that looks at the object's points in the *predicted* frame (after
the heading check) and says where the true y axis points in that frame, as a unit vector. It
is not part of GPV-Pose; one is trained per category (``gpv-pose train-up``) on objects of the
synthetic training data with their frames tilted at random, and
:mod:`gpv_pose_core.refinement.up` applies it.

Input: :func:`gpv_pose_core.refinement.heading.heading_input` (the points in the predicted
frame divided by the predicted box's diagonal). Output: ``(B, 3)`` unit vectors, predicted
frame; the last layer's output is added to ``(0, 1, 0)`` before normalising, so an untrained
network says "upright".
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gpv_pose_core.model.checkpoints import WEIGHTS_DIR, CheckpointError, load_state_dict
from gpv_pose_core.model.heading_net import check_network_metadata, pointnet_layers

__all__ = ["UpNet", "UP_MODEL", "UP_CATEGORIES", "packaged_up_path", "load_up_net"]

#: The ``model`` value of an up network's checkpoint metadata.
UP_MODEL = "up"
#: The categories whose packaged up networks ship (file ``up_{name}.safetensors``), which the
#: estimator checks (bottles, cans and laptops have steps of their own that set the up axis
#: from the points).
UP_CATEGORIES = ("camera", "bowl", "mug")


class UpNet(nn.Module):
    """PointNet over an object's points in its predicted frame -> its true up axis there.

    Args:
        widths: channels of the shared per-point layers.
        hidden: channels of the first dense layer.
    """

    def __init__(self, widths: tuple[int, ...] = (64, 128, 256), hidden: int = 128) -> None:
        super().__init__()
        if not widths or hidden < 1:
            raise ValueError(f"UpNet needs widths and hidden >= 1, got {widths}, {hidden}")
        self.widths = tuple(int(w) for w in widths)
        self.hidden = int(hidden)
        self.points = pointnet_layers(self.widths)
        self.head = nn.Sequential(
            nn.Linear(self.widths[-1], self.hidden), nn.BatchNorm1d(self.hidden), nn.ReLU(),
            nn.Linear(self.hidden, 3))
        self.register_buffer("upright", torch.tensor([0.0, 1.0, 0.0]), persistent=False)

    def forward(self, points_obj: Tensor) -> Tensor:
        """``points_obj`` ``(B, N, 3)`` (``refinement.heading.heading_input``) -> ``(B, 3)``
        unit vectors: the true y axis in the predicted frame."""
        features = self.points(points_obj.transpose(1, 2)).max(dim=-1).values
        return F.normalize(self.head(features) + self.upright, dim=-1)

    def config(self) -> dict[str, Any]:
        """The constructor's arguments (stored in a checkpoint's metadata)."""
        return {"widths": list(self.widths), "hidden": self.hidden}


def packaged_up_path(category: str) -> Path:
    """Where the packaged up network of ``category`` lives; may not exist.

    Raises:
        CheckpointError: a category with no packaged up network.
    """
    if category not in UP_CATEGORIES:
        raise CheckpointError(
            f"no packaged up network for {category!r}; there are {', '.join(UP_CATEGORIES)} "
            "(or pass a file from gpv-pose train-up)")
    return WEIGHTS_DIR / f"up_{category}.safetensors"


def load_up_net(path: str | os.PathLike[str], category: str | None = None) -> UpNet:
    """An up network from a checkpoint of ``gpv-pose train-up``, in eval mode on the CPU.

    Args:
        path: the safetensors file.
        category: the category it must be for (its metadata's ``category``), or None.

    Raises:
        CheckpointError: the file cannot be read, is not an up network, is for another
            category or does not match its own configuration.
    """
    path = Path(path)
    meta = check_network_metadata(path, UP_MODEL, category, "an up network", "gpv-pose train-up")
    try:
        network = UpNet(tuple(int(w) for w in meta["widths"]), int(meta["hidden"]))
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"{path} has no usable network configuration ({err})") from None
    network.load_state_dict(load_state_dict(path, network.state_dict()), strict=True)
    return network.eval()
