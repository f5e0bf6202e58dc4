"""GPVNet: state-dict compatibility, random-draw order, output meanings, fast path equality."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch
from torch import nn

from gpv_pose_core.model import hardware
from gpv_pose_core.model.network import (
    GPVNet,
    GPVOutput,
    NetworkInputError,
    PoseOutput,
)

KEY_LIST = Path(__file__).resolve().parents[2] / "data" / "official_state_dict.txt"
POSE_FIELDS = PoseOutput._fields


def _official_keys() -> list[tuple[str, tuple[int, ...]]]:
    entries = []
    for line in KEY_LIST.read_text().splitlines():
        if not line.strip():
            continue
        name, shape_text = line.split(" ", 1)
        dims = shape_text.strip().strip("()").replace(" ", "")
        shape = tuple(int(d) for d in dims.split(",") if d)
        entries.append((name, shape))
    return entries


def _randomise_batchnorm(net: nn.Module, seed: int = 0) -> None:
    """Non-trivial eval-mode BN: random affine parameters and running statistics."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in net.modules():
            if isinstance(module, nn.BatchNorm1d):
                n = module.num_features
                module.weight.copy_(torch.rand(n, generator=gen) + 0.5)
                module.bias.copy_(torch.randn(n, generator=gen) * 0.1)
                module.running_mean.copy_(torch.randn(n, generator=gen) * 0.05)
                module.running_var.copy_(torch.rand(n, generator=gen) * 1.5 + 0.25)


