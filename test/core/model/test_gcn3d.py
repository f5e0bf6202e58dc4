"""3D-GCN blocks against naive per-vertex loops written independently here."""

from __future__ import annotations

import math

import pytest
import torch

from gpv_pose_core.model.ops import gcn3d, gcn3d_kernels, reference


def _naive_neighbors(points: torch.Tensor, k: int) -> list[list[list[int]]]:
    """k nearest other vertices per vertex, by explicit distance sorting (no ties expected)."""
    out = []
    for cloud in points.double():
        rows = []
        for i in range(cloud.shape[0]):
            dists = [(float(((cloud[j] - cloud[i]) ** 2).sum()), j) for j in range(cloud.shape[0])]
            dists.sort()
            rows.append([j for _, j in dists if j != i][:k])
        out.append(rows)
    return out


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm()


@pytest.fixture()
def cloud() -> torch.Tensor:
    gen = torch.Generator().manual_seed(3)
    return torch.rand(2, 24, 3, generator=gen, dtype=torch.float64)


def test_neighbor_indices_match_sorted_distances(cloud: torch.Tensor) -> None:
    got = gcn3d.neighbor_indices(cloud, 5)
    assert got.shape == (2, 24, 5)
    assert got.tolist() == _naive_neighbors(cloud, 5)


def test_nearest_indices_match_argmin(cloud: torch.Tensor) -> None:
    source = cloud[:, :7]
    got = gcn3d.nearest_indices(cloud, source)
    for b in range(2):
        for i in range(24):
            d = [float(((cloud[b, i] - source[b, j]) ** 2).sum()) for j in range(7)]
            assert got[b, i].item() == min(range(7), key=d.__getitem__)


def test_surface_conv_matches_loop(cloud: torch.Tensor) -> None:
    torch.manual_seed(0)
    conv = gcn3d.SurfaceConv(kernel_num=4, support_num=3).double()
    index = gcn3d.neighbor_indices(cloud, 4)
    got = conv(index, cloud)
    dirs = conv.directions.detach()
    expected = torch.zeros(2, 24, 4, dtype=torch.float64)
    for b in range(2):
        for i in range(24):
            for c in range(4):
                total = 0.0
                for s in range(3):
                    sup = _unit(dirs[:, s * 4 + c])
                    best = -math.inf
                    for j in index[b, i].tolist():
                        d = _unit(cloud[b, j] - cloud[b, i])
                        best = max(best, max(0.0, float(d @ sup)))
                    total += best
                expected[b, i, c] = total
    torch.testing.assert_close(got.detach(), expected)


def test_graph_conv_matches_loop(cloud: torch.Tensor) -> None:
    torch.manual_seed(1)
    cin, cout, sup_n = 5, 3, 2
    conv = gcn3d.GraphConv(cin, cout, sup_n).double()
    feats = torch.randn(2, 24, cin, dtype=torch.float64)
    index = gcn3d.neighbor_indices(cloud, 4)
    got = conv(index, cloud, feats).detach()
    w, bias, dirs = (p.detach() for p in (conv.weights, conv.bias, conv.directions))
    expected = torch.zeros(2, 24, cout, dtype=torch.float64)
    for b in range(2):
        for i in range(24):
            for c in range(cout):
                value = float(feats[b, i] @ w[:, c] + bias[c])
                for s in range(sup_n):
                    col = cout + s * cout + c
                    sup = _unit(dirs[:, s * cout + c])
                    best = -math.inf
                    for j in index[b, i].tolist():
                        theta = max(0.0, float(_unit(cloud[b, j] - cloud[b, i]) @ sup))
                        support_value = float(feats[b, j] @ w[:, col] + bias[col])
                        best = max(best, theta * support_value)
                    value += best
                expected[b, i, c] = value
    torch.testing.assert_close(got, expected)


