"""Instruction-set levels of the native kernels: what each needs, how each is compiled, and
which one this process runs.

The C source (``native/gcn3d_kernels.c``) is compiled once per level when the package is
installed (``setup.py``: ``pip install``, ``colcon build``, ``make setup``), never for the build
machine's own CPU (no ``-march=native``); at run time :func:`selected_level` picks the highest
level the CPU has. ``GPV_POSE_ISA=generic|avx2|avx512|amx`` forces a lower one, for measuring
every path on one machine; :func:`export_torch_limits` then also caps oneDNN
(``ONEDNN_MAX_CPU_ISA``), ATen (``ATEN_CPU_CAPABILITY``) and MKL (``MKL_ENABLE_INSTRUCTIONS``)
to match, which takes effect only if it runs before torch's first CPU operation
(``import gpv_pose_core`` calls it).

Standard library only: ``setup.py`` loads this file by path, before torch is installed.
"""

from __future__ import annotations

import hashlib
import os
import platform
from collections.abc import Iterable, Mapping, MutableMapping
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "ISA_ENV",
    "LEVELS",
    "IsaLevel",
    "IsaError",
    "cpu_flags",
    "detect_level",
    "export_torch_limits",
    "library_stem",
    "levels_up_to",
    "selected_level",
]

#: The environment variable that forces a (lower) level.
ISA_ENV = "GPV_POSE_ISA"


class IsaError(ValueError):
    """An invalid ``GPV_POSE_ISA`` value; the message lists the valid ones."""


@dataclass(frozen=True)
class IsaLevel:
    """One instruction-set level.

    Attributes:
        name: ``generic`` | ``avx2`` | ``avx512`` | ``amx``.
        cpu_flags: ``/proc/cpuinfo`` flags the CPU must report (x86-64 only).
        compile_flags: compiler flags beyond the common ones (``COMMON_FLAGS``).
        onednn_isa: the ``ONEDNN_MAX_CPU_ISA`` value that limits oneDNN to this level.
        aten_capability: the ``ATEN_CPU_CAPABILITY`` value that limits ATen to this level.
        mkl_instructions: the ``MKL_ENABLE_INSTRUCTIONS`` value that limits MKL (torch's fp32
            matrix products) to this level; empty: no limit.
    """

    name: str
    cpu_flags: frozenset[str]
    compile_flags: tuple[str, ...]
    onednn_isa: str
    aten_capability: str
    mkl_instructions: str


_AVX2 = ("-mavx2", "-mfma", "-mf16c")
_AVX512 = (*_AVX2, "-mavx512f", "-mavx512bw", "-mavx512dq", "-mavx512vl",
           "-mprefer-vector-width=512")

#: Every level, lowest first. ``generic`` is the only one on other architectures (on aarch64
#: the compiler vectorises with NEON, which every aarch64 CPU has).
LEVELS: tuple[IsaLevel, ...] = (
    IsaLevel("generic", frozenset(), (), "SSE41", "default", "SSE4_2"),
    IsaLevel("avx2", frozenset({"avx2", "fma", "f16c"}), _AVX2, "AVX2", "avx2", "AVX2"),
    IsaLevel("avx512", frozenset({"avx2", "fma", "f16c", "avx512f", "avx512bw", "avx512dq",
                                  "avx512vl"}), _AVX512, "AVX512_CORE", "avx512", "AVX512"),
    IsaLevel("amx", frozenset({"avx2", "fma", "f16c", "avx512f", "avx512bw", "avx512dq",
                               "avx512vl", "avx512_bf16", "amx_tile", "amx_bf16"}),
             (*_AVX512, "-mavx512bf16", "-mamx-tile", "-mamx-bf16"), "AVX512_CORE_AMX",
             "avx512", ""),
)
_BY_NAME = {level.name: level for level in LEVELS}

#: Flags of every build (OpenMP, C11, position-independent).
#: ``-fno-trapping-math``: floating-point operations raise no signals here, so gcc may compute
#: both sides of a select and vectorise it; without it, a select feeding an addition kept
#: ``gpv_bn_relu_grad_input`` scalar below AVX-512 (no masks): 3.6x slower on AVX2. It
#: changes no value (no reassociation, rounding and NaN rules as before).
COMMON_FLAGS = ("-O3", "-std=c11", "-fPIC", "-fopenmp", "-fno-trapping-math")


