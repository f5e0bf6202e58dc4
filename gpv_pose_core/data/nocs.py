"""Reader for NOCS-layout datasets (CAMERA25, REAL275 and our synthetic data).

Layout (the widely used preprocessed layout of SPD / GPV-Pose; our synthetic data writes the same):

- ``ROOT/camera.json`` with ``fx, fy, cx, cy, width, height`` (optional; when absent the CAMERA25
  intrinsics are used if the root path contains "CAMERA", else the REAL275 ones).
- Optional per image ``PREFIX_camera.json`` (same keys; our synthetic data writes it when the
  scenes draw their camera from several models): the camera of that image, preferred over
  ``ROOT/camera.json``.
- ``ROOT/train_list.txt`` / ``ROOT/test_list.txt``: one image prefix per line, relative to ROOT.
- Per image ``PREFIX_depth.png`` (uint16 millimetres), ``PREFIX_mask.png`` (uint8 instance id per
  pixel, 255 background; for 3-channel files the last channel, as the NOCS tools read it) and
  ``PREFIX_label.pkl`` (dict with ``instance_ids, class_ids, bboxes, scales, rotations,
  translations, model_list, handle_visibility`` and, in our synthetic data, ``sizes``).
- Without ``sizes``, the full box extents come from the normalised models in
  ``ROOT/obj_models/*.pkl`` (dict model name -> (P, 3) points) times the NOCS ``scales``; for the
  mug the x extent is twice the largest |x| (box centred on the cylinder, SPD convention).
  ``ROOT/obj_models/mug_meta.pkl`` (model name -> (T0 (3,), s0)) moves a mug's annotated pose to
  the cylinder centre when present.

Conventions: rotations map object to camera coordinates (column vectors), translations are in
metres in the camera optical frame (x right, y down, z forward), sizes are full extents in metres.

Pickles are untrusted: they are read with an unpickler that only builds numpy arrays, lists,
dicts and basic types.
"""

from __future__ import annotations

import io
import json
import os
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

__all__ = [
    "CAMERA25_K",
    "REAL275_K",
    "NocsDataError",
    "NocsFrame",
    "safe_load_pickle",
    "read_intrinsics",
    "read_frame_intrinsics",
    "list_frames",
    "load_frame",
    "load_detections",
    "load_object_models",
    "model_extents",
]

CAMERA25_K = np.array([[577.5, 0.0, 319.5], [0.0, 577.5, 239.5], [0.0, 0.0, 1.0]])
REAL275_K = np.array([[591.0125, 0.0, 322.525], [0.0, 590.16775, 244.11084], [0.0, 0.0, 1.0]])

MASK_BACKGROUND = 255
MUG_CLASS_ID = 6


class NocsDataError(ValueError):
    """A missing, unreadable or inconsistent file of a NOCS-layout dataset."""


# Globals a NOCS/SPD/DualPoseNet pickle may legitimately need: numpy array and scalar
# reconstruction (numpy 1.x and 2.x module names) and a few container types.
_ALLOWED_GLOBALS = {
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"),
    ("collections", "OrderedDict"),
    ("builtins", "set"),
    ("builtins", "frozenset"),
    ("builtins", "complex"),
    ("builtins", "bytearray"),
    ("_codecs", "encode"),
}


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _ALLOWED_GLOBALS:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(
            f"refusing to load {module}.{name}: only numpy arrays, lists, dicts and basic types "
            "are allowed in dataset pickles"
        )


