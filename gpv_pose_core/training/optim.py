"""Ranger optimiser: RAdam + Lookahead + gradient centralisation (the paper's optimiser).

Built on ``torch.optim.RAdam`` (the rectified Adam step) with two small additions:

- Gradient centralisation (Yong et al., 2020): before each step the gradient of every parameter
  with more than one dimension has its mean over all dimensions but the first removed
  (``g <- g - mean(g, dims 1..)``); with ``gc_conv_only`` only parameters with more than two
  dimensions (convolution kernels) are centralised.
- Lookahead (Zhang et al., 2019): every ``k`` steps the slow weights move toward the fast ones,
  ``slow <- slow + alpha (fast - slow)``, and the fast weights are reset to the slow ones. The slow
  weights start at the parameters' values of the first step.

The defaults are those of the widely used Ranger (lr 1e-3, betas (0.95, 0.999), eps 1e-5,
alpha 0.5, k 6, centralisation on); our training config sets lr 1e-4 as the paper does. The
slow weights and the step counter live in the optimiser state, so ``state_dict()`` /
``load_state_dict()`` resume exactly.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import torch
from torch.optim import RAdam

__all__ = ["Ranger", "OptimizerConfigError", "centralize_gradient"]


class OptimizerConfigError(ValueError):
    """An optimiser hyper-parameter outside its valid range."""


def centralize_gradient(grad: torch.Tensor, conv_only: bool = False) -> torch.Tensor:
    """Gradient centralisation of one gradient tensor (returns a new tensor).

    Tensors with ``ndim > 1`` (``> 2`` when ``conv_only``) get the mean over dims 1.. removed;
    others are returned unchanged.
    """
    min_dims = 3 if conv_only else 2
    if grad.ndim < min_dims:
        return grad
    return grad - grad.mean(dim=tuple(range(1, grad.ndim)), keepdim=True)


class Ranger(RAdam):
    """RAdam with Lookahead and gradient centralisation.

    Args:
        params: parameters or parameter groups.
        lr: learning rate.
        betas: Adam moment coefficients.
        eps: term added to the denominator.
        weight_decay: L2 penalty (RAdam's, not decoupled).
        alpha: Lookahead step size toward the fast weights, in (0, 1].
        k: Lookahead synchronisation period in steps, >= 1.
        use_gc: apply gradient centralisation.
        gc_conv_only: centralise only tensors with more than two dimensions.
    """

    def __init__(self, params: Iterable[Any], lr: float = 1e-3,
                 betas: tuple[float, float] = (0.95, 0.999), eps: float = 1e-5,
                 weight_decay: float = 0.0, alpha: float = 0.5, k: int = 6,
                 use_gc: bool = True, gc_conv_only: bool = False) -> None:
        if not 0.0 < alpha <= 1.0:
            raise OptimizerConfigError(f"Lookahead alpha must be in (0, 1], got {alpha}")
        if int(k) < 1:
            raise OptimizerConfigError(f"Lookahead k must be >= 1, got {k}")
        if lr <= 0.0:
            raise OptimizerConfigError(f"learning rate must be > 0, got {lr}")
        # foreach=False: the per-parameter path, identical on every device.
        super().__init__(params, lr=lr, betas=betas, eps=eps, weight_decay=weight_decay,
                         foreach=False)
        for group in self.param_groups:
            group.setdefault("lookahead_alpha", float(alpha))
            group.setdefault("lookahead_k", int(k))
            group.setdefault("lookahead_step", 0)
            group.setdefault("use_gc", bool(use_gc))
            group.setdefault("gc_conv_only", bool(gc_conv_only))

    @torch.no_grad()
    def step(self, closure: Callable[[], float] | None = None) -> float | None:  # type: ignore[override]
        """One Ranger step: centralise gradients, RAdam update, Lookahead every k steps."""
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            if not group["use_gc"]:
                continue
            for p in group["params"]:
                if p.grad is not None and not p.grad.is_sparse:
                    p.grad.copy_(centralize_gradient(p.grad, group["gc_conv_only"]))
        # The slow weights start at the values before the first update. They are stored after
        # RAdam's step because RAdam initialises a parameter's state only when it is empty.
        new_slow = {
            p: p.detach().clone()
            for group in self.param_groups
            for p in group["params"]
            if p.grad is not None and "slow_buffer" not in self.state[p]
        }
        super().step()
        for p, slow in new_slow.items():
            self.state[p]["slow_buffer"] = slow
        for group in self.param_groups:
            group["lookahead_step"] += 1
            if group["lookahead_step"] % group["lookahead_k"] != 0:
                continue
            alpha = group["lookahead_alpha"]
            for p in group["params"]:
                state = self.state[p]
                if "slow_buffer" not in state:
                    continue
                slow = state["slow_buffer"]
                slow.add_(p.detach() - slow, alpha=alpha)
                p.copy_(slow)
        return loss
