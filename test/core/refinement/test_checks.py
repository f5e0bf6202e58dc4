"""The input and settings checks every refinement step shares (refinement.checks)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from gpv_pose_core.refinement.box import refine_box
from gpv_pose_core.refinement.checks import check_settings, object_arrays
from gpv_pose_core.refinement.faces import refine_faces
from gpv_pose_core.refinement.handle import refine_handle
from gpv_pose_core.refinement.laptop import refine_laptop

SIZE = np.array([0.1, 0.1, 0.1])
T = np.array([0.0, 0.0, 0.7])


def test_object_arrays_returns_float64_copies_of_the_right_shapes() -> None:
    points, rot, centre, size = object_arrays(np.zeros((4, 3), np.float32), np.eye(3),
                                              [0, 0, 0.7], SIZE.astype(np.float32))
    assert points.dtype == rot.dtype == centre.dtype == size.dtype == np.float64
    assert points.shape == (4, 3) and centre.shape == (3,) and size.shape == (3,)


@pytest.mark.parametrize(
    ("points", "rotation", "size", "match"),
    [
        (np.zeros((4, 2)), np.eye(3), SIZE, "points_cam_m"),
        (np.zeros((4, 3)), np.eye(4), SIZE, "rotation"),
        (np.full((4, 3), np.nan), np.eye(3), SIZE, "finite"),
        (np.zeros((4, 3)), np.full((3, 3), np.inf), SIZE, "finite"),
        (np.zeros((4, 3)), np.eye(3), np.array([0.1, 0.0, 0.1]), "size_m"),
        (np.zeros((4, 3)), np.eye(3), np.array([0.1, np.nan, 0.1]), "size_m"),
    ],
)
@pytest.mark.parametrize(
    "step",
    [
        lambda p, r, t, s: refine_box(p, r, t, s, False),
        refine_handle,
        refine_faces,
        refine_laptop,
    ],
    ids=["box", "handle", "faces", "laptop"],
)
def test_every_step_names_a_bad_input(step: Callable[..., Any], points: np.ndarray,
                                      rotation: np.ndarray, size: np.ndarray,
                                      match: str) -> None:
    with pytest.raises(ValueError, match=match):
        step(points, rotation, T, size)


@dataclass(frozen=True)
class _Settings:
    band: float = 0.5
    count: int = 3


@pytest.mark.parametrize(
    ("settings", "ranges", "match"),
    [
        (_Settings(band=1.5), (("band", 1.5, 0.0, 1.0),),
         r"_Settings\.band must be in \[0\.0, 1\.0\]"),
        (_Settings(band=-1.0), (("band", -1.0, 0.0, None),), r"band must be in >= 0\.0"),
        (_Settings(band=float("nan")), (("band", float("nan"), 0.0, 1.0),), "band"),
        (_Settings(count=True), (), r"count must be an int >= 1"),  # a bool is no count
        (_Settings(count=0), (), r"count must be an int >= 1"),
    ],
)
def test_check_settings_names_the_class_and_field(settings: _Settings,
                                                  ranges: tuple[Any, ...], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        check_settings(settings, ranges, ("count",), least_int=1)
    check_settings(_Settings(), (("band", 0.5, 0.0, 1.0),), ("count",), least_int=1)  # fine
