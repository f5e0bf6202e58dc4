"""Pose recovery (gpv_pose_core.geometry) against independent computations (scipy, numpy)."""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from gpv_pose_core.categories import CATEGORIES, mean_sizes_m
from gpv_pose_core.geometry import (
    GeometryError,
    RecoveredPose,
    average_pose_samples,
    calibrate_axes,
    calibrate_rotation,
    recover_pose,
    symmetric_y_only,
)


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0))


def _assert_proper(R: torch.Tensor, atol: float = 1e-5) -> None:
    R64 = R.double().numpy()
    eye = np.broadcast_to(np.eye(3), R64.shape)
    np.testing.assert_allclose(R64 @ np.swapaxes(R64, -1, -2), eye, atol=atol)
    np.testing.assert_allclose(np.linalg.det(R64), 1.0, atol=atol)
    assert np.all(np.isfinite(R64))


def _pair_with_angle(R: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """y = R[:,1] and x at angle theta from y inside the plane of R[:,0], R[:,1]."""
    y = R[:, :, 1]
    x = np.cos(theta)[:, None] * y + np.sin(theta)[:, None] * R[:, :, 0]
    return y, x


def _reference(y, x, c_y, c_x, y_only):
    """Per-object numpy/scipy version of paper Eq. 2-3 and the authors' y-first matrix."""
    out = []
    for yi, xi, cyi, cxi, sym in zip(y, x, c_y, c_x, y_only, strict=True):
        yi = yi / np.linalg.norm(yi)
        xi = xi / np.linalg.norm(xi)
        cxi = 0.0 if sym else cxi
        k = np.cross(yi, xi)
        k /= np.linalg.norm(k)
        excess = math.acos(float(np.clip(yi @ xi, -1, 1))) - math.pi / 2
        ty = cxi / (cxi + cyi) * excess
        tx = cyi / (cxi + cyi) * excess
        y2 = Rotation.from_rotvec(k * ty).apply(yi)
        x2 = Rotation.from_rotvec(-k * tx).apply(xi)
        z = np.cross(x2, y2)
        z /= np.linalg.norm(z)
        out.append(np.stack([np.cross(y2, z), y2, z], axis=1))
    return np.stack(out)


def test_exact_axes_give_back_the_rotation() -> None:
    R = Rotation.random(64, random_state=1).as_matrix()
    conf = torch.rand(64, generator=torch.Generator().manual_seed(0))
    got = calibrate_rotation(
        torch.from_numpy(R[:, :, 1]), torch.from_numpy(R[:, :, 0]), conf.double(), conf.double()
    )
    assert got.dtype == torch.float64
    np.testing.assert_allclose(got.numpy(), R, atol=1e-10)


def test_random_inputs_give_proper_rotations_matching_a_per_object_reference() -> None:
    gen = torch.Generator().manual_seed(3)
    y = torch.randn(200, 3, generator=gen, dtype=torch.float64)
    x = torch.randn(200, 3, generator=gen, dtype=torch.float64)
    c_y = torch.rand(200, generator=gen, dtype=torch.float64) + 0.01
    c_x = torch.rand(200, generator=gen, dtype=torch.float64) + 0.01
    y_only = torch.rand(200, generator=gen) < 0.3
    got = calibrate_rotation(y, x, c_y, c_x, y_only)
    _assert_proper(got, atol=1e-10)
    want = _reference(y.numpy(), x.numpy(), c_y.numpy(), c_x.numpy(), y_only.numpy())
    np.testing.assert_allclose(got.numpy(), want, atol=1e-9)


def test_calibrated_axes_are_perpendicular_and_stay_in_the_plane() -> None:
    gen = torch.Generator().manual_seed(5)
    y = torch.randn(100, 3, generator=gen)
    x = torch.randn(100, 3, generator=gen)
    c = torch.rand(100, 2, generator=gen)
    y2, x2 = calibrate_axes(y, x, c[:, 0], c[:, 1])
    np.testing.assert_allclose((y2 * x2).sum(-1).numpy(), 0.0, atol=1e-6)
    np.testing.assert_allclose(torch.linalg.vector_norm(y2, dim=-1).numpy(), 1.0, atol=1e-6)
    normal = np.cross(y.numpy(), x.numpy())
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    np.testing.assert_allclose((normal * y2.numpy()).sum(-1), 0.0, atol=1e-5)
    np.testing.assert_allclose((normal * x2.numpy()).sum(-1), 0.0, atol=1e-5)


@pytest.mark.parametrize("theta_deg", [60.0, 80.0, 100.0, 130.0])
def test_the_more_confident_axis_moves_less_in_proportion(theta_deg: float) -> None:
    R = Rotation.random(8, random_state=7).as_matrix()
    theta = np.full(8, math.radians(theta_deg))
    y, x = _pair_with_angle(R, theta)
    c_y = np.array([0.9, 0.9, 0.6, 0.2, 0.99, 0.5, 0.7, 0.1])
    c_x = np.array([0.1, 0.3, 0.6, 0.8, 0.01, 0.5, 0.7, 0.9])
    y2, x2 = calibrate_axes(*(torch.from_numpy(a) for a in (y, x, c_y, c_x)))
    moved_y = _angle(y2.numpy(), y)
    moved_x = _angle(x2.numpy(), x)
    excess = abs(math.radians(theta_deg) - math.pi / 2)
    np.testing.assert_allclose(moved_y, c_x / (c_x + c_y) * excess, atol=1e-9)
    np.testing.assert_allclose(moved_x, c_y / (c_x + c_y) * excess, atol=1e-9)
    more_confident_y = c_y > c_x
    assert np.all(moved_y[more_confident_y] < moved_x[more_confident_y])
    equal = c_y == c_x
    np.testing.assert_allclose(moved_y[equal], excess / 2, atol=1e-9)
    np.testing.assert_allclose(moved_x[equal], excess / 2, atol=1e-9)


def test_symmetric_rule_keeps_the_predicted_y_axis() -> None:
    R = Rotation.random(6, random_state=11).as_matrix()
    y, x = _pair_with_angle(R, np.radians([70.0, 85.0, 95.0, 120.0, 50.0, 91.0]))
    y = y * 2.5  # length must not matter
    c = torch.full((6,), 0.5, dtype=torch.float64)
    y_only = torch.tensor([True, True, True, False, False, False])
    got = calibrate_rotation(torch.from_numpy(y), torch.from_numpy(x), c, c, y_only).numpy()
    y_unit = y / np.linalg.norm(y, axis=1, keepdims=True)
    np.testing.assert_allclose(got[:3, :, 1], y_unit[:3], atol=1e-12)
    assert np.all(_angle(got[3:, :, 1], y_unit[3:]) > 1e-3)
    # The x column is the predicted x made perpendicular to y inside their plane.
    x_perp = x - (x * y_unit).sum(1, keepdims=True) * y_unit
    x_perp /= np.linalg.norm(x_perp, axis=1, keepdims=True)
    np.testing.assert_allclose(got[:3, :, 0], x_perp[:3], atol=1e-12)


def test_symmetric_categories_come_from_the_category_table() -> None:
    index = torch.arange(6)
    want = [c.symmetry[0] == 1 for c in CATEGORIES]
    assert symmetric_y_only(index).tolist() == want
    names = [c.name for c, w in zip(CATEGORIES, want, strict=True) if w]
    assert names == ["bottle", "bowl", "can"]


def _degenerate_cases() -> dict[str, tuple[list[float], list[float], float, float, bool]]:
    return {
        "parallel": ([0, 1, 0], [0, 1, 0], 0.5, 0.5, False),
        "antiparallel": ([0, 0, 1], [0, 0, -1], 0.3, 0.8, False),
        "parallel symmetric": ([1, 1, 0], [2, 2, 0], 0.5, 0.5, True),
        "nearly parallel": ([0, 1, 0], [1e-9, 1, 0], 0.5, 0.5, False),
        "zero confidences": ([0, 1, 0.2], [1, 0.3, 0], 0.0, 0.0, False),
        "zero confidences symmetric": ([0, 1, 0.2], [1, 0.3, 0], 0.0, 0.0, True),
        "zero y": ([0, 0, 0], [0, 0, 1], 0.5, 0.5, False),
        "zero x": ([0, 0, 1], [0, 0, 0], 0.5, 0.5, False),
        "both zero": ([0, 0, 0], [0, 0, 0], 0.5, 0.5, False),
        "nan": ([math.nan, 1, 0], [1, 0, math.inf], math.nan, -1.0, False),
    }


@pytest.mark.parametrize("name", list(_degenerate_cases()))
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_degenerate_inputs_still_give_proper_rotations(name: str, dtype: torch.dtype) -> None:
    y, x, c_y, c_x, sym = _degenerate_cases()[name]
    R = calibrate_rotation(
        torch.tensor([y], dtype=dtype),
        torch.tensor([x], dtype=dtype),
        torch.tensor([c_y], dtype=dtype),
        torch.tensor([c_x], dtype=dtype),
        torch.tensor([sym]),
    )
    _assert_proper(R, atol=1e-5)
    y_np = np.asarray(y, dtype=np.float64)
    if sym and np.linalg.norm(y_np) > 0:
        np.testing.assert_allclose(R[0, :, 1].double().numpy(), y_np / np.linalg.norm(y_np), 1e-6)


def test_zero_prediction_gives_identity_and_zero_confidence_splits_evenly() -> None:
    zeros = torch.zeros(1, 3)
    R = calibrate_rotation(zeros, zeros, torch.zeros(1), torch.zeros(1))
    np.testing.assert_allclose(R[0].numpy(), np.eye(3), atol=1e-7)
    R0 = Rotation.random(1, random_state=2).as_matrix()
    y, x = _pair_with_angle(R0, np.radians([110.0]))
    y2, x2 = calibrate_axes(
        torch.from_numpy(y), torch.from_numpy(x), torch.zeros(1).double(), torch.zeros(1).double()
    )
    np.testing.assert_allclose(_angle(y2.numpy(), y), math.radians(10.0), atol=1e-9)
    np.testing.assert_allclose(_angle(x2.numpy(), x), math.radians(10.0), atol=1e-9)


def test_antiparallel_split_follows_the_confidences() -> None:
    y = torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64)
    x = -y
    y2, x2 = calibrate_axes(y, x, torch.tensor([0.75]).double(), torch.tensor([0.25]).double())
    # theta = pi, excess = pi/2: y turns by 0.25 * 90 deg, x by 0.75 * 90 deg.
    np.testing.assert_allclose(_angle(y2.numpy(), y.numpy()), math.radians(22.5), atol=1e-9)
    np.testing.assert_allclose(_angle(x2.numpy(), x.numpy()), math.radians(67.5), atol=1e-9)


