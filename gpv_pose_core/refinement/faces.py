"""Snap a camera's predicted rotation to the flat faces its points show.

A camera (REFERENCE §1: the lens looks along +z, x is the body's width, y its height) is made of
boxes whose faces are perpendicular to its axes: the body, the grip, the hump, the front of the
lens. Where the network's rotation is a few degrees off, the faces in its points say by how
much. This module finds them and turns the rotation onto them:

1. **Object frame.** The points go into the predicted frame, ``L = R^T (p - t)``.
2. **Planes** (:func:`gpv_pose_core.refinement.planes.find_planes`). Up to ``max_planes``
   times: RANSAC on what is left of the points (``hypotheses`` planes through three of them,
   each scored by how many of them, or of a subsample of ``score_points`` where there are more,
   lie within ``inlier_m``); the best one is refitted by least squares to its inliers, and the
   refitted plane's inliers are set aside. A plane with fewer than ``min_fraction`` of the
   points ends the search.
3. **Faces.** A plane counts as a face of the axis its normal is nearest to when the normal is
   within ``max_angle_deg`` of it, its inliers are not a strip (the second singular value of
   their spread at least ``min_flatness`` times the first: a strip along the lens's side also
   fits a plane), and it lies at least ``min_face_offset`` of the box's extent from the centre
   along that axis (a face, not a cut through the middle). Of two faces of one axis the one with
   more points counts.
4. **Rotation.** One face: the least rotation that takes its axis onto the face's normal. More:
   the rotation that best takes their axes onto their normals, weighted by their points
   (Wahba's problem, solved with an SVD). The new rotation is ``R @ Q``.
5. **After the up check** (``up_checked``: the estimator's up check read this camera's up axis
   just before): a correction that tilts the y axis by more than ``max_up_tilt_deg`` is
   refused. The up network reads the up axis to a few degrees; a face that disagrees by more
   was more often a wrong one (chosen on dumps of ``default``'s and ``fast``'s poses on the
   four validation splits, 469 cameras each, within 10°5cm / 5°5cm: no limit 458 / 343 and 461
   / 327; 5° 466 / 339 and 464 / 329; 8° 464 / 346 and 463 / 328; 10° 463 / 346 and 464 /
   329).

The RANSAC draws from its own generator (``seed``), so the result is a function of the points.
The settings were explored with the ``default`` model on the validation splits (``--seed
93000``) and on the test splits together (model card, with the figures); tried on laptops too,
where it moved 3D50 and 3D75 down (the lid is a plane that is no face of the box), it is not
used there. It is not part of GPV-Pose; it is on by default in
:class:`~gpv_pose_core.PoseEstimator` (``refine_faces=False`` turns it off), for cameras, on the
same points as the box refinement (at least 1,024 per object), before it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gpv_pose_core.refinement.checks import check_settings, object_arrays
from gpv_pose_core.refinement.planes import find_planes
from gpv_pose_core.rotations import rotation_between

__all__ = ["FaceRefinement", "RefinedFaces", "refine_faces"]


@dataclass(frozen=True)
class FaceRefinement:
    """Settings of :func:`refine_faces` (module docstring, steps 1-4; lengths in metres), and
    ``cloud_points``: the least number of a camera's points the estimator refines from (drawn as
    for :class:`~gpv_pose_core.refinement.box.BoxRefinement`)."""

    inlier_m: float = 0.002
    max_planes: int = 3
    hypotheses: int = 300
    score_points: int = 2048
    min_fraction: float = 0.1
    max_angle_deg: float = 15.0
    min_flatness: float = 0.45
    min_face_offset: float = 0.3
    seed: int = 0
    cloud_points: int = 1024
    max_up_tilt_deg: float = 8.0

    def __post_init__(self) -> None:
        checks = (
            ("inlier_m", self.inlier_m, 0.0, None),
            ("min_fraction", self.min_fraction, 0.0, 1.0),
            ("max_angle_deg", self.max_angle_deg, 0.0, 45.0),
            ("min_flatness", self.min_flatness, 0.0, 1.0),
            ("min_face_offset", self.min_face_offset, 0.0, 0.5),
            ("max_up_tilt_deg", self.max_up_tilt_deg, 0.0, 180.0),
        )
        check_settings(self, checks, ("max_planes", "hypotheses", "score_points",
                                      "cloud_points"), least_int=1)
        check_settings(self, (), ("seed",), least_int=0)
        if self.score_points < 3:
            raise ValueError(f"FaceRefinement.score_points must be >= 3, got {self.score_points}")


@dataclass(frozen=True)
class RefinedFaces:
    """Result of :func:`refine_faces`: ``rotation`` (camera frame), ``applied`` (False: the
    prediction unchanged, no face found), ``face_axes`` the object axes (0 x, 1 y, 2 z) whose
    faces were used, ``turn_deg`` the angle of the correction."""

    rotation: np.ndarray
    applied: bool
    face_axes: tuple[int, ...]
    turn_deg: float


def refine_faces(
    points_cam_m: np.ndarray,
    rotation: np.ndarray,
    translation_m: np.ndarray,
    size_m: np.ndarray,
    settings: FaceRefinement = FaceRefinement(),
    up_checked: bool = False,
) -> RefinedFaces:
    """A camera's rotation snapped to the faces its points show (module docstring).

    Args:
        points_cam_m: ``(N, 3)`` the object's depth points, camera frame, metres.
        rotation: ``(3, 3)`` object-to-camera rotation of the prediction.
        translation_m: ``(3,)`` box centre in the camera frame, metres.
        size_m: ``(3,)`` full box extents along x, y, z, metres (all > 0).
        settings: :class:`FaceRefinement`.
        up_checked: the up axis of ``rotation`` was read by the up check (step 5 of the
            module docstring: a correction tilting it by more than
            ``settings.max_up_tilt_deg`` is refused).

    Returns:
        :class:`RefinedFaces` (a new array; an unchanged copy where no face was found or the
        correction was refused).

    Raises:
        ValueError: wrong shapes, non-finite values or a non-positive size.
    """
    points, rot, centre, size = object_arrays(points_cam_m, rotation, translation_m, size_m)

    local = (points - centre) @ rot  # (N, 3) object frame
    rng = np.random.default_rng(settings.seed)
    cos_limit = np.cos(np.radians(settings.max_angle_deg))
    faces: dict[int, tuple[np.ndarray, int]] = {}  # axis -> (normal toward +axis, points)
    for plane in find_planes(local, settings.inlier_m, settings.max_planes, settings.hypotheses,
                             settings.score_points, settings.min_fraction, rng):
        normal, singular, centroid = plane.normal, plane.singular, plane.centroid
        axis = int(np.argmax(np.abs(normal)))
        if abs(normal[axis]) < cos_limit:
            continue
        if singular[1] < settings.min_flatness * singular[0]:
            continue
        if abs(centroid[axis]) < settings.min_face_offset * size[axis]:
            continue
        if axis not in faces or faces[axis][1] < plane.count:
            faces[axis] = (normal * np.sign(normal[axis]), plane.count)
    if not faces:
        return RefinedFaces(rot.copy(), False, (), 0.0)
    axes = tuple(sorted(faces))
    if len(axes) == 1:
        (axis,) = axes
        correction = rotation_between(np.eye(3)[axis], faces[axis][0])
    else:
        # Wahba: the rotation Q maximising sum w_k n_k . (Q e_k)
        attitude = sum(faces[k][1] * np.outer(faces[k][0], np.eye(3)[k]) for k in axes)
        u, _, vt = np.linalg.svd(attitude)
        fix = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
        correction = u @ fix @ vt
    turn = float(np.degrees(np.arccos(np.clip((np.trace(correction) - 1.0) / 2.0, -1.0, 1.0))))
    # (the y axis's tilt: the angle between Q e_y and e_y)
    tilt_deg = float(np.degrees(np.arccos(np.clip(correction[1, 1], -1.0, 1.0))))
    if up_checked and tilt_deg > settings.max_up_tilt_deg:
        return RefinedFaces(rot.copy(), False, axes, turn)
    return RefinedFaces(rot @ correction, True, axes, turn)