def test_pool_matches_loop_and_draws_randperm(cloud: torch.Tensor) -> None:
    feats = torch.randn(2, 24, 6, dtype=torch.float64)
    torch.manual_seed(5)
    v_pool, f_pool = gcn3d.GraphPool()(cloud, feats)
    torch.manual_seed(5)
    keep = torch.randperm(24)[: 24 // 4]
    neighbors = _naive_neighbors(cloud, 4)
    assert v_pool.shape == (2, 6, 3) and f_pool.shape == (2, 6, 6)
    for b in range(2):
        for out_i, i in enumerate(keep.tolist()):
            assert torch.equal(v_pool[b, out_i], cloud[b, i])
            expected = torch.stack([feats[b, j] for j in neighbors[b][i]]).max(dim=0)[0]
            assert torch.equal(f_pool[b, out_i], expected)


def test_pool_gradient_equals_pooling_every_vertex_then_keeping(cloud: torch.Tensor) -> None:
    """Only the kept vertices are reduced: the same values and feature gradients as the max
    over every vertex's neighbours followed by the keep."""
    feats = torch.randn(2, 24, 6, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(2, 6, 6, dtype=torch.float64)
    torch.manual_seed(9)
    _, pooled = gcn3d.GraphPool()(cloud, feats)
    torch.manual_seed(9)
    keep = torch.randperm(24)[: 24 // 4]
    index = gcn3d.neighbor_indices(cloud, 4)
    plain = gcn3d.gather_rows(feats, index).max(dim=2)[0][:, keep, :]
    assert torch.equal(pooled, plain)
    (got,) = torch.autograd.grad((pooled * weight).sum(), feats)
    (want,) = torch.autograd.grad((plain * weight).sum(), feats)
    assert torch.equal(got, want)


def test_gather_rows_matches_indexing() -> None:
    table = torch.arange(2 * 5 * 3, dtype=torch.float32).reshape(2, 5, 3)
    index = torch.tensor([[[0, 4], [1, 1]], [[3, 2], [0, 0]]])
    got = gcn3d.gather_rows(table, index)
    assert got.shape == (2, 2, 2, 3)
    for b in range(2):
        for i in range(2):
            for j in range(2):
                assert torch.equal(got[b, i, j], table[b, index[b, i, j]])


def _rows_inputs(cloud: torch.Tensor, k: int, width: int):
    pts = cloud.float()
    index = gcn3d.neighbor_indices(pts, k)
    dirs = gcn3d.neighbor_directions(pts, index)
    rows = dirs.reshape(-1, k, 3)
    return pts, index, rows, reference.flat_neighbor_index(index)


@pytest.mark.parametrize("native", [False, True])
def test_row_kernels_equal_modules(cloud: torch.Tensor, native: bool, monkeypatch) -> None:
    if native and gcn3d_kernels.native_kernels() is None:
        pytest.skip(f"native kernels: {gcn3d_kernels.native_kernels_status()}")
    if not native:
        monkeypatch.setenv("GPV_POSE_NATIVE_KERNELS", "0")
    torch.manual_seed(2)
    surf = gcn3d.SurfaceConv(kernel_num=6, support_num=3)
    conv = gcn3d.GraphConv(4, 6, 3)
    pts, index, dirs, rows = _rows_inputs(cloud, 5, 18)
    feats = torch.randn(2, 24, 4)
    with torch.no_grad():
        expected_surf = surf(index, pts).reshape(-1, 6)
        expected_conv = conv(index, pts, feats).reshape(-1, 6)
        unit_s = torch.nn.functional.normalize(surf.directions, dim=0)
        unit_c = torch.nn.functional.normalize(conv.directions, dim=0)
        y = feats.reshape(-1, 4) @ conv.weights + conv.bias
        got_surf = gcn3d_kernels.surface_rows(dirs, unit_s, 3)
        # The support part is passed as a strided column slice of y.
        got_conv = gcn3d_kernels.graph_rows(dirs, rows, y[:, 6:], unit_c, 3) + y[:, :6]
    torch.testing.assert_close(got_surf, expected_surf)
    torch.testing.assert_close(got_conv, expected_conv)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_gather_add_relu_matches_indexing(dtype: torch.dtype) -> None:
    gen = torch.Generator().manual_seed(9)
    a0 = torch.randn(37, 40, generator=gen)
    a1 = torch.randn(11, 40, generator=gen)
    a2 = torch.randn(5, 40, generator=gen)
    i1 = torch.randint(0, 11, (37,), generator=gen)
    i2 = torch.randint(0, 5, (37,), generator=gen)
    # Independent: explicit per-row loop in float64 of the same (rounded) inputs.
    b0, b1, b2 = (t.to(dtype) for t in (a0, a1, a2))
    expected = torch.stack(
        [
            (b0[r].double() + b1[i1[r]].double() + b2[i2[r]].double()).clamp(min=0)
            for r in range(37)
        ]
    )
    out = torch.empty(37, 40, dtype=dtype)
    got = gcn3d_kernels.gather_add_relu(b0, b1, i1, b2, i2, out=out)
    assert got.data_ptr() == out.data_ptr() and got.dtype == dtype
    tol = {"atol": 1e-6, "rtol": 1e-6} if dtype == torch.float32 else {"atol": 2e-2, "rtol": 1e-2}
    torch.testing.assert_close(got.double(), expected, **tol)
    if dtype == torch.bfloat16:
        # Summed in fp32 left to right, rounded once to nearest even: exactly torch's rounding
        # of the same fp32 sum (vector and scalar columns alike: 40 = 2 * 16 + 8).
        fp32_sum = (b0.float() + b1.float()[i1]) + b2.float()[i2]
        assert torch.equal(got, fp32_sum.clamp(min=0).to(torch.bfloat16))


@pytest.mark.parametrize("native", [False, True])
def test_row_kernels_wide_blocks_and_tail(cloud: torch.Tensor, native: bool, monkeypatch) -> None:
    """Widths over the native kernels' 64-column blocks plus a remainder (3 * 70 = 210)."""
    if native and gcn3d_kernels.native_kernels() is None:
        pytest.skip(f"native kernels: {gcn3d_kernels.native_kernels_status()}")
    if not native:
        monkeypatch.setenv("GPV_POSE_NATIVE_KERNELS", "0")
    torch.manual_seed(5)
    surf = gcn3d.SurfaceConv(kernel_num=70, support_num=3)
    conv = gcn3d.GraphConv(8, 70, 3)
    pts, index, dirs, rows = _rows_inputs(cloud, 6, 210)
    feats = torch.randn(2, 24, 8)
    with torch.no_grad():
        expected_surf = surf(index, pts).reshape(-1, 70)
        expected_conv = conv(index, pts, feats).reshape(-1, 70)
        unit_s = torch.nn.functional.normalize(surf.directions, dim=0)
        unit_c = torch.nn.functional.normalize(conv.directions, dim=0)
        y = feats.reshape(-1, 8) @ conv.weights + conv.bias
        got_surf = gcn3d_kernels.surface_rows(dirs, unit_s, 3)
        got_conv = gcn3d_kernels.graph_rows(dirs, rows, y[:, 70:], unit_c, 3) + y[:, :70]
    torch.testing.assert_close(got_surf, expected_surf)
    torch.testing.assert_close(got_conv, expected_conv)


def _sorted_smallest(dist: torch.Tensor, k: int) -> list[list[list[int]]]:
    """k smallest per row by a stable Python sort (lower index first among equal values)."""
    return [
        [sorted(range(len(row)), key=lambda c, row=row: (row[c], c))[:k] for row in cloud]
        for cloud in dist.tolist()
    ]


@pytest.mark.parametrize("native", [False, True])
def test_smallest_k_matches_sorting(native: bool, monkeypatch) -> None:
    if native and gcn3d_kernels.native_kernels() is None:
        pytest.skip(f"native kernels: {gcn3d_kernels.native_kernels_status()}")
    if not native:
        monkeypatch.setenv("GPV_POSE_NATIVE_KERNELS", "0")
    gen = torch.Generator().manual_seed(11)
    dist = torch.rand(3, 40, 57, generator=gen)
    expected = _sorted_smallest(dist, 6)
    assert gcn3d_kernels.smallest_k(dist, 6).tolist() == expected
    rows = torch.tensor([5, 0, 39, 17])
    got = gcn3d_kernels.smallest_k(dist, 6, rows)
    assert got.shape == (3, 4, 6)
    assert got.tolist() == [[cloud[r] for r in rows.tolist()] for cloud in expected]
    # k = 1 is the argmin.
    assert gcn3d_kernels.smallest_k(dist, 1)[:, :, 0].tolist() == dist.argmin(dim=2).tolist()


@pytest.mark.parametrize("native", [False, True])
def test_smallest_k_ties_by_index_and_nan_last(native: bool, monkeypatch) -> None:
    if native and gcn3d_kernels.native_kernels() is None:
        pytest.skip(f"native kernels: {gcn3d_kernels.native_kernels_status()}")
    if not native:
        monkeypatch.setenv("GPV_POSE_NATIVE_KERNELS", "0")
    nan = float("nan")
    dist = torch.tensor(
        [
            [
                [3.0, 1.0, 1.0, 0.5, 1.0, 2.0],  # a tie at the 3rd: the lower indices
                [1.0, nan, 0.0, 2.0, 0.0, 5.0],  # the two nearest equal
                [1.0, nan, 0.0, 2.0, 0.5, 5.0],  # no tie: NaN is never selected
                [0.0, 0.0, 0.0, 0.5, 1.0, 2.0],  # a tie at the first and the 3rd
                [-0.0, 0.0, 2.0, -0.0, 1.0, 2.0],  # -0.0 equals 0.0
            ]
        ]
    )
    got = gcn3d_kernels.smallest_k(dist, 3)
    assert got[0].tolist() == [[3, 1, 2], [2, 4, 0], [2, 4, 0], [0, 1, 2], [0, 1, 3]]
    # Too few numbers: NaN after them, in index order.
    few = torch.tensor([[[nan, 1.0, nan, nan]]])
    assert gcn3d_kernels.smallest_k(few, 3)[0, 0].tolist() == [1, 0, 2]
    infs = torch.tensor([[[float("inf"), 1.0, nan, float("inf")]]])
    assert gcn3d_kernels.smallest_k(infs, 3)[0, 0].tolist() == [1, 0, 3]


def test_reference_smallest_k_is_a_stable_sort() -> None:
    """Against Python's stable sort on rows with many equal values, every k up to the width,
    and against torch.topk where the values are distinct."""
    gen = torch.Generator().manual_seed(3)
    dist = torch.randint(0, 6, (2, 30, 9), generator=gen).float()
    for k in range(1, 10):
        assert reference.smallest_k(dist, k).tolist() == _sorted_smallest(dist, k), k
    distinct = torch.rand(4, 50, 40, generator=gen, dtype=torch.float64)
    for k in (1, 10, 39, 40):
        want = torch.topk(distinct, k, dim=-1, largest=False)[1]
        assert torch.equal(reference.smallest_k(distinct, k), want), k
    # Any leading shape; a CUDA-style caller would pass a device tensor the same way.
    assert reference.smallest_k(dist[0, 0], 4).tolist() == _sorted_smallest(dist[:1, :1], 4)[0][0]


def test_cross_sq_dist_matches_explicit(cloud: torch.Tensor) -> None:
    other = cloud[:, :7, :] * 0.5
    expected = ((cloud.unsqueeze(2) - other.unsqueeze(1)) ** 2).sum(dim=-1)
    torch.testing.assert_close(reference.cross_sq_dist(cloud, other), expected)
    assert gcn3d.nearest_indices(cloud, other).tolist() == expected.argmin(dim=2).tolist()


@pytest.mark.parametrize("native", [False, True])
def test_gather_add_relu_f32_from_bf16_column_slices(native: bool, monkeypatch) -> None:
    if native and gcn3d_kernels.native_kernels() is None:
        pytest.skip(f"native kernels: {gcn3d_kernels.native_kernels_status()}")
    if not native:
        monkeypatch.setenv("GPV_POSE_NATIVE_KERNELS", "0")
    gen = torch.Generator().manual_seed(13)
    full0 = torch.randn(9, 50, generator=gen).to(torch.bfloat16)
    full1 = torch.randn(4, 50, generator=gen).to(torch.bfloat16)
    full2 = torch.randn(3, 50, generator=gen).to(torch.bfloat16)
    i1 = torch.randint(0, 4, (9,), generator=gen)
    i2 = torch.randint(0, 3, (9,), generator=gen)
    cols = slice(10, 43)  # strided column slices of wider tables
    got = gcn3d_kernels.gather_add_relu_f32(full0[:, cols], full1[:, cols], i1, full2[:, cols], i2)
    assert got.dtype == torch.float32 and got.shape == (9, 33)
    # Independent: per-row float64 sums of the bf16 values (exact in fp32 up to its rounding).
    expected = torch.stack(
        [
            (
                full0[r, cols].double() + full1[i1[r], cols].double() + full2[i2[r], cols].double()
            ).clamp(min=0)
            for r in range(9)
        ]
    )
    torch.testing.assert_close(got.double(), expected, atol=1e-6, rtol=1e-6)


def _need_native() -> None:
    if gcn3d_kernels.native_kernels() is None:
        pytest.skip(f"native kernels: {gcn3d_kernels.native_kernels_status()}")


@pytest.mark.parametrize("native", [False, True])
@pytest.mark.parametrize("quantised", [False, True])
def test_knn_matches_the_reference_selection_on_the_reference_tables(
    native: bool, quantised: bool, monkeypatch
) -> None:
    if native:
        _need_native()
    else:
        monkeypatch.setenv("GPV_POSE_NATIVE_KERNELS", "0")
    gen = torch.Generator().manual_seed(5)
    cloud = torch.randn(3, 300, 3, generator=gen) * torch.tensor([0.05, 0.08, 0.03])
    if quantised:  # a 5 mm grid: many exactly equal distances and duplicate points
        cloud = torch.round(cloud * 200) / 200
    other = cloud[:, ::7, :] + 0.001
    rows = torch.tensor([0, 299, 17, 150])
    for target, source, same, k, subset in (
        (cloud, cloud, True, 11, None),
        (cloud, cloud, True, 5, rows),
        (cloud, other, False, 1, None),
        (cloud, other, False, 3, rows),
    ):
        table = (reference.self_sq_dist(source) if same
                 else reference.cross_sq_dist(target, source))
        if subset is not None:
            table = table[:, subset, :]
        got = gcn3d_kernels.knn(target, source, k, subset, same=same)
        # Exactly the stable sort's first k, order included (equal distances by index).
        assert got.tolist() == _sorted_smallest(table, k)
        if not quantised:  # distinct distances: torch.topk's answer, as the authors rank
            assert torch.equal(got, torch.topk(table, k, dim=-1, largest=False)[1])


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("batch", [1, 3])
@pytest.mark.parametrize("n_target,n_source", [(1028, 1028), (1028, 257), (257, 64), (203, 37)])
def test_knn_native_check_per_shape_speaks_for_other_clouds(
    batch: int, n_target: int, n_source: int, threads: int
) -> None:
    """The per-shape check that guards the native kNN (the network's shapes at 1028 points and
    an odd one). Where it passes, the native distance rows of other clouds of that shape are
    bit-identical to the torch tables and the neighbours are torch's; where torch rounds
    differently (MKL's AVX2 kernels for some widths, a single matrix split over threads), it
    fails and knn builds the torch tables. The selection is the reference's either way."""
    _need_native()
    lib = gcn3d_kernels.native_kernels()
    same = n_target == n_source
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        exact = gcn3d_kernels._native_knn_exact(lib, batch, n_target, n_source, same)
        gen = torch.Generator().manual_seed(batch * 31 + n_source)
        source = torch.randn(batch, n_source, 3, generator=gen) * torch.tensor([0.1, 0.2, 1.0])
        target = source if same else torch.randn(batch, n_target, 3, generator=gen)
        want_table = gcn3d_kernels._torch_sq_dist(target, source, same)
        t, t_sq, sel, soa, s_sq = gcn3d_kernels._knn_operands(target, source, None)
        got_table = torch.empty(sel.shape[0], n_source)
        lib.gpv_dist_rows(t.data_ptr(), t_sq.data_ptr(), sel.data_ptr(), sel.shape[0],
                          n_target, soa.data_ptr(), s_sq.data_ptr(), n_source, int(same),
                          got_table.data_ptr())
        if exact:
            assert torch.equal(got_table.view_as(want_table), want_table)
        got = gcn3d_kernels.knn(target, source, 10, same=same)
        assert torch.equal(got, reference.smallest_k(want_table, 10))
    finally:
        torch.set_num_threads(previous)


def test_knn_falls_back_to_torch_tables_where_the_check_failed(monkeypatch) -> None:
    _need_native()
    cloud = torch.randn(2, 40, 3)
    monkeypatch.setitem(gcn3d_kernels._knn_exact, (2, 40, 40, True, torch.get_num_threads()),
                        False)
    monkeypatch.setattr(gcn3d_kernels, "_knn_operands",
                        lambda *a: pytest.fail("the native kNN ran although its check failed"))
    got = gcn3d_kernels.knn(cloud, cloud, 5, same=True)
    want = gcn3d_kernels.smallest_k(gcn3d_kernels._torch_sq_dist(cloud, cloud, True), 5)
    assert torch.equal(got, want)


def test_graph_rows_bf16_features_match_widened_fp32(cloud: torch.Tensor) -> None:
    gen = torch.Generator().manual_seed(8)
    points = cloud.float()
    index = gcn3d.neighbor_indices(points, 4)
    dirs = gcn3d.neighbor_directions(points, index).reshape(-1, 4, 3)
    rows = reference.flat_neighbor_index(index)
    unit = torch.nn.functional.normalize(torch.randn(3, 7 * 64, generator=gen), dim=0)
    table = torch.randn(rows.shape[0], 8 * 64, generator=gen).bfloat16()
    support = table[:, 64:]  # a column slice, as the network passes it
    got = gcn3d_kernels.graph_rows(dirs, rows, support, unit, 7)
    want = reference.graph_conv_rows(dirs, rows, support.float().contiguous(), unit, 7)
    assert got.dtype == torch.float32
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("width", [7 * 64, 7 * 32, 7 * 5])
def test_surface_rows_native_equal_torch_rows(cloud: torch.Tensor, width: int) -> None:
    """Whole 64-column blocks (the network's widths: the AVX-512 and AVX2 vector paths), whole
    32-column blocks (AVX2's only) and a narrow width."""
    _need_native()
    gen = torch.Generator().manual_seed(4)
    points = cloud.float()
    index = gcn3d.neighbor_indices(points, 6)
    dirs = gcn3d.neighbor_directions(points, index).reshape(-1, 6, 3)
    unit = torch.nn.functional.normalize(torch.randn(3, width, generator=gen), dim=0)
    got = gcn3d_kernels.surface_rows(dirs, unit, 7)
    want = reference.surface_conv_rows(dirs, unit, 7)
    torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("native", [False, True])
# 64-column blocks (AVX-512), 32-column blocks only (AVX2's vector path), scalar columns.
@pytest.mark.parametrize("width", [7 * 64, 7 * 32, 7 * 5])
def test_graph_rows_support_bias_equals_adding_it_first(
    cloud: torch.Tensor, native: bool, width: int, monkeypatch
) -> None:
    if native:
        _need_native()
    else:
        monkeypatch.setattr(gcn3d_kernels, "native_kernels", lambda enable=True: None)
    gen = torch.Generator().manual_seed(9)
    points = cloud.float()
    index = gcn3d.neighbor_indices(points, 4)
    dirs = gcn3d.neighbor_directions(points, index).reshape(-1, 4, 3)
    rows = reference.flat_neighbor_index(index)
    unit = torch.nn.functional.normalize(torch.randn(3, width, generator=gen), dim=0)
    table = torch.randn(rows.shape[0], width + 9, generator=gen)
    support = table[:, 9:]  # a column slice, as the network passes it
    bias = torch.randn(width, generator=gen)
    got = gcn3d_kernels.graph_rows(dirs, rows, support, unit, 7, bias)
    want = reference.graph_conv_rows(dirs, rows, (support + bias).contiguous(), unit, 7)
    # Same sums (the bias is added to each feature before its product): equal to rounding.
    torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-6)
    # bf16 features with a bias: widened, then the same.
    low = gcn3d_kernels.graph_rows(dirs, rows, support.bfloat16(), unit, 7, bias)
    want_low = reference.graph_conv_rows(
        dirs, rows, (support.bfloat16().float() + bias).contiguous(), unit, 7
    )
    torch.testing.assert_close(low, want_low, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("native", [False, True])
def test_max_candidate_pairs_and_pair_dots(native: bool, monkeypatch) -> None:
    if native:
        _need_native()
    else:
        monkeypatch.setenv("GPV_POSE_NATIVE_KERNELS", "0")
    values = torch.tensor(
        [[1.0, -2.0], [0.999, -1.0], [0.5, -1.004],  # cloud 0
         [-3.0, 4.0], [-2.99, 0.0], [-3.5, 3.99]],  # cloud 1
    ).bfloat16()
    pair_row, pair_col = gcn3d_kernels.max_candidate_pairs(values, 2, 2.0**-7)
    v = values.float()
    expected = [
        (r, c)
        for r in range(6)
        for c, m in enumerate(v[(r // 3) * 3 : (r // 3) * 3 + 3].amax(dim=0).tolist())
        if v[r, c] >= m - abs(m) * 2.0**-7
    ]
    assert list(zip(pair_row.tolist(), pair_col.tolist(), strict=True)) == expected
    assert {(0, 0), (1, 0), (3, 1), (5, 1)} <= set(expected) and (2, 0) not in expected
    # Wide rows (16-column blocks and a tail), many near-ties: the same rule.
    gen = torch.Generator().manual_seed(4)
    wide = torch.randint(-20, 21, (2 * 40, 37), generator=gen).float().div(8).bfloat16()
    pair_row, pair_col = gcn3d_kernels.max_candidate_pairs(wide, 2, 2.0**-7)
    w = wide.float()
    m = torch.stack([w[:40].amax(0), w[40:].amax(0)])
    expected = [
        (r, c) for r in range(80) for c in range(37)
        if w[r, c] >= m[r // 40, c] - m[r // 40, c].abs() * 2.0**-7
    ]
    assert len(expected) > 80
    assert list(zip(pair_row.tolist(), pair_col.tolist(), strict=True)) == expected
    gen = torch.Generator().manual_seed(2)
    a, b = torch.randn(4, 37, generator=gen), torch.randn(5, 37, generator=gen)
    ia, ib = torch.tensor([0, 3, 3, 1]), torch.tensor([4, 0, 2, 2])
    want = torch.stack([a[i] @ b[j] for i, j in zip(ia.tolist(), ib.tolist(), strict=True)])
    torch.testing.assert_close(gcn3d_kernels.pair_dots(a, ia, b, ib), want)


def test_smallest_k_native_bound_path_with_nan_and_inf() -> None:
    """Rows long enough for the column-minima bound (>= 128 entries), with NaN and inf."""
    _need_native()
    gen = torch.Generator().manual_seed(21)
    dist = torch.rand(2, 6, 301, generator=gen)
    dist[0, 0, :40] = float("nan")  # NaN in the first lanes (the bound's starting values)
    dist[0, 1, ::3] = float("nan")
    dist[1, 2, 5:290] = float("inf")  # only 16 finite entries
    dist[1, 3] = torch.linspace(1.0, 0.0, 301)  # strictly decreasing: every entry improves
    dist[1, 4] = torch.randint(0, 9, (301,), generator=gen).float()  # equal values everywhere
    dist[1, 5] = torch.round(dist[1, 5] * 20) / 20
    for k in (1, 5, 11, 32, 40):
        got = gcn3d_kernels.smallest_k(dist, k)
        assert torch.equal(got, reference.smallest_k(dist, k)), k


_needs_amx = pytest.mark.skipif(not gcn3d_kernels.amx_available(),
                                reason="no AMX-BF16 (or the native kernels) here")


@_needs_amx
@pytest.mark.parametrize("m,k,n", [(1, 32, 32), (37, 64, 96), (1285, 256, 2048)])
def test_amx_mm_sums_bf16_products_in_fp32(m: int, k: int, n: int) -> None:
    gen = torch.Generator().manual_seed(m + n)
    x = torch.randn(m, k, generator=gen)
    w = torch.randn(k, n, generator=gen)
    packed = gcn3d_kernels.amx_pack(w)
    assert packed is not None
    got = gcn3d_kernels.amx_mm(x, packed)
    assert got.shape == (m, n) and got.dtype == torch.float32
    # The exact product of the bf16-rounded inputs, to fp32 summation error...
    exact = x.bfloat16().double() @ w.bfloat16().double()
    tol = 4 * k * 2.0**-24 * (x.abs().double() @ w.abs().double())
    assert bool(((got.double() - exact).abs() <= tol).all())
    # ...and not rounded to bf16 as torch's bf16 matmul output is.
    rounded = exact.to(torch.bfloat16).double()
    assert float((got.double() - exact).abs().max()) < 0.1 * float((rounded - exact).abs().max())


@_needs_amx
def test_amx_mm_of_a_column_slice_and_bf16_input() -> None:
    gen = torch.Generator().manual_seed(1)
    table = torch.randn(40, 70, generator=gen)
    w = torch.randn(64, 32, generator=gen)
    packed = gcn3d_kernels.amx_pack(w)
    assert packed is not None
    x = table[:, 3:67]  # row stride 70
    torch.testing.assert_close(gcn3d_kernels.amx_mm(x, packed),
                               gcn3d_kernels.amx_mm(x.bfloat16(), packed), rtol=0, atol=0)
    with pytest.raises(ValueError, match=r"\(M, 64\)"):
        gcn3d_kernels.amx_mm(table, packed)


def _heads_operands(m: int, k1: int, h: int, c: int, seed: int) -> tuple[torch.Tensor, ...]:
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(m, k1, generator=gen).bfloat16()
    w1 = torch.randn(k1, 3 * h, generator=gen) / k1**0.5
    a1 = torch.randn(11, 3 * h, generator=gen).bfloat16()
    a2 = torch.randn(7, 3 * h, generator=gen)
    i1 = torch.randint(0, 11, (m,), generator=gen)
    i2 = torch.randint(0, 7, (m,), generator=gen)
    w2 = torch.randn(3 * h, c, generator=gen) / h**0.5
    return x, w1, a1, i1, a2, i2, w2


@_needs_amx
@pytest.mark.parametrize("m,count,k1,h,c", [(70, 35, 64, 64, 32), (3 * 111, 111, 288, 1024, 256),
                                            (32, 32, 32, 32, 32), (5 * 7, 7, 32, 32, 64)])
def test_amx_heads_pools_two_layers_from_bf16_inputs(
    m: int, count: int, k1: int, h: int, c: int
) -> None:
    """Against float64 arithmetic on the same bf16 inputs: the hidden layer (three terms summed
    in fp32, rounded once to bf16), each head's second layer unrounded, its max per cloud
    (clouds that share a 32-row tile and padding rows included)."""
    x, w1, a1, i1, a2, i2, w2 = _heads_operands(m, k1, h, c, seed=m + h)
    p1 = gcn3d_kernels.amx_pack(w1)
    p2 = [gcn3d_kernels.amx_pack(w2[j * h : (j + 1) * h]) for j in range(3)]
    assert p1 is not None and all(p is not None for p in p2)
    got = gcn3d_kernels.amx_heads(x, p1, a1, i1, a2, i2, torch.cat(p2), 3, count)  # type: ignore[misc]
    assert got.shape == (3, m // count, c) and got.dtype == torch.float32
    b1, b2 = w1.bfloat16().double(), w2.bfloat16().double()
    hidden = (x.double() @ b1 + a1[i1].double() + a2[i2].double()).clamp(min=0)
    hidden_bf = hidden.to(torch.bfloat16).double()
    for j in range(3):
        cols = slice(j * h, (j + 1) * h)
        second = hidden_bf[:, cols] @ b2[cols]
        want = second.view(m // count, count, c).amax(dim=1)
        # fp32 summation, plus a hidden value one bf16 step off where the fp32 sum sat at a
        # rounding boundary (rare).
        scale = (hidden_bf[:, cols].abs() @ b2[cols].abs()).view(m // count, count, c).amax(1)
        assert bool(((got[j].double() - want).abs() <= 2.0**-7 * scale + 1e-6).all()), j
        assert float((got[j].double() - want).abs().median()) <= 1e-5 * float(scale.max()), j


@_needs_amx
def test_amx_heads_refuses_mismatched_operands() -> None:
    x, w1, a1, i1, a2, i2, w2 = _heads_operands(40, 64, 32, 32, seed=3)
    p1 = gcn3d_kernels.amx_pack(w1)
    p2 = torch.cat([gcn3d_kernels.amx_pack(w2[j * 32 : (j + 1) * 32]) for j in range(3)])  # type: ignore[misc]
    assert p1 is not None
    with pytest.raises(ValueError, match="mismatched"):
        gcn3d_kernels.amx_heads(x.float(), p1, a1, i1, a2, i2, p2, 3, 20)
    with pytest.raises(ValueError, match="mismatched"):
        gcn3d_kernels.amx_heads(x, p1, a1.float(), i1, a2, i2, p2, 3, 20)
    with pytest.raises(ValueError, match="mismatched"):
        gcn3d_kernels.amx_heads(x, p1, a1, i1, a2, i2, p2, 2, 20)
    with pytest.raises(ValueError, match="mismatched"):
        gcn3d_kernels.amx_heads(x, p1, a1, i1, a2, i2, p2, 3, 15)  # 40 rows: not whole clouds
    with pytest.raises(ValueError, match="outside"):
        gcn3d_kernels.amx_heads(x, p1, a1, i1 + 11, a2, i2, p2, 3, 20)


def test_amx_pack_refuses_shapes_off_the_tile_grid() -> None:
    assert gcn3d_kernels.amx_pack(torch.randn(48, 64)) is None
    assert gcn3d_kernels.amx_pack(torch.randn(64, 40)) is None


@pytest.mark.parametrize("native", [False, True])
@pytest.mark.parametrize("affine", [False, True])
def test_centre_affine_relu_against_explicit_ops(native: bool, affine: bool, monkeypatch) -> None:
    if native:
        _need_native()
    else:
        monkeypatch.setattr(gcn3d_kernels, "native_kernels", lambda enable=True: None)
    gen = torch.Generator().manual_seed(12)
    act = torch.randn(37, 40, generator=gen)
    table = torch.randn(37, 7 * 40, generator=gen)
    centre = table[:, :40]  # a column slice, as the network passes it
    bias, scale, shift = (torch.randn(40, generator=gen) for _ in range(3))
    want = act.double() + (centre.double() + bias.double())
    if affine:
        want = (want * scale.double() + shift.double()).clamp(min=0)
    out = act.clone()
    got = gcn3d_kernels.centre_affine_relu(
        out, centre, bias, scale if affine else None, shift if affine else None
    )
    assert got.data_ptr() == out.data_ptr()
    torch.testing.assert_close(got.double(), want, rtol=1e-6, atol=1e-6)
    if affine:
        assert bool((got == 0).any()) and bool((got >= 0).all())  # the ReLU acted
    with pytest.raises(ValueError, match="both"):
        gcn3d_kernels.centre_affine_relu(act.clone(), centre, bias, scale, None)


@pytest.mark.parametrize("channels", [3, 64])  # the element-wise and the whole-row branch
def test_gather_rows_values_and_gradients_against_a_loop(channels):
    from gpv_pose_core.model.ops.gcn3d import gather_rows

    torch.manual_seed(0)
    table = torch.randn(3, 7, channels, dtype=torch.float64, requires_grad=True)
    index = torch.randint(0, 7, (3, 5, 2))
    out = gather_rows(table, index)
    expected = torch.stack([torch.stack([torch.stack([table[b, index[b, i, j]]
                                                      for j in range(2)]) for i in range(5)])
                            for b in range(3)])
    assert torch.equal(out, expected)
    grad = torch.randn_like(out)
    (got,) = torch.autograd.grad(out, table, grad)
    want = torch.zeros_like(table)
    for b in range(3):
        for i in range(5):
            for j in range(2):
                want[b, index[b, i, j]] += grad[b, i, j]
    torch.testing.assert_close(got, want)
