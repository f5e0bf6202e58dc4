"""Synthetic NOCS-style data: procedural objects, table-top scenes, depth rendering, writer.

``generate_scene(seed, config)`` renders one scene (depth in mm, panoptic instance labels,
intrinsics and per-object ground truth in the camera optical frame); ``write_nocs_dataset``
writes many of them in the NOCS layout that :mod:`gpv_pose_core.data.nocs` reads.
"""

from __future__ import annotations

from gpv_pose_core.data.synth.nocs_writer import WriteSummary, write_nocs_dataset
from gpv_pose_core.data.synth.scene import (
    REAL275_INTRINSICS,
    SceneConfig,
    SceneObject,
    SyntheticScene,
    generate_scene,
    intrinsics_matrix,
)
from gpv_pose_core.data.synth.sensor_noise import SensorNoiseConfig
from gpv_pose_core.data.synth.shapes import ShapeModel, SynthError, make_shape

__all__ = [
    "REAL275_INTRINSICS",
    "SceneConfig",
    "SceneObject",
    "SensorNoiseConfig",
    "ShapeModel",
    "SynthError",
    "SyntheticScene",
    "WriteSummary",
    "generate_scene",
    "intrinsics_matrix",
    "make_shape",
    "write_nocs_dataset",
]
