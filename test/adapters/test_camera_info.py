"""CameraInfo -> K validation and the CameraInfo builder."""

from __future__ import annotations

import numpy as np
import pytest
from sensor_msgs.msg import CameraInfo

from msg_adapters import AdapterError, camera_info_to_K, check_camera_info_size, make_camera_info

K_REAL275 = np.array([[591.0125, 0.0, 322.525], [0.0, 590.16775, 244.11084], [0.0, 0.0, 1.0]])


def test_round_trip_and_projection_matrix():
    info = make_camera_info(K_REAL275, 640, 480)
    K = camera_info_to_K(info)
    np.testing.assert_array_equal(K, K_REAL275)
    P = np.asarray(info.p).reshape(3, 4)
    np.testing.assert_array_equal(P[:, :3], K_REAL275)
    assert info.width == 640 and info.height == 480


@pytest.mark.parametrize(
    "k, words",
    [
        ([0.0] * 9, "focal lengths"),
        ([500, 0, 320, 0, 0, 240, 0, 0, 1], "focal lengths"),
        ([-500, 0, 320, 0, 500, 240, 0, 0, 1], "focal lengths"),
        ([500, 0, 320, 0, 500, 240, 0, 0, 2], "not an intrinsic matrix"),
        ([500, 0, 320, 3, 500, 240, 0, 0, 1], "not an intrinsic matrix"),
        ([np.nan, 0, 320, 0, 500, 240, 0, 0, 1], "non-finite"),
    ],
)
def test_invalid_K_raises(k, words):
    info = CameraInfo()
    info.k = [float(v) for v in k]
    with pytest.raises(AdapterError, match=words):
        camera_info_to_K(info)


def test_default_camera_info_is_uncalibrated():
    with pytest.raises(AdapterError, match="not calibrated"):
        camera_info_to_K(CameraInfo())


def test_size_check():
    info = make_camera_info(K_REAL275, 640, 480)
    check_camera_info_size(info, 640, 480)
    with pytest.raises(AdapterError, match="640x480 images but the depth image is 320x240"):
        check_camera_info_size(info, 320, 240)
    info.width = info.height = 0
    check_camera_info_size(info, 320, 240)


def test_make_camera_info_rejects_bad_K():
    with pytest.raises(AdapterError, match="shape"):
        make_camera_info(np.eye(2), 10, 10)
    with pytest.raises(AdapterError, match="focal"):
        make_camera_info(np.zeros((3, 3)), 10, 10)
