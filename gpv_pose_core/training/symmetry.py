"""Symmetry types and symmetry-aware reconstruction targets (supp. Sec. 4, Eq. 21-31).

Types (supp. Tab. 1): T1 no symmetry (camera), T2 rotational symmetry about the object y axis
(bottle, bowl, can, mug without a visible handle), T3 reflection symmetry about the object
xy-plane (laptop, mug with a visible handle). The type follows from the authors' symmetry vector
``(c0, S_xy, S_xz, S_yz)``: ``c0 = 1`` -> T2, else ``S_xy = 1`` -> T3, else T1.

The mug without a visible handle is T2 as in supp. Tab. 1 (the authors' release skips its
reconstruction consistency instead).

Rotations act on column vectors and map object to camera coordinates: ``p_cam = R p_obj + t``
(metres, camera frame).
"""

from __future__ import annotations

import torch
from torch import Tensor

from gpv_pose_core.categories import CATEGORIES, NUM_CATEGORIES
from gpv_pose_core.training.box_planes import LossInputError

__all__ = [
    "SYM_T1",
    "SYM_T2",
    "SYM_T3",
    "canonical_symmetric_points",
    "category_symmetry",
    "gt_symmetric_points",
    "pose_symmetric_points",
    "symmetry_type",
]

SYM_T1 = 0
SYM_T2 = 1
SYM_T3 = 2


def category_symmetry(category_index: Tensor, handle_visible: Tensor) -> Tensor:
    """The symmetry vector ``(c0, S_xy, S_xz, S_yz)`` of every sample.

    Args:
        category_index: ``(B,)`` integer, zero-based category index (NOCS id - 1).
        handle_visible: ``(B,)`` bool (only the mug depends on it).

    Returns:
        ``(B, 4)`` long tensor on ``category_index``'s device.
    """
    if category_index.dim() != 1 or handle_visible.shape != category_index.shape:
        raise LossInputError(
            "category_index and handle_visible must both be (B,), got "
            f"{tuple(category_index.shape)} and {tuple(handle_visible.shape)}"
        )
    index = category_index.long()
    if index.numel() and (int(index.min()) < 0 or int(index.max()) >= NUM_CATEGORIES):
        raise LossInputError(
            f"category_index must be in 0..{NUM_CATEGORIES - 1} (NOCS id - 1), got values "
            f"{sorted(set(index.tolist()))}"
        )
    device = category_index.device
    with_handle = torch.tensor([c.symmetry for c in CATEGORIES], dtype=torch.long, device=device)
    without = torch.tensor(
        [c.symmetry_no_handle for c in CATEGORIES], dtype=torch.long, device=device
    )
    visible = handle_visible.to(device=device, dtype=torch.bool).unsqueeze(-1)
    return torch.where(visible, with_handle[index], without[index])


def symmetry_type(symmetry: Tensor) -> Tensor:
    """Symmetry type per sample from ``(B, 4)`` symmetry vectors: ``(B,)`` long of SYM_T*."""
    if symmetry.dim() != 2 or symmetry.shape[-1] != 4:
        raise LossInputError(f"symmetry must be (B, 4), got {tuple(symmetry.shape)}")
    t2 = symmetry[:, 0] == 1
    t3 = (~t2) & (symmetry[:, 1] == 1)
    kind = torch.full_like(symmetry[:, 0], SYM_T1)
    kind = torch.where(t2, torch.full_like(kind, SYM_T2), kind)
    return torch.where(t3, torch.full_like(kind, SYM_T3), kind)


def canonical_symmetric_points(points_obj: Tensor, sym_type: Tensor) -> Tensor:
    """Supp. Eq. 21: the symmetric counterpart of object-frame points.

    T1: ``(x, y, z)``; T2: ``(-x, y, -z)`` (half turn about y); T3: ``(x, y, -z)`` (xy mirror).

    Args:
        points_obj: ``(B, N, 3)`` metres, object frame.
        sym_type: ``(B,)`` SYM_T1 / SYM_T2 / SYM_T3.

    Returns:
        ``(B, N, 3)`` metres, object frame.
    """
    if points_obj.dim() != 3 or points_obj.shape[-1] != 3:
        raise LossInputError(f"points_obj must be (B, N, 3), got {tuple(points_obj.shape)}")
    if sym_type.shape != points_obj.shape[:1]:
        raise LossInputError(
            f"sym_type must be ({points_obj.shape[0]},), got {tuple(sym_type.shape)}"
        )
    ones = torch.ones(sym_type.shape, dtype=points_obj.dtype, device=points_obj.device)
    sign_x = torch.where(sym_type == SYM_T2, -ones, ones)
    sign_z = torch.where((sym_type == SYM_T2) | (sym_type == SYM_T3), -ones, ones)
    signs = torch.stack([sign_x, ones, sign_z], dim=-1).unsqueeze(1)  # (B, 1, 3)
    return points_obj * signs


def gt_symmetric_points(
    points_cam: Tensor, rotation: Tensor, translation: Tensor, sym_type: Tensor
) -> Tensor:
    """Supp. Eq. 22: ``G(p) = R G_sym(R^T (p - t)) + t`` with the ground-truth pose.

    Args:
        points_cam: ``(B, N, 3)`` metres, camera frame.
        rotation: ``(B, 3, 3)`` object -> camera.
        translation: ``(B, 3)`` metres, camera frame.
        sym_type: ``(B,)``.

    Returns:
        ``(B, N, 3)`` metres, camera frame.
    """
    local = (points_cam - translation.unsqueeze(1)) @ rotation  # rows: (R^T (p - t))^T
    mirrored = canonical_symmetric_points(local, sym_type)
    return mirrored @ rotation.transpose(1, 2) + translation.unsqueeze(1)


def pose_symmetric_points(
    points_cam: Tensor,
    rot_y: Tensor,
    rot_z: Tensor,
    translation: Tensor,
    sym_type: Tensor,
) -> Tensor:
    """Supp. Eq. 25-31: the symmetric points implied by a (predicted) pose.

    T1: ``p``. T2: ``p + 2 v`` with ``v = ((p - t) . r_y) r_y - (p - t)`` (the point turned half
    way about the axis through ``t`` along ``r_y``). T3: ``p + 2 ((t - p) . r_z) r_z`` (mirrored
    in the plane through ``t`` with normal ``r_z``).

    Args:
        points_cam: ``(B, N, 3)`` metres, camera frame.
        rot_y: ``(B, 3)`` unit object y axis in the camera frame.
        rot_z: ``(B, 3)`` unit object z axis in the camera frame.
        translation: ``(B, 3)`` metres.
        sym_type: ``(B,)``.

    Returns:
        ``(B, N, 3)`` metres, camera frame.
    """
    rel = points_cam - translation.unsqueeze(1)  # (B, N, 3)
    along_y = (rel * rot_y.unsqueeze(1)).sum(-1, keepdim=True) * rot_y.unsqueeze(1)
    t2 = points_cam + 2.0 * (along_y - rel)
    along_z = (-(rel * rot_z.unsqueeze(1)).sum(-1, keepdim=True)) * rot_z.unsqueeze(1)
    t3 = points_cam + 2.0 * along_z
    kind = sym_type.view(-1, 1, 1)
    return torch.where(kind == SYM_T2, t2, torch.where(kind == SYM_T3, t3, points_cam))
