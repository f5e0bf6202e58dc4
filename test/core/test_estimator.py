"""PoseEstimator end to end on analytic scenes, bad inputs, batching and checkpoints."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from analytic_scene import (  # noqa: E402
    AnalyticObject,
    render_scene,
    rotation_about,
    rotation_angle_deg,
)
from threadpoolctl import threadpool_info  # noqa: E402

import gpv_pose_core.estimator as estimator_module  # noqa: E402
from gpv_pose_core.categories import category_by_id, is_rotationally_symmetric  # noqa: E402
from gpv_pose_core.estimator import (  # noqa: E402
    EstimatorInputError,
    FrameResult,
    ObjectPose,
    PoseEstimator,
    resolve_precision,
)
from gpv_pose_core.model.checkpoints import CheckpointError, save_checkpoint  # noqa: E402
from gpv_pose_core.model.network import GPVNet  # noqa: E402
from gpv_pose_core.refinement.axis import AxisRefinement  # noqa: E402
from gpv_pose_core.refinement.box import BoxRefinement, refine_box  # noqa: E402
from gpv_pose_core.refinement.faces import FaceRefinement  # noqa: E402
from gpv_pose_core.refinement.handle import HandleRefinement  # noqa: E402
from gpv_pose_core.refinement.heading import HeadingRefinement  # noqa: E402
from gpv_pose_core.refinement.laptop import LaptopRefinement  # noqa: E402
from gpv_pose_core.refinement.up import UpRefinement  # noqa: E402
from gpv_pose_core.sampling import (  # noqa: E402
    category_outlier_band_m,
    label_pixel_groups,
    sample_point_sets_from_pixels,
)

HEIGHT, WIDTH = 240, 320
K = np.array([[295.5, 0.0, 161.3], [0.0, 295.1, 122.1], [0.0, 0.0, 1.0]])
# Fixed head outputs: a known rotation (axes exactly perpendicular), confidences, offsets.
R_FIXED = rotation_about([0.3, 1.0, -0.2], 0.7)
CONF_LOGITS = (2.0, -1.0)  # conf_y = sigmoid(2), conf_x = sigmoid(-1)
T_BIAS = np.array([0.01, -0.02, 0.03])
S_RESIDUAL = np.array([0.004, -0.006, 0.008])


def _fixed_network(
    rot_y: np.ndarray,
    rot_x: np.ndarray,
    t_bias: np.ndarray = T_BIAS,
    s_residual: np.ndarray = S_RESIDUAL,
) -> GPVNet:
    """A GPVNet whose last layers ignore their input: the pose heads output their biases."""
    torch.manual_seed(0)
    net = GPVNet()
    heads = net.posenet
    with torch.no_grad():
        for head in (heads.rot_green, heads.rot_red, heads.ts):
            head.conv4.weight.zero_()
        heads.rot_green.conv4.bias.copy_(torch.tensor([CONF_LOGITS[0], *rot_y]))
        heads.rot_red.conv4.bias.copy_(torch.tensor([CONF_LOGITS[1], *rot_x]))
        heads.ts.conv4.bias.copy_(torch.tensor([*t_bias, *s_residual]))
    return net.eval()


@pytest.fixture(scope="module")
def fixed_net() -> GPVNet:
    return _fixed_network(R_FIXED[:, 1], R_FIXED[:, 0])


@pytest.fixture(scope="module")
def random_net() -> GPVNet:
    torch.manual_seed(1)
    return GPVNet().eval()


def _scene_objects() -> list[AnalyticObject]:
    return [
        AnalyticObject(
            "box",
            3001,
            rotation_about([0, 1, 0], 0.5),
            np.array([-0.15, 0.0, 0.8]),
            np.array([0.09, 0.13, 0.16]),
        ),
        AnalyticObject(
            "cylinder",
            4002,
            rotation_about([1, 0, 0], -0.4),
            np.array([0.12, 0.05, 0.9]),
            np.array([0.07, 0.15, 0.07]),
        ),
        AnalyticObject(
            "box",
            5001,
            rotation_about([1, 0, 0], 0.3),
            np.array([0.0, -0.12, 1.2]),
            np.array([0.3, 0.02, 0.25]),
        ),
    ]


@pytest.fixture(scope="module")
def scene():
    return render_scene(_scene_objects(), K, HEIGHT, WIDTH)


def _visible_points(depth_m: np.ndarray, mask: np.ndarray) -> np.ndarray:
    v, u = np.nonzero(mask & (depth_m > 0))
    z = depth_m[v, u].astype(np.float64)
    return np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)


@pytest.mark.parametrize(("depth_kind", "num_points"), [("metres", 1028), ("millimetres", 128)])
def test_end_to_end_recovers_the_fixed_pose(
    fixed_net: GPVNet, scene, depth_kind: str, num_points: int
) -> None:
    # the network's regression alone: the box and laptop refinements and the camera's up check
    # have their own tests (the flat box 5001 is a laptop, which the laptop refinement would
    # turn onto its plane; the up network reads the camera 3001's points)
    est = PoseEstimator(fixed_net, precision="fp32", seed=0, num_points=num_points,
                        refine_box=False, refine_laptop=False, refine_up=False)
    depth = scene.depth_m if depth_kind == "metres" else scene.depth_mm
    result = est.estimate_frame(depth, scene.labels, K)
    assert isinstance(result, FrameResult)
    assert result.skipped == []
    assert [p.instance_label for p in result.poses] == [3001, 4002, 5001]
    for pose in result.poses:
        assert isinstance(pose, ObjectPose)
        mask = scene.labels == pose.instance_label
        category = category_by_id(pose.instance_label // 1000)
        assert pose.category == category.name and pose.category_id == category.id
        assert pose.rotation.shape == (3, 3) and pose.rotation.dtype == np.float64
        np.testing.assert_allclose(pose.rotation, R_FIXED, atol=1e-5)
        visible = _visible_points(scene.depth_m, mask)
        # The input is a uniform sample of the visible points: its mean lies within 5 standard
        # errors of theirs (plus 1 mm for millimetre rounding).
        tolerance = 5 * visible.std(axis=0) / np.sqrt(num_points) + 1e-3
        error = np.abs(pose.translation - (visible.mean(axis=0) + T_BIAS))
        assert np.all(error <= tolerance), (error, tolerance)
        np.testing.assert_allclose(
            pose.size, np.asarray(category.mean_size_m) + S_RESIDUAL, atol=1e-6
        )
        assert pose.conf_y == pytest.approx(1 / (1 + np.exp(-CONF_LOGITS[0])), abs=1e-6)
        assert pose.conf_x == pytest.approx(1 / (1 + np.exp(-CONF_LOGITS[1])), abs=1e-6)
        assert pose.num_points == int(mask.sum())
        np.testing.assert_allclose(pose.matrix()[:3, 3], pose.translation)
    assert set(result.timings_ms) == {"sampling", "network", "total"}
    assert all(v >= 0 for v in result.timings_ms.values())
    assert result.timings_ms["total"] >= result.timings_ms["network"]
    if num_points == 1028:
        return
    # estimate() returns the same poses (deterministic with a seed).
    again = est.estimate(depth, scene.labels, K)
    for a, b in zip(again, result.poses, strict=True):
        np.testing.assert_array_equal(a.translation, b.translation)


def test_symmetric_category_keeps_predicted_y(scene) -> None:
    # Axes 100 degrees apart: the can (symmetric) keeps r_y; the camera splits the correction.
    y = R_FIXED[:, 1]
    x = np.cos(np.radians(100)) * y + np.sin(np.radians(100)) * R_FIXED[:, 0]
    est = PoseEstimator(_fixed_network(y, x), precision="fp32", seed=0, num_points=128,
                        refine_up=False)
    poses = {p.instance_label: p for p in est.estimate(scene.depth_m, scene.labels, K)}
    np.testing.assert_allclose(poses[4002].rotation[:, 1], y, atol=1e-5)
    angle = np.degrees(np.arccos(np.clip(poses[3001].rotation[:, 1] @ y, -1, 1)))
    c_y, c_x = 1 / (1 + np.exp(-2.0)), 1 / (1 + np.exp(1.0))
    assert angle == pytest.approx(c_x / (c_x + c_y) * 10.0, abs=1e-3)


def _labels_with(scene, *extra: tuple[slice, slice, int]) -> np.ndarray:
    labels = scene.labels.copy()
    for rows, cols, value in extra:
        labels[rows, cols] = value
    return labels


def test_bad_objects_are_skipped_with_reasons(fixed_net: GPVNet, scene) -> None:
    est = PoseEstimator(fixed_net, precision="fp32", seed=0, num_points=128)
    labels = _labels_with(
        scene,
        (slice(0, 4), slice(0, 5), 2001),  # 20 pixels: too small
        (slice(200, 230), slice(5, 35), 9001),  # unknown category 9
        (slice(200, 230), slice(280, 310), 6001),  # mug label on pixels without depth
    )
    depth = scene.depth_m.copy()
    depth[0:4, 0:5] = 0.7
    depth[200:230, 280:310] = 0.0
    nan_mask = labels == 5001
    depth[nan_mask] = np.nan  # the laptop loses all its depth
    result = est.estimate_frame(depth, labels, K)
    assert [p.instance_label for p in result.poses] == [3001, 4002]
    reasons = {s.instance_label: (s.category_id, s.reason) for s in result.skipped}
    assert sorted(reasons) == [2001, 5001, 6001, 9001]
    assert reasons[2001][0] == 2 and "only 20 of the mask's 20 pixels" in reasons[2001][1]
    assert reasons[9001][0] == 9 and "category id 9" in reasons[9001][1]
    assert "only 0 of" in reasons[6001][1]
    assert "valid depth" in reasons[5001][1]


def test_all_zero_depth_and_empty_frames(fixed_net: GPVNet, scene) -> None:
    est = PoseEstimator(fixed_net, precision="fp32", num_points=128)
    result = est.estimate_frame(np.zeros((HEIGHT, WIDTH), np.uint16), scene.labels, K)
    assert result.poses == [] and len(result.skipped) == 3
    assert all("valid depth" in s.reason for s in result.skipped)
    empty = est.estimate_frame(scene.depth_m, np.zeros((HEIGHT, WIDTH), np.int32), K)
    assert empty.poses == [] and empty.skipped == []
    assert set(empty.timings_ms) == {"sampling", "network", "total"}


def test_max_objects_keeps_the_largest(fixed_net: GPVNet, scene) -> None:
    est = PoseEstimator(fixed_net, precision="fp32", seed=0, num_points=128, max_objects=2)
    result = est.estimate_frame(scene.depth_m, scene.labels, K)
    sizes = {label: int((scene.labels == label).sum()) for label in (3001, 4002, 5001)}
    smallest = min(sizes, key=sizes.get)
    assert sorted(p.instance_label for p in result.poses) == sorted(set(sizes) - {smallest})
    assert [s.instance_label for s in result.skipped] == [smallest]
    assert "max_objects=2" in result.skipped[0].reason


@pytest.mark.parametrize(
    ("depth", "instances", "K_bad", "match"),
    [
        (
            (HEIGHT, WIDTH),
            (120, 160),
            None,
            r"depth is \(240, 320\) but instances is \(120, 160\)",
        ),
        ((HEIGHT, WIDTH, 1), (HEIGHT, WIDTH), None, "depth must be a 2-D"),
        ((HEIGHT, WIDTH), (HEIGHT, WIDTH, 3), None, "instances must be a 2-D"),
        ((HEIGHT, WIDTH), "float", None, "integer label image"),
        ((HEIGHT, WIDTH), (HEIGHT, WIDTH), np.zeros((3, 3)), "focal"),
        ((HEIGHT, WIDTH), (HEIGHT, WIDTH), np.eye(2), "3x3"),
    ],
)
def test_frame_level_errors(fixed_net: GPVNet, depth, instances, K_bad, match) -> None:
    est = PoseEstimator(fixed_net, precision="fp32", num_points=128)
    depth_img = np.ones(depth, dtype=np.float32)
    if instances == "float":
        labels = np.zeros((HEIGHT, WIDTH), dtype=np.float32)
    else:
        labels = np.zeros(instances, dtype=np.int32)
    with pytest.raises(EstimatorInputError, match=match):
        est.estimate_frame(depth_img, labels, K if K_bad is None else K_bad)


def test_constructor_errors(fixed_net: GPVNet) -> None:
    with pytest.raises(EstimatorInputError, match="precision"):
        PoseEstimator(fixed_net, precision="fp8")  # type: ignore[arg-type]
    with pytest.raises(EstimatorInputError, match="forward_pose"):
        PoseEstimator(torch.nn.Linear(2, 2))
    with pytest.raises(EstimatorInputError, match="seed"):
        PoseEstimator(fixed_net, seed=-1)
    for bad in (0, 17, True, 2.5):
        with pytest.raises(EstimatorInputError, match="samples must be an int in 1..16"):
            PoseEstimator(fixed_net, samples=bad)  # type: ignore[arg-type]


def test_batch_equals_one_by_one(random_net: GPVNet, scene) -> None:
    est = PoseEstimator(random_net, precision="fp32", seed=7, num_points=128)
    together = est.estimate_frame(scene.depth_m, scene.labels, K).poses
    assert len(together) == 3
    for pose in together:
        alone_labels = np.where(scene.labels == pose.instance_label, scene.labels, 0)
        (alone,) = est.estimate(scene.depth_m, alone_labels, K)
        np.testing.assert_allclose(alone.rotation, pose.rotation, atol=1e-4)
        np.testing.assert_allclose(alone.translation, pose.translation, atol=1e-5)
        np.testing.assert_allclose(alone.size, pose.size, atol=1e-5)
        assert alone.conf_y == pytest.approx(pose.conf_y, abs=1e-5)


def test_estimate_points_batch_equals_single(random_net: GPVNet) -> None:
    est = PoseEstimator(random_net, precision="fp32", seed=3)
    gen = torch.Generator().manual_seed(0)
    points = torch.randn(3, 128, 3, generator=gen) * 0.05 + torch.tensor([0.0, 0.0, 0.9])
    index = np.array([0, 2, 5])
    batch = est.estimate_points(points.numpy(), index)
    assert batch.rotation.shape == (3, 3, 3) and batch.translation.shape == (3, 3)
    for i in range(3):
        single = est.estimate_points(points[i : i + 1], index[i : i + 1])
        np.testing.assert_allclose(single.rotation[0], batch.rotation[i], atol=1e-4)
        np.testing.assert_allclose(single.translation[0], batch.translation[i], atol=1e-5)
        np.testing.assert_allclose(single.size[0], batch.size[i], atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(batch.rotation), 1.0, atol=1e-5)
    with pytest.raises(EstimatorInputError, match=r"\(B, N, 3\)"):
        est.estimate_points(np.zeros((2, 10)), np.zeros(2, dtype=int))
    with pytest.raises(EstimatorInputError, match="0..5"):
        est.estimate_points(points, np.array([0, 1, 6]))
    assert est.estimate_points(np.zeros((0, 128, 3), np.float32), np.zeros(0, int)).size.shape == (
        0,
        3,
    )


def test_seed_does_not_touch_the_global_generator(random_net: GPVNet) -> None:
    est = PoseEstimator(random_net, precision="fp32", seed=3)
    points = torch.randn(1, 128, 3) * 0.05 + torch.tensor([0.0, 0.0, 0.9])
    torch.manual_seed(123)
    expected_next = torch.rand(1)
    torch.manual_seed(123)
    est.estimate_points(points, np.array([1]))
    assert torch.equal(torch.rand(1), expected_next)


def test_bf16_runs_and_stays_close_to_fp32(fixed_net: GPVNet, scene) -> None:
    fp32 = PoseEstimator(fixed_net, precision="fp32", seed=0, num_points=128)
    bf16 = PoseEstimator(fixed_net, precision="bf16", seed=0, num_points=128)
    assert bf16.precision == "bf16"
    for a, b in zip(
        fp32.estimate(scene.depth_m, scene.labels, K),
        bf16.estimate(scene.depth_m, scene.labels, K),
        strict=True,
    ):
        np.testing.assert_allclose(b.rotation, a.rotation, atol=2e-2)
        np.testing.assert_allclose(b.translation, a.translation, atol=2e-3)
        np.testing.assert_allclose(np.linalg.det(b.rotation), 1.0, atol=1e-5)


def test_precision_auto_follows_the_hardware(monkeypatch) -> None:
    from gpv_pose_core import estimator
    from gpv_pose_core.model.hardware import cpu_supports_amx_bf16, isa_level
    from gpv_pose_core.model.ops import gcn3d_kernels, isa

    native = gcn3d_kernels.native_kernels() is not None
    if cpu_supports_amx_bf16():
        want = "bf16"
    elif isa_level().name in ("avx2", "avx512") and native:
        want = "int8"
    else:
        want = "fp32"
    assert resolve_precision("auto", torch.device("cpu")) == want
    for precision in ("fp32", "bf16", "int8"):
        assert resolve_precision(precision, torch.device("cpu")) == precision
    # mocked CPUs: AMX -> bf16; AVX2 or AVX-512 without AMX -> int8; anything else -> fp32
    levels = {level.name: level for level in isa.LEVELS}
    monkeypatch.setattr(estimator, "cpu_supports_amx_bf16", lambda: False)
    for name, expected in (("avx2", "int8"), ("avx512", "int8"), ("generic", "fp32")):
        monkeypatch.setattr(estimator, "isa_level", lambda name=name: levels[name])
        got = resolve_precision("auto", torch.device("cpu"))
        assert got == (expected if native else "fp32"), name
    monkeypatch.setattr(estimator, "cpu_supports_amx_bf16", lambda: True)
    assert resolve_precision("auto", torch.device("cpu")) == "bf16"
    with pytest.raises(EstimatorInputError, match="int8"):
        resolve_precision("fp16", torch.device("cpu"))


def test_from_checkpoint(tmp_path: Path, fixed_net: GPVNet, scene, monkeypatch) -> None:
    path = save_checkpoint(tmp_path / "m.safetensors", fixed_net, {"trained_on": "nothing"})
    est = PoseEstimator.from_checkpoint(path, precision="fp32", seed=0, num_points=128,
                                        refine_up=False)  # (the first pose is a camera's)
    assert est.checkpoint_metadata["trained_on"] == "nothing"
    (pose, *_) = est.estimate(scene.depth_m, scene.labels, K)
    np.testing.assert_allclose(pose.rotation, R_FIXED, atol=1e-5)
    from gpv_pose_core.model import checkpoints

    monkeypatch.setattr(checkpoints, "WEIGHTS_DIR", tmp_path / "models")
    with pytest.raises(CheckpointError, match="'default' is not in this install.*pass a"):
        PoseEstimator.from_checkpoint()
    with pytest.raises(CheckpointError, match="'fast' is not in this install"):
        PoseEstimator.from_checkpoint("fast")
    # by name: the packaged file of that name, with its own point count
    (tmp_path / "models").mkdir()
    save_checkpoint(tmp_path / "models" / checkpoints.PACKAGED_MODELS["fast"], fixed_net,
                    {"num_points_train": 200, "trained_on": "fast"})
    save_checkpoint(tmp_path / "models" / checkpoints.PACKAGED_MODELS["default"], fixed_net,
                    {"num_points_train": 1028, "trained_on": "default"})
    fast = PoseEstimator.from_checkpoint("fast", precision="fp32")
    assert (fast.num_points, fast.checkpoint_metadata["trained_on"]) == (200, "fast")
    default = PoseEstimator.from_checkpoint(precision="fp32")
    assert (default.num_points, default.checkpoint_metadata["trained_on"]) == (1028, "default")
    assert PoseEstimator.from_checkpoint("default").num_points == 1028


def test_background_through_a_loose_mask_is_ignored(fixed_net: GPVNet) -> None:
    objects = [o for o in _scene_objects() if o.label == 4002]
    walled = render_scene(objects, K, HEIGHT, WIDTH, background_depth_m=2.5)
    mask = walled.labels == 4002
    loose = mask.copy()
    for shift in range(1, 4):  # dilate by 3 pixels: a ring of wall pixels joins the mask
        loose[shift:, :] |= mask[:-shift, :]
        loose[:-shift, :] |= mask[shift:, :]
        loose[:, shift:] |= mask[:, :-shift]
        loose[:, :-shift] |= mask[:, shift:]
    ring = int(loose.sum() - mask.sum())
    assert ring > 0.2 * mask.sum()
    labels = np.where(loose, 4002, 0).astype(np.int32)
    est = PoseEstimator(fixed_net, precision="fp32", seed=0, num_points=128)
    (pose,) = est.estimate(walled.depth_mm, labels, K)
    assert pose.num_points == int(mask.sum())  # exactly the wall pixels were dropped
    visible = _visible_points(walled.depth_m, mask)
    tolerance = 5 * visible.std(axis=0) / np.sqrt(128) + 1e-3
    assert np.all(np.abs(pose.translation - (visible.mean(axis=0) + T_BIAS)) <= tolerance)


def test_from_checkpoint_uses_the_training_point_count(tmp_path):
    from gpv_pose_core.estimator import PoseEstimator
    from gpv_pose_core.model.checkpoints import save_checkpoint
    from gpv_pose_core.model.network import GPVNet

    trained = save_checkpoint(tmp_path / "m256.safetensors", GPVNet(),
                              {"num_points_train": 256})
    plain = save_checkpoint(tmp_path / "plain.safetensors", GPVNet())
    assert PoseEstimator.from_checkpoint(trained).num_points == 256
    assert PoseEstimator.from_checkpoint(trained, num_points=512).num_points == 512
    assert PoseEstimator.from_checkpoint(plain).num_points == 1028


def test_seeded_calls_from_threads_at_once_equal_calls_one_after_another(
    random_net: GPVNet, scene
) -> None:
    """The node's workers share one estimator: concurrent seeded calls must not disturb each
    other's random draws (each call draws on a generator of its own)."""
    import threading

    est = PoseEstimator(random_net, precision="fp32", seed=5, num_points=128)
    want = est.estimate_frame(scene.depth_m, scene.labels, K).poses
    results: list[list] = [[] for _ in range(3)]
    start = threading.Barrier(3)

    def work(i: int) -> None:
        start.wait()
        for _ in range(4):
            results[i].append(est.estimate_frame(scene.depth_m, scene.labels, K).poses)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for got in (poses for per_thread in results for poses in per_thread):
        assert [p.instance_label for p in got] == [p.instance_label for p in want]
        for a, b in zip(got, want, strict=True):
            np.testing.assert_array_equal(a.rotation, b.rotation)
            np.testing.assert_array_equal(a.translation, b.translation)
            np.testing.assert_array_equal(a.size, b.size)


