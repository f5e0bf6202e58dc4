"""The overlay image: colour-mapped depth with projected boxes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from std_msgs.msg import Header

from msg_adapters import AdapterError, image_to_numpy, overlay_image_msg, render_overlay
from msg_adapters.overlay import colorize_depth, project_points

K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])


@dataclass
class _Obj:
    category: str
    instance_label: int
    rotation: np.ndarray
    translation: np.ndarray
    size: np.ndarray


def test_project_points_matches_pinhole_formula():
    pts = np.array([[0.1, -0.2, 1.0], [0.0, 0.0, 2.0], [0.3, 0.1, -1.0]])
    uv, ok = project_points(pts, K)
    np.testing.assert_allclose(uv[0], [320 + 500 * 0.1, 240 - 500 * 0.2])
    np.testing.assert_allclose(uv[1], [320, 240])
    assert ok.tolist() == [True, True, False]


def test_colorize_depth_marks_invalid_black():
    depth = np.full((20, 30), 1000, np.uint16)
    depth[:5] = 0
    color = colorize_depth(depth)
    assert color.shape == (20, 30, 3) and color.dtype == np.uint8
    assert np.all(color[:5] == 0) and np.any(color[5:] != 0)
    depth_m = depth.astype(np.float32) / 1000
    depth_m[5, 5] = np.nan
    color_m = colorize_depth(depth_m, depth_scale=1.0)
    assert np.all(color_m[5, 5] == 0)
    with pytest.raises(AdapterError, match="2-D"):
        colorize_depth(np.zeros((2, 2, 2)))


def test_box_is_drawn_where_it_projects():
    depth = np.full((480, 640), 1500, np.uint16)
    obj = _Obj("mug", 6001, np.eye(3), np.array([0.0, 0.0, 1.0]), np.array([0.2, 0.2, 0.2]))
    base = colorize_depth(depth)
    img = render_overlay(depth, [obj], K)
    changed = np.any(img != base, axis=2)
    # the near face corners project to 320 +- 500*0.1/0.9 = 320 +- 55.6 px; the far face to
    # 320 +- 500*0.1/1.1 = 320 +- 45.5 px (same in v around 240)
    ys, xs = np.nonzero(changed)
    assert abs(xs.min() - (320 - 55.6)) <= 3 and abs(xs.max() - (320 + 55.6)) <= 3
    assert ys.max() <= 240 + 55.6 + 3
    # pixels far from the box and label are untouched
    assert not changed[400:, :].any() and not changed[:, :200].any()
    # an object behind the camera draws nothing
    behind = _Obj("mug", 6002, np.eye(3), np.array([0.0, 0.0, -1.0]), np.array([0.2, 0.2, 0.2]))
    assert np.array_equal(render_overlay(depth, [behind], K), base)


def test_overlay_message_carries_header():
    depth = np.full((48, 64), 800, np.uint16)
    header = Header(frame_id="cam")
    header.stamp.sec = 7
    msg = overlay_image_msg(depth, [], K, header)
    assert msg.encoding == "bgr8" and msg.header == header
    np.testing.assert_array_equal(image_to_numpy(msg), colorize_depth(depth))
