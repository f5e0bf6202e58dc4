"""``gpv-pose synth OUT --train N --test M``: write a synthetic dataset in the NOCS layout.

Train images use seeds ``S .. S+N-1`` and test images ``S+N .. S+N+M-1`` (disjoint), and the two
splits draw their shape parameters from disjoint ranges (see
:mod:`gpv_pose_core.data.synth.shapes`).

Harder data (see :mod:`gpv_pose_core.data.synth.presets`): ``--hard`` switches on every effect
(the ``hard`` test split: ``gpv-pose synth DATA_HARD --train 0 --test 300 --seed 91000 --hard``),
``--effect NAME ...`` only the named ones; ``--cameras``, ``--tilt`` and ``--occluders`` set
those effects by hand (applied after ``--hard`` / ``--effect``). ``--effects-fraction P`` renders
only a share P of the scenes (chosen by seed) with those effects: a mixed training split, e.g.
``gpv-pose synth DATA_MIX --train 4000 --test 0 --seed 1000 --hard --effects-fraction 0.5``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

from gpv_pose_core.data.synth.cameras import ALL_CAMERA_PRESETS, CAMERA_PRESETS
from gpv_pose_core.data.synth.nocs_writer import write_nocs_dataset
from gpv_pose_core.data.synth.presets import EFFECTS, apply_effects, hard_scene_config
from gpv_pose_core.data.synth.scene import SceneConfig
from gpv_pose_core.data.synth.sensor_noise import SensorNoiseConfig
from gpv_pose_core.data.synth.shapes import SynthError

__all__ = ["add_arguments", "run", "split_seeds"]


def split_seeds(seed: int, n_train: int, n_test: int) -> tuple[range, range]:
    """Disjoint seed ranges (train, test) starting at ``seed``."""
    return range(seed, seed + n_train), range(seed + n_train, seed + n_train + n_test)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``gpv-pose synth``."""
    parser.add_argument("out", help="dataset root folder to write")
    parser.add_argument("--train", type=int, default=1000, help="number of training images")
    parser.add_argument("--test", type=int, default=200, help="number of test images")
    parser.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    parser.add_argument(
        "--workers",
        type=int,
        default=max(1, (os.cpu_count() or 1)),
        help="worker processes (default: all CPU cores)",
    )
    parser.add_argument("--objects-min", type=int, default=3, help="labelled objects per scene")
    parser.add_argument("--objects-max", type=int, default=6)
    parser.add_argument("--distractors-min", type=int, default=0, help="unlabelled clutter")
    parser.add_argument("--distractors-max", type=int, default=4)
    parser.add_argument(
        "--mask-morph",
        type=int,
        nargs=2,
        default=(0, 0),
        metavar=("MIN", "MAX"),
        help="signed per-instance mask erosion (<0) / dilation (>0) radius range in pixels",
    )
    parser.add_argument(
        "--categories",
        type=int,
        nargs="+",
        default=[1, 2, 3, 4, 5, 6],
        metavar="ID",
        help="NOCS category ids to draw objects from (default: all six)",
    )
    parser.add_argument(
        "--model-points",
        type=int,
        default=1024,
        help="surface points per model in obj_models/{split}.pkl (0: write no model points; "
        "about 12 kB per object at 1024)",
    )
    parser.add_argument("--no-noise", action="store_true", help="clean depth (quantised only)")
    parser.add_argument(
        "--hard",
        action="store_true",
        help="switch on every data effect (" + ", ".join(EFFECTS) + "): the hard split",
    )
    parser.add_argument(
        "--effect",
        nargs="+",
        default=[],
        choices=sorted(EFFECTS),
        metavar="NAME",
        help="switch on single data effects: " + ", ".join(EFFECTS),
    )
    parser.add_argument(
        "--cameras",
        nargs="+",
        default=None,
        metavar="NAME",
        help="draw each scene's camera from these presets ('all' = "
        + ", ".join(CAMERA_PRESETS)
        + ")",
    )
    parser.add_argument(
        "--tilt", type=float, default=None, metavar="DEG", help="tilt objects by up to DEG"
    )
    parser.add_argument(
        "--occluders",
        type=float,
        default=None,
        metavar="P",
        help="chance per object of an occluder between it and the camera",
    )
    parser.add_argument(
        "--effects-fraction",
        type=float,
        default=1.0,
        metavar="P",
        help="render only this share of the scenes (chosen by seed) with the effects of "
        "--hard / --effect / --cameras / --tilt / --occluders and the rest without: a mixed "
        "training split (default 1.0: every scene)",
    )
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def _with_effects(config: SceneConfig, args: argparse.Namespace) -> SceneConfig:
    """``config`` with ``--hard``, ``--effect``, ``--cameras``, ``--tilt``, ``--occluders``."""
    if getattr(args, "hard", False):
        config = hard_scene_config(config)
    config = apply_effects(config, getattr(args, "effect", []) or [])
    cameras = getattr(args, "cameras", None)
    if cameras:
        names = ALL_CAMERA_PRESETS if cameras == ["all"] else tuple(cameras)
        config = dataclasses.replace(config, camera_presets=names)
    if getattr(args, "tilt", None) is not None:
        config = dataclasses.replace(config, tilt_max_deg=float(args.tilt), tilt_probability=1.0)
    if getattr(args, "occluders", None) is not None:
        config = dataclasses.replace(config, occluder_probability=float(args.occluders))
    config.validate()
    return config


def run(args: argparse.Namespace) -> int:
    """Write the train and test splits; prints a summary. Returns the exit status."""
    if args.train < 0 or args.test < 0 or args.seed < 0:
        print("gpv-pose synth: --train, --test and --seed must be >= 0", file=sys.stderr)
        return 2
    fraction = float(getattr(args, "effects_fraction", 1.0))
    if not 0.0 <= fraction <= 1.0:
        print(f"gpv-pose synth: --effects-fraction must lie in [0, 1], got {fraction}",
              file=sys.stderr)
        return 2
    config = SceneConfig(
        objects_min=args.objects_min,
        objects_max=args.objects_max,
        distractors_min=args.distractors_min,
        distractors_max=args.distractors_max,
        mask_morph_px=tuple(args.mask_morph),
        categories=tuple(args.categories),
        model_points=max(0, args.model_points),
        noise=SensorNoiseConfig(enabled=not args.no_noise),
    )
    try:
        effects_config = _with_effects(config, args)
    except SynthError as err:
        print(f"gpv-pose synth: {err}", file=sys.stderr)
        return 2
    train_seeds, test_seeds = split_seeds(args.seed, args.train, args.test)
    try:
        for split, seeds in (("train", train_seeds), ("test", test_seeds)):
            if not seeds:
                continue
            summary = write_nocs_dataset(
                args.out,
                split,
                seeds,
                config if fraction < 1.0 else effects_config,
                workers=args.workers,
                progress=not args.no_progress,
                effects_config=effects_config if fraction < 1.0 else None,
                effects_fraction=fraction,
            )
            print(
                f"{split}: {len(summary.prefixes)} images, {summary.objects} objects, "
                f"{summary.models} models in {summary.seconds:.1f} s "
                f"({summary.scenes_per_second:.2f} scenes/s, {args.workers} workers) "
                f"-> {args.out}"
            )
    except SynthError as err:
        print(f"gpv-pose synth: {err}", file=sys.stderr)
        return 2
    return 0
