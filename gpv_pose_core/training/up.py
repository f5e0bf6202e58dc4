"""``gpv-pose train-up``: train the up check's network of one category.

The up check (:mod:`gpv_pose_core.refinement.up`) asks a small PointNet
(:class:`~gpv_pose_core.model.up_net.UpNet`) where an object's true up axis lies in its
predicted frame. It learns that from the training data's objects with their true poses, as
the heading network does (:mod:`gpv_pose_core.training.heading`, whose objects, draws and
spoils it shares; every mug, its handle seen or not): each step takes ``batch_size`` objects
of the category, draws ``points`` of each one's cached points and spoils each true pose:

- a turn about the object's y axis: with probability ``large_turn_fraction`` anywhere in a full
  turn, else normal with ``small_turn_deg`` (the heading errors it must not mind);
- a tilt of the up axis about a random horizontal axis, normal with ``tilt_deg``;
- the centre shifted (normal, ``shift_m`` per axis) and the size scaled (log-normal,
  ``size_log_sigma`` per axis).

The target is the true y axis in the spoiled frame (the turn about y leaves it alone: it is
the tilt's inverse applied to y); the loss is one minus the cosine between it and the
network's. Batches are a function of ``seed`` and the step. Optimiser: AdamW with a one-cycle
schedule (warm-up, cosine down).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor

from gpv_pose_core.model.checkpoints import CheckpointError
from gpv_pose_core.model.up_net import UP_MODEL, UpNet
from gpv_pose_core.training.data import TrainDataError
from gpv_pose_core.training.heading import (
    CheckTrainConfig,
    add_object_arguments,
    cache_paths,
    fit,
    read_objects,
    save_trained,
    spoiled_objects,
)

__all__ = ["UpTrainConfig", "UpTrainResult", "spoiled_up_batch", "train_up", "add_arguments",
           "run"]


@dataclass(frozen=True)
class UpTrainConfig(CheckTrainConfig):
    """Settings of :func:`train_up` (module docstring): those of
    :class:`~gpv_pose_core.training.heading.CheckTrainConfig`, with the spoils of this
    network."""

    large_turn_fraction: float = 0.3
    small_turn_deg: float = 10.0
    tilt_deg: float = 7.0


@dataclass
class UpTrainResult:
    """What :func:`train_up` gives: the trained network (eval mode), the loss every
    ``log_every`` steps (``(step, loss)``) and the steps per second."""

    network: UpNet
    losses: list[tuple[int, float]] = field(default_factory=list)
    steps_per_s: float = 0.0


def spoiled_up_batch(objects: dict[str, Tensor], config: UpTrainConfig,
                     generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """One batch (module docstring): ``(inputs (B, points, 3), up (B, 3))``, ``up`` the true y
    axis in each spoiled frame (unit vectors)."""
    inputs, _, tilt = spoiled_objects(objects, config, generator)
    # spoiled = true @ R_y @ T, so the true y in the spoiled frame is T^T R_y^T e_y = T^T e_y
    return inputs, tilt[:, 1, :]


def train_up(objects: dict[str, Tensor], config: UpTrainConfig, progress: bool = False,
             log_every: int = 100) -> UpTrainResult:
    """Train an :class:`UpNet` on ``objects`` (``training.heading.heading_samples``) for
    ``config.steps`` steps; deterministic for a given seed and thread count."""
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed + 1)
    network = UpNet(config.widths, config.hidden).train()

    def batch_loss() -> Tensor:
        inputs, up = spoiled_up_batch(objects, config, generator)
        return (1.0 - (network(inputs) * up).sum(-1)).mean()

    losses, steps_per_s = fit(network, config, batch_loss, f"train-up {config.category}",
                              progress, log_every)
    return UpTrainResult(network, losses, steps_per_s)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``gpv-pose train-up``."""
    defaults = UpTrainConfig()
    add_object_arguments(parser, "the up network", defaults)
    parser.add_argument("--tilt-deg", type=float, default=defaults.tilt_deg,
                        help="spread of the training tilts, degrees (default "
                        f"{defaults.tilt_deg})")


def run(args: argparse.Namespace) -> int:
    """Entry point of ``gpv-pose train-up``; returns the exit status."""
    try:
        config = UpTrainConfig(category=args.category, steps=args.steps,
                               batch_size=args.batch_size, points=args.points, lr=args.lr,
                               tilt_deg=args.tilt_deg, widths=tuple(args.widths),
                               hidden=args.hidden, seed=args.seed)
        cache_paths(args)
    except ValueError as err:
        print(f"gpv-pose train-up: {err}", file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    progress = not args.no_progress and sys.stderr.isatty()
    try:
        # every mug: its up axis shows whether or not its handle does
        objects, frames = read_objects(args, config.category, progress,
                                       visible_handles_only=False)
        result = train_up(objects, config, progress)
        path = save_trained(args, result.network, result.network.config(), UP_MODEL, config,
                            objects, frames, result.losses)
    except (CheckpointError, TrainDataError, ValueError, OSError) as err:
        print(f"gpv-pose train-up: {err}", file=sys.stderr)
        return 1
    print(f"gpv-pose train-up: {config.category} up network -> {Path(path)}: "
          f"{objects['points'].shape[0]} objects, {config.steps} steps "
          f"({result.steps_per_s:.2f} steps/s), loss {result.losses[0][1]:.4f} -> "
          f"{result.losses[-1][1]:.4f}")
    return 0