def test_bf16_and_half_inputs_are_promoted() -> None:
    R = Rotation.random(4, random_state=4).as_matrix()
    y = torch.from_numpy(R[:, :, 1]).to(torch.bfloat16)
    x = torch.from_numpy(R[:, :, 0]).to(torch.float16)
    out = calibrate_rotation(y, x, torch.ones(4), torch.ones(4))
    assert out.dtype == torch.float32
    _assert_proper(out)


def test_shape_errors() -> None:
    with pytest.raises(GeometryError, match=r"\(B, 3\)"):
        calibrate_rotation(torch.zeros(2, 3), torch.zeros(2, 4), torch.zeros(2), torch.zeros(2))
    with pytest.raises(GeometryError, match="conf_y"):
        calibrate_rotation(torch.zeros(2, 3), torch.zeros(2, 3), torch.zeros(3), torch.zeros(2))
    with pytest.raises(GeometryError, match="y_only"):
        calibrate_rotation(
            torch.zeros(2, 3), torch.zeros(2, 3), torch.zeros(2), torch.zeros(2), torch.zeros(3)
        )


_PoseLike = namedtuple(
    "_PoseLike", ["rot_y", "rot_x", "conf_y", "conf_x", "translation", "size_residual"]
)


def _pose_output(rot_y, rot_x, conf_y, conf_x, translation, size_residual):
    """The six fields recover_pose reads (PoseOutput and GPVOutput both have them)."""
    return _PoseLike(rot_y, rot_x, conf_y, conf_x, translation, size_residual)


