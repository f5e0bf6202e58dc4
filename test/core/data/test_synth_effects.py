"""Optional data effects of the generator, each against its ground truth; defaults unchanged."""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json

import cv2
import numpy as np
import pytest
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector

from gpv_pose_core.data.synth import SceneConfig, SensorNoiseConfig, SynthError, generate_scene
from gpv_pose_core.data.synth.cameras import CAMERA_PRESETS, camera_preset
from gpv_pose_core.data.synth.cli import _with_effects, add_arguments, run
from gpv_pose_core.data.synth.mask_errors import MaskErrorConfig
from gpv_pose_core.data.synth.nocs_writer import (
    scene_has_effects,
    scene_label,
    write_nocs_dataset,
)
from gpv_pose_core.data.synth.presets import EFFECTS, apply_effects, hard_scene_config
from gpv_pose_core.data.synth.scene import SceneLayout, _look_at, render_layout
from gpv_pose_core.data.synth.sensor_noise import (
    apply_sensor_noise_details,
    blob_hole_mask,
    flying_pixel_range,
)
from gpv_pose_core.data.synth.shapes import make_shape

CLEAN = SceneConfig(noise=SensorNoiseConfig(enabled=False))
ONE = dataclasses.replace(CLEAN, objects_min=1, objects_max=1, distractors_max=0)
QUIET = SensorNoiseConfig(  # noise on, but no pixel dropped
    edge_drop_probability=0.0,
    holes_per_megapixel=0.0,
    grazing_start_deg=89.0,
    grazing_full_deg=90.0,
)


def _hash(scene) -> str:
    digest = hashlib.sha256()
    digest.update(scene.depth_mm.tobytes())
    digest.update(scene.instances.tobytes())
    for obj in scene.objects:
        digest.update(np.round(obj.rotation, 9).tobytes())
        digest.update(np.round(obj.translation, 9).tobytes())
        digest.update(obj.model_name.encode())
        digest.update(bytes([int(obj.handle_visible)]))
    return digest.hexdigest()[:16]


def _backproject(depth_mm: np.ndarray, mask: np.ndarray, K: np.ndarray) -> np.ndarray:
    v, u = np.nonzero(mask & (depth_mm > 0))
    z = depth_mm[v, u].astype(np.float64) / 1000.0
    return np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)


def _disc(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def _grow(mask: np.ndarray, radius: int) -> np.ndarray:
    return cv2.dilate(mask.astype(np.uint8), _disc(radius)).astype(bool)


def _shrink(mask: np.ndarray, radius: int) -> np.ndarray:
    return cv2.erode(mask.astype(np.uint8), _disc(radius)).astype(bool)


# --------------------------------------------------------------------------------------------
# Defaults are unchanged
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("seed", "config", "expected"),
    [
        # Hashes of the depth, labels and ground truth computed before the effects existed.
        (3, SceneConfig(), "257bc08175266bcc"),
        (91000, SceneConfig(split="test"), "edc3c1de2981e381"),
        (7, SceneConfig(mask_morph_px=(-2, 2)), "b9f752781018fe4c"),
    ],
)
def test_default_scenes_are_unchanged(seed: int, config: SceneConfig, expected: str):
    assert _hash(generate_scene(seed, config)) == expected


def test_mask_errors_leave_depth_and_ground_truth_alone():
    base = generate_scene(5)
    errors = generate_scene(5, EFFECTS["masks"](SceneConfig()))
    np.testing.assert_array_equal(base.depth_mm, errors.depth_mm)
    np.testing.assert_array_equal(base.instances, errors.exact_instances)
    by_label = {o.instance_label: o for o in base.objects}
    for obj in errors.objects:
        np.testing.assert_array_equal(obj.rotation, by_label[obj.instance_label].rotation)
        assert obj.handle_visible == by_label[obj.instance_label].handle_visible


# --------------------------------------------------------------------------------------------
# Mask errors
# --------------------------------------------------------------------------------------------


