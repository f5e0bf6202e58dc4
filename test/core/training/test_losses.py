"""Tests of gpv_pose_core.training.losses: every term against hand-computed cases, symmetry,
switches."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import pytest
import torch
from torch import Tensor

from gpv_pose_core.categories import CATEGORIES, category_by_name
from gpv_pose_core.training.box_planes import FACE_AXIS, FACE_NAMES, FACE_SIGN
from gpv_pose_core.training.loss_targets import LossTargets, build_targets
from gpv_pose_core.training.losses import (
    TERM_NAMES,
    LossConfig,
    LossConfigError,
    LossInputError,
    calibrated_rotation,
    compute_losses,
    face_confidence_target,
    point_size_loss,
    point_size_score,
    rotation_confidence_loss,
    rotation_loss,
    term_weights,
)


class FakeOutput(NamedTuple):
    """Same fields as network.GPVOutput (contract 1)."""

    rot_y: Tensor
    rot_x: Tensor
    conf_y: Tensor
    conf_x: Tensor
    translation: Tensor
    size_residual: Tensor
    recon: Tensor
    face_normal: Tensor
    face_distance: Tensor
    face_confidence: Tensor


def _rot(axis: str, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _scene(
    names: list[str],
    count: int = 64,
    seed: int = 0,
    handle: list[bool] | None = None,
    surface: bool = False,
) -> LossTargets:
    """Boxes of the categories' mean sizes, randomly posed in front of the camera."""
    rng = np.random.default_rng(seed)
    rotations, translations, sizes, points = [], [], [], []
    for _ in names:
        a, b, c = rng.uniform(-1.0, 1.0, 3)
        rotation = _rot("x", a) @ _rot("y", b) @ _rot("z", c)
        translation = np.array([*rng.uniform(-0.15, 0.15, 2), rng.uniform(0.6, 0.9)])
        size = rng.uniform(0.08, 0.3, 3)
        obj = rng.uniform(-0.5, 0.5, (count, 3)) * size
        if surface:  # points on the camera-facing side of the box
            obj[:, 2] = -size[2] / 2
        rotations.append(rotation)
        translations.append(translation)
        sizes.append(size)
        points.append(obj @ rotation.T + translation)
    return build_targets(
        torch.tensor(np.stack(points)),
        torch.tensor(np.stack(rotations)),
        torch.tensor(np.stack(translations)),
        torch.tensor(np.stack(sizes)),
        torch.tensor([category_by_name(n).index for n in names]),
        torch.tensor(handle if handle is not None else [True] * len(names)),
        generator=torch.Generator().manual_seed(seed),
    )


def _perfect(targets: LossTargets, **changes: Tensor) -> FakeOutput:
    batch, count = targets.points_m.shape[:2]
    fields = dict(
        rot_y=targets.rotation[:, :, 1].clone(),
        rot_x=targets.rotation[:, :, 0].clone(),
        conf_y=torch.ones(batch, dtype=targets.points_m.dtype),
        conf_x=torch.ones(batch, dtype=targets.points_m.dtype),
        translation=targets.translation_m.clone(),
        size_residual=targets.size_residual_m.clone(),
        recon=targets.recon_target_m.clone(),
        face_normal=targets.face_direction.unsqueeze(1).expand(batch, count, 6, 3).clone(),
        face_distance=targets.face_distance_m.clone(),
        face_confidence=torch.ones(batch, count, 6, dtype=targets.points_m.dtype),
    )
    fields.update(changes)
    return FakeOutput(**fields)


ALL = [c.name for c in CATEGORIES]


def test_every_term_is_zero_at_ground_truth():
    targets = _scene(ALL + ["mug"], handle=[True] * 6 + [False])
    losses = compute_losses(_perfect(targets), targets)
    assert set(losses) == set(TERM_NAMES) | {"total"}
    for name, value in losses.items():
        assert float(value) == pytest.approx(0.0, abs=1e-9), name


