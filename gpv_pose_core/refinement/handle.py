"""Turn a mug's predicted pose about its axis toward the handle its points show, and put the box
centre on the body's axis.

A mug's up axis is an easy output (it is a body of revolution about y), but where the handle
points is the network's weakest one: the handle is 1-6 % of the points (docs/synthetic_data.md).
In the canonical mug frame (REFERENCE §1) the body is a cylinder about the y axis through the
box centre and the handle points to +x, so once the up axis is known the handle's direction can
be read off the points themselves:

1. **Object frame.** The points go into the predicted frame, ``L = R^T (p - t)``, and only those
   with ``|y| < band_fraction * height`` are used: that drops the rim, the bottom and the table
   that a dilated mask picks up.
2. **Body circle.** An algebraic (Kåsa) circle fit of the band's ``(x, z)``, repeated
   ``fit_iterations`` times, each time keeping the points within ``max(min_inlier_m, 3 sigma)``
   of the circle (sigma = 1.4826 x the median residual), so the handle and strays drop out. A
   radius outside ``1 +- max_radius_change`` times the predicted one (size z / 2), or a circle
   with fewer than ``min_body_fraction`` of the band's points on it, leaves the pose unchanged.
3. **Handle.** The handle's points are those between ``handle_gap_m`` and ``max_reach_m``
   beyond the body circle, seen by their azimuths about the circle's centre. Every direction
   within ``max_turn_deg`` of the predicted x axis (steps of 2°; all round with the network's
   prior of step 5) counts the points within
   ``window_deg`` of it; the direction with the most (the one nearest the prediction among
   equals) wins if it holds at least ``min_handle_points`` and at least ``min_contrast`` times
   the share a uniform spread all round would put there (one compact handle, not strays all
   round). The rotation then turns about the object's y axis by the circular mean azimuth of
   the points within ``mean_window_deg`` of that direction: the object's x axis points at the
   handle. Otherwise (the handle hidden or unclear) the rotation is unchanged. The search stays
   near the prediction because on noisy clouds the points beyond the body are mostly not the
   handle (flying pixels along the silhouette, a mask leaking onto the table): searched all
   round, the densest window was noise more often (a prototype on the hard validation split's
   network poses, visible handles within 10° and 5 cm: 69.1 % all round, 76.4 % within 60°).
4. **Centre.** With an accepted circle and ``move_centre``, the centre moves onto the circle's
   centre in the object's xz plane (the box of a mug is centred on its body's axis).
5. **The heading network's prior** (given ``turn_probabilities``: the estimator runs the mug
   heading network, :mod:`gpv_pose_core.model.heading_net`, on the mug's points in the
   predicted frame). Step 3 then searches all round, each direction's count weighted by the
   network's probability that the handle points there (:func:`direction_prior`) plus
   ``prior_floor``, so a handle far from the predicted x axis is found where the network
   agrees, and strays near it count for less where the network does not. Where step 2 or 3
   finds no handle, the rotation takes the network's own turn when its confidence
   (:func:`~gpv_pose_core.refinement.heading.read_turn`) is at least ``fallback_confidence``
   (``by_network``): for a handle the mask or the depth lost, the network reads the whole cloud.
   (Chosen on dumps of ``default``'s poses on four validation splits, hard ``--seed 93000 /
   95000 / 96000`` and standard ``93000``, visible handles within 10° and 5 cm: 347 of 455 ->
   355 with the prior, 361 with the fallback too; no split lower.)

Chosen on the validation splits (``--seed 93000``) with the ``default`` model and measured on
the test splits in the model card. It is not part of GPV-Pose; it is on by default in
:class:`~gpv_pose_core.PoseEstimator` (``refine_handle=False`` turns it off), which runs it on
the same points as the box refinement, before it: at least ``cloud_points`` (4,096) of a mug's,
drawn from its mask after the network's draws (validation pair, ``default``: mug 10°5cm with
1,024 / 2,048 / 4,096 / 8,192 points 69.7 / 74.3 / 74.3 / 70.5 on the hard split and 86.2 /
87.7 / 89.5 / 93.4 on the standard one; a better body circle, so better centres, and more of
the handle's points).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gpv_pose_core.refinement.checks import check_settings, object_arrays
from gpv_pose_core.refinement.heading import read_turn
from gpv_pose_core.rotations import rotation_about_y

__all__ = ["HandleRefinement", "RefinedHandle", "refine_handle", "fit_circle",
           "direction_prior"]


@dataclass(frozen=True)
class HandleRefinement:
    """Settings of :func:`refine_handle` (module docstring, steps 1-5; lengths in metres), and
    ``cloud_points``: the least number of a mug's points the estimator refines from (drawn as
    for :class:`~gpv_pose_core.refinement.box.BoxRefinement`).

    The mug heading network (step 5) is the estimator's part: ``use_network`` (False: the
    points alone, step 3 within ``max_turn_deg``), ``weights`` (a mug network file of
    ``gpv-pose train-heading --category mug``; None: the packaged ``heading_mug``) and
    ``network_points`` (the first points of the mug's it reads, as the heading check's)."""

    band_fraction: float = 0.45
    fit_iterations: int = 4
    min_inlier_m: float = 0.0025
    max_radius_change: float = 0.4
    min_fit_points: int = 10
    min_body_fraction: float = 0.5
    handle_gap_m: float = 0.008
    max_reach_m: float = 0.05
    min_handle_points: int = 5
    max_turn_deg: float = 60.0
    window_deg: float = 15.0
    mean_window_deg: float = 20.0
    min_contrast: float = 2.0
    move_centre: bool = True
    cloud_points: int = 4096
    use_network: bool = True
    weights: str | None = None
    network_points: int = 1024
    prior_floor: float = 0.02
    fallback_confidence: float = 0.5

    def __post_init__(self) -> None:
        checks = (
            ("band_fraction", self.band_fraction, 0.0, 0.5),
            ("min_inlier_m", self.min_inlier_m, 0.0, None),
            ("max_radius_change", self.max_radius_change, 0.0, 1.0),
            ("min_body_fraction", self.min_body_fraction, 0.0, 1.0),
            ("handle_gap_m", self.handle_gap_m, 0.0, None),
            ("max_reach_m", self.max_reach_m, 0.0, None),
            ("max_turn_deg", self.max_turn_deg, 0.0, 180.0),
            ("window_deg", self.window_deg, 0.0, 180.0),
            ("mean_window_deg", self.mean_window_deg, 0.0, 180.0),
            ("min_contrast", self.min_contrast, 0.0, None),
            ("prior_floor", self.prior_floor, 0.0, None),
            ("fallback_confidence", self.fallback_confidence, 0.0, 1.0),
        )
        check_settings(self, checks, ("fit_iterations", "min_fit_points", "min_handle_points",
                                      "cloud_points", "network_points"), least_int=1)
        if self.max_reach_m <= self.handle_gap_m:
            raise ValueError(
                f"HandleRefinement.max_reach_m ({self.max_reach_m}) must exceed handle_gap_m "
                f"({self.handle_gap_m})")
        if self.mean_window_deg < self.window_deg:
            raise ValueError(
                f"HandleRefinement.mean_window_deg ({self.mean_window_deg}) must be at least "
                f"window_deg ({self.window_deg}): the mean takes the window's points")
        if self.min_fit_points < 3:
            raise ValueError(
                f"HandleRefinement.min_fit_points must be >= 3 (a circle), got "
                f"{self.min_fit_points}")


@dataclass(frozen=True)
class RefinedHandle:
    """Result of :func:`refine_handle`, camera frame, metres.

    ``rotation_applied``: the rotation was turned (step 3) by ``turn_deg`` about the object's y
    axis (right-handed: ``rotation = predicted @ R_y(turn_deg)``); ``centre_applied``: the
    centre moved onto the body's axis (step 4); ``handle_points`` (all beyond the body) and
    ``window_points`` (those in the winning direction's window): what step 3 saw (0 when step
    2 failed); ``body_radius_m``: the fitted radius (NaN when step 2 failed); ``by_network``:
    the turn is the heading network's own (step 5: no handle found in the points)."""

    rotation: np.ndarray
    translation_m: np.ndarray
    rotation_applied: bool
    centre_applied: bool
    turn_deg: float
    handle_points: int
    window_points: int
    body_radius_m: float
    by_network: bool = False