def _perturbed_scenes(config: MaskErrorConfig, count: int, base: SceneConfig = CLEAN):
    """The first ``count`` scenes (seeds 0, 1, ...) with labelled objects."""
    scenes = []
    for seed in range(4 * count + 4):
        scene = generate_scene(seed, dataclasses.replace(base, mask_errors=config))
        assert scene.exact_instances is not None
        if scene.objects:
            scenes.append(scene)
        if len(scenes) == count:
            return scenes
    raise AssertionError("too few scenes with objects")


def test_dilation_stays_in_its_band_and_leaks_onto_table_and_neighbours():
    config = MaskErrorConfig(dilate_probability=1.0, dilate_px=(2, 4))
    leaked_table = leaked_neighbour = False
    for scene in _perturbed_scenes(config, 6):
        exact = scene.exact_instances
        for obj in scene.objects:
            radius = obj.mask_perturbation.morph_px
            assert 2 <= radius <= 4
            mask = scene.instances == obj.instance_label
            assert not (mask & ~_grow(exact == obj.instance_label, radius)).any()
            outside = mask & (exact != obj.instance_label)
            leaked_table |= bool((outside & (exact == 0) & (scene.depth_mm > 0)).any())
            leaked_neighbour |= bool((outside & (exact != 0)).any())
    assert leaked_table and leaked_neighbour


def test_erosion_is_a_subset_of_the_exact_mask():
    config = MaskErrorConfig(erode_probability=1.0, erode_px=(1, 3))
    for scene in _perturbed_scenes(config, 3):
        for obj in scene.objects:
            mask = scene.instances == obj.instance_label
            exact = scene.exact_instances == obj.instance_label
            assert obj.mask_perturbation.morph_px < 0
            assert not (mask & ~exact).any()
            assert mask.sum() < exact.sum()
            np.testing.assert_array_equal(mask, _shrink(exact, -obj.mask_perturbation.morph_px))


def test_shift_moves_the_mask_by_the_drawn_offset():
    config = MaskErrorConfig(shift_probability=1.0, shift_px=3)
    for scene in _perturbed_scenes(config, 4, ONE):
        (obj,) = scene.objects
        du, dv = obj.mask_perturbation.shift_px
        assert (du, dv) != (0, 0) and max(abs(du), abs(dv)) <= 3
        exact = scene.exact_instances == obj.instance_label
        expected = np.zeros_like(exact)
        rows, cols = np.nonzero(exact)
        inside = (rows + dv >= 0) & (rows + dv < exact.shape[0])
        inside &= (cols + du >= 0) & (cols + du < exact.shape[1])
        expected[rows[inside] + dv, cols[inside] + du] = True
        np.testing.assert_array_equal(scene.instances == obj.instance_label, expected)


def test_ragged_edges_stay_in_their_band():
    config = MaskErrorConfig(ragged_probability=1.0, ragged_px=2)
    for scene in _perturbed_scenes(config, 3, ONE):
        (obj,) = scene.objects
        mask = scene.instances == obj.instance_label
        exact = scene.exact_instances == obj.instance_label
        assert obj.mask_perturbation.ragged_px == 2
        assert not (mask & ~_grow(exact, 2)).any()
        assert not (_shrink(exact, 2) & ~mask).any()
        assert (mask != exact).sum() > 10  # the outline did change


def test_straight_cut_removes_one_half_plane():
    config = MaskErrorConfig(cut_probability=1.0, cut_fraction=(0.2, 0.3))
    for scene in _perturbed_scenes(config, 4, ONE):
        (obj,) = scene.objects
        nu, nv, offset = obj.mask_perturbation.cut
        assert nu**2 + nv**2 == pytest.approx(1.0)
        exact = scene.exact_instances == obj.instance_label
        v, u = np.mgrid[0 : exact.shape[0], 0 : exact.shape[1]]
        expected = exact & ~(nu * u + nv * v > offset)
        np.testing.assert_array_equal(scene.instances == obj.instance_label, expected)
        assert 0.15 < 1.0 - expected.sum() / exact.sum() < 0.35


