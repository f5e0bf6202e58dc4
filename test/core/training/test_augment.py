"""Properties of the training augmentation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gpv_pose_core.training.augment import (
    AugmentConfig,
    AugmentError,
    augment,
    deform_box_cage,
    euler_to_matrix,
    perturb_pose,
    scale_box,
)


def _random_rotations(b: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(b, 3, 3, generator=g, dtype=torch.float64))
    det = torch.det(q)
    return q * det[:, None, None].sign()


def _boxes(b: int = 4, n: int = 500, seed: int = 0):
    """Points filling boxes of known size at known poses (object frame inside the box)."""
    g = torch.Generator().manual_seed(seed)
    size = torch.rand(b, 3, generator=g, dtype=torch.float64) * 0.2 + 0.05
    unit = torch.rand(b, n, 3, generator=g, dtype=torch.float64) - 0.5
    unit[:, 0] = torch.tensor([0.5, 0.5, 0.5])  # one corner exactly on the box
    points_obj = unit * size[:, None, :]
    rotation = _random_rotations(b, seed + 1)
    translation = torch.tensor([0.05, -0.02, 0.8], dtype=torch.float64).repeat(b, 1)
    points = points_obj @ rotation.transpose(1, 2) + translation[:, None, :]
    return points, rotation, translation, size, points_obj


def _object_frame(points, rotation, translation):
    return torch.einsum("bij,bni->bnj", rotation, points - translation[:, None, :])


def test_scale_box_scales_points_and_size_together():
    points, rotation, translation, size, points_obj = _boxes()
    factors = torch.tensor([[0.8, 1.1, 1.2]] * 4, dtype=torch.float64)
    sym = torch.tensor([False, True, False, True])
    new_points, new_size = scale_box(points, rotation, translation, size, factors, sym)
    expected = factors.clone()
    expected[sym] = torch.tensor([1.0, 1.1, 1.0], dtype=torch.float64)  # x, z averaged
    torch.testing.assert_close(new_size, size * expected)
    obj = _object_frame(new_points, rotation, translation)
    torch.testing.assert_close(obj, points_obj * expected[:, None, :])
    # The corner point stays on the corner of the scaled box.
    torch.testing.assert_close(obj[:, 0], new_size / 2)


def test_perturb_pose_is_a_consistent_rigid_motion():
    points, rotation, translation, size, points_obj = _boxes()
    delta_r = euler_to_matrix(torch.tensor([[0.1, -0.2, 0.25]] * 4, dtype=torch.float64))
    delta_t = torch.tensor([[0.01, 0.02, -0.03]] * 4, dtype=torch.float64)
    new_points, new_r, new_t = perturb_pose(points, rotation, translation, delta_r, delta_t)
    # Object coordinates are unchanged under the new pose.
    torch.testing.assert_close(_object_frame(new_points, new_r, new_t), points_obj)
    eye = torch.eye(3, dtype=torch.float64).expand(4, 3, 3)
    torch.testing.assert_close(new_r @ new_r.transpose(1, 2), eye)
    # Independent check of one point: Rm (p + dt).
    p = points[2, 7].numpy()
    expected = delta_r[2].numpy() @ (p + delta_t[2].numpy())
    np.testing.assert_allclose(new_points[2, 7].numpy(), expected, atol=1e-12)


def test_euler_to_matrix_matches_composed_axis_rotations():
    ax, ay, az = 0.3, -0.4, 1.1
    rx = np.array([[1, 0, 0], [0, math.cos(ax), -math.sin(ax)], [0, math.sin(ax), math.cos(ax)]])
    ry = np.array([[math.cos(ay), 0, math.sin(ay)], [0, 1, 0], [-math.sin(ay), 0, math.cos(ay)]])
    rz = np.array([[math.cos(az), -math.sin(az), 0], [math.sin(az), math.cos(az), 0], [0, 0, 1]])
    got = euler_to_matrix(torch.tensor([[ax, ay, az]], dtype=torch.float64))[0].numpy()
    np.testing.assert_allclose(got, rz @ ry @ rx, atol=1e-12)


def test_box_cage_keeps_points_inside_the_deformed_box():
    points, rotation, translation, size, _ = _boxes(b=3, n=2000)
    bottom = torch.tensor([0.8, 1.2, 1.0], dtype=torch.float64)
    top = torch.tensor([1.15, 0.85, 1.0], dtype=torch.float64)
    new_points, new_size = deform_box_cage(points, rotation, translation, size, bottom, top)
    obj = _object_frame(new_points, rotation, translation)
    assert torch.all(obj.abs() <= new_size[:, None, :] / 2 + 1e-12)
    widest = torch.maximum(bottom, top)
    torch.testing.assert_close(new_size[:, 0], size[:, 0] * widest)
    torch.testing.assert_close(new_size[:, 1], size[:, 1])
    # The top face (y = +h/2) is scaled by the top factor: the corner moves to top * half size.
    torch.testing.assert_close(obj[:, 0, 0], top * size[:, 0] / 2)
    torch.testing.assert_close(obj[:, 0, 1], size[:, 1] / 2)


def test_augment_is_deterministic_and_keeps_ground_truth_consistent():
    points, rotation, translation, size, _ = _boxes(b=16, n=300)
    cat = torch.arange(16) % 6
    handle = torch.ones(16, dtype=torch.bool)
    config = AugmentConfig(scale_prob=1.0, pose_prob=1.0, cage_prob=1.0, noise_prob=0.0)
    out1 = augment(points, rotation, translation, size, cat, handle, config,
                   torch.Generator().manual_seed(5))
    out2 = augment(points, rotation, translation, size, cat, handle, config,
                   torch.Generator().manual_seed(5))
    for a, b in zip(out1, out2, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    out3 = augment(points, rotation, translation, size, cat, handle, config,
                   torch.Generator().manual_seed(6))
    assert not torch.allclose(out1.points, out3.points)
    # Without noise, all points stay inside the new box at the new pose.
    obj = _object_frame(out1.points, out1.rotation, out1.translation)
    assert torch.all(obj.abs() <= out1.size[:, None, :] / 2 + 1e-9)
    assert not torch.allclose(out1.size, size)
    # Symmetric categories (bottle 0, bowl 1, can 3) keep equal x/z scaling: the ratio of the
    # x and z size factors is 1 unless the cage (bowl) changed them together.
    ratio = (out1.size / size)
    for i in (0, 3, 6, 9):
        torch.testing.assert_close(ratio[i, 0], ratio[i, 2])


def test_point_noise_is_bounded_and_disabled_config_is_identity():
    points, rotation, translation, size, _ = _boxes(b=8, n=200)
    cat = torch.zeros(8, dtype=torch.long)
    handle = torch.ones(8, dtype=torch.bool)
    config = AugmentConfig(scale_prob=0.0, pose_prob=0.0, cage_prob=0.0, noise_prob=1.0,
                           noise_m=0.004)
    out = augment(points, rotation, translation, size, cat, handle, config,
                  torch.Generator().manual_seed(0))
    diff = (out.points - points).abs()
    assert diff.max() <= 0.004 and diff.max() > 0.003
    torch.testing.assert_close(out.size, size)
    off = augment(points, rotation, translation, size, cat, handle, AugmentConfig(enabled=False))
    torch.testing.assert_close(off.points, points, rtol=0, atol=0)


def test_bad_shapes_raise():
    points, rotation, translation, size, _ = _boxes(b=2)
    with pytest.raises(AugmentError, match="rotation"):
        augment(points, rotation[:1], translation, size, torch.zeros(2, dtype=torch.long),
                torch.ones(2, dtype=torch.bool))
    with pytest.raises(AugmentError, match="points"):
        augment(points[0], rotation, translation, size, torch.zeros(2, dtype=torch.long),
                torch.ones(2, dtype=torch.bool))


def test_float32_on_cpu_works():
    points, rotation, translation, size, _ = _boxes(b=3)
    out = augment(points.float(), rotation.float(), translation.float(), size.float(),
                  torch.tensor([1, 5, 2]), torch.tensor([True, False, True]),
                  AugmentConfig(scale_prob=1, pose_prob=1, cage_prob=1, noise_prob=1),
                  torch.Generator().manual_seed(1))
    assert out.points.dtype == torch.float32 and out.size.dtype == torch.float32
