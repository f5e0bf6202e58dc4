"""Bottle and can axis refinement, against bodies of revolution whose pose is known by
construction."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # test/core: analytic_scene

from analytic_scene import rotation_about  # noqa: E402

from gpv_pose_core.refinement.axis import (  # noqa: E402
    AxisRefinement,
    RefinedAxis,
    centre_on_axis,
    fit_axis_line,
    normal_lines,
    refine_axis,
)

# object y up = camera -y, seen from above and ahead
R_TRUE = rotation_about([1, 0, 0], -0.6) @ np.diag([1.0, -1.0, -1.0]) @ rotation_about(
    [0, 1, 0], 0.3)
T_TRUE = np.array([0.04, -0.02, 0.7])


def _profile_points(radius_at, height: float, count: int, seed: int = 0,
                    top: bool = True) -> np.ndarray:
    """(N, 3) object-frame points on the camera-facing half of a body of revolution about y
    (radius ``radius_at(y)``, y in +-height/2) and, with ``top``, its flat top disc."""
    rng = np.random.default_rng(seed)
    n_side = count * 4 // 5 if top else count
    azimuth = rng.uniform(-np.pi, 0.0, n_side)  # the half toward the camera (object -z)
    y = rng.uniform(-height / 2, height / 2, n_side)
    r = radius_at(y)
    side = np.stack([r * np.cos(azimuth), y, r * np.sin(azimuth)], axis=1)
    if not top:
        return side
    n_top = count - n_side
    r_top = radius_at(np.full(n_top, height / 2)) * np.sqrt(rng.uniform(0, 1, n_top))
    phi = rng.uniform(0, 2 * np.pi, n_top)
    disc = np.stack([r_top * np.cos(phi), np.full(n_top, height / 2), r_top * np.sin(phi)],
                    axis=1)
    return np.concatenate([side, disc])


def _can(count: int = 1024, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points of a can (radius 3.3 cm, height 12 cm) and its box size."""
    local = _profile_points(lambda y: np.full_like(y, 0.033), 0.12, count, seed)
    return local @ R_TRUE.T + T_TRUE, np.array([0.066, 0.12, 0.066])


