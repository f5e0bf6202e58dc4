"""Tests of gpv_pose_core.training.loss_targets and gpv_pose_core.training.symmetry."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gpv_pose_core.categories import CATEGORIES, category_by_name
from gpv_pose_core.training.box_planes import FACE_NAMES, LossInputError
from gpv_pose_core.training.loss_targets import LossTargets, bin_sample_mask, build_targets
from gpv_pose_core.training.symmetry import (
    SYM_T1,
    SYM_T2,
    SYM_T3,
    canonical_symmetric_points,
    category_symmetry,
    pose_symmetric_points,
    symmetry_type,
)


def _rotation(axis: str, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _index(name: str) -> int:
    return category_by_name(name).index


def _single(points_obj, rotation, translation, size, name, handle=True) -> LossTargets:
    rotation = np.asarray(rotation, dtype=np.float64)
    points = np.asarray(points_obj, dtype=np.float64) @ rotation.T + np.asarray(translation)
    return build_targets(
        torch.tensor(points)[None],
        torch.tensor(rotation)[None],
        torch.tensor(translation, dtype=torch.float64)[None],
        torch.tensor(size, dtype=torch.float64)[None],
        torch.tensor([_index(name)]),
        torch.tensor([handle]),
    )


def test_symmetry_types_follow_supplementary_table_1():
    index = torch.tensor([c.index for c in CATEGORIES] + [_index("mug")])
    handle = torch.tensor([True] * len(CATEGORIES) + [False])
    symmetry = category_symmetry(index, handle)
    expected = [c.symmetry for c in CATEGORIES] + [category_by_name("mug").symmetry_no_handle]
    assert symmetry.tolist() == [list(v) for v in expected]
    # bottle, bowl, camera, can, laptop, mug (handle), mug (no handle)
    assert symmetry_type(symmetry).tolist() == [
        SYM_T2, SYM_T2, SYM_T1, SYM_T2, SYM_T3, SYM_T3, SYM_T2,
    ]  # fmt: skip


def test_canonical_symmetric_points_eq21():
    points = torch.tensor([[[0.1, 0.2, 0.3]]]).expand(3, 1, 3)
    kinds = torch.tensor([SYM_T1, SYM_T2, SYM_T3])
    result = canonical_symmetric_points(points, kinds)
    expected = torch.tensor([[[0.1, 0.2, 0.3]], [[-0.1, 0.2, -0.3]], [[0.1, 0.2, -0.3]]])
    torch.testing.assert_close(result, expected)


def test_canonical_points_and_face_distances_hand_computed():
    # Identity rotation, box 0.2 x 0.4 x 0.6 m at (0, 0, 1): one point at object (0.05, 0.1, 0).
    targets = _single([[0.05, 0.1, 0.0]], np.eye(3), [0.0, 0.0, 1.0], [0.2, 0.4, 0.6], "camera")
    torch.testing.assert_close(
        targets.points_canonical_m[0, 0], torch.tensor([0.05, 0.1, 0.0], dtype=torch.float64)
    )
    by_face = dict(zip(FACE_NAMES, targets.face_distance_m[0, 0].tolist(), strict=True))
    expected = {"y+": 0.1, "y-": 0.3, "x+": 0.05, "x-": 0.15, "z+": 0.3, "z-": 0.3}
    for name, value in expected.items():
        assert by_face[name] == pytest.approx(value)
    directions = dict(zip(FACE_NAMES, targets.face_direction[0].tolist(), strict=True))
    assert directions["y+"] == [0.0, 1.0, 0.0] and directions["x-"] == [-1.0, 0.0, 0.0]
    assert directions["z-"] == [0.0, 0.0, -1.0]
    assert targets.face_valid.all()


def test_targets_match_an_independent_per_sample_computation():
    rng = np.random.default_rng(0)
    batch, count = 4, 50
    rotations = np.stack(
        [_rotation("x", a) @ _rotation("y", b) for a, b in rng.uniform(-1, 1, (batch, 2))]
    )
    translations = rng.uniform(-0.2, 0.2, (batch, 3)) + [0.0, 0.0, 0.8]
    sizes = rng.uniform(0.05, 0.3, (batch, 3))
    obj = rng.uniform(-0.5, 0.5, (batch, count, 3)) * sizes[:, None]
    points = np.einsum("bij,bnj->bni", rotations, obj) + translations[:, None]
    index = torch.tensor([_index(n) for n in ("bottle", "camera", "laptop", "mug")])
    targets = build_targets(
        torch.tensor(points),
        torch.tensor(rotations),
        torch.tensor(translations),
        torch.tensor(sizes),
        index,
        torch.tensor([True, True, True, False]),
    )
    for b in range(batch):
        np.testing.assert_allclose(targets.points_canonical_m[b].numpy(), obj[b], atol=1e-12)
        for f, name in enumerate(FACE_NAMES):
            axis = "xyz".index(name[0])
            sign = 1.0 if name[1] == "+" else -1.0
            np.testing.assert_allclose(
                targets.face_direction[b, f].numpy(), sign * rotations[b][:, axis]
            )
            np.testing.assert_allclose(
                targets.face_distance_m[b, :, f].numpy(),
                sizes[b, axis] / 2 - sign * obj[b, :, axis],
                atol=1e-12,
            )
    # Symmetric reconstruction: bottle (T2) half turn about y, camera (T1) itself,
    # laptop (T3) mirrored in z, mug without handle (T2).
    flips = {0: [-1, 1, -1], 1: [1, 1, 1], 2: [1, 1, -1], 3: [-1, 1, -1]}
    for b, flip in flips.items():
        expected = np.einsum("ij,nj->ni", rotations[b], obj[b] * flip) + translations[b]
        np.testing.assert_allclose(targets.recon_target_m[b].numpy(), expected, atol=1e-12)
    mean_camera = np.array([0.088, 0.128, 0.156])  # REFERENCE §1 (stored as float32)
    residual = targets.size_residual_m[1].numpy()
    np.testing.assert_allclose(residual, sizes[1] - mean_camera, atol=1e-7)
    assert targets.y_only.tolist() == [True, False, False, True]
    # y_only samples supervise only the y faces.
    assert targets.face_valid[0].tolist() == [True, True, False, False, False, False]
    assert targets.face_valid[1].all()


def test_face_visibility_from_the_camera():
    # Box 0.2 m cube at (0, 0, 1) with identity rotation: only z- faces the camera.
    targets = _single([[0.0, 0.0, 0.0]], np.eye(3), [0.0, 0.0, 1.0], [0.2, 0.2, 0.2], "camera")
    visible = dict(zip(FACE_NAMES, targets.face_visible[0].tolist(), strict=True))
    assert visible == {"y+": False, "y-": False, "x+": False, "x-": False, "z+": False, "z-": True}
    # Moved to the right and up (camera y points down): x- and y+ (bottom in camera) visible.
    targets = _single([[0.0, 0.0, 0.0]], np.eye(3), [0.5, -0.4, 1.0], [0.2, 0.2, 0.2], "camera")
    visible = dict(zip(FACE_NAMES, targets.face_visible[0].tolist(), strict=True))
    assert visible == {"y+": True, "y-": False, "x+": False, "x-": True, "z+": False, "z-": True}


def test_pose_symmetric_points_eq25_31():
    rel = torch.tensor([[[0.1, 0.2, 0.3]]], dtype=torch.float64)
    t = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    points = rel + t.unsqueeze(1)
    r_y = torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64)
    r_z = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    for kind, flip in ((SYM_T1, [1, 1, 1]), (SYM_T2, [-1, 1, -1]), (SYM_T3, [1, 1, -1])):
        result = pose_symmetric_points(points, r_y, r_z, t, torch.tensor([kind]))
        expected = rel * torch.tensor(flip, dtype=torch.float64) + t.unsqueeze(1)
        torch.testing.assert_close(result, expected)


def test_bin_sampling_caps_every_bin():
    generator = torch.Generator().manual_seed(0)
    dense = torch.cat([torch.full((200,), 0.05), torch.linspace(0.0, 1.0, 64)])
    coords = torch.stack([dense, torch.linspace(0.0, 1.0, 264)])
    keep = bin_sample_mask(coords, num_bins=64, capacity=5, generator=generator)
    for row in range(2):
        values = coords[row].numpy()
        bins = np.clip(np.floor((values - values.min()) / np.ptp(values) * 64), 0, 63)
        for b in np.unique(bins):
            members = bins == b
            kept = int(keep[row].numpy()[members].sum())
            assert kept == min(5, int(members.sum()))
    again = bin_sample_mask(coords, 64, 5, torch.Generator().manual_seed(0))
    assert torch.equal(keep, again)
    other = bin_sample_mask(coords, 64, 5, torch.Generator().manual_seed(1))
    assert not torch.equal(keep, other)  # the dense bin's subset is random


def test_targets_keep_dtype_device_and_move():
    targets = _single([[0.0, 0.0, 0.0]], np.eye(3), [0.0, 0.0, 1.0], [0.1, 0.1, 0.1], "can")
    assert targets.points_m.dtype == torch.float64 and targets.batch_size == 1
    moved = targets.to("cpu")
    assert torch.equal(moved.face_distance_m, targets.face_distance_m)
    assert targets.pc_size_keep.shape == (1, 1, 3) and targets.pc_size_keep.all()


def test_bad_inputs_raise_loss_input_error():
    points = torch.zeros(2, 5, 3)
    good = dict(
        rotation=torch.eye(3).expand(2, 3, 3),
        translation=torch.zeros(2, 3),
        size=torch.ones(2, 3),
        category_index=torch.tensor([0, 1]),
        handle_visible=torch.tensor([True, True]),
    )
    with pytest.raises(LossInputError, match="points"):
        build_targets(torch.zeros(2, 5), **good)
    with pytest.raises(LossInputError, match="rotation"):
        build_targets(points, **{**good, "rotation": torch.eye(3)})
    with pytest.raises(LossInputError, match="category_index"):
        build_targets(points, **{**good, "category_index": torch.tensor([0, 6])})
    with pytest.raises(LossInputError, match="num_bins"):
        bin_sample_mask(torch.zeros(1, 4), num_bins=0)
