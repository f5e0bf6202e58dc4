"""Depth rendering by ray casting with Embree (trimesh.ray.ray_pyembree): one cast per scene.

Conventions: the camera optical frame has x right, y down, z forward (metres); pixel (u, v) =
(column, row) is the ray through ``K^-1 [u, v, 1]``, the same convention as back-projection in
:mod:`gpv_pose_core.sampling`. Depth is the z coordinate in the camera frame (not the ray length).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import trimesh

__all__ = ["RenderResult", "camera_rays", "render_scene"]


@dataclass(frozen=True)
class RenderResult:
    """What one ray cast saw.

    Attributes:
        depth_m: (H, W) float64 z depth in metres, 0 where no surface was hit.
        face_index: (H, W) int64 index of the hit triangle in the scene mesh, -1 where none.
        cos_incidence: (H, W) float64 |cos| of the angle between the ray and the surface normal
            (1 = head on, 0 = grazing), 0 where none.
    """

    depth_m: np.ndarray
    face_index: np.ndarray
    cos_incidence: np.ndarray


@lru_cache(maxsize=8)
def _rays_cached(key: tuple[float, ...], width: int, height: int) -> np.ndarray:
    fx, fy, cx, cy = key
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1).reshape(-1, 3)
    rays.setflags(write=False)
    return rays


def camera_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Ray directions (H*W, 3) in the camera frame, z = 1, row-major pixel order."""
    key = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    return _rays_cached(key, int(width), int(height))


def render_scene(
    vertices_cam_m: np.ndarray, faces: np.ndarray, K: np.ndarray, width: int, height: int
) -> RenderResult:
    """Cast one ray per pixel against a triangle soup given in the camera frame.

    Args:
        vertices_cam_m: (V, 3) vertices in the camera optical frame, metres.
        faces: (F, 3) int vertex indices.
        K: (3, 3) pinhole intrinsics.
        width, height: image size in pixels.

    Returns:
        A :class:`RenderResult` with (height, width) images.
    """
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    vertices = np.asarray(vertices_cam_m, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    mesh = trimesh.Trimesh(vertices, faces, process=False, validate=False)
    rays = camera_rays(K, width, height)
    intersector = RayMeshIntersector(mesh, scale_to_box=False)
    face_index = np.asarray(intersector.intersects_first(np.zeros_like(rays), rays), np.int64)
    hit = np.nonzero(face_index >= 0)[0]
    tri = face_index[hit]
    # Exact depth from the hit triangle's plane (Embree works in float32): the ray is
    # t * (x, y, 1) from the camera centre, so t is the z depth: t = (n . v0) / (n . ray).
    v0 = vertices[faces[:, 0]]
    face_normals = np.cross(vertices[faces[:, 1]] - v0, vertices[faces[:, 2]] - v0)
    face_normals /= np.maximum(np.linalg.norm(face_normals, axis=1, keepdims=True), 1e-300)
    plane_offset = np.einsum("ij,ij->i", face_normals, v0)
    ray_hit = rays[hit]
    n_dot_ray = np.einsum("ij,ij->i", face_normals[tri], ray_hit)
    safe = np.where(np.abs(n_dot_ray) > 1e-12, n_dot_ray, 1e-12)
    n = width * height
    depth = np.zeros(n)
    cos_incidence = np.zeros(n)
    depth[hit] = plane_offset[tri] / safe
    cos_incidence[hit] = np.abs(n_dot_ray) / np.sqrt(np.einsum("ij,ij->i", ray_hit, ray_hit))
    shape = (height, width)
    return RenderResult(
        depth.reshape(shape), face_index.reshape(shape), cos_incidence.reshape(shape)
    )
