"""GPV-Pose training losses: L_Basic, L_BB and L_PC (paper Sec. 3, supplementary Sec. 1-4).

``compute_losses(output, targets, config)`` returns the unweighted value of every enabled term
and ``"total"``, the weighted objective

    total = lambda_basic * (lambda_rot * rot + lambda_1 * rot_conf + lambda_trans * trans
                            + lambda_size * size
                            + lambda_2 * (recon + lambda_s * recon_consistency)
                            + lambda_face_dir * face_dir + lambda_face_dis * face_dis
                            + lambda_3 * face_conf)
          + lambda_bb * (lambda_6 * bb_rot + lambda_7 * bb_trans + lambda_8 * bb_size)
          + lambda_pc * (lambda_4 * pc_match + lambda_5 * pc_size)

Conventions: metres, camera frame; rotations map object to camera coordinates and their columns
are the object x, y, z axes; faces ordered as ``box_planes.FACE_NAMES`` (y+, y-, x+, x-, z+, z-).
Every L1 term is a mean absolute difference (``nn.L1Loss`` style). Terms summed over faces in the
paper are divided by the number of summands (6 faces, 3 face pairs or 3 positive faces) so that
they keep the scale of one face; faces that are switched off for a sample count as zero.
Samples whose rotation about y is ambiguous (``targets.y_only``: bottle, bowl, can, mug without
a visible handle) supervise only r_y and the y faces.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import torch
from torch import Tensor

from gpv_pose_core.model.network import GPVOutput
from gpv_pose_core.training.box_planes import (
    FACE_AXIS,
    FACE_SIGN,
    NUM_FACES,
    LossInputError,
    Planes,
    fit_box_planes,
    point_plane_distance,
)
from gpv_pose_core.training.loss_targets import LossTargets
from gpv_pose_core.training.symmetry import pose_symmetric_points

__all__ = [
    "LossConfig",
    "LossConfigError",
    "LossInputError",
    "TERM_NAMES",
    "box_plane_losses",
    "calibrated_rotation",
    "compute_losses",
    "face_confidence_loss",
    "face_confidence_target",
    "face_direction_loss",
    "face_distance_loss",
    "point_matching_loss",
    "point_size_loss",
    "point_size_score",
    "reconstruction_consistency_loss",
    "reconstruction_loss",
    "rotation_confidence_loss",
    "rotation_loss",
    "size_loss",
    "term_weights",
    "translation_loss",
]

TERM_NAMES: tuple[str, ...] = (
    "rot",
    "rot_conf",
    "trans",
    "size",
    "recon",
    "recon_consistency",
    "face_dir",
    "face_dis",
    "face_conf",
    "bb_rot",
    "bb_trans",
    "bb_size",
    "pc_match",
    "pc_size",
)

_EPS = 1e-12
_POSITIVE_FACES = (2, 0, 4)  # x+, y+, z+ in FACE_NAMES order
_FACE_PAIRS = ((2, 3), (0, 1), (4, 5))  # (x+, x-), (y+, y-), (z+, z-)


class LossConfigError(ValueError):
    """A loss configuration with an unknown key or a value of the wrong type or range."""


@dataclass(frozen=True)
class LossConfig:
    """Weights, constants and ablation switches of the GPV-Pose objective.

    Defaults are the paper's (REFERENCE §5): ``{lambda_1..lambda_8, lambda_basic, lambda_bb,
    lambda_pc} = {1/8, 1/8, 1/8, 1, 1, 1, 1, 1, 8, 1, 1}``, ``k1 = 13.7``, ``k2 = 1/303.5``,
    ``k_s = 10``, ``k_n = 0.5``, ``k_p = 1``; the supplementary's ``lambda_rot = lambda_trans =
    lambda_size = lambda_s = 1``. The face direction/distance weights are not given in the paper
    and default to 1.

    Switches (paper Tab. 2): ``use_rot_conf`` (A1 -> A2: confidence-aware rotation; off, the
    confidence term is dropped and both axes count equally in the calibration),
    ``use_sym_recon`` (A2 -> A3: symmetry-aware reconstruction; off, the reconstruction target is
    the input itself), ``use_recon`` (the reconstruction branch at all), ``use_face`` (the
    point-wise voting supervision), ``use_bb`` with ``use_bb_rot``, ``use_bb_trans``,
    ``use_bb_size`` (B1-B4), ``use_pc`` with ``use_pc_match``, ``use_pc_size`` (C1-C2).

    Other options: ``face_conf_squared`` (voting confidence target ``exp(-|e|^2 / k2)`` as the
    authors' release; False: ``exp(-|e| / k2)`` as Eq. 6 is printed), ``plane_weight_power``
    (least-squares weight = confidence ** power; 2 is Eq. 13's ``W^T W``, 1 the authors'
    release), ``detach_vote_confidence`` (no gradient from L_BB into the confidences, as the
    release), ``detach_conf_targets`` (confidence targets are constants),
    ``pc_size_softness_m`` (metres; 0 = the paper's hard inside/outside step in L_PC(s), whose
    gradient only ever shrinks the box; > 0 = our tanh relaxation, see ``point_size_score``).
    """

    lambda_1: float = 1.0 / 8.0
    lambda_2: float = 1.0 / 8.0
    lambda_3: float = 1.0 / 8.0
    lambda_4: float = 1.0
    lambda_5: float = 1.0
    lambda_6: float = 1.0
    lambda_7: float = 1.0
    lambda_8: float = 1.0
    lambda_basic: float = 8.0
    lambda_bb: float = 1.0
    lambda_pc: float = 1.0
    lambda_rot: float = 1.0
    lambda_trans: float = 1.0
    lambda_size: float = 1.0
    lambda_s: float = 1.0
    lambda_face_dir: float = 1.0
    lambda_face_dis: float = 1.0
    k1: float = 13.7
    k2: float = 1.0 / 303.5
    k_s: float = 10.0
    k_n: float = 0.5
    k_p: float = 1.0
    pc_size_softness_m: float = 0.002
    use_rot_conf: bool = True
    use_recon: bool = True
    use_sym_recon: bool = True
    use_face: bool = True
    use_bb: bool = True
    use_bb_rot: bool = True
    use_bb_trans: bool = True
    use_bb_size: bool = True
    use_pc: bool = True
    use_pc_match: bool = True
    use_pc_size: bool = True
    face_conf_squared: bool = True
    plane_weight_power: float = 2.0
    detach_vote_confidence: bool = True
    detach_conf_targets: bool = True

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if field.type in ("bool", bool):
                if not isinstance(value, bool):
                    raise LossConfigError(
                        f"loss option {field.name} must be true or false, got {value!r}"
                    )
                continue
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise LossConfigError(f"loss option {field.name} must be a number, got {value!r}")
            if not math.isfinite(value) or value < 0:
                raise LossConfigError(
                    f"loss option {field.name} must be finite and >= 0, got {value!r}"
                )
        if self.k2 <= 0:
            raise LossConfigError(f"k2 must be > 0 (it divides the error), got {self.k2!r}")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | None) -> LossConfig:
        """Build a config from a mapping (e.g. a YAML section); missing keys keep defaults.

        Raises:
            LossConfigError: an unknown key (the message lists the known ones) or a bad value.
        """
        if values is None:
            return cls()
        if not isinstance(values, Mapping):
            raise LossConfigError(f"loss config must be a mapping, got {type(values).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise LossConfigError(
                f"unknown loss option(s) {unknown}; known options: {sorted(known)}"
            )
        converted: dict[str, Any] = {}
        for field in dataclasses.fields(cls):
            if field.name not in values:
                continue
            value = values[field.name]
            if field.type not in ("bool", bool) and isinstance(value, int | float):
                value = float(value) if not isinstance(value, bool) else value
            converted[field.name] = value
        return cls(**converted)

    def to_dict(self) -> dict[str, Any]:
        """All options as a plain dict (round-trips through ``from_dict``)."""
        return dataclasses.asdict(self)


class _Prediction(Protocol):
    """What the losses read from a network output (``GPVOutput`` fields)."""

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

    @property
    def recon(self) -> Tensor: ...

    @property
    def face_normal(self) -> Tensor: ...

    @property
    def face_distance(self) -> Tensor: ...

    @property
    def face_confidence(self) -> Tensor: ...


def _normalise(vectors: Tensor) -> Tensor:
    """Unit vectors with a finite gradient at zero (a zero vector stays zero)."""
    return vectors / torch.sqrt((vectors * vectors).sum(-1, keepdim=True) + _EPS)


def _masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    weights = mask.to(values.dtype)
    return (values * weights).sum() / weights.sum().clamp_min(1.0)


def calibrated_rotation(rot_y: Tensor, rot_x: Tensor, conf_y: Tensor, conf_x: Tensor) -> Tensor:
    """Confidence-weighted calibration of two predicted axes into a rotation (paper Eq. 2-3).

    The angle ``theta`` between r_x and r_y is split as ``theta_y = c_x / (c_x + c_y) *
    (theta - pi/2)`` and ``theta_x = c_y / (c_x + c_y) * (theta - pi/2)``; each vector turns by
    its share in the plane of both (axis ``r_x x r_y``) so that they become perpendicular. The
    matrix is built y first: ``y = r_y'``, ``z = normalise(r_x' x y)``, ``x = y x z``.
    Differentiable; finite for zero or parallel inputs (then the result need not be a rotation).
    This is the training twin of :func:`gpv_pose_core.geometry.calibrate_rotation` (tested to
    agree with it): inference's version guarantees a proper rotation for every input through
    fallbacks whose gradients are not finite at degenerate inputs, which training cannot have.

    Args:
        rot_y, rot_x: ``(B, 3)`` predicted object y and x axes (camera frame).
        conf_y, conf_x: ``(B,)`` non-negative confidences (``conf_x = 0`` keeps r_y exactly).

    Returns:
        ``(B, 3, 3)`` rotation, object -> camera, columns x, y, z.
    """
    y = _normalise(rot_y)
    x = _normalise(rot_x)
    cos = (x * y).sum(-1).clamp(-1.0 + 1e-6, 1.0 - 1e-6)
    excess = torch.acos(cos) - math.pi / 2.0  # (B,)
    weight = conf_x + conf_y + 1e-8
    angle_y = conf_x / weight * excess
    angle_x = conf_y / weight * excess
    axis = _normalise(torch.cross(x, y, dim=-1))
    # Turning y about axis = x cross y by -angle_y moves it towards x; x by +angle_x towards y.
    y_new = y * torch.cos(angle_y).unsqueeze(-1) - torch.cross(axis, y, dim=-1) * torch.sin(
        angle_y
    ).unsqueeze(-1)
    x_new = x * torch.cos(angle_x).unsqueeze(-1) + torch.cross(axis, x, dim=-1) * torch.sin(
        angle_x
    ).unsqueeze(-1)
    y_axis = _normalise(y_new)
    z_axis = _normalise(torch.cross(x_new, y_axis, dim=-1))
    x_axis = torch.cross(y_axis, z_axis, dim=-1)
    return torch.stack([x_axis, y_axis, z_axis], dim=-1)


# ---------------------------------------------------------------------------------------------
# L_Basic
# ---------------------------------------------------------------------------------------------


def rotation_loss(rot_y: Tensor, rot_x: Tensor, targets: LossTargets) -> Tensor:
    """Supp. Eq. 1: ``|r_y^gt - r_y|_1 + |r_x^gt - r_x|_1`` (mean over components).

    The r_x part is averaged over the samples that are not ``y_only`` (0 if there are none).
    Predicted vectors are normalised first.
    """
    gt_x = targets.rotation[:, :, 0]
    gt_y = targets.rotation[:, :, 1]
    loss_y = (_normalise(rot_y) - gt_y).abs().mean()
    per_x = (_normalise(rot_x) - gt_x).abs().mean(-1)
    return loss_y + _masked_mean(per_x, ~targets.y_only)


def _rotation_conf_target(rot: Tensor, gt: Tensor, k1: float) -> Tensor:
    error = _normalise(rot) - gt
    return torch.exp(-k1 * (error * error).sum(-1))


def rotation_confidence_loss(
    rot_y: Tensor,
    rot_x: Tensor,
    conf_y: Tensor,
    conf_x: Tensor,
    targets: LossTargets,
    k1: float = 13.7,
    detach_target: bool = True,
) -> Tensor:
    """Paper Eq. 1: ``sum_i |c_i - exp(-k1 |r_i - r_i^gt|^2)|`` for i in {y, x}.

    Mean over samples; the x part only over samples that are not ``y_only``.
    """
    target_y = _rotation_conf_target(rot_y, targets.rotation[:, :, 1], k1)
    target_x = _rotation_conf_target(rot_x, targets.rotation[:, :, 0], k1)
    if detach_target:
        target_y, target_x = target_y.detach(), target_x.detach()
    loss_y = (conf_y - target_y).abs().mean()
    return loss_y + _masked_mean((conf_x - target_x).abs(), ~targets.y_only)


def translation_loss(translation: Tensor, targets: LossTargets) -> Tensor:
    """Supp. Eq. 3: ``|t_gt - t|_1`` (metres, mean over components)."""
    return (translation - targets.translation_m).abs().mean()


def size_loss(size_residual: Tensor, targets: LossTargets) -> Tensor:
    """Supp. Eq. 5: ``|s_gt - s|_1`` with ``s = s_* + C_m``, i.e. the residual vs
    ``s_gt - C_m`` (metres, mean over components)."""
    return (size_residual - targets.size_residual_m).abs().mean()


def reconstruction_loss(recon: Tensor, target: Tensor) -> Tensor:
    """Supp. Eq. 23: ``|P'_s - G(P)|_1`` (mean over points and components).

    Args:
        recon: ``(B, N, 3)`` predicted (symmetric) points, metres, camera frame.
        target: ``(B, N, 3)`` e.g. ``targets.recon_target_m`` or the input points.
    """
    if recon.shape != target.shape:
        raise LossInputError(
            f"recon {tuple(recon.shape)} and its target {tuple(target.shape)} differ in shape"
        )
    return (recon - target).abs().mean()


def reconstruction_consistency_loss(
    recon: Tensor, rotation: Tensor, translation: Tensor, targets: LossTargets
) -> Tensor:
    """Supp. Eq. 32: ``|P'_s - eps(P)|_1`` with ``eps`` of Eq. 25-31 from the predicted pose.

    Args:
        recon: ``(B, N, 3)`` predicted symmetric points, metres.
        rotation: ``(B, 3, 3)`` calibrated predicted rotation (its y and z columns are used).
        translation: ``(B, 3)`` predicted translation, metres.
    """
    implied = pose_symmetric_points(
        targets.points_m, rotation[:, :, 1], rotation[:, :, 2], translation, targets.symmetry_type
    )
    return (recon - implied).abs().mean()


def _face_mean(per_face: Tensor, mask: Tensor, summands: int = NUM_FACES) -> Tensor:
    """(B, F) values -> masked sum over faces / summands, mean over the batch."""
    return (per_face * mask.to(per_face.dtype)).sum(-1).div(summands).mean()


def face_direction_loss(face_normal: Tensor, targets: LossTargets) -> Tensor:
    """Point-wise face directions vs the GT outward face normals (L1, Sec. 3.3).

    Args:
        face_normal: ``(B, N, 6, 3)`` predicted unit directions.
    """
    diff = (face_normal - targets.face_direction.unsqueeze(1)).abs().mean(-1)  # (B, N, 6)
    return _face_mean(diff.mean(1), targets.face_valid)


def face_distance_loss(face_distance: Tensor, targets: LossTargets) -> Tensor:
    """Point-wise face distances vs ``f_j^i(p_j)`` (paper Eq. 7), L1 in metres.

    Args:
        face_distance: ``(B, N, 6)`` metres.
    """
    diff = (face_distance - targets.face_distance_m).abs()  # (B, N, 6)
    return _face_mean(diff.mean(1), targets.face_valid)


def face_confidence_target(
    face_normal: Tensor,
    face_distance: Tensor,
    targets: LossTargets,
    k2: float = 1.0 / 303.5,
    squared: bool = True,
) -> Tensor:
    """Paper Eq. 6 target ``exp(-|d n - f r^gt| / k2)`` (``|.|^2`` when ``squared``).

    Returns:
        ``(B, N, 6)`` in (0, 1].
    """
    vote = face_normal * face_distance.unsqueeze(-1)
    gt_vote = targets.face_direction.unsqueeze(1) * targets.face_distance_m.unsqueeze(-1)
    error_sq = ((vote - gt_vote) ** 2).sum(-1)
    error = error_sq if squared else torch.sqrt(error_sq + _EPS)
    return torch.exp(-error / k2)


def face_confidence_loss(
    face_normal: Tensor,
    face_distance: Tensor,
    face_confidence: Tensor,
    targets: LossTargets,
    k2: float = 1.0 / 303.5,
    squared: bool = True,
    detach_target: bool = True,
) -> Tensor:
    """Paper Eq. 6: ``|c_j^i - exp(-|d_j^i n_j^i - f_j^i r_i^gt| / k2)|_1``."""
    target = face_confidence_target(face_normal, face_distance, targets, k2, squared)
    if detach_target:
        target = target.detach()
    diff = (face_confidence - target).abs()  # (B, N, 6)
    return _face_mean(diff.mean(1), targets.face_valid)


# ---------------------------------------------------------------------------------------------
# L_BB
# ---------------------------------------------------------------------------------------------


def _face_axes(rotation: Tensor) -> Tensor:
    """Outward face normals of a box with this rotation: ``(B, 6, 3)``."""
    axis = torch.tensor(FACE_AXIS, device=rotation.device)
    sign = torch.tensor(FACE_SIGN, dtype=rotation.dtype, device=rotation.device)
    return rotation[:, :, axis].transpose(1, 2) * sign.view(1, NUM_FACES, 1)


def box_plane_losses(
    planes: Planes,
    rotation: Tensor,
    translation: Tensor,
    size: Tensor,
    face_valid: Tensor,
) -> tuple[Tensor, Tensor, Tensor]:
    """L_BB of paper Sec. 3.5 / supp. Eq. 7-10 between voted face planes and the pose.

    ``mu_i = |N_i . t - D_i|`` is the distance of the predicted centre to face plane ``i``.
    bb_rot: ``sum_i |r'_i - N_i|_1`` (``r'_i`` the calibrated predicted face normal);
    bb_trans: ``sum_{x,y,z} |mu_+ - mu_-|``; bb_size: ``sum_i |mu_i - s_i / 2|``.

    Args:
        planes: normal ``(B, 6, 3)``, offset ``(B, 6)`` from ``fit_box_planes``.
        rotation: ``(B, 3, 3)`` calibrated predicted rotation.
        translation: ``(B, 3)`` predicted translation, metres.
        size: ``(B, 3)`` predicted full extents, metres.
        face_valid: ``(B, 6)`` bool, faces that take part.

    Returns:
        ``(bb_rot, bb_trans, bb_size)`` scalars.
    """
    pred_normals = _face_axes(rotation)
    bb_rot = _face_mean((pred_normals - planes.normal).abs().mean(-1), face_valid)
    mu = point_plane_distance(planes, translation.unsqueeze(1)).abs()  # (B, 6)
    plus = torch.tensor([p for p, _ in _FACE_PAIRS], device=mu.device)
    minus = torch.tensor([m for _, m in _FACE_PAIRS], device=mu.device)
    pair_valid = face_valid[:, plus] & face_valid[:, minus]
    bb_trans = _face_mean((mu[:, plus] - mu[:, minus]).abs(), pair_valid, summands=3)
    axis = torch.tensor(FACE_AXIS, device=size.device)
    bb_size = _face_mean((mu - size[:, axis] / 2.0).abs(), face_valid)
    return bb_rot, bb_trans, bb_size


# ---------------------------------------------------------------------------------------------
# L_PC
# ---------------------------------------------------------------------------------------------


def point_matching_loss(rotation: Tensor, translation: Tensor, targets: LossTargets) -> Tensor:
    """Paper Eq. 8: ``|R^T (p - t) - p^c|_1`` (mean over points and components).

    Args:
        rotation: ``(B, 3, 3)`` predicted rotation (for ``y_only`` samples built from the
            predicted r_y and the GT r_x, see ``compute_losses``).
        translation: ``(B, 3)`` predicted translation, metres.
    """
    canonical = (targets.points_m - translation.unsqueeze(1)) @ rotation
    return (canonical - targets.points_canonical_m).abs().mean()


def point_size_score(
    coordinates: Tensor,
    half_size: Tensor,
    keep: Tensor,
    k_s: float = 10.0,
    k_n: float = 0.5,
    k_p: float = 1.0,
    softness_m: float = 0.002,
) -> Tensor:
    """Paper Eq. 9-11: how well a face position ``s`` bounds the points along an axis.

    ``f(s) = min(1, k_p / |P_s| * f_p(s) * f_d(s))`` with ``f_p = exp(k_n / |P_s| *
    sum (alpha + 1))``, ``f_d = sum alpha * exp(-k_s (s - p)^2)``, ``alpha = 1`` for ``p <= s``
    else -1, over the bin-sampled points ``P_s``. The paper prints ``min(0, .)``; the loss
    ``|1 - f|`` and the "probability" reading need the cap at 1, which is used here.

    With the hard ``alpha`` of the paper (``softness_m = 0``) the only gradient comes from the
    kernel ``exp(-k_s (s - p)^2)`` and it always says "shrink", also for a box that is too
    small (the count of points inside changes in steps without a gradient). ``softness_m > 0``
    replaces ``alpha`` by ``tanh((s - p) / softness_m)`` (our relaxation, not the paper's), which
    gives the "take more points inside" gradient that the term is meant to provide.

    Args:
        coordinates: ``(B, N, A)`` point coordinates along each axis, metres.
        half_size: ``(B, A)`` face positions ``s`` (half extents), metres.
        keep: ``(B, N, A)`` bool, the bin-sampled points.

    Returns:
        ``(B, A)`` scores in ``(-inf, 1]``.
    """
    weight = keep.to(coordinates.dtype)
    count = weight.sum(1).clamp_min(1.0)  # (B, A)
    s = half_size.unsqueeze(1)
    if softness_m > 0:
        alpha = torch.tanh((s - coordinates) / softness_m)
    else:
        alpha = torch.where(coordinates <= s, 1.0, -1.0).to(coordinates.dtype).detach()
    f_p = torch.exp(k_n / count * (weight * (alpha + 1.0)).sum(1))
    f_d = (weight * alpha * torch.exp(-k_s * (s - coordinates) ** 2)).sum(1)
    return torch.clamp(k_p / count * f_p * f_d, max=1.0)


def point_size_loss(
    rotation: Tensor,
    translation: Tensor,
    size: Tensor,
    targets: LossTargets,
    k_s: float = 10.0,
    k_n: float = 0.5,
    k_p: float = 1.0,
    softness_m: float = 0.002,
) -> Tensor:
    """Paper Eq. 12: ``sum_{i in x+, y+, z+} |1 - f(s_i)|`` over faces visible from the camera.

    The points are brought into the object frame with the predicted pose and compared with the
    predicted half extents; faces whose outer side does not face the camera (from the GT pose)
    are switched off. Divided by 3 (the number of positive faces), mean over the batch.
    """
    canonical = (targets.points_m - translation.unsqueeze(1)) @ rotation  # (B, N, 3)
    score = point_size_score(
        canonical, size / 2.0, targets.pc_size_keep, k_s, k_n, k_p, softness_m
    )
    visible = targets.face_visible[:, list(_POSITIVE_FACES)]  # (B, 3) in x, y, z order
    return _face_mean((1.0 - score).abs(), visible, summands=3)


# ---------------------------------------------------------------------------------------------
# The objective
# ---------------------------------------------------------------------------------------------


def term_weights(config: LossConfig | None = None) -> dict[str, float]:
    """The factor of every term in ``total`` (group weight times term weight).

    Useful to log weighted contributions: ``total == sum(term_weights[k] * losses[k])`` over
    the terms that ``compute_losses`` returned.
    """
    cfg = config if config is not None else LossConfig()
    basic, bb, pc = cfg.lambda_basic, cfg.lambda_bb, cfg.lambda_pc
    return {
        "rot": basic * cfg.lambda_rot,
        "rot_conf": basic * cfg.lambda_1,
        "trans": basic * cfg.lambda_trans,
        "size": basic * cfg.lambda_size,
        "recon": basic * cfg.lambda_2,
        "recon_consistency": basic * cfg.lambda_2 * cfg.lambda_s,
        "face_dir": basic * cfg.lambda_face_dir,
        "face_dis": basic * cfg.lambda_face_dis,
        "face_conf": basic * cfg.lambda_3,
        "bb_rot": bb * cfg.lambda_6,
        "bb_trans": bb * cfg.lambda_7,
        "bb_size": bb * cfg.lambda_8,
        "pc_match": pc * cfg.lambda_4,
        "pc_size": pc * cfg.lambda_5,
    }


def _check_output(output: _Prediction, targets: LossTargets) -> None:
    batch, count = targets.points_m.shape[:2]
    shapes = {
        "rot_y": (batch, 3),
        "rot_x": (batch, 3),
        "conf_y": (batch,),
        "conf_x": (batch,),
        "translation": (batch, 3),
        "size_residual": (batch, 3),
        "recon": (batch, count, 3),
        "face_normal": (batch, count, NUM_FACES, 3),
        "face_distance": (batch, count, NUM_FACES),
        "face_confidence": (batch, count, NUM_FACES),
    }
    for name, shape in shapes.items():
        value = getattr(output, name, None)
        if not isinstance(value, Tensor):
            raise LossInputError(f"network output has no tensor field {name!r}")
        if tuple(value.shape) != shape:
            raise LossInputError(
                f"network output {name} must have shape {shape} for targets of {batch} samples "
                f"x {count} points, got {tuple(value.shape)}"
            )


def _in_dtype(output: _Prediction, dtype: torch.dtype) -> GPVOutput:
    """The output fields in the targets' dtype (e.g. bf16 autocast outputs -> fp32)."""
    return GPVOutput(*(getattr(output, name).to(dtype) for name in GPVOutput._fields))


def compute_losses(
    output: _Prediction, targets: LossTargets, config: LossConfig | None = None
) -> dict[str, Tensor]:
    """All enabled GPV-Pose loss terms and their weighted sum.

    Args:
        output: ``GPVOutput`` of ``GPVNet.forward`` (any object with its fields).
        targets: ``build_targets`` of the same batch (same points and device); the losses are
            computed in the targets' dtype (lower-precision outputs are cast up).
        config: weights and switches; default ``LossConfig()``.

    Returns:
        ``{"total": ..., name: value}`` with the unweighted scalar of every enabled term
        (names in ``TERM_NAMES``); disabled terms are absent.

    Raises:
        LossInputError: output fields with shapes that do not match the targets.
    """
    cfg = config if config is not None else LossConfig()
    _check_output(output, targets)
    output = _in_dtype(output, targets.points_m.dtype)
    y_only = targets.y_only
    zero = targets.points_m.new_zeros(())
    terms: dict[str, Tensor] = {}

    if cfg.use_rot_conf:
        conf_y, conf_x = output.conf_y, output.conf_x
    else:
        conf_y = torch.ones_like(output.conf_y)
        conf_x = torch.ones_like(output.conf_x)
    no_x = torch.zeros_like(conf_x)
    pose_conf_x = torch.where(y_only, no_x, conf_x)
    rotation = calibrated_rotation(output.rot_y, output.rot_x, conf_y, pose_conf_x)
    size = output.size_residual + targets.mean_size_m

    terms["rot"] = rotation_loss(output.rot_y, output.rot_x, targets)
    if cfg.use_rot_conf:
        terms["rot_conf"] = rotation_confidence_loss(
            output.rot_y,
            output.rot_x,
            output.conf_y,
            output.conf_x,
            targets,
            cfg.k1,
            cfg.detach_conf_targets,
        )
    terms["trans"] = translation_loss(output.translation, targets)
    terms["size"] = size_loss(output.size_residual, targets)

    if cfg.use_recon:
        if cfg.use_sym_recon:
            terms["recon"] = reconstruction_loss(output.recon, targets.recon_target_m)
            terms["recon_consistency"] = reconstruction_consistency_loss(
                output.recon, rotation, output.translation, targets
            )
        else:
            terms["recon"] = reconstruction_loss(output.recon, targets.points_m)

    if cfg.use_face:
        terms["face_dir"] = face_direction_loss(output.face_normal, targets)
        terms["face_dis"] = face_distance_loss(output.face_distance, targets)
        terms["face_conf"] = face_confidence_loss(
            output.face_normal,
            output.face_distance,
            output.face_confidence,
            targets,
            cfg.k2,
            cfg.face_conf_squared,
            cfg.detach_conf_targets,
        )

    if cfg.use_bb and (cfg.use_bb_rot or cfg.use_bb_trans or cfg.use_bb_size):
        vote_conf = output.face_confidence
        if cfg.detach_vote_confidence:
            vote_conf = vote_conf.detach()
        weights = vote_conf.clamp_min(0.0) ** cfg.plane_weight_power
        planes = fit_box_planes(
            targets.points_m, output.face_normal, output.face_distance, weights
        )
        bb_rot, bb_trans, bb_size = box_plane_losses(
            planes, rotation, output.translation, size, targets.face_valid
        )
        if cfg.use_bb_rot:
            terms["bb_rot"] = bb_rot
        if cfg.use_bb_trans:
            terms["bb_trans"] = bb_trans
        if cfg.use_bb_size:
            terms["bb_size"] = bb_size

    if cfg.use_pc and (cfg.use_pc_match or cfg.use_pc_size):
        # Rotation about y is free for y_only samples: take x from the ground truth and keep the
        # predicted y exactly, so only the predicted y axis and translation are judged.
        match_x = torch.where(y_only.unsqueeze(-1), targets.rotation[:, :, 0], output.rot_x)
        match_rotation = calibrated_rotation(output.rot_y, match_x, conf_y, pose_conf_x)
        if cfg.use_pc_match:
            terms["pc_match"] = point_matching_loss(match_rotation, output.translation, targets)
        if cfg.use_pc_size:
            terms["pc_size"] = point_size_loss(
                match_rotation,
                output.translation,
                size,
                targets,
                cfg.k_s,
                cfg.k_n,
                cfg.k_p,
                cfg.pc_size_softness_m,
            )

    weights_by_term = term_weights(cfg)
    total = zero
    for name, value in terms.items():
        total = total + weights_by_term[name] * value
    return {**terms, "total": total}
