"""Turn a laptop's predicted rotation onto the base and the lid its points show.

In the laptop frame (docs/synthetic_data.md, ``gpv_pose_core/data/synth/shapes.py``) x runs
across the keyboard along the hinge, y is the base's normal, the hinge is at the back (-z) and
the lid rises from it up and backwards (100-150° from the base). Both parts are flat, so their
planes in the points give the rotation: the base's normal is the y axis, and the line where the
lid's plane meets the base's is the x axis. This module finds them and turns the rotation onto
them:

1. **Object frame.** The points go into the predicted frame, ``L = R^T (p - t)``.
2. **Planes.** Up to ``max_planes`` planes by RANSAC
   (:func:`gpv_pose_core.refinement.planes.find_planes`: ``hypotheses`` planes per round,
   inliers within ``inlier_m``, a plane with fewer than ``min_fraction`` of the points ends the
   search).
3. **Base.** Of the planes whose normal is within ``max_base_angle_deg`` of y and that are not a
   strip (second singular value of their spread at least ``min_flatness`` times the first), the
   one with the most points. Without a base the rotation is unchanged.
4. **Lid.** Of the other planes whose normal is within ``max_hinge_angle_deg`` of the y-z plane
   (perpendicular to the hinge) and ``lid_angle_deg`` (low, high) from the base's normal, the
   one with the most points. With a lid the new x axis is the hinge line, the cross product of
   the two normals; without one, the predicted x axis made perpendicular to the base's normal.
5. **Rotation.** The new axes ``x, y, z = x × y`` in the predicted frame are the correction
   ``Q``; a correction of more than ``max_turn_deg`` leaves the rotation unchanged. With a lid,
   ``flip_behind`` turns the laptop half round its y axis when the lid's points lie in front of
   the base's (+z): the lid is behind the keyboard, so the network's heading was reversed.

The RANSAC draws from its own generator (``seed``), so the result is a function of the points.
The settings: a first choice, then a sweep of each on the validation splits (``--seed 93000``,
``default``), where none measured better (model card). It is not part of GPV-Pose; it is on by
default in :class:`~gpv_pose_core.PoseEstimator` (``refine_laptop=False`` turns it off), for
laptops, on the same points as the box refinement (at least 1,024 per object), before it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gpv_pose_core.refinement.checks import check_settings, object_arrays
from gpv_pose_core.refinement.planes import Plane, find_planes

__all__ = ["LaptopRefinement", "RefinedLaptop", "refine_laptop"]

# The half turn about y: x and z reversed.
_HALF_TURN_Y = np.diag([-1.0, 1.0, -1.0])


@dataclass(frozen=True)
class LaptopRefinement:
    """Settings of :func:`refine_laptop` (module docstring, steps 1-5; lengths in metres,
    angles in degrees), and ``cloud_points``: the least number of a laptop's points the
    estimator refines from (drawn as for :class:`~gpv_pose_core.refinement.box.BoxRefinement`)."""

    inlier_m: float = 0.003
    max_planes: int = 3
    hypotheses: int = 300
    score_points: int = 2048
    min_fraction: float = 0.1
    max_base_angle_deg: float = 20.0
    min_flatness: float = 0.3
    max_hinge_angle_deg: float = 15.0
    lid_angle_deg: tuple[float, float] = (20.0, 85.0)
    max_turn_deg: float = 30.0
    flip_behind: bool = True
    seed: int = 0
    cloud_points: int = 1024

    def __post_init__(self) -> None:
        angles = tuple(self.lid_angle_deg)
        if len(angles) != 2:
            raise ValueError(
                f"LaptopRefinement.lid_angle_deg must be (low, high), got {self.lid_angle_deg!r}")
        low, high = angles
        checks = (
            ("inlier_m", self.inlier_m, 0.0, None),
            ("min_fraction", self.min_fraction, 0.0, 1.0),
            ("max_base_angle_deg", self.max_base_angle_deg, 0.0, 45.0),
            ("min_flatness", self.min_flatness, 0.0, 1.0),
            ("max_hinge_angle_deg", self.max_hinge_angle_deg, 0.0, 45.0),
            ("lid_angle_deg[0]", low, 0.0, 90.0),  # (checked before the high end's bound)
            ("lid_angle_deg[1]", high, low, 90.0),
            ("max_turn_deg", self.max_turn_deg, 0.0, 180.0),
        )
        check_settings(self, checks, ("max_planes", "hypotheses", "score_points",
                                      "cloud_points"), least_int=1)
        check_settings(self, (), ("seed",), least_int=0)
        if self.score_points < 3:
            raise ValueError(
                f"LaptopRefinement.score_points must be >= 3, got {self.score_points}")


@dataclass(frozen=True)
class RefinedLaptop:
    """Result of :func:`refine_laptop`: ``rotation`` (camera frame), ``applied`` (False: the
    prediction unchanged), ``lid`` (the hinge came from a lid plane), ``flipped`` (turned half
    round y, the lid having been in front) and ``turn_deg`` the correction's angle (the half
    turn not counted)."""

    rotation: np.ndarray
    applied: bool
    lid: bool
    flipped: bool
    turn_deg: float


def _most_points(planes: list[Plane]) -> Plane | None:
    return max(planes, key=lambda plane: plane.count) if planes else None


def refine_laptop(
    points_cam_m: np.ndarray,
    rotation: np.ndarray,
    translation_m: np.ndarray,
    size_m: np.ndarray,
    settings: LaptopRefinement = LaptopRefinement(),
) -> RefinedLaptop:
    """A laptop's rotation turned onto its base's and lid's planes (module docstring).

    Args:
        points_cam_m: ``(N, 3)`` the laptop's depth points, camera frame, metres.
        rotation: ``(3, 3)`` object-to-camera rotation of the prediction (laptop frame: x along
            the hinge, y the base's normal, the lid toward -z).
        translation_m: ``(3,)`` box centre in the camera frame, metres.
        size_m: ``(3,)`` full box extents along x, y, z, metres (all > 0).
        settings: :class:`LaptopRefinement`.

    Returns:
        :class:`RefinedLaptop` (a new array; an unchanged copy where no base was found or the
        correction was too large).

    Raises:
        ValueError: wrong shapes, non-finite values or a non-positive size.
    """
    points, rot, centre, _ = object_arrays(points_cam_m, rotation, translation_m, size_m)
    unchanged = RefinedLaptop(rot.copy(), False, False, False, 0.0)

    local = (points - centre) @ rot  # (N, 3) object frame
    planes = find_planes(local, settings.inlier_m, settings.max_planes, settings.hypotheses,
                         settings.score_points, settings.min_fraction,
                         np.random.default_rng(settings.seed))
    base = _most_points([
        p for p in planes
        if abs(p.normal[1]) >= np.cos(np.radians(settings.max_base_angle_deg))
        and p.singular[1] >= settings.min_flatness * p.singular[0]
    ])
    if base is None:
        return unchanged
    up = base.normal * np.sign(base.normal[1])
    low, high = settings.lid_angle_deg
    lid = _most_points([
        p for p in planes
        if p is not base
        and abs(p.normal[0]) <= np.sin(np.radians(settings.max_hinge_angle_deg))
        and low <= np.degrees(np.arccos(min(1.0, abs(float(p.normal @ up))))) <= high
    ])
    if lid is not None:
        across = np.cross(lid.normal, up)
    else:
        across = np.array([1.0, 0.0, 0.0]) - up[0] * up
    across /= np.linalg.norm(across)
    across *= 1.0 if across[0] >= 0 else -1.0
    correction = np.stack([across, up, np.cross(across, up)], axis=1)  # columns: new x, y, z
    turn = float(np.degrees(np.arccos(np.clip((np.trace(correction) - 1.0) / 2.0, -1.0, 1.0))))
    if turn > settings.max_turn_deg:
        return unchanged
    flipped = bool(settings.flip_behind and lid is not None
                   and float((lid.centroid - base.centroid) @ correction[:, 2]) > 0.0)
    if flipped:
        correction = correction @ _HALF_TURN_Y
    return RefinedLaptop(rot @ correction, True, lid is not None, flipped, turn)
