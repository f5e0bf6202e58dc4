"""Back-projection and point sampling (gpv_pose_core.sampling) against hand computations."""

from __future__ import annotations

import numpy as np
import pytest

from gpv_pose_core.sampling import (
    SamplingError,
    backproject,
    depth_to_metres,
    label_pixel_groups,
    remove_depth_outliers,
    sample_object_points,
    sample_point_sets_from_pixels,
    validate_intrinsics,
)

K_SMALL = np.array([[2.0, 0.0, 1.0], [0.0, 4.0, 1.5], [0.0, 0.0, 1.0]])


def test_depth_to_metres_units() -> None:
    depth_mm = np.array([[0, 1000], [1500, 65535]], dtype=np.uint16)
    got = depth_to_metres(depth_mm)
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, [[0.0, 1.0], [1.5, 65.535]], rtol=1e-6)
    np.testing.assert_allclose(depth_to_metres(depth_mm, depth_scale=0.0001)[0, 1], 0.1)
    metres = np.array([[0.5, np.nan]], dtype=np.float64)
    out = depth_to_metres(metres, depth_scale=123.0)  # float input is metres: scale ignored
    assert out.dtype == np.float32 and out[0, 0] == np.float32(0.5) and np.isnan(out[0, 1])
    with pytest.raises(SamplingError, match="2-D"):
        depth_to_metres(np.zeros((2, 2, 3), dtype=np.uint16))
    with pytest.raises(SamplingError, match="bool"):
        depth_to_metres(np.zeros((2, 2), dtype=bool))
    with pytest.raises(SamplingError, match="depth_scale"):
        depth_to_metres(depth_mm, depth_scale=0.0)


def test_backproject_hand_computed_points() -> None:
    depth = np.zeros((3, 4), dtype=np.float32)
    depth[2, 3] = 2.0  # v=2, u=3
    depth[0, 0] = 1.0  # v=0, u=0
    depth[1, 2] = 4.0  # masked out below
    mask = np.zeros((3, 4), dtype=bool)
    mask[2, 3] = mask[0, 0] = True
    mask[0, 1] = True  # zero depth: dropped
    points = backproject(depth, mask, K_SMALL)
    # x = (u - cx) z / fx, y = (v - cy) z / fy; row-major pixel order.
    want = np.array(
        [
            [(0 - 1) * 1.0 / 2, (0 - 1.5) * 1.0 / 4, 1.0],
            [(3 - 1) * 2.0 / 2, (2 - 1.5) * 2.0 / 4, 2.0],
        ]
    )
    np.testing.assert_allclose(points, want, rtol=1e-6)
    assert points.dtype == np.float32


def test_backproject_with_skew() -> None:
    K = np.array([[100.0, 5.0, 10.0], [0.0, 50.0, 20.0], [0.0, 0.0, 1.0]])
    depth = np.zeros((40, 40), dtype=np.float32)
    depth[30, 25] = 1.5
    p = backproject(depth, depth > 0, K)[0]
    # The point must project back onto (u=25, v=30) through K.
    uvw = K @ p.astype(np.float64)
    np.testing.assert_allclose(uvw[:2] / uvw[2], [25.0, 30.0], atol=1e-4)


def test_invalid_depth_is_dropped() -> None:
    depth = np.full((2, 6), 1.0, dtype=np.float32)
    depth[0, :] = [0.0, np.nan, np.inf, -1.0, 0.01, 20.0]
    points = backproject(depth, np.ones((2, 6), bool), K_SMALL, min_depth_m=0.05, max_depth_m=10)
    assert points.shape == (6, 3)
    np.testing.assert_allclose(points[:, 2], 1.0)


def test_bad_intrinsics() -> None:
    assert validate_intrinsics(K_SMALL.ravel()).shape == (3, 3)
    for bad, match in [
        (np.zeros((3, 3)), "focal"),
        (np.eye(4), "3x3"),
        (np.full((3, 3), np.nan), "non-finite"),
        (np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 2]]), "upper triangular"),
    ]:
        with pytest.raises(SamplingError, match=match):
            validate_intrinsics(bad)


def _plane_scene(height: int = 120, width: int = 160) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    K = np.array([[150.0, 0.0, width / 2], [0.0, 150.0, height / 2], [0.0, 0.0, 1.0]])
    v, u = np.mgrid[0:height, 0:width]
    depth = (1.0 + 0.001 * (u - width / 2)).astype(np.float32)  # a slightly slanted plane
    mask = (abs(u - width / 2) < 30) & (abs(v - height / 2) < 20)
    return depth, mask, K


