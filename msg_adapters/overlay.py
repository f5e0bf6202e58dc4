"""The overlay image: depth colour-mapped, each object's 3D box, axes and label drawn on it.

Projection: a camera optical-frame point ``p`` (metres; x right, y down, z forward) goes to
pixel ``(u, v) = (K @ p)[:2] / p_z``. Box corners are ``R @ c + t`` for the centred box corners
``c`` of the object's size. Axes are drawn from the object centre along its x (red), y (green),
z (blue) axes, each half the box extent long. Colours follow OpenCV's BGR order.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from msg_adapters.errors import AdapterError
from msg_adapters.image import numpy_to_image
from msg_adapters.markers import BOX_EDGES, CATEGORY_COLORS_RGB, box_corners
from msg_adapters.poses import PoseLike

__all__ = ["colorize_depth", "project_points", "render_overlay", "overlay_image_msg"]

_AXIS_BGR = ((0, 0, 255), (0, 255, 0), (255, 0, 0))
_MIN_Z_M = 1e-3


def colorize_depth(
    depth: np.ndarray, depth_scale: float = 0.001, max_depth_m: float | None = None
) -> np.ndarray:
    """Colour-map a depth image ``(H, W)`` (uint16 units or float metres) to BGR ``(H, W, 3)``.

    Near is warm, far is cool (OpenCV's TURBO map, reversed); invalid depth (0, NaN, inf) is
    black. ``max_depth_m`` defaults to the largest valid depth.

    Raises:
        AdapterError: not a 2-D array.
    """
    d = np.asarray(depth)
    if d.ndim != 2:
        raise AdapterError(f"depth must be a 2-D (H, W) array, got shape {d.shape}")
    if d.dtype.kind in "ui":
        valid = d > 0
        units = d
    else:
        valid = np.isfinite(d) & (d > 0)
        units = np.where(valid, d, 0).astype(np.float32)
    if max_depth_m is None:
        max_units = float(units.max()) if np.any(valid) else 1.0
    else:
        max_units = float(max_depth_m) / float(depth_scale)
    # cv2.convertScaleAbs: saturate(|units * alpha|) -> uint8, fast for uint16 and float32
    gray = cv2.convertScaleAbs(units, alpha=255.0 / max(max_units, 1e-9))
    color = cv2.applyColorMap(255 - gray, cv2.COLORMAP_TURBO)
    color *= valid[:, :, None]
    return color


def project_points(points_cam_m: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project camera-frame points ``(N, 3)`` metres with K ``(3, 3)``.

    Returns:
        pixels ``(N, 2)`` float64 (u, v), and ``in_front`` ``(N,)`` bool (z > 1 mm).
    """
    p = np.asarray(points_cam_m, dtype=np.float64).reshape(-1, 3)
    z = p[:, 2]
    in_front = z > _MIN_Z_M
    uvw = p @ np.asarray(K, dtype=np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / np.where(in_front, z, 1.0)[:, None]
    return uv, in_front


def _category_bgr(category: str) -> tuple[int, int, int]:
    r, g, b = CATEGORY_COLORS_RGB.get(category, (0.8, 0.8, 0.8))
    return int(b * 255), int(g * 255), int(r * 255)


def render_overlay(
    depth: np.ndarray,
    poses: Sequence[PoseLike],
    K: np.ndarray,
    depth_scale: float = 0.001,
    max_depth_m: float | None = None,
) -> np.ndarray:
    """Draw each object's projected box, axes and label on the colour-mapped depth.

    Args:
        depth: ``(H, W)`` uint16 depth in ``depth_scale`` units, or float32 metres with
            ``depth_scale=1``.
        poses: objects (rotation object -> camera, translation metres, size metres).
        K: ``(3, 3)`` intrinsics of the depth image.

    Returns:
        ``(H, W, 3)`` uint8 BGR image.
    """
    canvas = colorize_depth(depth, depth_scale, max_depth_m)
    h, w = canvas.shape[:2]
    limit = 4 * max(h, w)  # keep cv2 coordinates finite and small for far-off-screen points
    for obj in poses:
        R = np.asarray(obj.rotation, dtype=np.float64)
        t = np.asarray(obj.translation, dtype=np.float64).reshape(3)
        size = np.asarray(obj.size, dtype=np.float64).reshape(3)
        corners = box_corners(size) @ R.T + t
        axes_end = t + (R * (size / 2.0)).T  # row a = centre + half-extent along axis a
        uv, ok = project_points(np.vstack([corners, t[None], axes_end]), K)
        uv = np.clip(uv, -limit, limit)
        pix = np.round(uv).astype(np.int32)
        color = _category_bgr(obj.category)
        for i, j in BOX_EDGES:
            if ok[i] and ok[j]:
                cv2.line(canvas, tuple(pix[i]), tuple(pix[j]), color, 2, cv2.LINE_AA)
        for a in range(3):
            if ok[8] and ok[9 + a]:
                cv2.line(canvas, tuple(pix[8]), tuple(pix[9 + a]), _AXIS_BGR[a], 2, cv2.LINE_AA)
        if np.any(ok[:8]):
            top = pix[:8][ok[:8]]
            anchor = (int(top[:, 0].min()), int(max(top[:, 1].min() - 6, 12)))
            text = f"{obj.category} {int(obj.instance_label)}"
            cv2.putText(canvas, text, anchor, cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3,
                        cv2.LINE_AA)
            cv2.putText(canvas, text, anchor, cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255),
                        1, cv2.LINE_AA)
    return canvas


def overlay_image_msg(
    depth: np.ndarray,
    poses: Sequence[PoseLike],
    K: np.ndarray,
    header: Header,
    depth_scale: float = 0.001,
    max_depth_m: float | None = None,
) -> Image:
    """``render_overlay`` as a ``bgr8`` Image carrying ``header``."""
    return numpy_to_image(
        render_overlay(depth, poses, K, depth_scale, max_depth_m), "bgr8", header=header
    )