def test_rotation_terms_hand_computed():
    # GT identity; predicted r_y = z axis, r_x exact, camera (not symmetric) and bottle.
    targets = _scene(["camera", "bottle"], count=8)
    eye = torch.eye(3, dtype=torch.float64).expand(2, 3, 3).clone()
    targets = build_targets(
        targets.points_m, eye, targets.translation_m, targets.size_m,
        targets.category_index, targets.handle_visible,
    )  # fmt: skip
    rot_y = torch.tensor([[0.0, 0.0, 1.0]] * 2, dtype=torch.float64)
    rot_x = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    # y: |(0,0,1) - (0,1,0)| mean = 2/3 for both; x: camera exact, bottle ignored.
    assert float(rotation_loss(rot_y, rot_x, targets)) == pytest.approx(2.0 / 3.0)
    conf = torch.tensor([0.5, 0.25], dtype=torch.float64)
    value = rotation_confidence_loss(rot_y, rot_x, conf, conf, targets, k1=13.7)
    # y targets exp(-13.7 * 2); x target of the camera exp(0) = 1 (bottle's x ignored).
    target_y = math.exp(-13.7 * 2.0)
    expected = (abs(0.5 - target_y) + abs(0.25 - target_y)) / 2 + abs(0.5 - 1.0)
    assert float(value) == pytest.approx(expected)


def test_translation_size_recon_hand_computed():
    targets = _scene(["camera", "laptop"], count=16)
    shift = torch.tensor([[0.01, -0.02, 0.03], [0.0, 0.0, 0.06]], dtype=torch.float64)
    output = _perfect(
        targets,
        translation=targets.translation_m + shift,
        size_residual=targets.size_residual_m - 0.03,
        recon=targets.points_m.clone(),  # not mirrored
    )
    losses = compute_losses(output, targets)
    assert float(losses["trans"]) == pytest.approx(0.12 / 6)
    assert float(losses["size"]) == pytest.approx(0.03)
    # Camera (T1): recon target is the input; laptop (T3): P - G(P) = R (0, 0, 2 z_obj).
    mirrored_gap = targets.rotation[1] @ torch.stack(
        [torch.zeros(16), torch.zeros(16), 2 * targets.points_canonical_m[1, :, 2]]
    ).to(torch.float64)
    expected = mirrored_gap.abs().sum() / (2 * 16 * 3)
    assert float(losses["recon"]) == pytest.approx(float(expected))


def test_bottle_rotated_about_y_gives_zero_rotation_losses():
    targets = _scene(["bottle", "can", "bowl", "mug"], handle=[True, True, True, False])
    turn = torch.tensor(_rot("y", 1.1), dtype=torch.float64)
    turned = targets.rotation @ turn  # same y axis, other x and z
    output = _perfect(
        targets,
        rot_x=turned[:, :, 0],
        face_normal=targets.face_direction.unsqueeze(1).expand(-1, 64, -1, -1).clone(),
    )
    losses = compute_losses(output, targets)
    for name in ("rot", "rot_conf", "pc_match", "recon_consistency", "bb_rot", "bb_trans"):
        assert float(losses[name]) == pytest.approx(0.0, abs=1e-9), name
    # The same turn on a camera is a real error.
    camera = _scene(["camera"])
    turned = camera.rotation @ turn
    losses = compute_losses(_perfect(camera, rot_x=turned[:, :, 0]), camera)
    assert float(losses["rot"]) > 0.1 and float(losses["pc_match"]) > 0.01


def test_laptop_reflection_target_and_consistency():
    targets = _scene(["laptop", "mug"], count=32)
    # The predicted reconstruction equal to the mirrored points: zero recon and consistency
    # also when the predicted z axis is flipped (same mirror plane) via a flipped x axis.
    flipped_x = -targets.rotation[:, :, 0]
    output = _perfect(targets, rot_x=flipped_x)
    losses = compute_losses(output, targets)
    assert float(losses["recon"]) == pytest.approx(0.0, abs=1e-12)
    assert float(losses["recon_consistency"]) == pytest.approx(0.0, abs=1e-9)
    assert float(losses["rot"]) > 0.5  # the flip itself is still a rotation error


def test_face_confidence_target_eq6():
    targets = _scene(["camera"], count=4)
    off = 0.01
    distance = targets.face_distance_m + off
    normal = targets.face_direction.unsqueeze(1).expand(1, 4, 6, 3)
    squared = face_confidence_target(normal, distance, targets, k2=1 / 303.5, squared=True)
    plain = face_confidence_target(normal, distance, targets, k2=1 / 303.5, squared=False)
    torch.testing.assert_close(squared, torch.full_like(squared, math.exp(-303.5 * off**2)))
    torch.testing.assert_close(plain, torch.full_like(plain, math.exp(-303.5 * off)))
    output = _perfect(targets, face_distance=distance)
    losses = compute_losses(output, targets)
    assert float(losses["face_dis"]) == pytest.approx(off)
    assert float(losses["face_conf"]) == pytest.approx(1.0 - math.exp(-303.5 * off**2))