#: ``fit_circle``'s collinearity limit: det / trace^2 of the points' (x, z) spread (0 on a line,
#: 0.25 for points all round a circle; a mug's body band gave 0.014 at least, median 0.21, on the
#: four synthetic splits).
_LINE_LIMIT = 1e-3
#: Spacing of the directions step 3 tries, degrees.
_DIRECTION_STEP_DEG = 2.0


def fit_circle(x: np.ndarray, z: np.ndarray) -> tuple[float, float, float]:
    """Least-squares algebraic circle (Kåsa) through points ``(x, z)`` (``(N,)`` each, N >= 3):
    ``(centre_x, centre_z, radius)``, in the points' units. It minimises
    ``sum (x^2 + z^2 - 2 a x - 2 b z - c)^2``; an arc of a circle gives its centre and radius
    exactly (without noise), also when only part of it is seen. Solved in closed form about the
    points' mean (the same minimum; centring keeps the 2 x 2 system well conditioned). Points
    too close to a line (the determinant of their spread under ``_LINE_LIMIT`` times its
    squared trace) have no circle: the radius is then infinite."""
    mx, mz = float(x.mean()), float(z.mean())
    u, v = x - mx, z - mz
    uu, vv, uv = float(u @ u), float(v @ v), float(u @ v)
    w = u * u + v * v
    det = uu * vv - uv * uv
    if det <= _LINE_LIMIT * (uu + vv) ** 2:  # (on a line the fit is a meaningless small circle)
        return mx, mz, float("inf")
    ru, rv = float(u @ w), float(v @ w)
    # [uu uv; uv vv] [2a; 2b] = [u.w; v.w] about the mean
    a = 0.5 * (vv * ru - uv * rv) / det
    b = 0.5 * (uu * rv - uv * ru) / det
    radius_sq = float(w.mean()) + a * a + b * b
    return mx + a, mz + b, float(np.sqrt(radius_sq))


