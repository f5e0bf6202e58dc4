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
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gpv_pose_core.categories import CATEGORIES, category_by_name
from gpv_pose_core.model.checkpoints import CheckpointError, save_checkpoint
from gpv_pose_core.model.heading_net import HEADING_MODEL, HeadingNet
from gpv_pose_core.refinement.heading import heading_input, turn_angles
from gpv_pose_core.training.data import ObjectSamples, TrainDataError, load_or_extract_samples

__all__ = ["CheckTrainConfig", "HeadingTrainConfig", "HeadingTrainResult", "heading_samples",
           "rotations_about_y", "rotations_about_axis", "drawn_objects", "random_tilts",
           "spoiled_inputs", "spoiled_objects", "spoiled_batch", "turn_targets", "train_heading",
           "fit", "save_trained", "add_arguments", "add_object_arguments", "cache_paths",
           "read_objects", "run"]


@dataclass(frozen=True)
class CheckTrainConfig:
    """The settings the heading and up networks' training share (module docstring; angles in
    degrees, lengths in metres): the category, the steps and their batches, the optimiser,
    the spoils and the network's shape."""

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
    widths: tuple[int, ...] = (64, 128, 256)
    hidden: int = 128
    seed: int = 0

    def __post_init__(self) -> None:
        name = type(self).__name__
        category_by_name(self.category)  # UnknownCategoryError (a ValueError) names the six
        for field_name in ("steps", "batch_size", "points"):
            if int(getattr(self, field_name)) < 1:
                raise ValueError(f"{name}.{field_name} must be at least 1, got "
                                 f"{getattr(self, field_name)}")
        if self.batch_size < 2:
            raise ValueError(f"{name}.batch_size must be at least 2 (batch norm)")
        if not 0.0 <= self.large_turn_fraction <= 1.0:
            raise ValueError(f"{name}.large_turn_fraction must be in [0, 1], got "
                             f"{self.large_turn_fraction}")
        if self.lr <= 0 or self.tilt_deg < 0:
            raise ValueError(f"{name}.lr must be positive and tilt_deg not negative")
        if not self.widths or min(self.widths) < 1 or self.hidden < 1:
            raise ValueError(f"{name}: widths must be one or more positive channel counts "
                             f"and hidden positive, got {self.widths}, {self.hidden}")


@dataclass(frozen=True)
class HeadingTrainConfig(CheckTrainConfig):
    """Settings of :func:`train_heading` (module docstring): :class:`CheckTrainConfig`'s, and
    the targets' spread and the network's bins."""

    label_sigma_deg: float = 10.0
    bins: int = 36

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.label_sigma_deg <= 0:
            raise ValueError("HeadingTrainConfig.label_sigma_deg must be positive")


@dataclass
class HeadingTrainResult:
    """What :func:`train_heading` gives: the trained network (eval mode), the loss every
    ``log_every`` steps (``(step, loss)``) and the steps per second."""

    network: HeadingNet
    losses: list[tuple[int, float]] = field(default_factory=list)
    steps_per_s: float = 0.0


def heading_samples(samples: ObjectSamples | list[ObjectSamples], category: str,
                    visible_handles_only: bool = True) -> dict[str, Tensor]:
    """The objects of ``category`` in ``samples`` (one set or several, joined; mugs with a
    visible handle only, unless ``visible_handles_only`` is False) as tensors: ``points``
    ``(M, P, 3)``, ``rotation`` ``(M, 3, 3)``, ``translation`` ``(M, 3)``, ``size`` ``(M, 3)``.

    Raises:
        TrainDataError: no such objects, or sets with different point counts.
    """
    sets = samples if isinstance(samples, list) else [samples]
    index = category_by_name(category).id - 1
    chosen: dict[str, list[np.ndarray]] = {"points": [], "rotation": [], "translation": [],
                                           "size": []}
    for part in sets:
        keep = part.category_index == index
        if category == "mug" and visible_handles_only:
            keep &= part.handle_visible
        for key in chosen:
            chosen[key].append(getattr(part, key)[keep])
    if len({part.points.shape[1] for part in sets}) > 1:
        raise TrainDataError("the sample sets hold different numbers of points per object: "
                             "extract them with the same --cache-points")
    if sum(len(p) for p in chosen["points"]) == 0:
        raise TrainDataError(
            f"the training data holds no {category} objects"
            + (" with a visible handle" if category == "mug" and visible_handles_only else "")
            + ": generate data holding them (gpv-pose synth --categories ...)")
    return {key: torch.from_numpy(np.ascontiguousarray(np.concatenate(parts), np.float32))
            for key, parts in chosen.items()}