def test_face_terms_skip_xz_faces_of_symmetric_objects():
    targets = _scene(["bottle"], count=8)
    normal = targets.face_direction.unsqueeze(1).expand(1, 8, 6, 3).clone()
    normal[:, :, 2:] = 0.0  # x and z faces wrong: ignored for a bottle
    losses = compute_losses(_perfect(targets, face_normal=normal), targets)
    assert float(losses["face_dir"]) == pytest.approx(0.0)
    normal[:, :, 0] = normal[:, :, 1]  # y+ predicted as y-: |2 r_y| on one face out of six
    losses = compute_losses(_perfect(targets, face_normal=normal), targets)
    expected = float((2 * targets.rotation[0, :, 1]).abs().mean()) / 6
    assert float(losses["face_dir"]) == pytest.approx(expected)


def test_box_consistency_hand_computed_translation_shift():
    targets = _scene(["camera"], count=128)
    delta = 0.004
    shift = delta * targets.rotation[:, :, 0]  # along the object x axis
    losses = compute_losses(_perfect(targets, translation=targets.translation_m + shift), targets)
    # mu_x+ = s_x/2 - delta, mu_x- = s_x/2 + delta: |mu+ - mu-| = 2 delta over 3 pairs;
    # bb_size: the two x faces are off by delta each, over 6 faces.
    assert float(losses["bb_trans"]) == pytest.approx(2 * delta / 3, rel=1e-6)
    assert float(losses["bb_size"]) == pytest.approx(2 * delta / 6, rel=1e-6)
    assert float(losses["bb_rot"]) == pytest.approx(0.0, abs=1e-9)
    # pc_match: R^T (p - t - shift) - p_c = -(delta, 0, 0) for every point.
    assert float(losses["pc_match"]) == pytest.approx(delta / 3, rel=1e-6)


def test_box_rotation_consistency_against_numpy():
    targets = _scene(["camera"], count=64)
    tilt = targets.rotation[0] @ torch.tensor(_rot("z", 0.05), dtype=torch.float64)
    output = _perfect(targets, rot_x=tilt[None, :, 0], rot_y=tilt[None, :, 1])
    losses = compute_losses(output, targets)
    gt = targets.rotation[0].numpy()
    pred = tilt.numpy()
    per_face = [
        np.abs(FACE_SIGN[i] * pred[:, FACE_AXIS[i]] - FACE_SIGN[i] * gt[:, FACE_AXIS[i]]).mean()
        for i in range(len(FACE_NAMES))
    ]
    assert float(losses["bb_rot"]) == pytest.approx(sum(per_face) / 6, rel=1e-6)


def test_point_size_score_eq9_11_by_hand():
    coords = torch.tensor([[[0.0], [0.1], [0.2]]], dtype=torch.float64)  # (1, 3, 1)
    keep = torch.ones(1, 3, 1, dtype=torch.bool)
    s = 0.15
    alpha = np.array([1.0, 1.0, -1.0])
    f_p = math.exp(0.5 / 3 * (alpha + 1).sum())
    f_d = (alpha * np.exp(-10.0 * (s - np.array([0.0, 0.1, 0.2])) ** 2)).sum()
    expected = min(1.0, 1.0 / 3 * f_p * f_d)
    score = point_size_score(coords, torch.tensor([[s]], dtype=torch.float64), keep, softness_m=0)
    assert float(score) == pytest.approx(expected)
    # All points inside: the score is capped at 1.
    inside = point_size_score(coords, torch.tensor([[0.3]], dtype=torch.float64), keep)  # soft
    assert float(inside) == 1.0
    # The relaxed step: alpha = tanh((s - p) / softness).
    soft_alpha = np.tanh((s - np.array([0.0, 0.1, 0.2])) / 0.05)
    soft_fp = math.exp(0.5 / 3 * (soft_alpha + 1).sum())
    soft_fd = (soft_alpha * np.exp(-10.0 * (s - np.array([0.0, 0.1, 0.2])) ** 2)).sum()
    half = torch.tensor([[s]], dtype=torch.float64)
    soft = point_size_score(coords, half, keep, softness_m=0.05)
    assert float(soft) == pytest.approx(min(1.0, soft_fp * soft_fd / 3))
    # Points left out by the bin sampling do not count.
    partial = torch.tensor([[[True], [True], [False]]])
    alpha2 = np.array([1.0, 1.0])
    f_p2 = math.exp(0.5 / 2 * (alpha2 + 1).sum())
    f_d2 = np.exp(-10.0 * (s - np.array([0.0, 0.1])) ** 2).sum()
    score2 = point_size_score(
        coords, torch.tensor([[s]], dtype=torch.float64), partial, softness_m=0
    )
    assert float(score2) == pytest.approx(min(1.0, f_p2 * f_d2 / 2))


