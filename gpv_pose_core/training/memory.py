"""Keep freed heap memory in the process while training (glibc ``mallopt``).

A training step at 1028 points allocates activations of ~67 MB each (16 x 1028 x 1024 fp32).
glibc serves blocks above its mmap threshold (at most 32 MB) with fresh ``mmap`` pages and
unmaps them on free, so every step page-faults and zero-fills several GB anew. Switching
``mmap`` off and never trimming the heap makes freed blocks reusable (torch's aligned blocks
only in part: a probe still saw two thirds of the faults, but fewer). Measured on a 2-core Xeon
(AVX-512, AMX), batch 16 at 1028 points, one process each, alternating: a whole training step
3.85 / 3.95 s -> 2.98 / 3.12 s (set at start-up, ``GLIBC_TUNABLES``) and 4.76 -> 3.29 s (this
function), identical losses. The process then keeps its peak heap until it exits.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

__all__ = ["keep_freed_memory"]

_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_TRIM_NEVER = 2**31 - 1  # mallopt takes an int; ~2 GiB of free heap top before a trim


def keep_freed_memory() -> bool:
    """Tell glibc's allocator to reuse freed memory instead of returning it to the OS.

    Returns True when the settings were applied (Linux with glibc), False elsewhere (no
    change: macOS, musl, Windows).
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, _TRIM_NEVER))
