"""The shared --no-refine-* switches of gpv-pose eval, bench and replay."""

from __future__ import annotations

import argparse

from gpv_pose_core.estimator import PoseEstimator
from gpv_pose_core.evaluation.refinement_flags import (
    HANDLE_NETWORK,
    REFINEMENTS,
    add_refinement_flags,
    refinement_flags_off,
    refinement_options,
)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser()
    add_refinement_flags(parser, "with --data: ")
    return parser


def test_the_switches_set_the_estimators_arguments() -> None:
    on = _parser().parse_args([])
    assert refinement_options(on) == {"refine_box": True, "refine_handle": True,
                                      "refine_faces": True, "refine_laptop": True,
                                      "refine_axis": True, "refine_heading": True,
                                      "refine_up": True, "handle_network": True}
    assert refinement_flags_off(on) == []
    off = _parser().parse_args(["--no-refine-heading", "--no-refine-axis", "--no-refine-laptop",
                                "--no-refine-faces", "--no-refine-box", "--no-refine-up",
                                "--no-handle-network"])
    assert refinement_options(off) == {"refine_box": False, "refine_handle": True,
                                       "refine_faces": False, "refine_laptop": False,
                                       "refine_axis": False, "refine_heading": False,
                                       "refine_up": False, "handle_network": False}
    assert refinement_flags_off(off) == ["--no-refine-box", "--no-refine-faces",
                                         "--no-refine-laptop", "--no-refine-axis",
                                         "--no-refine-heading", "--no-refine-up",
                                         "--no-handle-network"]
    # a namespace without them (a caller's own): the estimator's defaults
    assert all(refinement_options(argparse.Namespace()).values())
    assert "with --data: " in _parser().format_help()


def test_every_switch_is_an_estimator_argument_with_its_settings_attribute() -> None:
    import inspect

    parameters = inspect.signature(PoseEstimator.__init__).parameters
    assert [name for name, _, _ in REFINEMENTS] == [
        p for p in parameters if p.startswith("refine_")]
    assert HANDLE_NETWORK[0] in parameters  # a part of the handle step, not a step
    assert sorted(PoseEstimator.REFINEMENT_ATTRIBUTES) == sorted(
        {"refine_box": "box_refinement", "refine_handle": "handle_refinement",
         "refine_faces": "face_refinement", "refine_laptop": "laptop_refinement",
         "refine_axis": "axis_refinement", "refine_heading": "heading_refinement",
         "refine_up": "up_refinement"}[name]
        for name, _, _ in REFINEMENTS)


def test_the_estimator_names_every_step_and_whether_it_is_on() -> None:
    from gpv_pose_core.model.network import GPVNet

    assert set(PoseEstimator.REFINEMENT_LABELS) == set(PoseEstimator.REFINEMENT_ATTRIBUTES)
    est = PoseEstimator(GPVNet().eval(), refine_faces=False)
    assert est.refinements_text() == ("box refinement on, mug handle refinement on, camera face "
                                      "refinement off, laptop refinement on, bottle and can "
                                      "axis refinement on, camera heading check on, up check "
                                      "on")
    est.box_refinement = None
    assert est.refinements_text().startswith("box refinement off, ")