def test_point_size_loss_pushes_a_too_small_box_outwards():
    targets = _scene(["camera", "laptop"], count=400, surface=True)
    visible_positive = targets.face_visible[:, [2, 0, 4]]
    assert visible_positive.any()
    small = targets.size_residual_m - 0.6 * targets.size_m  # 40 % of the true size
    for softness, grow in ((0.002, True), (0.0, False)):
        residual = small.clone().requires_grad_()
        size = residual + targets.mean_size_m
        loss = point_size_loss(
            targets.rotation, targets.translation_m, size, targets, softness_m=softness
        )
        assert float(loss.detach()) > 0.05
        loss.backward()
        grad = residual.grad
        assert (grad[~visible_positive] == 0).all()  # hidden faces are switched off
        # The relaxed step says "grow"; the paper's hard step only has the shrinking kernel.
        assert bool((grad[visible_positive] < 0).all()) is grow, softness
        at_gt = point_size_loss(
            targets.rotation, targets.translation_m, targets.size_m, targets, softness_m=softness
        )
        assert float(at_gt) == 0.0


def test_calibrated_rotation_matches_geometry_and_paper_split():
    geometry = pytest.importorskip("gpv_pose_core.geometry")
    generator = torch.Generator().manual_seed(3)
    rot_y = torch.nn.functional.normalize(torch.randn(16, 3, generator=generator), dim=1)
    rot_x = torch.nn.functional.normalize(torch.randn(16, 3, generator=generator), dim=1)
    conf_y = torch.rand(16, generator=generator)
    conf_x = torch.rand(16, generator=generator)
    ours = calibrated_rotation(rot_y, rot_x, conf_y, conf_x)
    theirs = geometry.calibrate_rotation(rot_y, rot_x, conf_y, conf_x, torch.zeros(16).bool())
    torch.testing.assert_close(ours, theirs, atol=1e-5, rtol=1e-5)
    # Paper Eq. 3 split: y turned by c_x / (c_x + c_y) * (theta - pi / 2).
    theta = torch.acos((rot_x * rot_y).sum(1))
    turn_y = torch.acos((ours[:, :, 1] * rot_y).sum(1).clamp(-1, 1))
    torch.testing.assert_close(
        turn_y, (conf_x / (conf_x + conf_y) * (theta - math.pi / 2)).abs(), atol=1e-4, rtol=0
    )
    eye = torch.eye(3).expand(16, 3, 3)
    torch.testing.assert_close(ours.transpose(1, 2) @ ours, eye, atol=1e-5, rtol=0)
    kept = calibrated_rotation(rot_y, rot_x, conf_y, torch.zeros(16))
    torch.testing.assert_close(kept[:, :, 1], rot_y, atol=1e-6, rtol=0)


