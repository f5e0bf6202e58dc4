"""The heading check's network: which turn about its up axis an object's predicted frame needs.

GPV-Pose's rotation is sometimes right about the up axis (y) and far off about it: a camera
whose lens it took for the back, a mug whose handle it put on the other side. Those errors are
not small, so the steps after the network that polish a rotation (a camera's faces, a mug's
handle window) cannot reach them. :class:`HeadingNet` is a small PointNet (Qi et al. 2017:
shared per-point layers, a max over the points, two dense layers) that looks at the object's
points in the *predicted* frame and says, as a distribution over ``bins`` turns about that
frame's y axis (bin ``k`` is a turn of ``k * 360 / bins`` degrees), which turn takes the
predicted frame onto the true one. It is not part of GPV-Pose; one is trained per category
(``gpv-pose train-heading``) on objects of the synthetic training data with their frames
turned at random, and :mod:`gpv_pose_core.refinement.heading` applies it.

Input (:func:`gpv_pose_core.refinement.heading.heading_input`): ``(p - t) R / |size|``, the
points in the predicted frame divided by the length of the predicted box's diagonal, so that
objects of every size look alike while the box's proportions stay. Output: logits
``(B, bins)``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from torch import Tensor, nn

from gpv_pose_core.categories import CATEGORIES
from gpv_pose_core.model.checkpoints import (
    WEIGHTS_DIR,
    CheckpointError,
    load_state_dict,
    read_metadata,
)

__all__ = ["HeadingNet", "HEADING_MODEL", "HEADING_CATEGORIES", "packaged_heading_path",
           "load_heading_net", "pointnet_layers", "check_network_metadata"]

#: The ``model`` value of a heading network's checkpoint metadata.
HEADING_MODEL = "heading"
#: The categories whose packaged heading networks ship (file ``heading_{name}.safetensors``):
#: the camera's, for the heading check; the mug's, read by the mug handle step as its prior
#: (:mod:`gpv_pose_core.refinement.handle`, step 5; the heading check turns mugs only with a file
#: of one's own, ``HeadingRefinement.mug_weights``).
HEADING_CATEGORIES = ("camera", "mug")


class HeadingNet(nn.Module):
    """PointNet over an object's points in its predicted frame -> logits of the turn about y.

    Args:
        bins: number of turns, evenly spaced over 360 degrees (bin 0: no turn).
        widths: channels of the shared per-point layers.
        hidden: channels of the first dense layer.
    """

    def __init__(self, bins: int = 36, widths: tuple[int, ...] = (64, 128, 256),
                 hidden: int = 128) -> None:
        super().__init__()
        if bins < 4 or not widths or hidden < 1:
            raise ValueError(f"HeadingNet needs bins >= 4, widths and hidden >= 1, got {bins}, "
                             f"{widths}, {hidden}")
        self.bins = int(bins)
        self.widths = tuple(int(w) for w in widths)
        self.hidden = int(hidden)
        self.points = pointnet_layers(self.widths)
        self.head = nn.Sequential(
            nn.Linear(self.widths[-1], self.hidden), nn.BatchNorm1d(self.hidden), nn.ReLU(),
            nn.Dropout(0.2), nn.Linear(self.hidden, self.bins))

    def forward(self, points_obj: Tensor) -> Tensor:
        """``points_obj`` ``(B, N, 3)`` (``refinement.heading.heading_input``) -> logits
        ``(B, bins)``."""
        features = self.points(points_obj.transpose(1, 2))
        return self.head(features.max(dim=-1).values)

    def config(self) -> dict[str, Any]:
        """The constructor's arguments (stored in a checkpoint's metadata)."""
        return {"bins": self.bins, "widths": list(self.widths), "hidden": self.hidden}


def pointnet_layers(widths: tuple[int, ...]) -> nn.Sequential:
    """A PointNet's shared per-point layers over ``(B, 3, N)`` points: a 1x1 convolution,
    batch norm and ReLU per width (the heading and up networks' trunk)."""
    layers: list[nn.Module] = []
    channels = 3
    for width in widths:
        layers += [nn.Conv1d(channels, width, 1), nn.BatchNorm1d(width), nn.ReLU()]
        channels = width
    return nn.Sequential(*layers)


def check_network_metadata(path: Path, model: str, category: str | None, what: str,
                           command: str) -> dict[str, Any]:
    """The metadata of a check network's file (``what``: "a heading network"), checked: its
    ``model`` is ``model``, it names a known category, ``category`` when given.

    Raises:
        CheckpointError: the file cannot be read or is not such a network (``command`` names
            the tool that writes one).
    """
    meta = read_metadata(path)
    if meta.get("model") != model:
        raise CheckpointError(
            f"{path} is not {what} (its metadata's model is {meta.get('model')!r}, "
            f"not {model!r}): pass a file written by {command}")
    names = {c.name for c in CATEGORIES}
    if meta.get("category") not in names:
        raise CheckpointError(f"{path} names no known category ({meta.get('category')!r})")
    if category is not None and meta["category"] != category:
        raise CheckpointError(
            f"{path} is the {what.split(' ', 1)[1]} of {meta['category']}s, not of {category}s")
    return meta


def packaged_heading_path(category: str) -> Path:
    """Where the packaged heading network of ``category`` lives; may not exist.

    Raises:
        CheckpointError: a category with no packaged heading network.
    """
    if category not in HEADING_CATEGORIES:
        raise CheckpointError(
            f"no packaged heading network for {category!r}; there are "
            f"{', '.join(HEADING_CATEGORIES)} (or pass a file from gpv-pose train-heading)")
    return WEIGHTS_DIR / f"heading_{category}.safetensors"


def load_heading_net(path: str | os.PathLike[str], category: str | None = None) -> HeadingNet:
    """A heading network from a checkpoint of ``gpv-pose train-heading``, in eval mode on the CPU.

    Args:
        path: the safetensors file.
        category: the category it must be for (its metadata's ``category``), or None.

    Raises:
        CheckpointError: the file cannot be read, is not a heading network, is for another
            category or does not match its own configuration.
    """
    path = Path(path)
    meta = check_network_metadata(path, HEADING_MODEL, category, "a heading network",
                                  "gpv-pose train-heading")
    try:
        network = HeadingNet(int(meta["bins"]), tuple(int(w) for w in meta["widths"]),
                             int(meta["hidden"]))
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"{path} has no usable network configuration ({err})") from None
    network.load_state_dict(load_state_dict(path, network.state_dict()), strict=True)
    return network.eval()
