"""Tests of gpv_pose_core.training.box_planes: face tables, weighted least-squares planes, box
voting."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gpv_pose_core.training.box_planes import (
    AUTHORS_TO_PAPER_FACES,
    FACE_AXIS,
    FACE_NAMES,
    FACE_SIGN,
    LossInputError,
    Planes,
    fit_box_planes,
    fit_plane_lsq,
    frame_from_normal,
    point_plane_distance,
    vote_points,
)


def _plane_points(normal: np.ndarray, offset: float, count: int, rng: np.random.Generator):
    """Points on the plane normal . x = offset, spread over about 20 cm."""
    normal = normal / np.linalg.norm(normal)
    helper = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(normal, helper)
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    ab = rng.uniform(-0.1, 0.1, size=(count, 2))
    return offset * normal + ab[:, :1] * u + ab[:, 1:] * v


def test_face_tables_follow_the_paper_order():
    assert FACE_NAMES == ("y+", "y-", "x+", "x-", "z+", "z-")
    for name, axis, sign in zip(FACE_NAMES, FACE_AXIS, FACE_SIGN, strict=True):
        assert "xyz"[axis] == name[0]
        assert sign == (1.0 if name[1] == "+" else -1.0)
    authors = ("y+", "x+", "z+", "x-", "z-", "y-")
    assert tuple(authors[i] for i in AUTHORS_TO_PAPER_FACES) == FACE_NAMES


def test_exact_plane_is_recovered_in_camera_frame():
    rng = np.random.default_rng(0)
    normal = np.array([0.2, -0.3, 1.0])
    normal /= np.linalg.norm(normal)
    points = _plane_points(normal, 0.6, 50, rng)
    weights = rng.uniform(0.1, 1.0, 50)
    planes = fit_plane_lsq(torch.tensor(points), torch.tensor(weights))
    np.testing.assert_allclose(planes.normal.numpy(), normal, atol=1e-7)
    np.testing.assert_allclose(float(planes.offset), 0.6, atol=1e-7)


def test_weighted_fit_matches_numpy_weighted_lstsq_with_noise():
    rng = np.random.default_rng(1)
    normal = np.array([0.1, 0.2, -1.0])
    points = _plane_points(normal, -0.5, 200, rng)
    points[:, 2] += rng.normal(0.0, 0.003, 200)
    weights = rng.uniform(0.0, 1.0, 200)
    # Independent: z = a x + b y + d solved by lstsq on sqrt(w)-scaled rows (Eq. 13).
    design = np.column_stack([points[:, 0], points[:, 1], np.ones(200)])
    sw = np.sqrt(weights)[:, None]
    (a, b, d), *_ = np.linalg.lstsq(design * sw, points[:, 2:] * sw, rcond=None)
    expected_normal = np.array([-a[0], -b[0], 1.0]) / np.linalg.norm([a[0], b[0], 1.0])
    expected_offset = d[0] / np.linalg.norm([a[0], b[0], 1.0])
    planes = fit_plane_lsq(torch.tensor(points), torch.tensor(weights), ridge=0.0)
    np.testing.assert_allclose(planes.normal.numpy(), expected_normal, atol=1e-9)
    np.testing.assert_allclose(float(planes.offset), expected_offset, atol=1e-9)
    # And it is close to the true plane (normal oriented along +z by construction).
    true_normal = -normal / np.linalg.norm(normal)
    assert np.degrees(np.arccos(planes.normal.numpy() @ true_normal)) < 1.0


def test_zero_weight_outliers_are_ignored():
    rng = np.random.default_rng(2)
    normal = np.array([0.0, 0.0, 1.0])
    points = _plane_points(normal, 0.8, 40, rng)
    points[:10, 2] += rng.uniform(0.05, 0.2, 10)  # far off the plane
    weights = np.ones(40)
    weights[:10] = 0.0
    planes = fit_plane_lsq(torch.tensor(points), torch.tensor(weights))
    np.testing.assert_allclose(planes.normal.numpy(), normal, atol=1e-6)
    np.testing.assert_allclose(float(planes.offset), 0.8, atol=1e-6)
    unweighted = fit_plane_lsq(torch.tensor(points), torch.ones(40, dtype=torch.float64))
    assert abs(float(unweighted.offset) - 0.8) > 0.01


def test_frame_fit_handles_planes_containing_the_camera_z_axis():
    rng = np.random.default_rng(3)
    normal = np.array([1.0, 0.0, 0.0])  # the plane x = 0.1 contains the z direction
    points = torch.tensor(_plane_points(normal, 0.1, 30, rng))
    weights = torch.ones(30, dtype=torch.float64)
    frame = frame_from_normal(torch.tensor([0.9, 0.1, 0.05], dtype=torch.float64))
    planes = fit_plane_lsq(points, weights, frame)
    np.testing.assert_allclose(planes.normal.numpy(), normal, atol=1e-7)
    np.testing.assert_allclose(float(planes.offset), 0.1, atol=1e-7)
    degenerate = fit_plane_lsq(points, weights)  # camera frame: ill posed but finite
    assert torch.isfinite(degenerate.normal).all() and torch.isfinite(degenerate.offset).all()


def test_zero_weights_and_identical_points_stay_finite():
    points = torch.full((2, 8, 3), 0.3, dtype=torch.float32, requires_grad=True)
    weights = torch.zeros(2, 8)
    planes = fit_plane_lsq(points, weights)
    assert torch.isfinite(planes.normal).all() and torch.isfinite(planes.offset).all()
    np.testing.assert_allclose(planes.normal.detach().numpy(), [[0, 0, 1], [0, 0, 1]], atol=1e-6)
    (planes.normal.sum() + planes.offset.sum()).backward()
    assert torch.isfinite(points.grad).all()


def test_frame_from_normal_is_a_rotation_with_the_normal_last():
    normals = torch.tensor(
        [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.3, -0.4, 0.2], [0.0, 0.0, 0.0]], dtype=torch.float64
    )
    frames = frame_from_normal(normals)
    eye = torch.eye(3, dtype=torch.float64).expand(4, 3, 3)
    torch.testing.assert_close(frames.transpose(1, 2) @ frames, eye)
    torch.testing.assert_close(torch.linalg.det(frames), torch.ones(4, dtype=torch.float64))
    unit = normals[:3] / normals[:3].norm(dim=1, keepdim=True)
    torch.testing.assert_close(frames[:3, :, 2], unit)
    torch.testing.assert_close(frames[3, :, 2], torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))


def test_box_planes_from_ground_truth_votes():
    rng = np.random.default_rng(4)
    angle = 0.4
    c, s = np.cos(angle), np.sin(angle)
    rotation = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    translation = np.array([0.05, -0.02, 0.7])
    size = np.array([0.1, 0.2, 0.15])
    obj = rng.uniform(-0.5, 0.5, size=(64, 3)) * size
    points = obj @ rotation.T + translation
    normals = np.stack([FACE_SIGN[i] * rotation[:, FACE_AXIS[i]] for i in range(6)])  # (6, 3)
    distances = np.stack(
        [size[FACE_AXIS[i]] / 2 - FACE_SIGN[i] * obj[:, FACE_AXIS[i]] for i in range(6)], axis=1
    )
    face_normal = torch.tensor(np.broadcast_to(normals, (64, 6, 3)).copy())[None]
    planes = fit_box_planes(
        torch.tensor(points)[None],
        face_normal,
        torch.tensor(distances)[None],
        torch.tensor(rng.uniform(0.2, 1.0, (1, 64, 6))),
    )
    expected_offset = normals @ translation + size[list(FACE_AXIS)] / 2
    np.testing.assert_allclose(planes.normal[0].numpy(), normals, atol=1e-6)
    np.testing.assert_allclose(planes.offset[0].numpy(), expected_offset, atol=1e-6)
    # The centre lies half a size inside every face.
    inside = point_plane_distance(planes, torch.tensor(translation).view(1, 1, 3))
    np.testing.assert_allclose(inside[0].numpy(), -size[list(FACE_AXIS)] / 2, atol=1e-6)


def test_plane_fit_gradients_are_finite_and_correct():
    rng = np.random.default_rng(5)
    points = torch.tensor(_plane_points(np.array([0.1, 0.1, 1.0]), 0.4, 12, rng))
    points = (points + 0.002 * torch.randn(12, 3, dtype=torch.float64)).requires_grad_()
    weights = torch.rand(12, dtype=torch.float64).add(0.1).requires_grad_()

    def fit(p: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        planes = fit_plane_lsq(p, w, ridge=0.0)
        return planes.normal, planes.offset

    assert torch.autograd.gradcheck(fit, (points, weights))


def test_bad_shapes_raise_loss_input_error():
    with pytest.raises(LossInputError, match="weights"):
        fit_plane_lsq(torch.zeros(5, 3), torch.zeros(4))
    with pytest.raises(LossInputError, match="last dimension"):
        fit_plane_lsq(torch.zeros(5, 2), torch.zeros(5))
    with pytest.raises(LossInputError, match="face_normal"):
        vote_points(torch.zeros(1, 4, 3), torch.zeros(1, 4, 6, 2), torch.zeros(1, 4, 6))
    assert isinstance(Planes(torch.zeros(3), torch.zeros(())), tuple)
