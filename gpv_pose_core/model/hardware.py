"""Run-time CPU feature detection (never assumed): AMX-BF16, AVX-512 and a one-line
description; and the heap setting that keeps CPU inference from page-faulting every frame.

Linux reads ``/proc/cpuinfo``; elsewhere the flag checks answer False. bf16 support also needs
PyTorch's oneDNN (mkldnn) backend to report bf16 support. A level forced lower with
``GPV_POSE_ISA`` (``ops.isa``) counts as what the CPU has: ``GPV_POSE_ISA=avx2`` on an AMX
machine answers like an AVX2 machine.
"""

from __future__ import annotations

import ctypes
import logging
import os
import platform
import threading
from contextlib import AbstractContextManager, nullcontext
from functools import lru_cache
from pathlib import Path
from typing import Any, cast

import torch

from gpv_pose_core.model.ops import isa

__all__ = [
    "keep_freed_heap_memory",
    "heap_tuning_status",
    "numpy_blas_on_calling_thread",
    "cpu_flags",
    "cpu_model_name",
    "cpu_supports_amx_bf16",
    "cpu_supports_avx512",
    "cpu_description",
    "isa_level",
]

_CPUINFO = Path("/proc/cpuinfo")


@lru_cache(maxsize=1)
def _read_cpuinfo() -> str:
    try:
        return _CPUINFO.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return ""


def cpu_flags() -> frozenset[str]:
    """The CPU feature flags of the first processor in ``/proc/cpuinfo`` (empty if unknown)."""
    return isa.cpu_flags(_read_cpuinfo())


def isa_level() -> isa.IsaLevel:
    """The instruction-set level this process runs (``isa.selected_level``)."""
    return isa.selected_level(cpu_flags())


def cpu_model_name() -> str:
    """The CPU model name, or ``platform.processor()`` when ``/proc/cpuinfo`` has none."""
    for line in _read_cpuinfo().splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "model name":
            return value.strip()
    return platform.processor() or platform.machine() or "unknown CPU"


def _mkldnn_bf16_supported() -> bool:
    """Whether PyTorch's oneDNN backend can run bf16 kernels on this CPU (run-time query)."""
    mkldnn = getattr(torch.backends, "mkldnn", None)
    if mkldnn is None or not mkldnn.is_available():
        return False
    checks = (
        lambda: torch.ops.mkldnn._is_mkldnn_bf16_supported(),
        lambda: torch.backends.mkldnn.is_bf16_supported(),  # type: ignore[attr-defined]
    )
    for check in checks:
        try:
            return bool(check())
        except (AttributeError, RuntimeError, TypeError):
            continue
    return False


def cpu_supports_amx_bf16() -> bool:
    """True when the CPU has AMX tiles with bf16 (flags ``amx_bf16`` and ``amx_tile``), the
    selected level is ``amx`` and PyTorch's oneDNN backend reports bf16 support."""
    flags = cpu_flags()
    return ({"amx_bf16", "amx_tile"} <= flags and isa_level().name == "amx"
            and _mkldnn_bf16_supported())


def cpu_supports_avx512() -> bool:
    """True when the CPU reports AVX-512 Foundation (flag ``avx512f``) and the selected level
    uses it."""
    return "avx512f" in cpu_flags() and isa_level().name in ("avx512", "amx")


def cpu_description() -> str:
    """One line: model name, usable cores, PyTorch threads and the relevant features."""
    feats = []
    if cpu_supports_avx512():
        feats.append("AVX-512")
    if cpu_supports_amx_bf16():
        feats.append("AMX-BF16")
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count() or 1
    feature_text = ", ".join(feats) if feats else "no AVX-512/AMX"
    forced = os.environ.get(isa.ISA_ENV)
    if forced:
        feature_text += f"; {isa.ISA_ENV}={forced}"
    return (
        f"{cpu_model_name()} ({cores} cores usable, torch threads {torch.get_num_threads()}, "
        f"{feature_text}; torch {torch.__version__})"
    )


# glibc's malloc returns large freed blocks (>= its mmap threshold, or at the heap's top beyond
# its trim threshold) to the kernel, so a later frame's tensors come back as fresh pages that
# fault on first touch. Measured on 5 objects x 1028 points, bf16, 2 threads, 4 processes each
# way: without the settings below 8.8k-17k minor page faults and 12-31 ms of system time per
# frame (65-81 ms a frame), with them 0-613 faults and < 1 ms (55-58 ms a frame), the same
# peak resident memory (~525 MB): the freed memory is reused rather than added to.
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
#: glibc's largest allowed mmap threshold on 64-bit systems (32 MiB).
_MMAP_THRESHOLD_BYTES = 32 * 1024 * 1024
_TRIM_THRESHOLD_BYTES = 1 << 30

_heap_lock = threading.Lock()
_heap_state = "untried"


def keep_freed_heap_memory() -> bool:
    """Make glibc's malloc keep freed memory for reuse (blocks below 32 MiB come from the heap,
    which is trimmed only beyond 1 GiB of free space at its top) instead of returning it to the
    kernel, so repeated same-sized tensors do not page-fault on every frame. Process-wide and
    once; a no-op (False) off glibc or with ``GPV_POSE_HEAP_TUNING=0``. The estimator calls it
    for CPU devices. Returns whether the settings are in effect.
    """
    global _heap_state
    with _heap_lock:
        if _heap_state == "untried":
            _heap_state = _apply_heap_tuning()
        return _heap_state == "applied"


def _apply_heap_tuning() -> str:
    if os.environ.get("GPV_POSE_HEAP_TUNING", "1") == "0":
        return "disabled by GPV_POSE_HEAP_TUNING=0"
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return "not glibc"
    try:
        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
    except (OSError, AttributeError) as err:
        return f"unavailable: {err}"
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    if mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_BYTES) != 1:
        return "mallopt refused the mmap threshold"
    if mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD_BYTES) != 1:
        return "mallopt refused the trim threshold"
    return "applied"


def heap_tuning_status() -> str:
    """``"applied"``, ``"untried"`` or why ``keep_freed_heap_memory`` did not apply."""
    return _heap_state


@lru_cache(maxsize=1)
def _blas_controller() -> Any:
    """threadpoolctl's view of the BLAS libraries loaded (numpy's), once; None without it."""
    try:
        from threadpoolctl import ThreadpoolController
    except ImportError:  # a dependency (setup.py); an install without it only loses the guard
        logging.getLogger("gpv_pose").warning(
            "threadpoolctl is not installed: numpy's BLAS threads may slow the network after "
            "the face and laptop refinements (pip install threadpoolctl)")
        return None
    return ThreadpoolController()


def numpy_blas_on_calling_thread() -> AbstractContextManager[object]:
    """A context in which numpy's BLAS (OpenBLAS in numpy's wheels, or MKL) runs its products
    on the calling thread, restored on exit; torch's thread pool is not touched.

    Why: the steps after the network run a few products large enough for OpenBLAS to start
    its own threads (a (1024, 3) x (3, 300) RANSAC score), and those threads keep spinning on
    the cores when the call returns, where torch's threads then run the next frame's network:
    measured on a 2-core AMD EPYC, a 5-object `fast` int8 frame with a laptop took 126 ms
    against 34 ms without its laptop step, and 35 ms with the step under this context.
    """
    controller = _blas_controller()
    if controller is None:
        return nullcontext()
    return cast(AbstractContextManager[object], controller.limit(limits=1, user_api="blas"))
