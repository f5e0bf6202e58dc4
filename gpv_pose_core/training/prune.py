"""``gpv-pose prune``: a model with narrower pose heads, without training.

Runs a trained model over objects of a training set (calibration), then keeps ``--width`` of
each pose head's hidden channels and refits the heads' second layers to what the dropped ones
gave (:func:`gpv_pose_core.model.pruning.prune_heads_reconstructed`: channel pruning with
least-squares reconstruction). The result is an ordinary checkpoint: ``PoseEstimator``, the
node (``-p checkpoint:=FILE``), ``gpv-pose eval`` / ``bench`` and ``gpv-pose train --init`` take
it; its metadata keeps the source model's (points per object, categories) and says how it was
pruned.

Calibration objects come from the same sample cache as training (``gpv_pose_core.training.data``:
each object's valid depth points inside its mask, ``--cache-points`` of them drawn once); each
calibration object then contributes ``--points`` of them (default: the model's own point count).
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gpv_pose_core.model.checkpoints import (
    RESERVED_METADATA_KEYS,
    CheckpointError,
    load_network,
    read_metadata,
    resolve_checkpoint,
    save_checkpoint,
)
from gpv_pose_core.model.network import HEAD_WIDTH_STEP, GPVNet
from gpv_pose_core.model.pruning import (
    HeadReconstruction,
    check_prune_width,
    collect_head_statistics,
    prune_heads_reconstructed,
)
from gpv_pose_core.training.data import (
    ObjectSamples,
    TrainDataError,
    draw_cached_points,
    load_or_extract_samples,
)

__all__ = ["PruneResult", "add_arguments", "calibration_batches", "prunable_network",
           "prune_checkpoint", "run"]

def calibration_batches(
    samples: ObjectSamples,
    objects: int,
    num_points: int,
    batch_size: int = 32,
    seed: int = 0,
) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
    """``(points (B, num_points, 3) float32 metres camera frame, category_index (B,))`` batches of
    ``objects`` objects of ``samples`` chosen at random (all of them when there are fewer), each
    object's points drawn from its cached ones (without repeats where it holds enough)."""
    rng = np.random.default_rng(seed)
    count = min(int(objects), len(samples))
    chosen = np.sort(rng.choice(len(samples), count, replace=False))
    for start in range(0, count, batch_size):
        index = chosen[start : start + batch_size]
        points = draw_cached_points(samples.points[index], num_points, rng)
        yield (torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32)),
               torch.from_numpy(samples.category_index[index]))


@dataclass(frozen=True)
class PruneResult:
    """What :func:`prune_checkpoint` wrote: the file, the new head width, the calibration's
    object and point counts, and each head's :class:`HeadReconstruction`."""

    path: Path
    width: int
    objects: int
    num_points: int
    heads: dict[str, HeadReconstruction]


def prunable_network(checkpoint: str | Path, width: int) -> GPVNet:
    """The network of ``checkpoint`` (a packaged model's name or a file), after checking that
    its pose heads can be narrowed to ``width`` channels: a positive multiple of
    ``HEAD_WIDTH_STEP`` below their own width.

    Raises:
        CheckpointError: the model cannot be read.
        ValueError: a width that is not such a multiple, or not below the heads' own.
    """
    network = load_network(resolve_checkpoint(checkpoint))
    check_prune_width(network, width, "prune")
    if int(width) == network.head_width:
        raise ValueError(
            f"prune: {checkpoint}'s pose heads already have {network.head_width} channels "
            f"(nothing to prune); choose a smaller --width, a multiple of {HEAD_WIDTH_STEP}")
    return network