def safe_load_pickle(path: str | os.PathLike[str]) -> Any:
    """Load a pickle that may only contain numpy arrays, lists, dicts and basic types.

    Raises:
        NocsDataError: the file is missing, corrupt, or needs other classes (the message names
            the file).
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise NocsDataError(f"cannot read {path}: {err.strerror or err}") from None
    try:
        return _RestrictedUnpickler(io.BytesIO(data), encoding="latin1").load()
    except Exception as err:  # noqa: BLE001 - any unpickling failure means a bad file
        raise NocsDataError(f"cannot unpickle {path}: {err}") from None


def read_intrinsics(root: str | os.PathLike[str]) -> np.ndarray:
    """Camera matrix (3, 3) float64 of a dataset root (pixels).

    Reads ``ROOT/camera.json`` when present; otherwise CAMERA25 intrinsics if the path contains
    "CAMERA", else REAL275.
    """
    root = Path(root)
    camera_file = root / "camera.json"
    if camera_file.exists():
        return _camera_matrix(camera_file)
    if "CAMERA" in str(root.resolve()):
        return CAMERA25_K.copy()
    return REAL275_K.copy()


def _camera_matrix(camera_file: Path) -> np.ndarray:
    try:
        cam = json.loads(camera_file.read_text())
        fx, fy, cx, cy = (float(cam[k]) for k in ("fx", "fy", "cx", "cy"))
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise NocsDataError(
            f"bad {camera_file}: {err!r}; it must be a JSON object with fx, fy, cx, cy"
        ) from None
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def read_frame_intrinsics(root: str | os.PathLike[str], prefix: str) -> np.ndarray:
    """Camera matrix (3, 3) float64 of one image (pixels): ``ROOT/PREFIX_camera.json`` when
    present, else :func:`read_intrinsics` of the root."""
    camera_file = Path(f"{Path(root) / prefix}_camera.json")
    if camera_file.exists():
        return _camera_matrix(camera_file)
    return read_intrinsics(root)


def list_frames(root: str | os.PathLike[str], split: str) -> list[str]:
    """Image prefixes of ``ROOT/{split}_list.txt`` (relative to ROOT), in file order."""
    list_file = Path(root) / f"{split}_list.txt"
    try:
        lines = list_file.read_text().splitlines()
    except OSError as err:
        raise NocsDataError(
            f"cannot read the frame list {list_file}: {err.strerror or err}; "
            f"expected one image prefix per line (split {split!r})"
        ) from None
    return [line.strip() for line in lines if line.strip()]


@dataclass
class NocsFrame:
    """One image of a NOCS-layout dataset with its ground truth (n objects).

    Attributes:
        prefix: image prefix relative to the root.
        depth_mm: (H, W) uint16 depth in millimetres (0 = no depth).
        mask: (H, W) uint8 instance ids, 255 = background.
        K: (3, 3) float64 camera matrix.
        class_ids: (n,) int64 NOCS category ids 1..6.
        instance_ids: (n,) int64 mask values of the objects.
        rotations: (n, 3, 3) float64 object -> camera rotations (scale removed).
        translations: (n, 3) float64 metres, camera optical frame.
        sizes: (n, 3) float64 full box extents in metres.
        handle_visibility: (n,) bool (True for everything but mugs with a hidden handle).
        model_list: model names, n entries.
        scales: (n,) float64 NOCS scales (box diagonal in metres).
    """

    prefix: str
    depth_mm: np.ndarray
    mask: np.ndarray
    K: np.ndarray
    class_ids: np.ndarray
    instance_ids: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray
    sizes: np.ndarray
    handle_visibility: np.ndarray
    model_list: list[str]
    scales: np.ndarray

    def panoptic_labels(self) -> np.ndarray:
        """(H, W) int32 label image: ``class_id * 1000 + instance_id`` per object, 0 background."""
        labels = np.zeros(self.mask.shape, dtype=np.int32)
        for class_id, instance_id in zip(self.class_ids, self.instance_ids, strict=True):
            labels[self.mask == instance_id] = int(class_id) * 1000 + int(instance_id)
        return labels

    def object_mask(self, index: int) -> np.ndarray:
        """(H, W) bool mask of object ``index`` (0-based position in the label lists)."""
        return self.mask == self.instance_ids[index]


def _read_png(path: Path, what: str) -> np.ndarray:
    if not path.exists():
        raise NocsDataError(f"missing {what} image {path}")
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise NocsDataError(f"cannot decode {what} image {path} (corrupt or not a PNG)")
    return image


def _read_depth(path: Path) -> np.ndarray:
    depth = _read_png(path, "depth")
    if depth.ndim == 3:
        # The NOCS tools store some depth maps as 3 channels: depth = ch1 * 256 + ch2.
        depth = depth[:, :, 1].astype(np.uint16) * 256 + depth[:, :, 2].astype(np.uint16)
    if depth.dtype != np.uint16:
        raise NocsDataError(f"depth image {path} has dtype {depth.dtype}; expected uint16 mm")
    return depth


def _read_mask(path: Path) -> np.ndarray:
    mask = _read_png(path, "mask")
    if mask.ndim == 3:
        mask = mask[:, :, 2]
    return np.ascontiguousarray(mask.astype(np.uint8))


_MODEL_CACHE: dict[str, dict[str, np.ndarray]] = {}


def load_object_models(root: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """All normalised models of ``ROOT/obj_models/*.pkl`` (name -> (P, 3) float32), cached.

    ``mug_meta.pkl`` is not a model file and is skipped. Returns {} when the folder is absent.
    """
    folder = Path(root) / "obj_models"
    key = str(folder.resolve())
    if key in _MODEL_CACHE:
        return _MODEL_CACHE[key]
    models: dict[str, np.ndarray] = {}
    if folder.is_dir():
        for file in sorted(folder.glob("*.pkl")):
            if file.name == "mug_meta.pkl":
                continue
            content = safe_load_pickle(file)
            if not isinstance(content, dict):
                raise NocsDataError(f"{file} must hold a dict model name -> (P, 3) points")
            for name, points in content.items():
                models[str(name)] = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    _MODEL_CACHE[key] = models
    return models


def _load_mug_meta(root: Path) -> dict[str, Any]:
    key = str((root / "obj_models" / "mug_meta.pkl").resolve())
    if key not in _MODEL_CACHE:
        path = Path(key)
        meta = safe_load_pickle(path) if path.exists() else {}
        _MODEL_CACHE[key] = meta if isinstance(meta, dict) else {}
    return _MODEL_CACHE[key]


def model_extents(points: np.ndarray, class_id: int) -> np.ndarray:
    """Full box extents (3,) of normalised model points (P, 3), in model units.

    For the mug the x extent is ``2 * max |x|`` (box centred on the cylinder with the handle
    inside); otherwise max - min per axis.
    """
    points = np.asarray(points, dtype=np.float64)
    extents = points.max(axis=0) - points.min(axis=0)
    if int(class_id) == MUG_CLASS_ID:
        extents[0] = 2.0 * np.abs(points[:, 0]).max()
    return extents


def _as_array(label: dict[str, Any], key: str, file: Path, n: int, shape: tuple[int, ...],
              dtype: type) -> np.ndarray:
    try:
        value: np.ndarray = np.asarray(label[key], dtype=dtype)
        return value.reshape((n, *shape))
    except KeyError:
        raise NocsDataError(f"{file} has no {key!r} entry") from None
    except (ValueError, TypeError) as err:
        raise NocsDataError(
            f"{file}: {key!r} cannot be read as {n} x {shape} numbers: {err}"
        ) from None


def load_frame(root: str | os.PathLike[str], prefix: str, *,
               K: np.ndarray | None = None) -> NocsFrame:
    """Load one image and its ground truth.

    Args:
        root: dataset root.
        prefix: image prefix relative to root (a line of the list file).
        K: camera matrix to use; when None, the image's own ``PREFIX_camera.json`` or else the
            root's (:func:`read_frame_intrinsics`). An explicit K wins over both.

    Raises:
        NocsDataError: a file is missing or corrupt, or the label is inconsistent.
    """
    root = Path(root)
    base = root / prefix
    label_file = Path(f"{base}_label.pkl")
    label = safe_load_pickle(label_file)
    if not isinstance(label, dict):
        raise NocsDataError(f"{label_file} must hold a dict, not {type(label).__name__}")
    depth = _read_depth(Path(f"{base}_depth.png"))
    mask = _read_mask(Path(f"{base}_mask.png"))
    if depth.shape != mask.shape:
        raise NocsDataError(
            f"{prefix}: depth {depth.shape} and mask {mask.shape} images differ in size"
        )
    try:
        class_ids = np.asarray(label["class_ids"], dtype=np.int64).reshape(-1)
        instance_ids = np.asarray(label["instance_ids"], dtype=np.int64).reshape(-1)
    except KeyError as err:
        raise NocsDataError(f"{label_file} has no {err.args[0]!r} entry") from None
    n = class_ids.shape[0]
    if instance_ids.shape[0] != n:
        raise NocsDataError(
            f"{label_file}: {instance_ids.shape[0]} instance_ids but {n} class_ids"
        )
    if n and (class_ids.min() < 1 or class_ids.max() > 6):
        raise NocsDataError(f"{label_file}: class_ids {class_ids.tolist()} outside 1..6")
    rotations = _as_array(label, "rotations", label_file, n, (3, 3), np.float64)
    translations = _as_array(label, "translations", label_file, n, (3,), np.float64)
    scales = _as_array(label, "scales", label_file, n, (), np.float64)
    model_list = [str(m) for m in label.get("model_list", [""] * n)]
    if len(model_list) != n:
        raise NocsDataError(f"{label_file}: {len(model_list)} model_list entries, {n} objects")
    if "handle_visibility" in label:
        handle = _as_array(label, "handle_visibility", label_file, n, (), np.int64) != 0
    else:
        handle = np.ones(n, dtype=bool)

    if "sizes" in label:
        sizes = _as_array(label, "sizes", label_file, n, (3,), np.float64)
    else:
        models = load_object_models(root)
        mug_meta = _load_mug_meta(root)
        sizes = np.zeros((n, 3))
        for i in range(n):
            name = model_list[i]
            if name not in models:
                raise NocsDataError(
                    f"{label_file}: no 'sizes' entry and model {name!r} is not in "
                    f"{root / 'obj_models'}/*.pkl; add the object models or the sizes"
                )
            scale = scales[i]
            if class_ids[i] == MUG_CLASS_ID and name in mug_meta:
                offset, factor = mug_meta[name][0], float(mug_meta[name][1])
                translations[i] = translations[i] - scale * rotations[i] @ np.asarray(offset)
                scale = scale / factor
                scales[i] = scale
            sizes[i] = model_extents(models[name], int(class_ids[i])) * scale
    return NocsFrame(
        prefix=prefix,
        depth_mm=depth,
        mask=mask,
        K=read_frame_intrinsics(root, prefix) if K is None else np.asarray(K, dtype=np.float64),
        class_ids=class_ids,
        instance_ids=instance_ids,
        rotations=rotations,
        translations=translations,
        sizes=sizes,
        handle_visibility=handle,
        model_list=model_list,
        scales=scales,
    )


def load_detections(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a DualPoseNet / SPD segmentation result pickle.

    Accepts the keys ``pred_class_ids, pred_scores, pred_masks`` (masks (H, W, m) as written by
    Mask R-CNN, or (m, H, W)).

    Returns:
        ``(class_ids (m,) int64, scores (m,) float64, masks (m, H, W) bool)``.

    Raises:
        NocsDataError: missing/corrupt file or missing keys (the message names the file).
    """
    path = Path(path)
    content = safe_load_pickle(path)
    if not isinstance(content, dict):
        raise NocsDataError(f"{path} must hold a dict, not {type(content).__name__}")
    try:
        class_ids = np.asarray(content["pred_class_ids"], dtype=np.int64).reshape(-1)
        scores = np.asarray(content["pred_scores"], dtype=np.float64).reshape(-1)
        masks = np.asarray(content["pred_masks"]).astype(bool)
    except KeyError as err:
        raise NocsDataError(
            f"{path} has no {err.args[0]!r} entry; expected pred_class_ids, pred_scores, "
            "pred_masks"
        ) from None
    m = class_ids.shape[0]
    if scores.shape[0] != m:
        raise NocsDataError(f"{path}: {m} pred_class_ids but {scores.shape[0]} pred_scores")
    if masks.ndim != 3:
        raise NocsDataError(f"{path}: pred_masks must be 3-D, got shape {masks.shape}")
    if masks.shape[0] != m and masks.shape[2] == m:
        masks = np.moveaxis(masks, 2, 0)
    elif masks.shape[0] != m:
        raise NocsDataError(f"{path}: pred_masks shape {masks.shape} does not hold {m} masks")
    return class_ids, scores, np.ascontiguousarray(masks)
