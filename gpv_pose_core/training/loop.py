"""``gpv-pose train``: train GPV-Pose on a NOCS-layout dataset (our synthetic data, CAMERA25, ...).

One run writes into ``--out``:

- ``checkpoints/step_XXXXXXX.safetensors`` every ``checkpoint_every`` steps and at the end, plus
  ``latest.safetensors`` (the model, via ``gpv_pose_core.model.checkpoints.save_checkpoint``;
  metadata
  holds the step, the config and the training point count);
- ``train_state.pt``: optimiser, scheduler, step and RNG states for exact resume (``--resume``;
  read with ``torch.load(weights_only=True)``);
- ``train_log.csv``: one row per ``log_every`` steps (mean of each loss term over those steps,
  learning rate, steps per second); ``eval_log.csv`` when ``eval_every`` > 0;
- ``config.yaml``: the resolved configuration; TensorBoard events under ``tb/`` when asked for
  and installed.

Devices: CPU by default, CUDA when present (``device: auto``). Under ``torchrun`` (WORLD_SIZE > 1)
the process group is initialised from the environment (NCCL on CUDA, else Gloo), the model is
wrapped in DistributedDataParallel, each rank trains on its shard of every global batch, and only
rank 0 logs and writes files.

Exact resume: batches and augmentation are functions of (seed, step, rank)
(``gpv_pose_core.training.data``); the network's own random draws (pooling subsets, dropout) come
from the default generator, whose state is saved with every checkpoint. Training 2k steps
equals training k, resuming and training k more.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import gc
import math
import os
import signal
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import yaml

from gpv_pose_core.training.config import TrainConfig, TrainConfigError, load_train_config

__all__ = ["TrainError", "TrainResult", "add_arguments", "run", "train"]

STATE_FILE = "train_state.pt"
STATE_VERSION = 1
_BUDGET_CALIBRATION_STEPS = 10


class TrainError(RuntimeError):
    """A training run that cannot start or continue (bad resume state, no data, ...)."""


@dataclass
class TrainResult:
    """What a run did: the last step reached, the final checkpoint, the mean total loss of the
    first and last logged windows, and the measured speed (steps per second, excluding the
    first step)."""

    step: int
    checkpoint: Path | None
    first_loss: float
    last_loss: float
    steps_per_second: float


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``gpv-pose train``."""
    parser.add_argument("--data", help="dataset root in the NOCS layout (overrides the config)")
    parser.add_argument("--out", help="run folder for checkpoints, logs and resume state")
    parser.add_argument("--config", help="YAML config (default: config/train_default.yaml; "
                        "with --resume: the run's OUT/config.yaml)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE",
                        help="override a config option, e.g. --set loss.use_pc=false "
                             "(repeatable)")
    parser.add_argument("--steps", type=int, help="optimiser steps of the whole run")
    parser.add_argument("--batch-size", type=int, help="objects per step (per rank)")
    parser.add_argument("--num-points", type=int, help="points per object while training")
    parser.add_argument("--lr", type=float, help="base learning rate")
    parser.add_argument("--seed", type=int, help="seed of everything random")
    parser.add_argument("--workers", type=int, help="DataLoader worker processes")
    parser.add_argument("--threads", type=int, help="torch CPU threads (0: default)")
    parser.add_argument("--device", help="auto, cpu, cuda, cuda:N")
    parser.add_argument("--precision", choices=("fp32", "bf16"), help="compute precision")
    parser.add_argument("--max-frames", type=int, help="use only the first frames of the list")
    parser.add_argument("--init", dest="init_checkpoint", metavar="CKPT",
                        help="start from these weights, a packaged model's name (default, fast) "
                        "or a model file (fresh optimiser and schedule)")
    parser.add_argument("--head-width", type=int, metavar="H",
                        help="hidden channels of the three pose heads (a multiple of 32; "
                        "default: the --init model's, else 1024); below the --init model's, its "
                        "heads are pruned to their most important channels first")
    parser.add_argument("--cache-path", help="sample cache .npz (default: OUT/cache/...)")
    parser.add_argument("--no-cache", action="store_true",
                        help="re-read and re-sample frames for every batch")
    parser.add_argument("--checkpoint-every", type=int, help="steps between checkpoints")
    parser.add_argument("--log-every", type=int, help="steps between CSV rows")
    parser.add_argument("--time-budget-min", type=float,
                        help="fit the run into this many minutes: after 10 timed steps the "
                             "step count (and the schedule) shrinks to what fits")
    parser.add_argument("--resume", nargs="?", const="", default=None, metavar="STATE",
                        help="continue from OUT/train_state.pt (or the given state file)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


_FLAG_TO_OPTION = {
    "data": "data",
    "out": "out",
    "steps": "steps",
    "batch_size": "batch_size",
    "num_points": "num_points",
    "lr": "lr",
    "seed": "seed",
    "workers": "num_workers",
    "threads": "threads",
    "device": "device",
    "precision": "precision",
    "max_frames": "max_frames",
    "init_checkpoint": "init_checkpoint",
    "head_width": "head_width",
    "cache_path": "cache_path",
    "checkpoint_every": "checkpoint_every",
    "log_every": "log_every",
    "time_budget_min": "time_budget_min",
}


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """Resolve the config file, ``--set`` overrides and explicit flags (in that order).

    With ``--resume`` and no ``--config``, the config file is the run's own ``OUT/config.yaml``
    (when there is one): ``gpv-pose train --out RUN --resume`` continues with the settings the
    run was started with; flags given beside it must agree with them.
    """
    overrides = list(args.overrides or [])
    for flag, option in _FLAG_TO_OPTION.items():
        value = getattr(args, flag, None)
        if value is not None:
            overrides.append(f"{option}={yaml.safe_dump(value, default_flow_style=True).strip()}"
                             .replace("\n...", ""))
    if getattr(args, "no_cache", False):
        overrides.append("use_cache=false")
    config_file = args.config
    out = getattr(args, "out", None)
    if config_file is None and getattr(args, "resume", None) is not None and out:
        saved = Path(out) / "config.yaml"
        if saved.is_file():
            config_file = saved
    return load_train_config(config_file, overrides)


def run(args: argparse.Namespace) -> int:
    """Entry point of ``gpv-pose train``; returns the exit status."""
    try:
        config = config_from_args(args)
    except TrainConfigError as err:
        print(f"gpv-pose train: {err}", file=sys.stderr)
        return 2
    if not config.data or not config.out:
        print("gpv-pose train: --data and --out are required (or set data/out in the config)",
              file=sys.stderr)
        return 2
    resume: str | bool = False
    if args.resume is not None:
        resume = args.resume or True
    from gpv_pose_core.training.memory import keep_freed_memory

    keep_freed_memory()  # large activations: reuse freed heap instead of fresh mmap pages
    try:
        with _sigterm_as_interrupt():
            result = train(config, resume=resume, progress=not args.no_progress)
    except (TrainError, ValueError, OSError) as err:
        print(f"gpv-pose train: {err}", file=sys.stderr)
        return 1
    print(f"gpv-pose train: finished at step {result.step}; "
          f"{result.steps_per_second:.3f} steps/s; loss {result.first_loss:.4f} -> "
          f"{result.last_loss:.4f}; model {result.checkpoint}")
    return 0


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """While training from the command line, SIGTERM (``kill``, ``docker stop``, a batch
    scheduler's time limit) stops the run as Ctrl-C does: with a checkpoint of the last finished
    step, to continue with ``--resume``. Background jobs of a non-interactive shell ignore
    SIGINT, so this is their one graceful stop. Not under torchrun (WORLD_SIZE > 1): its
    launcher signals the ranks itself, and one rank stopping on its own would leave the others
    waiting for it."""
    if (int(os.environ.get("WORLD_SIZE", "1")) > 1
            or threading.current_thread() is not threading.main_thread()):
        yield
        return

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


# --------------------------------------------------------------------------------------------
# Set-up helpers
# --------------------------------------------------------------------------------------------


@dataclass
class _Dist:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def _init_distributed(device_name: str) -> _Dist:
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size <= 1:
        return _Dist()
    import torch.distributed as dist

    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = torch.cuda.is_available() and not device_name.startswith("cpu")
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
    return _Dist(rank=dist.get_rank(), world_size=dist.get_world_size(), local_rank=local_rank)


def _select_device(name: str, dist_info: _Dist) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise TrainError(f"device {name!r} was asked for but CUDA is not available; "
                             "use --device cpu")
        if name == "cuda" and dist_info.world_size > 1:
            name = f"cuda:{dist_info.local_rank}"
        device = torch.device(name)
        torch.cuda.set_device(device)
        return device
    if name != "cpu":
        raise TrainError(f"unknown device {name!r}; use auto, cpu, cuda or cuda:N")
    return torch.device("cpu")


def _step_generator(seed: int, step: int, rank: int) -> torch.Generator:
    # The loss targets' bin sampling: a pure function of (seed, step, rank).
    return torch.Generator().manual_seed((seed * 1_000_003 + step * 7919 + rank * 104_729)
                                         % (2**63 - 1))


def _rng_state(device: torch.device) -> dict[str, torch.Tensor]:
    state = {"torch_cpu": torch.get_rng_state()}
    if device.type == "cuda":
        state["torch_cuda"] = torch.cuda.get_rng_state(device)
    return state


def _set_rng_state(state: dict[str, torch.Tensor], device: torch.device) -> None:
    torch.set_rng_state(state["torch_cpu"])
    if device.type == "cuda" and "torch_cuda" in state:
        torch.cuda.set_rng_state(state["torch_cuda"], device)


def _check_init_width(config: TrainConfig) -> None:
    """Refuse a ``head_width`` wider than the init checkpoint's before the samples are read
    (minutes on a first run), reading the file's shapes only: no network is built, so the
    random state the run draws from is untouched."""
    if not config.init_checkpoint or config.head_width is None:
        return
    from gpv_pose_core.model.checkpoints import checkpoint_head_width, resolve_checkpoint

    width = checkpoint_head_width(resolve_checkpoint(config.init_checkpoint))
    if config.head_width > width:
        raise TrainError(
            f"head_width {config.head_width} is wider than {config.init_checkpoint}'s "
            f"{width}: an init checkpoint's heads can only be pruned (choose a width of at "
            f"most {width}, or leave --head-width out to keep {width})")


def _initial_network(config: TrainConfig, saved_state: dict[str, Any] | None) -> Any:
    """The network a run starts from (the random state seeded): fresh, the init checkpoint's
    (pruned to ``config.head_width`` where that is narrower), or, on resume, one of the saved
    model's head width (its weights are loaded by the caller)."""
    from gpv_pose_core.model.checkpoints import head_width_of, load_network, resolve_checkpoint
    from gpv_pose_core.model.network import GPVNet
    from gpv_pose_core.model.pruning import prune_heads

    # Drawn first in every case, as before head_width existed: earlier recipes' random states
    # (and so their runs) are reproduced.
    net = GPVNet()
    if saved_state is not None:
        width = head_width_of(saved_state["model"])
        return net if width == net.head_width else GPVNet(width)
    if config.init_checkpoint:
        # a packaged model's name (``default``, ``fast``) as in the other tools, or a file
        initial = load_network(resolve_checkpoint(config.init_checkpoint))
        if config.head_width is None or config.head_width == initial.head_width:
            return initial
        return prune_heads(initial, config.head_width)  # wider: _check_init_width refused
    if config.head_width is not None and config.head_width != net.head_width:
        return GPVNet(config.head_width)
    return net


def _resume_compatible(saved: dict[str, Any], config: TrainConfig) -> None:
    keys = ("seed", "batch_size", "num_points", "steps", "lr", "split", "cache_points",
            "category_weights", "head_width")
    # States written before an option existed hold its default.
    saved = {"category_weights": {}, "head_width": None, **saved}
    mismatched = [k for k in keys if saved.get(k) != config.to_dict()[k]]
    if mismatched:
        detail = ", ".join(f"{k}: saved {saved.get(k)!r}, now {config.to_dict()[k]!r}"
                           for k in mismatched)
        raise TrainError(f"cannot resume: the run was started with other settings ({detail}); "
                         "resume with the same config or start a new --out")


class _CsvLog:
    def __init__(self, path: Path, append: bool) -> None:
        self.path = path
        self.append = append and path.exists()
        self.fields: list[str] | None = None
        if self.append:
            with open(path, newline="") as f:
                header = next(csv.reader(f), None)
            self.fields = header

    def write(self, row: dict[str, float | int | str]) -> None:
        if self.fields is None:
            self.fields = list(row)
            with open(self.path, "w", newline="") as f:
                csv.writer(f).writerow(self.fields)
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow([row.get(k, "") for k in self.fields])


def _make_tensorboard(out: Path, enabled: bool) -> Any:
    if not enabled:
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        print("gpv-pose train: tensorboard is not installed; logging to CSV only",
              file=sys.stderr)
        return None
    return SummaryWriter(str(out / "tb"))


def _prune_checkpoints(folder: Path, keep: int) -> None:
    if keep <= 0:
        return
    files = sorted(folder.glob("step_*.safetensors"))
    for old in files[:-keep]:
        old.unlink(missing_ok=True)


# --------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------


def train(config: TrainConfig, resume: bool | str = False, progress: bool = True,
          network: torch.nn.Module | None = None, stop_after: int | None = None) -> TrainResult:
    """Train (or continue training) according to ``config``.

    Args:
        config: the resolved configuration (``data`` and ``out`` set).
        resume: False: start fresh (an existing state file in ``out`` is an error); True:
            continue from ``out/train_state.pt``; a path: continue from that state file.
        progress: show a tqdm bar with the loss terms (rank 0 only).
        network: a ``GPVNet`` to train (None: a freshly initialised one, seeded by
            ``config.seed``).
        stop_after: stop (with a checkpoint) once this global step is reached, as if the run
            had been interrupted there; the schedule still spans ``config.steps``.

    Ctrl-C also stops the run with a checkpoint of the last finished step, to continue with
    ``--resume``.

    Returns:
        A ``TrainResult``.

    Raises:
        TrainError: missing data, incompatible or missing resume state, bad device.
        NocsDataError / TrainDataError: unreadable dataset.
    """
    from gpv_pose_core.model.checkpoints import save_checkpoint
    from gpv_pose_core.training.data import (
        FrameObjectSource,
        StepBatchDataset,
        load_or_extract_samples,
        make_train_loader,
    )
    from gpv_pose_core.training.loss_targets import build_targets
    from gpv_pose_core.training.losses import compute_losses
    from gpv_pose_core.training.optim import Ranger
    from gpv_pose_core.training.schedule import flat_cosine_factor

    config = config.validate()
    if not config.data or not config.out:
        raise TrainError("config.data and config.out must be set")
    out = Path(config.out)
    data_root = Path(config.data)
    dist_info = _init_distributed(config.device)
    device = _select_device(config.device, dist_info)
    if config.threads > 0 and device.type == "cpu":
        torch.set_num_threads(config.threads)

    state_path = out / STATE_FILE
    if resume is not False and resume is not True:
        state_path = Path(str(resume))
    if resume is False and state_path.exists():
        raise TrainError(f"{state_path} exists: pass --resume to continue that run, or choose "
                         "another --out")
    saved_state: dict[str, Any] | None = None
    if resume is not False:
        if not state_path.exists():
            raise TrainError(f"cannot resume: {state_path} does not exist")
        saved_state = torch.load(state_path, map_location="cpu", weights_only=True)
        if not isinstance(saved_state, dict) or saved_state.get("version") != STATE_VERSION:
            raise TrainError(f"{state_path} is not a training state of this version")
        _resume_compatible(yaml.safe_load(saved_state["config_yaml"]), config)

    if dist_info.is_main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "checkpoints").mkdir(exist_ok=True)
        (out / "config.yaml").write_text(yaml.safe_dump(config.to_dict(), sort_keys=False))

    if saved_state is None and network is None:
        _check_init_width(config)

    # Samples: rank 0 extracts (and caches) first; the other ranks then read the cache.
    cache_path = config.resolved_cache_path()

    def _load_samples() -> Any:
        return load_or_extract_samples(
            data_root, config.split, cache_path, config.cache_points, config.min_points,
            config.seed, num_workers=config.num_workers, max_frames=config.max_frames,
            progress=progress and dist_info.is_main,
        )

    if dist_info.world_size > 1:
        import torch.distributed as dist

        samples = _load_samples() if dist_info.is_main else None
        dist.barrier()
        if samples is None:
            samples = _load_samples()
    else:
        samples = _load_samples()
    source = None if config.use_cache else FrameObjectSource(data_root, samples,
                                                             config.min_points)
    dataset = StepBatchDataset(samples, config.batch_size, config.num_points, config.seed,
                               config.augment, dist_info.rank, dist_info.world_size, source,
                               config.category_weights)

    torch.manual_seed(config.seed)
    net = network if network is not None else _initial_network(config, saved_state)
    net = net.to(device).train()
    model: torch.nn.Module = net
    if dist_info.world_size > 1:
        from torch.nn.parallel import DistributedDataParallel

        model = DistributedDataParallel(
            net, device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=True,
        )
    optimizer = Ranger(net.parameters(), lr=config.lr, betas=config.betas, eps=config.eps,
                       weight_decay=config.weight_decay, alpha=config.lookahead_alpha,
                       k=config.lookahead_k, use_gc=config.gradient_centralization)
    # The schedule's length can shrink once (time budget); the lambda reads it from here.
    schedule_steps = [config.steps]

    def _lr_factor(done: int) -> float:
        return flat_cosine_factor(done, schedule_steps[0], config.anneal_point,
                                  config.warmup_steps, config.warmup_factor,
                                  config.final_lr_factor)

    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, _lr_factor)
    start_step = 0
    if saved_state is not None:
        net.load_state_dict(saved_state["model"])
        optimizer.load_state_dict(saved_state["optimizer"])
        scheduler.load_state_dict(saved_state["scheduler"])
        start_step = int(saved_state["step"])
        schedule_steps[0] = int(saved_state.get("total_steps", config.steps))
        _set_rng_state(saved_state["rng"], device)

    log = _CsvLog(out / "train_log.csv", append=saved_state is not None) \
        if dist_info.is_main else None
    eval_log = _CsvLog(out / "eval_log.csv", append=saved_state is not None) \
        if dist_info.is_main and config.eval_every > 0 else None
    tb = _make_tensorboard(out, config.tensorboard) if dist_info.is_main else None

    end_step = schedule_steps[0] if stop_after is None else min(schedule_steps[0],
                                                                int(stop_after))
    budget_s = config.time_budget_min * 60.0
    budget_decided = saved_state is not None and "total_steps" in saved_state
    run_start = time.perf_counter()
    loader = make_train_loader(dataset, start_step, end_step, config.num_workers,
                               pin_memory=device.type == "cuda")
    bar = None
    if progress and dist_info.is_main:
        from tqdm import tqdm

        bar = tqdm(total=config.steps, initial=start_step, desc="train", unit="step",
                   dynamic_ncols=True)

    window: dict[str, list[float]] = defaultdict(list)
    first_loss = math.nan
    last_loss = math.nan
    last_checkpoint: Path | None = None
    timed_steps = 0
    timed_seconds = 0.0
    window_start = time.perf_counter()
    skipped_nonfinite = 0
    step = start_step
    autocast = config.precision == "bf16"

    saved_steps: set[int] = set()

    def _save(step_done: int) -> Path:
        saved_steps.add(step_done)
        metadata = {
            "step": step_done,
            "num_points_train": config.num_points,
            "trained_on": str(config.data),
            "split": config.split,
            "config": config.to_dict(),
        }
        ckpt = save_checkpoint(out / "checkpoints" / f"step_{step_done:07d}.safetensors", net,
                               metadata, half=config.save_half)
        save_checkpoint(out / "latest.safetensors", net, metadata, half=config.save_half)
        state = {
            "version": STATE_VERSION,
            "step": step_done,
            "model": net.state_dict(),
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "rng": _rng_state(device),
            "total_steps": schedule_steps[0],
            "config_yaml": yaml.safe_dump(config.to_dict()),
        }
        tmp = state_path.with_name(state_path.name + ".tmp")
        torch.save(state, tmp)
        os.replace(tmp, state_path)
        _prune_checkpoints(out / "checkpoints", config.keep_checkpoints)
        return ckpt

    # Everything made so far (torch, the model, the sample cache) lives for the whole run:
    # frozen, the collections the steps' allocations trigger no longer walk it (~1 % of a step).
    gc.freeze()
    try:
        for batch in loader:
            if step >= end_step:
                break
            t0 = time.perf_counter()
            points = batch["points"].to(device, non_blocking=True)
            rotation = batch["rotation"].to(device)
            translation = batch["translation"].to(device)
            size = batch["size"].to(device)
            category = batch["category_index"].to(device)
            handle = batch["handle_visible"].to(device)
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=autocast):
                output = model(points, category)
            if autocast:
                output = type(output)(*(t.float() for t in output))
            targets = build_targets(points, rotation, translation, size, category, handle,
                                    generator=_step_generator(config.seed, step, dist_info.rank))
            losses = compute_losses(output, targets, config.loss)
            total = losses["total"]
            optimizer.zero_grad(set_to_none=True)
            if torch.isfinite(total):
                total.backward()
                if config.grad_clip_norm > 0:
                    torch.nn.utils.clip_grad_norm_(net.parameters(), config.grad_clip_norm)
                optimizer.step()
            else:
                skipped_nonfinite += 1
            scheduler.step()
            step += 1
            elapsed = time.perf_counter() - t0
            if step > start_step + 1:
                timed_steps += 1
                timed_seconds += elapsed

            values = {k: float(v.detach()) for k, v in losses.items()}
            for k, v in values.items():
                window[k].append(v)
            if math.isnan(first_loss):
                first_loss = values["total"]
            if bar is not None:
                bar.update(1)
                shown = {k: f"{v:.3f}" for k, v in values.items()
                         if k in ("total", "rot", "trans", "size", "recon", "bb_rot", "pc_match")}
                bar.set_postfix(shown, refresh=False)

            if step % config.log_every == 0 or step == end_step:
                means = {k: sum(v) / len(v) for k, v in window.items()}
                last_loss = means["total"]
                now = time.perf_counter()
                rate = len(window["total"]) / max(now - window_start, 1e-9)
                window_start = now
                if log is not None:
                    row: dict[str, Any] = {"step": step, "lr": scheduler.get_last_lr()[0],
                                           "steps_per_s": round(rate, 5),
                                           "skipped_nonfinite": skipped_nonfinite}
                    row.update({k: round(v, 6) for k, v in means.items()})
                    log.write(row)
                if tb is not None:
                    for k, v in means.items():
                        tb.add_scalar(f"loss/{k}", v, step)
                    tb.add_scalar("lr", scheduler.get_last_lr()[0], step)
                window.clear()

            is_last = step == end_step
            if (budget_s > 0 and not budget_decided
                    and step - start_step == _BUDGET_CALIBRATION_STEPS + 1):
                # Fit the rest of the run into the time budget (measured after the first step).
                per_step = timed_seconds / max(timed_steps, 1)
                left = budget_s - (time.perf_counter() - run_start)
                fitted = step + max(int(left / per_step), 1)
                if dist_info.world_size > 1:  # every rank must stop at rank 0's step
                    import torch.distributed as dist

                    shared = torch.tensor([fitted], device=device)
                    dist.broadcast(shared, src=0)
                    fitted = int(shared.item())
                if fitted < schedule_steps[0]:
                    schedule_steps[0] = fitted
                    end_step = min(end_step, fitted)
                    print(f"gpv-pose train: time budget {config.time_budget_min:g} min at "
                          f"{per_step:.2f} s/step: training {fitted} steps instead of "
                          f"{config.steps}", file=sys.stderr)
                budget_decided = True
            if dist_info.is_main and (step % config.checkpoint_every == 0 or step == end_step):
                last_checkpoint = _save(step)
            if (eval_log is not None and config.eval_every > 0
                    and (step % config.eval_every == 0 or is_last)):
                _evaluate(config, out / "latest.safetensors", step, eval_log, device)
                net.train()
    except KeyboardInterrupt:
        print(f"gpv-pose train: interrupted; saving step {step} to {state_path}; continue "
              "with --resume", file=sys.stderr)
        # (An interrupt inside a step can leave the RNG a few draws ahead: the continued run is
        # then equivalent, not bit-identical.)
    if dist_info.is_main and step > start_step and step not in saved_steps:
        last_checkpoint = _save(step)
    if bar is not None:
        bar.close()
    if tb is not None:
        tb.close()
    if dist_info.world_size > 1:
        import torch.distributed as dist

        dist.barrier()
    rate = timed_steps / timed_seconds if timed_seconds > 0 else math.nan
    if math.isnan(last_loss) and window.get("total"):
        last_loss = sum(window["total"]) / len(window["total"])
    return TrainResult(step=step, checkpoint=last_checkpoint, first_loss=first_loss,
                       last_loss=last_loss, steps_per_second=rate)


def _evaluate(config: TrainConfig, checkpoint: Path, step: int, log: _CsvLog,
              device: torch.device) -> None:
    """Score ``checkpoint`` on ``eval_split`` with the evaluation engineer's evaluator."""
    try:
        from gpv_pose_core.evaluation.evaluate import evaluate_dataset
    except ImportError as err:
        print(f"gpv-pose train: evaluation skipped ({err})", file=sys.stderr)
        return
    summary = evaluate_dataset(str(config.data), checkpoint, split=config.eval_split,
                               max_frames=config.eval_max_frames, progress=False,
                               device=str(device))
    row: dict[str, Any] = {"step": step}
    row.update({k: round(float(v), 3) for k, v in summary["mean"].items()})
    log.write(row)
