"""Bounding-box faces and their confidence-weighted least-squares planes (supp. Eq. 11-13).

Face set ``B`` in the order of the paper's supplementary material (Sec. 1.2):
``(y+, y-, x+, x-, z+, z-)``; ``FACE_AXIS[i]`` is the object axis (0 = x, 1 = y, 2 = z) whose
column of the rotation is the outward normal of face ``i`` up to ``FACE_SIGN[i]``. The authors'
release orders its face head ``(y+, x+, z+, x-, z-, y-)``; ``AUTHORS_TO_PAPER_FACES`` reorders such
a tensor: ``paper = authors[..., AUTHORS_TO_PAPER_FACES]``.

A plane is ``normal . x = offset`` with a unit ``normal`` (metres, camera frame), so the signed
distance of a point ``x`` is ``normal . x - offset``. Face planes point outwards (away from the
box centre), like the voting directions that produced them.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

__all__ = [
    "AUTHORS_TO_PAPER_FACES",
    "FACE_AXIS",
    "FACE_NAMES",
    "FACE_SIGN",
    "NUM_FACES",
    "LossInputError",
    "Planes",
    "fit_box_planes",
    "fit_plane_lsq",
    "frame_from_normal",
    "point_plane_distance",
    "vote_points",
]

FACE_NAMES: tuple[str, ...] = ("y+", "y-", "x+", "x-", "z+", "z-")
FACE_AXIS: tuple[int, ...] = (1, 1, 0, 0, 2, 2)
FACE_SIGN: tuple[float, ...] = (1.0, -1.0, 1.0, -1.0, 1.0, -1.0)
NUM_FACES = len(FACE_NAMES)
AUTHORS_TO_PAPER_FACES: tuple[int, ...] = (0, 5, 1, 3, 2, 4)


class LossInputError(ValueError):
    """Inputs of the loss code (targets, predictions, plane fits) with a wrong shape or value."""


class Planes(NamedTuple):
    """Planes ``normal . x = offset``.

    Attributes:
        normal: ``(..., 3)`` unit normals (camera frame).
        offset: ``(...)`` metres, signed distance of the camera origin's projection along
            ``normal`` (the plane's ``D``).
    """

    normal: Tensor
    offset: Tensor


def _check_last(name: str, tensor: Tensor, size: int) -> None:
    if tensor.dim() < 1 or tensor.shape[-1] != size:
        raise LossInputError(
            f"{name} must have a last dimension of {size}, got shape {tuple(tensor.shape)}"
        )


def frame_from_normal(normal: Tensor) -> Tensor:
    """Orthonormal frames whose third column is ``normal``.

    Args:
        normal: ``(..., 3)`` direction (need not be unit; a zero vector gives the camera z axis).

    Returns:
        ``(..., 3, 3)`` rotation matrices ``[e1, e2, n]`` (columns), right handed.
    """
    _check_last("normal", normal, 3)
    norm = torch.linalg.vector_norm(normal, dim=-1, keepdim=True)
    z_axis = torch.zeros_like(normal)
    z_axis[..., 2] = 1.0
    n = torch.where(norm > 1e-12, normal / norm.clamp_min(1e-12), z_axis)
    # Helper axis: camera x unless n is close to it, then camera y.
    helper = torch.zeros_like(n)
    use_y = n[..., 0].abs() > 0.9
    helper[..., 0] = torch.where(use_y, 0.0, 1.0)
    helper[..., 1] = torch.where(use_y, 1.0, 0.0)
    e1 = helper - (helper * n).sum(-1, keepdim=True) * n
    e1 = e1 / torch.linalg.vector_norm(e1, dim=-1, keepdim=True)
    e2 = torch.cross(n, e1, dim=-1)
    return torch.stack([e1, e2, n], dim=-1)


def fit_plane_lsq(
    points: Tensor,
    weights: Tensor,
    frame: Tensor | None = None,
    ridge: float = 1e-9,
) -> Planes:
    """Weighted least-squares plane through points (supp. Eq. 11-13).

    In the coordinates ``q = frame^T (p - m)`` (``m`` the weighted centroid) the plane is
    ``q_z = a_x q_x + a_y q_y + a_d`` and ``A = (C^T W C)^-1 C^T W b`` with ``C = [q_x, q_y, 1]``,
    ``b = q_z`` and ``W = diag(weights)``, i.e. it minimises ``sum_j w_j (C_j A - b_j)^2``.
    With ``frame=None`` this is Eq. 13 in the camera frame itself; passing a frame whose third
    axis is roughly the plane normal keeps the fit well conditioned for planes that contain the
    camera z direction (where Eq. 13 in camera coordinates has no solution). Centring does not
    change the solution, only the conditioning. A small ridge (relative to the spread of the
    points, plus 1e-12; it pulls the slopes towards the frame's third axis) keeps the solve
    finite for degenerate input (all weights zero, collinear points); then the plane's normal
    falls back to the frame's third axis.

    Args:
        points: ``(..., N, 3)`` metres, camera frame.
        weights: ``(..., N)`` non-negative weights (the squared-residual weights).
        frame: optional ``(..., 3, 3)`` orthonormal frames (columns); default the identity.
        ridge: relative Tikhonov regularisation.

    Returns:
        ``Planes`` with normal ``(..., 3)`` oriented along the frame's third axis and
        offset ``(...)`` metres.
    """
    _check_last("points", points, 3)
    if weights.shape != points.shape[:-1]:
        raise LossInputError(
            f"weights must have shape {tuple(points.shape[:-1])} (one per point), "
            f"got {tuple(weights.shape)}"
        )
    w = weights.to(points.dtype).clamp_min(0.0)
    w_sum = w.sum(-1, keepdim=True)
    count = points.shape[-2]
    uniform = torch.full_like(w, 1.0 / max(count, 1))
    w_norm = torch.where(w_sum > 1e-12, w / w_sum.clamp_min(1e-12), uniform)
    centroid = (w_norm.unsqueeze(-1) * points).sum(-2)  # (..., 3)
    centred = points - centroid.unsqueeze(-2)
    if frame is None:
        local = centred
        basis = None
    else:
        if frame.shape != (*points.shape[:-2], 3, 3):
            raise LossInputError(
                f"frame must have shape {(*points.shape[:-2], 3, 3)}, got {tuple(frame.shape)}"
            )
        basis = frame.to(points.dtype)
        local = centred @ basis  # rows: q^T = (p - m)^T F
    ones = torch.ones_like(local[..., :1])
    design = torch.cat([local[..., :2], ones], dim=-1)  # (..., N, 3) = C
    target = local[..., 2:3]  # (..., N, 1) = b
    weighted = design * w_norm.unsqueeze(-1)  # W C
    normal_matrix = design.transpose(-1, -2) @ weighted  # C^T W C  (..., 3, 3)
    rhs = weighted.transpose(-1, -2) @ target  # C^T W b  (..., 3, 1)
    eye = torch.eye(3, dtype=points.dtype, device=points.device)
    spread = normal_matrix[..., 0, 0] + normal_matrix[..., 1, 1]
    damping = (ridge * spread + 1e-12).unsqueeze(-1).unsqueeze(-1)
    solution = torch.linalg.solve(normal_matrix + damping * eye, rhs).squeeze(-1)
    a_x, a_y, a_d = solution.unbind(-1)
    raw = torch.stack([-a_x, -a_y, torch.ones_like(a_x)], dim=-1)
    scale = torch.linalg.vector_norm(raw, dim=-1)
    normal_local = raw / scale.unsqueeze(-1)
    offset_local = a_d / scale
    if basis is None:
        normal = normal_local
    else:
        normal = (basis @ normal_local.unsqueeze(-1)).squeeze(-1)
    offset = offset_local + (normal * centroid).sum(-1)
    return Planes(normal=normal, offset=offset)


def vote_points(points: Tensor, face_normal: Tensor, face_distance: Tensor) -> Tensor:
    """Each point moved onto each face: ``p' = p + n d`` (paper Sec. 3.3).

    Args:
        points: ``(B, N, 3)`` metres, camera frame.
        face_normal: ``(B, N, F, 3)`` unit directions towards the faces.
        face_distance: ``(B, N, F)`` metres.

    Returns:
        ``(B, N, F, 3)`` voted face points, metres, camera frame.
    """
    if points.dim() != 3 or points.shape[-1] != 3:
        raise LossInputError(f"points must be (B, N, 3), got {tuple(points.shape)}")
    expected = (*points.shape[:2], face_distance.shape[-1] if face_distance.dim() else 0)
    if face_distance.shape != expected or face_normal.shape != (*expected, 3):
        raise LossInputError(
            f"face_normal (B, N, F, 3) and face_distance (B, N, F) must match points "
            f"{tuple(points.shape)}; got {tuple(face_normal.shape)} and "
            f"{tuple(face_distance.shape)}"
        )
    return points.unsqueeze(2) + face_normal * face_distance.unsqueeze(-1)


def fit_box_planes(
    points: Tensor,
    face_normal: Tensor,
    face_distance: Tensor,
    weights: Tensor,
    ridge: float = 1e-9,
) -> Planes:
    """Planes of all box faces from the point-wise votes (paper Sec. 3.3, supp. Sec. 2).

    Every face is fitted to its voted points ``p + n d`` by ``fit_plane_lsq`` in a frame whose
    third axis is the weighted mean voting direction of that face (no gradient through the frame
    choice), so the plane normal points the way the votes do (outwards).

    Args:
        points: ``(B, N, 3)`` metres, camera frame.
        face_normal: ``(B, N, F, 3)`` unit directions.
        face_distance: ``(B, N, F)`` metres.
        weights: ``(B, N, F)`` least-squares weights (e.g. confidences, or their squares for
            Eq. 13's ``W^T W``).

    Returns:
        ``Planes`` with normal ``(B, F, 3)`` and offset ``(B, F)``.
    """
    voted = vote_points(points, face_normal, face_distance)  # (B, N, F, 3)
    if weights.shape != face_distance.shape:
        raise LossInputError(
            f"weights must have shape {tuple(face_distance.shape)}, got {tuple(weights.shape)}"
        )
    with torch.no_grad():
        w = weights.clamp_min(0.0).unsqueeze(-1)
        reference = (w * face_normal).sum(1)  # (B, F, 3)
        fallback = face_normal.sum(1)
        weak = torch.linalg.vector_norm(reference, dim=-1, keepdim=True) < 1e-9
        reference = torch.where(weak, fallback, reference)
        frame = frame_from_normal(reference)  # (B, F, 3, 3)
    return fit_plane_lsq(voted.transpose(1, 2), weights.transpose(1, 2), frame, ridge)


def point_plane_distance(planes: Planes, points: Tensor) -> Tensor:
    """Signed distances ``normal . x - offset``.

    Args:
        planes: normal ``(..., 3)``, offset ``(...)``.
        points: ``(..., 3)`` metres, broadcastable against the planes.

    Returns:
        ``(...)`` metres, positive on the side the normal points to.
    """
    return (planes.normal * points).sum(-1) - planes.offset