def test_bad_mask_error_configs_raise():
    for bad in (
        MaskErrorConfig(dilate_probability=0.7, erode_probability=0.6),
        MaskErrorConfig(shift_probability=1.5),
        MaskErrorConfig(cut_probability=0.1, cut_fraction=(0.5, 1.0)),
    ):
        with pytest.raises(SynthError):
            generate_scene(0, dataclasses.replace(CLEAN, mask_errors=bad))


# --------------------------------------------------------------------------------------------
# Sensor effects
# --------------------------------------------------------------------------------------------


def test_flying_pixels_lie_between_the_depths_they_mix():
    depth = np.full((40, 60), 0.6)
    depth[:, 30:] = 1.4
    depth[10:20, 10:20] = 0.0  # no surface: never mixed
    config = dataclasses.replace(
        QUIET, sigma_base_m=0.0, sigma_quadratic_m=0.0, flying_pixel_probability=0.7
    )
    depth_mm, masks = apply_sensor_noise_details(
        depth, np.ones_like(depth), np.random.default_rng(3), config
    )
    near, far = flying_pixel_range(depth)
    assert masks.flying.sum() > 0.5 * 2 * 40  # most of the two columns at the step
    assert not (masks.flying & (np.abs(np.arange(60) - 29.5) > 1)[None, :]).any()
    z = depth_mm[masks.flying].astype(np.float64)
    assert (z >= np.rint(near[masks.flying] * 1000) - 0.5).all()
    assert (z <= np.rint(far[masks.flying] * 1000) + 0.5).all()
    assert ((z > 650) & (z < 1350)).any()  # really in between, not one of the two sides
    untouched = ~masks.flying & (depth > 0)
    np.testing.assert_array_equal(depth_mm[untouched], np.rint(depth[untouched] * 1000))
    assert (depth_mm[depth == 0] == 0).all()


def test_blob_holes_are_zero_and_only_there():
    depth = np.full((240, 320), 0.9)
    config = dataclasses.replace(QUIET, blob_holes_per_megapixel=60.0, blob_radius_px=(6, 20))
    depth_mm, masks = apply_sensor_noise_details(
        depth, np.ones_like(depth), np.random.default_rng(5), config
    )
    assert masks.blob_holes.sum() > 200
    assert (depth_mm[masks.blob_holes] == 0).all()
    assert (depth_mm[~masks.blob_holes] > 0).all()


def test_blob_holes_are_irregular():
    blob = blob_hole_mask((101, 101), 1, (40, 40), np.random.default_rng(2))
    count, _ = cv2.connectedComponents(blob.astype(np.uint8))
    disc = np.zeros((101, 101), np.uint8)
    rows, cols = np.nonzero(blob)
    cv2.circle(disc, (int(cols.mean()), int(rows.mean())), 28, 1, thickness=-1)
    assert blob.sum() > 500
    assert (blob != disc.astype(bool)).sum() > 0.1 * blob.sum()  # not a disc
    assert count >= 2  # at least the blob and the background


def test_stereo_noise_grows_with_z_squared_and_is_correlated():
    from gpv_pose_core.data.synth.sensor_noise import stereo_noise_config

    stereo = stereo_noise_config(QUIET)
    rng = np.random.default_rng(0)
    for z in (0.6, 1.5):
        depth = np.full((300, 300), z)
        noisy = apply_sensor_noise_details(depth, np.ones_like(depth), rng, stereo)[0]
        error = noisy[10:-10, 10:-10].astype(np.float64) / 1000.0 - z
        expected = (
            stereo.sigma_base_m + stereo.sigma_quadratic_m * (z - 0.4) ** 2
            + stereo.sigma_stereo_per_m2 * z**2
        )
        assert error.std() == pytest.approx(np.hypot(expected, 0.001 / np.sqrt(12)), rel=0.12)

    def lag_correlation(config: SensorNoiseConfig, lag: int) -> float:
        depth = np.full((300, 300), 1.0)
        noisy = apply_sensor_noise_details(depth, np.ones_like(depth), rng, config)[0]
        e = noisy[10:-10, 10:-10].astype(np.float64)
        e -= e.mean()
        return float((e[:, :-lag] * e[:, lag:]).mean() / e.var())

    assert lag_correlation(stereo, 3) > 0.4
    assert lag_correlation(QUIET, 3) < 0.05


