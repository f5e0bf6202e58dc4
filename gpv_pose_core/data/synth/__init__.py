"""Synthetic NOCS-style data: procedural objects, table-top scenes, depth rendering, writer.

``generate_scene(seed, config)`` renders one scene (depth in mm, panoptic instance labels,
intrinsics and per-object ground truth in the camera optical frame); ``write_nocs_dataset``
writes many of them in the NOCS layout that :mod:`gpv_pose_core.data.nocs` reads. Optional
harder-data effects (mask errors, occluders, flying pixels, blob holes, stereo noise, tilt, camera
presets) are named in :mod:`gpv_pose_core.data.synth.presets`; ``hard_scene_config`` switches
them all on (docs/synthetic_data.md).
"""

from __future__ import annotations

from gpv_pose_core.data.synth.cameras import CAMERA_PRESETS, CameraModel, camera_preset
from gpv_pose_core.data.synth.mask_errors import MaskErrorConfig, MaskPerturbation
from gpv_pose_core.data.synth.nocs_writer import WriteSummary, write_nocs_dataset
from gpv_pose_core.data.synth.presets import EFFECTS, apply_effects, hard_scene_config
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
    "CAMERA_PRESETS",
    "EFFECTS",
    "REAL275_INTRINSICS",
    "CameraModel",
    "MaskErrorConfig",
    "MaskPerturbation",
    "SceneConfig",
    "SceneObject",
    "SensorNoiseConfig",
    "ShapeModel",
    "SynthError",
    "SyntheticScene",
    "WriteSummary",
    "apply_effects",
    "camera_preset",
    "generate_scene",
    "hard_scene_config",
    "intrinsics_matrix",
    "make_shape",
    "write_nocs_dataset",
]
