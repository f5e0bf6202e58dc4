"""Geometry effects of harder scenes: tilted objects and occluders (internal world frame).

World frame: y up, the table top is y = 0, metres. Angles in degrees at the interface.

- :func:`tilt_rotation`: a rotation by up to ``max_deg`` about a random horizontal axis (an axis
  in the table plane); :func:`resting_height` lifts a rotated model so that its lowest vertex
  touches the table, so a tilted object leans on its lowest point as if propped.
- :func:`make_occluder`: an unlabelled post or plank standing on the table between an object and
  the camera, offset sideways by a random amount, so it hides part of the object (or none).
"""

from __future__ import annotations

import numpy as np
import trimesh

__all__ = ["footprint_radius", "make_occluder", "resting_height", "tilt_rotation"]


def tilt_rotation(rng: np.random.Generator, max_deg: float) -> tuple[np.ndarray, float]:
    """(3, 3) world rotation by an angle uniform in [0, max_deg] about a random axis in the
    table plane (x-z), and that angle in degrees."""
    angle_deg = float(rng.uniform(0.0, max_deg))
    heading = rng.uniform(0.0, 2.0 * np.pi)
    axis = np.array([np.cos(heading), 0.0, np.sin(heading)])
    rotation = trimesh.transformations.rotation_matrix(np.deg2rad(angle_deg), axis)[:3, :3]
    return rotation, angle_deg


def resting_height(vertices_m: np.ndarray, rotation: np.ndarray) -> float:
    """Height (metres) of the model origin above the table when the model, rotated by
    ``rotation`` (3, 3) object -> world, rests with its lowest vertex on y = 0.

    Args:
        vertices_m: (V, 3) model vertices in the object frame, metres.
    """
    return float(-(np.asarray(vertices_m) @ np.asarray(rotation).T)[:, 1].min())


def footprint_radius(vertices_m: np.ndarray, rotation: np.ndarray) -> float:
    """Largest horizontal distance (metres) of a rotated model's vertices from its origin."""
    world = np.asarray(vertices_m) @ np.asarray(rotation).T
    return float(np.hypot(world[:, 0], world[:, 2]).max())


def make_occluder(
    rng: np.random.Generator,
    object_xz_m: tuple[float, float],
    object_radius_m: float,
    object_centre_height_m: float,
    camera_position_m: np.ndarray,
) -> tuple[trimesh.Trimesh, tuple[float, float, float]] | None:
    """A post or plank on the table in front of an object, as seen from the camera.

    It stands 1-15 cm in front of the object's footprint, on the ground line toward the camera
    (at most half way to the camera's ground point), shifted sideways by up to the object's
    radius. Its height is 60-130 % of the height at which the line of sight from the camera to
    the object's centre passes over it (capped at 0.6 m), so it hides from a part to all of the
    object; 1.5-10 cm wide, a box facing the camera or (40 %) a cylinder.

    Args:
        object_xz_m: the object's position on the table (x, z), metres.
        object_radius_m: its footprint radius, metres.
        object_centre_height_m: height of its box centre above the table, metres.
        camera_position_m: (3,) the camera centre in the world frame, metres.

    Returns:
        (mesh in the world frame, standing on y = 0; its footprint (x, z, radius)), or None when
        the camera stands too close above the object for an occluder to fit in between.
    """
    obj = np.asarray(object_xz_m, dtype=np.float64)
    cam = np.array([camera_position_m[0], camera_position_m[2]], dtype=np.float64)
    toward = cam - obj
    ground_distance = float(np.linalg.norm(toward))
    width = rng.uniform(0.015, 0.1)
    depth = rng.uniform(0.015, 0.05)
    cover = rng.uniform(0.6, 1.3)
    gap = rng.uniform(0.0, 1.0)
    lateral = rng.uniform(-1.0, 1.0) * (object_radius_m + width / 2.0)
    cylinder = rng.uniform() < 0.4
    radius = 0.5 * float(np.hypot(width, depth))
    nearest = object_radius_m + radius + 0.01
    farthest = min(nearest + 0.14, 0.5 * ground_distance)
    if farthest < nearest:
        return None
    along = nearest + gap * (farthest - nearest)
    # Height of the sight line (object centre -> camera) above the occluder's spot.
    share = along / ground_distance
    sight = object_centre_height_m + share * (camera_position_m[1] - object_centre_height_m)
    height = float(np.clip(cover * sight, 0.03, 0.6))
    toward /= ground_distance
    side = np.array([-toward[1], toward[0]])
    centre = obj + along * toward + lateral * side
    if cylinder:
        mesh = trimesh.creation.cylinder(radius=width / 2.0, height=height, sections=20)
        mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, (1, 0, 0)))
        radius = width / 2.0
    else:
        mesh = trimesh.creation.box(extents=(width, height, depth))
        # Face the camera with the wide side.
        yaw = float(np.arctan2(toward[0], toward[1]))
        mesh.apply_transform(trimesh.transformations.rotation_matrix(yaw, (0, 1, 0)))
    mesh.apply_translation((centre[0], height / 2.0, centre[1]))
    return mesh, (float(centre[0]), float(centre[1]), radius)
