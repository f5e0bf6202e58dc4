"""Laptop refinement, against a base and a lid whose pose is known by construction."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # test/core: analytic_scene

from analytic_scene import rotation_about_deg, rotation_angle_deg  # noqa: E402

from gpv_pose_core.refinement.laptop import LaptopRefinement, refine_laptop  # noqa: E402

WIDTH, DEPTH, LID, LID_ANGLE_DEG = 0.32, 0.22, 0.21, 115.0
R_TRUE = rotation_about_deg([0.3, 1.0, -0.4], 35.0)
T_TRUE = np.array([0.08, -0.03, 0.9])


def _laptop(count: int = 1024, noise_m: float = 0.0, lid: bool = True,
            seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """((count, 3) object-frame points of a keyboard and a lid, (3,) box size), the frame of
    the synthetic laptops: x along the hinge, y up, the hinge at -z, the lid rising backwards
    at LID_ANGLE_DEG from the base; the points centred on their box."""
    rng = np.random.default_rng(seed)
    on_lid = (np.arange(count) % 5 < 2) if lid else np.zeros(count, dtype=bool)
    x = rng.uniform(-WIDTH / 2, WIDTH / 2, count)
    along = rng.uniform(0.0, 1.0, count)
    angle = np.radians(LID_ANGLE_DEG)
    base = np.stack([x, np.zeros(count), -DEPTH / 2 + along * DEPTH], axis=1)
    up = np.stack([x, along * LID * np.sin(angle), -DEPTH / 2 + along * LID * np.cos(angle)],
                  axis=1)
    points = np.where(on_lid[:, None], up, base)
    low, high = points.min(axis=0), points.max(axis=0)
    points = points - (low + high) / 2
    if noise_m:
        points = points + rng.normal(0.0, noise_m, size=points.shape)
    return points, np.maximum(high - low, 0.01)


def _camera(local: np.ndarray) -> np.ndarray:
    return local @ R_TRUE.T + T_TRUE


@pytest.mark.parametrize(("axis", "error_deg"), [([1, 0, 0], 6.0), ([0, 1, 0], -9.0),
                                                 ([0.5, -0.4, 1], 12.0), ([0.2, 1, 0.3], 20.0)])
def test_a_rotation_a_few_degrees_off_is_turned_onto_base_and_lid(axis: list[float],
                                                                 error_deg: float) -> None:
    local, size = _laptop(noise_m=0.0005)
    predicted = R_TRUE @ rotation_about_deg(axis, error_deg)
    out = refine_laptop(_camera(local), predicted, T_TRUE, size)
    assert out.applied and out.lid and not out.flipped
    assert rotation_angle_deg(out.rotation, R_TRUE) < 0.3, rotation_angle_deg(out.rotation, R_TRUE)
    assert out.turn_deg == pytest.approx(abs(error_deg), abs=0.3)
    np.testing.assert_allclose(out.rotation @ out.rotation.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(out.rotation) == pytest.approx(1.0)


def test_a_reversed_heading_is_turned_half_round() -> None:
    # the network's x and z reversed (the lid in front of the keyboard), and 5° off besides
    local, size = _laptop(noise_m=0.0005)
    predicted = R_TRUE @ np.diag([-1.0, 1.0, -1.0]) @ rotation_about_deg([1, 0, 0.5], 5.0)
    out = refine_laptop(_camera(local), predicted, T_TRUE, size)
    assert out.applied and out.lid and out.flipped
    assert rotation_angle_deg(out.rotation, R_TRUE) < 0.3
    assert out.turn_deg == pytest.approx(5.0, abs=0.3)
    kept = refine_laptop(_camera(local), predicted, T_TRUE, size,
                         LaptopRefinement(flip_behind=False))
    assert not kept.flipped
    assert rotation_angle_deg(kept.rotation, R_TRUE) == pytest.approx(180.0, abs=0.5)


def test_without_a_lid_only_the_up_axis_is_turned() -> None:
    local, size = _laptop(lid=False)
    predicted = R_TRUE @ rotation_about_deg([0, 1, 0], 10.0) @ rotation_about_deg([1, 0, 0.3], 7.0)
    out = refine_laptop(_camera(local), predicted, T_TRUE, size)
    assert out.applied and not out.lid and not out.flipped
    np.testing.assert_allclose(out.rotation[:, 1], R_TRUE[:, 1], atol=1e-9)
    # the heading is the network's, made perpendicular to the new up axis
    x = predicted[:, 0] - (predicted[:, 0] @ R_TRUE[:, 1]) * R_TRUE[:, 1]
    np.testing.assert_allclose(out.rotation[:, 0], x / np.linalg.norm(x), atol=1e-9)


def test_too_large_a_correction_and_planes_off_the_axes_change_nothing() -> None:
    local, size = _laptop()
    points = _camera(local)
    predicted = R_TRUE @ rotation_about_deg([1, 0, 0], 8.0)
    out = refine_laptop(points, predicted, T_TRUE, size, LaptopRefinement(max_turn_deg=5.0))
    assert not out.applied and out.turn_deg == 0.0
    np.testing.assert_array_equal(out.rotation, predicted)
    # tilted beyond max_base_angle_deg: no base
    far = R_TRUE @ rotation_about_deg([1, 0, 0], 30.0)
    assert not refine_laptop(points, far, T_TRUE, size).applied


def test_the_lid_angle_range_and_the_hinge_limit_select_the_lid() -> None:
    local, size = _laptop(noise_m=0.0005)
    predicted = R_TRUE @ rotation_about_deg([0, 1, 0], 8.0)
    # the lid's normal is 65° from the base's: outside (20, 60) it is no lid
    out = refine_laptop(_camera(local), predicted, T_TRUE, size,
                        LaptopRefinement(lid_angle_deg=(20.0, 60.0)))
    assert out.applied and not out.lid
    assert rotation_angle_deg(out.rotation, R_TRUE) == pytest.approx(8.0, abs=0.3)
    # a heading 20° off puts the lid's normal 18° off the y-z plane: beyond a 15° hinge limit
    far = R_TRUE @ rotation_about_deg([0, 1, 0], 20.0)
    assert not refine_laptop(_camera(local), far, T_TRUE, size).lid
    assert refine_laptop(_camera(local), far, T_TRUE, size,
                         LaptopRefinement(max_hinge_angle_deg=25.0)).lid


def test_the_result_is_a_function_of_the_points_and_follows_a_rigid_motion() -> None:
    local, size = _laptop(noise_m=0.001)
    points = _camera(local)
    predicted = R_TRUE @ rotation_about_deg([1, 1, 0], 8.0)
    a = refine_laptop(points, predicted, T_TRUE, size)
    b = refine_laptop(points.copy(), predicted.copy(), T_TRUE.copy(), size.copy())
    np.testing.assert_array_equal(a.rotation, b.rotation)
    motion, shift = rotation_about_deg([0.2, -1.0, 0.4], 40.0), np.array([0.1, -0.05, 0.2])
    c = refine_laptop(points @ motion.T + shift, motion @ predicted, motion @ T_TRUE + shift,
                      size)
    np.testing.assert_allclose(c.rotation, motion @ a.rotation, atol=1e-6)


@pytest.mark.parametrize("count", [0, 1, 60, 1024])
def test_degenerate_clouds_change_nothing(count: int) -> None:
    # no points, one point repeated, points on a line, a scattered blob: no base, no change
    line = np.stack([np.linspace(-0.1, 0.1, count), np.zeros(count), np.zeros(count)], axis=1)
    blob = np.random.default_rng(3).uniform(-0.1, 0.1, size=(count, 3))
    predicted = R_TRUE @ rotation_about_deg([1, 0, 0], 5.0)
    size = np.array([0.3, 0.2, 0.25])
    for local in (np.zeros((count, 3)), line, blob):
        out = refine_laptop(_camera(local), predicted, T_TRUE, size)
        assert not out.applied
        np.testing.assert_array_equal(out.rotation, predicted)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"inlier_m": -0.001}, "inlier_m"),
        ({"max_base_angle_deg": 50.0}, "max_base_angle_deg"),
        ({"max_hinge_angle_deg": float("nan")}, "max_hinge_angle_deg"),
        ({"lid_angle_deg": (60.0, 30.0)}, r"lid_angle_deg\[1\]"),
        ({"lid_angle_deg": (-1.0, 30.0)}, r"lid_angle_deg\[0\]"),
        ({"lid_angle_deg": (10.0,)}, "lid_angle_deg"),
        ({"max_turn_deg": 200.0}, "max_turn_deg"),
        ({"min_flatness": 1.5}, "min_flatness"),
        ({"hypotheses": 0}, "hypotheses"),
        ({"seed": -1}, "seed"),
        ({"score_points": 2}, "score_points"),
    ],
)
def test_bad_settings_are_named(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        LaptopRefinement(**kwargs)  # type: ignore[arg-type]
