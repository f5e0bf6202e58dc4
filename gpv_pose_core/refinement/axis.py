"""Turn a bottle's or a can's predicted up axis onto the axis of revolution its points show.

Bottles and cans are bodies of revolution about their y axis (REFERENCE §1), so their pose is
their up axis and centre alone, and the up axis can be read off the points: every normal line of
a surface of revolution (the line through a surface point along its normal) meets the axis, or
is parallel to it, as on a flat top (Pottmann and Randrup, "Rotational and helical surface
approximation for reverse engineering", Computing 60, 1998). The network's axis is a few degrees
off on noisy clouds (the hard split's bottles: median 2.9°, 17 % between 5° and 20°); a fit of
the normal lines fixes most of that:

1. **Object frame.** The points go into the predicted frame, ``L = R^T (p - t)``, and only those
   inside the predicted box grown by ``box_margin`` are used (a leaking mask's table and
   neighbours drop out).
2. **Normal lines.** The points are binned into cubes of ``voxel_m`` (twice: the second grid
   shifted by half a cube, so that a surface cut by one grid's faces is whole in the other); a
   cube with at least ``min_voxel_points`` points gives one line: through their mean, along the
   least-spread direction of their covariance (the local surface normal). The bins make this
   O(N), where a neighbour search per point would cost several times the whole step.
3. **Axis.** A line through ``q`` along ``n`` has Plücker coordinates ``(n, q x n)``; the axis
   ``(a, m = c x a)`` (direction ``a``, any point ``c``) meets it when
   ``a . (q x n) + n . m = 0``, a residual in metres (the distance between the two lines times
   the sine of their angle). The fit minimises the weighted sum of its squares plus
   ``prior_m^2 |a_perp|^2`` (``a_perp``: the part of ``a`` across the predicted axis; a turn
   by ``theta`` costs as much as every line missing the axis by ``prior_m sin(theta)``), which
   keeps the prediction where the lines say little (a top alone, a short stub). With ``m``
   eliminated, ``a`` is the eigenvector of the smallest eigenvalue of a 3 x 3 matrix;
   ``iterations`` rounds of Cauchy weights ``1 / (1 + (r / robust_scale_m)^2)`` on the
   residuals ``r`` make it robust to lines from edges, noise and strays.
4. **Turn.** The rotation turns by the least rotation that takes its y axis onto ``a``
   (``a`` signed as the prediction), unless that is more than ``max_turn_deg`` (then the points
   disagree with the network too much to trust either, and nothing changes).
5. **Centre.** The fit also gives where the axis runs (its moment ``m``: the line's point
   nearest the predicted centre is ``a x m``). A bottle's or can's box is centred on its axis,
   so after the box refinement (which sets the centre's height and the size from the points'
   extent) :func:`centre_on_axis` moves the centre across the axis onto it, with
   ``move_centre``, unless that is more than ``max_centre_move`` times the box's x extent (its
   diameter). The points' extent across the axis cannot give the centre there: the camera sees
   the near half of the body only.

Chosen on the validation splits (``--seed 93000``, on dumps of the ``default`` model's network
poses; docs/model_card.md has the choice and the ``gpv-pose eval`` figures): the hard split's
bottles within 5° and 5 cm 68.4 -> 88.6 %, cans 81.5 -> 88.0 %, the standard split's 93.8 ->
95.0 % and 97.8 -> 97.8 %; the centre's move then lifted the validation pair's 3D75 67.5 ->
69.3 (hard) and 78.5 -> 80.0 (standard). Bowls (near-spherical inside, so their normals'
lines nearly meet in a point, which fixes no axis) and mugs (the handle) came out worse and are
left to the network. Not part of GPV-Pose; :class:`~gpv_pose_core.PoseEstimator` runs it for
bottles and cans before the box refinement, on the same points, and moves the centre after it
(``refine_axis=False`` turns both off).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gpv_pose_core.refinement.checks import check_settings, object_arrays
from gpv_pose_core.rotations import rotation_between

__all__ = ["AxisRefinement", "RefinedAxis", "refine_axis", "centre_on_axis", "normal_lines",
           "fit_axis_line"]

#: The object's up axis, in its own frame.
_UP = np.array([0.0, 1.0, 0.0])
#: The two grids' offsets, in cubes (step 2).
_GRID_OFFSETS = (0.0, 0.5)
#: The covariance's upper-triangle entries (row, column), in the order the cubes sum products.
_ROWS = np.array([0, 0, 0, 1, 1, 2])
_COLUMNS = np.array([0, 1, 2, 1, 2, 2])


@dataclass(frozen=True)
class AxisRefinement:
    """Settings of :func:`refine_axis` and :func:`centre_on_axis` (module docstring, steps 1-5;
    lengths in metres; ``max_centre_move`` a fraction of the box's x extent), and
    ``cloud_points``: the least number of an object's points the estimator refines from (drawn
    as for :class:`~gpv_pose_core.refinement.box.BoxRefinement`)."""

    box_margin: float = 1.2
    voxel_m: float = 0.02
    min_voxel_points: int = 6
    min_lines: int = 10
    prior_m: float = 0.01
    robust_scale_m: float = 0.003
    iterations: int = 3
    max_turn_deg: float = 15.0
    move_centre: bool = True
    max_centre_move: float = 0.5
    cloud_points: int = 1024

    def __post_init__(self) -> None:
        checks = (
            ("box_margin", self.box_margin, 1.0, None),
            ("voxel_m", self.voxel_m, 1e-4, None),
            ("prior_m", self.prior_m, 0.0, None),
            ("robust_scale_m", self.robust_scale_m, 1e-6, None),
            ("max_turn_deg", self.max_turn_deg, 0.0, 180.0),
            ("max_centre_move", self.max_centre_move, 0.0, None),
        )
        check_settings(self, checks, ("min_lines", "iterations", "cloud_points"), least_int=1)
        check_settings(self, (), ("min_voxel_points",), least_int=3)


@dataclass(frozen=True)
class RefinedAxis:
    """Result of :func:`refine_axis`, camera frame.

    ``applied``: the rotation was turned by ``turn_deg`` (the angle between the predicted and
    the fitted y axes; also reported when the turn was refused as too large, 0 when no fit was
    made); ``lines``: the normal lines the fit used (0 when there were too few points);
    ``axis_point_m``: ``(3,)`` a point of the fitted axis, metres (the one nearest the
    predicted centre; NaN unless ``applied``): the axis is the line through it along
    ``rotation[:, 1]``."""

    rotation: np.ndarray
    applied: bool
    turn_deg: float
    lines: int
    axis_point_m: np.ndarray


def normal_lines(points_m: np.ndarray, voxel_m: float, min_points: int) -> np.ndarray:
    """Normal lines of a point cloud from cubes of ``voxel_m`` metres (module docstring, step 2).

    Args:
        points_m: ``(N, 3)`` points, metres, in any frame.
        voxel_m: the cubes' edge, metres.
        min_points: the fewest points a cube needs to give a line (>= 3).

    Returns:
        ``(L, 6)`` float64 Plücker coordinates ``(n, q x n)`` of each line through a cube's mean
        ``q`` along its unit normal ``n`` (sign arbitrary): the first grid's cubes, then the
        shifted grid's, each in the lexicographic order of their integer coordinates.
    """
    points = np.asarray(points_m, dtype=np.float64)
    count = len(points)
    if count == 0:
        return np.zeros((0, 6))
    # One integer per cube of either grid (the second grid's after the first's), so that one
    # sort and one summation serve both. The cubes' integer coordinates start at 0 in each
    # grid: floor is monotonic, so the least one is that of the points' least coordinates
    # (column by column: numpy's (N, 3) reductions along axis 0 are several times slower).
    low = np.array([points[:, 0].min(), points[:, 1].min(), points[:, 2].min()])
    high = np.array([points[:, 0].max(), points[:, 1].max(), points[:, 2].max()])
    offsets = np.array(_GRID_OFFSETS)[:, None]
    first = np.floor(low / voxel_m + offsets).astype(np.int64)  # (grids, 3)
    spans = np.floor(high / voxel_m + offsets).astype(np.int64) - first + 1
    cells = np.floor(points / voxel_m + offsets[:, None]).astype(np.int64) - first[:, None]
    keys = (cells[..., 0] * spans[:, 1:2] + cells[..., 1]) * spans[:, 2:3] + cells[..., 2]
    keys[1:] += np.cumsum(spans.prod(axis=1))[:-1, None]
    keys = keys.reshape(-1)
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    starts = np.flatnonzero(np.r_[True, sorted_keys[1:] != sorted_keys[:-1]])
    counts = np.diff(np.r_[starts, sorted_keys.size])
    full = counts >= min_points
    if not np.any(full):
        return np.zeros((0, 6))
    rows = points[order % count]
    features = np.concatenate((rows, rows[:, _ROWS] * rows[:, _COLUMNS]), axis=1)
    sums = np.add.reduceat(features, starts, axis=0)[full] / counts[full, None]
    mean = sums[:, :3]
    cov = np.empty((mean.shape[0], 3, 3))
    cov[:, _ROWS, _COLUMNS] = sums[:, 3:] - mean[:, _ROWS] * mean[:, _COLUMNS]
    cov[:, _COLUMNS, _ROWS] = cov[:, _ROWS, _COLUMNS]
    normal = np.linalg.eigh(cov)[1][:, :, 0]  # eigenvalues ascending: the least spread
    return np.concatenate((normal, _cross(mean, normal)), axis=1)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross products of ``(M, 3)`` arrays (``np.cross`` without its axis handling)."""
    return np.stack((a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
                     a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]), axis=1)