def test_gradients_are_finite_for_random_and_degenerate_outputs():
    targets = _scene(ALL, count=32)
    generator = torch.Generator().manual_seed(1)
    batch = 6

    def leaf(*shape: int, scale: float = 1.0) -> Tensor:
        values = scale * torch.randn(*shape, generator=generator, dtype=torch.float64)
        return values.requires_grad_()

    random = _perfect(
        targets,
        rot_y=leaf(batch, 3), rot_x=leaf(batch, 3),
        conf_y=leaf(batch).sigmoid(), conf_x=leaf(batch).sigmoid(),
        translation=leaf(batch, 3, scale=0.1), size_residual=leaf(batch, 3, scale=0.02),
        recon=leaf(batch, 32, 3, scale=0.1),
        face_normal=torch.nn.functional.normalize(leaf(batch, 32, 6, 3), dim=-1),
        face_distance=leaf(batch, 32, 6, scale=0.05),
        face_confidence=leaf(batch, 32, 6).sigmoid(),
    )  # fmt: skip
    zero = torch.zeros(batch, 3, dtype=torch.float64)
    degenerate = _perfect(
        targets,
        rot_y=zero.clone().requires_grad_(),
        rot_x=zero.clone().requires_grad_(),
        conf_y=torch.zeros(batch, dtype=torch.float64, requires_grad=True),
        conf_x=torch.zeros(batch, dtype=torch.float64, requires_grad=True),
        face_normal=torch.zeros(batch, 32, 6, 3, dtype=torch.float64, requires_grad=True),
        face_distance=torch.zeros(batch, 32, 6, dtype=torch.float64, requires_grad=True),
        face_confidence=torch.zeros(batch, 32, 6, dtype=torch.float64, requires_grad=True),
        size_residual=(-targets.mean_size_m).clone().requires_grad_(),  # zero size
    )
    parallel = _perfect(targets, rot_x=targets.rotation[:, :, 1].clone().requires_grad_())
    for output in (random, degenerate, parallel):
        losses = compute_losses(output, targets)
        for name, value in losses.items():
            assert torch.isfinite(value), name
        losses["total"].backward()
        for name, field in output._asdict().items():
            if field.is_leaf and field.grad is not None:
                assert torch.isfinite(field.grad).all(), name
    identical = build_targets(
        torch.full((1, 16, 3), 0.5, dtype=torch.float64), torch.eye(3, dtype=torch.float64)[None],
        torch.zeros(1, 3, dtype=torch.float64), torch.ones(1, 3, dtype=torch.float64) * 0.1,
        torch.tensor([2]), torch.tensor([True]),
    )  # fmt: skip
    losses = compute_losses(_perfect(identical), identical)
    assert all(torch.isfinite(v) for v in losses.values())


def test_total_is_the_weighted_sum_and_switches_remove_terms():
    targets = _scene(ALL, count=32, seed=2)
    generator = torch.Generator().manual_seed(5)
    output = _perfect(
        targets,
        translation=targets.translation_m + 0.01,
        face_distance=targets.face_distance_m
        + 0.01 * torch.randn(6, 32, 6, generator=generator, dtype=torch.float64),
        rot_x=targets.rotation[:, :, 0] + 0.05,
        conf_y=torch.full((6,), 0.7, dtype=torch.float64),
        recon=targets.recon_target_m + 0.002,
        size_residual=targets.size_residual_m - 0.3 * targets.size_m,
    )
    config = LossConfig()
    losses = compute_losses(output, targets, config)
    for name in ("rot", "trans", "face_dis", "face_conf", "recon", "bb_trans", "pc_match"):
        assert float(losses[name]) > 0, name
    weights = {
        "rot": 8.0, "rot_conf": 1.0, "trans": 8.0, "size": 8.0, "recon": 1.0,
        "recon_consistency": 1.0, "face_dir": 8.0, "face_dis": 8.0, "face_conf": 1.0,
        "bb_rot": 1.0, "bb_trans": 1.0, "bb_size": 1.0, "pc_match": 1.0, "pc_size": 1.0,
    }  # fmt: skip
    expected = sum(weights[k] * float(losses[k]) for k in weights)
    assert float(losses["total"]) == pytest.approx(expected)
    assert term_weights(config) == pytest.approx(weights)

    switches = {
        "use_rot_conf": {"rot_conf"},
        "use_recon": {"recon", "recon_consistency"},
        "use_face": {"face_dir", "face_dis", "face_conf"},
        "use_bb": {"bb_rot", "bb_trans", "bb_size"},
        "use_bb_rot": {"bb_rot"},
        "use_bb_trans": {"bb_trans"},
        "use_bb_size": {"bb_size"},
        "use_pc": {"pc_match", "pc_size"},
        "use_pc_match": {"pc_match"},
        "use_pc_size": {"pc_size"},
        "use_sym_recon": {"recon_consistency"},
    }
    for switch, removed in switches.items():
        ablated = compute_losses(output, targets, LossConfig.from_dict({switch: False}))
        assert set(ablated) == set(losses) - removed, switch
        kept = sum(weights[k] * float(ablated[k]) for k in ablated if k != "total")
        assert float(ablated["total"]) == pytest.approx(kept), switch
    plain = compute_losses(output, targets, LossConfig(use_sym_recon=False))
    expected_plain = float((output.recon - targets.points_m).abs().mean())
    assert float(plain["recon"]) == pytest.approx(expected_plain)


