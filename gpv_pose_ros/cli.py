"""The ``gpv-pose`` command: one entry point, one subcommand per tool.

Each subcommand lives in its own module that defines ``add_arguments(parser)`` and
``run(args) -> int``; modules are imported only when their subcommand runs, so ``gpv-pose train``
never imports rclpy and ``gpv-pose --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

# name -> (module, one-line help). Order is the order shown in --help.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "demo": (
        "gpv_pose_ros.tools.demo",
        "synthetic bag -> live node over DDS -> poses, errors, FPS",
    ),
    "bench": (
        "gpv_pose_ros.tools.bench",
        "benchmark the estimator (or, with --node, the ROS node)",
    ),
    "train": ("gpv_pose_core.training.loop", "train the network"),
    "prune": (
        "gpv_pose_core.training.prune",
        "narrower pose heads without training (least-squares reconstruction)",
    ),
    "train-heading": (
        "gpv_pose_core.training.heading",
        "train the heading check's network of one category (cameras, mugs)",
    ),
    "train-up": (
        "gpv_pose_core.training.up",
        "train the up check's network of one category (cameras, bowls, mugs)",
    ),
    "eval": (
        "gpv_pose_core.evaluation.evaluate",
        "NOCS metrics of a result pickle or of a model on data",
    ),
    "synth": ("gpv_pose_core.data.synth.cli", "generate a synthetic dataset in the NOCS layout"),
    "synth-bag": ("gpv_pose_ros.bags.synth_bag", "write a rosbag2 bag of synthetic camera data"),
    "replay": (
        "gpv_pose_ros.bags.replay",
        "run the estimator over a bag, offline or via a live node",
    ),
}


def _load(module_name: str):
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        if err.name and module_name.startswith(err.name):
            return None
        raise


def build_parser(argv: Sequence[str]) -> argparse.ArgumentParser:
    """Build the top-level parser; only the chosen subcommand's module is imported."""
    parser = argparse.ArgumentParser(
        prog="gpv-pose",
        description="GPV-Pose: category-level 6D object pose and size estimation.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    chosen = next((a for a in argv if not a.startswith("-")), None)
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        sp = sub.add_parser(name, help=help_text, description=help_text)
        if name != chosen:
            continue
        module = _load(module_name)
        if module is None:
            sp.set_defaults(_missing=module_name)
            continue
        module.add_arguments(sp)
        sp.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``gpv-pose`` console script."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    missing = getattr(args, "_missing", None)
    if missing is not None:
        print(f"gpv-pose {args.command}: module {missing} is not installed", file=sys.stderr)
        return 2
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