def fit_axis_line(
    lines: np.ndarray,
    prior_axis: np.ndarray,
    prior_m: float = 0.01,
    robust_scale_m: float = 0.003,
    iterations: int = 3,
) -> tuple[np.ndarray, np.ndarray]:
    """The axis that the normal lines ``(L, 6)`` (:func:`normal_lines`) meet best (module
    docstring, step 3), in the lines' frame: ``(direction, point)``, the unit direction signed as
    ``prior_axis`` (``(3,)``, unit) and the axis's point nearest the frame's origin (metres).
    ``prior_m`` (metres) holds the direction toward ``prior_axis``; 0 fits the lines alone."""
    lines = np.asarray(lines, dtype=np.float64)
    prior = np.asarray(prior_axis, dtype=np.float64)
    across = np.eye(3) - np.outer(prior, prior)
    weights = np.ones(len(lines))
    axis, moment = prior, np.zeros(3)
    for _ in range(iterations):
        moments = (lines * weights[:, None]).T @ lines / weights.sum()
        m_aa, m_am, m_mm = moments[3:, 3:], moments[3:, :3], moments[:3, :3]
        # A tiny ridge keeps m_mm invertible when all normals are parallel (a flat top alone).
        m_mm = m_mm + 1e-12 * (np.trace(m_mm) + 1e-12) * np.eye(3)
        solve_m = np.linalg.solve(m_mm, m_am.T)  # m = -solve_m @ a minimises for a given a
        reduced = m_aa - m_am @ solve_m + prior_m**2 * across
        axis = np.linalg.eigh(reduced)[1][:, 0]
        if axis @ prior < 0:
            axis = -axis
        moment = -solve_m @ axis
        residual = lines @ np.concatenate((moment, axis))
        weights = 1.0 / (1.0 + (residual / robust_scale_m) ** 2)
    axis = axis / np.linalg.norm(axis)
    return axis, np.cross(axis, moment)  # a x (c x a) = c - a (a . c): the nearest point