# --------------------------------------------------------------------------------------------
# Tilt, occluders, handles
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tilted_objects_fit_their_posed_boxes(seed: int):
    config = dataclasses.replace(CLEAN, tilt_max_deg=20.0)
    scene = generate_scene(seed, config)
    up_cam = scene.camera_to_world[:3, :3].T @ np.array([0.0, 1.0, 0.0])
    world_to_cam = scene.camera_to_world[:3, :3].T
    cam_in_world = scene.camera_to_world[:3, 3]
    for obj in scene.objects:
        # Tilt = angle between the object's y axis and the table normal.
        angle = np.degrees(np.arccos(np.clip(obj.rotation[:, 1] @ up_cam, -1, 1)))
        assert angle == pytest.approx(obj.tilt_deg, abs=1e-6)
        assert 0.0 <= obj.tilt_deg <= 20.0
        points = _backproject(scene.depth_mm, scene.instances == obj.instance_label, scene.K)
        local = (points - obj.translation) @ obj.rotation
        assert (np.abs(local) - obj.size / 2.0).max() < 0.0015, obj.model_name
        # Resting on the table: the lowest model point is at y = 0 in the world.
        model = obj.model_points_m.astype(np.float64) @ obj.rotation.T + obj.translation
        world = model @ world_to_cam + cam_in_world
        assert world[:, 1].min() == pytest.approx(0.0, abs=2e-3)
    assert max(o.tilt_deg for o in scene.objects) > 3.0


def test_occluders_hide_parts_of_objects_but_keep_the_ground_truth():
    config = dataclasses.replace(CLEAN, occluder_probability=1.0)
    hidden = 0
    for seed in range(4):
        base, occluded = generate_scene(seed, CLEAN), generate_scene(seed, config)
        exact = {o.model_name: o for o in base.objects}
        for obj in occluded.objects:
            if obj.model_name not in exact:
                continue
            ref = exact[obj.model_name]
            assert obj.visible_pixels <= ref.visible_pixels
            hidden += ref.visible_pixels - obj.visible_pixels
            np.testing.assert_allclose(obj.translation, ref.translation, atol=1e-12)
            points = _backproject(
                occluded.depth_mm, occluded.instances == obj.instance_label, occluded.K
            )
            local = (points - obj.translation) @ obj.rotation
            assert (np.abs(local) - obj.size / 2.0).max() < 0.0015
    assert hidden > 2000


def _mug_layout(camera_xyz, rotation=np.eye(3), occluder=None) -> SceneLayout:
    """One mug (handle along world +x for the identity rotation) on a table at the origin."""
    shape = make_shape(6, np.random.default_rng(4), "test")
    vertices = np.asarray(shape.mesh.vertices)
    centre = np.array([0.0, -(vertices @ rotation.T)[:, 1].min(), 0.0])
    table = trimesh.creation.box(extents=(1.5, 0.03, 1.5))
    table.apply_translation((0.0, -0.015, 0.0))
    clutter = [table] + ([occluder] if occluder is not None else [])
    position = np.asarray(camera_xyz, dtype=np.float64)
    return SceneLayout(
        camera_to_world=_look_at(position, centre.copy(), 0.0),
        camera_position=position,
        camera=camera_preset("real275"),
        shapes=[shape],
        poses=[(rotation, centre)],
        clutter=clutter,
    )


