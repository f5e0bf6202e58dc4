"""Toy training objects for the heading and up networks' tests: cameras and mugs made of a box
with a block sticking out toward the object's +z, at random poses.

Import it from a test with ``sys.path.insert(0, str(Path(__file__).parent))`` then
``import toy_objects`` (pytest runs with ``--import-mode=importlib``).
"""

from __future__ import annotations

import numpy as np

from gpv_pose_core.rotations import quaternion_xyzw_to_matrix
from gpv_pose_core.training.data import ObjectSamples


def toy_samples(count: int, points: int, seed: int = 0) -> ObjectSamples:
    """Cameras (index 2) and mugs (index 5) made of a box with a block sticking out toward the
    object's +z (so their heading shows), at random poses; every other mug's handle hidden."""
    rng = np.random.default_rng(seed)
    body = rng.uniform([-0.04, -0.03, -0.05], [0.04, 0.03, 0.0], size=(count, points // 2, 3))
    lens = rng.uniform([-0.015, -0.015, 0.0], [0.015, 0.015, 0.05],
                       size=(count, points - points // 2, 3))
    local = np.concatenate([body, lens], axis=1)
    quats = rng.normal(size=(count, 4))
    rotation = np.stack([quaternion_xyzw_to_matrix(q / np.linalg.norm(q)) for q in quats])
    translation = rng.uniform([-0.1, -0.1, 0.5], [0.1, 0.1, 0.9], size=(count, 3))
    cam = np.einsum("mij,mnj->mni", rotation, local) + translation[:, None]
    category = np.where(np.arange(count) % 2 == 0, 2, 5)
    return ObjectSamples(
        points=cam.astype(np.float32), rotation=rotation.astype(np.float32),
        translation=translation.astype(np.float32),
        size=np.tile([0.08, 0.06, 0.1], (count, 1)).astype(np.float32),
        category_index=category.astype(np.int64),
        handle_visible=(np.arange(count) % 4 != 1),
        frame_index=np.arange(count, dtype=np.int64), object_index=np.zeros(count, np.int64),
        prefixes=[f"f{i}" for i in range(count)])
