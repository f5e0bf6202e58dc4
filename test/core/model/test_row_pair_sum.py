"""row_pair_sum: two table rows summed per output row, against an independent float64 loop and
``F.embedding_bag``; the native backward's column ranges and index checks."""

from __future__ import annotations

import pytest
import torch

from gpv_pose_core.model.ops.gcn3d_kernels import native_kernels
from gpv_pose_core.model.ops.row_pair_sum import row_pair_sum, row_pair_sum_reference


def _inputs(width: int, dtype: torch.dtype = torch.float32):
    gen = torch.Generator().manual_seed(width)
    table = torch.randn(37, width, generator=gen, dtype=dtype).requires_grad_(True)
    rows = torch.randint(0, 37, (101, 2), generator=gen)
    rows[5] = torch.tensor([4, 4])  # one row's two indices equal: its gradient counts twice
    grad = torch.randn(101, width, generator=gen, dtype=dtype)
    return table, rows, grad


def _loop(table: torch.Tensor, rows: torch.Tensor, grad: torch.Tensor):
    t = table.detach().double()
    out = torch.stack([t[i] + t[j] for i, j in rows.tolist()])
    g_table = torch.zeros_like(t)
    for r, (i, j) in enumerate(rows.tolist()):
        g_table[i] += grad[r].double()
        g_table[j] += grad[r].double()
    return out, g_table


# 1 and 13: scalar tails only; 16, 48: whole 16-column ranges; 1024: the heads' width.
@pytest.mark.parametrize("width", [1, 13, 16, 48, 1024])
def test_values_and_table_gradient_match_a_loop(width: int) -> None:
    table, rows, grad = _inputs(width)
    out = row_pair_sum(table, rows)
    want_out, want_grad = _loop(table, rows, grad)
    assert out.shape == (101, width) and out.dtype == torch.float32
    t = table.detach()
    assert torch.equal(out, t[rows[:, 0]] + t[rows[:, 1]])  # one float32 addition each
    torch.testing.assert_close(out.double(), want_out, rtol=1e-6, atol=1e-6)
    (g,) = torch.autograd.grad(out, table, grad)
    torch.testing.assert_close(g.double(), want_grad, rtol=1e-6, atol=1e-5)


def test_equals_embedding_bag_and_falls_back_for_other_dtypes() -> None:
    table, rows, grad = _inputs(48)
    out = row_pair_sum(table, rows)
    assert torch.equal(out, row_pair_sum_reference(table, rows))
    table64, rows64, grad64 = _inputs(48, torch.float64)
    out64 = row_pair_sum(table64, rows64)  # the reference (native kernels take fp32)
    want_out, want_grad = _loop(table64, rows64, grad64)
    torch.testing.assert_close(out64, want_out)
    (g,) = torch.autograd.grad(out64, table64, grad64)
    torch.testing.assert_close(g, want_grad)


def test_table_gradient_does_not_depend_on_the_thread_count() -> None:
    if native_kernels() is None:
        pytest.skip("native kernels unavailable here (no C compiler)")
    table, rows, grad = _inputs(1024)
    threads = torch.get_num_threads()
    grads = []
    try:
        for n in (1, 2, 3):
            torch.set_num_threads(n)
            (g,) = torch.autograd.grad(row_pair_sum(table, rows), table, grad)
            grads.append(g)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(grads[0], grads[1]) and torch.equal(grads[0], grads[2])


def test_an_index_outside_the_table_is_an_error() -> None:
    if native_kernels() is None:
        pytest.skip("native kernels unavailable here (no C compiler)")
    table, rows, _ = _inputs(16)
    rows[3, 1] = 37
    with pytest.raises(IndexError, match=r"\[0, 37\)"):
        row_pair_sum(table, rows)
    rows[3, 1] = -1
    with pytest.raises(IndexError):
        row_pair_sum(table, rows)
