"""Procedural shapes: canonical frames, extents == size, size spread, split-disjoint parameters."""

from __future__ import annotations

import numpy as np
import pytest

from gpv_pose_core.categories import mean_sizes_m
from gpv_pose_core.data.synth.shapes import (
    STYLE_RANGES,
    SynthError,
    make_distractor,
    make_shape,
    revolve_profile,
    split_uniform,
)

CATEGORY_IDS = [1, 2, 3, 4, 5, 6]


def _shapes(category_id: int, split: str, count: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    return [make_shape(category_id, rng, split) for _ in range(count)]


@pytest.mark.parametrize("category_id", CATEGORY_IDS)
@pytest.mark.parametrize("split", ["train", "test"])
def test_box_is_centred_and_extents_equal_size(category_id: int, split: str):
    for shape in _shapes(category_id, split, 5):
        vertices = np.asarray(shape.mesh.vertices)
        low, high = vertices.min(0), vertices.max(0)
        assert shape.category_id == category_id
        if category_id == 6:
            # Mug: origin on the cylinder axis, handle along +x; box symmetric about the axis.
            np.testing.assert_allclose(high[1:], -low[1:], atol=1e-9)
            np.testing.assert_allclose(high[1:] - low[1:], shape.size_m[1:], atol=1e-9)
            assert shape.size_m[0] == pytest.approx(2.0 * high[0])
            assert high[0] > -low[0]  # the handle side reaches further
        else:
            np.testing.assert_allclose(high, -low, atol=1e-9)
            np.testing.assert_allclose(high - low, shape.size_m, atol=1e-9)
        assert np.all(shape.size_m > 0.02)


@pytest.mark.parametrize("category_id", [1, 2, 4])
def test_revolution_bodies_are_round_about_y(category_id: int):
    for shape in _shapes(category_id, "train", 3):
        vertices = np.asarray(shape.mesh.vertices)
        radius = np.hypot(vertices[:, 0], vertices[:, 2])
        assert shape.size_m[0] == pytest.approx(shape.size_m[2], rel=1e-3)
        assert radius.max() == pytest.approx(shape.size_m[0] / 2.0, rel=1e-3)


def test_bottle_narrows_to_a_neck_at_the_top():
    for shape in _shapes(1, "test", 5):
        vertices = np.asarray(shape.mesh.vertices)
        radius = np.hypot(vertices[:, 0], vertices[:, 2])
        height = shape.size_m[1]
        top = vertices[:, 1] > height / 2.0 - 0.04 * height
        middle = np.abs(vertices[:, 1]) < 0.1 * height
        assert radius[top].max() < 0.75 * radius[middle].max()


def test_bowl_is_open_at_the_top():
    for shape in _shapes(2, "train", 4):
        vertices = np.asarray(shape.mesh.vertices)
        radius = np.hypot(vertices[:, 0], vertices[:, 2])
        # The only vertices on the axis are at the bottom (outer and inner floor).
        on_axis = radius < 1e-9
        assert vertices[on_axis, 1].max() < 0.0


def test_mug_handle_faces_lie_on_plus_x_outside_the_body():
    for shape in _shapes(6, "train", 5):
        faces = np.asarray(shape.mesh.faces)
        vertices = np.asarray(shape.mesh.vertices)
        assert shape.handle_faces.any() and not shape.handle_faces.all()
        handle_vertices = vertices[np.unique(faces[shape.handle_faces])]
        body_vertices = vertices[np.unique(faces[~shape.handle_faces])]
        body_radius = np.hypot(body_vertices[:, 0], body_vertices[:, 2]).max()
        assert body_radius == pytest.approx(shape.size_m[2] / 2.0, rel=1e-6)
        assert handle_vertices[:, 0].min() > 0.0
        assert handle_vertices[:, 0].max() > body_radius + 0.005
        assert np.abs(handle_vertices[:, 2]).max() < 0.5 * body_radius


def test_laptop_lid_rises_behind_the_base():
    angles = []
    for shape in _shapes(5, "train", 5):
        vertices = np.asarray(shape.mesh.vertices)
        high_points = vertices[vertices[:, 1] > shape.size_m[1] / 2.0 - 0.01]
        low_points = vertices[vertices[:, 1] < -shape.size_m[1] / 2.0 + 0.005]
        assert high_points[:, 2].mean() < 0.0  # the lid top is at the back (-z)
        assert low_points[:, 2].max() > shape.size_m[2] / 2.0 - 1e-6  # base reaches the front
        angles.append(shape.params["lid_angle_deg"])
    assert np.ptp(angles) > 5.0  # lid angles vary


def test_camera_lens_points_to_plus_z():
    for shape in _shapes(3, "train", 5):
        vertices = np.asarray(shape.mesh.vertices)
        front = vertices[vertices[:, 2] > shape.size_m[2] / 2.0 - 0.005]
        back = vertices[vertices[:, 2] < -shape.size_m[2] / 2.0 + 0.005]
        front_area = np.ptp(front[:, 0]) * np.ptp(front[:, 1])
        back_area = np.ptp(back[:, 0]) * np.ptp(back[:, 1])
        assert front_area < 0.8 * back_area  # a round lens in front of a larger body


@pytest.mark.parametrize("category_id", CATEGORY_IDS)
def test_sizes_spread_around_the_category_mean(category_id: int):
    sizes = np.array([s.size_m for s in _shapes(category_id, "train", 40, seed=category_id)])
    mean = mean_sizes_m()[category_id - 1]
    assert np.all(np.abs(sizes.mean(0) / mean - 1.0) < 0.15)
    assert np.all(sizes.std(0) / mean > 0.03)


@pytest.mark.parametrize("category_id", CATEGORY_IDS)
def test_train_and_test_shape_parameters_are_disjoint(category_id: int):
    train = _shapes(category_id, "train", 30, seed=1)
    test = _shapes(category_id, "test", 30, seed=2)
    assert {s.name for s in train}.isdisjoint({s.name for s in test})
    assert set(train[0].params) == set(STYLE_RANGES[category_id])
    for key, (low, high) in STYLE_RANGES[category_id].items():
        # Each parameter's range is cut into 8 bins: train uses even ones, test odd ones.
        bins_train = np.floor([(s.params[key] - low) / (high - low) * 8 for s in train])
        bins_test = np.floor([(s.params[key] - low) / (high - low) * 8 for s in test])
        assert np.all(bins_train % 2 == 0) and np.all(bins_test % 2 == 1), key
        assert bins_train.min() >= 0 and bins_test.max() <= 7


def test_split_uniform_partitions_the_range():
    rng = np.random.default_rng(0)
    train = np.array([split_uniform(rng, 0.0, 8.0, "train") for _ in range(500)])
    test = np.array([split_uniform(rng, 0.0, 8.0, "test") for _ in range(500)])
    assert set(np.floor(train).astype(int)) == {0, 2, 4, 6}
    assert set(np.floor(test).astype(int)) == {1, 3, 5, 7}
    with pytest.raises(SynthError, match="split"):
        split_uniform(rng, 0.0, 1.0, "val")


def test_same_rng_state_gives_the_same_shape():
    a = make_shape(6, np.random.default_rng(5), "train")
    b = make_shape(6, np.random.default_rng(5), "train")
    np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
    np.testing.assert_array_equal(a.mesh.faces, b.mesh.faces)
    assert a.name == b.name


def test_revolve_profile_makes_a_cylinder():
    mesh = revolve_profile(np.array([(0.0, 0.0), (0.05, 0.0), (0.05, 0.1), (0.0, 0.1)]), 64)
    vertices = np.asarray(mesh.vertices)
    np.testing.assert_allclose(vertices.max(0), [0.05, 0.1, 0.05], atol=1e-3)
    # The closed surface's volume approaches pi r^2 h (polygonal cross-section).
    expected = 64 / 2 * np.sin(2 * np.pi / 64) * 0.05**2 * 0.1
    assert abs(mesh.volume) == pytest.approx(expected, rel=1e-6)


def test_distractors_rest_on_the_plane():
    rng = np.random.default_rng(3)
    for _ in range(10):
        vertices = np.asarray(make_distractor(rng).vertices)
        assert vertices[:, 1].min() == pytest.approx(0.0, abs=1e-12)
        extents = np.ptp(vertices, axis=0)
        assert extents.max() < 0.3


def test_unknown_category_or_split_raises():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="category"):
        make_shape(9, rng)
    with pytest.raises(SynthError, match="split"):
        make_shape(1, rng, "validation")