def test_warm_up_runs_the_network_and_changes_no_result(random_net: GPVNet, scene) -> None:
    from gpv_pose_core.model.ops import gcn3d_kernels

    est = PoseEstimator(random_net, precision="fp32", seed=3, num_points=128)
    want = est.estimate_frame(scene.depth_m, scene.labels, K).poses
    state = torch.get_rng_state()
    seconds = est.warm_up(objects=3)
    assert seconds > 0.0
    assert torch.equal(torch.get_rng_state(), state)  # the caller's random state is untouched
    got = est.estimate_frame(scene.depth_m, scene.labels, K).poses
    assert [p.instance_label for p in got] == [p.instance_label for p in want]
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a.rotation, b.rotation)
        np.testing.assert_array_equal(a.translation, b.translation)
    if gcn3d_kernels.native_kernels() is not None:
        assert gcn3d_kernels.native_kernels_status() == "ready"
    unseeded = PoseEstimator(random_net, precision="fp32", num_points=128)
    state = torch.get_rng_state()
    unseeded.warm_up()
    assert torch.equal(torch.get_rng_state(), state)


def test_samples_average_the_estimates_of_independent_draws(random_net: GPVNet, scene) -> None:
    # The frame's poses with samples=3 against an independent computation: the same three
    # draws per object (sampling module, the estimator's seeding), their nine poses from
    # estimate_points in one batch (the same pooling draw), averaged with scipy (chordal mean;
    # the can, symmetric about y, by its mean y axis) and numpy.
    from scipy.spatial.transform import Rotation

    # the network's boxes (refine_box=False), headings and up axes (refine_heading=False,
    # refine_up=False): the comparison is with estimate_points
    est = PoseEstimator(random_net, precision="fp32", seed=7, num_points=128, samples=3,
                        refine_box=False, refine_heading=False, refine_up=False)
    result = est.estimate_frame(scene.depth_m, scene.labels, K)
    assert [p.instance_label for p in result.poses] == [3001, 4002, 5001]
    groups = label_pixel_groups(scene.labels)
    clouds, categories = [], []
    for pose in result.poses:
        sets, count = sample_point_sets_from_pixels(
            scene.depth_m.reshape(-1), groups[pose.instance_label], WIDTH, K, num_points=128,
            sets=3, rng=np.random.default_rng((7, pose.instance_label)),
            outlier_min_band_m=category_outlier_band_m(pose.category_id))
        assert count == pose.num_points
        clouds.append(sets)
        categories += [pose.category_id - 1] * 3
    single = PoseEstimator(random_net, precision="fp32", seed=7, num_points=128)
    each = single.estimate_points(np.concatenate(clouds), np.array(categories))
    for i, pose in enumerate(result.poses):
        rotations = each.rotation[3 * i : 3 * i + 3]
        if pose.category == "can":
            y = rotations[:, :, 1].mean(axis=0)
            y /= np.linalg.norm(y)
            np.testing.assert_allclose(pose.rotation[:, 1], y, atol=1e-5)
        else:
            mean = Rotation.from_matrix(rotations).mean().as_matrix()
            np.testing.assert_allclose(pose.rotation, mean, atol=1e-5)
        np.testing.assert_allclose(np.linalg.det(pose.rotation), 1.0, atol=1e-6)
        np.testing.assert_allclose(pose.translation, each.translation[3 * i : 3 * i + 3].mean(0),
                                   atol=1e-6)
        np.testing.assert_allclose(pose.size, each.size[3 * i : 3 * i + 3].mean(0), atol=1e-6)
        assert pose.conf_y == pytest.approx(each.conf_y[3 * i : 3 * i + 3].mean(), abs=1e-6)
    # one draw: the estimates of the draws differ, so the average is not just the first
    first = PoseEstimator(random_net, precision="fp32", seed=7, num_points=128)
    alone = first.estimate_frame(scene.depth_m, scene.labels, K).poses
    assert any(np.abs(a.translation - b.translation).max() > 1e-7
               for a, b in zip(alone, result.poses, strict=True))


