"""Camera face refinement, against boxes whose pose is known by construction."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # test/core: analytic_scene

from analytic_scene import rotation_about_deg, rotation_angle_deg  # noqa: E402

from gpv_pose_core.refinement.faces import FaceRefinement, refine_faces  # noqa: E402

SIZE = np.array([0.12, 0.08, 0.10])
R_TRUE = rotation_about_deg([0.4, 1.0, -0.3], 50.0)
T_TRUE = np.array([-0.05, 0.02, 0.7])


def _faces(count: int = 1024, noise_m: float = 0.0, seed: int = 0) -> np.ndarray:
    """(count, 3) object-frame points on three faces of the box (+x, -y, +z), a third each."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(-0.5, 0.5, size=(count, 3)) * SIZE
    face = np.arange(count) % 3
    points[face == 0, 0] = SIZE[0] / 2
    points[face == 1, 1] = -SIZE[1] / 2
    points[face == 2, 2] = SIZE[2] / 2
    return points + rng.normal(0.0, noise_m, size=points.shape) if noise_m else points


def _camera(local: np.ndarray) -> np.ndarray:
    return local @ R_TRUE.T + T_TRUE


@pytest.mark.parametrize(("axis", "error_deg"), [([1, 0, 0], 6.0), ([0.3, 1, 0.2], -9.0),
                                                 ([0.5, -0.4, 1], 12.0)])
