"""int8 heads: quantisation against independent arithmetic, the native kernel against its
torch reference, and the int8 fast path against fp32."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gpv_pose_core.model.network import GPVNet
from gpv_pose_core.model.ops import gcn3d_kernels as k


def test_weight_quantisation_per_column_and_packing():
    gen = torch.Generator().manual_seed(0)
    w = torch.randn(8, 32, generator=gen)
    w[:, 3] = 0.0  # an all-zero column keeps scale 1
    q = k.i8_quantize_weights(w)
    want_scale = np.abs(w.numpy()).max(axis=0) / 63.0  # 7-bit weights
    want_scale[3] = 1.0
    np.testing.assert_allclose(q.scale.numpy(), want_scale, rtol=1e-6)
    np.testing.assert_array_equal(q.q.numpy(), np.rint(w.numpy() / want_scale).astype(np.int8))
    assert q.q.abs().max() == 63
    # packed[nb, kq, l, i] = q[4 kq + i, 8 nb + l]
    for nb, kq, lane, i in [(0, 0, 0, 0), (3, 1, 7, 3), (2, 0, 5, 2)]:
        assert q.packed[nb, kq, lane, i] == q.q[4 * kq + i, 8 * nb + lane]
    with pytest.raises(ValueError, match="K % 4"):
        k.i8_quantize_weights(torch.randn(6, 32))


@pytest.mark.parametrize("width", [1, 7, 8, 37, 256])
def test_native_row_quantisation_equals_the_torch_reference(width: int) -> None:
    """Bit for bit, on the native kernel of whichever level runs (the ISA tests run this file
    under each): random non-negative rows, an all-zero row, exact half steps (which round to
    even) and negative entries (clamped to 0)."""
    gen = torch.Generator().manual_seed(width)
    x = torch.rand(67, width, generator=gen) * torch.logspace(-4, 2, 67).unsqueeze(1)
    x[3] = 0.0
    x[5, :] = torch.arange(width, dtype=torch.float32) * 0.5  # max (width-1)/2: half steps
    x[6, 0] = -0.25
    got = k.i8_quantize_rows(x)
    want = k._i8_quantize_rows_reference(x)
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
    lib = k.native_kernels()
    if lib is not None:  # the kernel itself, as i8_quantize_rows calls it
        q, scale = torch.empty(x.shape, dtype=torch.uint8), torch.empty(x.shape[0])
        lib.gpv_i8_quantize_rows(x.data_ptr(), x.shape[0], width, q.data_ptr(),
                                 scale.data_ptr(), 2)
        assert torch.equal(q, want[0]) and torch.equal(scale, want[1])
    # a strided input is made contiguous first
    assert torch.equal(k.i8_quantize_rows(torch.cat([x, x], dim=1)[:, :width])[0], want[0])


def test_row_quantisation_is_seven_bit_and_round_half_even():
    x = torch.tensor([[0.0, 1.0, 2.0, 0.5], [0.0, 0.0, 0.0, 0.0], [1.27, 0.005, 0.015, 0.0]])
    q, s = k.i8_quantize_rows(x)
    assert q.dtype == torch.uint8 and int(q.max()) <= 127
    np.testing.assert_allclose(s.numpy(), [2.0 / 127, 1.0, 1.27 / 127], rtol=1e-6)
    np.testing.assert_array_equal(q[0].numpy(), [0, 64, 127, 32])  # 63.5 -> 64 (even), 31.75
    assert q[1].sum() == 0
    np.testing.assert_array_equal(q[2].numpy(), [127, 0, 2, 0])  # 0.5 -> 0, 1.5 -> 2


def test_affine_row_quantisation_spans_each_rows_range():
    x = torch.tensor([[0.0, -1.2, 2.0, 0.5], [3.0, 3.0, 3.0, 3.0], [-6.35, 0.0, -0.05, 6.35]])
    q, s, low = k.i8_quantize_affine_rows(x)
    assert q.dtype == torch.uint8 and int(q.max()) <= 127
    np.testing.assert_allclose(low.numpy(), [-1.2, 3.0, -6.35], rtol=1e-6)
    np.testing.assert_allclose(s.numpy(), [3.2 / 127, 1.0, 0.1], rtol=1e-5)
    # (x - low) / scale: 1.2 / (3.2/127) = 47.625 -> 48, 1.7 -> 67.47 -> 67, 63.5 -> 64 (even)
    np.testing.assert_array_equal(q[0].numpy(), [48, 0, 127, 67])
    np.testing.assert_array_equal(q[1].numpy(), [0] * 4)  # a constant row is its low
    np.testing.assert_array_equal(q[2].numpy(), [0, 64, 63, 127])
    np.testing.assert_allclose((q.float() * s[:, None] + low[:, None]).numpy(), x.numpy(),
                               atol=float(s.max()) / 2 + 1e-6)
    with pytest.raises(ValueError, match="fp32"):
        k.i8_quantize_affine_rows(x.double())


@pytest.mark.parametrize("m", [81, 4])
def test_affine_matmul_equals_integer_arithmetic(m):
    """The integers' product plus each row's low times the weights' column sums is the
    product of the dequantised rows: against int64 sums and float64 arithmetic."""
    gen = torch.Generator().manual_seed(m)
    x = torch.randn(m, 512, generator=gen) * torch.rand(m, 1, generator=gen)
    xq, sx, low = k.i8_quantize_affine_rows(x)
    w = k.i8_quantize_weights(torch.randn(512, 96, generator=gen) * 0.05)
    sums = k.i8_column_sums(w)
    got = k.i8_matmul_affine(xq, sx, low, w, sums)
    wq = w.q.numpy().astype(np.int64)
    exact = xq.numpy().astype(np.int64) @ wq
    want = (exact * sx.double().numpy()[:, None] + low.double().numpy()[:, None] * wq.sum(0)) \
        * w.scale.double().numpy()
    assert got.shape == (m, 96)
    np.testing.assert_allclose(got.double().numpy(), want, rtol=0,
                               atol=float(np.abs(want).max()) * 1e-5)
    near = x @ (w.q.float() * w.scale)  # the fp32 product it stands for, up to 7-bit rows
    assert (got - near).abs().max() < 0.02 * near.abs().max()
    with pytest.raises(ValueError, match="column sums"):
        k.i8_matmul_affine(xq, sx, low, w, sums[:-1])


@pytest.fixture(params=["multiply-add", "vnni"])
def int8_dot(request):
    """Run a test with each way the native int8 tile sums (``vpmaddubsw`` / ``vpmaddwd``, or
    the dot-product instruction where this level's build and the CPU have one)."""
    if k.native_kernels() is None:
        pytest.skip(f"native kernels: {k.native_kernels_status()}")
    before = k.native_kernels_info().get("int8_dot", "multiply-add").startswith("vnni")
    on = k.set_int8_vnni(request.param == "vnni")
    if on != (request.param == "vnni"):
        k.set_int8_vnni(before)
        pytest.skip("no dot-product (VNNI) variant for this level and CPU")
    yield request.param
    k.set_int8_vnni(before)


def _operands(seed: int, batch: int = 3, count: int = 130, k1: int = 64, width: int = 32):
    gen = torch.Generator().manual_seed(seed)
    m, n1, c = batch * count, 3 * width, 16
    x = torch.rand(m, k1, generator=gen) * torch.rand(m, 1, generator=gen) * 3
    xq, sx = k.i8_quantize_rows(x)
    w1 = k.i8_quantize_weights(torch.randn(k1, n1, generator=gen) * 0.1)
    w2 = k.i8_stack_heads(tuple(
        k.i8_quantize_weights(torch.randn(width, c, generator=gen) * 0.1) for _ in range(3)))
    p = torch.randn(m, 3, generator=gen) * 0.05
    pw = torch.randn(3, n1, generator=gen)
    a1 = torch.randn(40, n1, generator=gen) * 0.3
    a2 = torch.randn(9, n1, generator=gen) * 0.3
    i1 = torch.randint(0, 40, (m,), generator=gen)
    i2 = torch.randint(0, 9, (m,), generator=gen)
    return (xq, sx, w1, p, pw, a1, i1, a2, i2, w2, count), x


@pytest.mark.parametrize("count", [130, 128, 7])
def test_native_heads_equal_the_torch_reference(count, int8_dot):
    args, _ = _operands(1, count=count)
    got = k.i8_heads(*args)
    want = k._i8_heads_reference(*args)
    assert got.shape == (3, 3, 16)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


def test_reference_heads_against_float_arithmetic():
    """The reference is the stated arithmetic: dequantised first layer, ReLU, 7-bit hidden
    rows, dequantised second layer, max over each cloud (float64 here)."""
    (xq, sx, w1, p, pw, a1, i1, a2, i2, w2, count), _ = _operands(2)
    z = (xq.double() @ w1.q.double()) * sx.double()[:, None] * w1.scale.double()
    z = z + p.double() @ pw.double() + a1.double()[i1] + a2.double()[i2]
    h = z.clamp(min=0)
    got = k._i8_heads_reference(xq, sx, w1, p, pw, a1, i1, a2, i2, w2, count)
    width = h.shape[1] // 3
    for j, head in enumerate(w2.heads):
        hj = h[:, j * width : (j + 1) * width]
        scale = hj.max(dim=1).values / 127
        scale[scale == 0] = 1
        hq = torch.round(hj / scale[:, None])
        want = ((hq @ head.q.double()) * scale[:, None] * head.scale.double())
        want = want.view(-1, count, want.shape[1]).amax(dim=1)
        # fp32 and float64 hidden values may round to neighbouring 7-bit levels where one lies
        # at a half step (the ATen level changes the fp32 sums' order): such a flip moves an
        # output by at most one level times its largest weight. Anything else must match.
        one_level = float(scale.max() * (head.q.abs().amax(dim=0) * head.scale).max())
        diff = (got[j].double() - want).abs()
        assert float(diff.max()) <= one_level, (float(diff.max()), one_level)
        assert float((diff > 1e-5 + 1e-4 * want.abs()).double().mean()) <= 0.05


def test_heads_refuse_mismatched_operands():
    args, _ = _operands(3)
    bad = list(args)
    bad[-1] = 7  # rows not a multiple of the cloud size
    with pytest.raises(ValueError, match="mismatched"):
        k.i8_heads(*bad)
    bad = list(args)
    bad[6] = bad[6] + 100  # index outside a1
    with pytest.raises(ValueError, match="row index"):
        k.i8_heads(*bad)


@pytest.mark.parametrize("m", [320, 81, 3])  # rows padded to fours inside the kernel
def test_matmul_native_equals_integer_arithmetic(m, int8_dot):
    gen = torch.Generator().manual_seed(m)
    x = torch.rand(m, 512, generator=gen) * torch.rand(m, 1, generator=gen)
    xq, sx = k.i8_quantize_rows(x)
    w = k.i8_quantize_weights(torch.randn(512, 96, generator=gen) * 0.05)
    got = k.i8_matmul(xq, sx, w)
    exact = xq.numpy().astype(np.int64) @ w.q.numpy().astype(np.int64)  # independent sums
    want = (torch.from_numpy(exact).float() * sx[:, None]) * w.scale
    assert got.shape == (m, 96)
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    # and close to the fp32 product it stands for
    torch.testing.assert_close(got, x @ (w.q.float() * w.scale), rtol=0.02, atol=0.02)
    with pytest.raises(ValueError, match="mismatched"):
        k.i8_matmul(xq, sx, k.i8_quantize_weights(torch.randn(256, 96)))


def test_dot_product_tile_equals_multiply_add_at_the_extremes():
    """vpdpbusd sums four products per lane without saturating; vpmaddubsw pair sums, added two
    at a time in int16, saturate only above 32767, which 7-bit activations times 7-bit weights
    never reach: the two tiles give the same int32 sums, here with every activation at 127 and
    weights at +-63 (the largest sums)."""
    if k.native_kernels() is None:
        pytest.skip(f"native kernels: {k.native_kernels_status()}")
    before = k.native_kernels_info().get("int8_dot", "multiply-add").startswith("vnni")
    try:
        if not k.set_int8_vnni(True):
            pytest.skip("no dot-product (VNNI) variant for this level and CPU")
        gen = torch.Generator().manual_seed(5)
        xq = torch.full((8, 256), 127, dtype=torch.uint8)
        xq[4:] = torch.randint(0, 128, (4, 256), generator=gen, dtype=torch.uint8)
        sx = torch.ones(8)
        signs = torch.where(torch.rand(256, 32, generator=gen) < 0.5, -1.0, 1.0)
        signs[:, :16] = 1.0  # all-positive columns: the largest sums
        w = k.i8_quantize_weights(signs)
        assert int(w.q.abs().min()) == 63
        vnni = k.i8_matmul(xq, sx, w)
        k.set_int8_vnni(False)
        madd = k.i8_matmul(xq, sx, w)
        exact = xq.numpy().astype(np.int64) @ w.q.numpy().astype(np.int64)
        want = torch.from_numpy(exact).float() * w.scale
        assert torch.equal(vnni, madd) and torch.equal(madd, want)
    finally:
        k.set_int8_vnni(before)


@pytest.mark.parametrize("k_in", [256, 260])  # an even and an odd number of 4-byte quads
def test_multiply_add_tile_is_exact_at_the_extremes(k_in: int) -> None:
    """The AVX2 tile adds two vpmaddubsw pair sums in int16 before widening: exact as long as
    activations stay in 0..127 and weights in -63..63 (i8_quantize_weights). Every activation
    at 127 against all-positive and all-negative weight columns (the largest sums), and random
    rows, against exact int64 products."""
    gen = torch.Generator().manual_seed(9)
    xq = torch.full((8, k_in), 127, dtype=torch.uint8)
    xq[4:] = torch.randint(0, 128, (4, k_in), generator=gen, dtype=torch.uint8)
    signs = torch.where(torch.rand(k_in, 48, generator=gen) < 0.5, -1.0, 1.0)
    signs[:, :16] = 1.0
    signs[:, 16:32] = -1.0
    w = k.i8_quantize_weights(signs)
    assert int(w.q.abs().min()) == 63 and int(w.q.abs().max()) == 63
    got = k.i8_matmul(xq, torch.ones(8), w)
    exact = xq.numpy().astype(np.int64) @ w.q.numpy().astype(np.int64)
    assert np.abs(exact).max() == 127 * 63 * k_in
    assert torch.equal(got, torch.from_numpy(exact).float() * w.scale)


@pytest.mark.parametrize(
    "flag,cpu,env,expected",
    [
        ("avx_vnni", {"avx2", "avx_vnni"}, {}, True),            # e.g. Intel Alder Lake
        ("avx_vnni", {"avx2"}, {}, False),                       # e.g. AMD Zen 3
        ("avx512_vnni", {"avx512f", "avx512_vnni"}, {}, True),   # e.g. Ice Lake, Zen 4
        ("avx_vnni", {"avx2", "avx_vnni"}, {"GPV_POSE_ISA": "avx2"}, False),  # plain AVX2
        ("avx_vnni", {"avx2", "avx_vnni"}, {"GPV_POSE_ISA": "avx2", "GPV_POSE_VNNI": "1"},
         True),
        ("avx_vnni", {"avx2", "avx_vnni"}, {"GPV_POSE_VNNI": "0"}, False),
        ("", {"avx2", "avx_vnni"}, {}, False),                   # the generic build
    ],
)
def test_int8_vnni_choice(flag, cpu, env, expected):
    assert k.int8_vnni_wanted(flag, frozenset(cpu), env) is expected


def test_int8_vnni_refuses_what_it_cannot_run():
    with pytest.raises(ValueError, match="lacks avx_vnni"):
        k.int8_vnni_wanted("avx_vnni", frozenset({"avx2"}), {"GPV_POSE_VNNI": "1"})
    with pytest.raises(ValueError, match="no VNNI variant"):
        k.int8_vnni_wanted("", frozenset({"avx2"}), {"GPV_POSE_VNNI": "1"})
    with pytest.raises(ValueError, match="use 0 or 1"):
        k.int8_vnni_wanted("avx_vnni", frozenset({"avx_vnni"}), {"GPV_POSE_VNNI": "yes"})


def test_int8_fast_path_close_to_fp32():
    torch.manual_seed(0)
    net = GPVNet().eval()
    with torch.no_grad():  # realistic BatchNorm statistics
        for module in net.modules():
            if isinstance(module, torch.nn.BatchNorm1d):
                module.running_var.uniform_(0.5, 2.0)
                module.running_mean.uniform_(-0.2, 0.2)
    gen = torch.Generator().manual_seed(5)
    points = torch.randn(4, 256, 3, generator=gen) * torch.tensor([0.04, 0.06, 0.03])
    points += torch.tensor([0.05, -0.02, 0.7])
    category = torch.tensor([0, 2, 4, 5])
    outs = {}
    for precision in ("fp32", "int8"):
        torch.manual_seed(11)  # the same pooling draws
        outs[precision] = net.forward_pose(points, category, precision=precision)
    fp32, int8 = outs["fp32"], outs["int8"]
    for name in ("rot_y", "rot_x"):
        cos = (getattr(fp32, name) * getattr(int8, name)).sum(dim=1).clamp(-1, 1)
        assert torch.rad2deg(torch.acos(cos)).max() < 2.0, name
    assert (fp32.translation - int8.translation).abs().max() < 3e-3
    # 7-bit weights: 3.2 mm here at most (2.4 mm with 8-bit ones); trained models' NOCS means
    # stay within 0.8 of fp32 (docs/performance.md)
    assert (fp32.size_residual - int8.size_residual).abs().max() < 4e-3
    torch.testing.assert_close(int8.conf_y, fp32.conf_y, atol=0.02, rtol=0)


def _trained_like_net() -> GPVNet:
    torch.manual_seed(0)
    net = GPVNet().eval()
    with torch.no_grad():
        for module in net.modules():
            if isinstance(module, torch.nn.BatchNorm1d):
                module.running_var.uniform_(0.5, 2.0)
                module.running_mean.uniform_(-0.2, 0.2)
    return net


@pytest.mark.parametrize("conv", [0, 1, 2, 3])
def test_int8_graph_convolution_is_the_fp32_one_on_dequantised_operands(conv):
    """At int8 a graph convolution's ``X @ W`` is the product of the 7-bit rows and int8
    weights: the same convolution in fp32 on the dequantised features and weights agrees to
    float rounding (the neighbour maxima, sums and BatchNorm are shared fp32 code)."""
    from gpv_pose_core.model import fast_path
    from gpv_pose_core.model.ops import gcn3d, reference

    assert conv in fast_path._I8_CONVS
    net = _trained_like_net()
    fw8 = fast_path._build_fast_weights(net, ("test",), low=False, int8=True)
    assert fw8.i8_conv is not None and fw8.i8_w4 is not None
    wq = fw8.i8_conv[conv]
    assert wq is not None
    gen = torch.Generator().manual_seed(conv)
    vertices = torch.randn(2, 64, 3, generator=gen) * 0.05
    idx = gcn3d.neighbor_indices(vertices, 8)
    dirs = gcn3d.neighbor_directions(vertices, idx).reshape(2 * 64, 8, 3)
    rows = reference.flat_neighbor_index(idx)
    cin = fw8.conv_w[conv].shape[0]
    features = torch.rand(2 * 64, cin, generator=gen) * torch.rand(2 * 64, 1, generator=gen)
    bn = conv if conv < 3 else None
    got = fast_path._graph_conv(fw8, conv, dirs, rows, features, bn=bn)
    xq, sx = k.i8_quantize_rows(features)
    dequantised = fw8._replace(
        conv_w=tuple((wq.q.float() * wq.scale) if i == conv else w
                     for i, w in enumerate(fw8.conv_w)),
        i8_conv=None,
    )
    want = fast_path._graph_conv(dequantised, conv, dirs, rows, xq.float() * sx[:, None], bn=bn)
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)
    # and near the fp32 convolution it stands for
    fp32 = fast_path._graph_conv(fw8._replace(i8_conv=None), conv, dirs, rows, features, bn=bn)
    assert (got - fp32).abs().max() < 0.05 * fp32.abs().max()


def test_int8_level2_term_is_the_affine_product():
    """The level-2 first-layer term ``f4 W4`` with the fast path's int8 weights (signed rows,
    quantised over their own range) equals the fp32 product of the dequantised operands to
    float rounding, and stays near the fp32 term."""
    from gpv_pose_core.model import fast_path

    net = _trained_like_net()
    fw8 = fast_path._build_fast_weights(net, ("test",), low=False, int8=True)
    assert fw8.i8_w4 is not None and fw8.i8_w4_sums is not None
    f4 = torch.randn(80, 512, generator=torch.Generator().manual_seed(4))
    q, s, low = k.i8_quantize_affine_rows(f4)
    got = k.i8_matmul_affine(q, s, low, fw8.i8_w4, fw8.i8_w4_sums)
    w4 = fw8.i8_w4.q.float() * fw8.i8_w4.scale
    want = (q.float() * s[:, None] + low[:, None]) @ w4
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)
    assert (got - f4 @ fw8.w4).abs().max() < 0.05 * (f4 @ fw8.w4).abs().max()
