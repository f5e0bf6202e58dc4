import numpy as np
import pytest

from gpv_pose_core.rotations import matrix_to_quaternion_xyzw, quaternion_xyzw_to_matrix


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
