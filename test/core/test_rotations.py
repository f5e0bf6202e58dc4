import numpy as np
import pytest

from gpv_pose_core.rotations import (
    matrix_to_quaternion_xyzw,
    quaternion_xyzw_to_matrix,
    rotation_between,
)


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def test_known_rotation_about_z():
    q = matrix_to_quaternion_xyzw(_rot_z(np.pi / 2))
    np.testing.assert_allclose(q, [0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12)


def test_half_turns_use_stable_branches():
    for r in (np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])):
        np.testing.assert_allclose(quaternion_xyzw_to_matrix(matrix_to_quaternion_xyzw(r)), r,
                                   atol=1e-12)


def test_round_trip_random_batch():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(200, 4))
    r = quaternion_xyzw_to_matrix(q)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    np.testing.assert_allclose(quaternion_xyzw_to_matrix(matrix_to_quaternion_xyzw(r)), r,
                               atol=1e-10)
    assert matrix_to_quaternion_xyzw(r.reshape(10, 20, 3, 3)).shape == (10, 20, 4)


def test_bad_shapes():
    with pytest.raises(ValueError):
        matrix_to_quaternion_xyzw(np.eye(4))
    with pytest.raises(ValueError):
        quaternion_xyzw_to_matrix(np.zeros(4))


@pytest.mark.parametrize("seed", range(5))
def test_rotation_between_takes_a_onto_b_about_their_common_perpendicular(seed):
    rng = np.random.default_rng(seed)
    a, b = rng.normal(size=(2, 3))
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    r = rotation_between(a, b)
    np.testing.assert_allclose(r @ a, b, atol=1e-12)
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    # the least rotation: its angle is the angle between a and b (its axis a x b stays put)
    angle = np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))
    assert angle == pytest.approx(np.arccos(a @ b), abs=1e-9)
    k = np.cross(a, b)
    np.testing.assert_allclose(r @ k, k, atol=1e-12)


def test_rotation_between_equal_and_opposite_vectors():
    a = np.array([0.6, 0.0, 0.8])
    np.testing.assert_array_equal(rotation_between(a, a), np.eye(3))
    half = rotation_between(a, -a)
    np.testing.assert_allclose(half @ a, -a, atol=1e-12)
    np.testing.assert_allclose(half.T @ half, np.eye(3), atol=1e-12)
    assert np.linalg.det(half) == pytest.approx(1.0)
    assert np.trace(half) == pytest.approx(-1.0)  # a half turn