def prune_checkpoint(
    checkpoint: str | Path,
    samples: ObjectSamples,
    width: int,
    out: str | Path,
    objects: int = 1000,
    num_points: int | None = None,
    batch_size: int = 32,
    seed: int = 0,
    ridge: float = 1e-3,
    half: bool = False,
    description: str = "",
    progress: bool = False,
) -> PruneResult:
    """Prune ``checkpoint``'s pose heads to ``width`` channels, calibrated on ``samples``; write
    the model to ``out`` (fp16 with ``half``).

    Args:
        checkpoint: a packaged model's name or a checkpoint file.
        samples: calibration objects (``load_or_extract_samples`` of a training set).
        width: hidden channels to keep (a multiple of 32, below the model's own).
        out: the new checkpoint (``.safetensors``).
        objects, num_points, batch_size, seed: see :func:`calibration_batches`; ``num_points``
            None: the model's own (``num_points_train``, else 1028).
        ridge: see :func:`~gpv_pose_core.model.pruning.reconstruct_head`.
        description: where the calibration objects came from, for the metadata.
        progress: a progress bar over the calibration batches (stderr).

    Raises:
        CheckpointError: the model cannot be read.
        ValueError: a bad width, no calibration objects.
    """
    from gpv_pose_core.estimator import checkpoint_num_points

    metadata = read_metadata(resolve_checkpoint(checkpoint))
    network = prunable_network(checkpoint, width)
    if len(samples) == 0:
        raise ValueError("prune: the calibration data holds no objects")
    points = int(num_points) if num_points else checkpoint_num_points(metadata)
    count = min(int(objects), len(samples))
    batches: Any = calibration_batches(samples, count, points, batch_size, seed)
    if progress:
        from tqdm import tqdm

        batches = tqdm(batches, total=math.ceil(count / batch_size), desc="calibration",
                       unit="batch", file=sys.stderr)
    statistics = collect_head_statistics(network, batches, seed)
    pruned, heads = prune_heads_reconstructed(network, width, statistics, ridge)
    kept = {key: value for key, value in metadata.items() if key not in RESERVED_METADATA_KEYS}
    kept["pruning"] = {
        "from": str(checkpoint),
        "from_head_width": network.head_width,
        "head_width": int(width),
        "method": "backward elimination + least-squares second layer (gpv-pose prune)",
        "calibration": description,
        "calibration_objects": count,
        "calibration_points": points,
        "seed": int(seed),
        "ridge": float(ridge),
        "relative_error": {name: round(r.error, 6) for name, r in heads.items()},
    }
    written = save_checkpoint(out, pruned, kept, half=half)
    return PruneResult(written, int(width), count, points, heads)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``gpv-pose prune``."""
    parser.add_argument("--checkpoint", default="fast",
                        help="the model to prune: a packaged name (default, fast) or a file "
                        "(default: fast)")
    parser.add_argument("--data", required=True,
                        help="calibration objects: a dataset root in the NOCS layout (e.g. "
                        "`gpv-pose synth DIR --train N --test 0`)")
    parser.add_argument("--split", default="train", help="split list of --data (default train)")
    parser.add_argument("--width", type=int, required=True, metavar="H",
                        help="hidden channels each pose head keeps (a multiple of 32, below "
                             "the model's own: 512 for the packaged models)")
    parser.add_argument("--out", required=True, help="the new checkpoint (.safetensors)")
    parser.add_argument("--objects", type=int, default=1000,
                        help="calibration objects (default 1000)")
    parser.add_argument("--points", type=int, default=None,
                        help="points per calibration object (default: the model's)")
    parser.add_argument("--batch-size", type=int, default=32, help="objects per batch")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the sample cache, the object choice and the draws")
    parser.add_argument("--ridge", type=float, default=1e-3,
                        help="ridge of the least squares, times the mean activation variance")
    parser.add_argument("--max-frames", type=int, default=None,
                        help="use only the first frames of the split")
    parser.add_argument("--cache-points", type=int, default=2048,
                        help="points per object drawn into the sample cache (default 2048)")
    parser.add_argument("--cache-path", default=None,
                        help="sample cache .npz, read when it matches and written otherwise "
                        "(the one `gpv-pose train` made with the same settings can be reused)")
    parser.add_argument("--min-points", type=int, default=50,
                        help="objects with fewer valid depth points are left out")
    parser.add_argument("--half", action="store_true", help="write fp16 weights")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Entry point of ``gpv-pose prune``; returns the exit status."""
    if args.objects < 1 or args.batch_size < 1 or (args.points is not None and args.points < 1):
        print("gpv-pose prune: --objects, --batch-size and --points must be at least 1",
              file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    progress = not args.no_progress and sys.stderr.isatty()
    try:
        prunable_network(args.checkpoint, args.width)  # before the data: reading it takes minutes
        samples = load_or_extract_samples(
            args.data, args.split, args.cache_path, args.cache_points, args.min_points,
            args.seed, max_frames=args.max_frames, progress=progress)
        frames = f"{args.split} of {args.data}"
        if args.max_frames:
            frames += f" (first {args.max_frames} frames)"
        result = prune_checkpoint(
            args.checkpoint, samples, args.width, args.out, args.objects, args.points,
            args.batch_size, args.seed, args.ridge, args.half, frames, progress)
    except (CheckpointError, TrainDataError, ValueError, OSError) as err:
        print(f"gpv-pose prune: {err}", file=sys.stderr)
        return 1
    errors = ", ".join(f"{name} {100.0 * r.error:.2f} % (kept columns alone "
                       f"{100.0 * r.plain_error:.1f} %)" for name, r in result.heads.items())
    print(f"gpv-pose prune: {args.checkpoint} -> {result.path}: pose heads {result.width} "
          f"channels, calibrated on {result.objects} objects x {result.num_points} points; "
          f"second-layer error {errors}")
    return 0