def test_exactly_num_points_without_replacement_when_enough() -> None:
    depth, mask, K = _plane_scene()
    assert mask.sum() > 2000
    points = sample_object_points(depth, mask, K, rng=np.random.default_rng(0))
    assert points.shape == (1028, 3) and points.dtype == np.float32
    assert np.unique(points, axis=0).shape[0] == 1028  # distinct pixels, no repeats
    all_points = backproject(depth, mask, K)
    # Every sampled point is one of the mask's back-projected points.
    assert np.all(np.isin(points[:, 0], all_points[:, 0]))
    again = sample_object_points(depth, mask, K, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(points, again)


def test_with_replacement_only_when_fewer_and_every_point_kept() -> None:
    depth, _, K = _plane_scene()
    mask = np.zeros(depth.shape, dtype=bool)
    mask[50:60, 70:80] = True  # 100 pixels
    points = sample_object_points(depth, mask, K, num_points=1028, rng=np.random.default_rng(1))
    assert points.shape == (1028, 3)
    distinct = np.unique(points, axis=0)
    np.testing.assert_allclose(
        np.sort(distinct, axis=0), np.sort(backproject(depth, mask, K), axis=0)
    )


def test_too_few_valid_points_raise_with_the_reason() -> None:
    depth, _, K = _plane_scene()
    mask = np.zeros(depth.shape, dtype=bool)
    mask[10, 10:40] = True  # 30 pixels
    with pytest.raises(SamplingError, match=r"only 30 of the mask's 30 pixels.*at least 50"):
        sample_object_points(depth, mask, K)
    with pytest.raises(SamplingError, match="empty"):
        sample_object_points(depth, np.zeros_like(mask), K)
    zero = np.zeros_like(depth)
    with pytest.raises(SamplingError, match="only 0 of"):
        sample_object_points(zero, np.ones_like(mask), K)
    nan = np.full_like(depth, np.nan)
    with pytest.raises(SamplingError, match="valid depth"):
        sample_object_points(nan, np.ones_like(mask), K)
    with pytest.raises(SamplingError, match="same shape|one shape"):
        sample_object_points(depth, mask[:10], K)
    assert sample_object_points(depth, mask, K, min_points=30).shape == (1028, 3)


def test_gross_outliers_are_removed() -> None:
    depth, mask, K = _plane_scene()
    rng = np.random.default_rng(2)
    idx = np.flatnonzero(mask)
    background = rng.choice(idx, size=idx.size // 5, replace=False)  # 20 % see the wall
    depth_bad = depth.copy().reshape(-1)
    depth_bad[background] = 1.8
    depth_bad = depth_bad.reshape(depth.shape)
    points = sample_object_points(depth_bad, mask, K, rng=rng)
    assert points[:, 2].max() < 1.1
    kept = remove_depth_outliers(backproject(depth_bad, mask, K))
    assert kept.sum() == idx.size - background.size
    # Disabled: the wall stays in.
    points_all = sample_object_points(depth_bad, mask, K, rng=rng, outlier_mad_factor=None)
    assert points_all[:, 2].max() > 1.7


def test_outlier_rule_keeps_deep_objects_whole() -> None:
    # A depth spread of +-0.25 m (a big laptop seen obliquely) loses nothing.
    z = np.linspace(0.75, 1.25, 5000, dtype=np.float32)
    points = np.stack([np.zeros_like(z), np.zeros_like(z), z], axis=1)
    assert remove_depth_outliers(points).all()


def test_label_pixel_groups_matches_per_label_masks() -> None:
    rng = np.random.default_rng(3)
    labels = rng.choice([0, 0, 0, 1001, 3002, 6001, 6010, 5001], size=(48, 64)).astype(np.int32)
    groups = label_pixel_groups(labels)
    present = sorted(set(np.unique(labels).tolist()) - {0})
    assert list(groups) == present
    for label, idx in groups.items():
        np.testing.assert_array_equal(idx, np.flatnonzero(labels == label))
    assert label_pixel_groups(np.zeros((4, 4), np.int32)) == {}


def test_analytic_scene_renders_known_depths() -> None:
    """The test helper itself: front faces of an axis-aligned box and a cylinder."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from analytic_scene import AnalyticObject, camera_matrix, render_scene

    K = camera_matrix(200.0, 200.0, 80.0, 60.0)
    box = AnalyticObject("box", 3001, np.eye(3), np.array([-0.1, 0.0, 1.0]), np.array([0.1] * 3))
    can = AnalyticObject(
        "cylinder", 4001, np.eye(3), np.array([0.1, 0.0, 1.2]), np.array([0.08, 0.2, 0.08])
    )
    scene = render_scene([box, can], K, 120, 160, background_depth_m=3.0)
    u_box = int(round(80 + 200 * -0.1 / 0.95))
    assert scene.labels[60, u_box] == 3001
    assert scene.depth_m[60, u_box] == pytest.approx(0.95, abs=1e-6)
    u_can = int(round(80 + 200 * 0.1 / 1.16))
    assert scene.labels[60, u_can] == 4001
    # The ray (a z, 0, z), a = (u - cx) / fx, meets (x - 0.1)^2 + (z - 1.2)^2 = 0.04^2 first at
    # the smaller root of (a^2 + 1) z^2 - 2 (0.1 a + 1.2) z + (0.1^2 + 1.2^2 - 0.04^2) = 0.
    a = (u_can - 80) / 200.0
    z = min(np.roots([a * a + 1, -2 * (0.1 * a + 1.2), 0.1**2 + 1.2**2 - 0.04**2]).real)
    assert scene.depth_m[60, u_can] == pytest.approx(z, abs=1e-6)
    assert scene.labels[0, 0] == 0 and scene.depth_m[0, 0] == pytest.approx(3.0)
    assert scene.depth_mm[60, u_box] == 950
    # Box pixel count matches the front face's projected area (0.1 m square at 0.95 m).
    side_px = 200 * 0.1 / 0.95
    assert abs(int((scene.labels == 3001).sum()) - side_px**2) < 4 * side_px


def test_category_outlier_bands() -> None:
    from gpv_pose_core.categories import UnknownCategoryError
    from gpv_pose_core.sampling import DEFAULT_OUTLIER_MIN_BAND_M, category_outlier_band_m

    mean_mm = {
        1: (87, 220, 89),
        2: (165, 80, 165),
        3: (88, 128, 156),
        4: (68, 146, 72),
        5: (346, 200, 335),
        6: (146, 83, 114),
    }  # REFERENCE §1
    for category_id, size_mm in mean_mm.items():
        want = max(0.15, 1.25 * np.sqrt(sum(v * v for v in size_mm)) / 1000)
        assert category_outlier_band_m(category_id) == pytest.approx(want, abs=1e-6)
        assert category_outlier_band_m(category_id) <= DEFAULT_OUTLIER_MIN_BAND_M
    assert category_outlier_band_m(4, floor_m=0.5) == 0.5
    with pytest.raises(UnknownCategoryError):
        category_outlier_band_m(7)


def test_point_sets_are_independent_draws_and_the_first_is_sample_object_points() -> None:
    depth, mask, K = _plane_scene()
    flat, index, width = depth.reshape(-1), np.flatnonzero(mask), depth.shape[1]
    sets, count = sample_point_sets_from_pixels(
        flat, index, width, K, num_points=256, sets=3, rng=np.random.default_rng(5))
    single = sample_object_points(depth, mask, K, num_points=256, rng=np.random.default_rng(5))
    assert sets.shape == (3, 256, 3) and sets.dtype == np.float32
    assert count == mask.sum()
    np.testing.assert_array_equal(sets[0], single)
    all_points = backproject(depth, mask, K)
    for draw in sets:
        assert np.unique(draw, axis=0).shape[0] == 256  # each draw without replacement
        assert np.all(np.isin(draw[:, 0], all_points[:, 0]))
    # later draws are new draws, not copies of the first
    assert not np.array_equal(sets[0], sets[1]) and not np.array_equal(sets[1], sets[2])


def test_point_sets_of_a_small_mask_each_keep_every_point() -> None:
    depth, _, K = _plane_scene()
    mask = np.zeros(depth.shape, dtype=bool)
    mask[50:60, 70:80] = True  # 100 pixels, fewer than the 256 drawn
    sets, count = sample_point_sets_from_pixels(
        depth.reshape(-1), np.flatnonzero(mask), depth.shape[1], K, num_points=256, sets=2,
        rng=np.random.default_rng(2))
    assert count == 100
    every = np.sort(backproject(depth, mask, K), axis=0)
    for draw in sets:
        np.testing.assert_allclose(np.sort(np.unique(draw, axis=0), axis=0), every)


def test_point_sets_need_at_least_one_set() -> None:
    depth, mask, K = _plane_scene()
    with pytest.raises(SamplingError, match="sets must be >= 1"):
        sample_point_sets_from_pixels(
            depth.reshape(-1), np.flatnonzero(mask), depth.shape[1], K, sets=0)
