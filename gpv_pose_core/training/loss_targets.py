"""Everything the GPV-Pose losses need, computed from the ground-truth pose (``build_targets``).

Conventions: points in metres in the camera frame; ``rotation`` maps object to camera
coordinates (``p_cam = R p_obj + t``, column vectors), its columns are the object's x, y, z
axes; ``size`` is the full box extents along the object's x, y, z in metres; the box is centred
on the object origin. Faces are ordered as ``box_planes.FACE_NAMES`` = (y+, y-, x+, x-, z+, z-).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import Tensor

from gpv_pose_core.categories import mean_sizes_m
from gpv_pose_core.training.box_planes import FACE_AXIS, FACE_SIGN, NUM_FACES, LossInputError
from gpv_pose_core.training.symmetry import category_symmetry, gt_symmetric_points, symmetry_type

__all__ = [
    "DEFAULT_BIN_CAPACITY",
    "DEFAULT_NUM_BINS",
    "LossInputError",
    "LossTargets",
    "bin_sample_mask",
    "build_targets",
]

DEFAULT_NUM_BINS = 64
# At most 64 x 5 = 320 points per axis survive the bin sampling, the "about 300 points" of
# REFERENCE §5 (k_p = 1).
DEFAULT_BIN_CAPACITY = 5


@dataclass(frozen=True)
class LossTargets:
    """Ground truth for one batch, all tensors on one device.

    Attributes:
        points_m: ``(B, N, 3)`` input points, metres, camera frame.
        rotation: ``(B, 3, 3)`` ground-truth rotation, object -> camera.
        translation_m: ``(B, 3)`` ground-truth translation, metres.
        size_m: ``(B, 3)`` ground-truth full extents, metres.
        category_index: ``(B,)`` long, zero-based category index.
        handle_visible: ``(B,)`` bool.
        mean_size_m: ``(B, 3)`` category mean size, metres.
        size_residual_m: ``(B, 3)`` ``size_m - mean_size_m`` (the size head's target).
        symmetry: ``(B, 4)`` long symmetry vectors ``(c0, S_xy, S_xz, S_yz)``.
        y_only: ``(B,)`` bool, ``c0 == 1``: rotation about y ambiguous, only r_y supervised.
        symmetry_type: ``(B,)`` long, ``symmetry.SYM_T1/T2/T3``.
        points_canonical_m: ``(B, N, 3)`` ``R^T (p - t)``, metres, object frame.
        face_direction: ``(B, 6, 3)`` outward unit normal of every face, camera frame (the
            voting direction target of every point).
        face_distance_m: ``(B, N, 6)`` distance of every point to every face plane along the
            face direction (positive inside the box), metres.
        face_valid: ``(B, 6)`` bool, faces whose voting is supervised (x/z faces are off for
            ``y_only`` samples).
        face_visible: ``(B, 6)`` bool, faces whose outer side faces the camera (origin).
        recon_target_m: ``(B, N, 3)`` symmetry-aware reconstruction target ``G(p)`` (supp.
            Eq. 22), metres, camera frame.
        pc_size_keep: ``(B, N, 3)`` bool, points kept by the 64-bin sampling along each object
            axis (x, y, z) for L_PC(s).
    """

    points_m: Tensor
    rotation: Tensor
    translation_m: Tensor
    size_m: Tensor
    category_index: Tensor
    handle_visible: Tensor
    mean_size_m: Tensor
    size_residual_m: Tensor
    symmetry: Tensor
    y_only: Tensor
    symmetry_type: Tensor
    points_canonical_m: Tensor
    face_direction: Tensor
    face_distance_m: Tensor
    face_valid: Tensor
    face_visible: Tensor
    recon_target_m: Tensor
    pc_size_keep: Tensor

    def to(self, device: torch.device | str) -> LossTargets:
        """The same targets on another device."""
        moved = {f.name: getattr(self, f.name).to(device) for f in dataclasses.fields(self)}
        return LossTargets(**moved)

    @property
    def batch_size(self) -> int:
        """Number of samples B."""
        return int(self.points_m.shape[0])


def bin_sample_mask(
    coordinates: Tensor,
    num_bins: int = DEFAULT_NUM_BINS,
    capacity: int = DEFAULT_BIN_CAPACITY,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Bin sampling of paper Sec. 3.4: keep at most ``capacity`` random points per bin.

    The range ``[min, max]`` of each row is split into ``num_bins`` equal bins; in a bin with
    more than ``capacity`` points a uniformly random subset of ``capacity`` is kept.

    Args:
        coordinates: ``(M, N)`` one coordinate per point (e.g. metres along an axis).
        num_bins: number of bins per row (>= 1).
        capacity: points kept per bin (>= 1).
        generator: optional torch generator (any device) for reproducible draws.

    Returns:
        ``(M, N)`` bool, True for kept points.
    """
    if coordinates.dim() != 2:
        raise LossInputError(f"coordinates must be (M, N), got {tuple(coordinates.shape)}")
    if num_bins < 1 or capacity < 1:
        raise LossInputError(
            f"num_bins and capacity must be >= 1, got num_bins={num_bins} capacity={capacity}"
        )
    rows, count = coordinates.shape
    device = coordinates.device
    with torch.no_grad():
        values = coordinates.detach().double()
        low = values.min(dim=1, keepdim=True).values
        span = (values.max(dim=1, keepdim=True).values - low).clamp_min(1e-12)
        bins = ((values - low) / span * num_bins).floor().clamp(0, num_bins - 1)
        noise_device = generator.device if generator is not None else torch.device("cpu")
        noise = torch.rand(
            rows, count, generator=generator, dtype=torch.float64, device=noise_device
        )
        keys = bins + noise.to(device) * 0.5
        sorted_keys, order = torch.sort(keys, dim=1)
        sorted_bins = sorted_keys.floor().contiguous()
        first = torch.searchsorted(sorted_bins, sorted_bins, right=False)
        rank = torch.arange(count, device=device).expand(rows, count) - first
        keep_sorted = rank < capacity
        keep = torch.zeros(rows, count, dtype=torch.bool, device=device)
        keep.scatter_(1, order, keep_sorted)
    return keep


def _check_inputs(
    points: Tensor,
    rotation: Tensor,
    translation: Tensor,
    size: Tensor,
    category_index: Tensor,
    handle_visible: Tensor,
) -> None:
    if points.dim() != 3 or points.shape[-1] != 3 or points.shape[1] < 1:
        raise LossInputError(f"points must be (B, N, 3) with N >= 1, got {tuple(points.shape)}")
    if not points.is_floating_point():
        raise LossInputError(f"points must be a floating tensor, got {points.dtype}")
    batch = points.shape[0]
    expected = {
        "rotation": (rotation, (batch, 3, 3)),
        "translation": (translation, (batch, 3)),
        "size": (size, (batch, 3)),
        "category_index": (category_index, (batch,)),
        "handle_visible": (handle_visible, (batch,)),
    }
    for name, (tensor, shape) in expected.items():
        if tuple(tensor.shape) != shape:
            raise LossInputError(
                f"{name} must have shape {shape} for {batch} samples, got {tuple(tensor.shape)}"
            )


def build_targets(
    points: Tensor,
    rotation: Tensor,
    translation: Tensor,
    size: Tensor,
    category_index: Tensor,
    handle_visible: Tensor,
    *,
    num_bins: int = DEFAULT_NUM_BINS,
    bin_capacity: int = DEFAULT_BIN_CAPACITY,
    generator: torch.Generator | None = None,
) -> LossTargets:
    """Compute the loss targets of a batch from its ground-truth pose.

    Args:
        points: ``(B, N, 3)`` input points, metres, camera frame.
        rotation: ``(B, 3, 3)`` ground-truth rotation, object -> camera.
        translation: ``(B, 3)`` ground-truth translation, metres, camera frame.
        size: ``(B, 3)`` ground-truth full box extents, metres.
        category_index: ``(B,)`` integer, zero-based category index (NOCS id - 1).
        handle_visible: ``(B,)`` bool (mug symmetry depends on it; ignored for the others).
        num_bins: bins of the L_PC(s) bin sampling.
        bin_capacity: points kept per bin.
        generator: optional generator (any device) for the bin sampling draws.

    Returns:
        ``LossTargets`` in ``points``' dtype and device.

    Raises:
        LossInputError: wrong shapes or a category index outside 0..5.
    """
    _check_inputs(points, rotation, translation, size, category_index, handle_visible)
    dtype, device = points.dtype, points.device
    rotation = rotation.to(dtype=dtype, device=device)
    translation = translation.to(dtype=dtype, device=device)
    size = size.to(dtype=dtype, device=device)
    category_index = category_index.to(device=device).long()
    handle_visible = handle_visible.to(device=device).bool()

    symmetry = category_symmetry(category_index, handle_visible)
    kind = symmetry_type(symmetry)
    y_only = symmetry[:, 0] == 1
    mean_size = torch.as_tensor(mean_sizes_m(), dtype=dtype, device=device)[category_index]

    canonical = (points - translation.unsqueeze(1)) @ rotation  # (B, N, 3)
    axis = torch.tensor(FACE_AXIS, device=device)
    sign = torch.tensor(FACE_SIGN, dtype=dtype, device=device)
    face_direction = rotation[:, :, axis].transpose(1, 2) * sign.view(1, NUM_FACES, 1)
    half = size[:, axis] / 2.0  # (B, 6)
    face_distance = half.unsqueeze(1) - canonical[:, :, axis] * sign.view(1, 1, NUM_FACES)
    face_centre = translation.unsqueeze(1) + face_direction * half.unsqueeze(-1)
    face_visible = (face_direction * face_centre).sum(-1) < 0.0
    xz_face = (axis != 1).unsqueeze(0)
    face_valid = ~(xz_face & y_only.unsqueeze(1))

    recon_target = gt_symmetric_points(points, rotation, translation, kind)
    batch, count, _ = points.shape
    keep = bin_sample_mask(
        canonical.transpose(1, 2).reshape(batch * 3, count), num_bins, bin_capacity, generator
    ).reshape(batch, 3, count).transpose(1, 2)

    return LossTargets(
        points_m=points,
        rotation=rotation,
        translation_m=translation,
        size_m=size,
        category_index=category_index,
        handle_visible=handle_visible,
        mean_size_m=mean_size,
        size_residual_m=size - mean_size,
        symmetry=symmetry,
        y_only=y_only,
        symmetry_type=kind,
        points_canonical_m=canonical,
        face_direction=face_direction,
        face_distance_m=face_distance,
        face_valid=face_valid,
        face_visible=face_visible,
        recon_target_m=recon_target,
        pc_size_keep=keep,
    )
