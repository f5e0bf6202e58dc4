"""Refine a predicted box's centre and size from the object's own depth points.

The network regresses the size as a residual to its category's mean and the centre from the
sampled points; both are typically a few per cent off (on the synthetic standard split the
median size error was ~10 % per axis). A box seen from a generic viewpoint shows at least one
face along every axis, so the extent of a clean point cloud along each of the predicted box's
axes is close to the box's own extent. This module moves the box toward what the points show,
but only where the points can be trusted:

1. **Outliers.** The points are expressed in the predicted object frame. Points outside the
   predicted box grown by ``outlier_margin`` (a fraction of each extent) are taken as not the
   object's (a mask that leaked onto the table or a neighbour, flying pixels) and left out.
   When more than ``max_outlier_fraction`` of the cloud is left out, or fewer than
   ``min_points`` remain, the cloud and the box disagree too much to tell which is wrong (a
   wrong rotation looks like this) and the box is returned unchanged.
2. **Extents.** Per axis, the kept points' ``quantile`` and ``1 - quantile`` coordinates give an
   observed extent and mid-point. For bodies of revolution about y (bottle, bowl, can: their
   rotation about y is arbitrary) x and z both take the larger of the two observed extents.
3. **Limits.** Each observed extent is clipped to ``1 +- max_change`` times the predicted one
   and each mid-point to ``+- max_change / 2`` of it, so one odd cloud can move the box only
   so far.
4. **Blend.** The new size is ``(1 - weight) * predicted + weight * observed``; the centre
   moves by ``weight`` times the mid-point (rotated back to the camera frame).

The rotation is never changed. :meth:`~gpv_pose_core.PoseEstimator.estimate_frame` refines from at
least ``cloud_points`` of the object's points: where the network's draws hold fewer (the
256-point model), it draws more from the same mask for the refinement alone, after the network's
draws (which stay as they were). This step is not part of GPV-Pose (the paper reports the
network's regression alone); it is on by default in :class:`~gpv_pose_core.PoseEstimator`
(``refine_box=False`` turns it off) and measured in the model card, on the synthetic standard
and hard splits, both ways.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gpv_pose_core.refinement.checks import check_settings, object_arrays

__all__ = ["BoxRefinement", "RefinedBox", "refine_box"]


@dataclass(frozen=True)
class BoxRefinement:
    """Settings of :func:`refine_box` (module docstring, steps 1-4), and ``cloud_points``: the
    least number of points of an object the estimator refines from (module docstring)."""

    outlier_margin: float = 0.3
    max_outlier_fraction: float = 0.3
    min_points: int = 16
    quantile: float = 0.005
    max_change: float = 0.2
    weight: float = 0.5
    cloud_points: int = 1024

    def __post_init__(self) -> None:
        checks = (
            ("outlier_margin", self.outlier_margin, 0.0, None),
            ("max_outlier_fraction", self.max_outlier_fraction, 0.0, 1.0),
            ("min_points", self.min_points, 1, None),
            ("max_change", self.max_change, 0.0, 1.0),
            ("weight", self.weight, 0.0, 1.0),
            ("cloud_points", self.cloud_points, 1, None),
        )
        check_settings(self, checks, ints=("min_points", "cloud_points"))
        if not 0.0 <= self.quantile < 0.5:  # also False for NaN
            raise ValueError(f"BoxRefinement.quantile must be in [0, 0.5), got {self.quantile!r}")


@dataclass(frozen=True)
class RefinedBox:
    """Result of :func:`refine_box`: metres, camera frame; ``applied`` False = the box unchanged
    (too many outliers); ``outlier_fraction`` of the points were left out (step 1)."""

    translation_m: np.ndarray
    size_m: np.ndarray
    applied: bool
    outlier_fraction: float


def _low_high_quantiles(rows: np.ndarray, q: float) -> tuple[np.ndarray, np.ndarray]:
    """Per row of ``rows (C, N)``, its ``q`` and ``1 - q`` quantiles, as ``np.quantile``'s
    default (linear) method, from one partial sort of each row (``np.quantile`` itself costs
    ~10x more here)."""
    count = rows.shape[1]
    position = q * (count - 1)
    below = int(np.floor(position))
    above = min(below + 1, count - 1)
    frac = position - below
    # the four order statistics the interpolation needs, each row partitioned once
    ordered = np.partition(rows, sorted({below, above, count - 1 - above, count - 1 - below}),
                           axis=1)
    low = ordered[:, below] + frac * (ordered[:, above] - ordered[:, below])
    # 1 - q mirrors q: the same fraction counted from the top
    top, next_top = ordered[:, count - 1 - below], ordered[:, count - 1 - above]
    high = top - frac * (top - next_top)
    return low, high


def refine_box(
    points_cam_m: np.ndarray,
    rotation: np.ndarray,
    translation_m: np.ndarray,
    size_m: np.ndarray,
    symmetric_about_y: bool,
    settings: BoxRefinement = BoxRefinement(),
) -> RefinedBox:
    """The box of one object moved toward the extent of its points (module docstring).

    Args:
        points_cam_m: ``(N, 3)`` the object's depth points, camera frame, metres (N >= 1;
            with fewer than ``settings.min_points`` inside the grown box nothing changes).
        rotation: ``(3, 3)`` object-to-camera rotation of the prediction.
        translation_m: ``(3,)`` box centre in the camera frame, metres.
        size_m: ``(3,)`` full box extents along the object's x, y, z, metres (all > 0).
        symmetric_about_y: True for bodies of revolution (bottle, bowl, can): x and z get one
            common observed extent.
        settings: :class:`BoxRefinement`.

    Returns:
        :class:`RefinedBox` (new arrays; the inputs are not modified).

    Raises:
        ValueError: wrong shapes, no points, non-finite values or a non-positive size.
    """
    points, rot, centre, size = object_arrays(points_cam_m, rotation, translation_m, size_m,
                                              min_points=1)

    # (3, N) object-frame coordinates, one contiguous row per box axis: rot.T @ (p - t)
    local = rot.T @ (points - centre).T
    half = 0.5 * size
    bound = (1.0 + settings.outlier_margin) * half
    inside = np.abs(local[0]) <= bound[0]
    inside &= np.abs(local[1]) <= bound[1]
    inside &= np.abs(local[2]) <= bound[2]
    kept = int(np.count_nonzero(inside))
    outlier_fraction = 1.0 - kept / len(points)
    if outlier_fraction > settings.max_outlier_fraction or kept < settings.min_points:
        return RefinedBox(centre.copy(), size.copy(), False, outlier_fraction)
    if kept < len(points):
        local = local[:, inside]

    low, high = _low_high_quantiles(local, settings.quantile)
    observed = high - low
    middle = 0.5 * (low + high)
    if symmetric_about_y:
        across = max(observed[0], observed[2])
        observed = np.array([across, observed[1], across])
    change = settings.max_change
    observed = np.clip(observed, (1.0 - change) * size, (1.0 + change) * size)
    middle = np.clip(middle, -change * half, change * half)
    weight = settings.weight
    new_size = (1.0 - weight) * size + weight * observed
    new_centre = centre + rot @ (weight * middle)
    return RefinedBox(new_centre, new_size, True, outlier_fraction)