def refine_handle(
    points_cam_m: np.ndarray,
    rotation: np.ndarray,
    translation_m: np.ndarray,
    size_m: np.ndarray,
    settings: HandleRefinement = HandleRefinement(),
    turn_probabilities: np.ndarray | None = None,
) -> RefinedHandle:
    """A mug's pose turned toward its seen handle and centred on its body (module docstring).

    Args:
        points_cam_m: ``(N, 3)`` the mug's depth points, camera frame, metres.
        rotation: ``(3, 3)`` object-to-camera rotation of the prediction (mug frame: y up,
            handle along +x).
        translation_m: ``(3,)`` box centre in the camera frame, metres.
        size_m: ``(3,)`` full box extents along x, y, z, metres (all > 0).
        settings: :class:`HandleRefinement`.
        turn_probabilities: ``(bins,)`` the mug heading network's turn distribution for this
            pose (:func:`gpv_pose_core.refinement.heading.read_turn`; bin ``k`` a turn of ``k *
            360 / bins`` degrees about the predicted y axis), or None: the points alone (step 5
            of the module docstring).

    Returns:
        :class:`RefinedHandle` (new arrays; unchanged copies where a step found too little).

    Raises:
        ValueError: wrong shapes, non-finite values or a non-positive size; probabilities not
            finite or fewer than 4.
    """
    points, rot, centre, size = object_arrays(points_cam_m, rotation, translation_m, size_m)
    probabilities = _checked_probabilities(turn_probabilities)

    def unchanged(handle_points: int = 0, window_points: int = 0,
                  radius: float = float("nan"), moved: np.ndarray | None = None) -> RefinedHandle:
        kept = centre.copy() if moved is None else moved
        if probabilities is not None:
            turn_rad, confidence = read_turn(probabilities)
            if confidence >= settings.fallback_confidence:
                return RefinedHandle(rot @ rotation_about_y(turn_rad), kept, True,
                                     moved is not None, float(np.degrees(turn_rad)),
                                     handle_points, window_points, radius, by_network=True)
        return RefinedHandle(rot.copy(), kept, False, moved is not None, 0.0, handle_points,
                             window_points, radius)

    # (3, N) object-frame coordinates: rot.T @ (p - t)
    local = rot.T @ (points - centre).T
    band = np.abs(local[1]) < settings.band_fraction * size[1]
    x, z = local[0, band], local[2, band]
    keep = np.ones(x.shape[0], dtype=bool)
    cx = cz = radius = 0.0
    for _ in range(settings.fit_iterations):
        if np.count_nonzero(keep) < settings.min_fit_points:
            return unchanged()
        cx, cz, radius = fit_circle(x[keep], z[keep])
        residual = np.abs(np.hypot(x - cx, z - cz) - radius)
        kept = residual[keep]
        middle = kept.shape[0] // 2
        sigma = 1.4826 * float(np.partition(kept, middle)[middle])  # (upper) median
        keep = residual < max(settings.min_inlier_m, 3.0 * sigma)
    predicted_radius = 0.5 * size[2]
    change = settings.max_radius_change
    if not (1.0 - change) * predicted_radius <= radius <= (1.0 + change) * predicted_radius:
        return unchanged(radius=radius)
    # A circle that only a few of the band's points lie on is no body (e.g. points on a line,
    # which a circle crosses); a mug's body held 66-99 % of them on both test splits.
    if np.count_nonzero(keep) < settings.min_body_fraction * x.shape[0]:
        return unchanged(radius=radius)
    moved = centre + rot @ np.array([cx, 0.0, cz]) if settings.move_centre else None

    beyond = np.hypot(x - cx, z - cz) - radius
    handle = (beyond > settings.handle_gap_m) & (beyond < settings.max_reach_m)
    count = int(np.count_nonzero(handle))
    if count < settings.min_handle_points:
        return unchanged(count, 0, radius, moved)
    azimuth_deg = np.degrees(np.arctan2(z[handle] - cz, x[handle] - cx))
    if probabilities is None:
        steps = int(settings.max_turn_deg // _DIRECTION_STEP_DEG)
        directions = _DIRECTION_STEP_DEG * np.arange(-steps, steps + 1)
    else:
        half_turn = int(round(180.0 / _DIRECTION_STEP_DEG))
        directions = _DIRECTION_STEP_DEG * np.arange(-half_turn, half_turn)
    # (D, H) angle between each candidate direction and each handle point, 0..180°
    apart = np.abs((azimuth_deg[None, :] - directions[:, None] + 180.0) % 360.0 - 180.0)
    in_window = (apart <= settings.window_deg).sum(axis=1)
    score = in_window.astype(np.float64)
    if probabilities is not None:
        score *= direction_prior(probabilities, directions) + settings.prior_floor
    top = score.max()
    winners = np.flatnonzero(score >= top - 1e-12 * max(1.0, top))
    best = int(winners[np.argmin(np.abs(directions[winners]))])  # the nearest among equals
    most = int(in_window[best])
    uniform_share = count * min(1.0, settings.window_deg / 180.0)
    if most < settings.min_handle_points or most < settings.min_contrast * uniform_share:
        return unchanged(count, most, radius, moved)
    chosen = np.radians(azimuth_deg[apart[best] <= settings.mean_window_deg])
    turn = np.arctan2(float(np.sin(chosen).mean()), float(np.cos(chosen).mean()))
    c, s = np.cos(turn), np.sin(turn)
    # Columns: the new x axis is the old frame's direction at azimuth `turn` (x toward z).
    about_y = np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])
    # (a right-handed turn about y by -turn)
    return RefinedHandle(rot @ about_y, centre.copy() if moved is None else moved, True,
                         moved is not None, -float(np.degrees(turn)), count, most, radius)


