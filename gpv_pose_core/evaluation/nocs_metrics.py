"""The NOCS evaluation protocol: 3D IoU, pose errors, matching and average precision.

This reproduces the numbers of the benchmark's reference evaluation (hughw19/NOCS_CVPR2019
``utils.py``, the copy GPV-Pose uses is ``evaluation/eval_utils_v1.py``), written as vectorised
numpy. Conventions:

- A result list holds one dict per image in the NOCS result-pickle format (see
  :func:`make_result_entry`): ``gt_class_ids`` / ``pred_class_ids`` are NOCS ids 1..6, ``*_RTs``
  are (n, 4, 4) homogeneous object->camera transforms (rotation acts on column vectors,
  translation in metres), ``*_scales`` are (n, 3) box extents along the object's x, y, z.
- Published files differ in whether ``RT`` carries the NOCS scale (``RT[:3, :3] = s R`` with
  normalised extents, as NOCS and SPD write them) or is a pure rotation with metric extents (as
  GPV-Pose and this project write them). The box used for IoU is the corners of ``scales``
  transformed by ``RT``, and the rotation error removes the scale by the cube root of
  ``det(RT[:3, :3])``, so both conventions give the same scores.
- Symmetric handling: bottle, bowl and can, and the mug when its handle is not visible
  (``gt_handle_visibility == 0``), are symmetric about their y axis: their IoU is the maximum over
  the prediction rotated about its own y axis by ``2 pi i / 20``, i = 0..19, and their rotation
  error is the angle between the two y axes. A missing ``gt_handle_visibility`` counts as 1.
- 3D IoU quirk (default, ``corrected_iou=False``): the reference takes the max/min of the (3, 8)
  corner array over axis 0, i.e. per corner over x, y, z instead of per axis over the corners.
  Published numbers depend on it, so it is the default. ``corrected_iou=True`` computes what was
  meant: the IoU of the axis-aligned (camera-frame) bounding boxes of the two sets of corners.
- Matching, thresholds and AP follow the reference exactly; see :func:`compute_nocs_aps`.

Deviation from the reference, on purpose: a category without any ground truth in the whole result
list gets AP ``nan`` (reported as ``None`` in JSON) and is left out of the mean; the reference
would count it as 0 (or ``nan`` when it has predictions). With every category present (REAL275,
CAMERA25, our synthetic test split) the numbers are identical.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from gpv_pose_core.categories import CATEGORIES, NUM_CATEGORIES

__all__ = [
    "DEGREE_THRESHOLDS",
    "IOU_THRESHOLDS",
    "SHIFT_THRESHOLDS_CM",
    "METRIC_KEYS",
    "MUG_HANDLE_ROWS",
    "NocsEvaluation",
    "ResultFormatError",
    "average_precision",
    "box_corners",
    "compute_nocs_aps",
    "evaluate_results",
    "iou_3d",
    "make_result_entry",
    "match_by_iou",
    "match_by_pose",
    "mug_handle_summary",
    "normalize_result_entry",
    "pose_errors",
    "split_mugs_by_handle",
    "summarize",
]


class ResultFormatError(ValueError):
    """A result entry or result file that is not in the NOCS result format."""


# Thresholds as GPV-Pose reports them (evaluation/evaluate.py of the authors' release).
IOU_THRESHOLDS: tuple[float, ...] = tuple(i / 100 for i in range(101))
DEGREE_THRESHOLDS: tuple[float, ...] = tuple(float(d) for d in range(61))
SHIFT_THRESHOLDS_CM: tuple[float, ...] = tuple(i / 2 for i in range(21))
# "No limit" thresholds the reference appends internally.
NO_LIMIT_DEGREE = 360.0
NO_LIMIT_CM = 100.0
# Number of rotations about y tried for the IoU of symmetric objects.
SYMMETRY_STEPS = 20

# Summary key -> ("iou", threshold) or ("pose", degrees, centimetres); the paper's Table 1 columns.
METRIC_KEYS: dict[str, tuple[Any, ...]] = {
    "iou25": ("iou", 0.25),
    "iou50": ("iou", 0.50),
    "iou75": ("iou", 0.75),
    "5deg2cm": ("pose", 5.0, 2.0),
    "5deg5cm": ("pose", 5.0, 5.0),
    "10deg2cm": ("pose", 10.0, 2.0),
    "10deg5cm": ("pose", 10.0, 5.0),
    "10deg10cm": ("pose", 10.0, 10.0),
}

_Y_SYMMETRIC_IDS = frozenset(c.id for c in CATEGORIES if c.symmetry[0] == 1)  # bottle bowl can
_MUG_ID = next(c.id for c in CATEGORIES if c.name == "mug")


# --------------------------------------------------------------------------------------------
# Geometry
# --------------------------------------------------------------------------------------------


def box_corners(scales: np.ndarray) -> np.ndarray:
    """Corners of boxes centred at the origin, in the reference's corner order.

    Args:
        scales: (..., 3) full extents along x, y, z (any unit).

    Returns:
        (..., 8, 3) corners; corner k has signs (sx, sy, sz) with sy = + for k < 4,
        sx = + for k in {0, 1, 4, 5}, sz = + for even k.
    """
    signs = np.array(
        [[sx, sy, sz] for sy in (1, -1) for sx in (1, -1) for sz in (1, -1)], dtype=np.float64
    )
    return 0.5 * np.asarray(scales, dtype=np.float64)[..., None, :] * signs


def _y_rotations(steps: int = SYMMETRY_STEPS) -> np.ndarray:
    """(steps, 3, 3) rotations about y by 2 pi i / steps, i = 0..steps-1 (i = 0 is exactly I)."""
    angles = 2.0 * np.pi * np.arange(steps) / steps
    c, s = np.cos(angles), np.sin(angles)
    rot = np.zeros((steps, 3, 3))
    rot[:, 0, 0] = c
    rot[:, 0, 2] = s
    rot[:, 1, 1] = 1.0
    rot[:, 2, 0] = -s
    rot[:, 2, 2] = c
    return rot


def _box_iou_from_corners(
    corners_a: np.ndarray, corners_b: np.ndarray, corrected: bool
) -> np.ndarray:
    """IoU of the bounds of two corner sets, (..., 8, 3) each (broadcast) -> (...)."""
    # Quirk: bounds per corner over x, y, z (axis 0 of the reference's (3, 8) array).
    axis = -2 if corrected else -1
    a_max, a_min = corners_a.max(axis=axis), corners_a.min(axis=axis)
    b_max, b_min = corners_b.max(axis=axis), corners_b.min(axis=axis)
    extent = np.minimum(a_max, b_max) - np.maximum(a_min, b_min)
    intersection = np.where(extent.min(axis=-1) < 0, 0.0, np.prod(extent, axis=-1))
    union = np.prod(a_max - a_min, axis=-1) + np.prod(b_max - b_min, axis=-1) - intersection
    with np.errstate(divide="ignore", invalid="ignore"):
        return intersection / union


def iou_3d(
    pred_rts: np.ndarray,
    pred_scales: np.ndarray,
    gt_rts: np.ndarray,
    gt_scales: np.ndarray,
    symmetric: np.ndarray,
    corrected: bool = False,
) -> np.ndarray:
    """3D IoU of every prediction with every ground truth (reference ``compute_3d_iou_new``).

    Args:
        pred_rts: (P, 4, 4) object->camera transforms of the predictions (scale may be inside).
        pred_scales: (P, 3) box extents of the predictions, in the units ``pred_rts`` expects.
        gt_rts: (G, 4, 4) ground-truth transforms.
        gt_scales: (G, 3) ground-truth extents.
        symmetric: (P, G) or (G,) bool: pairs scored as symmetric about y (max over 20 rotations
            of the prediction about its own y axis). The reference sets it when both classes are
            bottle/bowl/can, or both are mug and the ground truth's handle is not visible.
        corrected: False reproduces the reference's per-corner bounds quirk (published numbers);
            True uses per-axis camera-frame bounds (the corrected IoU).

    Returns:
        (P, G) float64 IoU in [0, 1].
    """
    pred_rts = np.asarray(pred_rts, dtype=np.float64).reshape(-1, 4, 4)
    gt_rts = np.asarray(gt_rts, dtype=np.float64).reshape(-1, 4, 4)
    num_pred, num_gt = len(pred_rts), len(gt_rts)
    symmetric = np.broadcast_to(np.asarray(symmetric, dtype=bool), (num_pred, num_gt))
    if num_pred == 0 or num_gt == 0:
        return np.zeros((num_pred, num_gt))
    steps = SYMMETRY_STEPS if symmetric.any() else 1
    # (P, K, 4, 4): prediction transform followed by a rotation about its own y axis.
    spin = np.tile(np.eye(4), (steps, 1, 1))
    spin[:, :3, :3] = _y_rotations(SYMMETRY_STEPS)[:steps]
    pred_spun = pred_rts[:, None] @ spin[None]
    pred_local = box_corners(np.asarray(pred_scales, dtype=np.float64).reshape(-1, 3))
    gt_local = box_corners(np.asarray(gt_scales, dtype=np.float64).reshape(-1, 3))
    # Corners in the camera frame: (P, K, 8, 3) and (G, 8, 3).
    pred_cam = (
        np.einsum("pkij,pcj->pkci", pred_spun[..., :3, :3], pred_local)
        + pred_spun[:, :, None, :3, 3]
    )
    gt_cam = np.einsum("gij,gcj->gci", gt_rts[:, :3, :3], gt_local) + gt_rts[:, None, :3, 3]
    ious = _box_iou_from_corners(pred_cam[:, None], gt_cam[None, :, None], corrected)  # (P,G,K)
    ious = np.nan_to_num(ious, nan=0.0)
    best = np.maximum(ious.max(axis=-1), 0.0)
    return np.where(symmetric, best, ious[..., 0])


def pose_errors(
    pred_rts: np.ndarray, gt_rts: np.ndarray, y_only: np.ndarray
) -> np.ndarray:
    """Rotation and translation errors of every prediction against every ground truth.

    Reference ``compute_RT_degree_cm_symmetry``: the scale is removed from each rotation block by
    the cube root of its determinant; for ``y_only`` ground truths (bottle, bowl, can, mug with
    handle invisible) the rotation error is the angle between the rotated y axes, otherwise
    ``arccos((trace(R1 R2^T) - 1) / 2)``. The arccos argument is clipped to [-1, 1] (the
    reference returns nan for rounding just outside, which its matching then accepts).

    Args:
        pred_rts: (P, 4, 4) transforms, translation in metres.
        gt_rts: (G, 4, 4) transforms, translation in metres.
        y_only: (G,) bool per ground truth.

    Returns:
        (P, G, 2) float64: [..., 0] rotation error in degrees, [..., 1] translation error in cm.
    """
    pred_rts = np.asarray(pred_rts, dtype=np.float64).reshape(-1, 4, 4)
    gt_rts = np.asarray(gt_rts, dtype=np.float64).reshape(-1, 4, 4)
    y_only = np.asarray(y_only, dtype=bool).reshape(-1)
    r1 = pred_rts[:, :3, :3] / np.cbrt(np.linalg.det(pred_rts[:, :3, :3]))[:, None, None]
    r2 = gt_rts[:, :3, :3] / np.cbrt(np.linalg.det(gt_rts[:, :3, :3]))[:, None, None]
    cos_full = (np.einsum("pij,gij->pg", r1, r2) - 1.0) / 2.0
    y1, y2 = r1[:, :, 1], r2[:, :, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        cos_y = (y1 @ y2.T) / (
            np.linalg.norm(y1, axis=-1)[:, None] * np.linalg.norm(y2, axis=-1)[None, :]
        )
    cos = np.where(y_only[None, :], cos_y, cos_full)
    degrees = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    shift_cm = 100.0 * np.linalg.norm(pred_rts[:, None, :3, 3] - gt_rts[None, :, :3, 3], axis=-1)
    return np.stack([degrees, shift_cm], axis=-1)


# --------------------------------------------------------------------------------------------
# Matching and AP
# --------------------------------------------------------------------------------------------


def descending_order(values: np.ndarray) -> np.ndarray:
    """Indices sorting ``values`` high to low exactly as the reference does.

    ``np.argsort(values)[::-1]`` with numpy's default sort on the given dtype: the order of tied
    values is then the reference's own (it matters for AP when scores tie).
    """
    return np.argsort(np.asarray(values))[::-1]


def match_by_iou(
    overlaps: np.ndarray,
    pred_class_ids: np.ndarray,
    gt_class_ids: np.ndarray,
    thresholds: Sequence[float] | np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Greedy IoU matching (reference ``compute_3d_matches``), all thresholds at once.

    Predictions must already be in descending score order. Each prediction, in turn, takes the
    first ground truth in descending IoU order that is unmatched, of its class, and has IoU
    strictly above the threshold.

    Args:
        overlaps: (P, G) IoU.
        pred_class_ids: (P,) ids; gt_class_ids: (G,) ids.
        thresholds: T IoU thresholds.

    Returns:
        gt_matches (T, G) and pred_matches (T, P): index of the matched partner, -1 if none.
    """
    overlaps = np.asarray(overlaps, dtype=np.float64)
    thres = np.asarray(thresholds, dtype=np.float64)[:, None]
    num_pred, num_gt = overlaps.shape
    gt_matches = -np.ones((len(thres), num_gt), dtype=np.int64)
    pred_matches = -np.ones((len(thres), num_pred), dtype=np.int64)
    if num_pred == 0 or num_gt == 0:
        return gt_matches, pred_matches
    same_class = np.asarray(pred_class_ids)[:, None] == np.asarray(gt_class_ids)[None, :]
    for i in range(num_pred):
        order = descending_order(overlaps[i])
        ok = (gt_matches[:, order] < 0) & same_class[i, order] & (overlaps[i, order] > thres)
        has = ok.any(axis=1)
        chosen = order[np.argmax(ok, axis=1)]
        rows = np.nonzero(has)[0]
        gt_matches[rows, chosen[rows]] = i
        pred_matches[rows, i] = chosen[rows]
    return gt_matches, pred_matches


