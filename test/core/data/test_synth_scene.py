"""Synthetic scenes: determinism, label correctness against the ground-truth boxes, handles."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from gpv_pose_core.data.synth import SceneConfig, SensorNoiseConfig, SynthError, generate_scene

CLEAN = SceneConfig(noise=SensorNoiseConfig(enabled=False))


def _backproject(depth_mm: np.ndarray, mask: np.ndarray, K: np.ndarray) -> np.ndarray:
    v, u = np.nonzero(mask & (depth_mm > 0))
    z = depth_mm[v, u].astype(np.float64) / 1000.0
    return np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)


def _box_corners(size: np.ndarray) -> np.ndarray:
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    return signs * size / 2.0


def test_same_seed_same_scene_and_contract_types():
    a = generate_scene(11)
    b = generate_scene(11)
    assert a.depth_mm.dtype == np.uint16 and a.depth_mm.shape == (480, 640)
    assert a.instances.dtype == np.int32 and a.instances.shape == (480, 640)
    assert a.K.shape == (3, 3) and a.K.dtype == np.float64
    np.testing.assert_array_equal(a.depth_mm, b.depth_mm)
    np.testing.assert_array_equal(a.instances, b.instances)
    assert [o.model_name for o in a.objects] == [o.model_name for o in b.objects]
    for oa, ob in zip(a.objects, b.objects, strict=True):
        np.testing.assert_array_equal(oa.rotation, ob.rotation)
        np.testing.assert_array_equal(oa.translation, ob.translation)
    assert generate_scene(12).depth_mm.tobytes() != a.depth_mm.tobytes()


def test_labels_are_panoptic_and_match_objects():
    scene = generate_scene(3)
    labels = set(np.unique(scene.instances)) - {0}
    assert labels == {o.instance_label for o in scene.objects}
    for obj in scene.objects:
        assert obj.instance_label // 1000 == obj.category_id
        assert obj.instance_label % 1000 >= 1
        assert int((scene.instances == obj.instance_label).sum()) == obj.visible_pixels
        rot = obj.rotation
        np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(rot) == pytest.approx(1.0)
        assert obj.translation[2] > 0.2  # in front of the camera


@pytest.mark.parametrize(("seed", "noisy"), [(0, False), (1, False), (2, True), (5, True)])
def test_labelled_points_lie_inside_their_boxes(seed: int, noisy: bool):
    config = SceneConfig() if noisy else CLEAN
    scene = generate_scene(seed, config)
    assert scene.objects
    for obj in scene.objects:
        points = _backproject(scene.depth_mm, scene.instances == obj.instance_label, scene.K)
        assert len(points) > 0.5 * obj.visible_pixels
        local = (points - obj.translation) @ obj.rotation  # camera -> object frame
        # Quantisation (0.5 mm) without noise; noise: 4 sigma of the model at 1.3 m plus edges.
        tolerance = 0.015 if noisy else 0.0015
        excess = np.abs(local) - obj.size / 2.0
        assert excess.max() < tolerance, (obj.model_name, excess.max())
        if not noisy:
            # Tight: the points also reach the box's upper face region when seen from above.
            assert local[:, 1].max() > obj.size[1] / 2.0 - 0.03


@pytest.mark.parametrize("seed", [4, 6])
def test_projected_box_covers_mask(seed: int):
    scene = generate_scene(seed, CLEAN)
    for obj in scene.objects:
        corners = _box_corners(obj.size) @ obj.rotation.T + obj.translation
        uv = corners @ scene.K.T
        uv = uv[:, :2] / uv[:, 2:]
        hull = cv2.convexHull(np.round(uv).astype(np.int32))
        box_mask = np.zeros(scene.instances.shape, np.uint8)
        cv2.fillConvexPoly(box_mask, hull, 1)
        box_mask = cv2.dilate(box_mask, np.ones((3, 3), np.uint8)).astype(bool)
        mask = scene.instances == obj.instance_label
        assert not (mask & ~box_mask).any(), obj.model_name


@pytest.mark.parametrize("category_id", [1, 2, 3, 4, 5, 6])
def test_each_category_renders(category_id: int):
    config = dataclasses.replace(CLEAN, categories=(category_id,), objects_min=1, objects_max=1)
    scene = next(s for s in (generate_scene(seed, config) for seed in range(5)) if s.objects)
    (obj,) = scene.objects
    assert obj.category_id == category_id
    assert obj.instance_label == category_id * 1000 + 1
    assert obj.visible_pixels >= config.min_visible_pixels
    assert f"_{['bottle', 'bowl', 'camera', 'can', 'laptop', 'mug'][category_id - 1]}_" in (
        obj.model_name
    )


def test_mug_handle_visibility_follows_the_pixels():
    config = dataclasses.replace(CLEAN, categories=(6,), objects_min=2, objects_max=3)
    seen = []
    for seed in range(6):
        scene = generate_scene(seed, config)
        for obj in scene.objects:
            points = _backproject(scene.depth_mm, scene.instances == obj.instance_label, scene.K)
            local = (points - obj.translation) @ obj.rotation
            # Only the handle reaches beyond the body's radius (half the z extent) along +x.
            outside = int((local[:, 0] > obj.size[2] / 2.0 + 0.003).sum())
            if outside >= 30:
                assert obj.handle_visible
            if not obj.handle_visible:
                assert outside < config.handle_min_pixels
            seen.append(obj.handle_visible)
    assert True in seen and False in seen


def test_splits_differ_for_the_same_seed():
    train = generate_scene(7, SceneConfig(split="train"))
    test = generate_scene(7, SceneConfig(split="test"))
    assert train.depth_mm.tobytes() != test.depth_mm.tobytes()
    assert all("_train_" in o.model_name for o in train.objects)
    assert all("_test_" in o.model_name for o in test.objects)


def test_mask_morphology_erodes_and_dilates():
    exact = generate_scene(9, CLEAN)
    eroded = generate_scene(9, dataclasses.replace(CLEAN, mask_morph_px=(-3, -2)))
    dilated = generate_scene(9, dataclasses.replace(CLEAN, mask_morph_px=(2, 3)))
    for obj in exact.objects:
        n = int((exact.instances == obj.instance_label).sum())
        n_eroded = int((eroded.instances == obj.instance_label).sum())
        n_dilated = int((dilated.instances == obj.instance_label).sum())
        assert n_eroded < n < n_dilated
        # Eroded masks stay inside the exact one.
        assert not (
            (eroded.instances == obj.instance_label) & (exact.instances != obj.instance_label)
        ).any()


def test_noise_quantises_and_drops_pixels():
    clean = generate_scene(2, CLEAN)
    noisy = generate_scene(2)
    both = (clean.depth_mm > 0) & (noisy.depth_mm > 0)
    diff = noisy.depth_mm[both].astype(np.int64) - clean.depth_mm[both]
    assert np.abs(diff).mean() > 0.3  # noise present
    assert np.abs(diff).max() < 60  # but bounded (mm)
    assert (noisy.depth_mm > 0).sum() < (clean.depth_mm > 0).sum()  # holes and dropouts


@pytest.mark.parametrize(
    "config",
    [
        SceneConfig(split="val"),
        SceneConfig(objects_min=0),
        SceneConfig(objects_min=4, objects_max=2),
        SceneConfig(categories=(7,)),
        SceneConfig(mask_morph_px=(2, 1)),
        SceneConfig(model_points=3),
        SceneConfig(min_visible_pixels=0),
    ],
)
def test_bad_config_raises(config: SceneConfig):
    with pytest.raises(SynthError):
        generate_scene(0, config)


def test_negative_seed_raises():
    with pytest.raises(SynthError, match="non-negative"):
        generate_scene(-1)


def test_depth_edges_mark_the_far_side_of_a_step():
    from gpv_pose_core.data.synth.sensor_noise import depth_edges

    depth = np.full((6, 8), 1.0)
    depth[:, 4:] = 1.5  # far half
    edges = depth_edges(depth, 0.02)
    expected = np.zeros_like(edges)
    expected[1:-1, 4] = True  # far-side column next to the step (borders are not compared)
    np.testing.assert_array_equal(edges, expected)


def test_noise_sigma_follows_the_depth_model():
    from gpv_pose_core.data.synth.sensor_noise import apply_sensor_noise

    config = SensorNoiseConfig(
        edge_drop_probability=0.0,
        holes_per_megapixel=0.0,
        grazing_start_deg=89.0,
        grazing_full_deg=90.0,
    )
    rng = np.random.default_rng(0)
    for z in (0.5, 1.5):
        depth = np.full((200, 200), z)
        noisy_mm = apply_sensor_noise(depth, np.ones_like(depth), rng, config)
        assert (noisy_mm > 0).all()
        expected = config.sigma_base_m + config.sigma_quadratic_m * (z - 0.4) ** 2
        measured = (noisy_mm[2:-2, 2:-2].astype(np.float64) / 1000.0 - z).std()
        assert measured == pytest.approx(np.hypot(expected, 0.001 / np.sqrt(12)), rel=0.1)


def test_grazing_angles_and_range_drop_depth():
    from gpv_pose_core.data.synth.sensor_noise import apply_sensor_noise

    config = SensorNoiseConfig(holes_per_megapixel=0.0)
    rng = np.random.default_rng(1)
    depth = np.full((50, 50), 0.8)
    head_on = apply_sensor_noise(depth, np.ones_like(depth), rng, config)
    grazing = apply_sensor_noise(depth, np.full_like(depth, np.cos(np.deg2rad(87))), rng, config)
    too_far = apply_sensor_noise(np.full((50, 50), 3.5), np.ones_like(depth), rng, config)
    assert (head_on > 0).all()
    assert (grazing == 0).all()
    assert (too_far == 0).all()
    clean = apply_sensor_noise(depth, np.ones_like(depth), rng, SensorNoiseConfig(enabled=False))
    assert (clean == 800).all()
