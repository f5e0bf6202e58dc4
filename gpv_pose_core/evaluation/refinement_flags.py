"""The command-line switches of the estimator's steps after the network, shared by
``gpv-pose eval``, ``bench`` and ``replay``: ``--no-refine-box``, ``--no-refine-handle``,
``--no-refine-faces``, ``--no-refine-laptop``, ``--no-refine-axis``, ``--no-refine-heading`` and
``--no-refine-up`` set ``PoseEstimator``'s ``refine_box``, ``refine_handle``, ``refine_faces``,
``refine_laptop``, ``refine_axis``, ``refine_heading`` and ``refine_up``, and
``--no-handle-network`` sets ``handle_network`` (the mug handle step without its network prior)
(and, with ``bench --node``, the node parameters of the same names)."""

from __future__ import annotations

import argparse
from typing import TypedDict, cast

__all__ = ["REFINEMENTS", "HANDLE_NETWORK", "RefinementOptions", "add_refinement_flags",
           "refinement_options",
           "refinement_flags_off"]


class RefinementOptions(TypedDict):
    """The estimator's switches of its steps after the network (keyword arguments)."""

    refine_box: bool
    refine_handle: bool
    refine_faces: bool
    refine_laptop: bool
    refine_axis: bool
    refine_heading: bool
    refine_up: bool
    handle_network: bool

#: (estimator argument / node parameter, flag, what turning it off leaves as regressed)
REFINEMENTS: tuple[tuple[str, str, str], ...] = (
    ("refine_box", "--no-refine-box",
     "the network's boxes, without refining their centre and size from the object's points "
     "(gpv_pose_core.refinement.box)"),
    ("refine_handle", "--no-refine-handle",
     "the network's mug rotations, without turning them toward the handle the points show "
     "(gpv_pose_core.refinement.handle)"),
    ("refine_faces", "--no-refine-faces",
     "the network's camera rotations, without snapping them to the faces the points show "
     "(gpv_pose_core.refinement.faces)"),
    ("refine_laptop", "--no-refine-laptop",
     "the network's laptop rotations, without turning them onto the base and lid planes the "
     "points show (gpv_pose_core.refinement.laptop)"),
    ("refine_axis", "--no-refine-axis",
     "the network's bottle and can up axes, without turning them onto the axis of revolution "
     "the points show (gpv_pose_core.refinement.axis)"),
    ("refine_heading", "--no-refine-heading",
     "the network's camera headings, without the heading check's turns about their up "
     "axes (gpv_pose_core.refinement.heading)"),
    ("refine_up", "--no-refine-up",
     "the network's camera, bowl and mug up axes, without the up check's tilts onto the up axis "
     "its networks read (gpv_pose_core.refinement.up)"),
)


#: (estimator argument / node parameter, flag, what turning it off leaves): the switch of a
#: part of a step, not a step of its own (``PoseEstimator(handle_network=False)``).
HANDLE_NETWORK = ("handle_network", "--no-handle-network",
                  "the mug handle step from the points alone, without the mug heading network "
                  "as its prior (saves that network's time a mug)")


def add_refinement_flags(parser: argparse.ArgumentParser, prefix: str = "") -> None:
    """Add the ``--no-refine-*`` switches of ``REFINEMENTS`` and ``--no-handle-network``;
    ``prefix`` starts each help text (e.g. ``"with --data: "``)."""
    for name, flag, left in (*REFINEMENTS, HANDLE_NETWORK):
        parser.add_argument(flag, dest=name, action="store_false",
                            help=f"{prefix}{left}; default: on, as the estimator runs")


def refinement_options(args: argparse.Namespace) -> RefinementOptions:
    """The estimator's ``refine_*`` switches of ``REFINEMENTS`` from parsed arguments (True
    where a namespace lacks one, as the estimator's default)."""
    return cast(RefinementOptions, {name: bool(getattr(args, name, True))
                                    for name, _, _ in (*REFINEMENTS, HANDLE_NETWORK)})


def refinement_flags_off(args: argparse.Namespace) -> list[str]:
    """The ``--no-refine-*`` switches given, in the order of ``REFINEMENTS``, then
    ``--no-handle-network``."""
    return [flag for name, flag, _ in (*REFINEMENTS, HANDLE_NETWORK)
            if not getattr(args, name, True)]