def test_box_refinement_moves_the_box_toward_the_truth() -> None:
    # One camera (a box) whose rotation the fixed network gets right; its centre 7 mm and its
    # size 6-10 % per axis off. The refined box is nearer the truth on every count.
    truth_size = np.asarray(category_by_id(3).mean_size_m) * np.array([1.1, 0.92, 1.06])
    truth_t = np.array([0.03, -0.02, 0.7])
    one = render_scene([AnalyticObject("box", 3001, R_FIXED, truth_t, truth_size)], K,
                       HEIGHT, WIDTH)
    visible = _visible_points(one.depth_m, one.labels == 3001)
    t_bias = truth_t - visible.mean(axis=0) + np.array([0.004, -0.003, 0.005])
    net = _fixed_network(R_FIXED[:, 1], R_FIXED[:, 0], t_bias, np.zeros(3))
    off = PoseEstimator(net, precision="fp32", seed=0, refine_box=False)
    on = PoseEstimator(net, precision="fp32", seed=0)
    [raw] = off.estimate(one.depth_m, one.labels, K)
    [refined] = on.estimate(one.depth_m, one.labels, K)
    np.testing.assert_array_equal(refined.rotation, raw.rotation)
    size_error_raw = np.abs(raw.size - truth_size)
    size_error = np.abs(refined.size - truth_size)
    assert np.all(size_error < 0.7 * size_error_raw), (size_error, size_error_raw)
    t_error_raw = np.linalg.norm(raw.translation - truth_t)
    assert np.linalg.norm(refined.translation - truth_t) < 0.7 * t_error_raw


