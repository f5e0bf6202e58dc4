"""Mug handle refinement, against mugs whose pose is known by construction."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # test/core: analytic_scene

from analytic_scene import rotation_about, rotation_angle_deg  # noqa: E402

from gpv_pose_core.refinement.handle import (  # noqa: E402
    HandleRefinement,
    direction_prior,
    fit_circle,
    refine_handle,
)

RADIUS, HEIGHT, REACH = 0.05, 0.09, 0.072  # body radius, height; handle reach from the axis
SIZE = np.array([2 * REACH, HEIGHT, 2 * RADIUS])
# object y up = camera -y, seen from above and ahead, the handle turned 35° toward the camera
R_TRUE = (rotation_about([1, 0, 0], -0.5) @ np.diag([1.0, -1.0, -1.0])
          @ rotation_about([0, 1, 0], 0.6))
T_TRUE = np.array([0.03, 0.04, 0.65])


def _mug_points(count: int = 1200, handle: bool = True, seed: int = 0) -> np.ndarray:
    """(N, 3) object-frame points: the body's half facing the camera (azimuths -150..30°, so
    the handle's side at 0° is seen) and, with ``handle``, a handle loop beyond the body at +x."""
    rng = np.random.default_rng(seed)
    n_body = count * 9 // 10
    azimuth = np.radians(rng.uniform(-150, 30, n_body))
    y = rng.uniform(-HEIGHT / 2, HEIGHT / 2, n_body)
    body = np.stack([RADIUS * np.cos(azimuth), y, RADIUS * np.sin(azimuth)], axis=1)
    if not handle:
        return body
    s = rng.uniform(-np.pi / 2, np.pi / 2, count - n_body)  # along the loop
    reach = RADIUS + (REACH - RADIUS) * np.cos(s)
    loop = np.stack([reach, 0.025 * np.sin(s), rng.uniform(-0.004, 0.004, s.size)], axis=1)
    return np.concatenate([body, loop])


def _camera(local: np.ndarray, rotation: np.ndarray = R_TRUE,
            translation: np.ndarray = T_TRUE) -> np.ndarray:
    return local @ rotation.T + translation


def test_fit_circle_is_exact_on_a_partial_arc() -> None:
    rng = np.random.default_rng(1)
    for _ in range(5):
        cx, cz, r = rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.02, 0.2)
        start = rng.uniform(0, 2 * np.pi)
        phi = start + rng.uniform(0, np.radians(100), 40)  # a 100° arc
        got = fit_circle(cx + r * np.cos(phi), cz + r * np.sin(phi))
        np.testing.assert_allclose(got, (cx, cz, r), atol=1e-10)


@pytest.mark.parametrize("error_deg", [-40.0, -12.0, 15.0, 35.0])
def test_a_mug_turned_about_its_axis_is_turned_back_to_its_handle(error_deg: float) -> None:
    points = _camera(_mug_points())
    predicted = R_TRUE @ rotation_about([0, 1, 0], np.radians(error_deg))
    out = refine_handle(points, predicted, T_TRUE, SIZE)
    assert out.rotation_applied and out.centre_applied
    assert rotation_angle_deg(out.rotation, R_TRUE) < 1.0, rotation_angle_deg(out.rotation, R_TRUE)
    assert out.turn_deg == pytest.approx(-error_deg, abs=1.0)
    # the up axis is the prediction's (only turned about it)
    np.testing.assert_allclose(out.rotation[:, 1], predicted[:, 1], atol=1e-12)
    # the loop's roots touch the body, so the fit sees a few of its points: 0.02 mm
    assert out.body_radius_m == pytest.approx(RADIUS, abs=1e-4)
    assert out.handle_points > 0 and out.window_points > 0
    np.testing.assert_allclose(out.translation_m, T_TRUE, atol=2e-4)


def test_the_centre_moves_onto_the_body_axis_and_keeps_its_height() -> None:
    points = _camera(_mug_points())
    offset = np.array([0.006, 0.003, -0.004])  # object frame
    out = refine_handle(points, R_TRUE, T_TRUE + R_TRUE @ offset, SIZE)
    expected = T_TRUE + R_TRUE @ np.array([0.0, offset[1], 0.0])
    np.testing.assert_allclose(out.translation_m, expected, atol=2e-4)
    kept = refine_handle(points, R_TRUE, T_TRUE + R_TRUE @ offset, SIZE,
                         HandleRefinement(move_centre=False))
    np.testing.assert_array_equal(kept.translation_m, T_TRUE + R_TRUE @ offset)
    assert not kept.centre_applied


