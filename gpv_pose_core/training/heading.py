"""``gpv-pose train-heading``: train the heading check's network of one category.

The heading check (:mod:`gpv_pose_core.refinement.heading`) asks a small PointNet
(:class:`~gpv_pose_core.model.heading_net.HeadingNet`) which turn about its predicted up axis
an object's predicted frame needs. It learns that from the training data's objects with their
true poses: each step takes ``batch_size`` objects of the category, draws ``points`` of each
object's cached points, and spoils each true pose as the pose network's errors look:

- a turn about the object's y axis: with probability ``large_turn_fraction`` anywhere in a full
  turn, else normal with ``small_turn_deg`` (the errors the network usually makes);
- a tilt of the up axis about a random horizontal axis, normal with ``tilt_deg``;
- the centre shifted (normal, ``shift_m`` per axis) and the size scaled (log-normal,
  ``size_log_sigma`` per axis).

The target is the turn that undoes the first (the tilt is left as it is: the check only turns
about y), as a distribution over the network's bins: a normal of ``label_sigma_deg`` about the
turn, wrapped round the circle; the loss is the cross-entropy. Batches are a function of
``seed`` and the step. Optimiser: AdamW with a one-cycle schedule (warm-up, cosine down).

Samples come from the same sample cache as ``gpv-pose train`` (``gpv_pose_core.training.data``);
mugs whose handle is hidden are left out (they are symmetric: no turn to learn).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from gpv_pose_core.categories import CATEGORIES, category_by_name
from gpv_pose_core.model.checkpoints import CheckpointError, save_checkpoint
from gpv_pose_core.model.heading_net import HEADING_MODEL, HeadingNet
from gpv_pose_core.refinement.heading import heading_input, turn_angles
from gpv_pose_core.training.data import ObjectSamples, TrainDataError, load_or_extract_samples

__all__ = ["HeadingTrainConfig", "HeadingTrainResult", "heading_samples", "spoiled_batch",
           "turn_targets", "train_heading", "add_arguments", "run"]


@dataclass(frozen=True)
class HeadingTrainConfig:
    """Settings of :func:`train_heading` (module docstring; angles in degrees, lengths in
    metres)."""

    category: str = "camera"
    steps: int = 3000
    batch_size: int = 64
    points: int = 512
    lr: float = 2e-3
    weight_decay: float = 1e-4
    large_turn_fraction: float = 0.5
    small_turn_deg: float = 15.0
    tilt_deg: float = 5.0
    shift_m: float = 0.01
    size_log_sigma: float = 0.08
    label_sigma_deg: float = 10.0
    bins: int = 36
    widths: tuple[int, ...] = (64, 128, 256)
    hidden: int = 128
    seed: int = 0

    def __post_init__(self) -> None:
        category_by_name(self.category)  # UnknownCategoryError (a ValueError) names the six
        for name in ("steps", "batch_size", "points"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"HeadingTrainConfig.{name} must be at least 1, got "
                                 f"{getattr(self, name)}")
        if self.batch_size < 2:
            raise ValueError("HeadingTrainConfig.batch_size must be at least 2 (batch norm)")
        if not 0.0 <= self.large_turn_fraction <= 1.0:
            raise ValueError(f"HeadingTrainConfig.large_turn_fraction must be in [0, 1], got "
                             f"{self.large_turn_fraction}")
        if self.lr <= 0 or self.label_sigma_deg <= 0:
            raise ValueError("HeadingTrainConfig.lr and label_sigma_deg must be positive")


@dataclass
class HeadingTrainResult:
    """What :func:`train_heading` gives: the trained network (eval mode), the loss every
    ``log_every`` steps (``(step, loss)``) and the steps per second."""

    network: HeadingNet
    losses: list[tuple[int, float]] = field(default_factory=list)
    steps_per_s: float = 0.0


def heading_samples(samples: ObjectSamples | list[ObjectSamples],
                    category: str) -> dict[str, Tensor]:
    """The objects of ``category`` in ``samples`` (one set or several, joined; visible-handle
    mugs only) as tensors: ``points`` ``(M, P, 3)``, ``rotation`` ``(M, 3, 3)``,
    ``translation`` ``(M, 3)``, ``size`` ``(M, 3)``.

    Raises:
        TrainDataError: no such objects, or sets with different point counts.
    """
    sets = samples if isinstance(samples, list) else [samples]
    index = category_by_name(category).id - 1
    chosen: dict[str, list[np.ndarray]] = {"points": [], "rotation": [], "translation": [],
                                           "size": []}
    for part in sets:
        keep = part.category_index == index
        if category == "mug":
            keep &= part.handle_visible
        for key in chosen:
            chosen[key].append(getattr(part, key)[keep])
    if len({part.points.shape[1] for part in sets}) > 1:
        raise TrainDataError("the sample sets hold different numbers of points per object: "
                             "extract them with the same --cache-points")
    if sum(len(p) for p in chosen["points"]) == 0:
        raise TrainDataError(
            f"the training data holds no {category} objects"
            + (" with a visible handle" if category == "mug" else "")
            + ": generate data holding them (gpv-pose synth --categories ...)")
    return {key: torch.from_numpy(np.ascontiguousarray(np.concatenate(parts), np.float32))
            for key, parts in chosen.items()}


def _about_y(angle: Tensor) -> Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    zero, one = torch.zeros_like(angle), torch.ones_like(angle)
    return torch.stack([torch.stack([c, zero, s], -1), torch.stack([zero, one, zero], -1),
                        torch.stack([-s, zero, c], -1)], -2)


def _about_axis(axis: Tensor, angle: Tensor) -> Tensor:
    """Rodrigues: ``(B, 3, 3)`` rotations by ``angle`` ``(B,)`` about unit ``axis`` ``(B, 3)``."""
    skew = torch.zeros(axis.shape[0], 3, 3, dtype=axis.dtype)
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    skew = skew - skew.transpose(1, 2)
    a = angle[:, None, None]
    return torch.eye(3, dtype=axis.dtype) + torch.sin(a) * skew + (1 - torch.cos(a)) * skew @ skew


def spoiled_batch(objects: dict[str, Tensor], config: HeadingTrainConfig,
                  generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """One batch (module docstring): ``(inputs (B, points, 3), turn_rad (B,))`` where
    ``turn_rad`` in ``[0, 2 pi)`` is the turn about the spoiled frame's y axis that undoes its
    turn (``spoiled @ R_y(turn)`` has the true heading)."""
    g, b = generator, config.batch_size
    count, cached = objects["points"].shape[:2]
    index = torch.randint(0, count, (b,), generator=g)
    if config.points <= cached:
        draw = torch.argsort(torch.rand(b, cached, generator=g), dim=1)[:, : config.points]
    else:
        draw = torch.randint(0, cached, (b, config.points), generator=g)
    points = torch.gather(objects["points"][index], 1, draw[..., None].expand(-1, -1, 3))
    large = torch.rand(b, generator=g) < config.large_turn_fraction
    turn = torch.where(large, (torch.rand(b, generator=g) * 2 - 1) * math.pi,
                       torch.randn(b, generator=g) * math.radians(config.small_turn_deg))
    axis = torch.randn(b, 3, generator=g)
    axis[:, 1] = 0.0
    axis = axis / torch.linalg.vector_norm(axis, dim=-1, keepdim=True).clamp_min(1e-9)
    tilt = _about_axis(axis, torch.randn(b, generator=g) * math.radians(config.tilt_deg))
    rotation = objects["rotation"][index] @ _about_y(turn) @ tilt
    translation = objects["translation"][index] + torch.randn(b, 3, generator=g) * config.shift_m
    size = objects["size"][index] * torch.exp(torch.randn(b, 3, generator=g)
                                              * config.size_log_sigma)
    inputs = torch.from_numpy(heading_input(points.numpy(), rotation.numpy(),
                                            translation.numpy(), size.numpy()))
    return inputs, torch.remainder(-turn, 2 * math.pi)


def turn_targets(turn_rad: Tensor, bins: int, sigma_deg: float) -> Tensor:
    """``(B, bins)`` target distributions: a normal of ``sigma_deg`` about each turn, over the
    bins' angles wrapped round the circle, normalised."""
    centres = torch.from_numpy(turn_angles(bins)).to(turn_rad.dtype)
    apart = torch.remainder(turn_rad[:, None] - centres[None] + math.pi, 2 * math.pi) - math.pi
    weight = torch.exp(-0.5 * (apart / math.radians(sigma_deg)) ** 2)
    return weight / weight.sum(-1, keepdim=True)


