"""``gpv-pose eval``: NOCS metrics of a result pickle, or of a model run over a NOCS dataset.

Two modes:

- ``gpv-pose eval --results FILE.pkl|DIR [--json OUT.json] [--plots DIR] [--corrected-iou]``
  re-scores a NOCS-format result file (NOCS, SPD, DualPoseNet, GPV-Pose and ours).
- ``gpv-pose eval --data DIR [--checkpoint CKPT] [--split test] [--masks gt|DET_DIR]
  [--out results.pkl]`` runs the pose estimator over every image of the split, writes our result
  pickle (``pred_RTs`` pure rotation + translation in metres, ``pred_scales`` metric full
  extents, ``pred_scores`` the mean of the two rotation confidences) and scores it.

Both print the paper's Table 1 columns per category and the mean over categories, in percent.
When some ground-truth mug has its handle hidden, two more rows follow (also in the JSON):
``mug (handle visible)`` and ``mug (handle hidden)``, the mugs scored in two groups (see
:func:`~gpv_pose_core.evaluation.nocs_metrics.mug_handle_summary`; the JSON rows carry their
``num_gt``). They are not part of the mean. The trainer calls :func:`evaluate_dataset` directly.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np

from gpv_pose_core.categories import CATEGORIES
from gpv_pose_core.evaluation.nocs_metrics import (
    NocsEvaluation,
    ResultFormatError,
    compute_nocs_aps,
    make_result_entry,
    mug_handle_summary,
    summarize,
)
from gpv_pose_core.evaluation.refinement_flags import (
    add_refinement_flags,
    refinement_flags_off,
    refinement_options,
)

__all__ = [
    "TABLE_COLUMNS",
    "add_arguments",
    "evaluate_dataset",
    "find_detection_file",
    "format_table",
    "frame_result_entry",
    "handle_rows",
    "instances_from_detections",
    "mask_bbox",
    "predict_dataset",
    "run",
    "write_json",
]

# Summary key -> column title of the paper's Table 1.
TABLE_COLUMNS: dict[str, str] = {
    "iou25": "3D25",
    "iou50": "3D50",
    "iou75": "3D75",
    "5deg2cm": "5°2cm",
    "5deg5cm": "5°5cm",
    "10deg2cm": "10°2cm",
    "10deg5cm": "10°5cm",
    "10deg10cm": "10°10cm",
}


class _FrameEstimator(Protocol):
    """What :func:`predict_dataset` needs of a ``PoseEstimator`` (contract 5)."""

    def estimate_frame(
        self, depth: np.ndarray, instances: np.ndarray, K: np.ndarray, depth_scale: float = ...
    ) -> Any: ...


# --------------------------------------------------------------------------------------------
# Output
# --------------------------------------------------------------------------------------------


def format_table(
    summary: Mapping[str, Mapping[str, float]],
    num_gt: Sequence[int] | None = None,
    extra_rows: Mapping[str, Mapping[str, float]] | None = None,
) -> str:
    """The Table 1 columns as fixed-width text, one row per category and the mean (percent).

    Args:
        summary: as returned by ``evaluate_results`` / ``summarize``.
        num_gt: optional (6,) ground-truth counts per category, shown as a last column.
        extra_rows: optional rows printed after the mean (e.g. :func:`handle_rows`); their
            ``num_gt`` entry fills the count column.
    """
    width = max([10] + [len(name) + 1 for name in extra_rows or {}])
    header = f"{'category':<{width}}" + "".join(f"{title:>9}" for title in TABLE_COLUMNS.values())
    if num_gt is not None:
        header += f"{'#gt':>7}"
    lines = [header]
    names = [c.name for c in CATEGORIES] + ["mean"]
    for row, name in enumerate(names):
        values = summary[name]
        cells = "".join(
            f"{'-':>9}" if _is_nan(values[key]) else f"{values[key]:>9.1f}"
            for key in TABLE_COLUMNS
        )
        line = f"{name:<{width}}{cells}"
        if num_gt is not None:
            line += f"{int(num_gt[row]):>7}" if row < len(num_gt) else f"{int(sum(num_gt)):>7}"
        lines.append(line)
    for name, values in (extra_rows or {}).items():
        cells = "".join(
            f"{'-':>9}" if _is_nan(values[key]) else f"{values[key]:>9.1f}"
            for key in TABLE_COLUMNS
        )
        line = f"{name:<{width}}{cells}"
        if num_gt is not None and "num_gt" in values:
            line += f"{int(values['num_gt']):>7}"
        lines.append(line)
    return "\n".join(lines)


def handle_rows(
    results: Sequence[Mapping[str, Any]], corrected_iou: bool = False
) -> dict[str, dict[str, float]]:
    """The ``mug (handle visible)`` / ``mug (handle hidden)`` rows, or {} when no ground-truth
    mug has a hidden handle (then the first row is the mug row and the second is empty)."""
    mug_id = next(c.id for c in CATEGORIES if c.name == "mug")
    for entry in results:
        ids = np.asarray(entry["gt_class_ids"]).reshape(-1)
        handles = entry.get("gt_handle_visibility")
        if handles is None:
            continue
        if (np.asarray(handles).reshape(-1)[ids == mug_id] == 0).any():
            return mug_handle_summary(results, corrected_iou=corrected_iou)
    return {}


def _is_nan(value: float) -> bool:
    return isinstance(value, float) and math.isnan(value)


def write_json(summary: Mapping[str, Mapping[str, float]], path: str | Path) -> Path:
    """Write the summary as JSON ({"mean"/category: {key: percent}}); nan becomes null, an
    integer count (``num_gt``) stays an integer."""
    path = Path(path)
    clean = {
        name: {
            k: (v if isinstance(v, int) else None if _is_nan(float(v)) else float(v))
            for k, v in values.items()
        }
        for name, values in summary.items()
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(clean, indent=2) + "\n", encoding="utf-8")
    return path


def _print(text: str) -> None:
    encoding = getattr(sys.stdout, "encoding", None) or "utf-8"
    try:
        text.encode(encoding)
    except UnicodeEncodeError:
        text = text.replace("°", "deg")
    print(text)


def _report(
    evaluation: NocsEvaluation,
    json_path: str | None,
    plots_dir: str | None,
    results: Sequence[Mapping[str, Any]] = (),
) -> None:
    summary = summarize(evaluation)
    extra = handle_rows(results, corrected_iou=evaluation.corrected_iou)
    iou_mode = (
        "corrected IoU (per-axis camera-frame bounds; NOT comparable with published numbers)"
        if evaluation.corrected_iou
        else "NOCS reference IoU (per-corner bounds quirk, as published numbers)"
    )
    _print(f"NOCS average precision (%), 3D IoU: {iou_mode}")
    _print(format_table(summary, evaluation.num_gt.tolist(), extra))
    if json_path:
        print(f"wrote {write_json({**summary, **extra}, json_path)}")
    if plots_dir:
        from gpv_pose_core.evaluation.ap_plots import save_ap_plots

        for path in save_ap_plots(evaluation, plots_dir):
            print(f"wrote {path}")


# --------------------------------------------------------------------------------------------
# Running a model over a dataset
# --------------------------------------------------------------------------------------------


def mask_bbox(mask: np.ndarray) -> np.ndarray:
    """(4,) int32 image box [y1, x1, y2, x2] of a (H, W) bool mask (y2, x2 exclusive; zeros if
    the mask is empty), as the NOCS tools write ``bboxes``."""
    rows = np.nonzero(mask.any(axis=1))[0]
    cols = np.nonzero(mask.any(axis=0))[0]
    if rows.size == 0:
        return np.zeros(4, dtype=np.int32)
    return np.array([rows[0], cols[0], rows[-1] + 1, cols[-1] + 1], dtype=np.int32)


def instances_from_detections(
    class_ids: np.ndarray, scores: np.ndarray, masks: np.ndarray
) -> np.ndarray:
    """Panoptic label image from detector masks.

    Args:
        class_ids: (m,) NOCS ids; scores: (m,); masks: (m, H, W) bool.

    Returns:
        (H, W) int32: ``class_id * 1000 + k`` (k = 1..m in descending score order), 0 background.
        Where masks overlap, the higher-scoring detection keeps the pixel.
    """
    masks = np.asarray(masks, dtype=bool)
    labels = np.zeros(masks.shape[1:], dtype=np.int32)
    order = np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")
    if len(order) > 999:
        raise ResultFormatError(f"{len(order)} detections in one image; at most 999 supported")
    for k, det in enumerate(order, start=1):
        free = masks[det] & (labels == 0)
        labels[free] = int(class_ids[det]) * 1000 + k
    return labels


def find_detection_file(det_dir: str | Path, prefix: str, split: str = "test") -> Path:
    """The detection pickle of one image in a directory of per-image detection results.

    Looks for ``DIR/PREFIX.pkl``, ``DIR/PREFIX_det.pkl`` and the SPD / DualPoseNet naming
    ``results_{split}_{scene}_{image}.pkl`` (``split`` also taken from the prefix's first part,
    e.g. ``real_test`` -> ``test``), directly in DIR or one folder below (``DIR/real_test/``).

    Raises:
        FileNotFoundError: none of the candidates exists (the message lists them).
    """
    det_dir = Path(det_dir)
    parts = Path(prefix).parts
    candidates = [det_dir / f"{prefix}.pkl", det_dir / f"{prefix}_det.pkl"]
    if len(parts) >= 2:
        tokens = dict.fromkeys([split, parts[0].split("_")[-1]])
        names = [f"results_{t}_{parts[-2]}_{parts[-1]}.pkl" for t in tokens]
        folders = [det_dir] + sorted(p for p in det_dir.iterdir() if p.is_dir())
        candidates += [folder / name for folder in folders for name in names]
    for path in candidates:
        if path.is_file():
            return path
    raise FileNotFoundError(
        f"no detection file for image {prefix!r} in {det_dir}; looked for "
        + ", ".join(str(p) for p in candidates[:4])
        + (" ..." if len(candidates) > 4 else "")
    )


def predict_dataset(
    data_root: str | Path,
    estimator: _FrameEstimator,
    split: str = "test",
    masks: str | Path = "gt",
    max_frames: int | None = None,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Run ``estimator`` over every image of a NOCS-layout split and build the result list.

    Args:
        data_root: dataset root (contract 7 layout).
        estimator: a ``PoseEstimator`` (anything with ``estimate_frame(depth, instances, K,
            depth_scale)`` returning a ``FrameResult``).
        split: "test" or "train" (the ``{split}_list.txt`` file).
        masks: "gt" to use the ground-truth instance masks, or a directory of per-image
            detection pickles (``pred_class_ids, pred_scores, pred_masks``; see
            :func:`find_detection_file`).
        max_frames: evaluate only the first ``max_frames`` images (None = all).
        progress: show a tqdm progress bar on stderr.

    Returns:
        one NOCS result dict per image: ground truth with pure-rotation ``gt_RTs`` and metric
        ``gt_scales``; predictions with pure-rotation ``pred_RTs``, metric ``pred_scales`` and
        ``pred_scores = (conf_y + conf_x) / 2``; ``image_path`` = the prefix.
    """
    from tqdm import tqdm

    from gpv_pose_core.data.nocs import list_frames, load_detections, load_frame

    prefixes = list_frames(data_root, split)
    if max_frames is not None:
        prefixes = prefixes[: max(0, int(max_frames))]
    use_gt_masks = str(masks) == "gt"
    results: list[dict[str, Any]] = []
    skipped = 0
    bar = tqdm(prefixes, desc=f"eval {split}", unit="img", disable=not progress, file=sys.stderr)
    for prefix in bar:
        frame = load_frame(data_root, prefix)
        if use_gt_masks:
            instances = frame.panoptic_labels()
        else:
            det_file = find_detection_file(masks, prefix, split)
            instances = instances_from_detections(*load_detections(det_file))
            if instances.shape != frame.depth_mm.shape:
                raise ResultFormatError(
                    f"{det_file}: masks are {instances.shape}, depth is {frame.depth_mm.shape}"
                )
        outcome = frame_result_entry(frame, instances, estimator.estimate_frame(
            frame.depth_mm, instances, frame.K, depth_scale=0.001
        ))
        skipped += outcome[1]
        results.append(outcome[0])
        bar.set_postfix(poses=sum(len(r["pred_class_ids"]) for r in results), skipped=skipped)
    bar.close()
    _note_mug_handles(data_root, results)
    return results


