"""Random table-top scenes of NOCS objects, rendered to depth + panoptic labels.

World frame (internal): y up, the support plane (table top) is y = 0. Objects stand upright on it
with a random rotation about y; unlabelled clutter (distractors) stands among them. The camera
looks down at the scene centre from 0.4-1.2 m at 20-70 degrees elevation (REAL275-like).

Outputs are in the camera optical frame (x right, y down, z forward, metres):
``SceneObject.rotation`` maps object coordinates to camera coordinates and
``SceneObject.translation`` is the object's box centre (for the mug: the middle of its
cylinder, see :mod:`gpv_pose_core.data.synth.shapes`). Labels follow the panoptic convention
``category_id * 1000 + instance_number`` (instance numbers 1, 2, ... per category), 0 =
background, table and clutter.

Harder scenes (all off by default; a default config draws exactly the scenes it drew before
they existed): per-scene camera models from :mod:`gpv_pose_core.data.synth.cameras`
(``camera_presets``), objects tilted from upright (``tilt_max_deg``), occluders between the
camera and the objects (``occluder_probability``), segmenter-like mask errors (``mask_errors``,
see :mod:`gpv_pose_core.data.synth.mask_errors`) and the optional sensor effects of
:class:`SensorNoiseConfig`. Each of them draws from its own random stream (derived from the seed),
so switching one on leaves the draws of the others unchanged; tilt and occluders do move the
later placements (footprints change), camera presets change the image.
``presets.hard_scene_config`` switches them all on. Ground truth stays exact: poses, sizes and the
mug's handle visibility come from the rendered geometry, not from the perturbed masks.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import trimesh

from gpv_pose_core.categories import UnknownCategoryError, category_by_id
from gpv_pose_core.data.synth.cameras import CameraModel, camera_preset
from gpv_pose_core.data.synth.mask_errors import MaskErrorConfig, MaskPerturbation, perturb_masks
from gpv_pose_core.data.synth.render import render_scene
from gpv_pose_core.data.synth.scene_effects import (
    footprint_radius,
    make_occluder,
    resting_height,
    tilt_rotation,
)
from gpv_pose_core.data.synth.sensor_noise import SensorNoiseConfig, apply_sensor_noise
from gpv_pose_core.data.synth.shapes import (
    SPLITS,
    ShapeModel,
    SynthError,
    make_distractor,
    make_shape,
)

__all__ = [
    "REAL275_INTRINSICS",
    "SceneConfig",
    "SceneLayout",
    "SceneObject",
    "SyntheticScene",
    "generate_scene",
    "intrinsics_matrix",
    "render_layout",
]

REAL275_INTRINSICS = (591.0125, 590.16775, 322.525, 244.11084)  # fx, fy, cx, cy (640 x 480)


@dataclass(frozen=True)
class SceneConfig:
    """How scenes are drawn. Distances in metres, angles in degrees.

    Attributes:
        split: "train" or "test": which half of every shape parameter range objects use.
        width, height: image size in pixels.
        intrinsics: (fx, fy, cx, cy) in pixels (REAL275 by default).
        objects_min, objects_max: number of labelled objects drawn (inclusive range).
        categories: NOCS ids the objects are drawn from (uniformly, with repetition).
        distractors_min, distractors_max: number of unlabelled clutter objects.
        distance_m: camera distance to the scene centre (min, max).
        elevation_deg: angle of the viewing ray below the horizontal (min, max).
        roll_deg: maximum absolute camera roll.
        area_radius_m: radius of the disc objects are placed in (min, max), at 0.7 m distance;
            it shrinks proportionally for closer cameras so the objects stay in view.
        min_visible_pixels: objects with fewer rendered pixels are not labelled.
        handle_min_pixels: a mug's handle is "visible" when at least this many of its pixels
            are seen.
        mask_morph_px: (min, max) signed radius of a per-instance morphological change that
            mimics a segmenter: negative erodes, positive dilates (into background only).
            (0, 0) = exact masks.
        noise: the depth-sensor noise model.
        model_points: number of surface points of each model stored in ``SceneObject``
            (0 = none, else >= 7: the 6 extreme vertices plus surface samples).
        camera_presets: names of :data:`~gpv_pose_core.data.synth.cameras.CAMERA_PRESETS`; when
            given, each scene draws its camera (image size and intrinsics) uniformly from them
            and ``width``, ``height`` and ``intrinsics`` are not used. () = those fields.
        tilt_max_deg: objects are tilted from upright by up to this angle (degrees) about a
            random axis in the table plane and rest on their lowest point. 0 = upright.
        tilt_probability: share of the objects that are tilted when ``tilt_max_deg`` > 0.
        occluder_probability: chance per labelled object that an unlabelled post or plank
            stands between it and the camera (see ``scene_effects.make_occluder``).
        mask_errors: segmenter-like errors of the labelled masks (exact masks by default).
    """

    split: str = "train"
    width: int = 640
    height: int = 480
    intrinsics: tuple[float, float, float, float] = REAL275_INTRINSICS
    objects_min: int = 3
    objects_max: int = 6
    categories: tuple[int, ...] = (1, 2, 3, 4, 5, 6)
    distractors_min: int = 0
    distractors_max: int = 4
    distance_m: tuple[float, float] = (0.4, 1.2)
    elevation_deg: tuple[float, float] = (20.0, 70.0)
    roll_deg: float = 5.0
    area_radius_m: tuple[float, float] = (0.12, 0.3)
    min_visible_pixels: int = 50
    handle_min_pixels: int = 10
    mask_morph_px: tuple[int, int] = (0, 0)
    noise: SensorNoiseConfig = field(default_factory=SensorNoiseConfig)
    model_points: int = 1024
    camera_presets: tuple[str, ...] = ()
    tilt_max_deg: float = 0.0
    tilt_probability: float = 1.0
    occluder_probability: float = 0.0
    mask_errors: MaskErrorConfig = field(default_factory=MaskErrorConfig)

    def validate(self) -> None:
        """Raise :class:`SynthError` when a field is out of range."""
        if self.split not in SPLITS:
            raise SynthError(f"SceneConfig.split is {self.split!r}: use one of {SPLITS}")
        if not 1 <= self.objects_min <= self.objects_max:
            raise SynthError(
                f"need 1 <= objects_min <= objects_max, got {self.objects_min}, {self.objects_max}"
            )
        if not 0 <= self.distractors_min <= self.distractors_max:
            raise SynthError(
                f"need 0 <= distractors_min <= distractors_max, got {self.distractors_min}, "
                f"{self.distractors_max}"
            )
        if self.model_points != 0 and self.model_points < 7:
            raise SynthError(f"model_points is {self.model_points}: use 0 (none) or >= 7")
        if self.min_visible_pixels < 1:
            raise SynthError("min_visible_pixels must be >= 1 (a labelled object needs pixels)")
        if self.objects_max > 254:
            raise SynthError(f"objects_max {self.objects_max} > 254: NOCS masks are uint8")
        if not self.categories:
            raise SynthError("SceneConfig.categories is empty: give NOCS ids 1..6")
        for category_id in self.categories:
            try:
                category_by_id(category_id)
            except UnknownCategoryError as err:
                raise SynthError(f"SceneConfig.categories: {err}") from None
        if self.width < 8 or self.height < 8:
            raise SynthError(f"image size {self.width}x{self.height} is too small")
        if not 0 < self.distance_m[0] <= self.distance_m[1]:
            raise SynthError(f"distance_m {self.distance_m} must be 0 < min <= max")
        if self.mask_morph_px[0] > self.mask_morph_px[1]:
            raise SynthError(f"mask_morph_px {self.mask_morph_px} must be (min, max)")
        for name in self.camera_presets:
            camera_preset(name)
        if not 0.0 <= self.tilt_max_deg <= 60.0:
            raise SynthError(f"tilt_max_deg {self.tilt_max_deg} must be in [0, 60]")
        for name in ("tilt_probability", "occluder_probability"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise SynthError(f"{name} {getattr(self, name)} must be in [0, 1]")
        self.mask_errors.validate()
        self.noise.validate()


@dataclass
class SceneObject:
    """Ground truth of one labelled object (camera optical frame, metres).

    Attributes:
        category_id: NOCS id 1..6.
        instance_label: panoptic label ``category_id * 1000 + n`` used in ``instances``.
        rotation: (3, 3) float64, object -> camera.
        translation: (3,) float64 box centre in the camera frame, metres.
        size: (3,) float64 full box extents along the object's x, y, z, metres.
        handle_visible: mugs: whether handle pixels are seen; other categories: True.
        handle_pixels: mugs: rendered pixels of the handle seen from the camera (before any
            mask error; ``handle_visible`` is ``handle_pixels >= handle_min_pixels``); 0 for
            the other categories.
        model_name: unique name of the procedural model.
        visible_pixels: number of labelled pixels in the exact (unmorphed) mask.
        model_points_m: (P, 3) float32 surface samples in the object frame, metres (or None).
        tilt_deg: angle between the object's y axis and the table normal, degrees.
        mask_perturbation: the segmenter-like errors drawn for its mask (None = exact mask,
            ``SceneConfig.mask_errors`` off).
    """

    category_id: int
    instance_label: int
    rotation: np.ndarray
    translation: np.ndarray
    size: np.ndarray
    handle_visible: bool
    model_name: str
    visible_pixels: int = 0
    model_points_m: np.ndarray | None = None
    tilt_deg: float = 0.0
    mask_perturbation: MaskPerturbation | None = None
    handle_pixels: int = 0


@dataclass
class SyntheticScene:
    """One rendered scene.

    Attributes:
        depth_mm: (H, W) uint16 depth in millimetres, 0 = no measurement.
        instances: (H, W) int32 panoptic labels (``category_id * 1000 + n``, 0 = none).
        K: (3, 3) float64 intrinsics.
        objects: the labelled objects, in label order.
        seed: the seed it was made from.
        split: "train" or "test".
        camera_to_world: (4, 4) float64 pose of the camera in the internal world frame
            (y up, table top at y = 0).
        camera_name: the camera preset the scene was drawn with ("" = the config's own
            ``width``, ``height`` and ``intrinsics``).
        exact_instances: (H, W) int32 labels before mask errors (None when they are off).
    """

    depth_mm: np.ndarray
    instances: np.ndarray
    K: np.ndarray
    objects: list[SceneObject]
    seed: int = 0
    split: str = "train"
    camera_to_world: np.ndarray = field(default_factory=lambda: np.eye(4))
    camera_name: str = ""
    exact_instances: np.ndarray | None = None


@dataclass
class SceneLayout:
    """A scene before rendering, in the internal world frame (y up, table top y = 0, metres).

    Attributes:
        camera_to_world: (3, 3) camera -> world rotation (columns: optical x, y, z in world).
        camera_position: (3,) camera centre in the world frame.
        camera: the camera model (image size and intrinsics).
        shapes: the labelled objects' models (canonical frames).
        poses: per shape (rotation (3, 3) object -> world, position (3,) of the box centre).
        clutter: unlabelled meshes already in the world frame (distractors, occluders, table).
        tilts_deg: per shape, the tilt from upright in degrees.
    """

    camera_to_world: np.ndarray
    camera_position: np.ndarray
    camera: CameraModel
    shapes: list[ShapeModel]
    poses: list[tuple[np.ndarray, np.ndarray]]
    clutter: list[trimesh.Trimesh]
    tilts_deg: list[float] = field(default_factory=list)


def intrinsics_matrix(intrinsics: tuple[float, float, float, float]) -> np.ndarray:
    """(3, 3) float64 K from (fx, fy, cx, cy)."""
    fx, fy, cx, cy = intrinsics
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _look_at(position: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    """Camera -> world rotation (columns = optical x right, y down, z forward in world)."""
    z = target - position
    z /= np.linalg.norm(z)
    x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    return np.stack([x, y, z], axis=1)


def _place(
    rng: np.random.Generator,
    radius_m: float,
    footprint_m: float,
    placed: list[tuple[float, float, float]],
    tries: int = 40,
) -> tuple[float, float] | None:
    """A position (x, z) in the disc not overlapping the placed footprints, or None."""
    for _ in range(tries):
        r = radius_m * np.sqrt(rng.uniform())
        phi = rng.uniform(0.0, 2.0 * np.pi)
        x, z = r * np.cos(phi), r * np.sin(phi)
        if all(np.hypot(x - px, z - pz) > footprint_m + pr + 0.005 for px, pz, pr in placed):
            return float(x), float(z)
    return None


def _table_meshes(
    rng: np.random.Generator, reach_m: float, camera_azimuth: float
) -> list[trimesh.Trimesh]:
    """Table top (top face at y = 0, 3 cm thick), a floor below it and, half the time, a wall.

    The top has a random extent, offset and rotation but always covers the disc of radius
    ``reach_m`` around the origin where the objects stand.
    """
    offset = rng.uniform(-0.2, 0.2, size=2)
    half = np.maximum(rng.uniform([0.45, 0.35], [0.9, 0.6]), reach_m + np.abs(offset).max() + 0.02)
    table = trimesh.creation.box(extents=(2.0 * half[0], 0.03, 2.0 * half[1]))
    table.apply_translation((offset[0], -0.015, offset[1]))
    yaw = trimesh.transformations.rotation_matrix(rng.uniform(0, np.pi), (0, 1, 0))
    table.apply_transform(yaw)
    floor = trimesh.creation.box(extents=(8.0, 0.01, 8.0))
    floor.apply_translation((0.0, -rng.uniform(0.7, 0.8), 0.0))
    meshes = [table, floor]
    if rng.uniform() < 0.5:
        # A wall 0.3-1.5 m beyond the objects' reach, on the side away from the camera.
        wall = trimesh.creation.box(extents=(6.0, 3.0, 0.02))
        wall.apply_translation((0.0, 0.5, -(reach_m + rng.uniform(0.3, 1.5))))
        wall.apply_transform(
            trimesh.transformations.rotation_matrix(
                camera_azimuth + rng.uniform(-0.8, 0.8), (0, 1, 0)
            )
        )
        meshes.append(wall)
    return meshes


def _morph_masks(
    instances: np.ndarray, labels: list[int], rng: np.random.Generator, morph: tuple[int, int]
) -> np.ndarray:
    """Erode or dilate each instance by a random signed radius (dilation only into label 0)."""
    out = instances.copy()
    for label in labels:
        radius = int(rng.integers(morph[0], morph[1] + 1))
        if radius == 0:
            continue
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * abs(radius) + 1,) * 2)
        mask = (instances == label).astype(np.uint8)
        if radius < 0:
            eroded = cv2.erode(mask, kernel).astype(bool)
            out[(instances == label) & ~eroded] = 0
        else:
            grown = cv2.dilate(mask, kernel).astype(bool)
            out[grown & (out == 0)] = label
    return out


def _model_points(
    mesh: trimesh.Trimesh, count: int, rng: np.random.Generator
) -> np.ndarray | None:
    """(count, 3) float32 surface samples (object frame, metres) including the 6 extreme
    vertices along +-x, +-y, +-z, so the samples span the model's exact box; None if count < 7."""
    if count < 7:
        return None
    vertices = np.asarray(mesh.vertices)
    extremes = vertices[np.concatenate([vertices.argmin(0), vertices.argmax(0)])]
    sampled, _ = trimesh.sample.sample_surface(
        mesh, count - len(extremes), seed=int(rng.integers(0, 2**31))
    )
    return np.concatenate([np.asarray(sampled), extremes]).astype(np.float32)


