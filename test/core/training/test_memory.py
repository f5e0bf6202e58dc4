"""keep_freed_memory: a freed large block is reused without new page faults (glibc Linux)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from gpv_pose_core.training.memory import keep_freed_memory

_PROBE = """
import resource, sys
from gpv_pose_core.training.memory import keep_freed_memory
applied = keep_freed_memory() if sys.argv[1] == "keep" else None
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
before = faults()
for _ in range(6):
    block = bytearray(64 * 2**20)  # 64 MB (zero-filled: every page touched), above
    del block                      # glibc's largest mmap threshold
print(applied, faults() - before)
"""


def _faults(mode: str) -> tuple[str, int]:
    out = subprocess.run([sys.executable, "-c", _PROBE, mode], capture_output=True, text=True,
                         check=True, timeout=120).stdout.split()
    return out[0], int(out[1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt is Linux-only")
def test_freed_blocks_are_reused_without_page_faults() -> None:
    applied, kept = _faults("keep")
    if applied != "True":
        pytest.skip("not glibc: mallopt unavailable, keep_freed_memory is a no-op")
    _, plain = _faults("plain")
    pages = 64 * 2**20 // 4096  # of one block
    assert plain > 5 * pages  # without it, each of the six allocations faults its pages anew
    assert kept < 2 * pages  # with it, at most one more block's worth of heap is grown


def test_is_a_no_op_off_linux(monkeypatch) -> None:
    monkeypatch.setattr(sys, "platform", "darwin")
    assert keep_freed_memory() is False