def test_a_hidden_handle_leaves_the_rotation_and_centres_the_box() -> None:
    predicted = R_TRUE @ rotation_about([0, 1, 0], 0.4)
    offset = np.array([0.005, 0.0, 0.002])
    out = refine_handle(_camera(_mug_points(handle=False)), predicted,
                        T_TRUE + R_TRUE @ offset, SIZE)
    assert not out.rotation_applied and out.centre_applied and out.handle_points == 0
    np.testing.assert_array_equal(out.rotation, predicted)
    np.testing.assert_allclose(out.translation_m, T_TRUE, atol=1e-6)


def _ring(count: int, seed: int, azimuth_deg: tuple[float, float] = (0.0, 360.0)) -> np.ndarray:
    """(count, 3) object-frame strays 2 cm beyond the body, azimuths uniform in the range."""
    rng = np.random.default_rng(seed)
    phi = np.radians(rng.uniform(*azimuth_deg, count))
    return np.stack([(RADIUS + 0.02) * np.cos(phi), rng.uniform(-0.02, 0.02, count),
                     (RADIUS + 0.02) * np.sin(phi)], axis=1)


def test_strays_all_round_are_not_a_handle() -> None:
    points = _camera(np.concatenate([_mug_points(handle=False), _ring(60, 3)]))
    predicted = R_TRUE @ rotation_about([0, 1, 0], 0.3)
    out = refine_handle(points, predicted, T_TRUE, SIZE)
    # a 30° window of 60 uniform strays holds ~5, under twice the uniform share (10)
    assert out.handle_points >= 50 and out.window_points < 10 and not out.rotation_applied
    np.testing.assert_array_equal(out.rotation, predicted)
    few = refine_handle(_camera(_mug_points(count=1200)), predicted, T_TRUE, SIZE,
                        HandleRefinement(min_handle_points=10_000))
    assert not few.rotation_applied and few.centre_applied


def test_the_handle_is_found_among_strays_all_round() -> None:
    # 120 handle points against 60 strays all round (flying pixels, a leaking mask): the
    # densest window is the handle's, and the mean over its points ignores the strays elsewhere
    points = _camera(np.concatenate([_mug_points(), _ring(60, 4)]))
    predicted = R_TRUE @ rotation_about([0, 1, 0], np.radians(25.0))
    out = refine_handle(points, predicted, T_TRUE, SIZE)
    assert out.rotation_applied
    assert rotation_angle_deg(out.rotation, R_TRUE) < 3.0, rotation_angle_deg(out.rotation, R_TRUE)


def test_the_handle_is_searched_near_the_prediction() -> None:
    # the true handle 80° from the predicted x, beyond max_turn_deg (60°), and a cluster of
    # strays 50° from the predicted x (30° from the handle, toward the prediction): the search
    # within 60° finds the cluster; within 90° the handle, which has more points, wins
    strays = _ring(40, 5, (-12.0, 12.0)) @ rotation_about([0, 1, 0], np.radians(30.0)).T
    points = _camera(np.concatenate([_mug_points(), strays]))
    predicted = R_TRUE @ rotation_about([0, 1, 0], np.radians(80.0))
    near = refine_handle(points, predicted, T_TRUE, SIZE)
    assert near.rotation_applied and abs(near.turn_deg + 50.0) < 5.0, near.turn_deg
    wide = refine_handle(points, predicted, T_TRUE, SIZE, HandleRefinement(max_turn_deg=90.0))
    assert wide.rotation_applied
    # (the strays nearest the handle, 18-20° from it, pull its mean by 2°)
    off_deg = rotation_angle_deg(wide.rotation, R_TRUE)
    assert off_deg < 3.0, off_deg


def test_a_body_far_from_the_predicted_size_changes_nothing() -> None:
    points = _camera(_mug_points())
    predicted = R_TRUE @ rotation_about([0, 1, 0], 0.3)
    for scale in (0.5, 1.8):  # predicted radius 0.025 / 0.09 against the fitted 0.05
        size = SIZE * np.array([1.0, 1.0, scale])
        out = refine_handle(points, predicted, T_TRUE + 0.003, size)
        assert not out.rotation_applied and not out.centre_applied
        assert out.body_radius_m == pytest.approx(RADIUS, abs=1e-4)
        np.testing.assert_array_equal(out.rotation, predicted)
        np.testing.assert_array_equal(out.translation_m, T_TRUE + 0.003)
    out = refine_handle(points[:5], predicted, T_TRUE, SIZE)  # too few points to fit
    assert not out.centre_applied and np.isnan(out.body_radius_m)


