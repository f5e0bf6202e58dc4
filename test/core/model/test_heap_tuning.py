"""``hardware.keep_freed_heap_memory``: glibc keeps freed memory, so frames do not page-fault."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import textwrap

import pytest

from gpv_pose_core.model import hardware

glibc_only = pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="needs glibc"
)

# Frames of the fast path (random weights, 5 objects x 1028 points) in a fresh process; prints
# whether the setting applied and the minor page faults per frame after two warm-up frames.
_FRAMES = textwrap.dedent(
    """
    import resource, sys, torch
    from gpv_pose_core.model.hardware import heap_tuning_status, keep_freed_heap_memory
    applied = keep_freed_heap_memory() if sys.argv[1] == "on" else False
    from gpv_pose_core.model.network import GPVNet
    torch.manual_seed(0)
    torch.set_num_threads(2)
    net = GPVNet().eval()
    points = torch.randn(5, 1028, 3) * 0.05 + torch.tensor([0.0, 0.0, 0.8])
    cats = torch.arange(5)
    with torch.inference_mode():
        for _ in range(2):
            net.forward_pose(points, cats)
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        for _ in range(4):
            net.forward_pose(points, cats)
        after = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    print(applied, heap_tuning_status(), (after - before) // 4)
    """
)


def _run(mode: str, **env: str) -> list[str]:
    proc = subprocess.run(
        [sys.executable, "-c", _FRAMES, mode], capture_output=True, text=True, timeout=300,
        env={**os.environ, "OMP_WAIT_POLICY": "PASSIVE", **env}, check=True,
    )
    return proc.stdout.split()


@glibc_only
def test_applied_once_and_frames_stop_faulting() -> None:
    applied, status, faults = _run("on")
    assert applied == "True" and status == "applied"
    # Untuned, the same frames fault ~9k-17k times each (the freed tensors' pages go back to
    # the kernel); tuned, their memory is reused.
    assert int(faults) < 3000
    assert hardware.keep_freed_heap_memory() is True
    assert hardware.keep_freed_heap_memory() is True  # idempotent
    assert hardware.heap_tuning_status() == "applied"


def test_environment_switch_turns_it_off() -> None:
    applied, *status = _run("on", GPV_POSE_HEAP_TUNING="0")[:-1]
    assert applied == "False" and " ".join(status) == "disabled by GPV_POSE_HEAP_TUNING=0"


@glibc_only
def test_a_cpu_estimator_applies_it() -> None:
    code = (
        "from gpv_pose_core.estimator import PoseEstimator\n"
        "from gpv_pose_core.model.hardware import heap_tuning_status\n"
        "from gpv_pose_core.model.network import GPVNet\n"
        "assert heap_tuning_status() == 'untried'\n"
        "PoseEstimator(GPVNet(), precision='fp32')\n"
        "print(heap_tuning_status())\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300, check=True)
    assert proc.stdout.split() == ["applied"]