def test_recover_pose_translation_size_and_symmetry() -> None:
    R = Rotation.random(6, random_state=9).as_matrix()
    y, x = _pair_with_angle(R, np.radians([100.0] * 6))
    residual = np.linspace(-0.02, 0.03, 18).reshape(6, 3)
    translation = np.arange(18, dtype=np.float64).reshape(6, 3) / 10
    index = torch.arange(6)
    out = _pose_output(
        torch.from_numpy(y),
        torch.from_numpy(x),
        torch.full((6,), 0.5, dtype=torch.float64),
        torch.full((6,), 0.5, dtype=torch.float64),
        torch.from_numpy(translation),
        torch.from_numpy(residual),
    )
    pose = recover_pose(out, index, torch.from_numpy(mean_sizes_m()))
    assert isinstance(pose, RecoveredPose)
    np.testing.assert_allclose(pose.translation.numpy(), translation)
    np.testing.assert_allclose(pose.size.numpy(), residual + mean_sizes_m(), atol=1e-7)
    _assert_proper(pose.rotation, atol=1e-10)
    y_unit = y / np.linalg.norm(y, axis=1, keepdims=True)
    kept = _angle(pose.rotation.numpy()[:, :, 1], y_unit) < 1e-9
    assert kept.tolist() == [c.symmetry[0] == 1 for c in CATEGORIES]
    # Explicit y_only overrides the category rule.
    pose_all = recover_pose(
        out, index, torch.from_numpy(mean_sizes_m()), torch.ones(6, dtype=torch.bool)
    )
    np.testing.assert_allclose(pose_all.rotation.numpy()[:, :, 1], y_unit, atol=1e-12)
    with pytest.raises(GeometryError, match="category_index"):
        recover_pose(out, torch.tensor([0, 1, 2, 3, 4, 6]), torch.from_numpy(mean_sizes_m()))


