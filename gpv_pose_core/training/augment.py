"""On-the-fly augmentation of per-object training samples (REFERENCE §5, FS-Net / GPV-Pose).

Four steps, each applied to a sample with its own probability, in this order (as the authors'
release does): box scaling, rotation/translation perturbation, box-cage deformation (bowl and mug
only), uniform point noise. Every step keeps the ground truth consistent with the points:

- Box scaling: in the object frame the points and the size are scaled per axis by factors drawn
  from ``scale_range``; for rotationally symmetric samples (c0 = 1) x and z share one factor, the
  mean of the two draws, so the symmetry is kept.
- Rotation/translation: the points are shifted by ``dt`` and then rotated about the camera origin
  by ``Rm`` (Euler angles, each uniform in +-``rotation_max_deg``, ``Rm = Rz Ry Rx``); the pose
  becomes ``R' = Rm R``, ``t' = Rm (t + dt)``.
- Box cage: x and z of each point (object frame) are scaled by a factor that goes linearly from
  ``f_bottom`` at y = -size_y/2 to ``f_top`` at y = +size_y/2 (both drawn from ``cage_range``); the
  size in x and z becomes ``size * max(f_bottom, f_top)``, the box that holds the deformed box.
- Noise: each coordinate gets uniform noise in +-``noise_m`` metres.

All functions are batched over B samples, work on any device/dtype, and draw their random
numbers from an explicit ``torch.Generator`` (CPU) so that a seed gives the same result.
Frames: points and translations in metres, camera optical frame; rotations object -> camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch

__all__ = [
    "AugmentConfig",
    "AugmentedSample",
    "AugmentError",
    "euler_to_matrix",
    "scale_box",
    "perturb_pose",
    "deform_box_cage",
    "add_point_noise",
    "augment",
]

# Zero-based category indices that get the box-cage deformation (the authors: bowl and mug).
BOX_CAGE_CATEGORY_INDICES = (1, 5)


class AugmentError(ValueError):
    """Inputs of an augmentation with inconsistent shapes."""


@dataclass
class AugmentConfig:
    """Probabilities and ranges of the augmentation.

    The probabilities, scale ranges, angle and shift are those of the authors' release. The point
    noise is uniform as the paper says; its amplitude (5 mm) is our choice: the release adds
    Gaussian noise of 0.05 m, which is not what the paper describes.
    """

    scale_prob: float = 0.3
    scale_range: tuple[float, float] = (0.8, 1.2)
    pose_prob: float = 0.3
    rotation_max_deg: float = 15.0
    translation_max_m: float = 0.05
    cage_prob: float = 0.3
    cage_range: tuple[float, float] = (0.8, 1.2)
    noise_prob: float = 0.2
    noise_m: float = 0.005
    enabled: bool = True


class AugmentedSample(NamedTuple):
    """Augmented points (B, N, 3) m and ground truth rotation (B, 3, 3), translation (B, 3) m,
    size (B, 3) m."""

    points: torch.Tensor
    rotation: torch.Tensor
    translation: torch.Tensor
    size: torch.Tensor


def _check(points: torch.Tensor, rotation: torch.Tensor, translation: torch.Tensor,
           size: torch.Tensor | None = None) -> int:
    if points.ndim != 3 or points.shape[-1] != 3:
        raise AugmentError(f"points must be (B, N, 3), got {tuple(points.shape)}")
    b = points.shape[0]
    if rotation.shape != (b, 3, 3):
        raise AugmentError(f"rotation must be ({b}, 3, 3), got {tuple(rotation.shape)}")
    if translation.shape != (b, 3):
        raise AugmentError(f"translation must be ({b}, 3), got {tuple(translation.shape)}")
    if size is not None and size.shape != (b, 3):
        raise AugmentError(f"size must be ({b}, 3), got {tuple(size.shape)}")
    return b


def _uniform(shape: tuple[int, ...], low: float, high: float, generator: torch.Generator | None,
             like: torch.Tensor) -> torch.Tensor:
    draw = torch.rand(shape, generator=generator, dtype=torch.float64)
    return (draw * (high - low) + low).to(device=like.device, dtype=like.dtype)


def _to_object(points: torch.Tensor, rotation: torch.Tensor,
               translation: torch.Tensor) -> torch.Tensor:
    # p_obj = R^T (p - t); with row vectors: (p - t) @ R
    return (points - translation[:, None, :]) @ rotation


def _to_camera(points_obj: torch.Tensor, rotation: torch.Tensor,
               translation: torch.Tensor) -> torch.Tensor:
    return points_obj @ rotation.transpose(1, 2) + translation[:, None, :]


def euler_to_matrix(angles_rad: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (B, 3, 3) ``Rz @ Ry @ Rx`` from angles (B, 3) = (x, y, z) in radians."""
    cx, cy, cz = torch.cos(angles_rad).unbind(-1)
    sx, sy, sz = torch.sin(angles_rad).unbind(-1)
    one, zero = torch.ones_like(cx), torch.zeros_like(cx)
    rx = torch.stack([one, zero, zero, zero, cx, -sx, zero, sx, cx], -1).view(-1, 3, 3)
    ry = torch.stack([cy, zero, sy, zero, one, zero, -sy, zero, cy], -1).view(-1, 3, 3)
    rz = torch.stack([cz, -sz, zero, sz, cz, zero, zero, zero, one], -1).view(-1, 3, 3)
    return rz @ ry @ rx


