"""The heading check's numpy side: its input, the turn read from a distribution, the decision."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gpv_pose_core.refinement.heading import (
    HeadingRefinement,
    heading_input,
    read_turn,
    refine_heading,
    turn_angles,
)
from gpv_pose_core.rotations import quaternion_xyzw_to_matrix, rotation_about_y


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return quaternion_xyzw_to_matrix(q / np.linalg.norm(q))


def _peaked(bins: int, at: int, mass: float = 0.9, left: float = 0.5) -> np.ndarray:
    """A distribution holding ``mass`` in bin ``at`` and its neighbours (``left`` of what the
    two neighbours hold on the lower one), the rest spread evenly."""
    probs = np.full(bins, (1.0 - mass) / (bins - 3))
    probs[at] = mass * 0.6
    probs[(at - 1) % bins] = mass * 0.4 * left
    probs[(at + 1) % bins] = mass * 0.4 * (1 - left)
    return probs


def test_rotation_about_y_is_right_handed() -> None:
    # z turns toward x: a quarter turn takes the z axis onto x
    np.testing.assert_allclose(rotation_about_y(math.pi / 2) @ [0, 0, 1], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(rotation_about_y(0.3) @ rotation_about_y(-0.3), np.eye(3),
                               atol=1e-12)
    assert np.linalg.det(rotation_about_y(1.1)) == pytest.approx(1.0)


def test_heading_input_is_the_points_in_the_predicted_frame_over_the_diagonal() -> None:
    rng = np.random.default_rng(0)
    rotation = _random_rotation(rng)
    centre = np.array([0.1, -0.05, 0.7])
    size = np.array([0.09, 0.07, 0.12])
    local = rng.uniform(-0.05, 0.05, size=(40, 3))
    cam = local @ rotation.T + centre  # p_cam = R p_obj + t
    out = heading_input(cam, rotation, centre, size)
    assert out.dtype == np.float32 and out.shape == (40, 3)
    np.testing.assert_allclose(out, local / math.sqrt(0.09**2 + 0.07**2 + 0.12**2), atol=1e-6)
    # leading dimensions batch
    batched = heading_input(np.stack([cam, cam * 1.0]), np.stack([rotation, rotation]),
                            np.stack([centre, centre]), np.stack([size, 2 * size]))
    np.testing.assert_allclose(batched[0], out, atol=1e-6)
    np.testing.assert_allclose(batched[1], out / 2, atol=1e-6)


def test_read_turn_is_the_weighted_circular_mean_of_the_best_bin_and_its_neighbours() -> None:
    assert turn_angles(4) == pytest.approx([0, math.pi / 2, math.pi, 1.5 * math.pi])
    turn, confidence = read_turn(_peaked(36, 9, left=0.5))  # bin 9: 90°, neighbours even
    assert math.degrees(turn) == pytest.approx(90.0)
    assert confidence == pytest.approx(0.9)
    turn, _ = read_turn(_peaked(36, 9, left=1.0))  # all of the neighbours' share on 80°
    weights = np.array([0.36, 0.54])
    angles = np.radians([80.0, 90.0])
    expected = math.atan2(weights @ np.sin(angles), weights @ np.cos(angles))
    assert turn == pytest.approx(expected)
    # across the wrap: bin 0 with its neighbours 350° and 10° is no turn; bin 35 is -10°
    assert math.degrees(read_turn(_peaked(36, 0))[0]) == pytest.approx(0.0, abs=1e-9)
    assert math.degrees(read_turn(_peaked(36, 35))[0]) == pytest.approx(-10.0)
    # a half turn comes out as +-180
    assert abs(math.degrees(read_turn(_peaked(36, 18))[0])) == pytest.approx(180.0)


def test_a_confident_large_turn_is_applied_about_the_predicted_up_axis() -> None:
    rng = np.random.default_rng(1)
    truth = _random_rotation(rng)
    predicted = truth @ rotation_about_y(math.radians(-120.0))  # 120° off about its y
    out = refine_heading(predicted, _peaked(36, 12))  # the network: turn 120°
    assert out.applied and out.turn_deg == pytest.approx(120.0)
    np.testing.assert_allclose(out.rotation, truth, atol=1e-9)
    np.testing.assert_allclose(out.rotation[:, 1], predicted[:, 1], atol=1e-12)  # same up axis


@pytest.mark.parametrize(("probs", "why"), [
    (_peaked(36, 12, mass=0.2), "not confident (0.3 needed)"),
    (_peaked(36, 0, left=0.0), "4°: small (10° needed), left to the face and handle steps"),
    (np.full(36, 1 / 36), "no opinion"),
    (_peaked(36, 0), "no turn"),
])
def test_an_unsure_or_small_turn_leaves_the_rotation(probs: np.ndarray, why: str) -> None:
    predicted = _random_rotation(np.random.default_rng(2))
    out = refine_heading(predicted, probs)
    assert not out.applied, why
    np.testing.assert_array_equal(out.rotation, predicted)


def test_the_limits_are_settings() -> None:
    predicted = _random_rotation(np.random.default_rng(3))
    assert HeadingRefinement().min_confidence == 0.3 and HeadingRefinement().min_turn_deg == 10
    assert refine_heading(predicted, _peaked(36, 2)).applied  # 20°
    assert not refine_heading(predicted, _peaked(36, 2),
                              HeadingRefinement(min_turn_deg=25.0)).applied
    assert refine_heading(predicted, _peaked(36, 12, mass=0.2),
                          HeadingRefinement(min_confidence=0.1)).applied
    with pytest.raises(ValueError, match="min_confidence"):
        HeadingRefinement(min_confidence=1.5)
    with pytest.raises(ValueError, match="points"):
        HeadingRefinement(points=0)


def test_bad_inputs_say_what_is_wrong() -> None:
    with pytest.raises(ValueError, match="rotation"):
        refine_heading(np.eye(2), _peaked(36, 12))
    with pytest.raises(ValueError, match="rotation"):
        refine_heading(np.full((3, 3), np.nan), _peaked(36, 12))
    with pytest.raises(ValueError, match="probabilities"):
        refine_heading(np.eye(3), np.array([0.5, 0.5]))
    with pytest.raises(ValueError, match="probabilities"):
        refine_heading(np.eye(3), np.full(36, np.nan))
