"""From a depth image and an object mask to the network's input points.

Conventions:
- Depth images are ``(H, W)``: integer images (e.g. uint16) are in units of ``depth_scale``
  metres (0.001 = millimetres, the NOCS and RealSense default); float images are metres already.
- Pixel ``(row v, column u)`` looks along the ray through ``K^-1 [u, v, 1]`` (integer pixel
  coordinates, no half-pixel shift, as NOCS and the authors back-project).
- Points are in the camera optical frame: x right, y down, z forward, metres.

Pipeline of :func:`sample_object_points` (all vectorised, numpy only):

1. keep the mask's pixels whose depth is finite and inside ``[min_depth_m, max_depth_m]``;
2. gross-outlier removal on depth: with ``med`` the median depth of those pixels and ``MAD`` the
   median absolute deviation from it, keep ``|z - med| <= max(outlier_min_band_m,
   outlier_mad_factor * 1.4826 * MAD)`` (1.4826 * MAD estimates a standard deviation). The
   floor must be at least the object's largest depth extent, or a legitimate far corner of an
   object whose visible surface is mostly near would be cut. The standalone default,
   ``DEFAULT_OUTLIER_MIN_BAND_M`` = 0.66 m (1.25 x the laptop's mean box diagonal), is safe for
   every NOCS category; :func:`category_outlier_band_m` gives the tighter per-category floor
   that the estimator uses (1.25 x the category's mean box diagonal: 0.22 m for a can, 0.65 m
   for a laptop; never below 0.15 m). Median and MAD come from an evenly strided subset of at
   most about 4096 points (for speed on big masks). This drops background seen through a
   loose mask (a wall, the floor far behind) and flying pixels; background closer than the band
   stays;
3. refuse (:class:`SamplingError`) when fewer than ``min_points`` points remain;
4. return exactly ``num_points`` points drawn uniformly: without replacement when enough points
   exist; otherwise every point once plus uniform draws with replacement for the remainder,
   shuffled. :func:`sample_point_sets_from_pixels` makes several such draws of one object,
   independently (the estimator's ``samples``); its first draw is the single draw's.
"""

from __future__ import annotations

import numpy as np

from gpv_pose_core.categories import category_by_id

__all__ = [
    "SamplingError",
    "DEFAULT_NUM_POINTS",
    "DEFAULT_MIN_POINTS",
    "DEFAULT_MIN_DEPTH_M",
    "DEFAULT_MAX_DEPTH_M",
    "DEFAULT_OUTLIER_MAD_FACTOR",
    "DEFAULT_OUTLIER_MIN_BAND_M",
    "CATEGORY_BAND_FACTOR",
    "CATEGORY_BAND_FLOOR_M",
    "MAX_SAMPLES",
    "category_outlier_band_m",
    "validate_intrinsics",
    "depth_to_metres",
    "backproject",
    "backproject_pixels",
    "label_pixel_groups",
    "remove_depth_outliers",
    "sample_object_points",
    "sample_point_sets_from_pixels",
]

DEFAULT_NUM_POINTS = 1028
DEFAULT_MIN_POINTS = 50
DEFAULT_MIN_DEPTH_M = 0.05
DEFAULT_MAX_DEPTH_M = 10.0
DEFAULT_OUTLIER_MAD_FACTOR = 3.0
#: Band floor safe for every category (1.25 x the laptop's mean box diagonal, rounded up).
DEFAULT_OUTLIER_MIN_BAND_M = 0.66
#: Per-category band floor: this factor times the category's mean box diagonal ...
CATEGORY_BAND_FACTOR = 1.25
#: ... but never below this many metres.
CATEGORY_BAND_FLOOR_M = 0.15
#: Most point draws per object (the estimator's and node's ``samples``).
MAX_SAMPLES = 16
_MAD_TO_SIGMA = 1.4826
_STAT_SAMPLES = 2048


class SamplingError(ValueError):
    """A mask or depth image that cannot give the network's input points (the message says why)."""


def category_outlier_band_m(category_id: int, floor_m: float = CATEGORY_BAND_FLOOR_M) -> float:
    """Depth-outlier band floor for an object of NOCS category ``category_id``, metres.

    ``max(floor_m, CATEGORY_BAND_FACTOR * |mean box size|)``: no point of an object up to 1.25x
    the category's mean size lies farther than this from the median depth of its points.
    Raises ``UnknownCategoryError`` for ids outside 1..6.
    """
    size = np.asarray(category_by_id(category_id).mean_size_m, dtype=np.float64)
    return max(float(floor_m), CATEGORY_BAND_FACTOR * float(np.linalg.norm(size)))