def rotations_about_y(angle: Tensor) -> Tensor:
    """``(B, 3, 3)`` right-handed rotations by ``angle`` ``(B,)`` (radians) about y."""
    c, s = torch.cos(angle), torch.sin(angle)
    zero, one = torch.zeros_like(angle), torch.ones_like(angle)
    return torch.stack([torch.stack([c, zero, s], -1), torch.stack([zero, one, zero], -1),
                        torch.stack([-s, zero, c], -1)], -2)


def rotations_about_axis(axis: Tensor, angle: Tensor) -> Tensor:
    """Rodrigues: ``(B, 3, 3)`` rotations by ``angle`` ``(B,)`` about unit ``axis`` ``(B, 3)``."""
    skew = torch.zeros(axis.shape[0], 3, 3, dtype=axis.dtype)
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    skew = skew - skew.transpose(1, 2)
    a = angle[:, None, None]
    return torch.eye(3, dtype=axis.dtype) + torch.sin(a) * skew + (1 - torch.cos(a)) * skew @ skew


def drawn_objects(objects: dict[str, Tensor], batch_size: int, points: int,
                  generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """``(index (B,), points (B, points, 3))``: ``batch_size`` objects of ``objects``
    (:func:`heading_samples`) drawn at random, each with ``points`` of its cached points
    (without repeats where it has enough)."""
    count, cached = objects["points"].shape[:2]
    index = torch.randint(0, count, (batch_size,), generator=generator)
    if points <= cached:
        order = torch.argsort(torch.rand(batch_size, cached, generator=generator), dim=1)
        draw = order[:, :points]
    else:
        draw = torch.randint(0, cached, (batch_size, points), generator=generator)
    chosen = torch.gather(objects["points"][index], 1, draw[..., None].expand(-1, -1, 3))
    return index, chosen


def random_tilts(batch_size: int, sigma_deg: float, generator: torch.Generator) -> Tensor:
    """``(B, 3, 3)`` tilts of the up axis: about a random horizontal axis (in the xz plane),
    by a normal angle of ``sigma_deg`` degrees."""
    axis = torch.randn(batch_size, 3, generator=generator)
    axis[:, 1] = 0.0
    axis = axis / torch.linalg.vector_norm(axis, dim=-1, keepdim=True).clamp_min(1e-9)
    return rotations_about_axis(axis, torch.randn(batch_size, generator=generator)
                                * math.radians(sigma_deg))


def spoiled_inputs(objects: dict[str, Tensor], index: Tensor, points: Tensor, rotation: Tensor,
                   shift_m: float, size_log_sigma: float, generator: torch.Generator) -> Tensor:
    """The network inputs ``(B, N, 3)`` of the drawn ``points`` in the spoiled frames
    ``rotation`` ``(B, 3, 3)``, with each object's centre shifted (normal, ``shift_m`` per
    axis) and size scaled (log-normal, ``size_log_sigma`` per axis)."""
    batch = index.shape[0]
    shift = torch.randn(batch, 3, generator=generator) * shift_m
    translation = objects["translation"][index] + shift
    size = objects["size"][index] * torch.exp(torch.randn(batch, 3, generator=generator)
                                              * size_log_sigma)
    return torch.from_numpy(heading_input(points.numpy(), rotation.numpy(), translation.numpy(),
                                          size.numpy()))


def spoiled_objects(objects: dict[str, Tensor], config: CheckTrainConfig,
                    generator: torch.Generator) -> tuple[Tensor, Tensor, Tensor]:
    """``batch_size`` objects drawn and spoiled (module docstring): ``(inputs (B, points, 3),
    turn_rad (B,), tilt (B, 3, 3))``, each spoiled frame ``true @ R_y(turn) @ tilt``."""
    g, b = generator, config.batch_size
    index, points = drawn_objects(objects, b, config.points, g)
    large = torch.rand(b, generator=g) < config.large_turn_fraction
    turn = torch.where(large, (torch.rand(b, generator=g) * 2 - 1) * math.pi,
                       torch.randn(b, generator=g) * math.radians(config.small_turn_deg))
    tilt = random_tilts(b, config.tilt_deg, g)
    rotation = objects["rotation"][index] @ rotations_about_y(turn) @ tilt
    inputs = spoiled_inputs(objects, index, points, rotation, config.shift_m,
                            config.size_log_sigma, g)
    return inputs, turn, tilt


def spoiled_batch(objects: dict[str, Tensor], config: HeadingTrainConfig,
                  generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """One batch (module docstring): ``(inputs (B, points, 3), turn_rad (B,))`` where
    ``turn_rad`` in ``[0, 2 pi)`` is the turn about the spoiled frame's y axis that undoes its
    turn (``spoiled @ R_y(turn)`` has the true heading)."""
    inputs, turn, _ = spoiled_objects(objects, config, generator)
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

    def batch_loss() -> Tensor:
        inputs, turn = spoiled_batch(objects, config, generator)
        target = turn_targets(turn, config.bins, config.label_sigma_deg).float()
        return -(target * F.log_softmax(network(inputs), dim=-1)).sum(-1).mean()

    losses, steps_per_s = fit(network, config, batch_loss, f"train-heading {config.category}",
                              progress, log_every)
    return HeadingTrainResult(network, losses, steps_per_s)


def fit(network: nn.Module, config: CheckTrainConfig, batch_loss: Callable[[], Tensor],
        description: str, progress: bool = False,
        log_every: int = 100) -> tuple[list[tuple[int, float]], float]:
    """Train ``network`` for ``config.steps`` steps on ``batch_loss()`` (one new batch's loss
    each call): AdamW (``config.lr`` peak, ``config.weight_decay``) with a one-cycle schedule;
    a progress bar named ``description`` when ``progress``. Leaves the network in eval mode.

    Returns:
        ``(losses, steps_per_s)``: the loss every ``log_every`` steps and at the last,
        ``(step, loss)``, and the steps per second.
    """
    network.train()
    optimiser = torch.optim.AdamW(network.parameters(), lr=config.lr / 10,
                                  weight_decay=config.weight_decay)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, config.lr,
                                                   total_steps=config.steps)
    losses: list[tuple[int, float]] = []
    bar: Any = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=config.steps, desc=description, unit="step", file=sys.stderr)
    start = time.perf_counter()
    for step in range(config.steps):
        loss = batch_loss()
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        schedule.step()
        if step % log_every == 0 or step == config.steps - 1:
            losses.append((step, loss.item()))
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.4f}")
    if bar is not None:
        bar.close()
    network.eval()
    return losses, config.steps / max(time.perf_counter() - start, 1e-9)


