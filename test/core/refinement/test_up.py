"""The up check's numpy side: the tilt onto the network's up axis, and its refusals."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gpv_pose_core.refinement.up import UpRefinement, refine_up
from gpv_pose_core.rotations import quaternion_xyzw_to_matrix


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return quaternion_xyzw_to_matrix(q / np.linalg.norm(q))


def test_the_new_y_axis_is_the_networks_up_and_the_turn_is_the_least_one() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        rotation = _random_rotation(rng)
        tilt = math.radians(rng.uniform(0.5, 19.0))
        azimuth = rng.uniform(0, 2 * math.pi)
        up = np.array([math.sin(tilt) * math.cos(azimuth), math.cos(tilt),
                       math.sin(tilt) * math.sin(azimuth)])
        result = refine_up(rotation, 3.0 * up)  # any length: normalised
        assert result.applied
        assert result.tilt_deg == pytest.approx(math.degrees(tilt), abs=1e-9)
        new = result.rotation
        np.testing.assert_allclose(new.T @ new, np.eye(3), atol=1e-12)
        assert np.linalg.det(new) == pytest.approx(1.0)
        np.testing.assert_allclose(new[:, 1], rotation @ up, atol=1e-12)
        # the least rotation: the correction turns by the tilt exactly, about an axis
        # perpendicular to y (the heading about y is not changed)
        correction = rotation.T @ new
        angle = math.acos(np.clip((np.trace(correction) - 1) / 2, -1, 1))
        assert angle == pytest.approx(tilt, abs=1e-9)
        axis = np.array([correction[2, 1] - correction[1, 2], correction[0, 2] - correction[2, 0],
                         correction[1, 0] - correction[0, 1]])
        assert abs(axis[1]) < 1e-9


def test_upright_answers_keep_the_rotation_and_large_or_broken_ones_are_refused() -> None:
    rotation = _random_rotation(np.random.default_rng(1))
    kept = refine_up(rotation, np.array([0.0, 1.0, 0.0]))
    assert kept.applied and kept.tilt_deg == pytest.approx(0.0)
    np.testing.assert_allclose(kept.rotation, rotation, atol=1e-12)
    far = np.array([math.sin(math.radians(30)), math.cos(math.radians(30)), 0.0])
    refused = refine_up(rotation, far)
    assert not refused.applied and refused.tilt_deg == pytest.approx(30.0)
    np.testing.assert_array_equal(refused.rotation, rotation)
    assert refine_up(rotation, far, UpRefinement(max_tilt_deg=45.0)).applied
    for bad in (np.array([np.nan, 1.0, 0.0]), np.zeros(3)):
        out = refine_up(rotation, bad)
        assert not out.applied and math.isnan(out.tilt_deg)
        np.testing.assert_array_equal(out.rotation, rotation)


def test_bad_inputs_and_settings_say_what_was_wrong() -> None:
    with pytest.raises(ValueError, match="rotation"):
        refine_up(np.eye(2), np.array([0.0, 1.0, 0.0]))
    with pytest.raises(ValueError, match="up_obj"):
        refine_up(np.eye(3), np.array([0.0, 1.0]))
    with pytest.raises(ValueError, match="max_tilt_deg"):
        UpRefinement(max_tilt_deg=-1.0)
    with pytest.raises(ValueError, match="points"):
        UpRefinement(points=0)
