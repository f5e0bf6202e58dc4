"""Fast row kernels behind ``GPVNet.forward_pose``: small C loops (``native/``), with dispatch
to the torch references of ``reference`` wherever they do not apply.

The C source is compiled once per instruction-set level when the package is installed
(``setup.py``; levels and flags in ``isa``). ``native_kernels()`` loads, once per process, the
library of the level this CPU runs (``isa.selected_level``: the highest it has, or
``GPV_POSE_ISA``); where that library was not built at install it compiles it with the system
C compiler, saying so in a log line (cached under ``~/.cache/gpv_pose/kernels``). It returns
None where that is impossible or disabled (``GPV_POSE_NATIVE_KERNELS=0``); every public
function here then falls back to torch with the same results (to float rounding).
"""

from __future__ import annotations

import ctypes
import hashlib
import importlib.machinery
import logging
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import NamedTuple

import torch
from torch import Tensor

from gpv_pose_core.model import hardware
from gpv_pose_core.model.hardware import cpu_flags
from gpv_pose_core.model.ops import isa
from gpv_pose_core.model.ops.reference import (
    cross_sq_dist,
    graph_conv_rows,
    self_sq_dist,
    surface_conv_rows,
)
from gpv_pose_core.model.ops.reference import smallest_k as reference_smallest_k

__all__ = [
    "amx_available",
    "amx_mm",
    "amx_pack",
    "I8Heads",
    "I8Weights",
    "gather_add_relu",
    "gather_add_relu_f32",
    "i8_heads",
    "i8_matmul",
    "i8_matmul_affine",
    "i8_column_sums",
    "i8_quantize_affine_rows",
    "i8_quantize_rows",
    "i8_quantize_weights",
    "i8_stack_heads",
    "int8_vnni_wanted",
    "graph_rows",
    "knn",
    "max_candidate_pairs",
    "native_kernels",
    "neighbor_argmax",
    "neighbor_argmax_backward",
    "native_kernels_status",
    "pair_dots",
    "set_int8_vnni",
    "smallest_k",
    "surface_rows",
]


# The surface/graph row kernels are one fused C loop each: per row they keep the (S * C)
# accumulator in L1 and never write the neighbour x support x channel products to memory.
# Used for contiguous fp32 (graph rows: also bf16 features) CPU tensors when available;
# anything else (no compiler, other dtype or device, GPV_POSE_NATIVE_KERNELS=0) uses the torch
# references in ``reference``. Results equal those to float rounding (the 3-term dot product
# may be contracted to FMAs).

#: The C source, shipped beside this module and compiled at first use (``_build_native``).
_NATIVE_SOURCE_PATH = Path(__file__).with_name("native") / "gcn3d_kernels.c"


_native_lock = threading.Lock()
_native_lib: ctypes.CDLL | None = None
_native_state = "untried"  # "untried" | "ready" | reason it is unavailable
_native_info: dict[str, str] = {}
_log = logging.getLogger("gpv_pose")


def _native_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "gpv_pose" / "kernels"


def _compile(source: str, compiler: str, flags: list[str], cache: Path) -> Path:
    tag = hashlib.sha256(
        (source + " ".join(flags) + compiler + platform.machine()).encode()
    ).hexdigest()[:16]
    lib_path = cache / f"gcn3d_{tag}.so"
    if lib_path.is_file():
        return lib_path
    with tempfile.TemporaryDirectory(dir=cache) as tmp:
        src = os.path.join(tmp, "gcn3d.c")
        out = os.path.join(tmp, "gcn3d.so")
        with open(src, "w", encoding="utf-8") as fh:
            fh.write(source)
        proc = subprocess.run(
            [compiler, *flags, "-shared", src, "-o", out, "-lm"],
            capture_output=True,
            text=True,
            timeout=180,
            check=False,
        )
        if proc.returncode != 0:
            raise OSError(f"compiling the gcn3d kernels failed: {proc.stderr[-500:]}")
        os.replace(out, lib_path)
    return lib_path


def packaged_library(level: isa.IsaLevel) -> Path | None:
    """The library of ``level`` built at install time (beside the C source), if present."""
    folder = _NATIVE_SOURCE_PATH.parent
    for suffix in (*importlib.machinery.EXTENSION_SUFFIXES, ".so"):
        path = folder / f"{isa.library_stem(level)}{suffix}"
        if path.is_file():
            return path
    return None


def _compile_at_first_use(level: isa.IsaLevel) -> Path:
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        raise OSError("no C compiler (cc/gcc) on PATH")
    cache = _native_cache_dir()
    try:
        cache.mkdir(parents=True, exist_ok=True)
    except OSError:
        cache = Path(tempfile.gettempdir()) / "gpv_pose_kernels"
        cache.mkdir(parents=True, exist_ok=True)
    source = _NATIVE_SOURCE_PATH.read_text(encoding="utf-8")
    flags = [*isa.COMMON_FLAGS, *level.compile_flags,
             isa.source_tag_flag(_NATIVE_SOURCE_PATH.read_bytes())]
    try:
        return _compile(source, compiler, flags, cache)
    except (OSError, subprocess.SubprocessError):
        # e.g. a compiler without OpenMP: the kernels then run single-threaded
        return _compile(source, compiler, [f for f in flags if f != "-fopenmp"], cache)


def _stale(lib: ctypes.CDLL) -> str:
    """Why ``lib`` was not built from the shipped C source ("" if it was)."""
    try:
        fn = lib.gpv_source_tag
    except AttributeError:
        return "from an older source (no source tag)"
    fn.argtypes = []
    fn.restype = ctypes.c_char_p
    built = (fn() or b"").decode()
    want = isa.source_tag(_NATIVE_SOURCE_PATH.read_bytes())
    return "" if built == want else f"from another source (tag {built or 'none'}, not {want})"


