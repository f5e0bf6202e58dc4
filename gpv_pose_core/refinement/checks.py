"""Input and settings checks shared by the refinement steps (``box``, ``handle``, ``faces``,
``laptop``, ``axis``)."""

from __future__ import annotations

import numpy as np

__all__ = ["check_settings", "object_arrays"]


def check_settings(
    settings: object,
    ranges: tuple[tuple[str, float, float, float | None], ...],
    ints: tuple[str, ...] = (),
    least_int: int | None = None,
) -> None:
    """The settings dataclasses' checks: each ``(name, value, low, high)`` of ``ranges``
    finite and in ``[low, high]`` (``high`` None: no upper bound), each field named in ``ints``
    an int (not a bool), at least ``least_int`` when given.

    Raises:
        ValueError: naming the class and the field.
    """
    owner = type(settings).__name__
    for name, value, low, high in ranges:
        if not np.isfinite(value) or value < low or (high is not None and value > high):
            bound = f"[{low}, {high}]" if high is not None else f">= {low}"
            raise ValueError(f"{owner}.{name} must be in {bound}, got {value!r}")
    for name in ints:
        value = getattr(settings, name)
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or (
                least_int is not None and value < least_int):
            bound = "an int" if least_int is None else f"an int >= {least_int}"
            raise ValueError(f"{owner}.{name} must be {bound}, got {value!r}")


def object_arrays(
    points_cam_m: np.ndarray,
    rotation: np.ndarray,
    translation_m: np.ndarray,
    size_m: np.ndarray,
    min_points: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The inputs of a refinement step as float64 arrays ``(N, 3), (3, 3), (3,), (3,)``,
    checked.

    Raises:
        ValueError: wrong shapes, fewer than ``min_points`` points, non-finite values or a
            non-positive size.
    """
    points = np.asarray(points_cam_m, dtype=np.float64)
    rot = np.asarray(rotation, dtype=np.float64)
    centre = np.asarray(translation_m, dtype=np.float64).reshape(-1)
    size = np.asarray(size_m, dtype=np.float64).reshape(-1)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < min_points:
        raise ValueError(f"points_cam_m must be (N >= {min_points}, 3), got {points.shape}")
    if rot.shape != (3, 3) or centre.shape != (3,) or size.shape != (3,):
        raise ValueError(
            f"rotation (3, 3), translation_m (3,), size_m (3,) expected, got {rot.shape}, "
            f"{centre.shape}, {size.shape}"
        )
    if not (np.isfinite(points).all() and np.isfinite(rot).all() and np.isfinite(centre).all()):
        raise ValueError("points, rotation and translation must be finite")
    if not (np.isfinite(size).all() and (size > 0).all()):
        raise ValueError(f"size_m must be finite and positive, got {size}")
    return points, rot, centre, size
