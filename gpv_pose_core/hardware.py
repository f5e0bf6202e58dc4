"""Run-time CPU feature detection (never assumed): AMX-BF16, AVX-512 and a one-line description.

Linux reads ``/proc/cpuinfo``; elsewhere the flag checks answer False. bf16 support also needs
PyTorch's oneDNN (mkldnn) backend to report bf16 support.
"""

from __future__ import annotations

import os
import platform
from functools import lru_cache
from pathlib import Path

import torch

__all__ = [
    "cpu_flags",
    "cpu_model_name",
    "cpu_supports_amx_bf16",
    "cpu_supports_avx512",
    "cpu_description",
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
    for line in _read_cpuinfo().splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            return frozenset(value.split())
    return frozenset()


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
    """True when the CPU has AMX tiles with bf16 (flags ``amx_bf16`` and ``amx_tile``) and
    PyTorch's oneDNN backend reports bf16 support."""
    flags = cpu_flags()
    return {"amx_bf16", "amx_tile"} <= flags and _mkldnn_bf16_supported()


def cpu_supports_avx512() -> bool:
    """True when the CPU reports AVX-512 Foundation (flag ``avx512f``)."""
    return "avx512f" in cpu_flags()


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
    return (
        f"{cpu_model_name()} ({cores} cores usable, torch threads {torch.get_num_threads()}, "
        f"{feature_text}; torch {torch.__version__})"
    )
