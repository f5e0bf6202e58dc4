"""The C kernels compile for aarch64 (Jetson, Raspberry Pi, Graviton): cross-compiled with
Debian's gcc-aarch64-linux-gnu (``.ci/run`` installs it), as the generic level, warnings as
errors; the x86-only paths are behind their instruction-set macros."""

from __future__ import annotations

import shutil
import struct
import subprocess
from pathlib import Path

import pytest

from gpv_pose_core.model.ops import isa

SOURCE = Path(__file__).resolve().parents[3] / "gpv_pose_core/model/ops/native/gcn3d_kernels.c"
CROSS = "aarch64-linux-gnu-gcc"
EM_AARCH64 = 183


@pytest.mark.skipif(shutil.which(CROSS) is None,
                    reason=f"{CROSS} not installed (apt-get install gcc-aarch64-linux-gnu)")
def test_kernels_cross_compile_for_aarch64(tmp_path):
    (generic,) = isa.levels_for("aarch64")
    out = tmp_path / "gcn3d_kernels_generic.so"
    proc = subprocess.run(
        [CROSS, *isa.COMMON_FLAGS, *generic.compile_flags, "-Wall", "-Werror", "-shared",
         str(SOURCE), "-o", str(out), "-lm"],
        capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    header = out.read_bytes()[:20]
    assert header[:4] == b"\x7fELF" and header[4] == 2  # 64-bit ELF
    assert struct.unpack_from("<H", header, 18)[0] == EM_AARCH64
    symbols = subprocess.run(["aarch64-linux-gnu-nm", "-D", str(out)], capture_output=True,
                             text=True, check=False).stdout
    if symbols:  # binutils present: every entry point the loader binds is exported
        for name in ("gpv_graph_rows", "gpv_knn", "gpv_neighbor_argmax", "gpv_amx_compiled"):
            assert f" T {name}" in symbols, name