def validate_intrinsics(K: np.ndarray) -> np.ndarray:
    """Check a pinhole camera matrix and return it as ``(3, 3)`` float64.

    Expects ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` with finite entries and ``fx, fy > 0``
    (pixels). Raises :class:`SamplingError` otherwise.
    """
    try:
        K_arr = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise SamplingError(f"K must be a 3x3 numeric matrix: {err}") from None
    if K_arr.shape == (9,):
        K_arr = K_arr.reshape(3, 3)
    if K_arr.shape != (3, 3):
        raise SamplingError(
            f"K must be a 3x3 camera matrix (or its 9 row-major entries), got shape {K_arr.shape}"
        )
    if not np.all(np.isfinite(K_arr)):
        raise SamplingError(f"K has non-finite entries: {K_arr.tolist()}")
    if K_arr[0, 0] <= 0 or K_arr[1, 1] <= 0:
        raise SamplingError(
            f"K has focal lengths fx={K_arr[0, 0]}, fy={K_arr[1, 1]}; both must be > 0 pixels "
            "(is K all zeros, e.g. from an uncalibrated CameraInfo?)"
        )
    if K_arr[1, 0] != 0 or K_arr[2, 0] != 0 or K_arr[2, 1] != 0 or K_arr[2, 2] != 1:
        raise SamplingError(
            f"K must be upper triangular with K[2] = [0, 0, 1], got {K_arr.tolist()}"
        )
    return K_arr