@pytest.mark.parametrize(
    ("camera_xyz", "tilt_deg", "blocked", "visible"),
    [
        ((0.6, 0.2, 0.05), 0.0, False, True),  # handle toward the camera
        ((-0.6, 0.15, 0.0), 0.0, False, False),  # handle behind the body
        ((0.6, 0.2, 0.05), 15.0, False, True),  # tilted, handle still toward the camera
        ((-0.6, 0.15, 0.0), 15.0, False, False),  # tilted, still behind
        ((0.6, 0.2, 0.05), 0.0, True, False),  # a board between the camera and the handle
    ],
)
def test_handle_visibility_of_hand_made_mug_scenes(camera_xyz, tilt_deg, blocked, visible):
    rotation = trimesh.transformations.rotation_matrix(np.deg2rad(tilt_deg), (0, 0, 1))[:3, :3]
    occluder = None
    if blocked:
        occluder = trimesh.creation.box(extents=(0.01, 0.4, 0.5))
        occluder.apply_translation((0.2, 0.2, 0.0))
    layout = _mug_layout(camera_xyz, rotation, occluder)
    config = dataclasses.replace(CLEAN, min_visible_pixels=1)
    scene = render_layout(layout, config, np.random.default_rng(0))
    if blocked:
        assert not scene.objects or not scene.objects[0].handle_visible
        return
    (obj,) = scene.objects
    assert obj.handle_visible is visible
    assert obj.tilt_deg == 0.0  # the layout's own tilts list is empty
    assert obj.handle_pixels == _handle_pixels_of(layout)
    assert (obj.handle_pixels >= config.handle_min_pixels) is visible
    assert 0 <= obj.handle_pixels < obj.visible_pixels
    _, label = scene_label(scene)
    assert label["handle_visibility"].tolist() == [int(visible)]
    assert label["handle_pixels"].tolist() == [obj.handle_pixels]


def _handle_pixels_of(layout: SceneLayout) -> int:
    """Pixels whose first hit is a handle triangle of the layout's one mug (own ray cast)."""
    (shape,), ((rotation, centre),) = layout.shapes, layout.poses
    world_to_cam = layout.camera_to_world.T
    meshes = [trimesh.Trimesh(np.asarray(shape.mesh.vertices) @ rotation.T + centre,
                              shape.mesh.faces, process=False), *layout.clutter]
    soup = trimesh.util.concatenate(
        [trimesh.Trimesh((np.asarray(m.vertices) - layout.camera_position) @ world_to_cam.T,
                         m.faces, process=False) for m in meshes])
    k = layout.camera.matrix()
    v, u = np.mgrid[0 : layout.camera.height, 0 : layout.camera.width]
    rays = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones(u.shape)],
                    axis=-1).reshape(-1, 3)
    intersector = RayMeshIntersector(soup, scale_to_box=False)
    first = intersector.intersects_first(np.zeros_like(rays), rays)
    first = first[first >= 0]
    is_handle = np.zeros(len(soup.faces), dtype=bool)
    is_handle[: len(shape.mesh.faces)] = shape.handle_faces
    return int(is_handle[first].sum())


# --------------------------------------------------------------------------------------------
# Cameras, presets, CLI
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(CAMERA_PRESETS))
def test_camera_presets_give_consistent_k_and_image_size(name: str):
    camera = camera_preset(name)
    scene = generate_scene(2, dataclasses.replace(CLEAN, camera_presets=(name,)))
    assert scene.camera_name == name
    assert scene.depth_mm.shape == scene.instances.shape == (camera.height, camera.width)
    np.testing.assert_array_equal(scene.K, camera.matrix())
    assert 0 < camera.cx < camera.width and 0 < camera.cy < camera.height
    hfov, vfov = camera.fov_deg()
    assert 50.0 < hfov < 100.0 and 35.0 < vfov < 80.0
    assert scene.objects


def test_cameras_are_drawn_per_scene_and_written_per_image(tmp_path):
    from gpv_pose_core.data.nocs import list_frames, load_frame

    config = dataclasses.replace(EFFECTS["cameras"](SceneConfig()), distractors_max=0)
    names = {generate_scene(seed, config).camera_name for seed in range(12)}
    assert len(names) >= 4
    write_nocs_dataset(tmp_path, "test", [0, 1, 2, 3], config, progress=False)
    assert json.loads((tmp_path / "camera.json").read_text())["per_image_camera"] is True
    for prefix, seed in zip(list_frames(tmp_path, "test"), [0, 1, 2, 3], strict=True):
        scene = generate_scene(seed, dataclasses.replace(config, split="test"))
        camera = json.loads((tmp_path / f"{prefix}_camera.json").read_text())
        assert camera["name"] == scene.camera_name
        frame = load_frame(tmp_path, prefix)
        np.testing.assert_allclose(frame.K, scene.K)
        assert frame.depth_mm.shape == (camera["height"], camera["width"])


