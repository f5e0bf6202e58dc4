"""What the network takes and gives: its sizes, ``GPVOutput`` / ``PoseOutput``, the input
checks, and the conversion of the pose heads' raw outputs into poses (shared by the full
forward and the fast inference path)."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

__all__ = [
    "MIN_POINTS",
    "NEIGHBOR_NUM",
    "NUM_CATEGORIES",
    "NUM_POINTS",
    "SUPPORT_NUM",
    "FEATURE_CHANNELS",
    "GPVOutput",
    "NetworkInputError",
    "PoseOutput",
    "pose_from_head_outputs",
    "validate_inputs",
]

NUM_CATEGORIES = 6
NUM_POINTS = 1028
NEIGHBOR_NUM = 10
SUPPORT_NUM = 7
#: Smallest point count for which every level keeps at least one neighbour (N // 16 >= 8).
MIN_POINTS = 128
FEATURE_CHANNELS = 128 + 128 + 256 + 256 + 512 + NUM_CATEGORIES  # 1286
_ROT_EPS = 1e-6



class NetworkInputError(ValueError):
    """Points or category indices that the network cannot take."""


class GPVOutput(NamedTuple):
    """Everything the authors' forward predicts.

    Attributes:
        rot_y: ``(B, 3)`` unit vector, predicted object y axis in the camera frame (R[:, 1]).
        rot_x: ``(B, 3)`` unit vector, predicted object x axis (R[:, 0]).
        conf_y: ``(B,)`` confidence of ``rot_y`` in (0, 1).
        conf_x: ``(B,)`` confidence of ``rot_x`` in (0, 1).
        translation: ``(B, 3)`` metres, camera frame (head output + point mean).
        size_residual: ``(B, 3)`` metres; size = residual + category mean size.
        recon: ``(B, N, 3)`` metres, camera frame (point mean added back).
        face_normal: ``(B, N, 6, 3)`` unit face directions per point.
        face_distance: ``(B, N, 6)`` metres, point-to-face distances.
        face_confidence: ``(B, N, 6)`` in (0, 1).
    """

    rot_y: Tensor
    rot_x: Tensor
    conf_y: Tensor
    conf_x: Tensor
    translation: Tensor
    size_residual: Tensor
    recon: Tensor
    face_normal: Tensor
    face_distance: Tensor
    face_confidence: Tensor


class PoseOutput(NamedTuple):
    """The pose part of ``GPVOutput`` (same shapes and meanings)."""

    rot_y: Tensor
    rot_x: Tensor
    conf_y: Tensor
    conf_x: Tensor
    translation: Tensor
    size_residual: Tensor


def pose_from_head_outputs(green: Tensor, red: Tensor, ts: Tensor, mean: Tensor) -> PoseOutput:
    """Turn raw head outputs ``(B, 4), (B, 4), (B, 6)`` and point mean ``(B, 3)`` into poses."""
    rot_y = green[:, 1:] / (torch.norm(green[:, 1:], dim=1, keepdim=True) + _ROT_EPS)
    rot_x = red[:, 1:] / (torch.norm(red[:, 1:], dim=1, keepdim=True) + _ROT_EPS)
    return PoseOutput(
        rot_y=rot_y,
        rot_x=rot_x,
        conf_y=torch.sigmoid(green[:, 0]),
        conf_x=torch.sigmoid(red[:, 0]),
        translation=ts[:, 0:3] + mean,
        size_residual=ts[:, 3:6],
    )


def validate_inputs(points: Tensor, category_index: Tensor) -> None:
    """Raise ``NetworkInputError`` unless points ``(B, N, 3)`` float with ``N >= MIN_POINTS``
    and category index ``(B,)`` integer in ``[0, 6)``."""
    if not isinstance(points, Tensor) or not isinstance(category_index, Tensor):
        raise NetworkInputError("points and category_index must be torch tensors")
    if points.dim() != 3 or points.shape[2] != 3:
        raise NetworkInputError(
            f"points must have shape (B, N, 3), got {tuple(points.shape)}; "
            "stack one (N, 3) cloud per object"
        )
    if not points.is_floating_point():
        raise NetworkInputError(f"points must be a float tensor, got {points.dtype}")
    if points.shape[0] < 1 or points.shape[1] < MIN_POINTS:
        raise NetworkInputError(
            f"need at least 1 object and {MIN_POINTS} points per object, got "
            f"{tuple(points.shape)}; sample {NUM_POINTS} points per object"
        )
    if category_index.shape != (points.shape[0],):
        raise NetworkInputError(
            f"category_index must have shape ({points.shape[0]},), got "
            f"{tuple(category_index.shape)}"
        )
    if category_index.is_floating_point() or category_index.is_complex():
        raise NetworkInputError(f"category_index must be integer, got {category_index.dtype}")
    if bool(((category_index < 0) | (category_index >= NUM_CATEGORIES)).any()):
        raise NetworkInputError(
            f"category_index must be in [0, {NUM_CATEGORIES}) (NOCS id - 1), got "
            f"{category_index.tolist()}"
        )