def _declare(lib: ctypes.CDLL) -> None:
    """Argument and result types of every native function (AttributeError: a library built
    from an older source lacks one)."""
    i64, ptr, c_int = ctypes.c_int64, ctypes.c_void_p, ctypes.c_int
    lib.gpv_surface_rows.argtypes = [ptr, ptr, ptr, i64, i64, i64, i64, c_int]
    lib.gpv_surface_rows.restype = None
    lib.gpv_graph_rows.argtypes = [
        ptr, ptr, ptr, i64, ptr, ptr, ptr, i64, i64, i64, i64, c_int
    ]
    lib.gpv_graph_rows.restype = None
    lib.gpv_graph_rows_bf16.argtypes = [ptr, ptr, ptr, i64, ptr, ptr, i64, i64, i64, i64, c_int]
    lib.gpv_neighbor_argmax.argtypes = [
        ptr, ptr, ptr, i64, ptr, ptr, ptr, ptr, ptr, i64, i64, i64, i64, c_int
    ]
    lib.gpv_neighbor_argmax.restype = None
    lib.gpv_neighbor_argmax_backward.argtypes = [
        ptr, ptr, ptr, ptr, ptr, ptr, ptr, ptr, i64, i64, i64, i64, c_int
    ]
    lib.gpv_neighbor_argmax_backward.restype = None
    lib.gpv_graph_rows_bf16.restype = c_int
    lib.gpv_gather_add_relu_bf16_f32.argtypes = [
        ptr, i64, ptr, i64, ptr, ptr, i64, ptr, ptr, i64, i64, c_int
    ]
    lib.gpv_gather_add_relu_bf16_f32.restype = None
    lib.gpv_smallest_k.argtypes = [ptr, i64, ptr, i64, i64, i64, ptr, c_int]
    lib.gpv_smallest_k.restype = None
    lib.gpv_knn.argtypes = [ptr, ptr, ptr, i64, i64, ptr, ptr, i64, i64, c_int, ptr, c_int]
    lib.gpv_knn.restype = None
    lib.gpv_max_candidate_pairs.argtypes = [
        ptr, i64, i64, i64, ctypes.c_float, ptr, ptr, i64, c_int
    ]
    lib.gpv_max_candidate_pairs.restype = i64
    lib.gpv_pair_dots.argtypes = [ptr, i64, ptr, ptr, i64, ptr, i64, i64, ptr, c_int]
    lib.gpv_pair_dots.restype = None
    lib.gpv_dist_rows.argtypes = [ptr, ptr, ptr, i64, i64, ptr, ptr, i64, c_int, ptr]
    lib.gpv_dist_rows.restype = None
    lib.gpv_amx_compiled.argtypes = []
    lib.gpv_amx_compiled.restype = c_int
    lib.gpv_amx_request.argtypes = []
    lib.gpv_amx_request.restype = c_int
    lib.gpv_amx_gemm.argtypes = [ptr, i64, ptr, ptr, i64, i64, i64, i64, c_int]
    lib.gpv_amx_gemm.restype = None
    lib.gpv_centre_affine_relu.argtypes = [ptr, ptr, i64, ptr, ptr, ptr, i64, i64, c_int]
    lib.gpv_centre_affine_relu.restype = None
    lib.gpv_amx_heads.argtypes = [
        ptr, i64, i64, ptr, i64, ptr, ptr, ptr, ptr, ptr, i64, i64, ptr, i64, i64, c_int
    ]
    lib.gpv_amx_heads.restype = c_int
    lib.gpv_i8_heads.argtypes = [
        ptr, ptr, i64, i64, ptr, ptr, i64, ptr, ptr, ptr, ptr, ptr, ptr, ptr, ptr, i64, i64, ptr,
        i64, i64, c_int,
    ]
    lib.gpv_i8_heads.restype = c_int
    lib.gpv_i8_gemm.argtypes = [ptr, ptr, i64, i64, ptr, ptr, i64, ptr, c_int]
    lib.gpv_i8_gemm.restype = None
    lib.gpv_i8_quantize_rows.argtypes = [ptr, i64, i64, ptr, ptr, c_int]
    lib.gpv_i8_quantize_rows.restype = None
    for name in ("gpv_gather_add_relu_f32", "gpv_gather_add_relu_bf16"):
        fn = getattr(lib, name)
        fn.argtypes = [ptr, ptr, ptr, ptr, ptr, ptr, i64, i64, c_int]
        fn.restype = None
    lib.gpv_bn_sums.argtypes = [ptr, ptr, i64, i64, ptr, c_int]
    lib.gpv_bn_sums.restype = c_int
    lib.gpv_bn_relu_apply.argtypes = [ptr, ptr, ptr, ptr, i64, i64, c_int]
    lib.gpv_bn_relu_apply.restype = None
    lib.gpv_bn_relu_grad_sums.argtypes = [ptr, ptr, ptr, ptr, ptr, i64, i64, ptr, c_int]
    lib.gpv_bn_relu_grad_sums.restype = c_int
    lib.gpv_bn_relu_grad_input.argtypes = [
        ptr, ptr, ptr, ptr, ptr, ptr, ptr, ptr, i64, i64, c_int
    ]
    lib.gpv_bn_relu_grad_input.restype = None
    lib.gpv_row_pair_sum.argtypes = [ptr, ptr, ptr, i64, i64, c_int]
    lib.gpv_row_pair_sum.restype = None
    lib.gpv_row_pair_sum_backward.argtypes = [ptr, ptr, i64, i64, ptr, c_int]
    lib.gpv_row_pair_sum_backward.restype = None
    lib.gpv_set_int8_vnni.argtypes = [c_int]
    lib.gpv_set_int8_vnni.restype = c_int
    lib.gpv_int8_vnni_flag.argtypes = []
    lib.gpv_int8_vnni_flag.restype = ctypes.c_char_p


def _build_native() -> ctypes.CDLL:
    """Load the library of the selected level: the one built at install, else (with a log line)
    compiled now into the cache; a level that is absent and cannot be compiled falls back to
    the next lower one."""
    global _native_info
    chosen = hardware.isa_level()
    errors = []
    lib_path = None
    for level in isa.levels_up_to(chosen):
        packaged = packaged_library(level)
        if packaged is not None:
            lib_path, how = packaged, "built at install"
            break
        _log.warning(
            "gpv_pose: the %s native kernels were not built at install (pip install / colcon "
            "build / make setup compile them); compiling them now (once, cached in %s)",
            level.name, _native_cache_dir())
        try:
            lib_path, how = _compile_at_first_use(level), "compiled at first use"
            break
        except (OSError, subprocess.SubprocessError) as err:
            errors.append(f"{level.name}: {err}")
    if lib_path is None:
        raise OSError("; ".join(errors))
    _native_info = {"level": level.name, "selected": chosen.name, "how": how,
                    "path": str(lib_path)}
    lib = ctypes.CDLL(str(lib_path))
    stale = _stale(lib)
    if stale and how == "built at install":
        # Built from another version of the source (e.g. an editable install after a pull).
        _log.warning(
            "gpv_pose: the %s native kernels built at install are %s; compiling them now "
            "(once, cached in %s); pip install / colcon build / make setup rebuilds them",
            level.name, stale, _native_cache_dir())
        lib_path, how = _compile_at_first_use(level), "compiled at first use"
        _native_info.update(how=how, path=str(lib_path))
        lib = ctypes.CDLL(str(lib_path))
    _declare(lib)
    flag = lib.gpv_int8_vnni_flag().decode()
    try:
        wanted = int8_vnni_wanted(flag, cpu_flags(), os.environ)
    except ValueError as err:
        _log.warning("gpv_pose: %s; int8 uses the AVX2 multiply-add instructions", err)
        wanted = False
    on = bool(lib.gpv_set_int8_vnni(int(wanted)))
    _native_info["int8_dot"] = f"vnni ({flag})" if on else "multiply-add"
    return lib


#: ``GPV_POSE_VNNI=0|1``: the int8 products' dot-product instruction off / on (default: on where
#: the CPU has it and no lower ``GPV_POSE_ISA`` level is forced).
VNNI_ENV = "GPV_POSE_VNNI"


def int8_vnni_wanted(flag: str, cpu: frozenset[str], env: Mapping[str, str]) -> bool:
    """Whether the int8 tiles take the dot-product instruction (``vpdpbusd``).

    Args:
        flag: the CPU flag the loaded library's variant needs (``"avx_vnni"`` for the AVX2
            build, ``"avx512_vnni"`` for the AVX-512 ones; ``""``: the build has none).
        cpu: the CPU's flags (``isa.cpu_flags()``).
        env: the environment: ``GPV_POSE_VNNI=1`` asks for it, ``0`` refuses it; unset, it is
            taken where the CPU has it, unless ``GPV_POSE_ISA`` forces a level (a forced
            ``avx2`` then measures plain AVX2, as on a CPU without VNNI, e.g. AMD Zen 3).

    Raises:
        ValueError: ``GPV_POSE_VNNI=1`` where the build or the CPU lacks the instruction, or
            another value than 0 / 1.
    """
    asked = env.get(VNNI_ENV, "").strip()
    if asked not in ("", "0", "1"):
        raise ValueError(f"{VNNI_ENV}={asked!r}: use 0 or 1")
    if asked == "0":
        return False
    available = bool(flag) and flag in cpu
    if asked == "1":
        if not available:
            raise ValueError(f"{VNNI_ENV}=1 but " + (
                f"this CPU lacks {flag}" if flag else "this level's library has no VNNI variant"))
        return True
    return available and not env.get(isa.ISA_ENV, "").strip()