def refine_axis(
    points_cam_m: np.ndarray,
    rotation: np.ndarray,
    translation_m: np.ndarray,
    size_m: np.ndarray,
    settings: AxisRefinement = AxisRefinement(),
) -> RefinedAxis:
    """Turn a body of revolution's predicted up axis onto the one its points show (module
    docstring).

    Args:
        points_cam_m: ``(N, 3)`` the object's points, camera frame, metres.
        rotation: ``(3, 3)`` predicted rotation (object -> camera; its y column the up axis).
        translation_m: ``(3,)`` predicted box centre, camera frame, metres.
        size_m: ``(3,)`` predicted box extents along the object's axes, metres.
        settings: :class:`AxisRefinement`.

    Returns:
        :class:`RefinedAxis`; its rotation is the prediction's (as float64) unless ``applied``.

    Raises:
        ValueError: wrong shapes, non-finite values or a non-positive size.
    """
    points, rot, centre, size = object_arrays(points_cam_m, rotation, translation_m, size_m)
    nowhere = np.full(3, np.nan)
    local = (points - centre) @ rot
    local = local[np.all(np.abs(local) <= settings.box_margin * size / 2, axis=1)]
    if len(local) < settings.min_voxel_points:
        return RefinedAxis(rotation=rot.copy(), applied=False, turn_deg=0.0, lines=0,
                           axis_point_m=nowhere)
    lines = normal_lines(local, settings.voxel_m, settings.min_voxel_points)
    if len(lines) < settings.min_lines:
        return RefinedAxis(rotation=rot.copy(), applied=False, turn_deg=0.0, lines=len(lines),
                           axis_point_m=nowhere)
    axis, point = fit_axis_line(lines, _UP, settings.prior_m,
                                settings.robust_scale_m, settings.iterations)
    turn_deg = float(np.degrees(np.arccos(np.clip(axis[1], -1.0, 1.0))))
    if turn_deg > settings.max_turn_deg:
        return RefinedAxis(rotation=rot.copy(), applied=False, turn_deg=turn_deg,
                           lines=len(lines), axis_point_m=nowhere)
    return RefinedAxis(rotation=rot @ rotation_between(_UP, axis), applied=True,
                       turn_deg=turn_deg, lines=len(lines), axis_point_m=centre + rot @ point)


def centre_on_axis(
    translation_m: np.ndarray,
    size_m: np.ndarray,
    refined: RefinedAxis,
    settings: AxisRefinement = AxisRefinement(),
) -> np.ndarray:
    """A box centre ``(3,)`` (camera frame, metres) moved across the fitted axis onto it
    (module docstring, step 5): its position along the axis is kept. Unchanged (as float64)
    when the turn was not ``refined.applied``, without ``settings.move_centre``, or when the move
    would exceed ``settings.max_centre_move`` times ``size_m[0]`` (the box's x extent)."""
    centre = np.asarray(translation_m, dtype=np.float64).reshape(3)
    if not (refined.applied and settings.move_centre):
        return centre.copy()
    direction = refined.rotation[:, 1]
    onto = refined.axis_point_m + ((centre - refined.axis_point_m) @ direction) * direction
    if not np.all(np.isfinite(onto)) or np.linalg.norm(onto - centre) > (
            settings.max_centre_move * float(np.asarray(size_m).reshape(3)[0])):
        return centre.copy()
    return onto