def test_loss_config_from_dict():
    config = LossConfig.from_dict({"lambda_basic": 4, "k1": 10.0, "use_pc_size": False})
    assert config.lambda_basic == 4.0 and config.k1 == 10.0 and not config.use_pc_size
    assert LossConfig.from_dict(config.to_dict()) == config
    assert LossConfig.from_dict(None) == LossConfig()
    defaults = LossConfig()
    paper = [defaults.lambda_1, defaults.lambda_2, defaults.lambda_3, defaults.lambda_4,
             defaults.lambda_5, defaults.lambda_6, defaults.lambda_7, defaults.lambda_8,
             defaults.lambda_basic, defaults.lambda_bb, defaults.lambda_pc]  # fmt: skip
    assert paper == [1 / 8, 1 / 8, 1 / 8, 1, 1, 1, 1, 1, 8, 1, 1]
    assert (defaults.k1, defaults.k2, defaults.k_s, defaults.k_n, defaults.k_p) == (
        13.7, 1 / 303.5, 10.0, 0.5, 1.0,
    )  # fmt: skip
    with pytest.raises(LossConfigError, match="unknown loss option"):
        LossConfig.from_dict({"lambda_9": 1.0})
    with pytest.raises(LossConfigError, match="true or false"):
        LossConfig.from_dict({"use_bb": "yes"})
    with pytest.raises(LossConfigError, match=">= 0"):
        LossConfig.from_dict({"k1": -1.0})
    with pytest.raises(LossConfigError, match="mapping"):
        LossConfig.from_dict([("k1", 1.0)])  # type: ignore[arg-type]


def test_bfloat16_outputs_with_float32_targets_stay_finite():
    targets = _float(_scene(ALL, count=32, seed=4))
    output = _perfect(targets)
    noisy = FakeOutput(
        *(
            (field + 0.01 * torch.randn_like(field)).bfloat16().requires_grad_()
            for field in output
        )
    )
    losses = compute_losses(noisy, targets)
    assert all(torch.isfinite(v) for v in losses.values())
    losses["total"].backward()
    assert all(torch.isfinite(field.grad).all() for field in noisy if field.grad is not None)


def test_output_shape_mismatch_raises():
    targets = _scene(["camera"], count=8)
    bad = _perfect(targets, face_distance=torch.zeros(1, 8, 5, dtype=torch.float64))
    with pytest.raises(LossInputError, match="face_distance"):
        compute_losses(bad, targets)


def test_with_the_real_network_forward_and_backward():
    network_module = pytest.importorskip("gpv_pose_core.model.network")
    torch.manual_seed(0)
    targets = _scene(["camera", "mug"], count=128)
    net = network_module.GPVNet().train()
    points = targets.points_m.float()
    output = net(points, targets.category_index)
    losses = compute_losses(output, _float(targets))
    assert torch.isfinite(losses["total"])
    losses["total"].backward()
    grads = [p.grad for p in net.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


def _float(targets: LossTargets) -> LossTargets:
    return LossTargets(
        **{
            name: (value.float() if value.is_floating_point() else value)
            for name, value in targets.__dict__.items()
        }
    )


def test_gradient_descent_on_the_outputs_returns_to_ground_truth():
    """All terms pull the same way: Adam on perturbed outputs reduces every term and the pose
    error, so the objective has no conflicting terms at ground truth."""
    torch.manual_seed(0)
    targets = _scene(ALL + ["mug"], count=48, handle=[True] * 6 + [False])
    truth = _perfect(targets)
    params = {
        name: (value + 0.05 * torch.randn_like(value)).detach().requires_grad_()
        for name, value in truth._asdict().items()
    }
    optimiser = torch.optim.Adam(params.values(), lr=5e-3)

    def current() -> FakeOutput:
        p = dict(params)
        for name in ("rot_y", "rot_x", "face_normal"):
            p[name] = torch.nn.functional.normalize(p[name], dim=-1)
        for name in ("conf_y", "conf_x", "face_confidence"):
            p[name] = p[name].clamp(0.0, 1.0)
        return FakeOutput(**p)

    with torch.no_grad():
        first = compute_losses(current(), targets)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny tensors: threads only contend on a shared machine
    try:
        for _ in range(120):
            losses = compute_losses(current(), targets)
            optimiser.zero_grad()
            losses["total"].backward()
            optimiser.step()
    finally:
        torch.set_num_threads(threads)
    with torch.no_grad():
        last = compute_losses(current(), targets)
    for name in first:
        assert float(last[name]) < 0.25 * float(first[name]) + 1e-6, name
    error = (params["translation"] - truth.translation).detach().abs().max()
    assert float(error) < 0.25 * 0.05 * 3  # well inside the initial perturbation
