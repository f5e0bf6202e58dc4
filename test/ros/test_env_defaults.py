"""The tools' OpenMP default (``gpv_pose_ros/__init__.py``): a bounded spin unless set."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

_PRINT = (
    "import os, gpv_pose_ros\n"
    "print(os.environ.get('GOMP_SPINCOUNT'), os.environ.get('OMP_WAIT_POLICY'))\n"
)


@pytest.mark.parametrize(
    "given,expected",
    [
        ({}, "30000 None"),
        ({"OMP_WAIT_POLICY": "PASSIVE"}, "None PASSIVE"),
        ({"GOMP_SPINCOUNT": "5"}, "5 None"),
    ],
)
def test_spin_default_and_explicit_settings_win(given: dict[str, str], expected: str) -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("GOMP_SPINCOUNT", "OMP_WAIT_POLICY")}
    proc = subprocess.run([sys.executable, "-c", _PRINT], env={**env, **given},
                          capture_output=True, text=True, timeout=120, check=True)
    assert proc.stdout.strip() == expected
