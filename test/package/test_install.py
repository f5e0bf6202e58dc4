"""A non-editable install (``pip install .``) carries the packaged model, the C sources and
the kernels built for every instruction-set level, declares every folder it ships as a
package, and runs from the installed copy without compiling anything at first use."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
_SKIP = shutil.ignore_patterns(".git", ".venv", "build", "install", "log", "*.egg-info",
                               "__pycache__", "demo_output", ".mypy_cache", ".ruff_cache")

_RUN_INSTALLED = """
import pathlib, sys
import torch
import gpv_pose_core
from gpv_pose_core import PoseEstimator
from gpv_pose_core.model import checkpoints
from gpv_pose_core.model.ops import gcn3d_kernels, isa
assert pathlib.Path(gpv_pose_core.__file__).is_relative_to(sys.argv[1]), gpv_pose_core.__file__
assert checkpoints.default_checkpoint_path().is_relative_to(sys.argv[1])
est = PoseEstimator.from_checkpoint(precision="fp32")
torch.manual_seed(0)
points = torch.randn(2, est.num_points, 3) * 0.05 + torch.tensor([0.0, 0.0, 0.6])
batch = est.estimate_points(points, torch.tensor([0, 4]))
assert tuple(batch.rotation.shape) == (2, 3, 3), batch.rotation.shape
info = gcn3d_kernels.native_kernels_info()
print("native:", gcn3d_kernels.native_kernels_status(), info.get("how"), info.get("level"))
print("selected:", isa.selected_level().name)
"""


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    root = tmp_path_factory.mktemp("install")
    source = root / "src"
    shutil.copytree(REPO, source, ignore=_SKIP)
    target = root / "site"
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "-v",
         "--target", str(target), str(source)],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return target, proc.stdout + proc.stderr


def test_install_has_model_and_native_sources(installed: tuple[Path, str]) -> None:
    target, _ = installed
    from gpv_pose_core.model.checkpoints import PACKAGED_MODELS

    for file in PACKAGED_MODELS.values():  # every packaged model travels with the install
        weights = target / "gpv_pose_core" / "model" / "weights" / file
        source = REPO / "gpv_pose_core" / "model" / "weights" / file
        if source.exists():
            assert weights.exists() and weights.read_bytes() == source.read_bytes(), file
    native = target / "gpv_pose_core" / "model" / "ops" / "native"
    assert (native / "gcn3d_kernels.c").exists()
    if shutil.which("cc") or shutil.which("gcc"):  # built at install, one library per level
        from gpv_pose_core.model.ops import isa

        for level in isa.levels_for():
            assert list(native.glob(f"{isa.library_stem(level)}*.so")), level.name
    for pkg in ("gpv_pose_core/training", "gpv_pose_core/evaluation", "gpv_pose_core/data/synth",
                "msg_adapters", "gpv_pose_ros/node", "gpv_pose_ros/bags", "gpv_pose_ros/tools"):
        assert (target / pkg / "__init__.py").exists(), pkg
    assert not (target / "test").exists()


def test_install_declares_every_shipped_folder(installed: tuple[Path, str]) -> None:
    _, log = installed
    assert "would be ignored" not in log, [ln for ln in log.splitlines() if "ignored" in ln]


def test_installed_copy_runs(installed: tuple[Path, str], tmp_path: Path) -> None:
    target, _ = installed
    if not (REPO / "gpv_pose_core/model/weights/gpv_pose_default.safetensors").exists():
        pytest.skip("no packaged model in this checkout")
    env = dict(os.environ, PYTHONPATH=str(target), XDG_CACHE_HOME=str(tmp_path / "cache"))
    proc = subprocess.run([sys.executable, "-c", _RUN_INSTALLED, str(target)], cwd=tmp_path,
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    if shutil.which("cc") or shutil.which("gcc"):
        # the installed library of this CPU's level runs; the first use compiled nothing
        level = proc.stdout.split("selected:")[1].split()[0]
        assert f"native: ready built at install {level}" in proc.stdout, proc.stdout
        assert "not built at install" not in proc.stderr
        assert not list((tmp_path / "cache").rglob("*.so"))


def test_setup_built_the_kernels_of_this_checkout(tmp_path: Path) -> None:
    """``make setup`` (an editable install) compiled one library per level beside the C
    source, so the first frame of a fresh process compiles nothing."""
    if not (shutil.which("cc") or shutil.which("gcc")):
        pytest.skip("no C compiler: the kernels cannot have been built")
    from gpv_pose_core.model.ops import gcn3d_kernels, isa

    missing = [level.name for level in isa.levels_for()
               if gcn3d_kernels.packaged_library(level) is None]
    assert not missing, f"not built by the install: {missing} (run make setup / pip install -e .)"
    code = ("from gpv_pose_core.model.ops import gcn3d_kernels as k; k.native_kernels(); "
            "print(k.native_kernels_info()['how'])")
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "cache"))
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=120, check=True)
    assert proc.stdout.strip() == "built at install", proc.stdout + proc.stderr
    assert "not built at install" not in proc.stderr
    assert not (tmp_path / "cache").exists() or not any((tmp_path / "cache").rglob("*.so"))
