"""Instruction-set levels: the dispatcher's choice for CPU flag sets, GPV_POSE_ISA, the limits
passed to torch, and every level's library against the torch reference."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from gpv_pose_core.model.ops import isa

REPO = Path(__file__).resolve().parents[3]

# /proc/cpuinfo flag sets of real CPUs (trimmed to what matters)
ZEN3 = {"sse4_2", "avx", "avx2", "fma", "f16c", "bmi2", "sha_ni"}  # AMD EPYC 7003
SKYLAKE_SP = ZEN3 | {"avx512f", "avx512bw", "avx512dq", "avx512vl", "avx512cd"}
SAPPHIRE_RAPIDS = SKYLAKE_SP | {"avx512_bf16", "amx_tile", "amx_bf16", "amx_int8", "avx512_fp16"}
HASWELL_NO_F16C = {"avx", "avx2", "fma"}


@pytest.mark.parametrize(
    ("flags", "machine", "want"),
    [
        (set(), "x86_64", "generic"),
        ({"sse4_2", "avx"}, "x86_64", "generic"),
        (HASWELL_NO_F16C, "x86_64", "generic"),
        (ZEN3, "x86_64", "avx2"),
        (SKYLAKE_SP, "x86_64", "avx512"),
        (SKYLAKE_SP | {"amx_tile", "amx_bf16"}, "x86_64", "avx512"),  # AMX without avx512_bf16
        (SAPPHIRE_RAPIDS, "x86_64", "amx"),
        ({"fp", "asimd", "sve"}, "aarch64", "generic"),
        (SAPPHIRE_RAPIDS, "aarch64", "generic"),  # x86 levels never exist elsewhere
    ],
)
def test_detected_level_for_flag_sets(flags, machine, want):
    assert isa.detect_level(flags, machine).name == want
    assert isa.selected_level(flags, machine, env={}).name == want


def test_forcing_a_lower_level_and_refusing_a_higher_one():
    assert isa.selected_level(SAPPHIRE_RAPIDS, "x86_64", {"GPV_POSE_ISA": "avx2"}).name == "avx2"
    assert isa.selected_level(SAPPHIRE_RAPIDS, "x86_64", {"GPV_POSE_ISA": " AVX512 "}).name == (
        "avx512")
    assert isa.selected_level(ZEN3, "x86_64", {"GPV_POSE_ISA": "generic"}).name == "generic"
    with pytest.raises(isa.IsaError, match="at most avx2.*avx512f"):
        isa.selected_level(ZEN3, "x86_64", {"GPV_POSE_ISA": "avx512"})
    with pytest.raises(isa.IsaError, match="use one of generic, avx2, avx512, amx"):
        isa.selected_level(ZEN3, "x86_64", {"GPV_POSE_ISA": "sse9"})


def test_torch_limits_follow_the_forced_level_and_respect_the_users_own():
    env = {"GPV_POSE_ISA": "avx2"}
    assert isa.export_torch_limits(env) == "avx2"
    assert env["ONEDNN_MAX_CPU_ISA"] == "AVX2" and env["ATEN_CPU_CAPABILITY"] == "avx2"
    assert env["MKL_ENABLE_INSTRUCTIONS"] == "AVX2"
    own = {"GPV_POSE_ISA": "generic", "ONEDNN_MAX_CPU_ISA": "AVX2"}
    isa.export_torch_limits(own)
    assert own["ONEDNN_MAX_CPU_ISA"] == "AVX2" and own["ATEN_CPU_CAPABILITY"] == "default"
    untouched: dict[str, str] = {}
    assert isa.export_torch_limits(untouched) is None and untouched == {}
    amx = {"GPV_POSE_ISA": "amx"}
    isa.export_torch_limits(amx)
    assert "MKL_ENABLE_INSTRUCTIONS" not in amx  # the top level caps nothing in MKL


def test_levels_up_to_and_library_names():
    names = [level.name for level in isa.levels_up_to(isa.LEVELS[-1])]
    assert names == ["amx", "avx512", "avx2", "generic"]
    assert isa.library_stem(isa.LEVELS[1]) == "gcn3d_kernels_avx2"
    for lower, higher in zip(isa.LEVELS, isa.LEVELS[1:], strict=False):
        assert lower.cpu_flags <= higher.cpu_flags  # each level includes the one below


def test_cpu_flags_parses_cpuinfo():
    text = "processor\t: 0\nflags\t\t: fpu avx2 fma\n\nprocessor\t: 1\nflags\t\t: fpu\n"
    assert isa.cpu_flags(text) == {"fpu", "avx2", "fma"}
    assert isa.cpu_flags("Features\t: fp asimd\n") == {"fp", "asimd"}
    assert isa.cpu_flags("") == frozenset()


def _runnable_levels() -> list[str]:
    detected = isa.detect_level(isa.cpu_flags())
    return [level.name for level in isa.LEVELS[: isa.LEVELS.index(detected) + 1]]


@pytest.mark.parametrize("level", _runnable_levels())
def test_every_level_against_the_torch_reference(level, tmp_path):
    """The kernel tests (native vs the torch reference, fast path vs full forward) with the
    library of ``level``, forced with GPV_POSE_ISA in a fresh process."""
    env = dict(os.environ, GPV_POSE_ISA=level, XDG_CACHE_HOME=str(tmp_path / "cache"))
    check = (
        "from gpv_pose_core.model.ops import gcn3d_kernels as k; k.native_kernels(); "
        "info = k.native_kernels_info(); print(info.get('level'), k.native_kernels_status())"
    )
    out = subprocess.run([sys.executable, "-c", check], env=env, cwd=REPO, capture_output=True,
                         text=True, timeout=300, check=True).stdout.split()
    if out[1] != "ready":
        pytest.skip(f"no native kernels here ({' '.join(out)})")
    assert out[0] == level
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-x",
         "test/core/model/test_gcn3d.py", "test/core/model/test_network.py",
         "test/core/model/test_neighbor_max.py", "test/core/model/test_int8.py",
         "test/core/model/test_batch_norm_relu.py", "test/core/model/test_row_pair_sum.py"],
        env=env, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert " passed" in proc.stdout


def test_missing_install_build_compiles_at_first_use_with_a_log_line(tmp_path, monkeypatch,
                                                                     caplog):
    import logging
    import shutil

    from gpv_pose_core.model.ops import gcn3d_kernels as k

    if not (shutil.which("cc") or shutil.which("gcc")):
        pytest.skip("no C compiler")
    monkeypatch.setattr(k, "packaged_library", lambda level: None)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    for name in ("_native_lib", "_native_state", "_native_info", "_knn_exact", "_amx_state"):
        monkeypatch.setattr(k, name, getattr(k, name))  # restored after the test
    k._native_state, k._native_lib = "untried", None
    with caplog.at_level(logging.WARNING, logger="gpv_pose"):
        lib = k.native_kernels()
    assert lib is not None and k.native_kernels_info()["how"] == "compiled at first use"
    assert "not built at install" in caplog.text and str(tmp_path) in caplog.text
    assert list(tmp_path.rglob("*.so"))  # cached for the next process


def test_a_stale_install_build_is_replaced_at_first_use_with_a_log_line(tmp_path, monkeypatch,
                                                                        caplog):
    """A library built at install from another version of the C source (its tag differs, or it
    has none) is not loaded: the current source is compiled, with a log line."""
    import logging
    import shutil

    from gpv_pose_core.model.ops import gcn3d_kernels as k

    compiler = shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        pytest.skip("no C compiler")
    level = isa.levels_for()[0]  # generic
    source = (REPO / "gpv_pose_core/model/ops/native/gcn3d_kernels.c").read_bytes()
    stale = tmp_path / "stale.so"
    subprocess.run([compiler, *isa.COMMON_FLAGS, *level.compile_flags,
                    '-DGPV_SOURCE_TAG="0123456789abcdef"', "-shared",
                    str(REPO / "gpv_pose_core/model/ops/native/gcn3d_kernels.c"), "-o",
                    str(stale), "-lm"], check=True, capture_output=True, timeout=300)
    monkeypatch.setattr(k, "packaged_library", lambda lvl: stale)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.setenv("GPV_POSE_ISA", "generic")
    for name in ("_native_lib", "_native_state", "_native_info", "_knn_exact", "_amx_state"):
        monkeypatch.setattr(k, name, getattr(k, name))  # restored after the test
    assert "0123456789abcdef" in k._stale(k.ctypes.CDLL(str(stale)))
    k._native_state, k._native_lib = "untried", None
    with caplog.at_level(logging.WARNING, logger="gpv_pose"):
        lib = k.native_kernels()
    info = k.native_kernels_info()
    assert lib is not None and info["how"] == "compiled at first use"
    assert info["path"] != str(stale)
    assert "from another source" in caplog.text
    assert k._stale(lib) == "" and lib.gpv_source_tag().decode() == isa.source_tag(source)