def set_int8_vnni(on: bool) -> bool:
    """Turn the int8 tiles' dot-product instruction on or off in this process (for tests and
    measurements); returns whether it is on. Turning it on where the CPU or the build lacks it
    leaves it off."""
    lib = native_kernels()
    if lib is None:
        return False
    flag = lib.gpv_int8_vnni_flag().decode()
    state = bool(lib.gpv_set_int8_vnni(int(bool(on) and bool(flag) and flag in cpu_flags())))
    _native_info["int8_dot"] = f"vnni ({flag})" if state else "multiply-add"
    return state


def native_kernels_info() -> dict[str, str]:
    """Which library runs: ``level`` (loaded), ``selected`` (asked for), ``how`` ("built at
    install" | "compiled at first use"), ``path``, ``int8_dot`` (``"vnni (avx_vnni)"`` or
    ``"multiply-add"``: how the int8 products sum); empty before the first use or without
    one."""
    return dict(_native_info)


def native_kernels_status() -> str:
    """``"ready"``, ``"untried"``, ``"disabled ..."`` or why the native kernels are unavailable."""
    if os.environ.get("GPV_POSE_NATIVE_KERNELS", "1") == "0":
        return "disabled by GPV_POSE_NATIVE_KERNELS=0"
    return _native_state


def native_kernels(enable: bool = True) -> ctypes.CDLL | None:
    """The loaded native kernel library, building it on first use; None when unavailable.

    Disabled by ``enable=False`` or the environment variable ``GPV_POSE_NATIVE_KERNELS=0``.
    """
    global _native_lib, _native_state
    if not enable or os.environ.get("GPV_POSE_NATIVE_KERNELS", "1") == "0":
        return None
    if _native_state == "ready":
        return _native_lib
    if _native_state != "untried":
        return None
    with _native_lock:
        if _native_state == "untried":
            try:
                _native_lib = _build_native()
                _native_state = "ready"
            except (OSError, AttributeError, subprocess.SubprocessError) as err:
                _native_state = f"unavailable: {err}"
                _native_lib = None
    return _native_lib


_amx_state: bool | None = None


def amx_available() -> bool:
    """Whether ``amx_mm`` can run: the CPU reports AMX tiles with bf16, the native library was
    built for them, and Linux granted this process the tile state (asked once)."""
    global _amx_state
    if _amx_state is None:
        lib = native_kernels()
        flags = cpu_flags()
        with _native_lock:
            if _amx_state is None:
                _amx_state = bool(
                    lib is not None
                    and {"amx_tile", "amx_bf16"} <= flags
                    and lib.gpv_amx_compiled()
                    and lib.gpv_amx_request()
                )
    return _amx_state and native_kernels() is not None


#: Tile blocking of ``amx_mm``: rows, columns and the reduction dimension come in 32s.
_AMX_BLOCK = 32


