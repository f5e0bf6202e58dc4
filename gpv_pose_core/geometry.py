"""Closed-form pose recovery from the network's outputs (paper Eq. 2-3, supp. Eq. 14-20).

Conventions: rotation matrices map object coordinates to camera coordinates and act on column
vectors, so column 0 is the object x axis in the camera frame (``r_x``), column 1 the y axis
(``r_y``), column 2 the z axis. Translations are metres in the camera frame; sizes are full box
extents in metres.

Calibration (batched, no loop over objects): with ``theta`` the angle between the predicted
``r_y`` and ``r_x`` and ``k = normalise(r_y x r_x)`` the normal of their plane,

- ``r_y`` turns by ``theta_y = c_x / (c_x + c_y) * (theta - pi/2)`` about ``k`` (towards ``r_x``
  when ``theta > pi/2``),
- ``r_x`` turns by ``theta_x = c_y / (c_x + c_y) * (theta - pi/2)`` about ``-k`` (towards
  ``r_y``),

so the two meet at a right angle and the more confident axis moves less (Rodrigues' formula).
For rotationally symmetric categories (``y_only``) the authors set ``c_x = 0`` at inference:
``r_y`` is kept as predicted and ``r_x`` does all the turning. The matrix is then built y-first
as the authors do: ``y = r_y'``, ``z = normalise(r_x' x y)``, ``x = y x z``.

Deterministic fallbacks, so every input gives a proper rotation (orthonormal, det +1):

- a zero-length or non-finite ``r_y`` is replaced by ``(0, 1, 0)``, ``r_x`` by ``(1, 0, 0)``
  (an all-zero prediction gives the identity);
- non-finite or negative confidences count as 0; when ``c_x + c_y`` is 0 the correction is split
  evenly (``y_only`` still keeps ``r_y``);
- parallel or antiparallel axes (``|r_y x r_x| < 1e-6``) have no common plane; the plane normal
  is then ``normalise(r_y x e)`` with ``e`` the camera axis least aligned with ``r_y`` and the
  rule above applies unchanged (``theta`` is 0 or pi).
"""

from __future__ import annotations

import math
from typing import NamedTuple, Protocol

import torch
from torch import Tensor

from gpv_pose_core.categories import CATEGORIES

__all__ = [
    "GeometryError",
    "RecoveredPose",
    "average_pose_samples",
    "calibrate_axes",
    "calibrate_rotation",
    "rotation_from_axes_y_first",
    "recover_pose",
    "symmetric_y_only",
]

_PARALLEL_EPS = 1e-6
_ZERO_EPS = 1e-12


class GeometryError(ValueError):
    """Inputs of pose recovery with wrong shapes or types."""


class _PoseFields(Protocol):
    """What recover_pose reads: the fields shared by PoseOutput and GPVOutput."""

    @property
    def rot_y(self) -> Tensor: ...
    @property
    def rot_x(self) -> Tensor: ...
    @property
    def conf_y(self) -> Tensor: ...
    @property
    def conf_x(self) -> Tensor: ...
    @property
    def translation(self) -> Tensor: ...
    @property
    def size_residual(self) -> Tensor: ...


class RecoveredPose(NamedTuple):
    """A batch of recovered poses.

    Attributes:
        rotation: ``(B, 3, 3)`` object -> camera rotation, proper (det +1).
        translation: ``(B, 3)`` object centre in the camera frame, metres.
        size: ``(B, 3)`` full box extents along the object's x, y, z, metres.
    """

    rotation: Tensor
    translation: Tensor
    size: Tensor


def _work_dtype(t: Tensor) -> torch.dtype:
    return torch.float64 if t.dtype == torch.float64 else torch.float32


def _sanitise_axis(v: Tensor, default: tuple[float, float, float]) -> Tensor:
    """Unit vectors ``(..., 3)``; zero-length or non-finite rows become ``default``."""
    finite = torch.isfinite(v).all(dim=-1, keepdim=True)
    v = torch.where(finite, v, torch.zeros_like(v))
    norm = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    fallback = torch.tensor(default, dtype=v.dtype, device=v.device).expand_as(v)
    ok = norm > _ZERO_EPS
    return torch.where(ok, v / norm.clamp_min(_ZERO_EPS), fallback)


def _sanitise_confidence(c: Tensor) -> Tensor:
    c = torch.where(torch.isfinite(c), c, torch.zeros_like(c))
    return c.clamp_min(0.0)


