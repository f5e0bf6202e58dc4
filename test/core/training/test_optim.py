"""Ranger against a hand-stepped numpy reference, and the learning-rate schedule."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch

from gpv_pose_core.training.optim import OptimizerConfigError, Ranger, centralize_gradient
from gpv_pose_core.training.schedule import (
    ScheduleError,
    flat_cosine_factor,
    flat_cosine_scheduler,
)


def _reference_ranger(w0, grad_fn, steps, lr, b1, b2, eps, alpha, k, use_gc):
    """Hand-written RAdam (rectification threshold 5) + GC + Lookahead in float64 numpy."""
    w = w0.copy()
    m = np.zeros_like(w)
    v = np.zeros_like(w)
    slow = w0.copy()
    rho_inf = 2.0 / (1.0 - b2) - 1.0
    history = []
    for t in range(1, steps + 1):
        g = grad_fn(w)
        if use_gc and g.ndim > 1:
            g = g - g.mean(axis=tuple(range(1, g.ndim)), keepdims=True)
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g * g
        m_hat = m / (1 - b1**t)
        rho_t = rho_inf - 2 * t * b2**t / (1 - b2**t)
        if rho_t > 5:
            rect = math.sqrt((rho_t - 4) * (rho_t - 2) * rho_inf
                             / ((rho_inf - 4) * (rho_inf - 2) * rho_t))
            w = w - lr * m_hat * rect * math.sqrt(1 - b2**t) / (np.sqrt(v) + eps)
        else:
            w = w - lr * m_hat
        if t % k == 0:
            slow = slow + alpha * (w - slow)
            w = slow.copy()
        history.append(w.copy())
    return history


def _quadratic():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(4, 3))
    h = np.diag([1.0, 4.0, 0.5])  # loss = 0.5 * sum((W - A) H (W - A)^T)
    return a, h


@pytest.mark.parametrize("use_gc", [True, False])
def test_ranger_matches_hand_stepped_reference(use_gc):
    a, h = _quadratic()
    w0 = np.zeros((4, 3))
    lr, b1, b2, eps, alpha, k = 0.05, 0.95, 0.999, 1e-5, 0.5, 6
    reference = _reference_ranger(w0, lambda w: (w - a) @ h, 20, lr, b1, b2, eps, alpha, k,
                                  use_gc)
    weight = torch.nn.Parameter(torch.zeros(4, 3, dtype=torch.float64))
    opt = Ranger([weight], lr=lr, betas=(b1, b2), eps=eps, alpha=alpha, k=k, use_gc=use_gc)
    target = torch.tensor(a)
    hess = torch.tensor(h)
    for step in range(20):
        opt.zero_grad()
        loss = 0.5 * torch.sum(((weight - target) @ hess) * (weight - target))
        loss.backward()
        opt.step()
        np.testing.assert_allclose(weight.detach().numpy(), reference[step], rtol=1e-10,
                                   atol=1e-12, err_msg=f"step {step + 1}")


def test_ranger_reduces_a_quadratic_and_resumes_exactly():
    a, h = _quadratic()
    target, hess = torch.tensor(a), torch.tensor(h)

    def run(opt, weight, steps):
        for _ in range(steps):
            opt.zero_grad()
            loss = 0.5 * torch.sum(((weight - target) @ hess) * (weight - target))
            loss.backward()
            opt.step()
        final = weight.detach() - target
        return float(0.5 * torch.sum((final @ hess) * final))

    w_full = torch.nn.Parameter(torch.zeros(4, 3, dtype=torch.float64))
    # Centralisation constrains 2-D weights (row means stay fixed), so it is off here.
    opt_full = Ranger([w_full], lr=0.05, use_gc=False)
    start = run(opt_full, w_full, 0)
    end = run(opt_full, w_full, 400)
    assert end < 0.05 * start

    w_a = torch.nn.Parameter(torch.zeros(4, 3, dtype=torch.float64))
    opt_a = Ranger([w_a], lr=0.05)
    run(opt_a, w_a, 9)
    w_b = torch.nn.Parameter(w_a.detach().clone())
    opt_b = Ranger([w_b], lr=0.05)
    # A deep copy, as a checkpoint file is: state_dict() returns references to live tensors.
    opt_b.load_state_dict(copy.deepcopy(opt_a.state_dict()))
    run(opt_a, w_a, 9)
    run(opt_b, w_b, 9)
    torch.testing.assert_close(w_a, w_b, rtol=0, atol=0)


def test_centralize_gradient():
    g = torch.arange(24.0).reshape(2, 3, 4)
    c = centralize_gradient(g)
    torch.testing.assert_close(c.mean(dim=(1, 2)), torch.zeros(2))
    torch.testing.assert_close(c[1, 0, 0], torch.tensor(12.0 - 17.5))
    bias = torch.arange(3.0)
    torch.testing.assert_close(centralize_gradient(bias), bias)
    matrix = torch.ones(2, 2)
    torch.testing.assert_close(centralize_gradient(matrix, conv_only=True), matrix)


def test_ranger_rejects_bad_hyperparameters():
    p = [torch.nn.Parameter(torch.zeros(2))]
    with pytest.raises(OptimizerConfigError, match="alpha"):
        Ranger(p, alpha=0.0)
    with pytest.raises(OptimizerConfigError, match="k"):
        Ranger(p, k=0)


def test_schedule_values():
    total = 100
    assert flat_cosine_factor(0, total) == 1.0
    assert flat_cosine_factor(71, total) == 1.0
    assert flat_cosine_factor(72, total) == pytest.approx(1.0)
    assert flat_cosine_factor(86, total) == pytest.approx(0.5)  # half way through the anneal
    assert flat_cosine_factor(100, total) == pytest.approx(0.0, abs=1e-12)
    expected_79 = 0.5 * (1 + math.cos(math.pi * 7 / 28))
    assert flat_cosine_factor(79, total) == pytest.approx(expected_79)
    assert flat_cosine_factor(86, total, final_factor=0.1) == pytest.approx(0.55)
    # Linear warm-up from 0.001 to 1 over 10 steps.
    assert flat_cosine_factor(0, total, warmup_steps=10) == pytest.approx(0.001)
    assert flat_cosine_factor(5, total, warmup_steps=10) == pytest.approx(0.001 + 0.999 * 0.5)
    assert flat_cosine_factor(10, total, warmup_steps=10) == 1.0
    with pytest.raises(ScheduleError):
        flat_cosine_factor(0, 0)


def test_scheduler_drives_optimizer_lr():
    p = torch.nn.Parameter(torch.zeros(1))
    opt = Ranger([p], lr=1e-4)
    sched = flat_cosine_scheduler(opt, total_steps=10, anneal_point=0.5)
    lrs = []
    for _ in range(10):
        lrs.append(opt.param_groups[0]["lr"])
        p.grad = torch.ones(1)
        opt.step()
        sched.step()
    expected = [1e-4 * flat_cosine_factor(s, 10, 0.5) for s in range(10)]
    np.testing.assert_allclose(lrs, expected, rtol=1e-12)
    assert lrs[4] == pytest.approx(1e-4) and lrs[9] < lrs[6] < lrs[5]
