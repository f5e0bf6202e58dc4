"""Box refinement from an object's points, against boxes whose truth is known by construction."""

from __future__ import annotations

import numpy as np
import pytest

from gpv_pose_core.refinement.box import BoxRefinement, _low_high_quantiles, refine_box


def _rotation(axis: list[float], angle: float) -> np.ndarray:
    axis_v = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    skew = np.array(
        [[0, -axis_v[2], axis_v[1]], [axis_v[2], 0, -axis_v[0]], [-axis_v[1], axis_v[0], 0]]
    )
    return np.eye(3) + np.sin(angle) * skew + (1 - np.cos(angle)) * skew @ skew


R_TRUE = _rotation([0.3, 1.0, -0.2], 0.7)
T_TRUE = np.array([0.05, -0.03, 0.75])
S_TRUE = np.array([0.12, 0.09, 0.15])


def _box_surface(size: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """(count, 3) points on the three faces x = +sx/2, y = -sy/2, z = -sz/2, which include
    every extreme coordinate, so their per-axis min / max are exactly -size/2 and size/2."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(-0.5, 0.5, size=(count, 3)) * size
    face = np.arange(count) % 3
    points[face == 0, 0] = size[0] / 2
    points[face == 1, 1] = -size[1] / 2
    points[face == 2, 2] = -size[2] / 2
    # the eight corners, so the extremes are present whatever the draw
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * size / 2
    return np.concatenate([points, corners])


def _to_camera(local: np.ndarray) -> np.ndarray:
    return local @ R_TRUE.T + T_TRUE


EXACT = BoxRefinement(quantile=0.0)


def test_moves_size_and_centre_half_way_to_the_points() -> None:
    points = _to_camera(_box_surface(S_TRUE, 600))
    offset_local = np.array([0.004, -0.003, 0.006])  # predicted centre, object frame
    size_pred = S_TRUE * np.array([1.1, 0.9, 1.05])
    t_pred = T_TRUE + R_TRUE @ offset_local
    out = refine_box(points, R_TRUE, t_pred, size_pred, False, EXACT)
    assert out.applied and out.outlier_fraction == 0.0
    # Independent expectation: the points span exactly the true box, seen from the predicted
    # centre its mid-point is -offset_local; weight 0.5 moves half way, nothing is clipped.
    np.testing.assert_allclose(out.size_m, 0.5 * size_pred + 0.5 * S_TRUE, atol=1e-12)
    np.testing.assert_allclose(out.translation_m, T_TRUE + R_TRUE @ (0.5 * offset_local),
                               atol=1e-12)
    full = refine_box(points, R_TRUE, t_pred, size_pred, False, BoxRefinement(quantile=0.0,
                                                                              weight=1.0))
    np.testing.assert_allclose(full.size_m, S_TRUE, atol=1e-12)
    np.testing.assert_allclose(full.translation_m, T_TRUE, atol=1e-12)


def test_inputs_are_not_modified_and_weight_zero_is_the_identity() -> None:
    points = _to_camera(_box_surface(S_TRUE, 300))
    t_pred, s_pred = T_TRUE + 0.002, S_TRUE * 1.05
    copies = points.copy(), t_pred.copy(), s_pred.copy()
    out = refine_box(points, R_TRUE, t_pred, s_pred, False, BoxRefinement(weight=0.0))
    np.testing.assert_allclose(out.translation_m, t_pred, atol=1e-15)
    np.testing.assert_allclose(out.size_m, s_pred, atol=1e-15)
    for before, after in zip(copies, (points, t_pred, s_pred), strict=True):
        np.testing.assert_array_equal(before, after)


def test_changes_are_clipped_to_max_change() -> None:
    # The points span 60 % of the box per axis: the observed extent, 0.6 x the predicted one,
    # is clipped to 0.8 x; along x their mid-point, 15 % of the size away, is clipped to 10 %.
    local = _box_surface(0.6 * S_TRUE, 400) + np.array([0.15, 0.0, 0.0]) * S_TRUE
    points = _to_camera(local)
    out = refine_box(points, R_TRUE, T_TRUE, S_TRUE, False, EXACT)
    assert out.applied
    np.testing.assert_allclose(out.size_m, 0.5 * S_TRUE + 0.5 * 0.8 * S_TRUE, atol=1e-12)
    moved_local = R_TRUE.T @ (out.translation_m - T_TRUE)
    np.testing.assert_allclose(moved_local[0], 0.5 * 0.1 * S_TRUE[0], atol=1e-12)


def test_points_outside_the_grown_box_are_left_out() -> None:
    local = _box_surface(S_TRUE, 500)
    # 2 % of the cloud is table under a leaking mask, 40 % of the size beyond the box along y
    table = np.random.default_rng(3).uniform(-0.5, 0.5, size=(10, 3)) * S_TRUE
    table[:, 1] = 0.9 * S_TRUE[1]
    points = _to_camera(np.concatenate([local, table]))
    t_pred, s_pred = T_TRUE + 0.003, S_TRUE * 0.95
    out = refine_box(points, R_TRUE, t_pred, s_pred, False)
    clean = refine_box(_to_camera(local), R_TRUE, t_pred, s_pred, False)
    assert out.applied and out.outlier_fraction == pytest.approx(10 / len(points))
    np.testing.assert_array_equal(out.translation_m, clean.translation_m)
    np.testing.assert_array_equal(out.size_m, clean.size_m)


def test_too_many_outliers_or_too_few_points_keep_the_box() -> None:
    local = _box_surface(S_TRUE, 300)
    far = np.random.default_rng(4).uniform(-0.5, 0.5, size=(150, 3)) * S_TRUE
    far[:, 0] += 1.5 * S_TRUE[0]  # a neighbour beside the object: a third of the cloud
    points = _to_camera(np.concatenate([local, far]))
    t_pred, s_pred = T_TRUE + 0.003, S_TRUE * 0.95
    out = refine_box(points, R_TRUE, t_pred, s_pred, False)
    assert not out.applied and out.outlier_fraction == pytest.approx(150 / len(points))
    np.testing.assert_array_equal(out.translation_m, t_pred)
    np.testing.assert_array_equal(out.size_m, s_pred)
    # allowing 40 % opens it again
    assert refine_box(points, R_TRUE, t_pred, s_pred, False,
                      BoxRefinement(max_outlier_fraction=0.4)).applied
    few = refine_box(_to_camera(local[:15]), R_TRUE, t_pred, s_pred, False)
    assert not few.applied and few.outlier_fraction == 0.0
    np.testing.assert_array_equal(few.size_m, s_pred)


def test_a_wrong_rotation_keeps_the_box() -> None:
    points = _to_camera(_box_surface(np.array([0.3, 0.05, 0.05]), 500))  # a long bar
    turned = R_TRUE @ _rotation([0, 1, 0], np.pi / 2)  # its long axis predicted along z
    out = refine_box(points, turned, T_TRUE, np.array([0.3, 0.05, 0.05]), False)
    assert not out.applied and out.outlier_fraction > 0.3


def test_symmetric_bodies_take_one_extent_across() -> None:
    # A cylinder about y seen from one side: the x extent is its diameter, the z extent only
    # the near half (radius). Symmetric: both x and z become the diameter.
    rng = np.random.default_rng(5)
    radius, height = 0.04, 0.12
    angle = rng.uniform(np.pi, 2 * np.pi, 800)  # the half facing -z
    local = np.stack([radius * np.cos(angle), rng.uniform(-height / 2, height / 2, 800),
                      radius * np.sin(angle)], axis=1)
    local = np.concatenate([local, [[radius, 0, 0], [-radius, 0, 0]]])
    size_pred = np.array([0.09, 0.12, 0.09])
    points = _to_camera(local)
    sym = refine_box(points, R_TRUE, T_TRUE, size_pred, True, EXACT)
    np.testing.assert_allclose(sym.size_m[[0, 2]], 0.5 * 0.09 + 0.5 * 2 * radius, atol=1e-9)
    plain = refine_box(points, R_TRUE, T_TRUE, size_pred, False, EXACT)
    assert plain.size_m[2] < sym.size_m[2]  # a box takes the half-disc's depth (clipped)


def test_the_result_follows_a_rigid_motion_of_the_scene() -> None:
    points = _to_camera(_box_surface(S_TRUE, 400, seed=2))
    t_pred, s_pred = T_TRUE + np.array([0.004, 0.002, -0.005]), S_TRUE * np.array([1.1, 1, 0.9])
    motion_r, motion_t = _rotation([1, -2, 0.5], 1.1), np.array([0.2, -0.1, 0.3])
    a = refine_box(points, R_TRUE, t_pred, s_pred, False)
    b = refine_box(points @ motion_r.T + motion_t, motion_r @ R_TRUE, motion_r @ t_pred + motion_t,
                   s_pred, False)
    np.testing.assert_allclose(b.translation_m, motion_r @ a.translation_m + motion_t, atol=1e-12)
    np.testing.assert_allclose(b.size_m, a.size_m, atol=1e-12)


@pytest.mark.parametrize("count", [1, 2, 5, 256, 1028])
@pytest.mark.parametrize("q", [0.0, 0.005, 0.05, 0.49])
def test_quantiles_equal_numpy(count: int, q: float) -> None:
    values = np.random.default_rng(count).normal(size=(count, 3))
    low, high = _low_high_quantiles(np.ascontiguousarray(values.T), q)
    np.testing.assert_allclose(low, np.quantile(values, q, axis=0), atol=1e-12)
    np.testing.assert_allclose(high, np.quantile(values, 1 - q, axis=0), atol=1e-12)


@pytest.mark.parametrize(
    ("points", "size", "match"),
    [
        (np.zeros((0, 3)), S_TRUE, "points_cam_m"),
        (np.zeros((5, 2)), S_TRUE, "points_cam_m"),
        (np.full((5, 3), np.nan), S_TRUE, "finite"),
        (np.zeros((5, 3)), np.array([0.1, 0.0, 0.1]), "positive"),
        (np.zeros((5, 3)), np.array([0.1, 0.1]), r"size_m \(3,\)"),
    ],
)
def test_bad_inputs_are_named(points: np.ndarray, size: np.ndarray, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        refine_box(points, np.eye(3), T_TRUE, size, False)


@pytest.mark.parametrize(
    "kwargs",
    [dict(weight=1.5), dict(quantile=0.5), dict(quantile=-0.1), dict(outlier_margin=-1.0),
     dict(max_change=float("nan")), dict(max_outlier_fraction=2.0), dict(min_points=0),
     dict(min_points=16.5), dict(cloud_points=0), dict(cloud_points=1024.0),
     dict(cloud_points=True)],
)
def test_bad_settings_are_named(kwargs: dict[str, float]) -> None:
    name = next(iter(kwargs))
    with pytest.raises(ValueError, match=name):
        BoxRefinement(**kwargs)


def test_any_cloud_moves_the_box_at_most_weight_times_max_change() -> None:
    # Random clouds, rotations and boxes: sizes stay within 1 +- weight * max_change of the
    # prediction, the centre within weight * max_change / 2 of it per box axis, all finite.
    rng = np.random.default_rng(11)
    settings = BoxRefinement()
    bound = settings.weight * settings.max_change
    for trial in range(200):
        rot = _rotation(rng.normal(size=3), rng.uniform(0, np.pi))
        size = rng.uniform(0.02, 0.4, size=3)
        centre = rng.uniform(-0.3, 0.3, size=3) + [0, 0, 0.8]
        count = int(rng.integers(1, 400))
        scale = rng.choice([0.3, 0.6, 1.0, 2.0])
        local = rng.uniform(-0.5, 0.5, size=(count, 3)) * size * scale
        out = refine_box(local @ rot.T + centre, rot, centre, size, bool(trial % 2))
        assert np.isfinite(out.size_m).all() and np.isfinite(out.translation_m).all()
        assert np.all(out.size_m >= (1 - bound) * size - 1e-12)
        assert np.all(out.size_m <= (1 + bound) * size + 1e-12)
        moved = rot.T @ (out.translation_m - centre)
        assert np.all(np.abs(moved) <= 0.5 * bound * size + 1e-12)
        assert 0.0 <= out.outlier_fraction <= 1.0