def test_the_result_follows_a_rigid_motion_of_the_scene() -> None:
    points = _camera(_mug_points())
    predicted = R_TRUE @ rotation_about([0, 1, 0], -0.3)
    t_pred = T_TRUE + np.array([0.004, -0.002, 0.003])
    a = refine_handle(points, predicted, t_pred, SIZE)
    motion, shift = rotation_about([0.2, -1.0, 0.4], 0.9), np.array([0.1, -0.05, 0.2])
    b = refine_handle(points @ motion.T + shift, motion @ predicted, motion @ t_pred + shift,
                      SIZE)
    np.testing.assert_allclose(b.rotation, motion @ a.rotation, atol=1e-9)
    np.testing.assert_allclose(b.translation_m, motion @ a.translation_m + shift, atol=1e-9)


def test_inputs_are_not_modified() -> None:
    points = _camera(_mug_points())
    predicted = R_TRUE @ rotation_about([0, 1, 0], 0.2)
    copies = [x.copy() for x in (points, predicted, T_TRUE, SIZE)]
    out = refine_handle(points, predicted, T_TRUE, SIZE)
    for before, after in zip(copies, (points, predicted, T_TRUE, SIZE), strict=True):
        np.testing.assert_array_equal(before, after)
    assert out.rotation is not predicted and out.translation_m is not T_TRUE


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"band_fraction": 0.7}, "band_fraction"),
        ({"max_turn_deg": 200.0}, "max_turn_deg"),
        ({"window_deg": -1.0}, "window_deg"),
        ({"window_deg": 25.0}, "mean_window_deg"),
        ({"min_contrast": float("inf")}, "min_contrast"),
        ({"handle_gap_m": float("nan")}, "handle_gap_m"),
        ({"max_reach_m": 0.005}, "max_reach_m"),
        ({"fit_iterations": 0}, "fit_iterations"),
        ({"min_handle_points": 2.5}, "min_handle_points"),
        ({"cloud_points": True}, "cloud_points"),
        ({"min_fit_points": 2}, "min_fit_points"),
        ({"prior_floor": -0.1}, "prior_floor"),
        ({"fallback_confidence": 1.5}, "fallback_confidence"),
        ({"network_points": 0}, "network_points"),
    ],
)
def test_bad_settings_are_named(kwargs: dict[str, float], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        HandleRefinement(**kwargs)  # type: ignore[arg-type]


@pytest.mark.parametrize("count", [0, 1, 60, 1024])
def test_degenerate_clouds_change_nothing(count: int) -> None:
    # no points, one point repeated, or points on a line (no circle): nothing moves
    line = np.stack([np.linspace(-0.05, 0.05, count), np.zeros(count), np.zeros(count)], axis=1)
    predicted = R_TRUE @ rotation_about([0, 1, 0], 0.3)
    for local in (np.zeros((count, 3)), line):
        out = refine_handle(_camera(local), predicted, T_TRUE, SIZE)
        assert not out.rotation_applied and not out.centre_applied
        np.testing.assert_array_equal(out.rotation, predicted)
        np.testing.assert_array_equal(out.translation_m, T_TRUE)


def _turns_at(turn_deg: float, sigma_deg: float = 10.0, bins: int = 36) -> np.ndarray:
    """(bins,) a heading network's turn distribution peaked at ``turn_deg`` (wrapped normal)."""
    apart = (np.arange(bins) * 360.0 / bins - turn_deg + 180.0) % 360.0 - 180.0
    weights = np.exp(-0.5 * (apart / sigma_deg) ** 2)
    return weights / weights.sum()


def test_the_direction_prior_reads_the_turn_that_brings_x_there() -> None:
    # bin 9 alone (a turn of +90°, which takes x to azimuth -90°): at -90° the 9 samples' mean
    # of the triangle 1 - |offset| / 10° at offsets -4..4° step 2: (0.6 + 0.8 + 1 + 0.8 + 0.6) / 5
    one_bin = np.zeros(36)
    one_bin[9] = 1.0
    directions = np.array([-90.0, -80.0, 90.0, 270.0 - 360.0 * 2])
    prior = direction_prior(one_bin, directions)
    assert prior[0] == pytest.approx(0.76)
    # at -80°: turns 84..76°, positions 8.4..7.6 bins: (0.4 + 0.2 + 0 + 0 + 0) / 5
    assert prior[1] == pytest.approx(0.12)
    assert prior[2] == 0.0 and prior[3] == pytest.approx(0.76)  # -450° is -90°
    # a uniform distribution is flat; a linear one between bins is read exactly
    np.testing.assert_allclose(direction_prior(np.full(36, 1 / 36), np.arange(-180, 180, 7.0)),
                               1 / 36)
    smooth = _turns_at(40.0, sigma_deg=30.0)
    dense = np.arange(-180.0, 180.0, 2.0)
    assert abs(dense[np.argmax(direction_prior(smooth, dense))] + 40.0) <= 2.0


def test_with_the_network_the_handle_is_searched_all_round() -> None:
    # the handle 80° from the predicted x (beyond max_turn_deg) and strays 50° from it: where
    # the network says "turn -80°", the handle wins; with the points alone the strays do
    strays = _ring(40, 5, (-12.0, 12.0)) @ rotation_about([0, 1, 0], np.radians(30.0)).T
    points = _camera(np.concatenate([_mug_points(), strays]))
    predicted = R_TRUE @ rotation_about([0, 1, 0], np.radians(80.0))
    alone = refine_handle(points, predicted, T_TRUE, SIZE)
    assert abs(alone.turn_deg + 50.0) < 5.0
    told = refine_handle(points, predicted, T_TRUE, SIZE, turn_probabilities=_turns_at(-80.0))
    assert told.rotation_applied and not told.by_network
    assert rotation_angle_deg(told.rotation, R_TRUE) < 3.0, rotation_angle_deg(told.rotation,
                                                                               R_TRUE)
    # a network that says "turn -50°" (toward the strays) takes the strays
    wrong = refine_handle(points, predicted, T_TRUE, SIZE, turn_probabilities=_turns_at(-50.0))
    assert abs(wrong.turn_deg + 50.0) < 5.0
    # an undecided network (uniform): the densest window anywhere, the handle's
    flat = refine_handle(points, predicted, T_TRUE, SIZE,
                         turn_probabilities=np.full(36, 1 / 36))
    assert rotation_angle_deg(flat.rotation, R_TRUE) < 3.0


def test_where_no_handle_is_seen_a_sure_network_turns_the_mug() -> None:
    predicted = R_TRUE @ rotation_about([0, 1, 0], 0.4)
    points = _camera(_mug_points(handle=False))
    sure = refine_handle(points, predicted, T_TRUE, SIZE, turn_probabilities=_turns_at(-30.0))
    assert sure.rotation_applied and sure.by_network and sure.centre_applied
    assert sure.turn_deg == pytest.approx(-30.0, abs=0.5)
    turn = np.radians(sure.turn_deg)
    np.testing.assert_allclose(sure.rotation, predicted @ rotation_about([0, 1, 0], turn),
                               atol=1e-9)
    # an unsure one (confidence: the three most probable bins' share) changes nothing
    unsure = refine_handle(points, predicted, T_TRUE, SIZE,
                           turn_probabilities=_turns_at(-30.0, sigma_deg=60.0))
    assert not unsure.rotation_applied and not unsure.by_network
    np.testing.assert_array_equal(unsure.rotation, predicted)
    never = refine_handle(points, predicted, T_TRUE, SIZE, HandleRefinement(
        fallback_confidence=1.0), turn_probabilities=_turns_at(-30.0))
    assert not never.rotation_applied
    # no body circle at all (points on a line): the network's turn still applies
    line = np.stack([np.linspace(-0.05, 0.05, 200), np.zeros(200), np.zeros(200)], axis=1)
    lined = refine_handle(_camera(line), predicted, T_TRUE, SIZE,
                          turn_probabilities=_turns_at(-30.0))
    assert lined.by_network and not lined.centre_applied
    np.testing.assert_array_equal(lined.translation_m, T_TRUE)


@pytest.mark.parametrize("bad", [np.full(3, 1 / 3), np.array([0.5, np.nan, 0.25, 0.25])])
def test_bad_turn_probabilities_are_refused(bad: np.ndarray) -> None:
    with pytest.raises(ValueError, match="turn_probabilities"):
        refine_handle(_camera(_mug_points()), R_TRUE, T_TRUE, SIZE, turn_probabilities=bad)