def match_by_pose(
    errors: np.ndarray,
    pred_class_ids: np.ndarray,
    gt_class_ids: np.ndarray,
    degree_thresholds: Sequence[float] | np.ndarray,
    shift_thresholds_cm: Sequence[float] | np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Greedy pose matching (reference ``compute_match_from_degree_cm``), all thresholds at once.

    Predictions are taken in the given order; each takes the first ground truth in ascending
    order of (degrees + cm) that is unmatched, of its class, and within both thresholds (<=).

    Args:
        errors: (P, G, 2) rotation error (degrees) and translation error (cm).
        pred_class_ids: (P,); gt_class_ids: (G,).
        degree_thresholds: D thresholds; shift_thresholds_cm: S thresholds.

    Returns:
        gt_matches (D, S, G) and pred_matches (D, S, P): matched partner index or -1.
    """
    errors = np.asarray(errors, dtype=np.float64)
    deg = np.asarray(degree_thresholds, dtype=np.float64)[:, None, None]
    cm = np.asarray(shift_thresholds_cm, dtype=np.float64)[None, :, None]
    num_pred = len(pred_class_ids)
    num_gt = len(gt_class_ids)
    gt_matches = -np.ones((deg.shape[0], cm.shape[1], num_gt), dtype=np.int64)
    pred_matches = -np.ones((deg.shape[0], cm.shape[1], num_pred), dtype=np.int64)
    if num_pred == 0 or num_gt == 0:
        return gt_matches, pred_matches
    same_class = np.asarray(pred_class_ids)[:, None] == np.asarray(gt_class_ids)[None, :]
    # "error > threshold" rejects; written as ~(>) so a nan error is accepted like the reference.
    for i in range(num_pred):
        order = np.argsort(errors[i].sum(axis=-1))
        err = errors[i, order]
        ok = (
            (gt_matches[..., order] < 0)
            & same_class[i, order]
            & ~(err[:, 0] > deg)
            & ~(err[:, 1] > cm)
        )
        has = ok.any(axis=-1)
        chosen = order[np.argmax(ok, axis=-1)]
        d_idx, s_idx = np.nonzero(has)
        gt_matches[d_idx, s_idx, chosen[d_idx, s_idx]] = i
        pred_matches[d_idx, s_idx, i] = chosen[d_idx, s_idx]
    return gt_matches, pred_matches


def average_precision(
    pred_matches: np.ndarray, pred_scores: np.ndarray, num_gt: int
) -> np.ndarray:
    """VOC all-point interpolated AP (reference ``compute_ap_from_matches_scores``).

    Args:
        pred_matches: (..., P) matched ground-truth index per prediction, -1 if unmatched.
        pred_scores: (P,) scores; predictions are ranked high to low.
        num_gt: number of ground truths (the recall denominator).

    Returns:
        (...) AP in [0, 1]. With ``num_gt == 0`` and no predictions the AP is 0 (as the
        reference); with ``num_gt == 0`` and predictions it is nan.
    """
    pred_matches = np.asarray(pred_matches)
    scores = np.asarray(pred_scores, dtype=np.float64)
    if pred_matches.shape[-1] != scores.shape[0]:
        raise ResultFormatError(
            f"average_precision: {pred_matches.shape[-1]} matches but {scores.shape[0]} scores"
        )
    hits = (pred_matches[..., descending_order(scores)] > -1).astype(np.float64)
    lead = hits.shape[:-1]
    true_pos = np.cumsum(hits, axis=-1)
    precision = true_pos / np.arange(1, hits.shape[-1] + 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        recall = true_pos / num_gt
    precision = np.concatenate([np.zeros(lead + (1,)), precision, np.zeros(lead + (1,))], -1)
    recall = np.concatenate([np.zeros(lead + (1,)), recall, np.ones(lead + (1,))], -1)
    # Precision envelope: the maximum over all later recall points.
    precision = np.flip(np.maximum.accumulate(np.flip(precision, -1), axis=-1), -1)
    step = recall[..., 1:] - recall[..., :-1]
    return np.sum(np.where(step != 0, step * precision[..., 1:], 0.0), axis=-1)


# --------------------------------------------------------------------------------------------
# Result entries
# --------------------------------------------------------------------------------------------


def _as_rts(value: Any, count: int, key: str) -> np.ndarray:
    rts = np.asarray(value if value is not None else np.zeros((0, 4, 4)), dtype=np.float64)
    if rts.size == 0:
        rts = rts.reshape(0, 4, 4)
    if rts.shape != (count, 4, 4):
        raise ResultFormatError(
            f"{key} has shape {rts.shape}, expected ({count}, 4, 4) to match the class ids; "
            "write one homogeneous 4x4 object->camera transform per instance"
        )
    if count and not np.allclose(rts[:, 3, :], [0.0, 0.0, 0.0, 1.0]):
        raise ResultFormatError(f"{key}: the last row of every transform must be [0, 0, 0, 1]")
    return rts


def _as_rows(value: Any, count: int, width: int, key: str, dtype: Any) -> np.ndarray:
    arr = np.asarray(value if value is not None else np.zeros((0, width)), dtype=dtype)
    if arr.size == 0:
        arr = arr.reshape(0, width)
    if arr.shape != (count, width):
        raise ResultFormatError(f"{key} has shape {arr.shape}, expected ({count}, {width})")
    return arr


def _as_vector(value: Any, count: int, key: str, dtype: Any) -> np.ndarray:
    arr = np.asarray(value if value is not None else np.zeros(0), dtype=dtype).reshape(-1)
    if arr.shape != (count,):
        raise ResultFormatError(f"{key} has {arr.size} values, expected {count}")
    return arr


def _as_scores(value: Any, count: int) -> np.ndarray:
    # The float dtype is kept: the reference sorts the scores in the dtype of the file.
    arr = np.asarray(value if value is not None else np.zeros(0)).reshape(-1)
    if not np.issubdtype(arr.dtype, np.floating):
        arr = arr.astype(np.float64)
    if arr.shape != (count,):
        raise ResultFormatError(f"pred_scores has {arr.size} values, expected {count}")
    return arr


def normalize_result_entry(entry: Mapping[str, Any]) -> dict[str, Any]:
    """Validate one NOCS result dict and return it with numpy arrays of fixed shapes.

    Accepts lists or arrays; a missing ``gt_handle_visibility`` becomes all ones, missing boxes
    become zeros. Raises :class:`ResultFormatError` naming the bad key.
    """
    if not isinstance(entry, Mapping):
        raise ResultFormatError(
            f"a result entry must be a dict, got {type(entry).__name__}; "
            "expected the NOCS format (gt_class_ids, gt_RTs, gt_scales, pred_class_ids, ...)"
        )
    missing = [
        k
        for k in ("gt_class_ids", "gt_RTs", "gt_scales", "pred_class_ids", "pred_RTs",
                  "pred_scales", "pred_scores")
        if k not in entry
    ]
    if missing:
        raise ResultFormatError(
            f"result entry lacks {', '.join(missing)}; present keys: {sorted(map(str, entry))}"
        )
    gt_ids = np.asarray(entry["gt_class_ids"], dtype=np.int64).reshape(-1)
    pred_ids = np.asarray(entry["pred_class_ids"], dtype=np.int64).reshape(-1)
    num_gt, num_pred = len(gt_ids), len(pred_ids)
    handle = entry.get("gt_handle_visibility")
    out = dict(entry)
    out.update(
        gt_class_ids=gt_ids,
        gt_RTs=_as_rts(entry["gt_RTs"], num_gt, "gt_RTs"),
        gt_scales=_as_rows(entry["gt_scales"], num_gt, 3, "gt_scales", np.float64),
        gt_handle_visibility=(
            np.ones(num_gt, dtype=np.int64)
            if handle is None
            else _as_vector(handle, num_gt, "gt_handle_visibility", np.int64)
        ),
        gt_bboxes=(
            np.zeros((num_gt, 4), dtype=np.int64)
            if entry.get("gt_bboxes") is None
            else _as_rows(entry["gt_bboxes"], num_gt, 4, "gt_bboxes", np.int64)
        ),
        pred_class_ids=pred_ids,
        pred_RTs=_as_rts(entry["pred_RTs"], num_pred, "pred_RTs"),
        pred_scales=_as_rows(entry["pred_scales"], num_pred, 3, "pred_scales", np.float64),
        pred_scores=_as_scores(entry["pred_scores"], num_pred),
        pred_bboxes=(
            np.zeros((num_pred, 4), dtype=np.int64)
            if entry.get("pred_bboxes") is None
            else _as_rows(entry["pred_bboxes"], num_pred, 4, "pred_bboxes", np.int64)
        ),
    )
    return out


def make_result_entry(
    gt_class_ids: Any,
    gt_RTs: Any,  # noqa: N803 - the NOCS key name
    gt_scales: Any,
    gt_handle_visibility: Any,
    pred_class_ids: Any,
    pred_RTs: Any,  # noqa: N803
    pred_scales: Any,
    pred_scores: Any,
    gt_bboxes: Any = None,
    pred_bboxes: Any = None,
    image_path: str | None = None,
) -> dict[str, Any]:
    """One image's entry in the NOCS result-pickle format, validated.

    Args:
        gt_class_ids: (G,) NOCS ids 1..6.
        gt_RTs: (G, 4, 4) object->camera transforms (translation in metres; the rotation block
            may carry the NOCS scale, then ``gt_scales`` are the normalised extents).
        gt_scales: (G, 3) box extents (metres when ``gt_RTs`` is a pure rotation).
        gt_handle_visibility: (G,) 1 = mug handle visible (1 for other categories); None = all 1.
        pred_class_ids, pred_RTs, pred_scales: the same for the P predictions.
        pred_scores: (P,) detection / pose confidence, higher is better.
        gt_bboxes, pred_bboxes: optional (n, 4) image boxes [y1, x1, y2, x2] in pixels.
        image_path: optional image prefix, stored as ``image_path``.

    Returns:
        dict with int32 ids, float32 transforms/scales/scores, int32 boxes and handle flags.
    """
    entry = normalize_result_entry(
        {
            "gt_class_ids": gt_class_ids,
            "gt_RTs": gt_RTs,
            "gt_scales": gt_scales,
            "gt_handle_visibility": gt_handle_visibility,
            "gt_bboxes": gt_bboxes,
            "pred_class_ids": pred_class_ids,
            "pred_RTs": pred_RTs,
            "pred_scales": pred_scales,
            "pred_scores": pred_scores,
            "pred_bboxes": pred_bboxes,
        }
    )
    result: dict[str, Any] = {
        "gt_class_ids": entry["gt_class_ids"].astype(np.int32),
        "gt_bboxes": entry["gt_bboxes"].astype(np.int32),
        "gt_RTs": entry["gt_RTs"].astype(np.float32),
        "gt_scales": entry["gt_scales"].astype(np.float32),
        "gt_handle_visibility": entry["gt_handle_visibility"].astype(np.int32),
        "pred_class_ids": entry["pred_class_ids"].astype(np.int32),
        "pred_bboxes": entry["pred_bboxes"].astype(np.int32),
        "pred_scores": entry["pred_scores"].astype(np.float32),
        "pred_RTs": entry["pred_RTs"].astype(np.float32),
        "pred_scales": entry["pred_scales"].astype(np.float32),
    }
    if image_path is not None:
        result["image_path"] = str(image_path)
    return result


# --------------------------------------------------------------------------------------------
# The whole protocol
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class NocsEvaluation:
    """AP arrays of one evaluation, fractions in [0, 1].

    Attributes:
        iou_thresholds: (T,) IoU thresholds.
        degree_thresholds: (D,) rotation thresholds in degrees, the last one 360 ("no limit").
        shift_thresholds_cm: (S,) translation thresholds in cm, the last one 100 ("no limit").
        iou_aps: (7, T): row i = category index i (bottle..mug), last row the mean.
        pose_aps: (7, D, S): the same for the pose AP.
        num_gt: (6,) number of ground truths per category over all images.
        corrected_iou: whether the corrected IoU was used (False = reference quirk).
    """

    iou_thresholds: np.ndarray
    degree_thresholds: np.ndarray
    shift_thresholds_cm: np.ndarray
    iou_aps: np.ndarray
    pose_aps: np.ndarray
    num_gt: np.ndarray
    corrected_iou: bool

    def iou_ap(self, row: int, threshold: float) -> float:
        """AP of ``row`` (category index, or -1 for the mean) at an IoU threshold."""
        return float(self.iou_aps[row, _index_of(self.iou_thresholds, threshold, "IoU")])

    def pose_ap(self, row: int, degrees: float, cm: float) -> float:
        """AP of ``row`` (category index, or -1 for the mean) at degrees / cm thresholds."""
        d = _index_of(self.degree_thresholds, degrees, "rotation")
        s = _index_of(self.shift_thresholds_cm, cm, "translation")
        return float(self.pose_aps[row, d, s])


def _index_of(values: np.ndarray, value: float, what: str) -> int:
    hits = np.nonzero(np.isclose(values, value, rtol=0.0, atol=1e-9))[0]
    if hits.size == 0:
        raise ValueError(f"{what} threshold {value} was not evaluated; evaluated: {list(values)}")
    return int(hits[0])


def compute_nocs_aps(
    results: Sequence[Mapping[str, Any]],
    iou_thresholds: Sequence[float] = IOU_THRESHOLDS,
    degree_thresholds: Sequence[float] = DEGREE_THRESHOLDS,
    shift_thresholds_cm: Sequence[float] = SHIFT_THRESHOLDS_CM,
    iou_pose_thres: float = 0.1,
    use_matches_for_pose: bool = True,
    corrected_iou: bool = False,
) -> NocsEvaluation:
    """Run the NOCS protocol (reference ``compute_degree_cm_mAP``) over a result list.

    Per image and category: predictions are sorted by descending score; IoU matching at every
    IoU threshold; with ``use_matches_for_pose`` only the predictions and ground truths matched
    at ``iou_pose_thres`` enter the pose matching (so unmatched ground truths leave the pose
    recall denominator); pose matching at every (degree, cm) pair, with 360 degrees and 100 cm
    appended. AP per category over all images; the last row is the mean over categories.

    Args:
        results: NOCS result dicts (see :func:`make_result_entry`).
        iou_thresholds, degree_thresholds, shift_thresholds_cm: as GPV-Pose by default.
        iou_pose_thres: IoU above which a prediction/ground-truth pair enters the pose AP.
        use_matches_for_pose: True as GPV-Pose reports (False: every prediction and ground
            truth enters the pose matching).
        corrected_iou: see the module docstring; False reproduces the published numbers.

    Returns:
        :class:`NocsEvaluation`.
    """
    iou_thres = np.asarray(iou_thresholds, dtype=np.float64)
    deg_thres = np.asarray(list(degree_thresholds) + [NO_LIMIT_DEGREE], dtype=np.float64)
    cm_thres = np.asarray(list(shift_thresholds_cm) + [NO_LIMIT_CM], dtype=np.float64)
    n_cls = NUM_CATEGORIES
    iou_pred: list[list[np.ndarray]] = [[] for _ in range(n_cls)]  # per class: (T, P) arrays
    iou_scores: list[list[np.ndarray]] = [[] for _ in range(n_cls)]
    pose_pred: list[list[np.ndarray]] = [[] for _ in range(n_cls)]  # per class: (D, S, P)
    pose_scores: list[list[np.ndarray]] = [[] for _ in range(n_cls)]
    iou_num_gt = np.zeros(n_cls, dtype=np.int64)
    pose_num_gt = np.zeros(n_cls, dtype=np.int64)

    for raw in results:
        entry = normalize_result_entry(raw)
        gt_ids, pred_ids = entry["gt_class_ids"], entry["pred_class_ids"]
        if len(gt_ids) == 0 and len(pred_ids) == 0:
            continue
        for index, category in enumerate(CATEGORIES):
            g_sel = gt_ids == category.id
            p_sel = np.nonzero(pred_ids == category.id)[0]
            if p_sel.size == 0 and not g_sel.any():
                continue  # nothing of this category here: contributes nothing to its AP
            p_sel = p_sel[descending_order(entry["pred_scores"][p_sel])]
            g_rts, g_scales = entry["gt_RTs"][g_sel], entry["gt_scales"][g_sel]
            p_rts, p_scales = entry["pred_RTs"][p_sel], entry["pred_scales"][p_sel]
            p_scores = entry["pred_scores"][p_sel]
            p_cls, g_cls = pred_ids[p_sel], gt_ids[g_sel]
            if category.id == _MUG_ID:
                handle = entry["gt_handle_visibility"][g_sel]
            else:
                handle = np.ones(int(g_sel.sum()), dtype=np.int64)
            y_only = (category.id in _Y_SYMMETRIC_IDS) | ((category.id == _MUG_ID) & (handle == 0))
            y_only = np.broadcast_to(y_only, handle.shape)

            # The reference stores IoU as float32 before comparing it with the thresholds.
            overlaps = iou_3d(
                p_rts, p_scales, g_rts, g_scales, y_only, corrected=corrected_iou
            ).astype(np.float32)
            _, p_match = match_by_iou(overlaps, p_cls, g_cls, iou_thres)
            iou_pred[index].append(p_match)
            iou_scores[index].append(p_scores)
            iou_num_gt[index] += len(g_cls)

            if use_matches_for_pose:
                g_match_pose, p_match_pose = match_by_iou(overlaps, p_cls, g_cls, [iou_pose_thres])
                keep_p = p_match_pose[0] > -1
                keep_g = g_match_pose[0] > -1
                p_rts, p_cls, p_scores = p_rts[keep_p], p_cls[keep_p], p_scores[keep_p]
                g_rts, g_cls, y_only = g_rts[keep_g], g_cls[keep_g], y_only[keep_g]
            errors = pose_errors(p_rts, g_rts, y_only)
            _, p_match = match_by_pose(errors, p_cls, g_cls, deg_thres, cm_thres)
            pose_pred[index].append(p_match)
            pose_scores[index].append(p_scores)
            pose_num_gt[index] += len(g_cls)

    iou_aps = np.full((n_cls + 1, len(iou_thres)), np.nan)
    pose_aps = np.full((n_cls + 1, len(deg_thres), len(cm_thres)), np.nan)
    for index in range(n_cls):
        if iou_num_gt[index] == 0:
            continue  # no ground truth of this category anywhere: AP undefined (nan)
        iou_aps[index] = average_precision(
            _concat(iou_pred[index], (len(iou_thres),)),
            _concat(iou_scores[index], ()),
            int(iou_num_gt[index]),
        )
        pose_aps[index] = average_precision(
            _concat(pose_pred[index], (len(deg_thres), len(cm_thres))),
            _concat(pose_scores[index], ()),
            int(pose_num_gt[index]),
        )
    present = iou_num_gt > 0
    if present.any():
        iou_aps[-1] = iou_aps[:-1][present].mean(axis=0)
        pose_aps[-1] = pose_aps[:-1][present].mean(axis=0)
    return NocsEvaluation(
        iou_thresholds=iou_thres,
        degree_thresholds=deg_thres,
        shift_thresholds_cm=cm_thres,
        iou_aps=iou_aps,
        pose_aps=pose_aps,
        num_gt=iou_num_gt,
        corrected_iou=corrected_iou,
    )


def _concat(parts: list[np.ndarray], lead: tuple[int, ...]) -> np.ndarray:
    if not parts:
        return np.zeros(lead + (0,))
    return np.concatenate(parts, axis=-1)


def summarize(evaluation: NocsEvaluation) -> dict[str, dict[str, float]]:
    """The paper's Table 1 columns in percent.

    Returns:
        {"mean" and each category name: {iou25, iou50, iou75, 5deg2cm, 5deg5cm, 10deg2cm,
        10deg5cm, 10deg10cm}}; a category without ground truth has nan values.
    """
    rows = [(c.name, c.index) for c in CATEGORIES] + [("mean", -1)]
    summary: dict[str, dict[str, float]] = {}
    for name, row in rows:
        values: dict[str, float] = {}
        for key, spec in METRIC_KEYS.items():
            if spec[0] == "iou":
                ap = evaluation.iou_ap(row, spec[1])
            else:
                ap = evaluation.pose_ap(row, spec[1], spec[2])
            values[key] = 100.0 * ap
        summary[name] = values
    return summary


def evaluate_results(
    results: Sequence[Mapping[str, Any]], corrected_iou: bool = False
) -> dict[str, dict[str, float]]:
    """NOCS metrics of a result list, as GPV-Pose reports them (percent).

    Args:
        results: one NOCS result dict per image (see :func:`make_result_entry`).
        corrected_iou: False (default) reproduces the reference IoU quirk; True the corrected IoU.

    Returns:
        see :func:`summarize`.
    """
    return summarize(compute_nocs_aps(results, corrected_iou=corrected_iou))


# --------------------------------------------------------------------------------------------
# Mugs by handle visibility
# --------------------------------------------------------------------------------------------

# Row names of the handle split, in (visible, hidden) order.
MUG_HANDLE_ROWS = ("mug (handle visible)", "mug (handle hidden)")


def _empty_like(entry: Mapping[str, Any]) -> dict[str, Any]:
    return {
        "gt_class_ids": np.zeros(0, np.int64),
        "gt_RTs": np.zeros((0, 4, 4)),
        "gt_scales": np.zeros((0, 3)),
        "gt_handle_visibility": np.zeros(0, np.int64),
        "pred_class_ids": np.zeros(0, np.int64),
        "pred_RTs": np.zeros((0, 4, 4)),
        "pred_scales": np.zeros((0, 3)),
        "pred_scores": np.zeros(0),
        **({"image_path": entry["image_path"]} if "image_path" in entry else {}),
    }


def split_mugs_by_handle(
    results: Sequence[Mapping[str, Any]], corrected_iou: bool = False
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Two mug-only result lists: ground-truth mugs with the handle visible / hidden.

    Every mug prediction goes with one ground-truth mug of its image: the one it overlaps most in
    3D when that IoU is at least 0.1 (the threshold for entering the pose matching; IoU with the
    symmetry rule of that ground truth, ``corrected_iou`` as in the evaluation), else the one
    whose centre is nearest. In an image without ground-truth
    mugs, mug predictions are false positives of both lists. Other categories are dropped.

    Returns:
        (visible, hidden): result lists in the format of :func:`make_result_entry` (one entry
        per input image, possibly empty), to be scored by :func:`compute_nocs_aps`.
    """
    visible: list[dict[str, Any]] = []
    hidden: list[dict[str, Any]] = []
    for raw in results:
        entry = normalize_result_entry(raw)
        g_sel = entry["gt_class_ids"] == _MUG_ID
        p_sel = entry["pred_class_ids"] == _MUG_ID
        g_rts, g_scales = entry["gt_RTs"][g_sel], entry["gt_scales"][g_sel]
        p_rts, p_scales = entry["pred_RTs"][p_sel], entry["pred_scales"][p_sel]
        handle = entry["gt_handle_visibility"][g_sel] != 0
        if len(g_rts) and len(p_rts):
            overlaps = iou_3d(p_rts, p_scales, g_rts, g_scales, ~handle, corrected=corrected_iou)
            distance = np.linalg.norm(p_rts[:, None, :3, 3] - g_rts[None, :, :3, 3], axis=-1)
            owner = np.where(
                overlaps.max(axis=1) >= 0.1, overlaps.argmax(axis=1), distance.argmin(axis=1)
            )
            pred_group = handle[owner]
        else:
            pred_group = None  # no ground-truth mug: false positives of both lists
        for group, out in ((True, visible), (False, hidden)):
            part = _empty_like(entry)
            g_keep = handle == group
            p_keep = (
                np.ones(len(p_rts), bool) if pred_group is None else pred_group == group
            )
            part.update(
                gt_class_ids=np.full(int(g_keep.sum()), _MUG_ID, np.int64),
                gt_RTs=g_rts[g_keep],
                gt_scales=g_scales[g_keep],
                gt_handle_visibility=np.full(int(g_keep.sum()), int(group), np.int64),
                pred_class_ids=np.full(int(p_keep.sum()), _MUG_ID, np.int64),
                pred_RTs=p_rts[p_keep],
                pred_scales=p_scales[p_keep],
                pred_scores=entry["pred_scores"][p_sel][p_keep],
            )
            out.append(part)
    return visible, hidden


def mug_handle_summary(
    results: Sequence[Mapping[str, Any]], corrected_iou: bool = False
) -> dict[str, dict[str, float]]:
    """The Table 1 metrics (percent) of mugs split by handle visibility.

    Returns:
        {``"mug (handle visible)"``, ``"mug (handle hidden)"``: {the :data:`METRIC_KEYS`
        (nan when the group has no ground truth), ``"num_gt"``: count of ground-truth mugs}},
        scored by :func:`compute_nocs_aps` on the lists of :func:`split_mugs_by_handle` (a
        hidden-handle mug is symmetric about y, as in the full evaluation).
    """
    mug = next(c for c in CATEGORIES if c.id == _MUG_ID)
    rows: dict[str, dict[str, float]] = {}
    for name, part in zip(
        MUG_HANDLE_ROWS, split_mugs_by_handle(results, corrected_iou), strict=True
    ):
        evaluation = compute_nocs_aps(part, corrected_iou=corrected_iou)
        values = dict(summarize(evaluation)[mug.name])
        values["num_gt"] = int(evaluation.num_gt[mug.index])
        rows[name] = values
    return rows