def source_tag(source: bytes) -> str:
    """The tag of a C source (16 hex digits of its SHA-256) that a library built from it
    returns from ``gpv_source_tag()``: a library built from another source is stale."""
    return hashlib.sha256(source).hexdigest()[:16]


def source_tag_flag(source: bytes) -> str:
    """The compiler flag that builds ``source_tag(source)`` into the library."""
    return f'-DGPV_SOURCE_TAG="{source_tag(source)}"'


def _is_x86(machine: str | None = None) -> bool:
    return (machine or platform.machine()).lower() in ("x86_64", "amd64", "i686", "i386")


def cpu_flags(cpuinfo: str | None = None) -> frozenset[str]:
    """Feature flags of the first processor in ``/proc/cpuinfo`` (empty if unknown)."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace")
        except OSError:
            return frozenset()
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            return frozenset(value.split())
    return frozenset()


def levels_for(machine: str | None = None) -> tuple[IsaLevel, ...]:
    """The levels that exist on this architecture (x86-64: all four; elsewhere: generic)."""
    return LEVELS if _is_x86(machine) else LEVELS[:1]


def detect_level(flags: Iterable[str], machine: str | None = None) -> IsaLevel:
    """The highest level whose CPU flags are all in ``flags``."""
    have = frozenset(flags)
    best = LEVELS[0]
    for level in levels_for(machine):
        if level.cpu_flags <= have:
            best = level
    return best


def selected_level(
    flags: Iterable[str] | None = None,
    machine: str | None = None,
    env: Mapping[str, str] | None = None,
) -> IsaLevel:
    """The level this process runs: the detected one, or ``GPV_POSE_ISA`` when that is lower
    (a higher one than the CPU has is refused, since it would crash on an illegal instruction).

    Raises:
        IsaError: ``GPV_POSE_ISA`` names no level, or one this CPU cannot run.
    """
    env = os.environ if env is None else env
    detected = detect_level(cpu_flags() if flags is None else flags, machine)
    forced = env.get(ISA_ENV, "").strip().lower()
    if not forced:
        return detected
    if forced not in _BY_NAME:
        raise IsaError(f"{ISA_ENV}={forced!r}: use one of {', '.join(_BY_NAME)}")
    level = _BY_NAME[forced]
    if LEVELS.index(level) > LEVELS.index(detected):
        raise IsaError(
            f"{ISA_ENV}={forced}: this CPU supports at most {detected.name} "
            f"(it lacks {', '.join(sorted(level.cpu_flags - frozenset(flags or cpu_flags())))})"
        )
    return level


def levels_up_to(level: IsaLevel) -> tuple[IsaLevel, ...]:
    """``level`` and every level below it, highest first (the loader's order of preference)."""
    return tuple(reversed(LEVELS[: LEVELS.index(level) + 1]))


def library_stem(level: IsaLevel) -> str:
    """The base name of a level's shared library (``gcn3d_kernels_avx2``)."""
    return f"gcn3d_kernels_{level.name}"


def export_torch_limits(env: MutableMapping[str, str] | None = None) -> str | None:
    """With ``GPV_POSE_ISA`` set, cap oneDNN, ATen and MKL to that level too (unless the user
    set ``ONEDNN_MAX_CPU_ISA`` / ``ATEN_CPU_CAPABILITY`` / ``MKL_ENABLE_INSTRUCTIONS`` already).
    Returns the level's name, or None when nothing is forced. An invalid value is left for
    :func:`selected_level` to report.
    """
    target: MutableMapping[str, str] = os.environ if env is None else env
    forced = target.get(ISA_ENV, "").strip().lower()
    level = _BY_NAME.get(forced)
    if level is None:
        return None
    target.setdefault("ONEDNN_MAX_CPU_ISA", level.onednn_isa)
    target.setdefault("ATEN_CPU_CAPABILITY", level.aten_capability)
    if level.mkl_instructions:
        target.setdefault("MKL_ENABLE_INSTRUCTIONS", level.mkl_instructions)
    return level.name