def train_heading(objects: dict[str, Tensor], config: HeadingTrainConfig,
                  progress: bool = False, log_every: int = 100) -> HeadingTrainResult:
    """Train a :class:`HeadingNet` on ``objects`` (:func:`heading_samples`) for
    ``config.steps`` steps; deterministic for a given seed and thread count."""
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed + 1)
    network = HeadingNet(config.bins, config.widths, config.hidden).train()
    optimiser = torch.optim.AdamW(network.parameters(), lr=config.lr / 10,
                                  weight_decay=config.weight_decay)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, config.lr,
                                                   total_steps=config.steps)
    result = HeadingTrainResult(network)
    bar: Any = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=config.steps, desc=f"train-heading {config.category}", unit="step",
                   file=sys.stderr)
    start = time.perf_counter()
    for step in range(config.steps):
        inputs, turn = spoiled_batch(objects, config, generator)
        target = turn_targets(turn, config.bins, config.label_sigma_deg).float()
        loss = -(target * F.log_softmax(network(inputs), dim=-1)).sum(-1).mean()
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        schedule.step()
        if step % log_every == 0 or step == config.steps - 1:
            result.losses.append((step, loss.item()))
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.3f}")
    if bar is not None:
        bar.close()
    result.steps_per_s = config.steps / max(time.perf_counter() - start, 1e-9)
    network.eval()
    return result


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``gpv-pose train-heading``."""
    names = ", ".join(c.name for c in CATEGORIES)
    parser.add_argument("--data", required=True, nargs="+", metavar="DIR",
                        help="training objects: one or more dataset roots in the NOCS layout "
                        "(e.g. `gpv-pose synth DIR --train N --test 0 --categories 3 6`)")
    parser.add_argument("--category", required=True,
                        help=f"the category to train it for ({names}; the estimator checks "
                        "cameras, and mugs given a mug network: HeadingRefinement(mug_weights=)")
    parser.add_argument("--out", required=True, help="the network file (.safetensors)")
    parser.add_argument("--split", default="train", help="split list of --data (default train)")
    defaults = HeadingTrainConfig()
    parser.add_argument("--steps", type=int, default=defaults.steps,
                        help=f"optimiser steps (default {defaults.steps})")
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size,
                        help=f"objects per step (default {defaults.batch_size})")
    parser.add_argument("--points", type=int, default=defaults.points,
                        help=f"points per object (default {defaults.points})")
    parser.add_argument("--lr", type=float, default=defaults.lr,
                        help=f"peak learning rate (default {defaults.lr})")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the sample cache, the batches and the initial weights")
    parser.add_argument("--max-frames", type=int, default=None,
                        help="use only the first frames of the split")
    parser.add_argument("--cache-points", type=int, default=2048,
                        help="points per object drawn into the sample cache (default 2048)")
    parser.add_argument("--cache-path", nargs="+", default=None, metavar="NPZ",
                        help="one sample cache .npz per --data root, read when it matches and "
                        "written otherwise (one `gpv-pose train` or `prune` made with the same "
                        "settings can be reused)")
    parser.add_argument("--min-points", type=int, default=50,
                        help="objects with fewer valid depth points are left out")
    parser.add_argument("--half", action="store_true", help="write fp16 weights")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Entry point of ``gpv-pose train-heading``; returns the exit status."""
    try:
        config = HeadingTrainConfig(category=args.category, steps=args.steps,
                                    batch_size=args.batch_size, points=args.points, lr=args.lr,
                                    seed=args.seed)
    except ValueError as err:
        print(f"gpv-pose train-heading: {err}", file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    caches = args.cache_path or [None] * len(args.data)
    if len(caches) != len(args.data):
        print(f"gpv-pose train-heading: {len(caches)} --cache-path for {len(args.data)} --data "
              "roots: give one per root, or none", file=sys.stderr)
        return 2
    progress = not args.no_progress and sys.stderr.isatty()
    try:
        samples = [load_or_extract_samples(
            root, args.split, cache, args.cache_points, args.min_points, args.seed,
            max_frames=args.max_frames, progress=progress)
            for root, cache in zip(args.data, caches, strict=True)]
        objects = heading_samples(samples, config.category)
        result = train_heading(objects, config, progress)
        frames = f"{args.split} of {', '.join(args.data)}"
        if args.max_frames:
            frames += f" (first {args.max_frames} frames of each)"
        metadata = {"model": HEADING_MODEL, "category": config.category,
                    **result.network.config(), "trained_on": frames,
                    "objects": int(objects["points"].shape[0]),
                    "training": {k: (list(v) if isinstance(v, tuple) else v)
                                 for k, v in asdict(config).items()},
                    "final_loss": round(result.losses[-1][1], 4)}
        path = save_checkpoint(args.out, result.network, metadata, half=args.half)
    except (CheckpointError, TrainDataError, ValueError, OSError) as err:
        print(f"gpv-pose train-heading: {err}", file=sys.stderr)
        return 1
    print(f"gpv-pose train-heading: {config.category} heading network -> {Path(path)}: "
          f"{objects['points'].shape[0]} objects, {config.steps} steps "
          f"({result.steps_per_s:.2f} steps/s), loss {result.losses[0][1]:.3f} -> "
          f"{result.losses[-1][1]:.3f}")
    return 0