@pytest.mark.parametrize(("cloud_points", "draws"), [(1, 1), (128, 1), (129, 2), (1024, 8)])
def test_box_refinement_in_the_frame_is_refine_box_on_the_sampled_points(
    random_net: GPVNet, scene, cloud_points: int, draws: int
) -> None:
    # Settings that take every point and barely clip, so every object is refined and the result
    # depends on every point; the expectation recomputed from the network's boxes
    # (refine_box=False) and the same draws (sampling module): the network's one draw of 128
    # points, then more from the same generator up to cloud_points.
    settings = BoxRefinement(outlier_margin=1e6, max_outlier_fraction=1.0, max_change=1.0,
                             cloud_points=cloud_points)
    # (the camera's face, the laptop's and the bottle's and can's axis refinements and the
    # heading and up checks off: their rotations stay the network's, their draws the box's)
    on = PoseEstimator(random_net, precision="fp32", seed=7, num_points=128,
                       refine_box=settings, refine_faces=False, refine_laptop=False,
                       refine_axis=False, refine_heading=False, refine_up=False)
    off = PoseEstimator(random_net, precision="fp32", seed=7, num_points=128, refine_box=False,
                        refine_faces=False, refine_laptop=False, refine_axis=False,
                        refine_heading=False, refine_up=False)
    assert off.box_refinement is None and on.box_refinement == settings
    groups = label_pixel_groups(scene.labels)
    raw = off.estimate(scene.depth_m, scene.labels, K)
    refined = on.estimate(scene.depth_m, scene.labels, K)
    for a, b in zip(raw, refined, strict=True):
        points, _ = sample_point_sets_from_pixels(
            scene.depth_m.reshape(-1), groups[a.instance_label], WIDTH, K, num_points=128,
            sets=draws, rng=np.random.default_rng((7, a.instance_label)),
            outlier_min_band_m=category_outlier_band_m(a.category_id))
        expected = refine_box(points.reshape(-1, 3), a.rotation, a.translation, a.size,
                              is_rotationally_symmetric(a.category_id), settings)
        assert expected.applied
        np.testing.assert_allclose(b.translation, expected.translation_m, atol=1e-12)
        np.testing.assert_allclose(b.size, expected.size_m, atol=1e-12)
        np.testing.assert_array_equal(b.rotation, a.rotation)
        assert np.abs(b.size - a.size).max() > 1e-6  # it did move
        if draws > 1:  # the extra draws changed the result
            one = refine_box(points[0], a.rotation, a.translation, a.size,
                             is_rotationally_symmetric(a.category_id), settings)
            assert np.abs(one.size_m - b.size).max() > 1e-6
    # estimate_points is the network alone, whatever refine_box says
    cloud = np.random.default_rng(0).normal(size=(1, 128, 3)) * 0.03 + [0.0, 0.0, 0.6]
    for field in ("translation", "size"):
        np.testing.assert_array_equal(getattr(on.estimate_points(cloud, np.array([2])), field),
                                      getattr(off.estimate_points(cloud, np.array([2])), field))
    with pytest.raises(EstimatorInputError, match="refine_box"):
        PoseEstimator(random_net, refine_box="yes")  # type: ignore[arg-type]


def test_the_refinement_draws_leave_the_network_draws_alone(random_net: GPVNet, scene) -> None:
    # The network sees the same points with or without the refinement's extra draws, so the
    # rotations (never refined) are bit-identical, with one draw or three.
    for samples in (1, 3):
        more = PoseEstimator(random_net, precision="fp32", seed=3, num_points=128,
                             samples=samples, refine_box=BoxRefinement(cloud_points=2048))
        off = PoseEstimator(random_net, precision="fp32", seed=3, num_points=128,
                            samples=samples, refine_box=False)
        assert more._refine_sets == 16 - samples and off._refine_sets == 0
        a = off.estimate(scene.depth_m, scene.labels, K)
        b = more.estimate(scene.depth_m, scene.labels, K)
        assert len(a) == len(b) > 0
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x.rotation, y.rotation)
            assert x.num_points == y.num_points
    # a 1028-point model already holds more than the default 1024 points: no extra draws
    assert PoseEstimator(random_net, num_points=1028)._refine_sets == 0
    assert PoseEstimator(random_net, num_points=256)._refine_sets == 3
    assert PoseEstimator(random_net, num_points=256, samples=3)._refine_sets == 1
    # follows the settings when they are changed on the estimator (as gpv-pose bench does)
    est = PoseEstimator(random_net, num_points=128)
    est.box_refinement = None
    assert est._refine_sets == 0
    est.box_refinement = BoxRefinement(cloud_points=512)
    assert est._refine_sets == 3