def _bottle(count: int = 1024, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A bottle: a 4 cm body, a shoulder narrowing to a 1.3 cm neck (height 24 cm)."""
    def radius(y: np.ndarray) -> np.ndarray:
        return np.interp(y, [-0.12, 0.03, 0.08, 0.12], [0.04, 0.04, 0.013, 0.013])
    local = _profile_points(radius, 0.24, count, seed, top=False)
    return local @ R_TRUE.T + T_TRUE, np.array([0.08, 0.24, 0.08])


def _up_error_deg(rotation: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(rotation[:, 1] @ R_TRUE[:, 1], -1.0, 1.0))))


@pytest.mark.parametrize("shape", [_can, _bottle])
@pytest.mark.parametrize(("axis", "error_deg"), [([1, 0, 0], 4.0), ([0, 0, 1], -8.0),
                                                 ([1, 0, 1], 12.0), ([1, 3, -1], 6.0)])
def test_a_tilted_axis_is_turned_back_onto_the_axis_of_revolution(shape, axis, error_deg) -> None:
    points, size = shape()
    predicted = R_TRUE @ rotation_about(axis, np.radians(error_deg))
    before = _up_error_deg(predicted)
    # the lines alone (no prior): the true axis, up to the cubes' discretisation
    exact = refine_axis(points, predicted, T_TRUE, size, AxisRefinement(prior_m=0.0))
    assert exact.applied and exact.lines >= 20
    assert exact.turn_deg == pytest.approx(before, abs=0.5)
    assert _up_error_deg(exact.rotation) < 0.4, (before, _up_error_deg(exact.rotation))
    # the default prior holds it back a little toward the prediction (on a small can the
    # lines' moments are small, so the prior weighs the most there)
    held = refine_axis(points, predicted, T_TRUE, size)
    assert held.applied and _up_error_deg(held.rotation) < 0.25 * before
    np.testing.assert_allclose(held.rotation.T @ held.rotation, np.eye(3), atol=1e-12)
    assert np.linalg.det(held.rotation) == pytest.approx(1.0)


def test_the_turn_is_about_the_axis_across_both_up_axes() -> None:
    points, size = _can()
    predicted = R_TRUE @ rotation_about([1, 0, 2], np.radians(7.0))
    out = refine_axis(points, predicted, T_TRUE, size)
    turn = predicted.T @ out.rotation  # in the predicted frame
    angle = np.degrees(np.arccos(np.clip((np.trace(turn) - 1) / 2, -1, 1)))
    assert angle == pytest.approx(out.turn_deg, abs=1e-9)  # no turn about y on top of it
    rotation_axis = np.array([turn[2, 1] - turn[1, 2], turn[0, 2] - turn[2, 0],
                              turn[1, 0] - turn[0, 1]])
    assert abs(rotation_axis[1]) < 1e-9 * np.linalg.norm(rotation_axis)


def test_the_true_axis_stays() -> None:
    points, size = _bottle()
    out = refine_axis(points, R_TRUE, T_TRUE, size)
    assert out.applied and out.turn_deg < 0.2
    assert _up_error_deg(out.rotation) < 0.2


def test_a_sphere_fixes_no_axis_and_the_prior_keeps_the_prediction() -> None:
    # every normal line of a sphere meets every axis through its centre
    local = _profile_points(lambda y: np.sqrt(np.maximum(0.05**2 - y**2, 0.0)), 0.1, 1024,
                            top=False)
    predicted = R_TRUE @ rotation_about([1, 0, 0], np.radians(9.0))
    out = refine_axis(local @ R_TRUE.T + T_TRUE, predicted, T_TRUE, np.full(3, 0.1))
    assert out.applied and out.turn_deg < 0.5


def test_noise_and_strays_still_give_the_axis() -> None:
    points, size = _can(count=2048, seed=3)
    rng = np.random.default_rng(4)
    noisy = points + rng.normal(0.0, 0.0015, points.shape)  # 1.5 mm depth-camera noise
    strays = T_TRUE + rng.uniform(-1, 1, (150, 3)) * size * 0.6 @ R_TRUE.T  # inside the box
    cloud = np.concatenate([noisy, strays])
    predicted = R_TRUE @ rotation_about([1, 0, 1], np.radians(8.0))
    out = refine_axis(cloud, predicted, T_TRUE, size)
    assert out.applied and _up_error_deg(out.rotation) < 0.4 * 8.0
    lines_alone = refine_axis(cloud, predicted, T_TRUE, size, AxisRefinement(prior_m=0.0))
    assert _up_error_deg(lines_alone.rotation) < 1.5


def _off_axis_m(point: np.ndarray) -> float:
    offset = point - T_TRUE
    along = R_TRUE[:, 1]
    return float(np.linalg.norm(offset - (offset @ along) * along))


@pytest.mark.parametrize("shape", [_can, _bottle])
def test_the_fit_says_where_the_axis_runs(shape) -> None:
    points, size = shape()
    # a prediction 1.5 cm beside the axis and tilted: the fitted axis still runs through the
    # true centre's line
    predicted = R_TRUE @ rotation_about([1, 0, 1], np.radians(6.0))
    out = refine_axis(points, predicted, T_TRUE + R_TRUE @ [0.015, 0.0, -0.005], size)
    assert out.applied and _off_axis_m(out.axis_point_m) < 0.002


def test_the_centre_is_put_on_the_axis_at_its_own_height() -> None:
    points, size = _can()
    out = refine_axis(points, R_TRUE, T_TRUE, size)
    beside = T_TRUE + R_TRUE @ np.array([0.01, 0.02, -0.008])  # 2 cm up, 1.3 cm across
    moved = centre_on_axis(beside, size, out)
    assert _off_axis_m(moved) < 0.001
    assert (moved - beside) @ out.rotation[:, 1] == pytest.approx(0.0, abs=1e-12)
    # off, not applied, or a move beyond max_centre_move x the diameter: unchanged
    np.testing.assert_array_equal(
        centre_on_axis(beside, size, out, AxisRefinement(move_centre=False)), beside)
    refused = RefinedAxis(rotation=R_TRUE, applied=False, turn_deg=20.0, lines=50,
                          axis_point_m=np.full(3, np.nan))
    np.testing.assert_array_equal(centre_on_axis(beside, size, refused), beside)
    far = T_TRUE + R_TRUE @ np.array([0.05, 0.0, 0.0])  # 5 cm across: > 0.5 x 6.6 cm
    np.testing.assert_array_equal(centre_on_axis(far, size, out), far)
    assert _off_axis_m(centre_on_axis(far, size, out, AxisRefinement(max_centre_move=1.0))) < 1e-3


def test_fit_axis_line_gives_the_nearest_point_of_the_axis() -> None:
    rng = np.random.default_rng(8)
    axis = np.array([0.1, 1.0, -0.2]) / np.linalg.norm([0.1, 1.0, -0.2])
    through = np.array([0.03, 0.05, -0.02])
    lines = []
    for _ in range(50):
        on_axis = through + rng.uniform(-0.1, 0.1) * axis
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        q = on_axis + rng.uniform(-0.05, 0.05) * n
        lines.append(np.concatenate([n, np.cross(q, n)]))
    direction, point = fit_axis_line(np.array(lines), np.array([0.0, 1.0, 0.0]), prior_m=0.0)
    np.testing.assert_allclose(direction, axis, atol=1e-9)
    nearest = through - (through @ axis) * axis  # the axis's point nearest the origin
    np.testing.assert_allclose(point, nearest, atol=1e-9)


def test_too_large_a_turn_changes_nothing() -> None:
    points, size = _can()
    predicted = R_TRUE @ rotation_about([1, 0, 0], np.radians(10.0))
    out = refine_axis(points, predicted, T_TRUE, size, AxisRefinement(max_turn_deg=5.0))
    assert not out.applied and out.turn_deg > 5.0 and out.lines > 0
    np.testing.assert_array_equal(out.rotation, predicted)
    assert np.all(np.isnan(out.axis_point_m))


def test_the_points_outside_the_grown_box_are_not_used() -> None:
    points, size = _can()
    # a table plane below the can, well outside its box: the same result as without it
    rng = np.random.default_rng(5)
    table = np.stack([rng.uniform(-0.2, 0.2, 600), np.full(600, -0.09),
                      rng.uniform(-0.2, 0.2, 600)], axis=1) @ R_TRUE.T + T_TRUE
    predicted = R_TRUE @ rotation_about([0, 0, 1], np.radians(6.0))
    alone = refine_axis(points, predicted, T_TRUE, size)
    with_table = refine_axis(np.concatenate([points, table]), predicted, T_TRUE, size)
    np.testing.assert_allclose(with_table.rotation, alone.rotation, atol=1e-12)


def test_the_result_follows_a_rigid_motion_of_the_scene() -> None:
    points, size = _bottle(seed=2)
    predicted = R_TRUE @ rotation_about([1, 0, 1], np.radians(5.0))
    out = refine_axis(points, predicted, T_TRUE, size)
    motion = rotation_about([0.2, 1.0, -0.4], 1.1)
    shift = np.array([0.3, -0.1, 0.4])
    moved = refine_axis(points @ motion.T + shift, motion @ predicted, motion @ T_TRUE + shift,
                        size)
    np.testing.assert_allclose(moved.rotation, motion @ out.rotation, atol=1e-9)
    np.testing.assert_allclose(moved.axis_point_m, motion @ out.axis_point_m + shift, atol=1e-9)
    assert moved.turn_deg == pytest.approx(out.turn_deg, abs=1e-9)


def test_inputs_are_not_modified() -> None:
    points, size = _can()
    predicted = R_TRUE @ rotation_about([1, 0, 0], np.radians(5.0))
    copies = [a.copy() for a in (points, predicted, T_TRUE, size)]
    refine_axis(points, predicted, T_TRUE, size)
    for a, b in zip((points, predicted, T_TRUE, size), copies, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("count", [0, 4, 30])
def test_too_few_points_change_nothing(count: int) -> None:
    points, size = _can()
    out = refine_axis(points[:count], R_TRUE, T_TRUE, size)
    assert not out.applied and out.turn_deg == 0.0
    np.testing.assert_array_equal(out.rotation, R_TRUE)


def test_normal_lines_are_the_cubes_least_spread_directions_through_their_means() -> None:
    # an independent computation: per cube of the first grid, the SVD of its centred points
    rng = np.random.default_rng(6)
    normal = np.array([0.2, 0.9, -0.3]) / np.linalg.norm([0.2, 0.9, -0.3])
    u = np.cross(normal, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    plane = (rng.uniform(-0.05, 0.05, (800, 1)) * u + rng.uniform(-0.05, 0.05, (800, 1)) * v
             + 0.01 * normal)
    lines = normal_lines(plane, 0.02, 6)
    assert lines.shape[1] == 6 and len(lines) > 10
    np.testing.assert_allclose(np.abs(lines[:, :3] @ normal), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(lines[:, :3], axis=1), 1.0, atol=1e-12)
    # per grid (cubes of 2 cm, the second shifted by half a cube), in the cubes' order
    expected = []
    for offset in (0.0, 0.5):
        cells = np.floor(plane / 0.02 + offset).astype(int)
        _, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
        for k in np.flatnonzero(counts >= 6):
            members = plane[inverse.reshape(-1) == k]
            mean = members.mean(axis=0)
            n = np.linalg.svd(members - mean)[2][-1]
            expected.append(np.concatenate([n, np.cross(mean, n)]))
    expected = np.array(expected)
    assert lines.shape == expected.shape
    signs = np.sign(np.sum(lines[:, :3] * expected[:, :3], axis=1))
    np.testing.assert_allclose(lines, expected * signs[:, None], atol=1e-9)
    # far from the origin (the cubes' integer coordinates are shifted to start at 0): the same
    shift = np.array([3.01, -2.0, 7.5])
    moved = normal_lines(plane + shift, 0.02, 6)
    assert len(moved) > 10 and np.all(np.abs(np.abs(moved[:, :3] @ normal) - 1.0) < 1e-9)


def test_fit_axis_finds_the_axis_that_exact_lines_meet() -> None:
    rng = np.random.default_rng(7)
    axis = np.array([0.3, 0.9, 0.1]) / np.linalg.norm([0.3, 0.9, 0.1])
    centre = np.array([0.02, -0.01, 0.03])
    lines = []
    for _ in range(60):  # lines through a point of the axis, in random directions
        on_axis = centre + rng.uniform(-0.1, 0.1) * axis
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        q = on_axis + rng.uniform(-0.05, 0.05) * n
        lines.append(np.concatenate([n, np.cross(q, n)]))
    prior = np.array([0.0, 1.0, 0.0])
    got = fit_axis_line(np.array(lines), prior, prior_m=0.0)[0]
    np.testing.assert_allclose(got, axis, atol=1e-9)
    assert fit_axis_line(np.array(lines), -prior, prior_m=0.0)[0] @ prior < 0  # signed as it
    # a strong prior holds the prediction
    held = fit_axis_line(np.array(lines), prior, prior_m=10.0)[0]
    assert np.degrees(np.arccos(held @ prior)) < 0.1


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"box_margin": 0.9}, "box_margin"),
    ({"voxel_m": 0.0}, "voxel_m"),
    ({"prior_m": -1.0}, "prior_m"),
    ({"robust_scale_m": float("nan")}, "robust_scale_m"),
    ({"max_turn_deg": 200.0}, "max_turn_deg"),
    ({"max_centre_move": -0.1}, "max_centre_move"),
    ({"min_voxel_points": 2}, "min_voxel_points"),
    ({"iterations": 0}, "iterations"),
    ({"cloud_points": 1.5}, "cloud_points"),
])
def test_bad_settings_are_named(kwargs: dict[str, float], match: str) -> None:
    with pytest.raises(ValueError, match=f"AxisRefinement.{match}"):
        AxisRefinement(**kwargs)


def test_bad_inputs_are_refused() -> None:
    points, size = _can()
    with pytest.raises(ValueError, match="points_cam_m"):
        refine_axis(points[:, :2], R_TRUE, T_TRUE, size)
    with pytest.raises(ValueError):
        refine_axis(points, R_TRUE, T_TRUE, -size)
