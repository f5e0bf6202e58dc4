"""Sums of two table rows per output row, ``out[r] = table[rows[r, 0]] + table[rows[r, 1]]``.

The heads' factored first layer (``network.factored_first_layer``) adds each point's level-1
and level-2 vertex rows, ``(16 * 1028, 1024)`` outputs from a ``(5136, 1024)`` table while
training. The reference is ``F.embedding_bag(rows, table, mode="sum")``; on the CPU its
forward adds row by row through ``axpy`` calls and its backward sorts the indices and adds
the gradient rows by segments (~14 + 34 ms at that size on 2 threads). The native version
(``native/gcn3d_kernels.c``, ``gpv_row_pair_sum*``) is one vectorised pass each way; its
backward gives every thread its own range of columns, so the sums are race-free and in row
order whatever the thread count. Forward values are bitwise those of the reference (one
float addition per element); table gradients agree to float rounding (another summation
order).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.autograd.function import once_differentiable

from gpv_pose_core.model.ops.gcn3d_kernels import native_kernels

__all__ = ["row_pair_sum", "row_pair_sum_reference"]


def row_pair_sum_reference(table: Tensor, rows: Tensor) -> Tensor:
    """``table[rows[:, 0]] + table[rows[:, 1]]`` as ``F.embedding_bag`` sums it, ``(R, C)``."""
    return F.embedding_bag(rows, table, mode="sum")


def _native_applies(table: Tensor, rows: Tensor) -> bool:
    return (
        table.device.type == "cpu"
        and table.dtype == torch.float32
        and table.dim() == 2
        and rows.dim() == 2
        and rows.shape[1] == 2
        and rows.dtype in (torch.int64, torch.int32)
        and not torch.is_autocast_enabled("cpu")
        and native_kernels() is not None
    )


def row_pair_sum(table: Tensor, rows: Tensor) -> Tensor:
    """``out[r] = table[rows[r, 0]] + table[rows[r, 1]]``.

    Args:
        table: ``(T, C)`` float rows.
        rows: ``(R, 2)`` integer indices in ``[0, T)``.

    Returns:
        ``(R, C)`` of ``table``'s dtype, differentiable in ``table``; natively for fp32 CPU
        tensors, ``row_pair_sum_reference`` otherwise.

    Raises:
        IndexError: an index outside ``[0, T)``.
    """
    if not _native_applies(table, rows):
        return row_pair_sum_reference(table, rows)
    rows = rows.to(torch.int64).contiguous()
    if rows.numel() and (int(rows.min()) < 0 or int(rows.max()) >= table.shape[0]):
        raise IndexError(
            f"row_pair_sum: indices must lie in [0, {table.shape[0]}), got "
            f"[{int(rows.min())}, {int(rows.max())}]"
        )
    out: Tensor = _RowPairSum.apply(table, rows)
    return out


class _RowPairSum(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, table: Tensor, rows: Tensor) -> Tensor:  # type: ignore[override]
        lib = native_kernels()
        if lib is None:  # _native_applies checked it
            raise RuntimeError("the native kernels are not loaded")
        table = table.detach().contiguous()
        out = table.new_empty(rows.shape[0], table.shape[1])
        lib.gpv_row_pair_sum(
            table.data_ptr(), rows.data_ptr(), out.data_ptr(), rows.shape[0], table.shape[1],
            torch.get_num_threads(),
        )
        ctx.save_for_backward(rows)
        ctx.table_rows = table.shape[0]
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, None]:  # type: ignore[override]
        if not ctx.needs_input_grad[0]:
            return None, None
        lib = native_kernels()
        if lib is None:
            raise RuntimeError("the native kernels are not loaded")
        (rows,) = ctx.saved_tensors
        grad = grad.float().contiguous()
        grad_table = grad.new_zeros(ctx.table_rows, grad.shape[1])
        lib.gpv_row_pair_sum_backward(
            grad.data_ptr(), rows.data_ptr(), rows.shape[0], grad.shape[1],
            grad_table.data_ptr(), torch.get_num_threads(),
        )
        return grad_table, None