def _analytic_mug(rotation: np.ndarray, centre: np.ndarray) -> list[AnalyticObject]:
    """A mug of the canonical frame (y up, handle toward +x): a cylinder of radius 5 cm, 9 cm
    high, and a box handle 6 mm thick reaching 2.2 cm beyond it, both labelled 6001."""
    radius, height, reach = 0.05, 0.09, 0.022
    handle_centre = centre + rotation @ np.array([radius + reach / 2 - 0.002, 0.0, 0.0])
    return [
        AnalyticObject("cylinder", 6001, rotation, centre, np.array([0.1, height, 0.1])),
        AnalyticObject("box", 6001, rotation, handle_centre,
                       np.array([reach + 0.004, 0.05, 0.006])),
    ]


def test_a_mug_is_turned_to_its_handle_and_the_rest_left_alone() -> None:
    # The fixed network gets the mug's up axis right and its handle 25° off; the handle
    # refinement turns it back. The other categories, and refine_handle=False, keep the
    # network's rotation.
    truth_r = rotation_about([1, 0, 0], -0.5) @ np.diag([1.0, -1.0, -1.0]) @ rotation_about(
        [0, 1, 0], 0.6)
    truth_t = np.array([0.02, 0.03, 0.55])
    mug = render_scene(_analytic_mug(truth_r, truth_t), K, HEIGHT, WIDTH)
    predicted = truth_r @ rotation_about([0, 1, 0], np.radians(25.0))
    visible = _visible_points(mug.depth_m, mug.labels == 6001)
    t_bias = truth_t - visible.mean(axis=0) + predicted @ np.array([0.004, 0.0, -0.003])
    size_residual = np.array([0.144, 0.09, 0.1]) - np.asarray(category_by_id(6).mean_size_m)
    net = _fixed_network(predicted[:, 1], predicted[:, 0], t_bias, size_residual)
    # (the up check off: it has its own test)
    on = PoseEstimator(net, precision="fp32", seed=0, refine_box=False, refine_up=False)
    off = PoseEstimator(net, precision="fp32", seed=0, refine_box=False, refine_handle=False,
                        refine_up=False)
    assert off.handle_refinement is None and on.handle_refinement == HandleRefinement()
    [raw] = off.estimate(mug.depth_m, mug.labels, K)
    [turned] = on.estimate(mug.depth_m, mug.labels, K)

    assert rotation_angle_deg(raw.rotation, truth_r) == pytest.approx(25.0, abs=0.5)
    # (not to 0: only the side of the handle facing the camera is seen, 3 mm off its middle)
    assert rotation_angle_deg(turned.rotation, truth_r) < 4.0
    # the centre is put on the body's axis (the box centre of a canonical mug), its height kept
    off_axis = lambda t: np.linalg.norm((truth_r.T @ (t - truth_t))[[0, 2]])  # noqa: E731
    assert off_axis(raw.translation) > 0.004 and off_axis(turned.translation) < 0.0015
    # the same cloud labelled a bowl (no rotation refinement): the network's rotation
    labels = np.where(mug.labels == 6001, 2001, 0).astype(np.int32)
    [bowl_on] = on.estimate(mug.depth_m, labels, K)
    [bowl_off] = off.estimate(mug.depth_m, labels, K)
    np.testing.assert_array_equal(bowl_on.rotation, bowl_off.rotation)
    with pytest.raises(EstimatorInputError, match="refine_handle"):
        PoseEstimator(net, refine_handle=1)  # type: ignore[arg-type]


def _box_seen_off(label: int, truth_r: np.ndarray, truth_t: np.ndarray,
                  size: np.ndarray, predicted: np.ndarray, shape: str = "box"):
    """A one-object scene (a box, or a ``shape="cylinder"``) labelled ``label`` and a fixed
    network that gives it the rotation ``predicted`` (its translation right on average, its
    size the category's mean)."""
    one = render_scene([AnalyticObject(shape, label, truth_r, truth_t, size)], K, HEIGHT, WIDTH)
    visible = _visible_points(one.depth_m, one.labels == label)
    net = _fixed_network(predicted[:, 1], predicted[:, 0], truth_t - visible.mean(axis=0),
                         np.zeros(3))
    return one, net


def test_a_camera_is_snapped_to_its_faces() -> None:
    # A camera body (a box) whose rotation the fixed network gets 7° wrong: the face refinement
    # takes it back to within a degree; refine_faces=False keeps the network's (the up check
    # off, to see the face step alone).
    truth_r = rotation_about([0.3, 1.0, -0.2], 0.7)
    predicted = truth_r @ rotation_about([0.5, -0.3, 1.0], np.radians(7.0))
    one, net = _box_seen_off(3001, truth_r, np.array([0.02, -0.01, 0.6]),
                             np.asarray(category_by_id(3).mean_size_m), predicted)
    on = PoseEstimator(net, precision="fp32", seed=0, refine_box=False, refine_up=False)
    off = PoseEstimator(net, precision="fp32", seed=0, refine_box=False, refine_faces=False,
                        refine_up=False)
    assert off.face_refinement is None and on.face_refinement == FaceRefinement()
    [raw] = off.estimate(one.depth_m, one.labels, K)
    [snapped] = on.estimate(one.depth_m, one.labels, K)
    assert rotation_angle_deg(raw.rotation, truth_r) == pytest.approx(7.0, abs=0.1)
    assert rotation_angle_deg(snapped.rotation, truth_r) < 1.0
    np.testing.assert_array_equal(snapped.translation, raw.translation)
    with pytest.raises(EstimatorInputError, match="refine_faces"):
        PoseEstimator(net, refine_faces="on")  # type: ignore[arg-type]


