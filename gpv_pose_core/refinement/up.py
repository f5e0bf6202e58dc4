"""Tilt a camera's, bowl's or mug's predicted frame onto the up axis its up network reads.

The network's up axes are a few degrees off on the hard split (cameras: median 4.5°, one in ten
over 10°; bowls and mugs ~3°), and nothing after the network corrected them: a camera's face
step finds no face on about two in five hard-split cameras (and a tilt over 15° keeps it from
matching faces to their axes), a bowl has no step, a mug's handle step keeps the up axis. This
step asks the category's
:class:`~gpv_pose_core.model.up_net.UpNet` (a small PointNet trained on synthetic objects whose
frames were tilted at random, ``gpv-pose train-up``) where the true up axis lies in the
predicted frame:

1. **Input.** The first ``points`` of the object's points in the predicted frame, scaled by the
   box's diagonal (:func:`~gpv_pose_core.refinement.heading.heading_input`, as the heading
   check's); the estimator runs the network on them (after the heading check).
2. **Tilt.** The network's unit vector ``u`` (predicted frame). The rotation turns by the least
   rotation taking the predicted y axis onto ``u`` (``rotation @ Q``, ``Q e_y = u``), unless
   that is more than ``max_tilt_deg`` (the network was trained on tilts of a few degrees; a
   larger answer is a guess) or ``u`` is not finite.

The translation and size are left as they are (the box step after it re-fits them along the new
axes). It is not part of GPV-Pose; on by default in :class:`~gpv_pose_core.PoseEstimator`
(``refine_up=False`` turns it off), for cameras after the heading check and before the face
step (which polishes the result where it finds faces), for mugs before the handle step, and for
bowls; a packaged network per category (``gpv_pose_core.model.up_net.UP_CATEGORIES``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gpv_pose_core.refinement.checks import check_settings
from gpv_pose_core.rotations import rotation_between

__all__ = ["UpRefinement", "RefinedUp", "refine_up"]

_Y = np.array([0.0, 1.0, 0.0])


@dataclass(frozen=True)
class UpRefinement:
    """Settings of :func:`refine_up` (module docstring, steps 1-2), and ``cloud_points``: the
    least number of an object's points the estimator refines from.

    ``camera_weights`` / ``bowl_weights`` / ``mug_weights``: an up network file of ``gpv-pose
    train-up`` for that category instead of the packaged one (None: the packaged one, where
    one ships: ``gpv_pose_core.model.up_net.UP_CATEGORIES``; else that category is not
    checked)."""

    max_tilt_deg: float = 20.0
    points: int = 1024
    cloud_points: int = 1024
    camera_weights: str | None = None
    bowl_weights: str | None = None
    mug_weights: str | None = None

    def __post_init__(self) -> None:
        check_settings(self, (("max_tilt_deg", self.max_tilt_deg, 0.0, 180.0),),
                       ("points", "cloud_points"), least_int=1)


@dataclass(frozen=True)
class RefinedUp:
    """Result of :func:`refine_up`: ``rotation`` (object -> camera; the predicted one unless
    ``applied``) and ``tilt_deg``, the angle between the predicted y axis and the network's up
    axis (NaN for a non-finite answer)."""

    rotation: np.ndarray
    applied: bool
    tilt_deg: float


def refine_up(
    rotation: np.ndarray,
    up_obj: np.ndarray,
    settings: UpRefinement = UpRefinement(),
) -> RefinedUp:
    """An object's rotation tilted onto the up axis its up network reads (module docstring).

    Args:
        rotation: ``(3, 3)`` predicted object -> camera rotation.
        up_obj: ``(3,)`` the network's true up axis in the predicted frame (normalised here).
        settings: :class:`UpRefinement`.

    Raises:
        ValueError: a rotation not ``(3, 3)`` or not finite, or ``up_obj`` not ``(3,)``.
    """
    rot = np.asarray(rotation, dtype=np.float64)
    if rot.shape != (3, 3) or not np.isfinite(rot).all():
        raise ValueError(f"rotation must be a finite (3, 3) matrix, got shape {rot.shape}")
    up = np.asarray(up_obj, dtype=np.float64)
    if up.shape != (3,):
        raise ValueError(f"up_obj must be a (3,) vector, got shape {up.shape}")
    length = float(np.linalg.norm(up))
    if not np.isfinite(up).all() or length < 1e-9:
        return RefinedUp(rot.copy(), False, math.nan)
    up = up / length
    tilt_deg = math.degrees(math.acos(min(1.0, max(-1.0, float(up[1])))))
    if tilt_deg > settings.max_tilt_deg:
        return RefinedUp(rot.copy(), False, tilt_deg)
    return RefinedUp(rot @ rotation_between(_Y, up), True, tilt_deg)