def test_a_rotation_a_few_degrees_off_is_snapped_to_the_faces(axis: list[float],
                                                               error_deg: float) -> None:
    points = _camera(_faces(noise_m=0.0005))
    predicted = R_TRUE @ rotation_about_deg(axis, error_deg)
    out = refine_faces(points, predicted, T_TRUE, SIZE)
    assert out.applied and out.face_axes == (0, 1, 2)
    assert rotation_angle_deg(out.rotation, R_TRUE) < 0.3, rotation_angle_deg(out.rotation, R_TRUE)
    assert out.turn_deg == pytest.approx(abs(error_deg), abs=0.3)
    np.testing.assert_allclose(out.rotation @ out.rotation.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(out.rotation) == pytest.approx(1.0)


def test_one_face_turns_its_axis_only() -> None:
    local = _faces()
    one = _camera(local[np.arange(len(local)) % 3 == 1])  # the -y face alone
    predicted = R_TRUE @ rotation_about_deg([1, 0, 0], 7.0)
    out = refine_faces(one, predicted, T_TRUE, SIZE)
    assert out.applied and out.face_axes == (1,)
    np.testing.assert_allclose(out.rotation[:, 1], R_TRUE[:, 1], atol=1e-9)
    assert out.turn_deg == pytest.approx(7.0, abs=1e-6)


def test_faces_further_off_than_max_angle_are_not_used() -> None:
    points = _camera(_faces())
    # x and y faces 25° off, z still aligned
    predicted = R_TRUE @ rotation_about_deg([0, 0, 1], 25.0)
    out = refine_faces(points, predicted, T_TRUE, SIZE)
    # (the z face's inliers take in a few edge points of the others: a few hundredths of a degree)
    assert out.face_axes == (2,) and out.turn_deg < 0.2
    assert rotation_angle_deg(out.rotation, predicted) < 0.2


def test_strips_and_cuts_through_the_middle_are_not_faces() -> None:
    rng = np.random.default_rng(4)
    # a strip 1 cm wide along z on the +x face (as along a lens's side), and the y = 0 plane
    strip = np.stack([np.full(400, SIZE[0] / 2), rng.uniform(-0.005, 0.005, 400),
                      rng.uniform(-0.05, 0.05, 400)], axis=1)
    middle = np.stack([rng.uniform(-0.06, 0.06, 400), np.zeros(400),
                       rng.uniform(-0.05, 0.05, 400)], axis=1)
    predicted = R_TRUE @ rotation_about_deg([0.2, 1, 0.1], 6.0)
    for local in (strip, middle):
        out = refine_faces(_camera(local), predicted, T_TRUE, SIZE)
        assert not out.applied and out.face_axes == ()
        np.testing.assert_array_equal(out.rotation, predicted)
    # no plane at all: scattered points
    blob = rng.uniform(-0.5, 0.5, size=(600, 3)) * SIZE
    assert not refine_faces(_camera(blob), predicted, T_TRUE, SIZE).applied


def test_the_result_is_a_function_of_the_points_and_follows_a_rigid_motion() -> None:
    points = _camera(_faces(noise_m=0.001))
    predicted = R_TRUE @ rotation_about_deg([1, 1, 0], 8.0)
    a = refine_faces(points, predicted, T_TRUE, SIZE)
    b = refine_faces(points.copy(), predicted.copy(), T_TRUE.copy(), SIZE.copy())
    np.testing.assert_array_equal(a.rotation, b.rotation)
    motion, shift = rotation_about_deg([0.2, -1.0, 0.4], 40.0), np.array([0.1, -0.05, 0.2])
    c = refine_faces(points @ motion.T + shift, motion @ predicted, motion @ T_TRUE + shift, SIZE)
    np.testing.assert_allclose(c.rotation, motion @ a.rotation, atol=1e-6)


def test_after_the_up_check_a_large_tilt_of_the_up_axis_is_refused() -> None:
    points = _camera(_faces(noise_m=0.0005))
    # 12° about x tilts the y axis by 12°: taken back alone, refused after the up check (8°)
    tilted = R_TRUE @ rotation_about_deg([1, 0, 0], 12.0)
    alone = refine_faces(points, tilted, T_TRUE, SIZE)
    assert alone.applied and rotation_angle_deg(alone.rotation, R_TRUE) < 0.3
    checked = refine_faces(points, tilted, T_TRUE, SIZE, up_checked=True)
    assert not checked.applied and checked.turn_deg == pytest.approx(12.0, abs=0.3)
    np.testing.assert_array_equal(checked.rotation, tilted)
    wider = refine_faces(points, tilted, T_TRUE, SIZE, FaceRefinement(max_up_tilt_deg=13.0),
                         up_checked=True)
    assert wider.applied and rotation_angle_deg(wider.rotation, R_TRUE) < 0.3
    # 12° about y leaves the y axis where it is: the correction is taken
    turned = R_TRUE @ rotation_about_deg([0, 1, 0], 12.0)
    kept = refine_faces(points, turned, T_TRUE, SIZE, up_checked=True)
    assert kept.applied and rotation_angle_deg(kept.rotation, R_TRUE) < 0.3


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"inlier_m": -0.001}, "inlier_m"),
        ({"max_angle_deg": 60.0}, "max_angle_deg"),
        ({"min_flatness": float("nan")}, "min_flatness"),
        ({"min_face_offset": 0.7}, "min_face_offset"),
        ({"hypotheses": 0}, "hypotheses"),
        ({"max_planes": 1.5}, "max_planes"),
        ({"seed": -1}, "seed"),
        ({"score_points": 2}, "score_points"),
        ({"max_up_tilt_deg": -1.0}, "max_up_tilt_deg"),
    ],
)
def test_bad_settings_are_named(kwargs: dict[str, float], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        FaceRefinement(**kwargs)  # type: ignore[arg-type]


@pytest.mark.parametrize("count", [0, 1, 60, 1024])
def test_degenerate_clouds_change_nothing(count: int) -> None:
    # no points, one point repeated, or points on a line (the sampler repeats points of tiny
    # masks): no plane, no change, nothing non-finite
    line = np.stack([np.linspace(-0.05, 0.05, count), np.zeros(count), np.zeros(count)], axis=1)
    predicted = R_TRUE @ rotation_about_deg([1, 0, 0], 5.0)
    for local in (np.zeros((count, 3)), line):
        out = refine_faces(_camera(local), predicted, T_TRUE, SIZE)
        assert not out.applied
        np.testing.assert_array_equal(out.rotation, predicted)