def save_trained(args: argparse.Namespace, network: nn.Module, shape: dict[str, Any], model: str,
                 config: CheckTrainConfig, objects: dict[str, Tensor], frames: str,
                 losses: list[tuple[int, float]]) -> Path:
    """Write a trained check network to ``args.out`` (fp16 with ``args.half``) with its
    metadata: ``model``, the category, the network's ``shape`` (its ``config()``), what it was
    trained on, how many objects, every training setting and the final loss."""
    metadata = {"model": model, "category": config.category, **shape,
                "trained_on": frames, "objects": int(objects["points"].shape[0]),
                "training": {k: (list(v) if isinstance(v, tuple) else v)
                             for k, v in asdict(config).items()},
                "final_loss": round(losses[-1][1], 5)}
    return save_checkpoint(args.out, network, metadata, half=args.half)


def add_object_arguments(parser: argparse.ArgumentParser, what: str,
                         defaults: CheckTrainConfig) -> None:
    """The arguments of ``gpv-pose train-heading`` and ``train-up`` that say which objects to
    train on, for how long and how to write the network (``what``: the network, for the help
    texts; ``defaults``: the command's configuration class's defaults)."""
    names = ", ".join(c.name for c in CATEGORIES)
    parser.add_argument("--data", required=True, nargs="+", metavar="DIR",
                        help="training objects: one or more dataset roots in the NOCS layout "
                        "(e.g. `gpv-pose synth DIR --train N --test 0 --categories 3 6`)")
    parser.add_argument("--category", required=True,
                        help=f"the category to train {what} for ({names})")
    parser.add_argument("--out", required=True, help=f"{what}'s file (.safetensors)")
    parser.add_argument("--split", default="train", help="split list of --data (default train)")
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
    parser.add_argument("--steps", type=int, default=defaults.steps,
                        help=f"optimiser steps (default {defaults.steps})")
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size,
                        help=f"objects per step (default {defaults.batch_size})")
    parser.add_argument("--points", type=int, default=defaults.points,
                        help=f"points per object (default {defaults.points})")
    parser.add_argument("--lr", type=float, default=defaults.lr,
                        help=f"peak learning rate (default {defaults.lr})")
    widths = " ".join(str(w) for w in defaults.widths)
    parser.add_argument("--widths", type=int, nargs="+", default=list(defaults.widths),
                        metavar="C", help="channels of the network's per-point layers "
                        f"(default {widths}; the estimator's int8 path takes three or more "
                        "layers, each a multiple of 4 channels and the last of 16)")
    parser.add_argument("--hidden", type=int, default=defaults.hidden,
                        help=f"channels of its first dense layer (default {defaults.hidden})")