def frame_result_entry(
    frame: Any, instances: np.ndarray, frame_result: Any
) -> tuple[dict[str, Any], int]:
    """One image's NOCS result dict from a ``NocsFrame`` and the estimator's ``FrameResult``.

    Returns:
        (entry, number of objects the estimator skipped).
    """
    n_gt = len(frame.class_ids)
    gt_rts = np.tile(np.eye(4), (n_gt, 1, 1))
    gt_rts[:, :3, :3] = frame.rotations
    gt_rts[:, :3, 3] = frame.translations
    poses = list(frame_result.poses)
    pred_rts = np.tile(np.eye(4), (len(poses), 1, 1))
    for k, pose in enumerate(poses):
        pred_rts[k, :3, :3] = np.asarray(pose.rotation, dtype=np.float64)
        pred_rts[k, :3, 3] = np.asarray(pose.translation, dtype=np.float64)
    entry = make_result_entry(
        gt_class_ids=frame.class_ids,
        gt_RTs=gt_rts,
        gt_scales=np.asarray(frame.sizes, dtype=np.float64).reshape(n_gt, 3),
        gt_handle_visibility=np.asarray(frame.handle_visibility).astype(np.int32),
        gt_bboxes=np.array([mask_bbox(frame.object_mask(i)) for i in range(n_gt)]).reshape(-1, 4),
        pred_class_ids=np.array([p.category_id for p in poses], dtype=np.int64),
        pred_RTs=pred_rts,
        pred_scales=np.array([p.size for p in poses], dtype=np.float64).reshape(-1, 3),
        pred_scores=np.array([0.5 * (p.conf_y + p.conf_x) for p in poses], dtype=np.float64),
        pred_bboxes=np.array(
            [mask_bbox(instances == p.instance_label) for p in poses]
        ).reshape(-1, 4),
        image_path=frame.prefix,
    )
    return entry, len(getattr(frame_result, "skipped", ()))