#: Half-width of the moving average that smooths the network's prior over directions, degrees
#: (the window of its 10° bins).
_PRIOR_SMOOTHING_DEG = 4.0


def _checked_probabilities(probabilities: np.ndarray | None) -> np.ndarray | None:
    if probabilities is None:
        return None
    probs = np.asarray(probabilities, dtype=np.float64).reshape(-1)
    if len(probs) < 4 or not np.isfinite(probs).all():
        raise ValueError(f"turn_probabilities must be 4 or more finite values, got {probs.shape}")
    return probs


def direction_prior(probabilities: np.ndarray, directions_deg: np.ndarray) -> np.ndarray:
    """``(D,)`` the heading network's probability that the handle points at each direction
    (azimuth ``atan2(z, x)`` in the predicted frame, degrees): its turn distribution
    ``(bins,)`` read at the turn that brings x there (``-azimuth``: a turn ``R_y(a)`` takes x to
    azimuth ``-a``), linearly between bins, averaged over ±4° in 2° steps."""
    probs = np.asarray(probabilities, dtype=np.float64).reshape(-1)
    bins = len(probs)
    offsets = np.arange(-_PRIOR_SMOOTHING_DEG, _PRIOR_SMOOTHING_DEG + 1e-9, _DIRECTION_STEP_DEG)
    turns = (-(np.asarray(directions_deg, np.float64)[:, None] + offsets[None, :])) % 360.0
    position = turns * bins / 360.0
    low = np.floor(position).astype(np.int64) % bins
    weight = position - np.floor(position)
    return ((1.0 - weight) * probs[low] + weight * probs[(low + 1) % bins]).mean(axis=1)
