"""Errors of predicted poses against ground truth, and the text reports of ``gpv-pose replay``.

Predictions are matched to the ground truth of their frame by category and instance label. Per
matched pair: the rotation error in degrees with the NOCS symmetry rule (the y-axis angle for
bottle, bowl, can and a mug without a visible handle, else the geodesic angle), the translation
error in centimetres (camera frame) and the size error in centimetres (per-axis absolute
difference of the full extents, mean). Reports: a per-category table, the NOCS metrics of
:mod:`gpv_pose_core.evaluation.nocs_metrics`, and percentiles of per-frame times in milliseconds.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from gpv_pose_core.categories import CATEGORIES, category_by_name, is_rotationally_symmetric
from gpv_pose_ros.bags.replay_records import FrameRecord, ObjectRecord


def rotation_error_deg(
    r_pred: np.ndarray, r_gt: np.ndarray, category: str, handle_visible: bool | None = None
) -> float:
    """Rotation error in degrees with the NOCS symmetry rule.

    Bottle, bowl, can, and a mug whose handle is not visible: the angle between the two rotated y
    axes (``R[:, 1]``); otherwise the geodesic angle ``arccos((trace(R_p R_g^T) - 1) / 2)``.
    Both ``(3, 3)`` rotations map object to camera coordinates.
    """
    from gpv_pose_core.evaluation.nocs_metrics import pose_errors

    cid = category_by_name(category).id
    y_only = is_rotationally_symmetric(cid, True if handle_visible is None else handle_visible)
    transforms = np.tile(np.eye(4), (2, 1, 1))
    transforms[0, :3, :3] = r_pred
    transforms[1, :3, :3] = r_gt
    return float(pose_errors(transforms[:1], transforms[1:], np.array([y_only]))[0, 0, 0])


@dataclass(frozen=True)
class ObjectError:
    """Errors of one matched prediction (rotation degrees, translation and size centimetres)."""

    category: str
    rotation_deg: float
    translation_cm: float
    size_cm: float


def match_frame(
    predicted: Sequence[ObjectRecord], truth: Sequence[ObjectRecord]
) -> tuple[list[ObjectError], int, int]:
    """Match predictions to ground truth of one frame by instance label (same category only).

    Returns:
        (errors of the matched pairs, number of ground truth objects without a prediction,
        number of predictions without ground truth).
    """
    by_label = {(t.category, t.instance_label): t for t in truth}
    errors: list[ObjectError] = []
    used: set[tuple[str, int]] = set()
    extra = 0
    for p in predicted:
        key = (p.category, p.instance_label)
        t = by_label.get(key)
        if t is None or key in used:
            extra += 1
            continue
        used.add(key)
        errors.append(
            ObjectError(
                category=p.category,
                rotation_deg=rotation_error_deg(
                    p.rotation, t.rotation, t.category, t.handle_visible
                ),
                translation_cm=100.0 * float(np.linalg.norm(p.translation - t.translation)),
                size_cm=100.0 * float(np.mean(np.abs(p.size - t.size))),
            )
        )
    return errors, len(truth) - len(used), extra


@dataclass
class ErrorSummary:
    """Per-category error statistics over a run."""

    errors: list[ObjectError] = field(default_factory=list)
    missed: int = 0
    extra: int = 0
    frames: int = 0

    def add(self, predicted: Sequence[ObjectRecord], truth: Sequence[ObjectRecord]) -> None:
        """Match one frame and accumulate its errors."""
        errors, missed, extra = match_frame(predicted, truth)
        self.errors.extend(errors)
        self.missed += missed
        self.extra += extra
        self.frames += 1

    def per_category(self) -> dict[str, dict[str, float]]:
        """Category name (and "all") -> count, mean and median rotation/translation/size errors."""
        groups: dict[str, list[ObjectError]] = defaultdict(list)
        for e in self.errors:
            groups[e.category].append(e)
            groups["all"].append(e)
        out: dict[str, dict[str, float]] = {}
        order = [c.name for c in CATEGORIES] + ["all"]
        for name in order:
            if name not in groups:
                continue
            rot = np.array([e.rotation_deg for e in groups[name]])
            tra = np.array([e.translation_cm for e in groups[name]])
            siz = np.array([e.size_cm for e in groups[name]])
            out[name] = {
                "count": float(len(rot)),
                "rotation_deg_mean": float(rot.mean()),
                "rotation_deg_median": float(np.median(rot)),
                "translation_cm_mean": float(tra.mean()),
                "translation_cm_median": float(np.median(tra)),
                "size_cm_mean": float(siz.mean()),
                "size_cm_median": float(np.median(siz)),
            }
        return out

    def format_table(self) -> str:
        """A printable table of :meth:`per_category`, plus matched/missed/extra counts."""
        lines = [
            f"{'category':<8} {'n':>4} {'rot deg mean/med':>18} {'trans cm mean/med':>19} "
            f"{'size cm mean/med':>18}"
        ]
        for name, s in self.per_category().items():
            lines.append(
                f"{name:<8} {int(s['count']):>4} "
                f"{s['rotation_deg_mean']:>9.1f}/{s['rotation_deg_median']:<8.1f}"
                f"{s['translation_cm_mean']:>10.2f}/{s['translation_cm_median']:<8.2f}"
                f"{s['size_cm_mean']:>9.2f}/{s['size_cm_median']:<8.2f}"
            )
        lines.append(
            f"frames {self.frames}, matched {len(self.errors)}, ground truth without prediction "
            f"{self.missed}, predictions without ground truth {self.extra}"
        )
        return "\n".join(lines)


def nocs_result_entry(predicted: Sequence[ObjectRecord], truth: Sequence[ObjectRecord]) -> dict:
    """One frame in the NOCS result format
    (``gpv_pose_core.evaluation.nocs_metrics.make_result_entry``).

    RTs are ``(n, 4, 4)`` metric poses without scale; scales are full extents in metres.
    """
    from gpv_pose_core.evaluation.nocs_metrics import make_result_entry

    def rts(objs: Sequence[ObjectRecord]) -> np.ndarray:
        out = np.tile(np.eye(4), (len(objs), 1, 1))
        for i, o in enumerate(objs):
            out[i, :3, :3] = o.rotation
            out[i, :3, 3] = o.translation
        return out

    def sizes(objs: Sequence[ObjectRecord]) -> np.ndarray:
        return np.array([o.size for o in objs], dtype=np.float64).reshape(-1, 3)

    return make_result_entry(
        gt_class_ids=np.array([t.category_id for t in truth], dtype=np.int64),
        gt_RTs=rts(truth),
        gt_scales=sizes(truth),
        gt_handle_visibility=np.array(
            [1 if t.handle_visible is None else int(t.handle_visible) for t in truth],
            dtype=np.int64,
        ),
        pred_class_ids=np.array([p.category_id for p in predicted], dtype=np.int64),
        pred_RTs=rts(predicted),
        pred_scales=sizes(predicted),
        pred_scores=np.array([p.score for p in predicted], dtype=np.float64),
    )


def nocs_metrics_text(entries: list[dict]) -> str:
    """The NOCS metrics of result entries as a printable table (or why they are unavailable)."""
    try:
        from gpv_pose_core.evaluation.nocs_metrics import evaluate_results
    except ImportError as err:
        return (
            "NOCS metrics unavailable: gpv_pose_core.evaluation.nocs_metrics not importable "
            f"({err})"
        )
    if not entries:
        return "NOCS metrics: no frames with ground truth"
    metrics = evaluate_results(entries)
    keys = ["iou25", "iou50", "iou75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm", "10deg10cm"]
    lines = [f"{'NOCS AP %':<8} " + " ".join(f"{k:>9}" for k in keys)]
    for name, values in metrics.items():
        cells = " ".join(f"{float(values.get(k, float('nan'))):>9.1f}" for k in keys)
        lines.append(f"{name:<8} {cells}")
    return "\n".join(lines)


# --- reports ---------------------------------------------------------------------------------


def evaluation_text(frames: Sequence[FrameRecord], truth: dict[int, list[ObjectRecord]]) -> str:
    """Per-category errors and NOCS metrics of answered frames against ground truth by stamp."""
    summary = ErrorSummary()
    entries = []
    for f in frames:
        gt = truth.get(f.stamp_ns)
        if gt is None:
            continue
        summary.add(f.objects, gt)
        entries.append(nocs_result_entry(f.objects, gt))
    if not summary.frames:
        return "ground truth: no answered frame has a ground truth stamp"
    parts = [
        "errors against ground truth (rotation: y-axis angle for bottle/bowl/can and a mug "
        "without visible handle):",
        summary.format_table(),
        nocs_metrics_text(entries),
    ]
    return "\n".join(parts)


def percentile_text(values_ms: Sequence[float], what: str) -> str:
    """``what: p50 x ms, p95 y ms, max z ms (n values)``."""
    if not values_ms:
        return f"{what}: no values"
    v = np.asarray(values_ms, dtype=float)
    return (
        f"{what}: p50 {np.percentile(v, 50):.1f} ms, p95 {np.percentile(v, 95):.1f} ms, "
        f"max {v.max():.1f} ms ({len(v)} frames)"
    )