def _note_mug_handles(data_root: str | Path, results: Sequence[Mapping[str, Any]]) -> None:
    mug_id = next(c.id for c in CATEGORIES if c.name == "mug")
    flags = [
        np.asarray(r["gt_handle_visibility"])[np.asarray(r["gt_class_ids"]) == mug_id]
        for r in results
    ]
    handles = np.concatenate(flags) if flags else np.zeros(0)
    if handles.size and handles.all() and "real" in str(data_root).lower():
        print(
            "note: every mug is marked handle-visible. REAL275's hand-labelled mug handle "
            "visibility was not found in the labels, so no mug is scored as symmetric "
            "(published numbers use that file).",
            file=sys.stderr,
        )


def evaluate_dataset(
    data_root: str | Path,
    checkpoint: str | Path | None = None,
    *,
    estimator: _FrameEstimator | None = None,
    split: str = "test",
    masks: str | Path = "gt",
    out: str | Path | None = None,
    corrected_iou: bool = False,
    device: str = "cpu",
    precision: Literal["fp32", "bf16", "int8", "auto"] = "auto",
    seed: int | None = 0,
    max_frames: int | None = None,
    progress: bool = True,
    return_evaluation: bool = False,
    samples: int = 1,
    refine_box: bool = True,
    refine_handle: bool = True,
    refine_faces: bool = True,
    refine_laptop: bool = True,
    refine_axis: bool = True,
    refine_heading: bool = True,
    refine_up: bool = True,
    handle_network: bool = True,
) -> Any:
    """Run a model over a NOCS-layout dataset and score it with the NOCS protocol.

    Args:
        data_root: dataset root (our synthetic data, REAL275 or CAMERA25 in contract 7 layout).
        checkpoint: checkpoint file for ``PoseEstimator.from_checkpoint`` (None = the packaged
            default model); ignored when ``estimator`` is given.
        estimator: an existing ``PoseEstimator`` (e.g. the trainer's network wrapped in one).
        split, masks, max_frames, progress: see :func:`predict_dataset`.
        out: where to write the result pickle (None = not written).
        corrected_iou: see ``nocs_metrics``; False reproduces the published protocol.
        device, precision, seed, samples: passed to ``PoseEstimator.from_checkpoint``
            (``samples``: point draws per object, their estimates averaged).
        refine_box: passed to ``PoseEstimator.from_checkpoint``: False scores the network's
            boxes without the box refinement (``gpv_pose_core.refinement.box``).
        refine_handle: passed to ``PoseEstimator.from_checkpoint``: False scores the network's
            mug rotations without the handle refinement (``gpv_pose_core.refinement.handle``).
        refine_faces: likewise for the cameras' face refinement
            (``gpv_pose_core.refinement.faces``).
        refine_laptop: likewise for the laptops' refinement
            (``gpv_pose_core.refinement.laptop``).
        refine_axis: likewise for the bottles' and cans' axis refinement
            (``gpv_pose_core.refinement.axis``).
        refine_heading: likewise for the cameras' heading check
            (``gpv_pose_core.refinement.heading``).
        refine_up: likewise for the cameras' up check (``gpv_pose_core.refinement.up``).
        handle_network: False: the mug handle step without its network prior
            (``PoseEstimator(handle_network=False)``).
        return_evaluation: also return the full :class:`NocsEvaluation` (AP arrays).

    Returns:
        the summary dict (``"mean"`` and each category -> Table 1 keys, percent), or
        ``(summary, evaluation, results)`` when ``return_evaluation``.
    """
    if estimator is None:
        from gpv_pose_core.estimator import PoseEstimator

        estimator = PoseEstimator.from_checkpoint(
            checkpoint, device=device, precision=precision, seed=seed, samples=samples,
            refine_box=refine_box, refine_handle=refine_handle, refine_faces=refine_faces,
            refine_laptop=refine_laptop, refine_axis=refine_axis,
            refine_heading=refine_heading, refine_up=refine_up, handle_network=handle_network,
        )
    results = predict_dataset(
        data_root, estimator, split=split, masks=masks, max_frames=max_frames, progress=progress
    )
    if out is not None:
        from gpv_pose_core.evaluation.result_io import save_results

        save_results(out, results)
    evaluation = compute_nocs_aps(results, corrected_iou=corrected_iou)
    summary = summarize(evaluation)
    if return_evaluation:
        return summary, evaluation, results
    return summary


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``gpv-pose eval``."""
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument(
        "--results", metavar="FILE.pkl",
        help="NOCS result pickle (a list of per-image dicts) or a directory of per-image pickles",
    )
    source.add_argument(
        "--data", metavar="DIR", help="NOCS-layout dataset to run the model over and score"
    )
    parser.add_argument(
        "--checkpoint", metavar="CKPT",
        help="with --data: checkpoint (.safetensors or the authors' .pth); "
        "default: the packaged model",
    )
    parser.add_argument("--split", default="test", help="with --data: split list (default test)")
    parser.add_argument(
        "--masks", default="gt", metavar="gt|DIR",
        help="with --data: 'gt' masks, or a directory of per-image detection pickles "
        "(pred_class_ids, pred_scores, pred_masks; SPD/DualPoseNet naming accepted)",
    )
    parser.add_argument(
        "--out", metavar="results.pkl", help="with --data: write the result pickle"
    )
    parser.add_argument("--device", default="cpu", help="with --data: torch device (default cpu)")
    parser.add_argument(
        "--precision", default="auto", choices=("auto", "fp32", "bf16", "int8"),
        help="with --data: estimator precision (default auto)",
    )
    parser.add_argument("--seed", type=int, default=0, help="with --data: point-sampling seed")
    parser.add_argument(
        "--samples", type=int, default=1, metavar="S",
        help="with --data: point draws per object, their poses averaged (S times the network's "
        "work; default 1)",
    )
    add_refinement_flags(parser, "with --data: scores ")
    parser.add_argument(
        "--max-frames", type=int, default=None, metavar="N", help="with --data: first N images"
    )
    parser.add_argument("--json", metavar="OUT.json", help="write the metrics (percent) as JSON")
    parser.add_argument("--plots", metavar="DIR", help="write AP plots (PNG) into DIR")
    parser.add_argument(
        "--corrected-iou", action="store_true",
        help="use the corrected 3D IoU (per-axis bounds) instead of the NOCS reference's "
        "per-corner quirk; numbers are then NOT comparable with published ones",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Run ``gpv-pose eval``; returns the exit status (0 ok, 2 bad input)."""
    from gpv_pose_core.evaluation.result_io import load_results

    try:
        if args.results is not None:
            data_only = (["--samples"] if args.samples != 1 else []) + refinement_flags_off(args)
            if data_only:
                print(f"gpv-pose eval: {data_only[0]} needs --data, not --results",
                      file=sys.stderr)
                return 2
            for flag in ("checkpoint", "out", "max_frames"):
                if getattr(args, flag) is not None:
                    print(f"gpv-pose eval: --{flag.replace('_', '-')} needs --data, not --results",
                          file=sys.stderr)
                    return 2
            results = load_results(args.results)
            print(f"{len(results)} images from {args.results}")
            evaluation = compute_nocs_aps(results, corrected_iou=args.corrected_iou)
        else:
            _, evaluation, results = evaluate_dataset(
                args.data,
                args.checkpoint,
                split=args.split,
                masks=args.masks,
                out=args.out,
                corrected_iou=args.corrected_iou,
                device=args.device,
                precision=args.precision,
                seed=args.seed,
                max_frames=args.max_frames,
                progress=not args.no_progress,
                return_evaluation=True,
                samples=args.samples,
                **refinement_options(args),
            )
            print(f"{len(results)} images of {args.data} ({args.split})")
            if args.out:
                print(f"wrote {args.out}")
        _report(evaluation, args.json, args.plots, results)
    except (ValueError, FileNotFoundError) as err:
        # ResultFormatError, NocsDataError, CheckpointError, EstimatorInputError are ValueErrors.
        print(f"gpv-pose eval: {err}", file=sys.stderr)
        return 2
    return 0

