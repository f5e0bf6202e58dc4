"""Procedural meshes of the six NOCS categories in their canonical frames.

Conventions (REFERENCE §1):
- Units are metres. The canonical frame has y up; the object's box is axis aligned and centred
  at the origin, so ``size_m = 2 * max(|vertex|)`` per axis = the full box extents (x, y, z).
- Bottle, bowl and can are solids of revolution about y.
- Mug: the cylinder's axis is the y axis (the origin is the middle of the cylinder) and the handle
  points to +x. Its box is therefore symmetric about the cylinder axis: ``size_m[0]`` is twice
  the handle's reach from the axis (the SPD/GPV-Pose convention, ``2 * max |x|``).
- Laptop: x across the keyboard, the hinge at the back (-z), the lid rising up and backwards,
  the front edge of the base at +z.
- Camera: the lens looks along +z; x is the body's width, y its height.

Train/test shape disjointness: every style parameter (neck length, shoulder shape, lid angle,
lens length, ...) is drawn by :func:`split_uniform`, which partitions its range into interleaved
bins, even bins for ``"train"`` and odd bins for ``"test"``; no parameter value of one split can
occur in the other.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import trimesh

from gpv_pose_core.categories import category_by_id, mean_sizes_m

__all__ = [
    "SPLITS",
    "STYLE_RANGES",
    "ShapeModel",
    "SynthError",
    "draw_style",
    "make_shape",
    "make_distractor",
    "split_uniform",
    "revolve_profile",
]

SPLITS = ("train", "test")
_PARTITION_BINS = 8
_SECTIONS = 40


class SynthError(ValueError):
    """Bad input to the synthetic-data generator (unknown split, category, bad config)."""


@dataclass(frozen=True)
class ShapeModel:
    """One procedural object in its canonical frame.

    Attributes:
        category_id: NOCS id 1..6.
        name: unique model name (category, split and a hash of the parameters).
        mesh: the triangle mesh, canonical frame, metres, box centred at the origin.
        size_m: (3,) full box extents along x, y, z in metres (``2 * max |v|``).
        handle_faces: (F,) bool, True for the triangles of a mug's handle (all False otherwise).
        params: the shape parameters that made it (for inspection and hashing).
    """

    category_id: int
    name: str
    mesh: trimesh.Trimesh
    size_m: np.ndarray
    handle_faces: np.ndarray
    params: dict[str, float]


def _check_split(split: str) -> None:
    if split not in SPLITS:
        raise SynthError(f"unknown split {split!r}: use one of {SPLITS}")


def split_uniform(rng: np.random.Generator, low: float, high: float, split: str) -> float:
    """Draw a style parameter uniformly from the part of ``[low, high)`` owned by ``split``.

    The range is cut into 8 equal bins; "train" draws from bins 0, 2, 4, 6 and "test" from
    bins 1, 3, 5, 7, so the two splits never share a value.
    """
    _check_split(split)
    offset = 0 if split == "train" else 1
    bin_index = offset + 2 * int(rng.integers(0, _PARTITION_BINS // 2))
    width = (high - low) / _PARTITION_BINS
    return float(low + width * (bin_index + rng.uniform(0.0, 1.0)))


# Style-parameter ranges per category: name -> (low, high). Every value is drawn with
# split_uniform, so train and test shapes never share one.
STYLE_RANGES: dict[int, dict[str, tuple[float, float]]] = {
    1: {  # bottle
        "neck_radius": (0.22, 0.55),  # fraction of body radius
        "neck_length": (0.08, 0.35),  # fraction of height
        "shoulder_length": (0.06, 0.3),
        "shoulder_power": (0.5, 2.5),  # <1 round, >1 conical
        "waist": (-0.1, 0.08),  # body radius change at mid height
        "base_bevel": (0.02, 0.1),
    },
    2: {  # bowl
        "foot_radius": (0.3, 0.6),  # fraction of rim radius
        "wall_power": (0.35, 1.2),  # rim-to-foot curvature
        "thickness": (0.004, 0.01),  # metres
        "foot_height": (0.0, 0.08),  # fraction of height
    },
    3: {  # camera
        "body_depth": (0.3, 0.55),  # fraction of z
        "hump_height": (0.08, 0.22),  # fraction of y
        "lens_radius": (0.55, 0.9),  # fraction of the largest fit
        "lens_steps": (0.0, 1.0),  # lens ring profile
        "grip": (0.1, 0.25),  # fraction of x
    },
    4: {  # can
        "top_taper": (0.02, 0.12),  # fraction of height
        "top_inset": (0.06, 0.16),  # fraction of radius
        "bottom_taper": (0.01, 0.06),
        "rim_height": (0.002, 0.006),  # metres
    },
    5: {  # laptop
        "lid_angle_deg": (100.0, 150.0),  # between base and lid
        "depth_ratio": (0.58, 0.72),  # base depth / width
        "base_thickness": (0.012, 0.028),
        "lid_thickness": (0.004, 0.01),
        "bezel": (0.006, 0.02),
    },
    6: {  # mug
        "thickness": (0.003, 0.008),
        "taper": (-0.12, 0.12),  # top radius change
        "handle_span": (0.45, 0.8),  # fraction of height
        "handle_shape": (0.6, 1.6),  # squareness of the loop
        "tube_radius": (0.003, 0.007),
    },
}


def draw_style(category_id: int, rng: np.random.Generator, split: str) -> dict[str, float]:
    """Draw all style parameters of a category (see ``STYLE_RANGES``) for ``split``."""
    return {
        name: split_uniform(rng, low, high, split)
        for name, (low, high) in STYLE_RANGES[category_id].items()
    }


def revolve_profile(profile_ry: np.ndarray, sections: int = _SECTIONS) -> trimesh.Trimesh:
    """Surface of revolution about the y axis.

    Args:
        profile_ry: (P, 2) polyline of (radius, height) in metres, in order along the surface.
        sections: number of angular steps.

    Returns:
        The mesh (P * sections vertices); rings of radius 0 give degenerate triangles, which ray
        casting never hits.
    """
    profile_ry = np.asarray(profile_ry, dtype=np.float64)
    angles = np.linspace(0.0, 2.0 * np.pi, sections, endpoint=False)
    radius = profile_ry[:, 0:1]
    vertices = np.stack(
        [
            radius * np.cos(angles)[None, :],
            np.broadcast_to(profile_ry[:, 1:2], (len(profile_ry), sections)),
            radius * np.sin(angles)[None, :],
        ],
        axis=-1,
    ).reshape(-1, 3)
    ring = np.arange(len(profile_ry) - 1)[:, None] * sections
    step = np.arange(sections)[None, :]
    a = ring + step
    b = ring + (step + 1) % sections
    c = a + sections
    d = b + sections
    faces = np.concatenate(
        [np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)]
    )
    return trimesh.Trimesh(vertices, faces, process=False)


def _box(
    extents: tuple[float, float, float], centre: tuple[float, float, float]
) -> trimesh.Trimesh:
    mesh = trimesh.creation.box(extents=extents)
    mesh.apply_translation(centre)
    return mesh


def _cylinder_z(
    radius: float, length: float, z0: float, centre_xy: tuple[float, float], sections: int = 28
) -> trimesh.Trimesh:
    """Closed cylinder along +z from ``z0`` to ``z0 + length`` centred on ``centre_xy``."""
    mesh = trimesh.creation.cylinder(radius=radius, height=length, sections=sections)
    mesh.apply_translation((centre_xy[0], centre_xy[1], z0 + length / 2.0))
    return mesh


def _merge(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    vertices = []
    faces = []
    offset = 0
    for mesh in meshes:
        vertices.append(np.asarray(mesh.vertices))
        faces.append(np.asarray(mesh.faces) + offset)
        offset += len(mesh.vertices)
    return trimesh.Trimesh(np.concatenate(vertices), np.concatenate(faces), process=False)


def _jittered_size(category_id: int, rng: np.random.Generator, round_xz: bool) -> np.ndarray:
    """Target extents (3,) metres: the category mean, scaled and aspect-jittered."""
    mean = mean_sizes_m()[category_id - 1].astype(np.float64)
    scale = float(np.clip(np.exp(rng.normal(0.0, 0.13)), 0.72, 1.35))
    aspect = np.clip(np.exp(rng.normal(0.0, 0.08, size=3)), 0.82, 1.2)
    size = mean * scale * aspect
    if round_xz:
        size[0] = size[2] = 0.5 * (size[0] + size[2])
    return size


# --- the six categories ------------------------------------------------------------------------


def _bottle(rng: np.random.Generator, split: str) -> tuple[list[trimesh.Trimesh], dict]:
    size = _jittered_size(1, rng, round_xz=True)
    radius, height = size[0] / 2.0, size[1]
    p = draw_style(1, rng, split)
    y0, y1 = -height / 2.0, height / 2.0
    neck_r = radius * p["neck_radius"]
    lip_h = 0.012 * height / 0.22
    neck_top = y1 - lip_h
    neck_bottom = neck_top - p["neck_length"] * height
    shoulder_bottom = neck_bottom - p["shoulder_length"] * height
    bevel = p["base_bevel"] * radius
    profile = [(0.0, y0), (radius - bevel, y0), (radius, y0 + bevel)]
    for t in np.linspace(0.15, 0.85, 6):
        y = y0 + bevel + t * (shoulder_bottom - y0 - bevel)
        profile.append((radius * (1.0 + p["waist"] * np.sin(np.pi * t)), y))
    profile.append((radius, shoulder_bottom))
    for t in np.linspace(0.0, 1.0, 9)[1:]:
        frac = max(1.0 - t ** p["shoulder_power"], 0.0)  # 1 -> 0 along the shoulder
        r = neck_r + (radius - neck_r) * np.sqrt(frac)
        profile.append((r, shoulder_bottom + t * (neck_bottom - shoulder_bottom)))
    profile += [(neck_r, neck_top), (neck_r * 1.15, neck_top), (neck_r * 1.15, y1), (0.0, y1)]
    return [revolve_profile(np.array(profile))], p


def _bowl(rng: np.random.Generator, split: str) -> tuple[list[trimesh.Trimesh], dict]:
    size = _jittered_size(2, rng, round_xz=True)
    radius, height = size[0] / 2.0, size[1]
    p = draw_style(2, rng, split)
    y0, y1 = -height / 2.0, height / 2.0
    foot_r = radius * p["foot_radius"]
    foot_h = p["foot_height"] * height
    t = p["thickness"]
    outer = [(0.0, y0), (foot_r, y0), (foot_r, y0 + foot_h)]
    inner = []
    for s in np.linspace(0.0, 1.0, 12)[1:]:
        r = foot_r + (radius - foot_r) * s ** p["wall_power"]
        outer.append((r, y0 + foot_h + s * (height - foot_h)))
    for s in np.linspace(1.0, 0.0, 12)[1:]:
        r = max(foot_r - t, 0.0) + (radius - t - max(foot_r - t, 0.0)) * s ** p["wall_power"]
        inner.append((r, y0 + foot_h + t + s * (height - foot_h - t)))
    profile = outer + [(radius - t, y1)] + inner + [(0.0, y0 + foot_h + t)]
    return [revolve_profile(np.array(profile))], p


def _can(rng: np.random.Generator, split: str) -> tuple[list[trimesh.Trimesh], dict]:
    size = _jittered_size(4, rng, round_xz=True)
    radius, height = size[0] / 2.0, size[1]
    p = draw_style(4, rng, split)
    y0, y1 = -height / 2.0, height / 2.0
    top_r = radius * (1.0 - p["top_inset"])
    profile = [
        (0.0, y0 + 0.003),
        (radius * 0.8, y0 + 0.003),
        (radius * 0.85, y0),
        (radius * 0.95, y0 + p["bottom_taper"] * height * 0.5),
        (radius, y0 + p["bottom_taper"] * height),
        (radius, y1 - p["top_taper"] * height),
        (top_r, y1 - p["rim_height"]),
        (top_r, y1),
        (top_r * 0.94, y1),
        (top_r * 0.94, y1 - 0.004),
        (0.0, y1 - 0.004),
    ]
    return [revolve_profile(np.array(profile))], p


def _handle_tube(
    path_xy: np.ndarray, tube_radius: float, tube_depth: float, sections: int = 12
) -> trimesh.Trimesh:
    """Tube with an elliptic cross-section swept along a path in the xy plane (z = 0)."""
    tangents = np.gradient(path_xy, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    normals = np.stack([-tangents[:, 1], tangents[:, 0]], axis=1)
    angles = np.linspace(0.0, 2.0 * np.pi, sections, endpoint=False)
    in_plane = tube_radius * np.cos(angles)
    out_plane = tube_depth * np.sin(angles)
    xy = path_xy[:, None, :] + normals[:, None, :] * in_plane[None, :, None]
    vertices = np.concatenate(
        [xy, np.broadcast_to(out_plane[None, :, None], (len(path_xy), sections, 1))], axis=-1
    ).reshape(-1, 3)
    ring = np.arange(len(path_xy) - 1)[:, None] * sections
    step = np.arange(sections)[None, :]
    a = ring + step
    b = ring + (step + 1) % sections
    faces = np.concatenate(
        [
            np.stack([a, a + sections, b], -1).reshape(-1, 3),
            np.stack([b, a + sections, b + sections], -1).reshape(-1, 3),
        ]
    )
    return trimesh.Trimesh(vertices, faces, process=False)


def _mug(rng: np.random.Generator, split: str) -> tuple[list[trimesh.Trimesh], dict]:
    size = _jittered_size(6, rng, round_xz=False)
    radius, height = size[2] / 2.0, size[1]
    p = draw_style(6, rng, split)
    tube = p["tube_radius"]
    reach = max(size[0] / 2.0, radius * (1.0 + max(p["taper"], 0.0)) + 2.0 * tube + 0.004)
    y0, y1 = -height / 2.0, height / 2.0
    r_bottom = radius * (1.0 - 0.5 * p["taper"]) if p["taper"] > 0 else radius
    r_top = radius * (1.0 + 0.5 * p["taper"]) if p["taper"] < 0 else radius
    r_bottom, r_top = min(r_bottom, radius), min(r_top, radius)
    t = p["thickness"]
    profile = [(0.0, y0), (r_bottom, y0)]
    profile += [(r_bottom + s * (r_top - r_bottom), y0 + s * height) for s in (0.33, 0.66, 1.0)]
    profile += [(r_top - t, y1), (r_bottom - t, y0 + t), (0.0, y0 + t)]
    body = revolve_profile(np.array(profile))
    # Handle: a loop in the xy plane from the upper wall out to the reach and back down.
    span = p["handle_span"] * height
    y_mid = 0.0 + 0.05 * height
    s = np.linspace(-np.pi / 2.0, np.pi / 2.0, 24)
    cos_s = np.sign(np.cos(s)) * np.abs(np.cos(s)) ** (1.0 / p["handle_shape"])
    wall_x = 0.5 * (r_bottom + r_top) - t
    outer = reach - tube
    x = wall_x + (outer - wall_x) * cos_s
    y = y_mid - 0.5 * span * np.sin(s)
    handle = _handle_tube(np.stack([x, y], axis=1), tube, tube * 1.4)
    return [body, handle], p


def _laptop(rng: np.random.Generator, split: str) -> tuple[list[trimesh.Trimesh], dict]:
    mean = mean_sizes_m()[4].astype(np.float64)
    scale = float(np.clip(np.exp(rng.normal(0.0, 0.12)), 0.75, 1.3))
    width = mean[0] * scale * float(np.clip(np.exp(rng.normal(0.0, 0.06)), 0.85, 1.15))
    p = draw_style(5, rng, split)
    depth = width * p["depth_ratio"]
    tb, tl = p["base_thickness"], p["lid_thickness"]
    base = _box((width, tb, depth), (0.0, tb / 2.0, 0.0))
    keyboard = _box((width * 0.86, 0.0015, depth * 0.42), (0.0, tb + 0.00075, -depth * 0.12))
    touchpad = _box((width * 0.3, 0.001, depth * 0.22), (0.0, tb + 0.0005, depth * 0.28))
    lid = _box((width, depth, tl), (0.0, depth / 2.0, -tl / 2.0))
    screen = _box(
        (width - 2 * p["bezel"], depth - 2 * p["bezel"], 0.0015),
        (0.0, depth / 2.0, 0.00075),
    )
    lid_parts = _merge([lid, screen])
    # Lid rotated about the hinge axis (x) at the back edge of the base; angle 90 = upright.
    tilt = np.deg2rad(p["lid_angle_deg"] - 90.0)
    rot = trimesh.transformations.rotation_matrix(-tilt, (1.0, 0.0, 0.0))
    rot[:3, 3] = (0.0, tb, -depth / 2.0)
    lid_parts.apply_transform(rot)
    return [base, keyboard, touchpad, lid_parts], p


def _camera(rng: np.random.Generator, split: str) -> tuple[list[trimesh.Trimesh], dict]:
    size = _jittered_size(3, rng, round_xz=False)
    sx, sy, sz = size
    p = draw_style(3, rng, split)
    body_d = sz * p["body_depth"]
    body_h = sy * (1.0 - p["hump_height"])
    z_back = -sz / 2.0
    y_bottom = -sy / 2.0
    body = _box(
        (sx * (1 - p["grip"] * 0.3), body_h, body_d),
        (-sx * p["grip"] * 0.15, y_bottom + body_h / 2.0, z_back + body_d / 2.0),
    )
    grip_w = sx * p["grip"]
    grip = _box(
        (grip_w, body_h * 0.9, body_d * 1.35),
        (sx / 2.0 - grip_w / 2.0, y_bottom + body_h * 0.45, z_back + body_d * 0.675),
    )
    hump_h = sy - body_h
    hump = _box(
        (sx * 0.35, hump_h, body_d * 0.7),
        (-sx * 0.08, y_bottom + body_h + hump_h / 2.0, z_back + body_d * 0.4),
    )
    button = _cylinder_z(0.005, 0.006, 0.0, (0.0, 0.0), sections=12)
    button.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, (1, 0, 0)))
    button.apply_translation((sx * 0.3, y_bottom + body_h, z_back + body_d * 0.6))
    lens_r = p["lens_radius"] * 0.5 * min(sx * 0.8, body_h * 0.95)
    lens_len = sz - body_d
    lens_centre = (-sx * p["grip"] * 0.15, y_bottom + body_h * 0.5)
    z0 = z_back + body_d
    if p["lens_steps"] < 0.5:
        parts = [_cylinder_z(lens_r, lens_len, z0, lens_centre)]
    else:
        parts = [
            _cylinder_z(lens_r, lens_len * 0.45, z0, lens_centre),
            _cylinder_z(lens_r * 0.85, lens_len * 0.4, z0 + lens_len * 0.45, lens_centre),
            _cylinder_z(lens_r * 0.92, lens_len * 0.15, z0 + lens_len * 0.85, lens_centre),
        ]
    return [body, grip, hump, button, *parts], p


_BUILDERS: dict[int, Callable[[np.random.Generator, str], tuple[list[trimesh.Trimesh], dict]]] = {
    1: _bottle,
    2: _bowl,
    3: _camera,
    4: _can,
    5: _laptop,
    6: _mug,
}


def make_shape(category_id: int, rng: np.random.Generator, split: str = "train") -> ShapeModel:
    """Build a random object of a category in its canonical frame.

    Args:
        category_id: NOCS id 1..6.
        rng: the random generator (the shape is a deterministic function of its state).
        split: "train" or "test": which half of each style parameter's range to draw from.

    Returns:
        A :class:`ShapeModel` whose box is centred at the origin (mug: at the cylinder axis).
    """
    _check_split(split)
    category = category_by_id(category_id)
    parts, params = _BUILDERS[category.id](rng, split)
    mesh = _merge(parts)
    handle_faces = np.zeros(len(mesh.faces), dtype=bool)
    if category.id == 6:
        handle_faces[len(parts[0].faces) :] = True
    vertices = np.asarray(mesh.vertices)
    if category.id == 6:
        # Centre y only: the origin stays on the cylinder axis.
        low, high = vertices.min(0), vertices.max(0)
        vertices = vertices - np.array([0.0, (low[1] + high[1]) / 2.0, 0.0])
    else:
        low, high = vertices.min(0), vertices.max(0)
        vertices = vertices - (low + high) / 2.0
    mesh = trimesh.Trimesh(vertices, np.asarray(mesh.faces), process=False)
    size = 2.0 * np.abs(vertices).max(0)
    digest = hashlib.sha1(
        repr(sorted((k, round(v, 9)) for k, v in params.items())).encode()
        + np.round(size, 6).tobytes()
    ).hexdigest()[:10]
    return ShapeModel(
        category_id=category.id,
        name=f"synth_{category.name}_{split}_{digest}",
        mesh=mesh,
        size_m=size,
        handle_faces=handle_faces,
        params={k: float(v) for k, v in params.items()},
    )


def make_distractor(rng: np.random.Generator) -> trimesh.Trimesh:
    """A random unlabelled clutter object (box, cylinder, sphere, cone or torus-like ring).

    The mesh rests on y = 0 (its lowest point), centred on the y axis, metres; 3-25 cm across.
    """
    kind = int(rng.integers(0, 5))
    a, b, c = rng.uniform(0.03, 0.25, size=3)
    if kind == 0:
        mesh = trimesh.creation.box(extents=(a, b * 0.8, c))
    elif kind == 1:
        mesh = trimesh.creation.cylinder(radius=a / 2.0, height=b, sections=24)
        mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, (1, 0, 0)))
    elif kind == 2:
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=a / 2.0)
        mesh.apply_scale((1.0, rng.uniform(0.5, 1.0), 1.0))
    elif kind == 3:
        mesh = trimesh.creation.cone(radius=a / 2.0, height=b, sections=24)
        mesh.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, (1, 0, 0)))
    else:
        profile = np.array(
            [
                (a / 2.0, 0.0),
                (a / 2.0 + 0.02, 0.01),
                (a / 2.0, 0.02),
                (a / 2.0 - 0.02, 0.01),
                (a / 2.0, 0.0),
            ]
        )
        mesh = revolve_profile(profile, sections=24)
    vertices = np.asarray(mesh.vertices)
    low, high = vertices.min(0), vertices.max(0)
    shift = np.array([-(low[0] + high[0]) / 2.0, -low[1], -(low[2] + high[2]) / 2.0])
    return trimesh.Trimesh(vertices + shift, np.asarray(mesh.faces), process=False)
