"""Training configuration: a dataclass read from YAML, then overridden from the command line.

Precedence: the dataclass defaults < the YAML file (``--config``, default
``config/train_default.yaml`` when it exists) < ``--set key=value`` overrides (dotted keys for
the ``augment`` and ``loss`` sections, values parsed as YAML) < the explicit flags of
``gpv-pose train`` (``--steps``, ``--batch-size``, ...).

Units: learning rates per optimiser step; ``*_m`` in metres; ``*_deg`` in degrees; steps count
optimiser steps (one batch each).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from gpv_pose_core.training.augment import AugmentConfig
from gpv_pose_core.training.data import TrainDataError, category_weight_vector
from gpv_pose_core.training.losses import LossConfig, LossConfigError

__all__ = [
    "TrainConfigError",
    "TrainConfig",
    "default_config_path",
    "load_train_config",
    "apply_overrides",
]


class TrainConfigError(ValueError):
    """An unknown key, a value of the wrong type, or an unreadable config file."""


@dataclass
class TrainConfig:
    """Everything a training run needs (see ``config/train_default.yaml`` for the chosen values).

    Attributes:
        data: dataset root in the NOCS layout.
        out: run folder (checkpoints, CSV log, state for resume).
        split: list file of the training frames ("train").
        seed: seed of initialisation, batch order, point draws and augmentation.
        steps: optimiser steps of the whole run (an upper bound with a time budget).
        time_budget_min: when > 0, the run times its steps 2..11 and then shrinks ``steps``
            (and the cosine schedule with it) to what fits in this many minutes of wall time
            from the start of training (sample extraction excluded). 0: off.
        batch_size: objects per step (per rank under DDP).
        num_points: points per object fed to the network while training (inference uses 1028;
            the network takes any N >= 128).
        cache_points: points per object drawn once into the sample cache.
        min_points: objects with fewer valid depth points are left out.
        use_cache: sample every object once and train from the cache (else re-read frames).
        cache_path: the cache ``.npz`` (None: ``<out>/cache/<split>_<cache_points>.npz``).
        max_frames: use only the first frames of the list (None: all).
        init_checkpoint: start from the weights of this model file (ours or the authors') or
            packaged model (``"default"``, ``"fast"``), with a fresh optimiser and schedule
            (fine-tuning); ignored on ``--resume``.
        head_width: hidden channels of the three pose heads (None: those of
            ``init_checkpoint``, else the authors' 1024); below the init checkpoint's, its heads
            are pruned to their most important channels first
            (``gpv_pose_core.model.pruning.prune_heads``), a multiple of 32.
        lr: base learning rate.
        anneal_point: fraction of the steps after which the cosine anneal starts.
        warmup_steps, warmup_factor: linear warm-up from ``warmup_factor * lr``.
        final_lr_factor: learning-rate factor reached at the last step.
        betas, eps, weight_decay: RAdam settings.
        lookahead_alpha, lookahead_k: Lookahead settings.
        gradient_centralization: Ranger's gradient centralisation.
        grad_clip_norm: clip the gradient norm to this (0: off).
        device: "auto" (CUDA when present, else CPU), "cpu", "cuda", "cuda:1", ...
        precision: "fp32" or "bf16" (autocast; only worth it where bf16 is fast).
        threads: torch intra-op threads on the CPU (0: torch's default).
        num_workers: DataLoader worker processes.
        log_every: steps between CSV rows (averages over those steps).
        checkpoint_every: steps between checkpoints (the last step always writes one).
        keep_checkpoints: step-numbered model files kept (older ones deleted; 0 keeps all).
        save_half: write the model checkpoints in fp16.
        tensorboard: also log to TensorBoard when it is installed.
        eval_every: steps between evaluations on ``eval_split`` (0: off).
        eval_split, eval_max_frames: the evaluation frames.
        category_weights: relative share of the batches per category name (unnamed: 1.0);
            empty: in proportion to the data (see ``StepBatchDataset``).
        augment: augmentation settings (``AugmentConfig``).
        loss: loss weights and switches (``LossConfig``).
    """

    data: str | None = None
    out: str | None = None
    split: str = "train"
    seed: int = 0
    steps: int = 1000
    time_budget_min: float = 0.0
    batch_size: int = 24
    num_points: int = 1028
    cache_points: int = 1028
    min_points: int = 50
    use_cache: bool = True
    cache_path: str | None = None
    max_frames: int | None = None
    init_checkpoint: str | None = None
    head_width: int | None = None
    lr: float = 1e-4
    anneal_point: float = 0.72
    warmup_steps: int = 0
    warmup_factor: float = 0.001
    final_lr_factor: float = 0.0
    betas: tuple[float, float] = (0.95, 0.999)
    eps: float = 1e-5
    weight_decay: float = 0.0
    lookahead_alpha: float = 0.5
    lookahead_k: int = 6
    gradient_centralization: bool = True
    grad_clip_norm: float = 0.0
    device: str = "auto"
    precision: str = "fp32"
    threads: int = 0
    num_workers: int = 0
    log_every: int = 10
    checkpoint_every: int = 200
    keep_checkpoints: int = 3
    save_half: bool = False
    tensorboard: bool = False
    eval_every: int = 0
    eval_split: str = "test"
    eval_max_frames: int | None = 50
    category_weights: dict[str, float] = field(default_factory=dict)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    loss: LossConfig = field(default_factory=LossConfig)

    def validate(self) -> TrainConfig:
        """Check ranges; returns self. Raises TrainConfigError naming the bad option."""
        positive = ("steps", "batch_size", "num_points", "cache_points", "log_every",
                    "checkpoint_every")
        for name in positive:
            if getattr(self, name) < 1:
                raise TrainConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.head_width is not None and (self.head_width < 32 or self.head_width % 32):
            raise TrainConfigError(
                f"head_width must be a positive multiple of 32 (or unset), got {self.head_width}")
        if self.num_points < 128:
            raise TrainConfigError(
                f"num_points must be >= 128 (the network's two poolings need N // 16 >= 8), "
                f"got {self.num_points}"
            )
        if self.lr <= 0:
            raise TrainConfigError(f"lr must be > 0, got {self.lr}")
        if self.precision not in ("fp32", "bf16"):
            raise TrainConfigError(f"precision must be 'fp32' or 'bf16', got {self.precision!r}")
        for name in ("threads", "num_workers", "eval_every", "warmup_steps", "keep_checkpoints",
                     "time_budget_min"):
            if getattr(self, name) < 0:
                raise TrainConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        try:
            category_weight_vector(self.category_weights)
        except TrainDataError as err:
            raise TrainConfigError(str(err)) from None
        if len(self.betas) != 2:
            raise TrainConfigError(f"betas must be two numbers, got {self.betas!r}")
        return self

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (YAML/JSON friendly) of every option, sections included."""
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        values["betas"] = list(self.betas)
        values["category_weights"] = dict(self.category_weights)
        values["augment"] = dataclasses.asdict(self.augment)
        values["augment"]["scale_range"] = list(self.augment.scale_range)
        values["augment"]["cage_range"] = list(self.augment.cage_range)
        values["loss"] = self.loss.to_dict()
        return values

    def resolved_cache_path(self) -> Path | None:
        """Where the sample cache lives (None when caching is off)."""
        if not self.use_cache:
            return None
        if self.cache_path:
            return Path(self.cache_path)
        if self.out is None:
            return None
        name = f"{self.split}_{self.cache_points}pts_seed{self.seed}.npz"
        return Path(self.out) / "cache" / name


_TOP_FIELDS = {f.name: f for f in dataclasses.fields(TrainConfig)}
_AUGMENT_FIELDS = {f.name: f for f in dataclasses.fields(AugmentConfig)}


def default_config_path() -> Path:
    """``config/train_default.yaml`` of the source tree (may not exist in an installed copy)."""
    return Path(__file__).resolve().parents[2] / "config" / "train_default.yaml"


def _coerce(name: str, value: Any, default: Any, type_hint: Any) -> Any:
    hint = str(type_hint)
    if value is None:
        if "None" in hint:
            return None
        raise TrainConfigError(f"option {name} cannot be empty")
    if isinstance(default, bool) or hint == "bool":
        if not isinstance(value, bool):
            raise TrainConfigError(f"option {name} must be true or false, got {value!r}")
        return value
    if isinstance(default, tuple) or "tuple" in hint:
        if not isinstance(value, list | tuple) or len(value) != 2:
            raise TrainConfigError(f"option {name} must be a list of two numbers, got {value!r}")
        return tuple(float(v) for v in value)
    if isinstance(value, str) and (hint.startswith(("int", "float"))
                                   or isinstance(default, int | float)):
        # YAML 1.1 reads "1e-3" (no dot) as a string; accept it as the number it spells.
        try:
            value = float(value)
        except ValueError:
            raise TrainConfigError(f"option {name} must be a number, got {value!r}") from None
    if hint.startswith("int") or isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int | float) or int(value) != value:
            raise TrainConfigError(f"option {name} must be an integer, got {value!r}")
        return int(value)
    if hint.startswith("float") or isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise TrainConfigError(f"option {name} must be a number, got {value!r}")
        return float(value)
    if "str" in hint:
        return str(value)
    return value


def _merge(config: TrainConfig, values: Mapping[str, Any], source: str) -> TrainConfig:
    if not isinstance(values, Mapping):
        raise TrainConfigError(f"{source}: the config must be a mapping of options")
    unknown = sorted(set(values) - set(_TOP_FIELDS))
    if unknown:
        raise TrainConfigError(
            f"{source}: unknown option(s) {unknown}; known: {sorted(_TOP_FIELDS)}"
        )
    changes: dict[str, Any] = {}
    for name, value in values.items():
        if name == "augment":
            changes[name] = _merge_augment(config.augment, value, source)
        elif name == "category_weights":
            changes[name] = {**config.category_weights, **_coerce_weights(value, source)}
        elif name == "loss":
            if not isinstance(value, Mapping):
                raise TrainConfigError(f"{source}: 'loss' must be a mapping")
            merged = {**config.loss.to_dict(), **value}
            try:
                changes[name] = LossConfig.from_dict(merged)
            except LossConfigError as err:
                raise TrainConfigError(f"{source}: {err}") from None
        else:
            f = _TOP_FIELDS[name]
            changes[name] = _coerce(name, value, getattr(config, name), f.type)
    return dataclasses.replace(config, **changes)


def _coerce_weights(value: Any, source: str) -> dict[str, float]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise TrainConfigError(
            f"{source}: category_weights must be a mapping of category name to weight, "
            f"e.g. {{mug: 2.0}}, got {value!r}"
        )
    weights: dict[str, float] = {}
    for name, weight in value.items():
        if isinstance(weight, bool) or not isinstance(weight, int | float | str):
            raise TrainConfigError(f"{source}: category_weights.{name} must be a number")
        try:
            weights[str(name)] = float(weight)
        except ValueError:
            raise TrainConfigError(
                f"{source}: category_weights.{name} must be a number, got {weight!r}"
            ) from None
    return weights


def _merge_augment(current: AugmentConfig, values: Any, source: str) -> AugmentConfig:
    if not isinstance(values, Mapping):
        raise TrainConfigError(f"{source}: 'augment' must be a mapping")
    unknown = sorted(set(values) - set(_AUGMENT_FIELDS))
    if unknown:
        raise TrainConfigError(
            f"{source}: unknown augment option(s) {unknown}; known: {sorted(_AUGMENT_FIELDS)}"
        )
    changes = {
        name: _coerce(f"augment.{name}", value, getattr(current, name), _AUGMENT_FIELDS[name].type)
        for name, value in values.items()
    }
    return dataclasses.replace(current, **changes)


def apply_overrides(config: TrainConfig, overrides: Sequence[str]) -> TrainConfig:
    """Apply ``key=value`` strings (dotted keys for sections; values parsed as YAML)."""
    for item in overrides:
        if "=" not in item:
            raise TrainConfigError(f"override {item!r} must look like key=value")
        key, raw = item.split("=", 1)
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError as err:
            raise TrainConfigError(f"override {item!r}: cannot parse the value: {err}") from None
        parts = key.strip().split(".")
        nested: Any = value
        for part in reversed(parts[1:]):
            nested = {part: nested}
        config = _merge(config, {parts[0]: nested}, f"override {item!r}")
    return config


def load_train_config(path: str | os.PathLike[str] | None = None,
                      overrides: Sequence[str] = ()) -> TrainConfig:
    """Defaults, then the YAML file at ``path`` (None: the default file when present), then
    ``overrides``.

    Raises:
        TrainConfigError: unreadable file, unknown keys or bad values.
    """
    config = TrainConfig()
    file = Path(path) if path is not None else default_config_path()
    if path is not None or file.exists():
        try:
            values = yaml.safe_load(file.read_text()) or {}
        except OSError as err:
            raise TrainConfigError(f"cannot read {file}: {err.strerror or err}") from None
        except yaml.YAMLError as err:
            raise TrainConfigError(f"{file} is not valid YAML: {err}") from None
        config = _merge(config, values, str(file))
    return apply_overrides(config, overrides).validate()