def _rotate(v: Tensor, axis: Tensor, angle: Tensor) -> Tensor:
    """Rodrigues: rotate ``v (..., 3)`` about unit ``axis (..., 3)`` by ``angle (...,)`` rad."""
    cos = torch.cos(angle).unsqueeze(-1)
    sin = torch.sin(angle).unsqueeze(-1)
    dot = (axis * v).sum(dim=-1, keepdim=True)
    return v * cos + torch.linalg.cross(axis, v) * sin + axis * dot * (1.0 - cos)


def _check_batch(rot_y: Tensor, rot_x: Tensor, conf_y: Tensor, conf_x: Tensor) -> None:
    if rot_y.shape[-1:] != (3,) or rot_y.shape != rot_x.shape:
        raise GeometryError(
            f"rot_y and rot_x must both be (B, 3), got {tuple(rot_y.shape)} and "
            f"{tuple(rot_x.shape)}"
        )
    batch = rot_y.shape[:-1]
    if conf_y.shape != batch or conf_x.shape != batch:
        raise GeometryError(
            f"conf_y and conf_x must be {tuple(batch)} to match the axes, got "
            f"{tuple(conf_y.shape)} and {tuple(conf_x.shape)}"
        )


def calibrate_axes(
    rot_y: Tensor,
    rot_x: Tensor,
    conf_y: Tensor,
    conf_x: Tensor,
    y_only: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Confidence-weighted calibration of the two predicted axes (module docstring).

    Args:
        rot_y, rot_x: ``(B, 3)`` predicted object y and x axes in the camera frame (any length).
        conf_y, conf_x: ``(B,)`` their confidences (>= 0).
        y_only: ``(B,)`` bool, True for rotationally symmetric categories (``c_x`` set to 0,
            ``r_y`` kept). None: all False.

    Returns:
        ``(r_y', r_x')``, each ``(B, 3)`` unit, mutually perpendicular, float32 (float64 for
        float64 input).
    """
    _check_batch(rot_y, rot_x, conf_y, conf_x)
    dtype = _work_dtype(rot_y)
    y = _sanitise_axis(rot_y.to(dtype), (0.0, 1.0, 0.0))
    x = _sanitise_axis(rot_x.to(dtype), (1.0, 0.0, 0.0))
    c_y = _sanitise_confidence(conf_y.to(dtype))
    c_x = _sanitise_confidence(conf_x.to(dtype))
    if y_only is None:
        y_only = torch.zeros(c_y.shape, dtype=torch.bool, device=c_y.device)
    else:
        y_only = torch.as_tensor(y_only, device=c_y.device).to(torch.bool)
        if y_only.shape != c_y.shape:
            raise GeometryError(
                f"y_only must be {tuple(c_y.shape)} bool, got {tuple(y_only.shape)}"
            )
    c_x = torch.where(y_only, torch.zeros_like(c_x), c_x)

    # Plane normal k = normalise(y x x); for (anti)parallel axes a fixed perpendicular of y.
    normal = torch.linalg.cross(y, x)
    normal_len = torch.linalg.vector_norm(normal, dim=-1, keepdim=True)
    eye = torch.eye(3, dtype=dtype, device=y.device)
    least_aligned = eye[torch.argmin(y.abs(), dim=-1)]
    backup = torch.linalg.cross(y, least_aligned)
    backup = backup / torch.linalg.vector_norm(backup, dim=-1, keepdim=True)
    parallel = normal_len < _PARALLEL_EPS
    k = torch.where(parallel, backup, normal / normal_len.clamp_min(_ZERO_EPS))

    theta = torch.acos((y * x).sum(dim=-1).clamp(-1.0, 1.0))
    excess = theta - math.pi / 2
    total = c_x + c_y
    share_y = torch.where(total > 0, c_x / total.clamp_min(_ZERO_EPS), torch.full_like(total, 0.5))
    share_y = torch.where(y_only, torch.zeros_like(share_y), share_y)
    y_new = _rotate(y, k, share_y * excess)
    x_new = _rotate(x, k, -(1.0 - share_y) * excess)
    y_new = y_new / torch.linalg.vector_norm(y_new, dim=-1, keepdim=True)
    x_new = x_new / torch.linalg.vector_norm(x_new, dim=-1, keepdim=True)
    return y_new, x_new


def rotation_from_axes_y_first(
    rot_y: Tensor, rot_x: Tensor, normal_hint: Tensor | None = None
) -> Tensor:
    """The authors' y-first matrix: ``y = r_y``, ``z = normalise(r_x x y)``, ``x = y x z``.

    Args:
        rot_y, rot_x: ``(B, 3)`` axes, ``rot_y`` unit (use :func:`calibrate_axes` first).
        normal_hint: ``(B, 3)`` unit vector perpendicular to ``rot_y`` used as ``-z`` where
            ``r_x x y`` vanishes; None: a fixed perpendicular of ``rot_y``.

    Returns:
        ``(B, 3, 3)`` proper rotations with columns ``(x, y, z)``.
    """
    y = _sanitise_axis(rot_y, (0.0, 1.0, 0.0))
    z = torch.linalg.cross(rot_x, y)
    z_len = torch.linalg.vector_norm(z, dim=-1, keepdim=True)
    if normal_hint is None:
        eye = torch.eye(3, dtype=y.dtype, device=y.device)
        least_aligned = eye[torch.argmin(y.abs(), dim=-1)]
        normal_hint = torch.linalg.cross(y, least_aligned)
        normal_hint = normal_hint / torch.linalg.vector_norm(normal_hint, dim=-1, keepdim=True)
    z = torch.where(z_len < _PARALLEL_EPS, -normal_hint, z / z_len.clamp_min(_ZERO_EPS))
    x = torch.linalg.cross(y, z)
    x = x / torch.linalg.vector_norm(x, dim=-1, keepdim=True)
    return torch.stack((x, y, z), dim=-1)


def calibrate_rotation(
    rot_y: Tensor,
    rot_x: Tensor,
    conf_y: Tensor,
    conf_x: Tensor,
    y_only: Tensor | None = None,
) -> Tensor:
    """Rotation matrices from the predicted axes and confidences (paper Eq. 2-3).

    Args:
        rot_y, rot_x: ``(B, 3)`` predicted object y and x axes in the camera frame.
        conf_y, conf_x: ``(B,)`` confidences.
        y_only: ``(B,)`` bool, True for rotationally symmetric categories (``r_y`` kept as
            predicted). None: all False.

    Returns:
        ``(B, 3, 3)`` object -> camera rotations, orthonormal with det +1 for every input
        (module docstring for the fallbacks); float32, or float64 for float64 input.

    Example:
        >>> import torch
        >>> R = calibrate_rotation(torch.tensor([[0., 1, 0]]), torch.tensor([[1., 0, 0]]),
        ...                        torch.tensor([0.9]), torch.tensor([0.8]))
        >>> torch.allclose(R, torch.eye(3).unsqueeze(0))
        True
    """
    y_new, x_new = calibrate_axes(rot_y, rot_x, conf_y, conf_x, y_only)
    return rotation_from_axes_y_first(y_new, x_new)


def symmetric_y_only(category_index: Tensor) -> Tensor:
    """``(B,)`` bool: True for categories rotationally symmetric about y with the handle visible
    (bottle, bowl, can), the authors' inference rule. ``category_index`` is 0-based ``(B,)``."""
    table = torch.tensor(
        [c.symmetry[0] == 1 for c in CATEGORIES], dtype=torch.bool, device=category_index.device
    )
    return table[category_index.long()]


#: Smallest box extent ``recover_pose`` returns, metres (1 mm).
MIN_SIZE_M = 1e-3


def recover_pose(
    output: _PoseFields,
    category_index: Tensor,
    mean_sizes_m: Tensor,
    y_only: Tensor | None = None,
) -> RecoveredPose:
    """Rotation, translation and size from a ``PoseOutput`` or ``GPVOutput``.

    Args:
        output: the network's pose fields (``rot_y``, ``rot_x``, ``conf_y``, ``conf_x``
            ``(B, 3)/(B,)``, ``translation (B, 3)`` metres camera frame, already including the
            point mean, ``size_residual (B, 3)`` metres).
        category_index: ``(B,)`` 0-based category index.
        mean_sizes_m: ``(6, 3)`` mean full extents per category index, metres.
        y_only: ``(B,)`` bool symmetric rule; None: :func:`symmetric_y_only` of the categories.

    Returns:
        :class:`RecoveredPose` with ``rotation (B, 3, 3)``, ``translation (B, 3)`` (the
        network's translation) and
        ``size = max(size_residual + mean_sizes_m[category_index], MIN_SIZE_M)``, all float32
        (float64 for float64 input).
    """
    category_index = torch.as_tensor(category_index, device=output.rot_y.device).long()
    batch = output.rot_y.shape[:-1]
    if category_index.shape != batch:
        raise GeometryError(
            f"category_index must be {tuple(batch)}, got {tuple(category_index.shape)}"
        )
    mean_sizes_m = torch.as_tensor(mean_sizes_m, device=output.rot_y.device)
    if mean_sizes_m.ndim != 2 or mean_sizes_m.shape[1] != 3:
        raise GeometryError(f"mean_sizes_m must be (C, 3) metres, got {tuple(mean_sizes_m.shape)}")
    if category_index.numel() and (
        int(category_index.min()) < 0 or int(category_index.max()) >= mean_sizes_m.shape[0]
    ):
        raise GeometryError(
            f"category_index must lie in 0..{mean_sizes_m.shape[0] - 1}, got "
            f"{category_index.tolist()}"
        )
    if y_only is None:
        y_only = symmetric_y_only(category_index)
    rotation = calibrate_rotation(output.rot_y, output.rot_x, output.conf_y, output.conf_x, y_only)
    dtype = rotation.dtype
    translation = output.translation.to(dtype)
    size = output.size_residual.to(dtype) + mean_sizes_m.to(dtype)[category_index]
    # A residual below minus the mean size would give a non-positive extent, which no box has:
    # clamp to MIN_SIZE_M (the network is then far off; the size shows it, NaN stays NaN).
    size = torch.clamp(size, min=MIN_SIZE_M)
    return RecoveredPose(rotation=rotation, translation=translation, size=size)


def average_pose_samples(pose: RecoveredPose, samples: int, y_only: Tensor) -> RecoveredPose:
    """One pose per object from ``samples`` recovered estimates of each (independent draws).

    The batch holds each object's estimates one after another (rows ``i * samples`` to
    ``(i + 1) * samples - 1`` are object ``i``'s). Per object, the rotation is the chordal L2
    mean of the estimates' rotations (the rotation nearest, in the Frobenius norm, to their
    mean matrix; SVD, determinant kept +1). For a ``y_only`` object (rotationally symmetric
    about y, whose x axis is arbitrary) it is built from the mean of the estimates' unit y axes
    instead, with the first estimate's x axis made perpendicular to it; a mean y shorter than
    1e-6 (estimates pointing opposite ways) keeps the first estimate's rotation. Translation
    (metres) and size (metres) are plain means.

    Args:
        pose: :class:`RecoveredPose` with a leading batch of ``B * samples``.
        samples: estimates per object, >= 1 (1 returns ``pose`` unchanged).
        y_only: ``(B,)`` bool, per object.

    Returns:
        :class:`RecoveredPose` with a leading batch of ``B``.

    Raises:
        GeometryError: ``samples`` below 1 or not dividing the batch, or ``y_only`` not ``(B,)``.
    """
    rows = pose.rotation.shape[0]
    if samples < 1 or rows % samples:
        raise GeometryError(f"samples must be >= 1 and divide the batch of {rows}, got {samples}")
    count = rows // samples
    y_only = torch.as_tensor(y_only, device=pose.rotation.device).bool()
    if y_only.shape != (count,):
        raise GeometryError(f"y_only must be ({count},), got {tuple(y_only.shape)}")
    if samples == 1:
        return pose
    rotations = pose.rotation.view(count, samples, 3, 3)
    u, _, vh = torch.linalg.svd(rotations.mean(dim=1))
    flip = torch.ones(count, 3, dtype=u.dtype, device=u.device)
    flip[:, 2] = torch.sign(torch.linalg.det(u @ vh))
    chordal = u @ (flip.unsqueeze(-1) * vh)
    # y_only: mean y axis, the first estimate's x made perpendicular to it
    first = rotations[:, 0]
    y_mean = rotations[..., 1].mean(dim=1)
    y_norm = torch.linalg.vector_norm(y_mean, dim=-1, keepdim=True)
    y_axis = y_mean / y_norm.clamp_min(_PARALLEL_EPS)
    x_axis = first[..., 0] - (first[..., 0] * y_axis).sum(-1, keepdim=True) * y_axis
    x_norm = torch.linalg.vector_norm(x_axis, dim=-1, keepdim=True)
    x_axis = x_axis / x_norm.clamp_min(_PARALLEL_EPS)
    about_y = torch.stack([x_axis, y_axis, torch.linalg.cross(x_axis, y_axis)], dim=-1)
    usable = ((y_norm > _PARALLEL_EPS) & (x_norm > _PARALLEL_EPS)).view(count, 1, 1)
    about_y = torch.where(usable, about_y, first)
    rotation = torch.where(y_only.view(count, 1, 1), about_y, chordal)
    return RecoveredPose(
        rotation=rotation,
        translation=pose.translation.view(count, samples, 3).mean(dim=1),
        size=pose.size.view(count, samples, 3).mean(dim=1),
    )
