"""Turn a camera's or mug's predicted frame about its up axis where a heading network says so.

The network's cameras (and mugs) are sometimes far off about their up axis (a lens taken for
the back, a handle put on the other side: tens of degrees to a half turn), beyond what the
face and handle steps, which search near the prediction, can reach. This step asks the
category's :class:`~gpv_pose_core.model.heading_net.HeadingNet` (a small PointNet trained on
synthetic objects whose frames were turned at random, ``gpv-pose train-heading``) which turn
about the predicted y axis takes the predicted frame onto the true one:

1. **Input.** The first ``points`` of the object's points (a random draw from its mask, as
   for the other steps) go into the predicted frame, scaled by the box's diagonal
   (:func:`heading_input`); the estimator runs the network on them.
2. **Turn.** The network's distribution over turns gives the most probable one (the circular
   mean of its bin and their neighbours) and its confidence (the probability those three
   bins hold: :func:`read_turn`).
3. **Decision.** The rotation turns (``rotation @ R_y(turn)``) only when the confidence is at
   least ``min_confidence`` and the turn at least ``min_turn_deg``: a small turn is left to
   the face and handle steps that follow, which read it from the points more precisely.

The translation and size are left as they are (the box step after it re-fits them along the
new axes). It is not part of GPV-Pose; on by default in :class:`~gpv_pose_core.PoseEstimator`
(``refine_heading=False`` turns it off), for cameras before their face step (and for mugs,
before their handle step, given a mug network of one's own: ``HeadingRefinement.mug_weights``;
the packaged mug network is read by the handle step itself, as the prior of its search).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gpv_pose_core.refinement.checks import check_settings
from gpv_pose_core.rotations import rotation_about_y

__all__ = ["HeadingRefinement", "RefinedHeading", "heading_input", "turn_angles", "read_turn",
           "refine_heading"]


@dataclass(frozen=True)
class HeadingRefinement:
    """Settings of :func:`refine_heading` (module docstring, steps 1-3), and ``cloud_points``:
    the least number of an object's points the estimator refines from.

    ``camera_weights``: a camera heading network file of ``gpv-pose train-heading`` instead of
    the packaged one (None: the packaged one); ``mug_weights``: a mug heading network file, to
    check mugs too (None: mugs are not checked here: applied before the handle step, the
    packaged mug network measured no better than the handle step alone; the handle step reads
    it as its prior instead, :class:`~gpv_pose_core.refinement.handle.HandleRefinement`)."""

    min_confidence: float = 0.3
    min_turn_deg: float = 10.0
    points: int = 1024
    cloud_points: int = 1024
    camera_weights: str | None = None
    mug_weights: str | None = None

    def __post_init__(self) -> None:
        check_settings(self, (("min_confidence", self.min_confidence, 0.0, 1.0),
                              ("min_turn_deg", self.min_turn_deg, 0.0, 180.0)),
                       ("points", "cloud_points"), least_int=1)


@dataclass(frozen=True)
class RefinedHeading:
    """Result of :func:`refine_heading`: ``rotation`` (object -> camera; the predicted one
    unless ``applied``), the network's ``turn_deg`` (right-handed about the predicted y axis,
    in (-180, 180]) and its ``confidence``."""

    rotation: np.ndarray
    applied: bool
    turn_deg: float
    confidence: float


def heading_input(points_cam_m: np.ndarray, rotation: np.ndarray, translation_m: np.ndarray,
                  size_m: np.ndarray) -> np.ndarray:
    """The heading network's input, float32: points ``(..., N, 3)`` (camera frame, metres) in
    the predicted object frame (``rotation`` ``(..., 3, 3)`` object -> camera,
    ``translation_m`` ``(..., 3)``), divided by the predicted box's diagonal (``size_m``
    ``(..., 3)`` full extents, metres); leading dimensions batch."""
    points = np.asarray(points_cam_m, dtype=np.float64)
    centre = np.asarray(translation_m, dtype=np.float64)[..., None, :]
    local = np.einsum("...nj,...ji->...ni", points - centre, np.asarray(rotation, np.float64))
    diagonal = np.linalg.norm(np.asarray(size_m, dtype=np.float64), axis=-1)
    return (local / diagonal[..., None, None]).astype(np.float32)


def turn_angles(bins: int) -> np.ndarray:
    """``(bins,)`` the turn of each of the network's bins, radians in ``[0, 2 pi)``."""
    return np.arange(bins, dtype=np.float64) * (2.0 * math.pi / bins)


def read_turn(probabilities: np.ndarray) -> tuple[float, float]:
    """``(turn_rad, confidence)`` from the network's ``(bins,)`` turn probabilities: the turn
    is the circular mean of the most probable bin and its two neighbours (weighted by their
    probabilities), in ``(-pi, pi]``; the confidence is the probability those three hold."""
    probs = np.asarray(probabilities, dtype=np.float64).reshape(-1)
    bins = len(probs)
    window = (int(np.argmax(probs)) + np.arange(-1, 2)) % bins
    weights, angles = probs[window], turn_angles(bins)[window]
    turn = math.atan2(float(weights @ np.sin(angles)), float(weights @ np.cos(angles)))
    return turn, float(weights.sum())


def refine_heading(
    rotation: np.ndarray,
    probabilities: np.ndarray,
    settings: HeadingRefinement = HeadingRefinement(),
) -> RefinedHeading:
    """An object's rotation turned about its predicted up axis where its heading network,
    given :func:`heading_input` of the object's first ``settings.points`` points, is confident
    of a large turn (module docstring).

    Args:
        rotation: ``(3, 3)`` predicted object -> camera rotation.
        probabilities: ``(bins,)`` the network's turn distribution (softmax of its logits),
            bin ``k`` a turn of ``k * 360 / bins`` degrees about the predicted y axis.
        settings: :class:`HeadingRefinement`.

    Raises:
        ValueError: a rotation not ``(3, 3)`` or not finite, probabilities not finite or fewer
            than 4.
    """
    rot = np.asarray(rotation, dtype=np.float64)
    if rot.shape != (3, 3) or not np.isfinite(rot).all():
        raise ValueError(f"rotation must be a finite (3, 3) matrix, got shape {rot.shape}")
    probs = np.asarray(probabilities, dtype=np.float64).reshape(-1)
    if len(probs) < 4 or not np.isfinite(probs).all():
        raise ValueError(f"probabilities must be 4 or more finite values, got {probs.shape}")
    turn_rad, confidence = read_turn(probs)
    turn_deg = math.degrees(turn_rad)
    applied = confidence >= settings.min_confidence and abs(turn_deg) >= settings.min_turn_deg
    new_rotation = rot @ rotation_about_y(turn_rad) if applied else rot
    return RefinedHeading(new_rotation, applied, turn_deg, confidence)