def amx_pack(weights: Tensor) -> Tensor | None:
    """``weights (K, N)`` (fp32, CPU) rounded to bf16 in the tile layout of ``amx_mm``; None
    when AMX is unavailable or K or N is not a multiple of 32."""
    k, n = weights.shape
    if (
        not amx_available()
        or weights.device.type != "cpu"
        or k % _AMX_BLOCK
        or n % _AMX_BLOCK
    ):
        return None
    # packed[nb, kb, r, c, h] = W[32 kb + 2 r + h, 16 nb + c]
    tiles = weights.detach().to(torch.bfloat16).reshape(k // 32, 16, 2, n // 16, 16)
    return tiles.permute(3, 0, 1, 4, 2).contiguous().view(k, n)


def _tile_rows(x: Tensor) -> Tensor:
    """``x (M, K)`` as contiguous bf16 rows padded with zero rows to a multiple of 32 (whole
    tiles); ``x`` itself when it already is such."""
    m, k = x.shape
    padded = -(-m // _AMX_BLOCK) * _AMX_BLOCK
    if padded == m and x.dtype == torch.bfloat16 and x.is_contiguous():
        return x
    a = torch.empty(padded, k, dtype=torch.bfloat16)
    a[:m].copy_(x)
    a[m:].zero_()
    return a


def amx_mm(x: Tensor, packed: Tensor) -> Tensor:
    """``x (M, K) @ W`` for ``packed = amx_pack(W)``: x rounded to bf16, the products summed in
    fp32 and returned in fp32, ``(M, N)`` (not rounded to bf16, unlike torch's bf16 matmul).

    Raises ValueError for mismatched shapes; call only where ``amx_pack`` returned a tensor.
    """
    lib = native_kernels()
    k, n = packed.shape
    if x.dim() != 2 or x.shape[1] != k:
        raise ValueError(f"amx_mm: x must be (M, {k}), got {tuple(x.shape)}")
    if lib is None or not amx_available():
        raise RuntimeError("amx_mm: AMX is unavailable here (check amx_pack's answer first)")
    m = x.shape[0]
    a = _tile_rows(x)
    padded = a.shape[0]
    out = torch.empty(padded, n, dtype=torch.float32)
    lib.gpv_amx_gemm(
        a.data_ptr(), k, packed.data_ptr(), out.data_ptr(), n, padded, n, k,
        torch.get_num_threads(),
    )
    return out[:m]


def amx_heads(
    x: Tensor,
    w1: Tensor,
    a1: Tensor,
    index1: Tensor,
    a2: Tensor,
    index2: Tensor,
    w2: Tensor,
    heads: int,
    count: int,
) -> Tensor:
    """Two dense layers of ``heads`` point-wise heads and their max over each cloud's points,
    on AMX tiles with nothing of the size of ``x`` written out: for each row ``r`` of ``x``,
    ``hidden = bf16(ReLU(x[r] @ W1 + a1[index1[r]] + a2[index2[r]]))`` (``(H * heads,)``),
    ``second_j = hidden[j H : (j + 1) H] @ W2_j``, and per cloud of ``count`` consecutive rows
    the maximum of each ``second_j`` column.

    Args:
        x: ``(M, K1)`` bf16 rows, ``M`` a multiple of ``count`` (not necessarily of 32).
        w1: ``amx_pack(W1)`` of ``W1 (K1, N1)``.
        a1: ``(R1, N1)`` bf16; a2: ``(R2, N1)`` fp32; index1, index2: ``(M,)`` long rows.
        w2: the heads' ``amx_pack(W2_j)`` of ``(N1 / heads, C)`` each, concatenated on dim 0.
        heads: how many heads share the hidden layer.
        count: rows per cloud.

    Returns ``(heads, M / count, C)`` fp32. Products are summed in fp32 and the first layer's
    terms in fp32; the hidden layer is rounded to bf16 once, the second layer not at all.
    Raises ValueError for mismatched operands; call only where ``amx_pack`` gave ``w1``.
    """
    lib = native_kernels()
    k1, n1 = w1.shape
    h = n1 // heads if heads > 0 else 0
    m = x.shape[0] if x.dim() == 2 else -1
    if (
        x.dim() != 2 or x.shape[1] != k1 or x.dtype != torch.bfloat16
        or heads <= 0 or n1 % heads or h % _AMX_BLOCK
        or w2.dim() != 2 or w2.shape[0] != heads * h or w2.shape[1] % _AMX_BLOCK
        or a1.dim() != 2 or a1.shape[1] != n1 or a1.dtype != torch.bfloat16
        or a2.dim() != 2 or a2.shape[1] != n1 or a2.dtype != torch.float32
        or index1.shape != (m,) or index2.shape != (m,)
        or count <= 0 or m % count
    ):
        raise ValueError(
            f"amx_heads: mismatched operands x {tuple(x.shape)} {x.dtype}, w1 {tuple(w1.shape)},"
            f" a1 {tuple(a1.shape)} {a1.dtype}, a2 {tuple(a2.shape)} {a2.dtype},"
            f" w2 {tuple(w2.shape)}, heads {heads}, count {count}"
        )
    if lib is None or not amx_available():
        raise RuntimeError("amx_heads: AMX is unavailable here (check amx_pack's answer first)")
    for index, table in ((index1, a1), (index2, a2)):
        if m and (int(index.min()) < 0 or int(index.max()) >= table.shape[0]):
            raise ValueError(f"amx_heads: row index outside 0..{table.shape[0] - 1}")
    c = w2.shape[1]
    x = _tile_rows(x)
    padded = x.shape[0]
    # Padding rows read row 0 of a1 and a2; the kernel leaves them out of the maxima.
    i1 = torch.cat([index1.to(torch.int64), index1.new_zeros(padded - m, dtype=torch.int64)])
    i2 = torch.cat([index2.to(torch.int64), index2.new_zeros(padded - m, dtype=torch.int64)])
    a1c, a2c = a1.contiguous(), a2.contiguous()
    threads = torch.get_num_threads()
    pooled = torch.full((threads, heads, m // count, c), float("-inf"))
    ok = lib.gpv_amx_heads(
        x.data_ptr(), padded, k1, w1.data_ptr(), n1, a1c.data_ptr(), i1.data_ptr(),
        a2c.data_ptr(), i2.data_ptr(), w2.contiguous().data_ptr(), heads, c,
        pooled.data_ptr(), count, m, threads,
    )
    if not ok:
        raise MemoryError("amx_heads: could not allocate the per-thread hidden-row buffers")
    return pooled.amax(dim=0)


#: 7-bit activations: u8 values 0..127, and 7-bit symmetric weights: s8 values -63..63, so
#: AVX2's pairwise u8 x s8 sums (vpmaddubsw, at most 2 x 127 x 63 = 16002) can be added two at
#: a time in int16 lanes without saturating (32004 < 2^15): the native tile's three multiply
#: instructions per 64 products instead of four (1.2x the heads kernel on AVX2; every NOCS mean
#: within 0.8 of fp32, docs/performance.md).
_I8_ACT_MAX = 127.0
_I8_WEIGHT_MAX = 63.0


class I8Weights(NamedTuple):
    """A weight matrix ``W (K, N)`` as 7-bit integers (-63..63, in int8) with one scale per
    output column (the native tile relies on that range, see ``_I8_WEIGHT_MAX``):
    ``W ~= q * scale``; ``packed`` is ``q`` in the layout of the native kernel (for each block
    of 8 columns, for each quad of 4 rows, 8 x 4 bytes)."""

    q: Tensor  # (K, N) int8
    packed: Tensor  # (N / 8, K / 4, 8, 4) int8
    scale: Tensor  # (N,) fp32


class I8Heads(NamedTuple):
    """The heads' second layers for ``i8_heads``: each head's ``I8Weights``, plus their packed
    bytes one after another and their scales stacked ``(heads, C)`` (built once, not per call)."""

    heads: tuple[I8Weights, ...]
    packed: Tensor
    scale: Tensor


def i8_stack_heads(heads: tuple[I8Weights, ...]) -> I8Heads:
    """Bundle the heads' quantised second layers for ``i8_heads``."""
    packed = torch.cat([h.packed.reshape(-1) for h in heads]).contiguous()
    return I8Heads(tuple(heads), packed, torch.stack([h.scale for h in heads]).contiguous())


def i8_quantize_weights(weights: Tensor) -> I8Weights:
    """``weights (K, N)`` fp32 (K a multiple of 4, N of 16) as per-column symmetric 7-bit
    integers: ``q = round(w / scale)`` in -63..63 with ``scale = max |w| / 63`` per column."""
    k, n = weights.shape
    if k % 4 or n % 16:
        raise ValueError(f"i8_quantize_weights: need K % 4 == 0 and N % 16 == 0, got {(k, n)}")
    w = weights.detach().float()
    scale = w.abs().amax(dim=0) / _I8_WEIGHT_MAX
    scale = torch.where(scale > 0, scale, torch.ones_like(scale))
    q = torch.round(w / scale).clamp_(-_I8_WEIGHT_MAX, _I8_WEIGHT_MAX).to(torch.int8)
    packed = q.view(k // 4, 4, n // 8, 8).permute(2, 0, 3, 1).contiguous()
    return I8Weights(q.contiguous(), packed, scale.contiguous())


def i8_quantize_rows(x: Tensor) -> tuple[Tensor, Tensor]:
    """Non-negative rows ``x (M, K)`` fp32 as 7-bit unsigned integers with one scale per row
    (its maximum / 127; 1 for an all-zero row): ``(q (M, K) uint8, scale (M,) fp32)``; on the
    native kernel where it is built, equal bit for bit to the torch reference
    (``_i8_quantize_rows_reference``: true division, rounding half to even)."""
    if x.dim() != 2 or x.dtype != torch.float32:
        raise ValueError(f"i8_quantize_rows: need (M, K) fp32, got {tuple(x.shape)} {x.dtype}")
    lib = native_kernels() if x.device.type == "cpu" else None
    if lib is None or x.numel() == 0:
        return _i8_quantize_rows_reference(x)
    x = x.contiguous()
    q = torch.empty(x.shape, dtype=torch.uint8)
    scale = torch.empty(x.shape[0])
    lib.gpv_i8_quantize_rows(x.data_ptr(), x.shape[0], x.shape[1], q.data_ptr(),
                             scale.data_ptr(), torch.get_num_threads())
    return q, scale


def _i8_quantize_rows_reference(x: Tensor) -> tuple[Tensor, Tensor]:
    """Torch version of ``i8_quantize_rows`` (any device)."""
    scale = x.amax(dim=1) / _I8_ACT_MAX
    scale = torch.where(scale > 0, scale, torch.ones_like(scale))
    q = torch.round(x / scale[:, None]).clamp_(0, _I8_ACT_MAX).to(torch.uint8)
    return q, scale


def i8_quantize_affine_rows(x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Rows ``x (M, K)`` fp32 of either sign as 7-bit unsigned integers over each row's range:
    ``x ~= q * scale + low`` with ``low`` the row's minimum and ``scale`` its range / 127 (1 for
    a constant row): ``(q (M, K) uint8 in 0..127, scale (M,), low (M,) fp32)``."""
    if x.dim() != 2 or x.dtype != torch.float32:
        raise ValueError(
            f"i8_quantize_affine_rows: need (M, K) fp32, got {tuple(x.shape)} {x.dtype}")
    low = x.amin(dim=1)
    scale = (x.amax(dim=1) - low) / _I8_ACT_MAX
    scale = torch.where(scale > 0, scale, torch.ones_like(scale))
    q = torch.round((x - low[:, None]) / scale[:, None]).clamp_(0, _I8_ACT_MAX)
    return q.to(torch.uint8), scale, low


def i8_column_sums(w: I8Weights) -> Tensor:
    """``(N,)`` fp32: the column sums of the dequantised weights, ``sum_k q[k, n] * scale[n]``
    (exact integer sums, one rounding): the term a row's ``low`` multiplies in
    ``i8_matmul_affine``; computed once per weight matrix."""
    return (w.q.to(torch.int64).sum(dim=0).double() * w.scale.double()).float()


def i8_matmul_affine(
    xq: Tensor, sx: Tensor, low: Tensor, w: I8Weights, column_sums: Tensor
) -> Tensor:
    """``x @ W`` ``(M, N)`` fp32 for ``i8_quantize_affine_rows`` rows: ``i8_matmul`` of the
    integers (exact int32 sums) plus ``low[:, None] * column_sums`` (``i8_column_sums``)."""
    if column_sums.shape != (w.q.shape[1],) or low.shape != sx.shape:
        raise ValueError(f"i8_matmul_affine: column sums {tuple(column_sums.shape)}, low "
                         f"{tuple(low.shape)} for weights {tuple(w.q.shape)}, scales "
                         f"{tuple(sx.shape)}")
    return i8_matmul(xq, sx, w).addr_(low.float(), column_sums)


def _i8_heads_reference(
    xq: Tensor, sx: Tensor, w1: I8Weights, p: Tensor, pw: Tensor, a1: Tensor, index1: Tensor,
    a2: Tensor, index2: Tensor, w2: I8Heads, count: int,
) -> Tensor:
    """Torch reference of ``i8_heads`` (same arithmetic: the integer products are exact in
    fp32, every sum below 2^24)."""
    acc1 = xq.float() @ w1.q.float()
    z = acc1 * sx[:, None] * w1.scale
    z = z + p @ pw
    z = z + a1.index_select(0, index1) + a2.index_select(0, index2)
    hidden = z.clamp_(min=0)
    batch = xq.shape[0] // count
    width = hidden.shape[1] // len(w2.heads)
    out = []
    for j, head in enumerate(w2.heads):
        h = hidden[:, j * width : (j + 1) * width]
        hq, sh = i8_quantize_rows(h.contiguous())
        second = (hq.float() @ head.q.float()) * sh[:, None] * head.scale
        out.append(second.view(batch, count, -1).amax(dim=1))
    return torch.stack(out)


def i8_heads(
    xq: Tensor, sx: Tensor, w1: I8Weights, p: Tensor, pw: Tensor, a1: Tensor, index1: Tensor,
    a2: Tensor, index2: Tensor, w2: I8Heads, count: int,
) -> Tensor:
    """The heads' two per-point layers in int8 and their max over each cloud's points.

    For each row ``r``: ``hidden = ReLU(xq[r] @ W1 * sx[r] * w1.scale + p[r] @ pw +
    a1[index1[r]] + a2[index2[r]])`` (``(heads * H,)``), quantised per row and head to 7 bits
    (``i8_quantize_rows``), ``second_j = hq_j @ W2_j`` rescaled, and per cloud of ``count``
    consecutive rows the maximum of each ``second_j`` column. Integer products are exact
    (int32 sums); the rescaling and the other terms are fp32.

    Args:
        xq, sx: ``i8_quantize_rows`` of the per-point inputs ``(M, K1)``.
        w1: ``i8_quantize_weights`` of ``W1 (K1, N1)``; pw: ``(3, N1)`` fp32, p: ``(M, 3)``.
        a1: ``(R1, N1)``, a2: ``(R2, N1)`` fp32; index1, index2: ``(M,)`` long rows.
        w2: ``i8_stack_heads`` of each head's ``i8_quantize_weights`` of ``(N1 / heads, C)``.
        count: rows per cloud (``M`` a multiple of it).

    Returns ``(heads, M / count, C)`` fp32, on the native kernel where it is built (else the
    torch reference, same arithmetic).
    """
    m, k1 = xq.shape
    n1 = w1.q.shape[1]
    heads = len(w2.heads)
    c = w2.heads[0].q.shape[1] if heads else 0
    if (
        xq.dtype != torch.uint8 or sx.shape != (m,) or w1.q.shape[0] != k1 or k1 % 4
        or heads == 0 or n1 % heads or any(h.q.shape != (n1 // heads, c) for h in w2.heads)
        or c % 16 or (n1 // heads) % 4 or p.shape != (m, 3) or pw.shape != (3, n1)
        or a1.dim() != 2 or a1.shape[1] != n1 or a2.dim() != 2 or a2.shape[1] != n1
        or index1.shape != (m,) or index2.shape != (m,) or count <= 0 or m % count
    ):
        raise ValueError(
            f"i8_heads: mismatched operands xq {tuple(xq.shape)} {xq.dtype}, w1 "
            f"{tuple(w1.q.shape)}, heads {heads} x {c}, p {tuple(p.shape)}, a1 "
            f"{tuple(a1.shape)}, a2 {tuple(a2.shape)}, count {count}")
    for index, table in ((index1, a1), (index2, a2)):
        if m and (int(index.min()) < 0 or int(index.max()) >= table.shape[0]):
            raise ValueError(f"i8_heads: row index outside 0..{table.shape[0] - 1}")
    lib = native_kernels() if xq.device.type == "cpu" else None
    if lib is None:
        return _i8_heads_reference(xq, sx, w1, p, pw, a1, index1, a2, index2, w2, count)
    rows = -(-m // 4) * 4  # the kernel takes rows in fours; padding rows are left out of maxima
    if rows != m:
        xq = torch.cat([xq, xq.new_zeros(rows - m, k1)])
        sx = torch.cat([sx, sx.new_ones(rows - m)])
        p = torch.cat([p, p.new_zeros(rows - m, 3)])
        index1 = torch.cat([index1, index1.new_zeros(rows - m)])
        index2 = torch.cat([index2, index2.new_zeros(rows - m)])
    xq, sx, p = xq.contiguous(), sx.float().contiguous(), p.float().contiguous()
    i1 = index1.to(torch.int64).contiguous()
    i2 = index2.to(torch.int64).contiguous()
    a1c, a2c, pwc = a1.float().contiguous(), a2.float().contiguous(), pw.float().contiguous()
    threads = torch.get_num_threads()
    pooled = torch.full((threads, heads, m // count, c), float("-inf"))
    ok = lib.gpv_i8_heads(
        xq.data_ptr(), sx.data_ptr(), rows, k1, w1.packed.data_ptr(), w1.scale.data_ptr(), n1,
        p.data_ptr(), pwc.data_ptr(), a1c.data_ptr(), i1.data_ptr(), a2c.data_ptr(),
        i2.data_ptr(), w2.packed.data_ptr(), w2.scale.data_ptr(), heads, c, pooled.data_ptr(),
        count, m, threads,
    )
    if not ok:
        raise MemoryError("i8_heads: could not allocate the per-thread hidden-row buffers")
    return pooled.amax(dim=0)


def i8_matmul(xq: Tensor, sx: Tensor, w: I8Weights) -> Tensor:
    """``(xq @ w.q) * sx[:, None] * w.scale``, ``(M, N)`` fp32: the product of
    ``i8_quantize_rows`` rows ``(M, K)`` and ``i8_quantize_weights`` weights, with exact integer
    sums; on the native kernel where it is built (else torch, the same arithmetic: the integer
    products are exact in fp32 below 2^24)."""
    m, k = xq.shape
    n = w.q.shape[1]
    if xq.dtype != torch.uint8 or sx.shape != (m,) or w.q.shape[0] != k or k % 4 or n % 16:
        raise ValueError(f"i8_matmul: mismatched operands xq {tuple(xq.shape)} {xq.dtype}, "
                         f"sx {tuple(sx.shape)}, w {tuple(w.q.shape)}")
    lib = native_kernels() if xq.device.type == "cpu" else None
    if lib is None:
        return (xq.float() @ w.q.float()) * sx[:, None] * w.scale
    rows = -(-m // 4) * 4
    if rows != m:
        xq = torch.cat([xq, xq.new_zeros(rows - m, k)])
        sx = torch.cat([sx, sx.new_ones(rows - m)])
    xq, sx = xq.contiguous(), sx.float().contiguous()
    out = torch.empty(rows, n)
    lib.gpv_i8_gemm(xq.data_ptr(), sx.data_ptr(), rows, k, w.packed.data_ptr(),
                    w.scale.data_ptr(), n, out.data_ptr(), torch.get_num_threads())
    return out[:m]


def _native_ok(*tensors: Tensor) -> bool:
    return all(t.device.type == "cpu" and t.dtype == torch.float32 for t in tensors)


def gather_add_relu(
    a0: Tensor, a1: Tensor, index1: Tensor, a2: Tensor, index2: Tensor, out: Tensor
) -> Tensor:
    """``out = ReLU(a0 + a1[index1] + a2[index2])`` row-wise, written into ``out``.

    Args:
        a0: ``(R, W)``; a1 ``(R1, W)``; a2 ``(R2, W)``. fp32 throughout, or bf16 a0, a1 and
            out with a2 in bf16 or fp32 (the native kernels; the bf16 case sums in fp32, a2
            at full precision, and rounds once).
        index1, index2: ``(R,)`` long row indices into a1 and a2.
        out: ``(R, W)`` of a0's dtype.
    """
    dtype = a0.dtype
    same = a1.dtype == dtype and out.dtype == dtype
    if dtype == torch.bfloat16 and a2.dtype in (torch.bfloat16, torch.float32):
        a2_native: Tensor | None = a2.float()
    elif dtype == torch.float32 and a2.dtype == dtype:
        a2_native = a2
    else:
        a2_native = None
    lib = (
        native_kernels()
        if same and a2_native is not None and a0.device.type == "cpu"
        else None
    )
    if lib is None or a2_native is None:
        if dtype == torch.bfloat16:
            total = a0.float() + a1.index_select(0, index1).float()
            total += a2.index_select(0, index2).float()
            return out.copy_(total.clamp_(min=0))
        torch.add(a0, a1.index_select(0, index1), out=out)
        out.add_(a2.index_select(0, index2))
        return out.clamp_(min=0)
    a0, a1, a2c = a0.contiguous(), a1.contiguous(), a2_native.contiguous()
    i1, i2 = index1.to(torch.int64).contiguous(), index2.to(torch.int64).contiguous()
    if not out.is_contiguous():
        raise ValueError("gather_add_relu: out must be contiguous")
    fn = lib.gpv_gather_add_relu_f32 if dtype == torch.float32 else lib.gpv_gather_add_relu_bf16
    fn(
        a0.data_ptr(),
        a1.data_ptr(),
        i1.data_ptr(),
        a2c.data_ptr(),
        i2.data_ptr(),
        out.data_ptr(),
        a0.shape[0],
        a0.shape[1],
        torch.get_num_threads(),
    )
    return out


def centre_affine_relu(
    act: Tensor,
    centre: Tensor,
    bias: Tensor,
    scale: Tensor | None = None,
    shift: Tensor | None = None,
) -> Tensor:
    """In place on ``act (R, C)``: ``act += centre + bias``, then, with ``scale`` and ``shift``
    (``(C,)``, eval BatchNorm as ``x * scale + shift``), ``act = ReLU(act * scale + shift)``.

    ``centre (R, C)`` may be a column slice (rows contiguous). One native pass on fp32 CPU
    tensors (same sums; the affine step may be one fused multiply-add), torch ops otherwise.
    """
    if (scale is None) != (shift is None):
        raise ValueError("centre_affine_relu: give both scale and shift, or neither")
    tensors = [act, centre, bias] + ([scale, shift] if scale is not None else [])
    lib = native_kernels() if _native_ok(*tensors) else None  # type: ignore[arg-type]
    if lib is None or not act.is_contiguous() or centre.stride(1) != 1:
        act.add_(torch.add(centre, bias))
        if scale is not None and shift is not None:
            torch.addcmul(shift, act, scale, out=act).clamp_(min=0)
        return act
    b = bias.contiguous()
    sc = None if scale is None else scale.contiguous()
    sh = None if shift is None else shift.contiguous()
    lib.gpv_centre_affine_relu(
        act.data_ptr(), centre.data_ptr(), centre.stride(0), b.data_ptr(),
        None if sc is None else sc.data_ptr(), None if sh is None else sh.data_ptr(),
        act.shape[0], act.shape[1], torch.get_num_threads(),
    )
    return act


def smallest_k(dist: Tensor, k: int, rows: Tensor | None = None) -> Tensor:
    """Column indices ``(B, R, k)`` of the ``k`` smallest entries of rows of ``dist``, nearest
    first, equal values in column order: ``reference.smallest_k(dist[:, rows], k)``.

    Args:
        dist: ``(B, V, W)`` distances (any unit).
        k: how many; ``k <= W``.
        rows: ``(R,)`` long row subset shared by the batch (None: all ``V`` rows).

    On contiguous fp32 CPU tensors a native partial selection runs (one pass per row, entries
    visited in column order and taken only when strictly below the current k-th, which is
    the reference's order of equal values); rows it cannot fill with numbers (NaN, inf) and
    other tensors go to the reference.
    """
    batch, count, width = dist.shape
    lib = native_kernels() if _native_ok(dist) and dist.is_contiguous() else None
    if lib is None or k > width:
        sub = dist if rows is None else dist[:, rows, :]
        return reference_smallest_k(sub, k)
    base = torch.arange(batch, device=dist.device).view(batch, 1) * count
    local = torch.arange(count, device=dist.device) if rows is None else rows.to(torch.int64)
    sel = (base + local.view(1, -1)).reshape(-1).contiguous()
    out = torch.empty(sel.shape[0], k, dtype=torch.int64)
    lib.gpv_smallest_k(
        dist.data_ptr(),
        width,
        sel.data_ptr(),
        sel.shape[0],
        width,
        k,
        out.data_ptr(),
        torch.get_num_threads(),
    )
    unfilled = out[:, -1] < 0
    if bool(unfilled.any()):
        again = unfilled.nonzero()[:, 0]
        table = dist.view(batch * count, width).index_select(0, sel.index_select(0, again))
        out[again] = reference_smallest_k(table, k)
    return out.view(batch, -1, k)


def _knn_operands(
    target: Tensor, source: Tensor, rows: Tensor | None
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Contiguous operands of the native kNN: target, its squared norms, selected flat rows,
    source as per-cloud coordinate rows ``(B, 3, V2)`` and its squared norms."""
    batch, count, _ = target.shape
    t = target.contiguous()
    base = torch.arange(batch, device=t.device).view(batch, 1) * count
    local = torch.arange(count, device=t.device) if rows is None else rows.to(torch.int64)
    sel = (base + local.view(1, -1)).reshape(-1).contiguous()
    return (
        t,
        torch.sum(t**2, dim=2).contiguous(),
        sel,
        source.transpose(1, 2).contiguous(),
        torch.sum(source**2, dim=2).contiguous(),
    )


def _torch_sq_dist(target: Tensor, source: Tensor, same: bool) -> Tensor:
    return self_sq_dist(source) if same else cross_sq_dist(target, source)


# Per (batch, target count, source count, self mode, threads): do the native distance rows
# equal torch's tables bit for bit there? torch's batched product picks its kernel (and with
# it the rounding order of the three products) by the matrices' shape, MKL's kernels differ
# per instruction set (AVX2's rounds the tail columns of some widths differently), and with
# AVX2 a single matrix on two threads is split differently from a batch (one matrix per
# thread). The arithmetic does not depend on the values, so one check per key is enough.
_knn_exact: dict[tuple[int, int, int, bool, int], bool] = {}


def _native_knn_exact(
    lib: ctypes.CDLL, batch: int, n_target: int, n_source: int, same: bool
) -> bool:
    """Check once per shape and thread count, bit for bit, that the native distance rows
    equal the torch tables (random clouds of mixed magnitudes); otherwise ``knn`` keeps the
    torch tables."""
    key = (int(batch), int(n_target), int(n_source), bool(same), torch.get_num_threads())
    if key not in _knn_exact:
        gen = torch.Generator().manual_seed(1234 + n_target + 7 * n_source)
        scale = torch.tensor([0.05, 0.3, 2.0])
        source = torch.randn(batch, n_source, 3, generator=gen) * scale
        target = source if same else torch.randn(batch, n_target, 3, generator=gen) * scale
        t, t_sq, sel, soa, s_sq = _knn_operands(target, source, None)
        got = torch.empty(sel.shape[0], n_source)
        lib.gpv_dist_rows(t.data_ptr(), t_sq.data_ptr(), sel.data_ptr(), sel.shape[0],
                          n_target, soa.data_ptr(), s_sq.data_ptr(), n_source, int(same),
                          got.data_ptr())
        want = _torch_sq_dist(target, source, same).reshape(-1, n_source)
        _knn_exact[key] = torch.equal(got, want)
    return _knn_exact[key]


def knn(
    target: Tensor, source: Tensor, k: int, rows: Tensor | None = None, *, same: bool
) -> Tensor:
    """Indices ``(B, R, k)`` of the ``k`` nearest ``source`` vertices of each ``target``
    vertex (nearest first): ``smallest_k`` of the reference's distance table, the vertex
    itself included when ``same``.

    Args:
        target: ``(B, V1, 3)``; with ``same=True`` it must be ``source`` itself.
        source: ``(B, V2, 3)``.
        k: how many; ``k <= V2``.
        rows: ``(R,)`` long subset of target vertices shared by the batch (None: all).
        same: distances as ``self_sq_dist`` (True) or ``cross_sq_dist`` (False).

    On fp32 CPU tensors a native kernel computes each distance row in the reference's
    arithmetic (checked once per shape and thread count, bit for bit, against the torch
    tables) and selects from it as ``smallest_k`` does, without a ``(B, V1, V2)`` table.
    Anything else builds the torch table.
    """
    batch, _, _ = target.shape
    width = source.shape[1]
    lib = native_kernels() if _native_ok(target, source) and k <= width else None
    if lib is None or not _native_knn_exact(lib, batch, target.shape[1], width, same):
        return smallest_k(_torch_sq_dist(target, source, same), k, rows)
    t, t_sq, sel, soa, s_sq = _knn_operands(target, source, rows)
    out = torch.empty(sel.shape[0], k, dtype=torch.int64)
    lib.gpv_knn(t.data_ptr(), t_sq.data_ptr(), sel.data_ptr(), sel.shape[0], target.shape[1],
                soa.data_ptr(), s_sq.data_ptr(), width, k, int(same), out.data_ptr(),
                torch.get_num_threads())
    unfilled = out[:, -1] < 0
    if bool(unfilled.any()):
        # Rows with fewer than k numbers (NaN, inf): the reference selects from their distance
        # rows (equal to the reference table's, as checked above).
        again = unfilled.nonzero()[:, 0]
        rows_again = sel.index_select(0, again).contiguous()
        table = torch.empty(rows_again.shape[0], width)
        lib.gpv_dist_rows(t.data_ptr(), t_sq.data_ptr(), rows_again.data_ptr(),
                          rows_again.shape[0], target.shape[1], soa.data_ptr(), s_sq.data_ptr(),
                          width, int(same), table.data_ptr())
        out[again] = reference_smallest_k(table, k)
    return out.view(batch, -1, k)


def max_candidate_pairs(values: Tensor, batch: int, rel: float) -> tuple[Tensor, Tensor]:
    """The (row, column) pairs of ``values (B * N, C)`` (B clouds of N rows) within
    ``rel * |max|`` of their cloud and column's maximum (``v >= m - |m| * rel`` in fp32), in
    row-major order: two ``(P,)`` long tensors. Native for contiguous bf16 CPU tensors."""
    rows, width = values.shape
    lib = (
        native_kernels()
        if values.dtype == torch.bfloat16 and values.device.type == "cpu"
        and values.is_contiguous()
        else None
    )
    if lib is not None:
        capacity = max(4096, rows * width // 16)
        for _ in range(2):
            pair_row = torch.empty(capacity, dtype=torch.int64)
            pair_col = torch.empty(capacity, dtype=torch.int64)
            total = lib.gpv_max_candidate_pairs(
                values.data_ptr(), batch, rows // batch, width, rel, pair_row.data_ptr(),
                pair_col.data_ptr(), capacity, torch.get_num_threads()
            )
            if 0 <= total <= capacity:
                return pair_row[:total], pair_col[:total]
            if total < 0:
                break
            capacity = total
    v = values.float().view(batch, rows // batch, width)
    best = v.amax(dim=1, keepdim=True)
    mask = (v >= best - best.abs() * rel).view(rows, width)
    pair_row, pair_col = mask.nonzero().unbind(1)
    return pair_row, pair_col


def pair_dots(a: Tensor, index_a: Tensor, b: Tensor, index_b: Tensor) -> Tensor:
    """``out[p] = a[index_a[p]] . b[index_b[p]]``: ``(P,)`` from fp32 ``a (Ra, W)``,
    ``b (Rb, W)`` (unit column stride). Native on CPU; torch otherwise."""
    lib = (
        native_kernels()
        if _native_ok(a, b) and a.stride(1) == 1 and b.stride(1) == 1
        else None
    )
    if lib is None:
        return (a.index_select(0, index_a) * b.index_select(0, index_b)).sum(dim=1)
    ia, ib = index_a.to(torch.int64).contiguous(), index_b.to(torch.int64).contiguous()
    out = torch.empty(ia.shape[0], dtype=torch.float32)
    lib.gpv_pair_dots(a.data_ptr(), a.stride(0), ia.data_ptr(), b.data_ptr(), b.stride(0),
                      ib.data_ptr(), ia.shape[0], a.shape[1], out.data_ptr(),
                      torch.get_num_threads())
    return out


def gather_add_relu_f32(
    a0: Tensor, a1: Tensor, index1: Tensor, a2: Tensor, index2: Tensor
) -> Tensor:
    """``ReLU(a0 + a1[index1] + a2[index2])`` in fp32 from bf16 ``a0``, ``a1``: ``(R, W)``.

    Args:
        a0: ``(R, W)``; a1 ``(R1, W)`` (bf16); a2 ``(R2, W)`` (bf16 or fp32); column slices
            (unit column stride) are fine. CPU tensors run a native kernel; the sum is taken
            in fp32 left to right and not rounded back.
        index1, index2: ``(R,)`` long row indices into a1 and a2.
    """
    a2f = a2.float() if a2.dtype == torch.bfloat16 else a2
    lib = (
        native_kernels()
        if a0.dtype == torch.bfloat16
        and a1.dtype == torch.bfloat16
        and a2f.dtype == torch.float32
        and all(t.device.type == "cpu" and t.stride(1) == 1 for t in (a0, a1, a2f))
        else None
    )
    if lib is None:
        out = a0.float() + a1.index_select(0, index1).float()
        out += a2.index_select(0, index2).float()
        return out.clamp_(min=0)
    rows, width = a0.shape
    i1, i2 = index1.to(torch.int64).contiguous(), index2.to(torch.int64).contiguous()
    out = torch.empty(rows, width, dtype=torch.float32)
    lib.gpv_gather_add_relu_bf16_f32(
        a0.data_ptr(),
        a0.stride(0),
        a1.data_ptr(),
        a1.stride(0),
        i1.data_ptr(),
        a2f.data_ptr(),
        a2f.stride(0),
        i2.data_ptr(),
        out.data_ptr(),
        rows,
        width,
        torch.get_num_threads(),
    )
    return out


def surface_rows(directions: Tensor, support_unit: Tensor, support_num: int) -> Tensor:
    """``surface_conv_rows``, on the native kernel when it applies (see above)."""
    lib = native_kernels() if _native_ok(directions, support_unit) else None
    if lib is None:
        return surface_conv_rows(directions, support_unit, support_num)
    return surface_conv_rows_native(
        directions.contiguous(), support_unit.contiguous(), support_num, lib
    )


def graph_rows(
    directions: Tensor,
    row_index: Tensor,
    support_features: Tensor,
    support_unit: Tensor,
    support_num: int,
    support_bias: Tensor | None = None,
) -> Tensor:
    """``graph_conv_rows``, on the native kernel when it applies (see above).

    ``support_features`` may be fp32 or bf16 (bf16 values are widened exactly and the
    products and maxima taken in fp32); directions, units and the result are fp32. With
    ``support_bias (S * C,)`` the support features are ``support_features + support_bias``
    (added as each row is read: the product ``X @ W`` need not be written with its bias).
    """
    if support_bias is not None and support_features.dtype != directions.dtype:
        support_features = support_features.to(directions.dtype) + support_bias
        support_bias = None
    low = support_features.dtype == torch.bfloat16 and support_features.device.type == "cpu"
    ok = _native_ok(directions, support_unit) and (low or _native_ok(support_features))
    ok = ok and (support_bias is None or _native_ok(support_bias))
    lib = native_kernels() if ok else None
    if lib is None:
        return graph_conv_rows(
            directions,
            row_index,
            support_features.to(directions.dtype).contiguous(),
            support_unit,
            support_num,
            support_bias,
        )
    if support_features.stride(1) != 1:
        support_features = support_features.contiguous()
    return graph_conv_rows_native(
        directions.contiguous(),
        row_index.to(torch.int64).contiguous(),
        support_features,
        support_unit.contiguous(),
        support_num,
        lib,
        None if support_bias is None else support_bias.contiguous(),
    )


def surface_conv_rows_native(
    directions: Tensor, support_unit: Tensor, support_num: int, lib: ctypes.CDLL
) -> Tensor:
    """``surface_conv_rows`` with the native kernel (fp32 contiguous CPU tensors)."""
    rows, k, _ = directions.shape
    width = support_unit.shape[1]
    out = directions.new_empty(rows, width // support_num)
    lib.gpv_surface_rows(
        directions.data_ptr(),
        support_unit.data_ptr(),
        out.data_ptr(),
        rows,
        k,
        width,
        support_num,
        torch.get_num_threads(),
    )
    return out


def graph_conv_rows_native(
    directions: Tensor,
    row_index: Tensor,
    support_features: Tensor,
    support_unit: Tensor,
    support_num: int,
    lib: ctypes.CDLL,
    support_bias: Tensor | None = None,
) -> Tensor:
    """``graph_conv_rows`` with the native kernel; ``support_features`` (fp32 or bf16) may be
    a column slice (rows contiguous, any row stride); ``support_bias`` (fp32 features only)
    is added to every support row."""
    rows, k, _ = directions.shape
    width = support_unit.shape[1]
    out = directions.new_empty(rows, width // support_num)
    head = (directions.data_ptr(), row_index.data_ptr(), support_features.data_ptr(),
            support_features.stride(0))
    tail = (support_unit.data_ptr(), out.data_ptr(), rows, k, width, support_num,
            torch.get_num_threads())
    if support_features.dtype == torch.bfloat16:
        if support_bias is None and lib.gpv_graph_rows_bf16(*head, *tail):
            return out
        features = support_features.float()
        if support_bias is not None:
            features += support_bias
        return graph_conv_rows_native(
            directions, row_index, features, support_unit, support_num, lib
        )
    if support_bias is None:
        support_bias = torch.zeros(width, dtype=torch.float32)
    lib.gpv_graph_rows(*head, support_bias.data_ptr(), *tail)
    return out


def neighbor_argmax(
    directions: Tensor,
    row_index: Tensor | None,
    support_features: Tensor | None,
    support_unit: Tensor,
    support_num: int = 1,
) -> tuple[Tensor, Tensor, Tensor, Tensor | None] | None:
    """The neighbour maximum per column with its winner, natively; None where the native
    kernels do not apply (then ``neighbor_max`` computes it with torch).

    Args:
        directions: ``(R, K, 3)`` unit neighbour directions, K <= 255.
        row_index: ``(R, K)`` long rows of ``support_features`` (None: surface convolution).
        support_features: ``(R', W)`` (rows contiguous, any row stride) or None.
        support_unit: ``(3, W)``.
        support_num: S > 1 (dividing W): return the maxima summed over the S supports of the
            support-major columns ``s * (W / S) + c``, ``(R, W / S)``.

    Returns:
        ``best (R, W)`` = max over k of ``ReLU(d_k . u) * f[row_k]`` (or ``ReLU(d_k . u)``;
        ``(R, W / S)`` summed over supports), ``arg (R, W)`` uint8, the first k reaching it, and
        the winner's ReLU value (``best`` itself without features and supports) and feature
        (None without features), fp32.
    """
    tensors = [directions, support_unit] + ([] if support_features is None else [support_features])
    lib = native_kernels() if _native_ok(*tensors) and directions.shape[1] <= 255 else None
    if lib is None:
        return None
    rows, k, _ = directions.shape
    width = support_unit.shape[1]
    if support_num < 1 or width % support_num:
        raise ValueError(f"neighbor_argmax: {support_num} supports do not divide {width} columns")
    directions = directions.detach().contiguous()
    support_unit = support_unit.detach().contiguous()
    best = torch.empty(rows, width // support_num, dtype=torch.float32)
    arg = torch.empty(rows, width, dtype=torch.uint8)
    theta_won, feat_won = best, None
    index_ptr = features_ptr = theta_ptr = feat_won_ptr = None
    if support_num > 1:
        theta_won = torch.empty(rows, width, dtype=torch.float32)
        theta_ptr = theta_won.data_ptr()
    ld = 0
    if support_features is not None:
        if row_index is None:
            raise ValueError("neighbor_argmax needs row_index with support_features")
        support_features = support_features.detach()
        if support_features.stride(1) != 1:
            support_features = support_features.contiguous()
        row_index = row_index.to(torch.int64).contiguous()
        if support_num == 1:
            theta_won = torch.empty(rows, width, dtype=torch.float32)
        feat_won = torch.empty(rows, width, dtype=torch.float32)
        index_ptr, features_ptr = row_index.data_ptr(), support_features.data_ptr()
        theta_ptr, feat_won_ptr = theta_won.data_ptr(), feat_won.data_ptr()
        ld = support_features.stride(0)
    lib.gpv_neighbor_argmax(
        directions.data_ptr(),
        index_ptr,
        features_ptr,
        ld,
        support_unit.data_ptr(),
        best.data_ptr(),
        arg.data_ptr(),
        theta_ptr,
        feat_won_ptr,
        rows,
        k,
        width,
        support_num,
        torch.get_num_threads(),
    )
    return best, arg, theta_won, feat_won


def neighbor_argmax_backward(
    grad: Tensor,
    directions: Tensor,
    row_index: Tensor | None,
    arg: Tensor,
    theta_won: Tensor,
    feat_won: Tensor | None,
    feature_rows: int | None,
) -> tuple[Tensor, Tensor | None]:
    """Gradients of ``neighbor_argmax``'s ``best`` for the support directions ``(3, W)`` and,
    with features, the ``(feature_rows, W)`` support features, from ``grad (R, W)`` (or
    ``(R, W / S)``: the gradient of the sum over S supports); the outputs of a native
    ``neighbor_argmax`` call (``arg`` uint8) and its inputs."""
    lib = native_kernels()
    if lib is None:  # only reachable if the forward ran natively
        raise RuntimeError("the native kernels are not loaded")
    rows, width = arg.shape
    c_num = grad.shape[1]
    if grad.shape[0] != rows or width % c_num:
        raise ValueError(
            f"neighbor_argmax_backward: grad {tuple(grad.shape)} for arg {tuple(arg.shape)}"
        )
    k = directions.shape[1]
    grad = grad.contiguous()
    grad_unit = torch.zeros(3, width, dtype=torch.float32)
    grad_features = None
    if feature_rows is not None:
        if row_index is None or feat_won is None:
            raise ValueError("feature gradients need row_index and feat_won")
        grad_features = torch.zeros(feature_rows, width, dtype=torch.float32)
    lib.gpv_neighbor_argmax_backward(
        grad.data_ptr(),
        directions.data_ptr(),
        None if row_index is None else row_index.data_ptr(),
        arg.data_ptr(),
        theta_won.data_ptr(),
        None if feat_won is None else feat_won.data_ptr(),
        grad_unit.data_ptr(),
        None if grad_features is None else grad_features.data_ptr(),
        rows,
        k,
        width,
        c_num,
        torch.get_num_threads(),
    )
    return grad_unit, grad_features