def scale_box(points: torch.Tensor, rotation: torch.Tensor, translation: torch.Tensor,
              size: torch.Tensor, factors: torch.Tensor,
              y_symmetric: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Scale the object along its own axes.

    Args:
        points: (B, N, 3) m camera frame.
        rotation, translation, size: ground truth (B, 3, 3), (B, 3) m, (B, 3) m.
        factors: (B, 3) scale factors along the object's x, y, z.
        y_symmetric: (B,) bool; where True, x and z use the mean of their two factors.

    Returns:
        ``(points (B, N, 3), size (B, 3))``; rotation and translation are unchanged.
    """
    _check(points, rotation, translation, size)
    xz = (factors[:, 0] + factors[:, 2]) / 2
    sym_factors = torch.stack([xz, factors[:, 1], xz], dim=-1)
    factors = torch.where(y_symmetric[:, None], sym_factors, factors)
    points_obj = _to_object(points, rotation, translation) * factors[:, None, :]
    return _to_camera(points_obj, rotation, translation), size * factors


def perturb_pose(points: torch.Tensor, rotation: torch.Tensor, translation: torch.Tensor,
                 delta_rotation: torch.Tensor,
                 delta_translation_m: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Move the points rigidly: shift by ``delta_translation_m`` (B, 3) m, then rotate about the
    camera origin by ``delta_rotation`` (B, 3, 3).

    Returns:
        ``(points (B, N, 3), rotation (B, 3, 3), translation (B, 3))`` with the pose moved the
        same way; the size does not change.
    """
    _check(points, rotation, translation)
    shifted = points + delta_translation_m[:, None, :]
    new_points = shifted @ delta_rotation.transpose(1, 2)
    new_rotation = delta_rotation @ rotation
    new_translation = (delta_rotation @ (translation + delta_translation_m)[:, :, None])[..., 0]
    return new_points, new_rotation, new_translation


def deform_box_cage(points: torch.Tensor, rotation: torch.Tensor, translation: torch.Tensor,
                    size: torch.Tensor, factor_bottom: torch.Tensor,
                    factor_top: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """FS-Net box-cage deformation: x and z scaled by a factor linear in the object's y.

    Args:
        points: (B, N, 3) m camera frame.
        rotation, translation, size: ground truth (B, 3, 3), (B, 3) m, (B, 3) m.
        factor_bottom, factor_top: (B,) factors at y = -size_y/2 and y = +size_y/2.

    Returns:
        ``(points (B, N, 3), size (B, 3))``: the new size's x and z are
        ``size * max(factor_bottom, factor_top)`` (the box that holds the deformed box).
    """
    _check(points, rotation, translation, size)
    points_obj = _to_object(points, rotation, translation)
    height = size[:, 1:2]
    fraction = (points_obj[..., 1] + height / 2) / height
    factor = factor_bottom[:, None] + fraction * (factor_top - factor_bottom)[:, None]
    one = torch.ones_like(factor)
    points_obj = points_obj * torch.stack([factor, one, factor], dim=-1)
    widest = torch.maximum(factor_bottom, factor_top)
    new_size = size * torch.stack([widest, torch.ones_like(widest), widest], dim=-1)
    return _to_camera(points_obj, rotation, translation), new_size


def add_point_noise(points: torch.Tensor, amplitude_m: float,
                    generator: torch.Generator | None = None) -> torch.Tensor:
    """Add uniform noise in +-``amplitude_m`` metres to each coordinate of (B, N, 3) points."""
    noise = _uniform(tuple(points.shape), -amplitude_m, amplitude_m, generator, points)
    return points + noise


def augment(points: torch.Tensor, rotation: torch.Tensor, translation: torch.Tensor,
            size: torch.Tensor, category_index: torch.Tensor, handle_visible: torch.Tensor,
            config: AugmentConfig | None = None,
            generator: torch.Generator | None = None) -> AugmentedSample:
    """Apply the four augmentation steps, each with its probability per sample.

    Args:
        points: (B, N, 3) m camera frame.
        rotation: (B, 3, 3) object -> camera; translation (B, 3) m; size (B, 3) m full extents.
        category_index: (B,) long, 0-based.
        handle_visible: (B,) bool (only the mug uses it: without a handle it is y-symmetric).
        config: probabilities and ranges; the defaults when None.
        generator: CPU generator for all random draws (same seed -> same result).

    Returns:
        The augmented points and ground truth (new tensors; the inputs are not modified).
    """
    config = config or AugmentConfig()
    b = _check(points, rotation, translation, size)
    if category_index.shape != (b,) or handle_visible.shape != (b,):
        raise AugmentError(
            f"category_index and handle_visible must be ({b},), got "
            f"{tuple(category_index.shape)} and {tuple(handle_visible.shape)}"
        )
    if not config.enabled:
        return AugmentedSample(points.clone(), rotation.clone(), translation.clone(), size.clone())
    g = generator
    cat = category_index.to(points.device)
    handle = handle_visible.to(points.device).bool()
    # c0 = 1 (rotational symmetry about y): bottle, bowl, can, and the mug without its handle.
    y_symmetric = (cat == 0) | (cat == 1) | (cat == 3) | ((cat == 5) & ~handle)

    # Every draw happens whatever the outcome, so the random stream does not depend on the data.
    use = torch.rand((4, b), generator=g, dtype=torch.float64).to(points.device)
    scale_factors = _uniform((b, 3), *config.scale_range, g, points)
    max_angle = math.radians(config.rotation_max_deg)
    angles = _uniform((b, 3), -max_angle, max_angle, g, points)
    shifts = _uniform((b, 3), -config.translation_max_m, config.translation_max_m, g, points)
    cage = _uniform((b, 2), *config.cage_range, g, points)
    noise = _uniform(tuple(points.shape), -config.noise_m, config.noise_m, g, points)

    do_scale = use[0] < config.scale_prob
    scaled_points, scaled_size = scale_box(points, rotation, translation, size, scale_factors,
                                           y_symmetric)
    points = torch.where(do_scale[:, None, None], scaled_points, points)
    size = torch.where(do_scale[:, None], scaled_size, size)

    do_pose = use[1] < config.pose_prob
    moved_points, moved_rotation, moved_translation = perturb_pose(
        points, rotation, translation, euler_to_matrix(angles), shifts
    )
    points = torch.where(do_pose[:, None, None], moved_points, points)
    rotation = torch.where(do_pose[:, None, None], moved_rotation, rotation)
    translation = torch.where(do_pose[:, None], moved_translation, translation)

    cage_category = torch.zeros_like(do_scale)
    for index in BOX_CAGE_CATEGORY_INDICES:
        cage_category = cage_category | (cat == index)
    do_cage = (use[2] < config.cage_prob) & cage_category
    caged_points, caged_size = deform_box_cage(points, rotation, translation, size, cage[:, 0],
                                               cage[:, 1])
    points = torch.where(do_cage[:, None, None], caged_points, points)
    size = torch.where(do_cage[:, None], caged_size, size)

    do_noise = use[3] < config.noise_prob
    points = torch.where(do_noise[:, None, None], points + noise, points)
    return AugmentedSample(points, rotation, translation, size)