def _effect_rng(seed: int, split: str, stream: int) -> np.random.Generator:
    """The random stream of one optional effect (0 camera, 1 tilt, 2 occluders, 3 masks)."""
    return np.random.default_rng(
        np.random.SeedSequence([int(seed), SPLITS.index(split), 1, stream])
    )


def _config_camera(config: SceneConfig) -> CameraModel:
    return CameraModel("", config.width, config.height, *config.intrinsics)


def generate_scene(seed: int, config: SceneConfig | None = None) -> SyntheticScene:
    """Generate one random scene; a deterministic function of ``(seed, config)``.

    Args:
        seed: non-negative integer. The split is mixed into the random state, so the same seed
            gives different scenes in "train" and "test".
        config: scene parameters (defaults if None).

    Returns:
        A :class:`SyntheticScene` (depth in mm, panoptic labels, K, ground truth).

    Raises:
        SynthError: negative seed or invalid config.
    """
    config = config or SceneConfig()
    config.validate()
    if int(seed) < 0:
        raise SynthError(f"seed must be a non-negative integer, got {seed}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), SPLITS.index(config.split)]))
    camera = _config_camera(config)
    if config.camera_presets:
        camera_rng = _effect_rng(seed, config.split, 0)
        names = config.camera_presets
        camera = camera_preset(names[int(camera_rng.integers(0, len(names)))])
    tilt_rng = _effect_rng(seed, config.split, 1) if config.tilt_max_deg > 0 else None
    occluder_rng = _effect_rng(seed, config.split, 2) if config.occluder_probability > 0 else None

    # Camera.
    distance = rng.uniform(*config.distance_m)
    elevation = np.deg2rad(rng.uniform(*config.elevation_deg))
    azimuth = rng.uniform(0.0, 2.0 * np.pi)
    roll = np.deg2rad(rng.uniform(-config.roll_deg, config.roll_deg))
    target = np.array([rng.normal(0.0, 0.03), rng.uniform(0.0, 0.06), rng.normal(0.0, 0.03)])
    position = target + distance * np.array(
        [
            np.cos(elevation) * np.sin(azimuth),
            np.sin(elevation),
            np.cos(elevation) * np.cos(azimuth),
        ]
    )
    cam_to_world = _look_at(position, target, roll)

    # Objects and clutter on the table.
    area = rng.uniform(*config.area_radius_m) * min(1.0, distance / 0.7)
    n_objects = int(rng.integers(config.objects_min, config.objects_max + 1))
    categories = rng.choice(np.asarray(config.categories), size=n_objects)
    placed: list[tuple[float, float, float]] = []
    shapes: list[ShapeModel] = []
    poses: list[tuple[np.ndarray, np.ndarray]] = []
    tilts: list[float] = []
    for category_id in categories:
        shape = make_shape(int(category_id), rng, config.split)
        yaw = rng.uniform(0.0, 2.0 * np.pi)
        rotation = _rot_y(yaw)
        tilt_deg = 0.0
        if tilt_rng is not None and tilt_rng.uniform() < config.tilt_probability:
            tilt, tilt_deg = tilt_rotation(tilt_rng, config.tilt_max_deg)
            rotation = tilt @ rotation
            vertices = np.asarray(shape.mesh.vertices)
            footprint = footprint_radius(vertices, rotation)
            height = resting_height(vertices, rotation)
        else:
            footprint = 0.5 * float(np.hypot(shape.size_m[0], shape.size_m[2]))
            height = shape.size_m[1] / 2.0
        spot = None
        for grow in (1.0, 1.3, 1.7):
            spot = _place(rng, area * grow, footprint, placed, tries=20)
            if spot is not None:
                break
        if spot is None:
            continue
        centre = np.array([spot[0], height, spot[1]])
        if np.linalg.norm(centre - position) < footprint + 0.25:  # stay in sensor range
            continue
        placed.append((spot[0], spot[1], footprint))
        shapes.append(shape)
        poses.append((rotation, centre))
        tilts.append(tilt_deg)
    meshes: list[trimesh.Trimesh] = []
    n_distractors = int(rng.integers(config.distractors_min, config.distractors_max + 1))
    for _ in range(n_distractors):
        mesh = make_distractor(rng)
        extents = np.asarray(mesh.vertices).max(0) - np.asarray(mesh.vertices).min(0)
        footprint = 0.5 * float(np.hypot(extents[0], extents[2]))
        spot = _place(rng, area * 1.5, footprint, placed)
        if spot is None:
            continue
        placed.append((spot[0], spot[1], footprint))
        mesh.apply_transform(
            trimesh.transformations.rotation_matrix(rng.uniform(0, 6.3), (0, 1, 0))
        )
        mesh.apply_translation((spot[0], 0.0, spot[1]))
        meshes.append(mesh)
    if occluder_rng is not None:
        meshes += _occluders(occluder_rng, config, shapes, poses, placed, position)
    reach = max((float(np.hypot(x, z)) + r for x, z, r in placed), default=0.0)
    meshes += _table_meshes(rng, reach, azimuth)
    layout = SceneLayout(cam_to_world, position, camera, shapes, poses, meshes, tilts)
    mask_rng = _effect_rng(seed, config.split, 3) if config.mask_errors.active else None
    return render_layout(layout, config, rng, mask_rng, seed=int(seed))


def _occluders(
    rng: np.random.Generator,
    config: SceneConfig,
    shapes: list[ShapeModel],
    poses: list[tuple[np.ndarray, np.ndarray]],
    placed: list[tuple[float, float, float]],
    camera_position: np.ndarray,
) -> list[trimesh.Trimesh]:
    """Occluders in front of the objects (appends their footprints to ``placed``)."""
    meshes = []
    for shape, (rotation, centre) in zip(shapes, poses, strict=True):
        if rng.uniform() >= config.occluder_probability:
            continue
        vertices = np.asarray(shape.mesh.vertices)
        for _ in range(6):  # tries: it must not stand inside another object
            made = make_occluder(
                rng,
                (float(centre[0]), float(centre[2])),
                footprint_radius(vertices, rotation),
                float(centre[1]),
                camera_position,
            )
            if made is None:
                break
            mesh, (x, z, r) = made
            if all(np.hypot(x - px, z - pz) >= r + pr + 0.003 for px, pz, pr in placed):
                placed.append((x, z, r))
                meshes.append(mesh)
                break
    return meshes


def render_layout(
    layout: SceneLayout,
    config: SceneConfig,
    rng: np.random.Generator,
    mask_rng: np.random.Generator | None = None,
    seed: int = 0,
) -> SyntheticScene:
    """Render a layout: depth with sensor noise, labels, ground truth in the camera frame.

    Args:
        layout: the scene (world frame).
        config: labelling, masks, noise and model-point settings (its camera fields are not
            used: the layout's camera is).
        rng: random generator for model points, ``mask_morph_px`` and the sensor noise.
        mask_rng: random generator for ``config.mask_errors`` (None = exact masks).
        seed: recorded in the result.

    Returns:
        A :class:`SyntheticScene`.
    """
    camera = layout.camera
    K = camera.matrix()
    position = layout.camera_position
    shapes, poses = layout.shapes, layout.poses
    tilts = layout.tilts_deg or [0.0] * len(shapes)

    # One triangle soup in the camera frame; per-face owner (object index or -1) and handle flag.
    world_to_cam = layout.camera_to_world.T
    vertex_blocks, face_blocks, owner_blocks, handle_blocks = [], [], [], []
    offset = 0
    for index, (shape, (rot, centre)) in enumerate(zip(shapes, poses, strict=True)):
        world = np.asarray(shape.mesh.vertices) @ rot.T + centre
        vertex_blocks.append((world - position) @ world_to_cam.T)
        face_blocks.append(np.asarray(shape.mesh.faces) + offset)
        owner_blocks.append(np.full(len(shape.mesh.faces), index))
        handle_blocks.append(shape.handle_faces)
        offset += len(shape.mesh.vertices)
    for mesh in layout.clutter:
        vertex_blocks.append((np.asarray(mesh.vertices) - position) @ world_to_cam.T)
        face_blocks.append(np.asarray(mesh.faces) + offset)
        owner_blocks.append(np.full(len(mesh.faces), -1))
        handle_blocks.append(np.zeros(len(mesh.faces), dtype=bool))
        offset += len(mesh.vertices)
    render = render_scene(
        np.concatenate(vertex_blocks), np.concatenate(face_blocks), K, camera.width, camera.height
    )
    hit = render.face_index >= 0
    owner = np.where(hit, np.concatenate(owner_blocks)[render.face_index], -1)
    handle = hit & np.concatenate(handle_blocks)[render.face_index]

    # Labels for the objects that are seen well enough.
    pixel_counts = np.bincount(owner[owner >= 0], minlength=len(shapes))
    handle_counts = np.bincount(owner[handle], minlength=len(shapes))
    label_of_owner = np.zeros(len(shapes) + 1, dtype=np.int32)  # last entry: owner -1
    per_category: dict[int, int] = {}
    objects: list[SceneObject] = []
    for index, (shape, (rot, centre)) in enumerate(zip(shapes, poses, strict=True)):
        if pixel_counts[index] < config.min_visible_pixels:
            continue
        number = per_category.get(shape.category_id, 0) + 1
        per_category[shape.category_id] = number
        label = shape.category_id * 1000 + number
        label_of_owner[index] = label
        is_mug = shape.category_id == 6
        handle_pixels = int(handle_counts[index]) if is_mug else 0
        handle_visible = handle_pixels >= config.handle_min_pixels if is_mug else True
        points = _model_points(shape.mesh, config.model_points, rng)
        objects.append(
            SceneObject(
                category_id=shape.category_id,
                instance_label=label,
                rotation=world_to_cam @ rot,
                translation=world_to_cam @ (centre - position),
                size=shape.size_m.astype(np.float64),
                handle_visible=handle_visible,
                model_name=shape.name,
                visible_pixels=int(pixel_counts[index]),
                model_points_m=points,
                tilt_deg=float(tilts[index]),
                handle_pixels=handle_pixels,
            )
        )
    instances = label_of_owner[owner].astype(np.int32)
    if config.mask_morph_px != (0, 0):
        instances = _morph_masks(
            instances, [o.instance_label for o in objects], rng, config.mask_morph_px
        )
        present = set(np.unique(instances).tolist())
        for obj in objects:
            if obj.instance_label not in present:
                obj.visible_pixels = 0
        objects = [o for o in objects if o.instance_label in present]
    exact = None
    if mask_rng is not None:
        exact = instances
        instances, drawn = perturb_masks(
            instances, [o.instance_label for o in objects], mask_rng, config.mask_errors
        )
        present = set(np.unique(instances).tolist())
        for obj in objects:
            obj.mask_perturbation = drawn[obj.instance_label]
        objects = [o for o in objects if o.instance_label in present]
    depth_mm = apply_sensor_noise(render.depth_m, render.cos_incidence, rng, config.noise)
    cam_pose = np.eye(4)
    cam_pose[:3, :3] = layout.camera_to_world
    cam_pose[:3, 3] = position
    return SyntheticScene(
        depth_mm=depth_mm,
        instances=instances,
        K=K,
        objects=objects,
        seed=int(seed),
        split=config.split,
        camera_to_world=cam_pose,
        camera_name=camera.name,
        exact_instances=exact,
    )
