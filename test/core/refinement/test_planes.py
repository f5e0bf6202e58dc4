"""The plane fit and RANSAC search shared by the face and laptop refinements."""

from __future__ import annotations

import numpy as np

from gpv_pose_core.refinement.planes import best_plane, find_planes, fit_plane


def _plane_points(normal: list[float], offset: float, count: int, seed: int) -> np.ndarray:
    n = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
    basis = np.linalg.svd(n[None, :])[2][1:]  # two in-plane directions
    rng = np.random.default_rng(seed)
    return rng.uniform(-0.1, 0.1, size=(count, 2)) @ basis + offset * n


def test_fit_plane_is_exact_on_planar_points() -> None:
    normal = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    points = _plane_points(list(normal), 0.1, 50, 2)
    centroid, got, singular = fit_plane(points)
    assert abs(abs(got @ normal) - 1.0) < 1e-12
    assert abs(centroid @ normal - 0.1) < 1e-12 and singular[2] < 1e-12
    assert singular[0] >= singular[1] >= singular[2]


def test_find_planes_takes_each_plane_with_its_points() -> None:
    rng = np.random.default_rng(5)
    a = _plane_points([0, 1, 0], -0.05, 600, 0)
    b = _plane_points([0, 0.4, 0.9], 0.02, 300, 1)
    strays = rng.uniform(-0.1, 0.1, size=(40, 3))
    points = np.concatenate([a, b, strays])
    planes = find_planes(points, 0.002, 3, 300, 2048, 0.1, np.random.default_rng(0))
    assert len(planes) == 2  # the strays are fewer than 10 % of the points: the search ends
    first, second = planes
    # (the refits take in the few strays within the band: not exact)
    assert abs(first.normal[1]) > 1 - 1e-6 and abs(first.centroid[1] + 0.05) < 1e-3
    np.testing.assert_allclose(np.abs(second.normal), np.array([0, 0.4, 0.9]) / np.hypot(0.4, 0.9),
                               atol=1e-3)
    # each plane's count: its own points, plus the few strays and points of the other plane
    # within the band (the two planes cross)
    assert 600 <= first.count <= 640 and 290 <= second.count <= 340
    # at most max_planes, and a larger min_fraction stops earlier
    assert len(find_planes(points, 0.002, 1, 300, 2048, 0.1, np.random.default_rng(0))) == 1
    assert len(find_planes(points, 0.002, 3, 300, 2048, 0.4, np.random.default_rng(0))) == 1


def test_degenerate_points_give_no_plane() -> None:
    same = np.zeros((50, 3))
    assert not best_plane(same, 0.002, 50, 2048, np.random.default_rng(0)).any()
    assert find_planes(same, 0.002, 3, 50, 2048, 0.1, np.random.default_rng(0)) == []
    assert find_planes(np.zeros((0, 3)), 0.002, 3, 50, 2048, 0.1, np.random.default_rng(0)) == []