def test_recover_pose_never_returns_a_non_positive_size() -> None:
    from gpv_pose_core.geometry import MIN_SIZE_M

    y = torch.tensor([[0.0, 1.0, 0.0]] * 2)
    x = torch.tensor([[1.0, 0.0, 0.0]] * 2)
    conf = torch.full((2,), 0.5)
    # Residuals of minus one metre: far below every mean size.
    out = _pose_output(y, x, conf, conf, torch.zeros(2, 3), torch.full((2, 3), -1.0))
    pose = recover_pose(out, torch.tensor([0, 4]), torch.from_numpy(mean_sizes_m()))
    np.testing.assert_allclose(pose.size.numpy(), MIN_SIZE_M)


def test_calibration_reproduces_the_authors_rotation_code() -> None:
    """Golden rotations of the authors' own calibration (their public ``get_vertical_rot_vec``
    then ``get_rot_mat_y_first``, float64; symmetric cases with their x confidence zeroed),
    produced once outside this repository."""
    import json
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "data" / "authors_rotation_golden.json"
    cases = json.loads(path.read_text())["cases"]
    rot_y = torch.tensor([c["rot_y"] for c in cases], dtype=torch.float64)
    rot_x = torch.tensor([c["rot_x"] for c in cases], dtype=torch.float64)
    conf_y = torch.tensor([c["conf_y"] for c in cases], dtype=torch.float64)
    conf_x = torch.tensor([c["conf_x"] for c in cases], dtype=torch.float64)
    y_only = torch.tensor([c["y_only"] for c in cases])
    want = torch.tensor([c["rotation"] for c in cases], dtype=torch.float64)
    assert 0 < int(y_only.sum()) < len(cases)
    got = calibrate_rotation(rot_y, rot_x, conf_y, conf_x, y_only)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-7)



