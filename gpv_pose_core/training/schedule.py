"""Learning-rate schedule: optional linear warm-up, flat, then cosine anneal (REFERENCE §5).

``lr(step) = base_lr * warmup(step) * anneal(step)`` with

- ``warmup(step) = warmup_factor + (1 - warmup_factor) * step / warmup_steps`` for
  ``step < warmup_steps``, else 1 (the authors' release: factor 0.001 over 1000 steps);
- ``anneal(step) = 1`` for ``step < anneal_point * total_steps``, then
  ``final + (1 - final) * (1 + cos(pi * (step - a) / (total_steps - a))) / 2`` with
  ``a = anneal_point * total_steps`` (the paper: cosine from 72 % of training, down to 0).

``step`` counts optimiser steps from 0.
"""

from __future__ import annotations

import math

from torch.optim import Optimizer
from torch.optim.lr_scheduler import LambdaLR

__all__ = ["ScheduleError", "flat_cosine_factor", "flat_cosine_scheduler"]


class ScheduleError(ValueError):
    """Schedule parameters outside their valid range."""


def _validate(total_steps: int, anneal_point: float, warmup_steps: int,
              warmup_factor: float, final_factor: float) -> None:
    if total_steps < 1:
        raise ScheduleError(f"total_steps must be >= 1, got {total_steps}")
    if not 0.0 <= anneal_point <= 1.0:
        raise ScheduleError(f"anneal_point must be in [0, 1], got {anneal_point}")
    if warmup_steps < 0:
        raise ScheduleError(f"warmup_steps must be >= 0, got {warmup_steps}")
    if not 0.0 < warmup_factor <= 1.0:
        raise ScheduleError(f"warmup_factor must be in (0, 1], got {warmup_factor}")
    if not 0.0 <= final_factor <= 1.0:
        raise ScheduleError(f"final_factor must be in [0, 1], got {final_factor}")


def flat_cosine_factor(step: int, total_steps: int, anneal_point: float = 0.72,
                       warmup_steps: int = 0, warmup_factor: float = 0.001,
                       final_factor: float = 0.0) -> float:
    """Multiplier of the base learning rate at optimiser step ``step`` (see module docstring)."""
    _validate(total_steps, anneal_point, warmup_steps, warmup_factor, final_factor)
    factor = 1.0
    if step < warmup_steps:
        factor = warmup_factor + (1.0 - warmup_factor) * step / warmup_steps
    start = anneal_point * total_steps
    if step >= start:
        span = max(total_steps - start, 1e-12)
        progress = min((step - start) / span, 1.0)
        factor *= final_factor + (1.0 - final_factor) * 0.5 * (1.0 + math.cos(math.pi * progress))
    return factor


def flat_cosine_scheduler(optimizer: Optimizer, total_steps: int, anneal_point: float = 0.72,
                          warmup_steps: int = 0, warmup_factor: float = 0.001,
                          final_factor: float = 0.0) -> LambdaLR:
    """A ``LambdaLR`` applying :func:`flat_cosine_factor`; call ``.step()`` after each
    optimiser step. Its ``state_dict()`` holds the step count for exact resume."""
    _validate(total_steps, anneal_point, warmup_steps, warmup_factor, final_factor)

    def factor(step: int) -> float:
        return flat_cosine_factor(step, total_steps, anneal_point, warmup_steps, warmup_factor,
                                  final_factor)

    return LambdaLR(optimizer, factor)
