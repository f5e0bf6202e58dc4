"""``sensor_msgs/CameraInfo`` <-> the 3x3 intrinsic matrix K.

K maps camera optical-frame points (x right, y down, z forward, metres) to pixels:
``[u, v, 1]^T ~ K @ [x, y, z]^T`` with ``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]``.
"""

from __future__ import annotations

import numpy as np
from sensor_msgs.msg import CameraInfo
from std_msgs.msg import Header

from msg_adapters.errors import AdapterError

__all__ = ["camera_info_to_K", "check_camera_info_size", "make_camera_info"]


def camera_info_to_K(msg: CameraInfo) -> np.ndarray:
    """Return K ``(3, 3)`` float64 from ``msg.k`` (row-major), validated.

    Raises:
        AdapterError: ``k`` without 9 values, non-finite values, a zero or negative focal
            length, or a last row other than ``[0, 0, 1]`` (an uncalibrated camera publishes
            all zeros: calibrate it or publish the intrinsics of the depth stream).
    """
    k = np.asarray(msg.k, dtype=np.float64)
    if k.size != 9:
        raise AdapterError(f"camera_info.k must have 9 values, got {k.size}")
    K = k.reshape(3, 3).copy()
    if not np.all(np.isfinite(K)):
        raise AdapterError(f"camera_info.k has non-finite values: {K.tolist()}")
    if K[0, 0] <= 0.0 or K[1, 1] <= 0.0:
        raise AdapterError(
            f"camera_info.k has focal lengths fx={K[0, 0]}, fy={K[1, 1]}: both must be > 0 "
            "(an all-zero K means the camera is not calibrated)"
        )
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0.0:
        raise AdapterError(
            f"camera_info.k is not an intrinsic matrix (rows {K[1].tolist()}, {K[2].tolist()}; "
            "expected [0, fy, cy] and [0, 0, 1])"
        )
    return K


def check_camera_info_size(msg: CameraInfo, width: int, height: int) -> None:
    """Check that the camera info describes an image of ``width x height`` pixels.

    A width and height of 0 (left unset by some drivers) are accepted.

    Raises:
        AdapterError: the sizes differ.
    """
    if msg.width == 0 and msg.height == 0:
        return
    if int(msg.width) != int(width) or int(msg.height) != int(height):
        raise AdapterError(
            f"camera_info is for {msg.width}x{msg.height} images but the depth image is "
            f"{width}x{height}: publish the camera info of the depth stream"
        )


def make_camera_info(
    K: np.ndarray, width: int, height: int, header: Header | None = None
) -> CameraInfo:
    """Build a CameraInfo for an undistorted pinhole camera with intrinsics ``K`` ``(3, 3)``.

    ``d`` is empty with ``distortion_model="plumb_bob"`` of zeros, ``r`` the identity and
    ``p = [K | 0]``.

    Raises:
        AdapterError: K is not a valid ``(3, 3)`` intrinsic matrix.
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise AdapterError(f"K must have shape (3, 3), got {K.shape}")
    msg = CameraInfo()
    if header is not None:
        msg.header.stamp = header.stamp
        msg.header.frame_id = header.frame_id
    msg.width = int(width)
    msg.height = int(height)
    msg.distortion_model = "plumb_bob"
    msg.d = [0.0] * 5
    msg.k = K.reshape(-1).tolist()
    msg.r = np.eye(3).reshape(-1).tolist()
    msg.p = np.hstack([K, np.zeros((3, 1))]).reshape(-1).tolist()
    camera_info_to_K(msg)
    return msg
