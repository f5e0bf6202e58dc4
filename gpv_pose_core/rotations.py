"""Rotation-matrix <-> quaternion conversions, the least rotation between two directions and
turns about the y axis, in numpy.

Conventions: rotation matrices act on column vectors (``p_cam = R @ p_obj + t``); quaternions are
``(x, y, z, w)`` with the real part last, as in ROS ``geometry_msgs/Quaternion``, and are returned
with ``w >= 0``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["matrix_to_quaternion_xyzw", "quaternion_xyzw_to_matrix", "rotation_between",
           "rotation_about_y"]


def matrix_to_quaternion_xyzw(rotation: np.ndarray) -> np.ndarray:
    """Convert rotation matrices ``(..., 3, 3)`` to unit quaternions ``(..., 4)`` as (x, y, z, w).

    Uses the numerically stable branch per matrix (largest of w, x, y, z first).

    Raises:
        ValueError: if the trailing shape is not (3, 3).
    """
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape[-2:] != (3, 3):
        raise ValueError(f"expected rotation matrices of shape (..., 3, 3), got {r.shape}")
    m = r.reshape(-1, 3, 3)
    m00, m11, m22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    # 4 * (w^2, x^2, y^2, z^2)
    sq = np.stack(
        [
            1.0 + m00 + m11 + m22,
            1.0 + m00 - m11 - m22,
            1.0 - m00 + m11 - m22,
            1.0 - m00 - m11 + m22,
        ],
        axis=1,
    )
    best = np.argmax(sq, axis=1)
    q = np.empty((m.shape[0], 4))  # (w, x, y, z)
    s = 2.0 * np.sqrt(np.maximum(sq[np.arange(m.shape[0]), best], 1e-300))
    for branch in range(4):
        sel = best == branch
        if not np.any(sel):
            continue
        mm, ss = m[sel], s[sel]
        if branch == 0:
            q[sel] = np.stack(
                [0.25 * ss, (mm[:, 2, 1] - mm[:, 1, 2]) / ss, (mm[:, 0, 2] - mm[:, 2, 0]) / ss,
                 (mm[:, 1, 0] - mm[:, 0, 1]) / ss], axis=1)
        elif branch == 1:
            q[sel] = np.stack(
                [(mm[:, 2, 1] - mm[:, 1, 2]) / ss, 0.25 * ss, (mm[:, 0, 1] + mm[:, 1, 0]) / ss,
                 (mm[:, 0, 2] + mm[:, 2, 0]) / ss], axis=1)
        elif branch == 2:
            q[sel] = np.stack(
                [(mm[:, 0, 2] - mm[:, 2, 0]) / ss, (mm[:, 0, 1] + mm[:, 1, 0]) / ss, 0.25 * ss,
                 (mm[:, 1, 2] + mm[:, 2, 1]) / ss], axis=1)
        else:
            q[sel] = np.stack(
                [(mm[:, 1, 0] - mm[:, 0, 1]) / ss, (mm[:, 0, 2] + mm[:, 2, 0]) / ss,
                 (mm[:, 1, 2] + mm[:, 2, 1]) / ss, 0.25 * ss], axis=1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1.0
    xyzw = q[:, [1, 2, 3, 0]]
    return xyzw.reshape(r.shape[:-2] + (4,))


def quaternion_xyzw_to_matrix(quaternion: np.ndarray) -> np.ndarray:
    """Convert quaternions ``(..., 4)`` as (x, y, z, w) to rotation matrices ``(..., 3, 3)``.

    The quaternion is normalised first; a zero quaternion raises ValueError.
    """
    q = np.asarray(quaternion, dtype=np.float64)
    if q.shape[-1] != 4:
        raise ValueError(f"expected quaternions of shape (..., 4), got {q.shape}")
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm < 1e-12):
        raise ValueError("cannot convert a zero quaternion to a rotation matrix")
    x, y, z, w = np.moveaxis(q / norm, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The least rotation ``(3, 3)`` taking unit vector ``a`` onto unit vector ``b`` (``(3,)``
    each): about ``a x b`` by their angle (Rodrigues). Equal vectors give the identity; opposite
    ones a half turn about an axis perpendicular to ``a`` (any such turn is a least one)."""
    a = np.asarray(a, dtype=np.float64).reshape(3)
    b = np.asarray(b, dtype=np.float64).reshape(3)
    axis = np.cross(a, b)
    sine, cosine = float(np.linalg.norm(axis)), float(a @ b)
    if sine < 1e-12:
        if cosine > 0:
            return np.eye(3)
        # opposite: turn half round the axis perpendicular to a that is farthest from a's
        # largest component (well conditioned)
        helper = np.eye(3)[int(np.argmin(np.abs(a)))]
        k = np.cross(a, helper)
        k /= np.linalg.norm(k)
        return 2.0 * np.outer(k, k) - np.eye(3)
    k = axis / sine
    skew = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + sine * skew + (1.0 - cosine) * skew @ skew


def rotation_about_y(angle_rad: float) -> np.ndarray:
    """``(3, 3)`` the right-handed rotation by ``angle_rad`` radians about the y axis (z toward
    x): ``R @ rotation_about_y(a)`` turns frame ``R`` about its own y axis."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