def _recovered(rotation: np.ndarray, t: np.ndarray, size: np.ndarray) -> RecoveredPose:
    return RecoveredPose(torch.as_tensor(rotation), torch.as_tensor(t), torch.as_tensor(size))


def test_averaged_rotations_are_the_chordal_mean() -> None:
    # Three estimates per object around random rotations: the result is scipy's chordal mean
    # of the three (computed independently); translations and sizes are the means.
    rng = np.random.default_rng(3)
    centre = Rotation.random(4, random_state=4)
    estimates = np.stack([
        (centre * Rotation.from_rotvec(rng.normal(size=(4, 3)) * 0.3)).as_matrix()
        for _ in range(3)], axis=1)  # (4, 3, 3, 3)
    t = rng.normal(size=(4, 3, 3))
    size = rng.uniform(0.05, 0.3, size=(4, 3, 3))
    out = average_pose_samples(
        _recovered(estimates.reshape(12, 3, 3), t.reshape(12, 3), size.reshape(12, 3)),
        samples=3, y_only=torch.zeros(4, dtype=torch.bool))
    expected = np.stack([Rotation.from_matrix(e).mean().as_matrix() for e in estimates])
    np.testing.assert_allclose(out.rotation.numpy(), expected, atol=1e-9)
    _assert_proper(out.rotation)
    np.testing.assert_allclose(out.translation.numpy(), t.mean(axis=1), atol=1e-12)
    np.testing.assert_allclose(out.size.numpy(), size.mean(axis=1), atol=1e-12)


def test_symmetric_objects_average_their_y_axes_only() -> None:
    # Two estimates whose y axes lie +-10 degrees about the true y and whose (arbitrary) x
    # axes differ by 90 degrees about y: the mean keeps the true y and the first estimate's x.
    base = Rotation.random(1, random_state=5)
    tilt = Rotation.from_rotvec([[0.0, 0.0, np.radians(10.0)]])
    spin = Rotation.from_rotvec([[0.0, np.pi / 2, 0.0]])
    first = (base * tilt).as_matrix()[0]
    second = (base * tilt.inv() * spin).as_matrix()[0]
    out = average_pose_samples(
        _recovered(np.stack([first, second]), np.zeros((2, 3)), np.ones((2, 3))),
        samples=2, y_only=torch.tensor([True]))
    rotation = out.rotation.numpy()[0]
    np.testing.assert_allclose(rotation[:, 1], base.as_matrix()[0][:, 1], atol=1e-9)
    x_expected = first[:, 0] - (first[:, 0] @ rotation[:, 1]) * rotation[:, 1]
    np.testing.assert_allclose(rotation[:, 0], x_expected / np.linalg.norm(x_expected),
                               atol=1e-9)
    _assert_proper(out.rotation)


def test_averaging_one_sample_changes_nothing_and_checks_its_inputs() -> None:
    R = Rotation.random(3, random_state=8).as_matrix()
    pose = _recovered(R, np.zeros((3, 3)), np.ones((3, 3)))
    assert average_pose_samples(pose, 1, torch.zeros(3, dtype=torch.bool)) is pose
    for bad in (0, 2):
        with pytest.raises(GeometryError, match="samples must be >= 1 and divide"):
            average_pose_samples(pose, bad, torch.zeros(3, dtype=torch.bool))
    with pytest.raises(GeometryError, match="y_only must be"):
        average_pose_samples(pose, 3, torch.zeros(3, dtype=torch.bool))
