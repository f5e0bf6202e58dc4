"""Planes in an object's points: a least-squares fit and a greedy RANSAC search.

Shared by the camera face refinement (:mod:`gpv_pose_core.refinement.faces`) and the laptop
refinement (:mod:`gpv_pose_core.refinement.laptop`), which read an object's rotation off the
flat parts of its surface. Lengths in the points' unit (metres there).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Plane", "fit_plane", "best_plane", "find_planes"]


@dataclass(frozen=True)
class Plane:
    """One plane of :func:`find_planes`: ``centroid`` ``(3,)`` and unit ``normal`` ``(3,)`` of
    the least-squares fit to its inliers, their ``singular`` values ``(3,)`` in decreasing order
    (the first two their spread, the third the residual) and ``count`` the inliers."""

    centroid: np.ndarray
    normal: np.ndarray
    singular: np.ndarray
    count: int


def fit_plane(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares plane of ``points (N >= 3, 3)``: ``(centroid, unit normal, singular
    values)``, the normal the direction of least spread, the singular values of the centred
    points in decreasing order (the third is the plane's residual; the first two its spread)."""
    centroid = points.mean(axis=0)
    _, singular, vt = np.linalg.svd(points - centroid, full_matrices=False)
    return centroid, vt[2], singular


def best_plane(points: np.ndarray, inlier_m: float, hypotheses: int, score_points: int,
               rng: np.random.Generator) -> np.ndarray:
    """RANSAC: the ``(N,)`` inlier mask (within ``inlier_m``) of the best of ``hypotheses``
    planes through three of ``points (N, 3)``, each scored on a subsample of ``score_points``
    where there are more; all False when every triple is degenerate."""
    count = points.shape[0]
    sample = points if count <= score_points else points[
        rng.choice(count, size=score_points, replace=False)]
    triples = rng.integers(0, count, size=(hypotheses, 3))
    a, b, c = points[triples[:, 0]], points[triples[:, 1]], points[triples[:, 2]]
    normals = np.cross(b - a, c - a)
    length = np.linalg.norm(normals, axis=1)
    good = length > 1e-12
    if not good.any():
        return np.zeros(count, dtype=bool)
    normals = (normals[good] / length[good, None]).astype(np.float32)
    offsets = np.einsum("ij,ij->i", normals, a[good].astype(np.float32))
    distance = sample.astype(np.float32) @ normals.T  # (S, H), float32: ~1 MB at 2048 x 300
    distance -= offsets
    np.abs(distance, out=distance)
    # (count_nonzero over the boolean table: ~3x faster here than sum)
    support = np.count_nonzero(distance < inlier_m, axis=0)
    best = int(np.argmax(support))
    return np.abs(points @ normals[best].astype(np.float64) - float(offsets[best])) < inlier_m


def find_planes(
    points: np.ndarray,
    inlier_m: float,
    max_planes: int,
    hypotheses: int,
    score_points: int,
    min_fraction: float,
    rng: np.random.Generator,
) -> list[Plane]:
    """Up to ``max_planes`` planes of ``points (N, 3)``, in the order found.

    Each round runs :func:`best_plane` on the points not yet taken, refits the best plane by
    least squares to its inliers and sets aside the refitted plane's inliers (its ``count``). A
    plane with fewer than ``min_fraction`` of the ``N`` points (and at least 3) ends the search.
    """
    least = max(3, int(np.ceil(min_fraction * points.shape[0])))
    planes: list[Plane] = []
    rest = points
    for _ in range(max_planes):
        if rest.shape[0] < least:
            break
        inliers = best_plane(rest, inlier_m, hypotheses, score_points, rng)
        if np.count_nonzero(inliers) < least:
            break
        centroid, normal, singular = fit_plane(rest[inliers])
        inliers = np.abs((rest - centroid) @ normal) < inlier_m
        planes.append(Plane(centroid, normal, singular, int(np.count_nonzero(inliers))))
        rest = rest[~inliers]
    return planes
