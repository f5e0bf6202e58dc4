"""Write synthetic scenes in the NOCS dataset layout (read by :mod:`gpv_pose_core.data.nocs`).

Layout written under ROOT (contract 7):

- ``camera.json``: {"fx", "fy", "cx", "cy", "width", "height"} of the scenes. When the config
  draws cameras per scene (``SceneConfig.camera_presets``) it also says ``"per_image_camera":
  true`` and each image has ``PREFIX_camera.json`` ({"name", "fx", "fy", "cx", "cy", "width",
  "height"}), which :func:`gpv_pose_core.data.nocs.load_frame` prefers.
- ``{split}_list.txt``: one image prefix per line, ``{split}/scene_XXXX/YYYY`` (100 images per
  scene folder, numbered by the position of the seed in ``seeds``).
- Per image: ``PREFIX_depth.png`` (uint16 mm), ``PREFIX_mask.png`` (uint8 instance id per pixel,
  1..n in label order, 255 = background) and ``PREFIX_label.pkl`` (dict: ``instance_ids`` list of
  int, ``class_ids`` list of int 1..6, ``bboxes`` (n, 4) int32 ``[y1, x1, y2, x2]`` of the mask
  with y2, x2 exclusive, ``scales`` (n,) float32 box diagonal in metres, ``rotations`` (n, 3, 3)
  float32 object -> camera, ``translations`` (n, 3) float32 metres, ``model_list`` list of str,
  ``handle_visibility`` (n,) int32, ``sizes`` (n, 3) float32 full extents in metres,
  ``handle_pixels`` (n,) int32 rendered handle pixels of each mug, 0 for the other categories).
- ``obj_models/{split}.pkl``: dict model name -> (P, 3) float32 surface points normalised as
  NOCS does (divided by the box diagonal, so extents * scale = size in metres).
- ``synth_{split}.json``: the seeds and scene configuration that made the split.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import pickle
import time
from collections.abc import Iterable, Iterator
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from gpv_pose_core.data.synth.scene import SceneConfig, SyntheticScene, generate_scene
from gpv_pose_core.data.synth.shapes import SPLITS, SynthError

__all__ = [
    "MASK_BACKGROUND",
    "WriteSummary",
    "image_prefix",
    "scene_has_effects",
    "scene_label",
    "write_nocs_dataset",
]

MASK_BACKGROUND = 255


@dataclasses.dataclass(frozen=True)
class WriteSummary:
    """What :func:`write_nocs_dataset` wrote.

    Attributes:
        prefixes: the image prefixes, in seed order.
        objects: total number of labelled objects.
        models: number of distinct models in ``obj_models/{split}.pkl``.
        seconds: wall-clock time of the whole call.
    """

    prefixes: list[str]
    objects: int
    models: int
    seconds: float

    @property
    def scenes_per_second(self) -> float:
        """Throughput of the call (scenes / s)."""
        return len(self.prefixes) / self.seconds if self.seconds > 0 else float("inf")


def image_prefix(split: str, index: int) -> str:
    """Prefix of the ``index``-th image of a split, e.g. ``train/scene_0001/0023``."""
    return f"{split}/scene_{index // 100:04d}/{index % 100:04d}"


def scene_label(scene: SyntheticScene) -> tuple[np.ndarray, dict]:
    """The NOCS mask image (H, W) uint8 and the label dict of a scene (see the module doc)."""
    mask = np.full(scene.instances.shape, MASK_BACKGROUND, dtype=np.uint8)
    instance_ids, bboxes = [], []
    for number, obj in enumerate(scene.objects, start=1):
        pixels = scene.instances == obj.instance_label
        mask[pixels] = number
        rows, cols = np.nonzero(pixels)
        instance_ids.append(number)
        bboxes.append([rows.min(), cols.min(), rows.max() + 1, cols.max() + 1])
    n = len(scene.objects)
    sizes = np.array([o.size for o in scene.objects], dtype=np.float32).reshape(n, 3)
    label = {
        "instance_ids": instance_ids,
        "class_ids": [int(o.category_id) for o in scene.objects],
        "bboxes": np.array(bboxes, dtype=np.int32).reshape(n, 4),
        "scales": np.linalg.norm(sizes, axis=1).astype(np.float32),
        "rotations": np.array([o.rotation for o in scene.objects], np.float32).reshape(n, 3, 3),
        "translations": np.array([o.translation for o in scene.objects], np.float32).reshape(n, 3),
        "model_list": [o.model_name for o in scene.objects],
        "handle_visibility": np.array([int(o.handle_visible) for o in scene.objects], np.int32),
        "sizes": sizes,
        "handle_pixels": np.array([o.handle_pixels for o in scene.objects], np.int32),
    }
    return mask, label


def _write_image(path: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image):
        raise SynthError(f"cannot write {path}: check that the folder is writable")


def scene_has_effects(seed: int, fraction: float) -> bool:
    """Whether the scene of ``seed`` gets the data effects in a split mixed at ``fraction``.

    A function of the seed alone (its own random stream, independent of the scene's), so a
    scene keeps its choice whatever the other seeds or the number of workers.
    """
    if fraction >= 1.0:
        return True
    return bool(np.random.default_rng([int(seed), 0x6D1C]).random() < fraction)


_Job = tuple[str, str, int, SceneConfig, bool]


def _write_one(job: _Job) -> tuple[str, int, dict[str, np.ndarray]]:
    """Render one scene and write its files; returns (prefix, objects, models)."""
    root, prefix, seed, config, per_image_camera = job
    scene = generate_scene(seed, config)
    base = Path(root) / prefix
    base.parent.mkdir(parents=True, exist_ok=True)
    mask, label = scene_label(scene)
    _write_image(Path(f"{base}_depth.png"), scene.depth_mm)
    _write_image(Path(f"{base}_mask.png"), mask)
    if per_image_camera:
        fx, fy, cx, cy = (float(v) for v in scene.K[[0, 1, 0, 1], [0, 1, 2, 2]])
        height, width = scene.depth_mm.shape
        camera = {"name": scene.camera_name, "fx": fx, "fy": fy, "cx": cx, "cy": cy,
                  "width": width, "height": height}
        Path(f"{base}_camera.json").write_text(json.dumps(camera) + "\n")
    with open(f"{base}_label.pkl", "wb") as f:
        pickle.dump(label, f, protocol=pickle.HIGHEST_PROTOCOL)
    models = {}
    for obj, scale in zip(scene.objects, label["scales"], strict=True):
        if obj.model_points_m is not None:
            models[obj.model_name] = (obj.model_points_m / scale).astype(np.float32)
    return prefix, len(scene.objects), models


def _write_camera(root: Path, config: SceneConfig) -> None:
    fx, fy, cx, cy = config.intrinsics
    camera = {
        "fx": fx,
        "fy": fy,
        "cx": cx,
        "cy": cy,
        "width": config.width,
        "height": config.height,
    }
    path = root / "camera.json"
    if path.exists():
        existing = json.loads(path.read_text())
        if any(abs(float(existing.get(k, np.nan)) - float(v)) > 1e-9 for k, v in camera.items()):
            raise SynthError(
                f"{path} holds other intrinsics ({existing}) than this config ({camera}); "
                "write to a new root or use the same intrinsics"
            )
        if bool(existing.get("per_image_camera", False)) != bool(config.camera_presets):
            raise SynthError(
                f"{path}: one split draws a camera per image and the other does not; "
                "write to a new root"
            )
        return
    content: dict[str, object] = dict(camera)
    if config.camera_presets:
        content["per_image_camera"] = True
    path.write_text(json.dumps(content, indent=2) + "\n")


def _results(
    jobs: list[_Job], workers: int
) -> Iterator[tuple[str, int, dict[str, np.ndarray]]]:
    if workers <= 1:
        yield from map(_write_one, jobs)
        return
    # spawn: workers start clean (no inherited Embree/OpenCV thread pools).
    context = multiprocessing.get_context("spawn")
    with context.Pool(workers) as pool:
        yield from pool.imap(
            _write_one, jobs, chunksize=max(1, min(8, len(jobs) // (4 * workers)))
        )


def write_nocs_dataset(
    root: str | os.PathLike[str],
    split: str,
    seeds: Iterable[int],
    config: SceneConfig | None = None,
    workers: int = 1,
    progress: bool = True,
    effects_config: SceneConfig | None = None,
    effects_fraction: float = 1.0,
) -> WriteSummary:
    """Generate one scene per seed and write the split in the NOCS layout.

    Args:
        root: dataset root folder (created if needed).
        split: "train" or "test": the list file name and the shape-parameter partition (it
            overrides ``config.split``).
        seeds: the scene seeds, in image order (must be distinct non-negative integers).
        config: scene parameters (defaults if None).
        workers: number of processes (1 = in this process).
        progress: show a tqdm progress bar.
        effects_config: with data effects on (see :mod:`~gpv_pose_core.data.synth.presets`):
            a mixed split, where each scene is rendered with this config with probability
            ``effects_fraction`` (decided by its seed, see :func:`scene_has_effects`) and with
            ``config`` otherwise. Every image then gets its own camera file when either config
            draws cameras per image.
        effects_fraction: share of the scenes rendered with ``effects_config``, in [0, 1].

    Returns:
        A :class:`WriteSummary`. ``{split}_list.txt`` and ``obj_models/{split}.pkl`` are
        replaced by this call's images and models.

    Raises:
        SynthError: unknown split, repeated or negative seeds, bad config, unwritable root.
    """
    if split not in SPLITS:
        raise SynthError(f"unknown split {split!r}: use one of {SPLITS}")
    seed_list = [int(s) for s in seeds]
    if len(set(seed_list)) != len(seed_list):
        raise SynthError("seeds repeat: give each image its own seed")
    if any(s < 0 for s in seed_list):
        raise SynthError("seeds must be non-negative integers")
    if workers < 1:
        raise SynthError(f"workers must be >= 1, got {workers}")
    if not 0.0 <= effects_fraction <= 1.0:
        raise SynthError(f"effects_fraction must lie in [0, 1], got {effects_fraction}")
    config = dataclasses.replace(config or SceneConfig(), split=split)
    config.validate()
    configs = [config] * len(seed_list)
    camera_config = config  # the root camera.json's intrinsics and per-image flag
    if effects_config is not None:
        effects_config = dataclasses.replace(effects_config, split=split)
        effects_config.validate()
        configs = [effects_config if scene_has_effects(s, effects_fraction) else config
                   for s in seed_list]
        if effects_config.camera_presets:
            camera_config = effects_config
    # one camera file per image in the whole split when any scene draws its camera
    per_image_camera = bool(camera_config.camera_presets)
    start = time.perf_counter()
    root = Path(root)
    try:
        (root / "obj_models").mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise SynthError(f"cannot create the dataset root {root}: {err}") from None
    _write_camera(root, camera_config)
    jobs = [(str(root), image_prefix(split, i), s, c, per_image_camera)
            for i, (s, c) in enumerate(zip(seed_list, configs, strict=True))]
    prefixes: list[str] = []
    models: dict[str, np.ndarray] = {}
    n_objects = 0
    bar = tqdm(total=len(jobs), desc=f"synth {split}", unit="scene", disable=not progress)
    with bar:
        for prefix, count, scene_models in _results(jobs, workers):
            prefixes.append(prefix)
            n_objects += count
            models.update(scene_models)
            bar.update(1)
            bar.set_postfix(objects=n_objects)
    (root / f"{split}_list.txt").write_text("".join(p + "\n" for p in prefixes))
    with open(root / "obj_models" / f"{split}.pkl", "wb") as f:
        pickle.dump(models, f, protocol=pickle.HIGHEST_PROTOCOL)
    meta: dict[str, object] = {"split": split, "seeds": seed_list,
                               "config": dataclasses.asdict(config)}
    if effects_config is not None:
        meta["effects_config"] = dataclasses.asdict(effects_config)
        meta["effects_fraction"] = effects_fraction
        meta["effects_seeds"] = [s for s, c in zip(seed_list, configs, strict=True)
                                 if c is effects_config]
    (root / f"synth_{split}.json").write_text(json.dumps(meta, indent=1) + "\n")
    return WriteSummary(prefixes, n_objects, len(models), time.perf_counter() - start)