def test_hard_preset_switches_every_effect_on():
    hard = hard_scene_config()
    assert hard.mask_errors.active and hard.occluder_probability > 0
    assert hard.tilt_max_deg == 20.0 and len(hard.camera_presets) == len(CAMERA_PRESETS)
    assert hard.noise.flying_pixel_probability > 0 and hard.noise.blob_holes_per_megapixel > 0
    assert hard.noise.sigma_stereo_per_m2 > 0 and hard.noise.correlated_scale_px > 0
    assert hard == apply_effects(SceneConfig(), EFFECTS)
    with pytest.raises(SynthError, match="unknown data effect"):
        apply_effects(SceneConfig(), ["fog"])
    scene = generate_scene(91000, dataclasses.replace(hard, split="test"))
    assert scene.objects and any(o.mask_perturbation is not None for o in scene.objects)


def test_cli_flags_build_the_configs():
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    base = SceneConfig()
    hard = _with_effects(base, parser.parse_args(["out", "--hard"]))
    assert hard == hard_scene_config(base)
    args = parser.parse_args(
        ["out", "--effect", "tilt", "blobs", "--cameras", "real275", "d455_640x480",
         "--occluders", "0.2"]
    )
    config = _with_effects(base, args)
    assert config.tilt_max_deg == 20.0 and config.noise.blob_holes_per_megapixel > 0
    assert config.camera_presets == ("real275", "d455_640x480")
    assert config.occluder_probability == 0.2 and not config.mask_errors.active
    assert _with_effects(base, parser.parse_args(["out"])) == base
    with pytest.raises(SynthError, match="unknown camera preset"):
        _with_effects(base, parser.parse_args(["out", "--cameras", "pinhole9000"]))


def test_mixed_split_renders_the_chosen_share_with_effects(tmp_path):
    from gpv_pose_core.data.nocs import load_frame

    plain = SceneConfig(objects_min=2, objects_max=2, distractors_max=0)
    effects = hard_scene_config(plain)
    seeds = list(range(30, 40))
    chosen = [s for s in seeds if scene_has_effects(s, 0.5)]
    assert 0 < len(chosen) < len(seeds)  # both kinds present for these seeds
    assert [scene_has_effects(s, 0.5) for s in seeds] == [scene_has_effects(s, 0.5) for s in seeds]
    assert all(scene_has_effects(s, 1.0) for s in seeds)
    assert not any(scene_has_effects(s, 0.0) for s in seeds)
    summary = write_nocs_dataset(tmp_path, "train", seeds, plain, progress=False,
                                 effects_config=effects, effects_fraction=0.5)
    meta = json.loads((tmp_path / "synth_train.json").read_text())
    assert meta["effects_seeds"] == chosen and meta["effects_fraction"] == 0.5
    assert json.loads((tmp_path / "camera.json").read_text())["per_image_camera"] is True
    for prefix, seed in zip(summary.prefixes, seeds, strict=True):
        expected = generate_scene(seed, dataclasses.replace(
            effects if seed in chosen else plain, split="train"))
        depth = cv2.imread(str(tmp_path / f"{prefix}_depth.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(depth, expected.depth_mm)
        frame = load_frame(tmp_path, prefix)  # every image has its own camera file
        np.testing.assert_allclose(frame.K, expected.K)


def test_mixed_split_fraction_is_checked(tmp_path):
    with pytest.raises(SynthError, match="effects_fraction"):
        write_nocs_dataset(tmp_path, "train", [1], SceneConfig(), progress=False,
                           effects_config=hard_scene_config(), effects_fraction=1.5)
    args = argparse.Namespace(out=str(tmp_path), train=1, test=0, seed=0, workers=1,
                              effects_fraction=-0.1)
    assert run(args) == 2
