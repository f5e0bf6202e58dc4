"""``gpv-pose bench``: the estimator benchmark, or with ``--node`` the ROS node benchmark.

The estimator benchmark (``gpv_pose_core.evaluation.benchmark``) needs no ROS; this module only
joins its options with the node benchmark's (``node_bench``) and runs the one asked for.
"""

from __future__ import annotations

import argparse

from gpv_pose_core.evaluation import benchmark
from gpv_pose_ros.tools import node_bench


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The estimator benchmark's options, then the ``--node`` group."""
    benchmark.add_arguments(parser)
    node_bench.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Entry point of ``gpv-pose bench``."""
    if args.node:
        return node_bench.run(args)
    return benchmark.run(args)
