"""Test-wide set-up: each test run gets its own ROS_DOMAIN_ID so parallel runs never cross-talk."""

from __future__ import annotations

import os
import random

import pytest


def pytest_configure(config: pytest.Config) -> None:
    if "GPV_POSE_TEST_DOMAIN_FIXED" not in os.environ:
        # 0..101 and 215..232 are the portable ranges; use a random id in 1..101 per run.
        os.environ["ROS_DOMAIN_ID"] = str(random.SystemRandom().randint(1, 101))
        os.environ["GPV_POSE_TEST_DOMAIN_FIXED"] = "1"
    os.environ.setdefault("ROS_LOCALHOST_ONLY", "0")
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("OMP_NUM_THREADS", "2")