def depth_to_metres(depth: np.ndarray, depth_scale: float = 0.001) -> np.ndarray:
    """Convert a depth image to ``(H, W)`` float32 metres.

    Args:
        depth: ``(H, W)`` integer image in units of ``depth_scale`` metres (uint16 millimetres
            with the default), or a float image already in metres (``depth_scale`` is then
            ignored). Zero means "no measurement" in both.
        depth_scale: metres per integer depth unit, > 0.

    Raises:
        SamplingError: not 2-D, not numeric, or a bad ``depth_scale``.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise SamplingError(f"depth must be a 2-D (H, W) image, got shape {depth.shape}")
    if depth.dtype == np.bool_ or not (
        np.issubdtype(depth.dtype, np.integer) or np.issubdtype(depth.dtype, np.floating)
    ):
        raise SamplingError(
            f"depth must be an integer (e.g. uint16 mm) or float (metres) image, got {depth.dtype}"
        )
    if np.issubdtype(depth.dtype, np.floating):
        return depth.astype(np.float32, copy=False)
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise SamplingError(f"depth_scale must be a positive number of metres, got {depth_scale}")
    return depth.astype(np.float32) * np.float32(depth_scale)


def backproject_pixels(
    depth_m_flat: np.ndarray, pixel_index: np.ndarray, width: int, K: np.ndarray
) -> np.ndarray:
    """Back-project given pixels of a flattened depth image, ``(M, 3)`` float32 metres.

    Args:
        depth_m_flat: ``(H * W,)`` depth in metres (row-major ravel of the image).
        pixel_index: ``(M,)`` flat pixel indices ``v * width + u``.
        width: image width W in pixels.
        K: ``(3, 3)`` camera matrix (validated by :func:`validate_intrinsics`).

    No validity filtering happens here: invalid depth stays in the result.
    """
    K = validate_intrinsics(K)
    rows = pixel_index // width
    cols = pixel_index - rows * width
    z = depth_m_flat[pixel_index].astype(np.float32, copy=False)
    fx, skew, cx = K[0]
    fy, cy = K[1, 1], K[1, 2]
    y_norm = (rows.astype(np.float32) - np.float32(cy)) / np.float32(fy)
    x_norm = (cols.astype(np.float32) - np.float32(cx) - np.float32(skew) * y_norm) / np.float32(
        fx
    )
    return np.stack((x_norm * z, y_norm * z, z), axis=1)


def _valid_depth(z: np.ndarray, min_depth_m: float, max_depth_m: float) -> np.ndarray:
    """``(M,)`` bool: finite depth inside ``[min_depth_m, max_depth_m]`` (this also drops 0)."""
    with np.errstate(invalid="ignore"):
        return np.isfinite(z) & (z >= min_depth_m) & (z <= max_depth_m) & (z > 0)


def backproject(
    depth_m: np.ndarray,
    mask: np.ndarray,
    K: np.ndarray,
    min_depth_m: float = 0.0,
    max_depth_m: float = float("inf"),
) -> np.ndarray:
    """Back-project the masked pixels with valid depth to ``(M, 3)`` float32 camera points.

    Args:
        depth_m: ``(H, W)`` depth in metres (see :func:`depth_to_metres`).
        mask: ``(H, W)`` bool (or 0/non-0) object mask.
        K: ``(3, 3)`` camera matrix in pixels.
        min_depth_m, max_depth_m: valid depth range; 0, NaN and inf are always dropped.

    Returns:
        ``(M, 3)`` float32 points ``(x, y, z)`` in the camera optical frame (x right, y down,
        z forward), metres; rows in row-major pixel order.
    """
    depth_m = np.asarray(depth_m)
    mask = np.asarray(mask)
    if depth_m.ndim != 2 or mask.shape != depth_m.shape:
        raise SamplingError(
            f"depth and mask must be 2-D images of one shape, got {depth_m.shape} and {mask.shape}"
        )
    pixel_index = np.flatnonzero(mask)
    points = backproject_pixels(depth_m.reshape(-1), pixel_index, depth_m.shape[1], K)
    return points[_valid_depth(points[:, 2], min_depth_m, max_depth_m)]


def remove_depth_outliers(
    points: np.ndarray,
    mad_factor: float | None = DEFAULT_OUTLIER_MAD_FACTOR,
    min_band_m: float = DEFAULT_OUTLIER_MIN_BAND_M,
) -> np.ndarray:
    """``(M,)`` bool, True where a point's depth is not a gross outlier (module doc, step 2).

    Keeps ``|z - median(z)| <= max(min_band_m, mad_factor * 1.4826 * MAD)``. ``mad_factor=None``
    keeps everything.
    """
    return _depth_inliers(points[:, 2], mad_factor, min_band_m)


def _depth_inliers(z: np.ndarray, mad_factor: float | None, min_band_m: float) -> np.ndarray:
    """``(M,)`` bool inliers of the depth-outlier rule for depths ``z (M,)`` in metres."""
    if mad_factor is None or z.size == 0:
        return np.ones(z.shape, dtype=bool)
    # The statistics come from an evenly strided subset of at most ~2 x _STAT_SAMPLES points
    # (the pixels are in row-major order, so the subset covers the whole mask): same answer to
    # well below a millimetre, a fraction of the time for large masks.
    step = max(1, z.size // _STAT_SAMPLES)
    z_stat = z[::step]
    median_m = np.median(z_stat)
    mad_m = float(np.median(np.abs(z_stat - median_m)))
    band_m = max(float(min_band_m), float(mad_factor) * _MAD_TO_SIGMA * mad_m)
    return np.abs(z - median_m) <= band_m


def sample_point_sets_from_pixels(
    depth_m_flat: np.ndarray,
    pixel_index: np.ndarray,
    width: int,
    K: np.ndarray,
    num_points: int = DEFAULT_NUM_POINTS,
    sets: int = 1,
    min_points: int = DEFAULT_MIN_POINTS,
    rng: np.random.Generator | None = None,
    min_depth_m: float = DEFAULT_MIN_DEPTH_M,
    max_depth_m: float = DEFAULT_MAX_DEPTH_M,
    outlier_mad_factor: float | None = DEFAULT_OUTLIER_MAD_FACTOR,
    outlier_min_band_m: float = DEFAULT_OUTLIER_MIN_BAND_M,
) -> tuple[np.ndarray, int]:
    """``sets`` independent draws of :func:`sample_object_points` for an object given as flat
    pixel indices (the estimator's path).

    The valid pixels and the outlier rule are worked out once; each draw then takes
    ``num_points`` of the kept points as step 4 of the module docstring, one after another from
    ``rng`` (so the first draw is the one ``sample_object_points`` makes with the same
    generator).

    Args:
        depth_m_flat: ``(H * W,)`` depth in metres.
        pixel_index: ``(M,)`` flat indices ``v * width + u`` of the object's pixels.
        width: image width in pixels.
        sets: independent draws, >= 1.
        The rest as :func:`sample_object_points`.

    Returns:
        ``(points, valid_count)``: ``(sets, num_points, 3)`` float32 camera-frame points in
        metres and how many distinct valid points they were drawn from.

    Raises:
        SamplingError: ``num_points`` or ``sets`` below 1, an empty mask, or fewer than
        ``min_points`` valid points.
    """
    if num_points < 1:
        raise SamplingError(f"num_points must be >= 1, got {num_points}")
    if sets < 1:
        raise SamplingError(f"sets must be >= 1, got {sets}")
    if pixel_index.size == 0:
        raise SamplingError("the mask is empty (no pixel carries this label)")
    z_all = depth_m_flat[pixel_index]
    valid = _valid_depth(z_all, min_depth_m, max_depth_m)
    valid_count = int(np.count_nonzero(valid))
    if valid_count < min_points:
        raise SamplingError(
            f"only {valid_count} of the mask's {pixel_index.size} pixels have valid depth "
            f"(finite, {min_depth_m:g}..{max_depth_m:g} m); at least {min_points} are needed: "
            "check the depth image, its depth_scale and that the mask lies on the object"
        )
    # Outliers are decided on depth alone, so only the drawn pixels are back-projected.
    all_valid = valid_count == pixel_index.size
    index_valid = pixel_index if all_valid else pixel_index[valid]
    z_valid = z_all if all_valid else z_all[valid]
    keep = _depth_inliers(z_valid, outlier_mad_factor, outlier_min_band_m)
    count = int(np.count_nonzero(keep))
    if count < valid_count:
        index_valid = index_valid[keep]
    if count < min_points:
        raise SamplingError(
            f"only {count} points remain after removing {valid_count - count} depth outliers; "
            f"at least {min_points} are needed"
        )
    if rng is None:
        rng = np.random.default_rng()
    choices = []
    for _ in range(sets):
        if count >= num_points:
            choice = rng.choice(count, size=num_points, replace=False)
        else:
            extra = rng.integers(0, count, size=num_points - count)
            choice = np.concatenate((np.arange(count), extra))
        # Raster order of the drawn pixels: neighbouring points then sit near each other in
        # memory, which makes the network's neighbour gathers cache-friendly (measured: the
        # 1028-point level-0 graph convolution 1.4x faster than on shuffled points). The set
        # of points is the same; the network's pooling draw picks uniformly either way.
        choices.append(np.sort(choice))
    points = backproject_pixels(depth_m_flat, index_valid[np.concatenate(choices)], width, K)
    return np.ascontiguousarray(points, dtype=np.float32).reshape(sets, num_points, 3), count


def sample_object_points(
    depth_m: np.ndarray,
    mask: np.ndarray,
    K: np.ndarray,
    num_points: int = DEFAULT_NUM_POINTS,
    min_points: int = DEFAULT_MIN_POINTS,
    rng: np.random.Generator | None = None,
    min_depth_m: float = DEFAULT_MIN_DEPTH_M,
    max_depth_m: float = DEFAULT_MAX_DEPTH_M,
    outlier_mad_factor: float | None = DEFAULT_OUTLIER_MAD_FACTOR,
    outlier_min_band_m: float = DEFAULT_OUTLIER_MIN_BAND_M,
) -> np.ndarray:
    """Sample the network's input points of one object (module docstring for the steps).

    Args:
        depth_m: ``(H, W)`` depth in metres (see :func:`depth_to_metres`).
        mask: ``(H, W)`` bool object mask.
        K: ``(3, 3)`` camera matrix, pixels.
        num_points: points returned (the network's 1028).
        min_points: fewest valid points accepted.
        rng: random generator for the draw (None: a fresh unseeded one).
        min_depth_m, max_depth_m: valid depth range in metres.
        outlier_mad_factor, outlier_min_band_m: depth-outlier rule; ``None`` disables it.

    Returns:
        ``(num_points, 3)`` float32 points in the camera optical frame, metres.

    Raises:
        SamplingError: bad shapes or K, an empty mask, or fewer than ``min_points`` valid points.
    """
    depth_m = np.asarray(depth_m)
    mask = np.asarray(mask)
    if depth_m.ndim != 2 or mask.shape != depth_m.shape:
        raise SamplingError(
            f"depth and mask must be 2-D images of one shape, got {depth_m.shape} and {mask.shape}"
        )
    points, _ = sample_point_sets_from_pixels(
        depth_m.reshape(-1),
        np.flatnonzero(mask),
        depth_m.shape[1],
        K,
        num_points=num_points,
        sets=1,
        min_points=min_points,
        rng=rng,
        min_depth_m=min_depth_m,
        max_depth_m=max_depth_m,
        outlier_mad_factor=outlier_mad_factor,
        outlier_min_band_m=outlier_min_band_m,
    )
    return points[0]


def label_pixel_groups(labels: np.ndarray) -> dict[int, np.ndarray]:
    """Flat pixel indices of every non-zero label of a label image, all labels in one pass.

    Args:
        labels: ``(H, W)`` integer label image, 0 = background.

    Returns:
        ``{label: (M_label,) int64 flat indices v * W + u}`` in ascending label order, each index
        array ascending. One ``flatnonzero`` and one stable sort over the foreground pixels, so
        the cost does not grow with the number of objects.
    """
    flat = np.asarray(labels).reshape(-1)
    foreground = np.flatnonzero(flat != 0)  # nonzero on a bool array is about 2x faster
    if foreground.size == 0:
        return {}
    values = flat[foreground]
    order = np.argsort(values, kind="stable")
    values_sorted = values[order]
    starts = np.concatenate(([0], np.flatnonzero(values_sorted[1:] != values_sorted[:-1]) + 1))
    ends = np.concatenate((starts[1:], [values_sorted.size]))
    indices_sorted = foreground[order]
    return {int(values_sorted[s]): indices_sorted[s:e] for s, e in zip(starts, ends, strict=True)}