def _points(batch: int, count: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    centre = torch.tensor([0.05, -0.02, 0.7])
    return torch.randn(batch, count, 3, generator=gen) * torch.tensor([0.05, 0.08, 0.04]) + centre


@pytest.fixture(scope="module")
def net() -> GPVNet:
    torch.manual_seed(0)
    model = GPVNet()
    _randomise_batchnorm(model)
    return model.eval()


def test_state_dict_keys_and_shapes_match_release(net: GPVNet) -> None:
    ours = [(k, tuple(v.shape)) for k, v in net.state_dict().items()]
    assert sorted(ours) == sorted(_official_keys())
    assert len(ours) == 150


def test_strict_load_of_release_shaped_state_dict() -> None:
    gen = torch.Generator().manual_seed(7)
    state = {}
    for name, shape in _official_keys():
        if name.endswith("num_batches_tracked"):
            state[name] = torch.tensor(123, dtype=torch.long)
        elif name.endswith("running_var"):
            state[name] = torch.rand(shape, generator=gen) + 0.5
        else:
            state[name] = torch.randn(shape, generator=gen)
    model = GPVNet()
    result = model.load_state_dict(state, strict=True)
    assert not result.missing_keys and not result.unexpected_keys
    loaded = model.state_dict()
    for name, value in state.items():
        assert torch.equal(loaded[name], value), name


def test_seeded_forward_is_deterministic_and_uses_two_randperm_draws(net: GPVNet) -> None:
    points, cats = _points(2, 256), torch.tensor([0, 5])
    with torch.inference_mode():
        torch.manual_seed(11)
        first = net(points, cats)
        after_forward = torch.rand(4)
        torch.manual_seed(11)
        second = net(points, cats)
        torch.manual_seed(12)
        other = net(points, cats)
    for a, b in zip(first, second, strict=True):
        assert torch.equal(a, b)
    assert not torch.allclose(first.translation, other.translation)
    # The random state after a forward is the one after randperm(256) then randperm(64).
    torch.manual_seed(11)
    torch.randperm(256)
    torch.randperm(64)
    assert torch.equal(after_forward, torch.rand(4))


def test_output_shapes_and_units(net: GPVNet) -> None:
    points, cats = _points(3, 200, seed=1), torch.tensor([1, 2, 3])
    with torch.inference_mode():
        out = net(points, cats)
    assert isinstance(out, GPVOutput)
    expected = {
        "rot_y": (3, 3),
        "rot_x": (3, 3),
        "conf_y": (3,),
        "conf_x": (3,),
        "translation": (3, 3),
        "size_residual": (3, 3),
        "recon": (3, 200, 3),
        "face_normal": (3, 200, 6, 3),
        "face_distance": (3, 200, 6),
        "face_confidence": (3, 200, 6),
    }
    for field, shape in expected.items():
        assert tuple(getattr(out, field).shape) == shape, field
    ones = torch.ones(3)
    torch.testing.assert_close(out.rot_y.norm(dim=1), ones, atol=1e-5, rtol=0)
    torch.testing.assert_close(out.rot_x.norm(dim=1), ones, atol=1e-5, rtol=0)
    torch.testing.assert_close(out.face_normal.norm(dim=-1), torch.ones(3, 200, 6))
    for conf in (out.conf_y, out.conf_x, out.face_confidence):
        assert bool(((conf > 0) & (conf < 1)).all())


def test_zeroed_heads_give_point_mean_and_zero_recon_offset() -> None:
    torch.manual_seed(2)
    model = GPVNet().eval()
    with torch.no_grad():
        model.posenet.ts.conv4.weight.zero_()
        model.posenet.ts.conv4.bias.zero_()
        last = model.posenet.face_recon.recon_head[3]
        last.weight.zero_()
        last.bias.zero_()
    points, cats = _points(2, 180, seed=4), torch.tensor([4, 0])
    with torch.inference_mode():
        out = model(points, cats)
    mean = points.mean(dim=1)
    torch.testing.assert_close(out.translation, mean)
    torch.testing.assert_close(out.size_residual, torch.zeros(2, 3))
    torch.testing.assert_close(out.recon, mean.unsqueeze(1).expand(2, 180, 3))


def test_translation_follows_a_shift_of_the_cloud(net: GPVNet) -> None:
    points, cats = _points(1, 256, seed=5), torch.tensor([2])
    shift = torch.tensor([0.3, -0.1, 0.25])
    with torch.inference_mode():
        torch.manual_seed(3)
        base = net(points, cats)
        torch.manual_seed(3)
        moved = net(points + shift, cats)
    # The encoder sees centred points, so only the mean term moves.
    torch.testing.assert_close(moved.translation, base.translation + shift, atol=1e-5, rtol=0)
    torch.testing.assert_close(moved.rot_y, base.rot_y, atol=1e-5, rtol=0)


def test_category_one_hot_changes_output(net: GPVNet) -> None:
    points = _points(1, 256, seed=6).expand(2, -1, -1)
    with torch.inference_mode():
        torch.manual_seed(0)
        out = net(points, torch.tensor([0, 3]))
    assert not torch.allclose(out.translation[0], out.translation[1])


@pytest.mark.parametrize("batch,count", [(1, 1028), (3, 300)])
def test_forward_pose_equals_forward(net: GPVNet, batch: int, count: int) -> None:
    points = _points(batch, count, seed=batch)
    cats = torch.arange(batch) % 6
    with torch.inference_mode():
        torch.manual_seed(21)
        full = net(points, cats)
        after_full = torch.rand(3)
        torch.manual_seed(21)
        fast = net.forward_pose(points, cats)
        after_fast = torch.rand(3)
    assert isinstance(fast, PoseOutput)
    assert torch.equal(after_full, after_fast)
    for field in POSE_FIELDS:
        torch.testing.assert_close(
            getattr(fast, field), getattr(full, field), atol=2e-5, rtol=1e-4, msg=field
        )


@pytest.mark.parametrize("training", [False, True])
def test_forward_pose_generator_gives_the_default_generators_draws(training: bool) -> None:
    """A generator of the caller's own: the same pooling draws (so the same outputs) as the
    default generator seeded alike, the default generator untouched, the generator advanced
    as the default one would be."""
    torch.manual_seed(8)
    model = GPVNet().train(training)
    points, cats = _points(2, 300, seed=4), torch.tensor([1, 5])
    state = model.state_dict()
    with torch.inference_mode():
        torch.manual_seed(17)
        want = model.forward_pose(points, cats)
        want_next = torch.rand(4)
        model.load_state_dict(state)  # training mode: BN stats moved; start alike
        torch.manual_seed(99)
        global_before = torch.get_rng_state()
        gen = torch.Generator().manual_seed(17)
        got = model.forward_pose(points, cats, generator=gen)
        assert torch.equal(torch.get_rng_state(), global_before)
        assert torch.equal(torch.rand(4, generator=gen), want_next)
    for field in POSE_FIELDS:
        assert torch.equal(getattr(got, field), getattr(want, field)), field


def test_forward_pose_equals_forward_with_distance_ties(net: GPVNet) -> None:
    """Points on a 4 mm grid (like back-projected integer depth): many exactly equal neighbour
    distances and duplicate points; the fast path must select the same neighbours as the full
    forward (``reference.smallest_k``: equal distances by vertex index)."""
    points = torch.round(_points(2, 1028, seed=4) / 0.004) * 0.004
    dist = ((points.unsqueeze(2) - points.unsqueeze(1)) ** 2).sum(-1)
    kth = torch.sort(dist, dim=2)[0]
    assert bool((kth[:, :, 10] == kth[:, :, 11]).any())  # the data really has boundary ties
    cats = torch.tensor([1, 5])
    with torch.inference_mode():
        torch.manual_seed(8)
        full = net(points, cats)
        torch.manual_seed(8)
        fast = net.forward_pose(points, cats)
    for field in POSE_FIELDS:
        torch.testing.assert_close(
            getattr(fast, field), getattr(full, field), atol=2e-5, rtol=1e-4, msg=field
        )


def test_forward_pose_cache_follows_weight_changes() -> None:
    torch.manual_seed(4)
    model = GPVNet().eval()
    _randomise_batchnorm(model, seed=3)
    points, cats = _points(1, 200, seed=8), torch.tensor([1])
    with torch.inference_mode():
        torch.manual_seed(0)
        model.forward_pose(points, cats)
    with torch.no_grad():
        model.posenet.ts.conv4.bias.add_(0.5)
        model.posenet.face_recon.bn2.running_mean.add_(0.1)
    with torch.inference_mode():
        torch.manual_seed(0)
        fast = model.forward_pose(points, cats)
        torch.manual_seed(0)
        full = model(points, cats)
    torch.testing.assert_close(fast.translation, full.translation, atol=2e-5, rtol=1e-4)
    torch.testing.assert_close(fast.rot_x, full.rot_x, atol=2e-5, rtol=1e-4)


def test_forward_pose_float64(net: GPVNet) -> None:
    model64 = GPVNet().eval()
    model64.load_state_dict(net.state_dict())
    model64 = model64.double()
    points, cats = _points(2, 256, seed=9).double(), torch.tensor([0, 1])
    with torch.inference_mode():
        torch.manual_seed(1)
        full = model64(points, cats)
        torch.manual_seed(1)
        fast = model64.forward_pose(points, cats)
    assert fast.translation.dtype == torch.float64
    for field in POSE_FIELDS:
        torch.testing.assert_close(getattr(fast, field), getattr(full, field), msg=field)


@pytest.mark.skipif(not hardware.cpu_supports_amx_bf16(), reason="CPU lacks AMX-BF16")
@pytest.mark.parametrize("amx_convs", [True, False])
def test_forward_pose_bf16_close_to_fp32(amx_convs: bool, monkeypatch) -> None:
    """bf16 graph convolutions and the heads' first two layers with fp32 sums on AMX tiles
    where the native kernels have them, else conv_4 only as a torch bf16 product and the
    heads in torch bf16 products: both within 0.5 degrees and 2 mm of fp32."""
    from gpv_pose_core.model.fast_path import _fast_weights
    from gpv_pose_core.model.ops import gcn3d_kernels

    if not amx_convs:
        monkeypatch.setattr(gcn3d_kernels, "amx_pack", lambda weights: None)
    elif not gcn3d_kernels.amx_available():
        pytest.skip("the native kernels have no AMX products here")
    torch.manual_seed(0)
    model = GPVNet().eval()
    points, cats = _points(2, 1028, seed=10), torch.tensor([2, 4])
    fast = _fast_weights(model, low=True)
    assert (fast.amx_conv is not None) == amx_convs
    assert (fast.amx_heads is not None) == amx_convs  # the heads' fused AMX layers too
    with torch.inference_mode():
        torch.manual_seed(5)
        ref = model.forward_pose(points, cats)
        torch.manual_seed(5)
        low = model.forward_pose(points, cats, precision="bf16")
    # Angle from atan2(|a x b|, a . b): exact for the not-quite-unit vectors (their norm is
    # 1 - eps / |raw|; arccos of the dot product would add a spurious ~0.3 degree floor).
    for a, b in ((ref.rot_y, low.rot_y), (ref.rot_x, low.rot_x)):
        a64, b64 = a.double(), b.double()
        angle = torch.atan2(torch.linalg.cross(a64, b64).norm(dim=1), (a64 * b64).sum(dim=1))
        assert float(torch.rad2deg(angle).max()) < 0.5
    assert float((ref.translation - low.translation.float()).abs().max()) < 2e-3


@pytest.mark.parametrize(
    "points,cats",
    [
        (torch.zeros(2, 300), torch.tensor([0, 0])),
        (torch.zeros(1, 300, 2), torch.tensor([0])),
        (torch.zeros(1, 50, 3), torch.tensor([0])),
        (torch.zeros(1, 300, 3, dtype=torch.long), torch.tensor([0])),
        (torch.zeros(2, 300, 3), torch.tensor([0])),
        (torch.zeros(1, 300, 3), torch.tensor([6])),
        (torch.zeros(1, 300, 3), torch.tensor([-1])),
        (torch.zeros(1, 300, 3), torch.tensor([0.0])),
    ],
)
def test_bad_inputs_raise_network_input_error(
    net: GPVNet, points: torch.Tensor, cats: torch.Tensor
) -> None:
    with pytest.raises(NetworkInputError):
        net(points, cats)
    with pytest.raises(NetworkInputError):
        net.forward_pose(points, cats)


def test_forward_pose_casts_points_to_network_dtype(net: GPVNet) -> None:
    points, cats = _points(1, 256, seed=12), torch.tensor([3])
    with torch.inference_mode():
        torch.manual_seed(2)
        ref = net.forward_pose(points, cats)
        torch.manual_seed(2)
        out64 = net.forward_pose(points.double(), cats)
    assert out64.translation.dtype == torch.float64
    torch.testing.assert_close(out64.translation.float(), ref.translation)


def test_forward_pose_in_training_mode_matches_forward() -> None:
    torch.manual_seed(6)
    model = GPVNet().train()
    points, cats = _points(2, 200, seed=13), torch.tensor([0, 2])
    torch.manual_seed(3)
    fast = model.forward_pose(points, cats)
    model.train()  # reset nothing but the cache; BN stats moved once, as forward would
    torch.manual_seed(6)
    again = GPVNet().train()
    torch.manual_seed(3)
    with torch.no_grad():
        full = again(points, cats)
    for field in POSE_FIELDS:
        torch.testing.assert_close(getattr(fast, field), getattr(full, field), msg=field)


def _golden() -> dict:
    import json

    path = Path(__file__).resolve().parents[2] / "data" / "authors_forward_golden.json"
    return json.loads(path.read_text())


@pytest.mark.parametrize("case_index", [0, 1])
def test_forward_reproduces_the_authors_network_outputs(case_index: int) -> None:
    """Same weights, inputs and seed as a run of the authors' own PoseNet9D (golden file)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from golden_weights import golden_points, golden_state_dict

    case = _golden()["cases"][case_index]
    model = GPVNet().eval()
    model.load_state_dict(golden_state_dict(), strict=True)
    points, cats = golden_points(case)
    with torch.inference_mode():
        torch.manual_seed(case["forward_seed"])
        full = model(points, cats)
        torch.manual_seed(case["forward_seed"])
        fast = model.forward_pose(points, cats)
    for name in ("rot_y", "rot_x", "conf_y", "conf_x", "translation", "size_residual"):
        want = torch.tensor(case[name])
        # Float tolerance only: the golden run used 2 threads (other thread counts sum in
        # another order; unit vectors from small raw outputs amplify that to ~1e-5).
        torch.testing.assert_close(getattr(full, name), want, rtol=1e-4, atol=1e-5, msg=name)
        torch.testing.assert_close(getattr(fast, name), want, rtol=1e-4, atol=1e-5, msg=name)
    at = case["point_index"]
    for name in ("recon", "face_normal", "face_distance", "face_confidence"):
        got = getattr(full, name).reshape(points.shape[0], points.shape[1], -1).double()
        torch.testing.assert_close(got.sum(dim=(1, 2)), torch.tensor(case[name + "_sum"],
                                   dtype=torch.float64), rtol=1e-5, atol=1e-4, msg=name)
        torch.testing.assert_close(got.abs().sum(dim=(1, 2)),
                                   torch.tensor(case[name + "_abs_sum"], dtype=torch.float64),
                                   rtol=1e-5, atol=1e-4, msg=name)
        torch.testing.assert_close(got[:, at, :].float(), torch.tensor(case[name + "_at"]),
                                   rtol=1e-4, atol=1e-4, msg=name)


def test_factored_heads_equal_the_conv1d_stacks_on_the_concatenated_feature() -> None:
    """The row-layout heads (first layers from the feature's parts) against the authors'
    formulation: Conv1d over the concatenated (B, 1286 [+3], N) feature, in float64, in
    training mode (batch statistics) with their gradients."""
    from gpv_pose_core.model.network import FaceRecon

    torch.manual_seed(4)
    model = GPVNet().double().train()
    points = _points(2, 160, seed=21).double()
    cats = torch.tensor([1, 5])
    posenet = model.posenet
    centred = points - points.mean(dim=1, keepdim=True)
    torch.manual_seed(2)
    enc = posenet.face_recon.encode(centred)
    feat = FaceRecon.point_features(enc, cats)  # (B, N, 1286)
    feat_t = feat.transpose(1, 2)
    rec = posenet.face_recon
    params = list(model.parameters())

    def plain() -> list[torch.Tensor]:
        green = posenet.rot_green(feat_t)
        red = posenet.rot_red(feat_t)
        ts = posenet.ts(torch.cat([feat, centred], dim=2).transpose(1, 2))
        h = rec.conv1d_block(feat_t)
        recon = rec.recon_head(h).transpose(1, 2)
        glob = enc.f4.max(dim=1)[0].unsqueeze(2).expand(-1, -1, points.shape[1])
        face = rec.face_head(torch.cat([glob, h, centred.transpose(1, 2)], dim=1))
        return [green, red, ts, recon, face.transpose(1, 2)]

    def factored() -> list[torch.Tensor]:
        green, red, ts = posenet.pose_heads(enc, centred, cats)
        recon, face = rec.heads(enc, centred, cats)
        return [green, red, ts, recon, face]

    outs = []
    grads = []
    for fn in (plain, factored):
        torch.manual_seed(9)  # the heads' dropout draws
        out = fn()
        outs.append(out)
        loss = sum((o * torch.linspace(0.5, 1.5, o.numel(), dtype=o.dtype).view(o.shape)).sum()
                   for o in out)
        grads.append(torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True))
    for a, b in zip(*outs, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    for (name, _), ga, gb in zip(model.named_parameters(), *grads, strict=True):
        if ga is None or gb is None:
            assert ga is None and gb is None, name
            continue
        scale = float(ga.abs().max()) + 1e-12
        assert float((ga - gb).abs().max()) <= 1e-8 * scale + 1e-10, name
