"""Analytic boxes and cylinders rendered to a depth image and a panoptic label image (tests only).

numpy only, so any test can use it (``sys.path`` holds ``test/core`` under pytest's rootdir
conftest, or import it by path). Conventions as the project's: camera optical frame (x right,
y down, z forward), metres; ``rotation`` maps object to camera coordinates; ``size`` is the full
extent along the object's x, y, z; a cylinder's axis is the object y axis (diameter = size x,
which should equal size z). Pixel ``(v, u)`` looks along ``K^-1 [u, v, 1]``; its depth is the z
of the nearest surface hit (exact ray casting, no noise).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

__all__ = [
    "AnalyticObject",
    "RenderedScene",
    "render_scene",
    "rotation_about",
    "camera_matrix",
]


@dataclass(frozen=True)
class AnalyticObject:
    """A box or cylinder with a pose.

    Attributes:
        shape: "box" or "cylinder" (axis along the object y axis).
        label: value written into the label image (e.g. ``category_id * 1000 + instance``).
        rotation: ``(3, 3)`` object -> camera rotation.
        translation: ``(3,)`` metres, centre in the camera frame.
        size: ``(3,)`` metres, full extents along the object's x, y, z.
    """

    shape: Literal["box", "cylinder"]
    label: int
    rotation: np.ndarray
    translation: np.ndarray
    size: np.ndarray


@dataclass(frozen=True)
class RenderedScene:
    """``depth_m`` ``(H, W)`` float32 metres (0 = nothing hit), ``labels`` ``(H, W)`` int32."""

    depth_m: np.ndarray
    labels: np.ndarray
    K: np.ndarray

    @property
    def depth_mm(self) -> np.ndarray:
        """``(H, W)`` uint16 millimetres, rounded."""
        return np.round(self.depth_m * 1000.0).astype(np.uint16)


def camera_matrix(
    fx: float = 591.0125, fy: float = 590.16775, cx: float = 322.525, cy: float = 244.11084
) -> np.ndarray:
    """``(3, 3)`` float64 pinhole matrix (REAL275 intrinsics by default)."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def rotation_about(axis: np.ndarray | list[float], angle_rad: float) -> np.ndarray:
    """``(3, 3)`` rotation by ``angle_rad`` about ``axis`` (right-hand rule), Rodrigues."""
    k = np.asarray(axis, dtype=np.float64)
    k = k / np.linalg.norm(k)
    skew = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle_rad) * skew + (1.0 - np.cos(angle_rad)) * (skew @ skew)


def rotation_about_deg(axis: np.ndarray | list[float], angle_deg: float) -> np.ndarray:
    """:func:`rotation_about` with the angle in degrees."""
    return rotation_about(axis, np.radians(angle_deg))


def rotation_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """The angle in degrees of the rotation between two ``(3, 3)`` rotations."""
    return float(np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1.0) / 2.0, -1.0, 1.0))))


def _hit_box(origin: np.ndarray, direction: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Ray parameter of the first hit with an axis-aligned box (slab method); inf if none."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / direction
        t1 = (-half - origin) * inv
        t2 = (half - origin) * inv
    t_near = np.nanmax(np.minimum(t1, t2), axis=1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=1)
    hit = (t_near <= t_far) & (t_far > 0)
    t = np.where(t_near > 0, t_near, t_far)
    return np.where(hit, t, np.inf)


def _hit_cylinder(
    origin: np.ndarray, direction: np.ndarray, radius: float, half_height: float
) -> np.ndarray:
    """Ray parameter of the first hit with a closed cylinder about y; inf if none."""
    ox, oy, oz = origin
    dx, dy, dz = direction[:, 0], direction[:, 1], direction[:, 2]
    a = dx * dx + dz * dz
    b = 2.0 * (ox * dx + oz * dz)
    c = ox * ox + oz * oz - radius * radius
    disc = b * b - 4.0 * a * c
    best = np.full(direction.shape[0], np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        root = np.sqrt(np.where(disc >= 0, disc, np.nan))
        for t in ((-b - root) / (2.0 * a), (-b + root) / (2.0 * a)):
            y = oy + t * dy
            ok = np.isfinite(t) & (t > 0) & (np.abs(y) <= half_height)
            best = np.where(ok & (t < best), t, best)
        for cap in (-half_height, half_height):
            t = (cap - oy) / dy
            x = ox + t * dx
            z = oz + t * dz
            ok = np.isfinite(t) & (t > 0) & (x * x + z * z <= radius * radius)
            best = np.where(ok & (t < best), t, best)
    return best


def render_scene(
    objects: list[AnalyticObject],
    K: np.ndarray | None = None,
    height: int = 480,
    width: int = 640,
    background_depth_m: float | None = None,
) -> RenderedScene:
    """Ray-cast ``objects`` (nearest hit wins) into depth and label images.

    Args:
        objects: the objects.
        K: ``(3, 3)`` camera matrix; None: :func:`camera_matrix`.
        height, width: image size in pixels.
        background_depth_m: depth of a fronto-parallel wall behind everything (label 0);
            None: no wall (depth 0 where nothing is hit).
    """
    K = camera_matrix() if K is None else np.asarray(K, dtype=np.float64)
    v, u = np.mgrid[0:height, 0:width]
    pix = np.stack((u.ravel(), v.ravel(), np.ones(u.size)), axis=0).astype(np.float64)
    rays = (np.linalg.inv(K) @ pix).T  # (H*W, 3), z = 1
    unit_rays = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    best_t = np.full(rays.shape[0], np.inf)
    labels = np.zeros(rays.shape[0], dtype=np.int32)
    for obj in objects:
        R = np.asarray(obj.rotation, dtype=np.float64)
        t = np.asarray(obj.translation, dtype=np.float64)
        size = np.asarray(obj.size, dtype=np.float64)
        if obj.shape not in ("box", "cylinder"):
            raise ValueError(f"unknown shape {obj.shape!r}: use 'box' or 'cylinder'")
        # Only rays that pass the bounding sphere can hit.
        along = (unit_rays @ t)[:, None] * unit_rays
        near = np.flatnonzero(np.linalg.norm(along - t, axis=1) <= np.linalg.norm(size) / 2.0)
        origin = R.T @ (-t)
        direction = rays[near] @ R  # rows: R^T d
        if obj.shape == "box":
            hit = _hit_box(origin, direction, size / 2.0)
        else:
            hit = _hit_cylinder(origin, direction, size[0] / 2.0, size[1] / 2.0)
        closer = hit < best_t[near]
        best_t[near[closer]] = hit[closer]
        labels[near[closer]] = obj.label
    depth = np.where(np.isfinite(best_t), best_t * rays[:, 2], 0.0)
    if background_depth_m is not None:
        depth = np.where(np.isfinite(best_t), depth, background_depth_m)
    return RenderedScene(
        depth_m=depth.reshape(height, width).astype(np.float32),
        labels=labels.reshape(height, width).astype(np.int32),
        K=K,
    )
