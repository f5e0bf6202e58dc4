"""gpv_pose_core: category-level 6D object pose and size estimation (GPV-Pose), torch + numpy
only (it never imports ROS).

What a user imports first stands here::

    from gpv_pose_core import PoseEstimator, load_network, CATEGORIES

    estimator = PoseEstimator.from_checkpoint()          # the packaged model
    poses = estimator.estimate(depth_mm, instances, K)   # metres, camera optical frame

The public names (each documented where it is defined):

- ``PoseEstimator``, ``ObjectPose``, ``FrameResult`` (``estimator``): depth + instance masks ->
  poses; ``load_network``, ``save_checkpoint``, ``read_metadata``, ``CheckpointError``
  (``model.checkpoints``); ``GPVNet`` (``model.network``).
- ``CATEGORIES``, ``Category``, ``category_by_id``, ``category_by_name`` (``categories``).
- ``recover_pose`` (``geometry``), ``sample_object_points`` (``sampling``).

The rooms: ``model/`` (the network, its 3D-GCN operations and native kernels, checkpoints,
packaged weights), ``training/``, ``evaluation/`` (NOCS metrics, dataset evaluation, the speed
benchmark), ``data/`` (the NOCS reader, the synthetic generator), ``refinement/`` (the
estimator's numpy steps after the network: mug handle, camera faces, laptop planes, box). Names
other than ``categories`` load on first use, so ``import gpv_pose_core.categories`` stays
light.

``GPV_POSE_ISA=generic|avx2|avx512|amx`` (set before the process starts) runs the native
kernels, oneDNN and ATen at that instruction-set level (``model.ops.isa``).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from gpv_pose_core.categories import CATEGORIES, Category, category_by_id, category_by_name
from gpv_pose_core.model.ops.isa import export_torch_limits

# GPV_POSE_ISA also caps oneDNN and ATen; they read their variables at torch's first CPU op.
export_torch_limits()

if TYPE_CHECKING:
    from gpv_pose_core.estimator import FrameResult, ObjectPose, PoseEstimator
    from gpv_pose_core.geometry import recover_pose
    from gpv_pose_core.model.checkpoints import (
        CheckpointError,
        load_network,
        read_metadata,
        save_checkpoint,
    )
    from gpv_pose_core.model.network import GPVNet
    from gpv_pose_core.sampling import sample_object_points

#: Public name -> the module that defines it (imported on first access).
_LAZY = {
    "PoseEstimator": "gpv_pose_core.estimator",
    "ObjectPose": "gpv_pose_core.estimator",
    "FrameResult": "gpv_pose_core.estimator",
    "load_network": "gpv_pose_core.model.checkpoints",
    "save_checkpoint": "gpv_pose_core.model.checkpoints",
    "read_metadata": "gpv_pose_core.model.checkpoints",
    "CheckpointError": "gpv_pose_core.model.checkpoints",
    "GPVNet": "gpv_pose_core.model.network",
    "recover_pose": "gpv_pose_core.geometry",
    "sample_object_points": "gpv_pose_core.sampling",
}

__all__ = [
    "CATEGORIES",
    "Category",
    "CheckpointError",
    "FrameResult",
    "GPVNet",
    "ObjectPose",
    "PoseEstimator",
    "category_by_id",
    "category_by_name",
    "load_network",
    "read_metadata",
    "recover_pose",
    "sample_object_points",
    "save_checkpoint",
]
__version__ = "0.1.0"


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'gpv_pose_core' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