def cache_paths(args: argparse.Namespace) -> list[str | None]:
    """The sample cache of each ``--data`` root of :func:`add_object_arguments`' parsed
    ``args`` (None: no cache).

    Raises:
        ValueError: not one ``--cache-path`` per ``--data`` root.
    """
    caches = args.cache_path or [None] * len(args.data)
    if len(caches) != len(args.data):
        raise ValueError(f"{len(caches)} --cache-path for {len(args.data)} --data roots: give "
                         "one per root, or none")
    return list(caches)


def read_objects(args: argparse.Namespace, category: str, progress: bool,
                 visible_handles_only: bool = True) -> tuple[dict[str, Tensor], str]:
    """The objects of ``category`` in the roots of :func:`add_object_arguments`' parsed
    ``args`` (:func:`heading_samples`, ``visible_handles_only`` passed on) and the text the
    network's metadata says they were (``trained_on``).

    Raises:
        ValueError: not one ``--cache-path`` per ``--data`` root.
        TrainDataError, OSError: the data cannot be read.
    """
    caches = cache_paths(args)
    samples = [load_or_extract_samples(
        root, args.split, cache, args.cache_points, args.min_points, args.seed,
        max_frames=args.max_frames, progress=progress)
        for root, cache in zip(args.data, caches, strict=True)]
    frames = f"{args.split} of {', '.join(args.data)}"
    if args.max_frames:
        frames += f" (first {args.max_frames} frames of each)"
    return heading_samples(samples, category, visible_handles_only), frames


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``gpv-pose train-heading``."""
    add_object_arguments(parser, "the heading network", HeadingTrainConfig())


def run(args: argparse.Namespace) -> int:
    """Entry point of ``gpv-pose train-heading``; returns the exit status."""
    try:
        config = HeadingTrainConfig(category=args.category, steps=args.steps,
                                    batch_size=args.batch_size, points=args.points, lr=args.lr,
                                    widths=tuple(args.widths), hidden=args.hidden,
                                    seed=args.seed)
        cache_paths(args)
    except ValueError as err:
        print(f"gpv-pose train-heading: {err}", file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    progress = not args.no_progress and sys.stderr.isatty()
    try:
        objects, frames = read_objects(args, config.category, progress)
        result = train_heading(objects, config, progress)
        path = save_trained(args, result.network, result.network.config(), HEADING_MODEL,
                            config, objects, frames, result.losses)
    except (CheckpointError, TrainDataError, ValueError, OSError) as err:
        print(f"gpv-pose train-heading: {err}", file=sys.stderr)
        return 1
    print(f"gpv-pose train-heading: {config.category} heading network -> {Path(path)}: "
          f"{objects['points'].shape[0]} objects, {config.steps} steps "
          f"({result.steps_per_s:.2f} steps/s), loss {result.losses[0][1]:.3f} -> "
          f"{result.losses[-1][1]:.3f}")
    return 0