def test_a_laptop_is_turned_onto_its_base() -> None:
    # A laptop shut flat (a thin box) whose rotation the fixed network tilts 7° off: the laptop
    # refinement turns its up axis back onto the keyboard's normal (no lid: the heading is the
    # network's); refine_laptop=False keeps the network's.
    truth_r = rotation_about([1.0, 0.0, 0.0], -2.2) @ rotation_about([0.0, 1.0, 0.0], 0.4)
    truth_t, truth_size = np.array([0.03, 0.02, 0.8]), np.array([0.32, 0.02, 0.23])
    predicted = truth_r @ rotation_about([1.0, 0.0, 0.4], np.radians(7.0))
    one, net = _box_seen_off(5001, truth_r, truth_t, truth_size, predicted)
    # (the up check off: it has its own test, and would tilt the bowl below)
    on = PoseEstimator(net, precision="fp32", seed=0, refine_box=False, refine_up=False)
    off = PoseEstimator(net, precision="fp32", seed=0, refine_box=False, refine_laptop=False,
                        refine_up=False)
    assert off.laptop_refinement is None and on.laptop_refinement == LaptopRefinement()
    [raw] = off.estimate(one.depth_m, one.labels, K)
    [turned] = on.estimate(one.depth_m, one.labels, K)

    def angle(a: np.ndarray, b: np.ndarray) -> float:
        return float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))

    assert angle(raw.rotation[:, 1], truth_r[:, 1]) == pytest.approx(7.0, abs=0.1)
    assert angle(turned.rotation[:, 1], truth_r[:, 1]) < 0.5
    # the steps after the network run with numpy's BLAS on the calling thread (threads it
    # started would spin on the cores the next network call needs: model.hardware)
    # (numpy's own BLAS: other libraries loaded later, e.g. scipy's, run none of its products)
    seen: list[list[int]] = []
    real = estimator_module.refine_laptop

    def spy(*args, **kwargs):
        seen.append([lib["num_threads"] for lib in threadpool_info()
                     if lib["user_api"] == "blas" and "numpy" in lib["filepath"]])
        return real(*args, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setitem(estimator_module._ROTATION_STEP, estimator_module._LAPTOP_ID,
                      estimator_module._RotationStep("laptop_refinement", spy))
        [again] = on.estimate(one.depth_m, one.labels, K)
    if not seen[0]:
        pytest.skip("numpy's BLAS is not one threadpoolctl can see here")
    assert len(seen) == 1 and all(n == 1 for n in seen[0])
    np.testing.assert_array_equal(again.rotation, turned.rotation)
    np.testing.assert_array_equal(turned.translation, raw.translation)
    # categories without a rotation step keep the network's rotation: the same box as a bowl
    as_bowl = render_scene([AnalyticObject("box", 2001, truth_r, truth_t, truth_size)], K,
                           HEIGHT, WIDTH)
    [bowl] = on.estimate(as_bowl.depth_m, as_bowl.labels, K)
    np.testing.assert_allclose(bowl.rotation[:, 1], raw.rotation[:, 1], atol=1e-9)
    with pytest.raises(EstimatorInputError, match="refine_laptop"):
        PoseEstimator(net, refine_laptop="on")  # type: ignore[arg-type]


@pytest.mark.parametrize("label", [1001, 4001])
def test_a_bottle_or_can_is_turned_onto_its_axis_of_revolution(label: int) -> None:
    # A cylinder whose up axis the fixed network tilts 8° off: the axis step turns it back;
    # refine_axis=False keeps the network's.
    truth_r = rotation_about([1.0, 0.0, 0.0], -2.4) @ rotation_about([0.0, 1.0, 0.0], 0.5)
    truth_t = np.array([0.02, 0.03, 0.55])
    size = np.array([0.07, 0.16, 0.07])
    predicted = truth_r @ rotation_about([1.0, 0.0, -0.5], np.radians(8.0))
    one, net = _box_seen_off(label, truth_r, truth_t, size, predicted, shape="cylinder")
    on = PoseEstimator(net, precision="fp32", seed=0, refine_box=False)
    off = PoseEstimator(net, precision="fp32", seed=0, refine_box=False, refine_axis=False)
    assert off.axis_refinement is None and on.axis_refinement == AxisRefinement()
    [raw] = off.estimate(one.depth_m, one.labels, K)
    [turned] = on.estimate(one.depth_m, one.labels, K)

    def up_error(rotation: np.ndarray) -> float:
        return float(np.degrees(np.arccos(np.clip(rotation[:, 1] @ truth_r[:, 1], -1, 1))))

    assert up_error(raw.rotation) == pytest.approx(8.0, abs=0.1)
    assert up_error(turned.rotation) < 2.0
    with pytest.raises(EstimatorInputError, match="refine_axis"):
        PoseEstimator(net, refine_axis="on")  # type: ignore[arg-type]


def _off_axis_m(centre: np.ndarray, point: np.ndarray, direction: np.ndarray) -> float:
    offset = centre - point
    return float(np.linalg.norm(offset - (offset @ direction) * direction))


@pytest.mark.parametrize("refine_box", [False, True])
def test_a_bottle_centre_off_its_axis_is_put_on_it(refine_box: bool) -> None:
    # The fixed network puts the centre 1.5 cm beside a bottle's axis (its rotation right): the
    # axis step moves the centre across the axis onto it, after the box step when that is on,
    # keeping its height; AxisRefinement(move_centre=False) leaves it where the box step put it.
    truth_r = rotation_about([1.0, 0.0, 0.0], -2.3) @ rotation_about([0.0, 1.0, 0.0], 0.2)
    truth_t = np.array([-0.03, 0.02, 0.6])
    size = np.array([0.08, 0.2, 0.08])
    one = render_scene([AnalyticObject("cylinder", 1001, truth_r, truth_t, size)], K, HEIGHT,
                       WIDTH)
    visible = _visible_points(one.depth_m, one.labels == 1001)
    beside = truth_r @ np.array([0.015, 0.01, 0.0])  # across the axis and 1 cm up it
    net = _fixed_network(truth_r[:, 1], truth_r[:, 0], truth_t + beside - visible.mean(axis=0),
                         np.zeros(3))
    on = PoseEstimator(net, precision="fp32", seed=0, refine_box=refine_box)
    kept = PoseEstimator(net, precision="fp32", seed=0, refine_box=refine_box,
                         refine_axis=AxisRefinement(move_centre=False))
    [raw] = kept.estimate(one.depth_m, one.labels, K)
    [moved] = on.estimate(one.depth_m, one.labels, K)
    axis = truth_r[:, 1]
    assert _off_axis_m(raw.translation, truth_t, axis) > 0.01
    assert _off_axis_m(moved.translation, truth_t, axis) < 0.003
    # its height along the axis is the one before the move
    assert (moved.translation - raw.translation) @ axis == pytest.approx(0.0, abs=1e-3)


def test_the_handle_refinement_draws_enough_points_for_mugs_alone(random_net: GPVNet) -> None:
    est = PoseEstimator(random_net, num_points=256, refine_box=False, refine_faces=False,
                        refine_heading=False, refine_up=False)
    # the handle step's 4,096 points: 16 draws of 256, the network's one and 15 more
    assert HandleRefinement().cloud_points == 4096
    assert est._extra_sets(6) == 15 and est._extra_sets(3) == 0
    est.handle_refinement = HandleRefinement(cloud_points=2048)
    assert est._extra_sets(6) == 7 and est._extra_sets(2) == 0
    # a bottle's and a can's axis step: 1,024 points, the network's draw and 3 more
    assert est._extra_sets(1) == est._extra_sets(4) == 3
    est.handle_refinement = None
    assert est._extra_sets(6) == 0
    # the heading check's 1,024 points, for cameras (and mugs given a network of their own)
    est.heading_refinement = HeadingRefinement()
    assert est._extra_sets(3) == 3 and est._extra_sets(6) == est._extra_sets(2) == 0
    est.heading_refinement = HeadingRefinement(mug_weights="mug.safetensors")
    assert est._extra_sets(6) == 3
    # the up check's 1,024 points, for cameras, bowls and mugs (the packaged networks)
    est.heading_refinement = None
    est.up_refinement = UpRefinement()
    assert est._extra_sets(3) == est._extra_sets(6) == est._extra_sets(2) == 3
    assert est._extra_sets(1) == 3 and est._extra_sets(4) == 3  # (the axis step's)
    est.axis_refinement = None
    assert est._extra_sets(1) == 0
    est.up_refinement = None
    both = PoseEstimator(random_net, num_points=256)
    assert both._extra_sets(2) == both._refine_sets == 3 and both._extra_sets(6) == 15
    default = PoseEstimator(random_net, num_points=1028)
    assert default._extra_sets(6) == 3 and default._extra_sets(1) == 0
    # cameras: the face refinement's points, with the box refinement on or off
    faces = PoseEstimator(random_net, num_points=256, refine_box=False, refine_handle=False,
                          refine_heading=False, refine_up=False)
    assert faces._extra_sets(3) == 3 and faces._extra_sets(6) == 0
    faces.face_refinement = None
    assert faces._extra_sets(3) == 0
    # laptops: the laptop refinement's
    laptops = PoseEstimator(random_net, num_points=256, refine_box=False, refine_handle=False,
                            refine_faces=False, refine_heading=False, refine_up=False)
    assert laptops._extra_sets(5) == 3 and laptops._extra_sets(3) == 0
    laptops.laptop_refinement = LaptopRefinement(cloud_points=2048)
    assert laptops._extra_sets(5) == 7
    laptops.laptop_refinement = None
    assert laptops._extra_sets(5) == 0


def test_an_unusable_network_box_is_left_to_the_caller_unrefined(random_net: GPVNet) -> None:
    # NaN or non-positive network boxes (a diverged model) pass through; refine_box would raise.
    est = PoseEstimator(random_net, precision="fp32", seed=0)
    points = np.random.default_rng(0).normal(size=(1, 64, 3)) * 0.02 + [0.0, 0.0, 0.6]
    for t, s in ((np.array([0.0, 0.0, np.nan]), np.full(3, 0.1)),
                 (np.array([0.0, 0.0, 0.6]), np.array([0.1, np.nan, 0.1])),
                 (np.array([0.0, 0.0, 0.6]), np.array([0.1, 0.0, 0.1]))):
        out_t, out_s = est._refined_box(points, np.eye(3), t, s, 3)
        assert out_t is t and out_s is s
        rotation = np.eye(3)
        for category_id in (6, 3, 5, 1, 4):  # mug, camera, laptop, bottle, can
            out_r, out_t, result = est._refined_rotation(category_id, points, rotation, t, s)
            assert out_r is rotation and out_t is t and result is None


def _forced_heading_file(path: Path, category: str, turn_bin: int) -> Path:
    """A heading network file (36 bins) that answers ``turn_bin`` for every input, surely."""
    from gpv_pose_core.model.heading_net import HEADING_MODEL, HeadingNet

    net = HeadingNet(bins=36, widths=(8,), hidden=8).eval()
    with torch.no_grad():
        last = net.head[-1]
        last.weight.zero_()
        last.bias.zero_()
        last.bias[turn_bin] = 12.0
    return save_checkpoint(path, net, {"model": HEADING_MODEL, "category": category,
                                       **net.config()})


@pytest.mark.parametrize("label", [3001, 6001])
def test_a_camera_or_mug_is_turned_where_the_heading_check_is_sure(label: int,
                                                                  tmp_path: Path) -> None:
    # The heading networks answer "a quarter turn" (camera, mug) or "no turn" for anything:
    # the object's rotation turns a quarter round its own up axis (z toward x), or stays; the
    # face and handle steps and the up check off to see the check alone; refine_heading=False
    # keeps the network's.
    truth_r = rotation_about([0.3, 1.0, -0.2], 0.7)
    size = np.asarray(category_by_id(label // 1000).mean_size_m)
    one, net = _box_seen_off(label, truth_r, np.array([0.02, -0.01, 0.6]), size, truth_r)
    quarter_turn = HeadingRefinement(camera_weights=str(_forced_heading_file(
        tmp_path / "camera.safetensors", "camera", 9)), mug_weights=str(_forced_heading_file(
            tmp_path / "mug.safetensors", "mug", 9)))
    still = HeadingRefinement(camera_weights=str(_forced_heading_file(
        tmp_path / "camera0.safetensors", "camera", 0)), mug_weights=str(_forced_heading_file(
            tmp_path / "mug0.safetensors", "mug", 0)))
    common = dict(precision="fp32", seed=0, refine_box=False, refine_faces=False,
                  refine_handle=False, refine_up=False)
    [raw] = PoseEstimator(net, refine_heading=False, **common).estimate(one.depth_m,
                                                                         one.labels, K)
    [turned] = PoseEstimator(net, refine_heading=quarter_turn, **common).estimate(one.depth_m,
                                                                          one.labels, K)
    [kept] = PoseEstimator(net, refine_heading=still, **common).estimate(one.depth_m,
                                                                         one.labels, K)
    quarter = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # R_y(90°)
    np.testing.assert_allclose(turned.rotation, raw.rotation @ quarter, atol=1e-6)
    np.testing.assert_array_equal(kept.rotation, raw.rotation)
    np.testing.assert_array_equal(turned.translation, raw.translation)
    # other categories are never asked: the same box as a bottle keeps the network's rotation
    bottle, bottle_net = _box_seen_off(1001, truth_r, np.array([0.02, -0.01, 0.6]), size,
                                       truth_r)
    [b_raw] = PoseEstimator(bottle_net, refine_heading=False, refine_axis=False,
                            **common).estimate(bottle.depth_m, bottle.labels, K)
    [b_half] = PoseEstimator(bottle_net, refine_heading=quarter_turn, refine_axis=False,
                             **common).estimate(bottle.depth_m, bottle.labels, K)
    np.testing.assert_array_equal(b_half.rotation, b_raw.rotation)


def test_the_heading_check_loads_its_networks_up_front(tmp_path: Path) -> None:
    net = GPVNet(64).eval()
    with pytest.raises(CheckpointError, match="does not exist"):
        PoseEstimator(net, refine_heading=HeadingRefinement(
            camera_weights=str(tmp_path / "missing.safetensors")))
    mug = _forced_heading_file(tmp_path / "mug.safetensors", "mug", 0)
    with pytest.raises(CheckpointError, match="of mugs, not of cameras"):
        PoseEstimator(net, refine_heading=HeadingRefinement(camera_weights=str(mug)))
    from gpv_pose_core.model import heading_net

    with pytest.MonkeyPatch.context() as patch:  # an install without the packaged files
        patch.setattr(estimator_module, "packaged_heading_path",
                      lambda category: tmp_path / f"no_{category}.safetensors")
        with pytest.raises(CheckpointError, match="not in this install.*refine_heading=False"):
            PoseEstimator(net, refine_handle=HandleRefinement(use_network=False))
    assert heading_net.packaged_heading_path("camera").name == "heading_camera.safetensors"
    # the packaged network checks cameras; mugs only with a network of one's own
    packaged = PoseEstimator(net)
    assert packaged._heading_checks(3) and not packaged._heading_checks(6)
    assert packaged._heading_network(6) is None
    est = PoseEstimator(net, refine_heading=False)
    assert est.heading_refinement is None
    assert "camera heading check off" in est.refinements_text()
    with pytest.raises(EstimatorInputError, match="refine_heading"):
        PoseEstimator(net, refine_heading="on")  # type: ignore[arg-type]


def _forced_up_file(path: Path, up: np.ndarray, category: str = "camera") -> Path:
    """An up network file (of ``category``) that answers the unit vector ``up`` for every
    input."""
    from gpv_pose_core.model.up_net import UP_MODEL, UpNet

    net = UpNet(widths=(8,), hidden=8).eval()
    with torch.no_grad():
        last = net.head[-1]
        last.weight.zero_()
        last.bias.copy_(torch.as_tensor(up, dtype=torch.float32) - torch.tensor([0.0, 1.0, 0.0]))
    return save_checkpoint(path, net, {"model": UP_MODEL, "category": category, **net.config()})


def test_a_camera_is_tilted_onto_the_up_axis_its_up_network_reads(tmp_path: Path) -> None:
    # The up network answers "the true y lies 8 degrees toward the predicted z" for anything:
    # the camera's rotation turns so that its new y is that direction (R @ Q, Q e_y = u), the
    # translation stays; with a 5 degree limit it is refused; a bowl is tilted given a bowl
    # network; bottles are never asked.
    truth_r = rotation_about([0.3, 1.0, -0.2], 0.7)
    size = np.asarray(category_by_id(3).mean_size_m)
    one, net = _box_seen_off(3001, truth_r, np.array([0.02, -0.01, 0.6]), size, truth_r)
    angle = np.radians(8.0)
    up = np.array([0.0, np.cos(angle), np.sin(angle)])
    forced = str(_forced_up_file(tmp_path / "up.safetensors", up))
    common = dict(precision="fp32", seed=0, refine_box=False, refine_faces=False,
                  refine_heading=False)
    [raw] = PoseEstimator(net, refine_up=False, **common).estimate(one.depth_m, one.labels, K)
    [tilted] = PoseEstimator(net, refine_up=UpRefinement(camera_weights=forced),
                             **common).estimate(one.depth_m, one.labels, K)
    [kept] = PoseEstimator(net, refine_up=UpRefinement(camera_weights=forced, max_tilt_deg=5.0),
                           **common).estimate(one.depth_m, one.labels, K)
    np.testing.assert_allclose(tilted.rotation[:, 1], raw.rotation @ up, atol=1e-6)
    # the least such rotation: about the predicted x axis, which stays
    np.testing.assert_allclose(tilted.rotation[:, 0], raw.rotation[:, 0], atol=1e-6)
    np.testing.assert_array_equal(tilted.translation, raw.translation)
    np.testing.assert_array_equal(kept.rotation, raw.rotation)
    bottle, bottle_net = _box_seen_off(1001, truth_r, np.array([0.02, -0.01, 0.6]), size,
                                       truth_r)
    [b_raw] = PoseEstimator(bottle_net, refine_up=False, refine_axis=False,
                            **common).estimate(bottle.depth_m, bottle.labels, K)
    [b_up] = PoseEstimator(bottle_net, refine_up=UpRefinement(camera_weights=forced),
                           refine_axis=False, **common).estimate(bottle.depth_m, bottle.labels, K)
    np.testing.assert_array_equal(b_up.rotation, b_raw.rotation)
    bowl, bowl_net = _box_seen_off(2001, truth_r, np.array([0.02, -0.01, 0.6]), size, truth_r)
    bowl_file = str(_forced_up_file(tmp_path / "bowl.safetensors", up, "bowl"))
    [w_raw] = PoseEstimator(bowl_net, refine_up=False, **common).estimate(bowl.depth_m,
                                                                          bowl.labels, K)
    [w_up] = PoseEstimator(bowl_net, refine_up=UpRefinement(bowl_weights=bowl_file),
                           **common).estimate(bowl.depth_m, bowl.labels, K)
    np.testing.assert_allclose(w_up.rotation[:, 1], w_raw.rotation @ up, atol=1e-6)


def test_the_up_check_loads_its_network_up_front(tmp_path: Path) -> None:
    net = GPVNet(64).eval()
    with pytest.raises(CheckpointError, match="does not exist"):
        PoseEstimator(net, refine_up=UpRefinement(
            camera_weights=str(tmp_path / "missing.safetensors")))
    heading = _forced_heading_file(tmp_path / "heading.safetensors", "camera", 0)
    with pytest.raises(CheckpointError, match="not an up network"):
        PoseEstimator(net, refine_up=UpRefinement(camera_weights=str(heading)))
    with pytest.MonkeyPatch.context() as patch:  # an install without the packaged file
        patch.setattr(estimator_module, "packaged_up_path",
                      lambda category: tmp_path / f"no_{category}.safetensors")
        with pytest.raises(CheckpointError, match="not in this install.*refine_up=False"):
            PoseEstimator(net)
    packaged = PoseEstimator(net)
    assert packaged._up_network(3) is not None and packaged._up_network(1) is None
    mug = _forced_up_file(tmp_path / "mug_up.safetensors", np.array([0.0, 1.0, 0.0]), "mug")
    with pytest.raises(CheckpointError, match="of mugs, not of bowls"):
        PoseEstimator(net, refine_up=UpRefinement(bowl_weights=str(mug)))
    est = PoseEstimator(net, refine_up=False)
    assert est.up_refinement is None and est._up_network(3) is None
    assert "up check off" in est.refinements_text()
    with pytest.raises(EstimatorInputError, match="refine_up"):
        PoseEstimator(net, refine_up="on")  # type: ignore[arg-type]


def test_the_handle_step_reads_the_mug_heading_network(tmp_path: Path) -> None:
    # Where the handle step sees no handle (here: none could hold a million points), it takes
    # the mug network's turn where it is sure ("a quarter turn": the rotation turns a quarter
    # round its own up axis), and keeps the rotation where the network is off
    # (use_network=False); loaded up front, a missing file fails at construction.
    truth_r = rotation_about([0.3, 1.0, -0.2], 0.7)
    size = np.asarray(category_by_id(6).mean_size_m)
    one, net = _box_seen_off(6001, truth_r, np.array([0.02, -0.01, 0.6]), size, truth_r)
    quarter_file = str(_forced_heading_file(tmp_path / "mug.safetensors", "mug", 9))
    common = dict(precision="fp32", seed=0, refine_box=False, refine_heading=False,
                  refine_up=False)
    [raw] = PoseEstimator(net, refine_handle=False, **common).estimate(one.depth_m, one.labels,
                                                                       K)
    unseen = 10**6
    [alone] = PoseEstimator(net, refine_handle=HandleRefinement(
        use_network=False, min_handle_points=unseen), **common).estimate(one.depth_m,
                                                                         one.labels, K)
    [turned] = PoseEstimator(net, refine_handle=HandleRefinement(
        weights=quarter_file, min_handle_points=unseen), **common).estimate(one.depth_m,
                                                                            one.labels, K)
    np.testing.assert_array_equal(alone.rotation, raw.rotation)
    quarter = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # R_y(90°)
    np.testing.assert_allclose(turned.rotation, raw.rotation @ quarter, atol=1e-6)
    # the packaged mug network is loaded with the handle step, and only then
    assert PoseEstimator(net)._handle_network() is not None
    assert PoseEstimator(net, refine_handle=False)._handle_network() is None
    with pytest.raises(CheckpointError, match="does not exist"):
        PoseEstimator(net, refine_handle=HandleRefinement(
            weights=str(tmp_path / "missing.safetensors")))
    camera = _forced_heading_file(tmp_path / "camera.safetensors", "camera", 0)
    with pytest.raises(CheckpointError, match="of cameras, not of mugs"):
        PoseEstimator(net, refine_handle=HandleRefinement(weights=str(camera)))
    with pytest.MonkeyPatch.context() as patch:  # an install without the packaged file
        patch.setattr(estimator_module, "packaged_heading_path",
                      lambda category: tmp_path / f"no_{category}.safetensors")
        with pytest.raises(CheckpointError,
                           match="not in this install.*HandleRefinement.use_network=False"):
            PoseEstimator(net, refine_heading=False)


@pytest.mark.parametrize("up", [True, False])
def test_the_face_step_hears_whether_the_up_check_ran(up: bool) -> None:
    # refine_faces refuses a large tilt of the up axis only after the up check (its step 5):
    # the estimator says so for each camera
    truth_r = rotation_about([0.3, 1.0, -0.2], 0.7)
    size = np.asarray(category_by_id(3).mean_size_m)
    one, net = _box_seen_off(3001, truth_r, np.array([0.02, -0.01, 0.6]), size, truth_r)
    heard: list[dict[str, object]] = []
    step = estimator_module._ROTATION_STEP[3]

    def spy(*args: object, **kwargs: object) -> object:
        heard.append(kwargs)
        return step.refine(*args, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setitem(estimator_module._ROTATION_STEP, 3, step._replace(refine=spy))
        PoseEstimator(net, precision="fp32", seed=0, refine_up=up).estimate(one.depth_m,
                                                                            one.labels, K)
    assert heard == [{"up_checked": up}]


@pytest.mark.parametrize("precision", ["fp32", "int8"])
def test_the_check_networks_run_in_the_estimators_precision(precision: str) -> None:
    # a camera's heading and up networks and a mug's up and handle networks: int8 with an
    # int8 estimator (model.check_path), fp32 otherwise
    truth_r = rotation_about([0.3, 1.0, -0.2], 0.7)
    heard: list[tuple[str, str]] = []
    real = estimator_module.check_forward

    def spy(network, points, check_precision="fp32"):
        heard.append((type(network).__name__, check_precision))
        return real(network, points, check_precision)

    for label in (3001, 6001):
        size = np.asarray(category_by_id(label // 1000).mean_size_m)
        one, net = _box_seen_off(label, truth_r, np.array([0.02, -0.01, 0.6]), size, truth_r)
        estimator = PoseEstimator(net, precision=precision, seed=0)
        assert estimator.check_precision == precision
        with pytest.MonkeyPatch.context() as patch:
            patch.setattr(estimator_module, "check_forward", spy)
            [pose] = estimator.estimate(one.depth_m, one.labels, K)
        assert np.isfinite(pose.rotation).all()
    assert heard == [("HeadingNet", precision), ("UpNet", precision), ("UpNet", precision),
                     ("HeadingNet", precision)]
    assert PoseEstimator(net, precision="bf16").check_precision == "fp32"


def test_handle_network_false_runs_the_handle_step_from_the_points_alone(tmp_path: Path) -> None:
    # handle_network=False: HandleRefinement(use_network=False) whatever refine_handle holds
    # (the same poses as that), no mug network loaded, and the logs say so
    truth_r = rotation_about([0.3, 1.0, -0.2], 0.7)
    size = np.asarray(category_by_id(6).mean_size_m)
    one, net = _box_seen_off(6001, truth_r, np.array([0.02, -0.01, 0.6]), size, truth_r)
    quarter_file = str(_forced_heading_file(tmp_path / "mug.safetensors", "mug", 9))
    unseen = 10**6
    common = dict(precision="fp32", seed=0, refine_box=False, refine_heading=False,
                  refine_up=False)
    off = PoseEstimator(net, refine_handle=HandleRefinement(
        weights=quarter_file, min_handle_points=unseen), handle_network=False, **common)
    assert off.handle_refinement == HandleRefinement(
        weights=quarter_file, min_handle_points=unseen, use_network=False)
    assert off._handle_network() is None
    [alone] = PoseEstimator(net, refine_handle=HandleRefinement(
        use_network=False, min_handle_points=unseen), **common).estimate(one.depth_m,
                                                                         one.labels, K)
    [got] = off.estimate(one.depth_m, one.labels, K)
    np.testing.assert_array_equal(got.rotation, alone.rotation)
    assert "mug handle refinement on (without its network)" in off.refinements_text()
    assert "(without its network)" not in PoseEstimator(net).refinements_text()
    # with the step off there is nothing to change
    assert PoseEstimator(net, refine_handle=False, handle_network=False).handle_refinement is None
    with pytest.raises(EstimatorInputError, match="handle_network"):
        PoseEstimator(net, handle_network="no")  # type: ignore[arg-type]
