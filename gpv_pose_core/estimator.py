"""``PoseEstimator``: depth image + panoptic label image + intrinsics -> 6D poses and sizes.

Inputs of a frame:

- ``depth``: ``(H, W)`` uint16 (or any integer type) in units of ``depth_scale`` metres, or a
  float image in metres; 0 / NaN / inf mean "no measurement";
- ``instances``: ``(H, W)`` integer label image, ``value = category_id * 1000 +
  instance_number``, 0 = background, category ids 1..6 (REFERENCE §1: bottle, bowl, camera,
  can, laptop, mug);
- ``K``: ``(3, 3)`` pinhole camera matrix in pixels.

Outputs are in the camera optical frame (x right, y down, z forward): ``rotation`` maps object
coordinates to camera coordinates (column vectors), ``translation`` is the object centre in
metres, ``size`` the full box extents along the object's x, y, z in metres.

All valid objects of a frame go through ``network.forward_pose`` as one batch under
``torch.inference_mode()``. With ``samples = S > 1`` each object's points are drawn S times
independently (the batch has S clouds per object) and its S estimates are averaged
(:func:`gpv_pose_core.geometry.average_pose_samples`): S times the network's work per object,
for steadier poses (the NOCS metrics per S: docs/refinements.md). Per-object problems (empty
or tiny mask, no valid depth, unknown category) skip that object with a reason
(``FrameResult.skipped``); frame-level problems raise :class:`EstimatorInputError`.

Box refinement (``refine_box``, on by default): after the network, :meth:`estimate_frame` moves
each object's box centre and size toward the extent of the object's own sampled points, where
those points fit the predicted box (:mod:`gpv_pose_core.refinement.box`; the rotation is never
changed). It looks at ``BoxRefinement.cloud_points`` (1024) points at least: with fewer per
network draw (the 256-point model) more are drawn from the same mask after the network's draws,
for the refinement alone. It is not part of GPV-Pose; ``refine_box=False`` gives the network's
regression alone, as :meth:`estimate_points` always does.

Mug handle (``refine_handle``, on by default): before the box refinement, a mug whose handle its
points show is turned about its up axis toward the handle and its centre put on its body's axis
(:mod:`gpv_pose_core.refinement.handle`), from the same points (``HandleRefinement.cloud_points``
at least, drawn the same way), its search weighted by the packaged mug heading network (run here
on the mug's first ``HandleRefinement.network_points``; where no handle shows, a sure network
turns the mug). Not part of GPV-Pose either; ``refine_handle=False`` turns it off.
Camera faces (``refine_faces``, on by default): likewise, a camera's rotation is snapped to the
flat faces its points show (:mod:`gpv_pose_core.refinement.faces`); ``refine_faces=False`` turns
it off. Laptops (``refine_laptop``, on by default): a laptop's rotation is turned onto the planes
of its base and lid (:mod:`gpv_pose_core.refinement.laptop`); ``refine_laptop=False`` turns it
off. Bottles and cans (``refine_axis``, on by default): the up axis is turned onto the axis of
revolution their points' normals meet, and after the box refinement the centre is put on that
axis (:mod:`gpv_pose_core.refinement.axis`); ``refine_axis=False`` turns it off. Cameras
(``refine_heading``, on by default): before the face step, a small network of our own reads
from the points which turn about the predicted up axis the predicted frame needs, and a
confident large turn is applied (:mod:`gpv_pose_core.refinement.heading`; mugs too, before the
handle step, given a mug network of one's own); the face step polishes the new heading;
``refine_heading=False`` turns it off. Cameras, bowls and mugs (``refine_up``, on by default):
after the heading check, another small network of ours per category reads where the true up
axis lies in the predicted frame, and the frame is tilted onto it
(:mod:`gpv_pose_core.refinement.up`); ``refine_up=False`` turns it off.

Precision: ``"fp32"``; ``"bf16"`` (``GPVNet.forward_pose(..., precision="bf16")``, its large
products in bfloat16; a network without that argument runs under ``torch.autocast``; on a CPU
without AMX it still works, only slower); ``"int8"`` (the heads' per-point layers in int8 on
the native kernels, ``GPVNet`` only; the heading and up checks' networks then run their
per-point layers in int8 too, ``gpv_pose_core.model.check_path``); ``"auto"`` = bf16 on CUDA
devices that support it and on CPUs where
``gpv_pose_core.model.hardware.cpu_supports_amx_bf16()`` is true, int8 on AVX2 / AVX-512 CPUs
without AMX that have the native kernels, fp32 otherwise (the fastest precision whose NOCS
metrics stay within 1.0 of fp32 on each, measured in docs/performance.md).
Importing this module changes no global torch setting; ``num_threads`` sets
``torch.set_num_threads`` only when given.
"""

from __future__ import annotations

import contextlib
import inspect
import os
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, NamedTuple, TypeVar

import numpy as np
import torch
from torch import Tensor

from gpv_pose_core.categories import CATEGORIES, is_rotationally_symmetric, mean_sizes_m
from gpv_pose_core.geometry import (
    average_pose_samples,
    recover_pose,
    symmetric_y_only,
)
from gpv_pose_core.model.check_path import CheckPrecision, check_forward
from gpv_pose_core.model.checkpoints import (
    CheckpointError,
    load_network,
    read_metadata,
    resolve_checkpoint,
)
from gpv_pose_core.model.hardware import (
    cpu_supports_amx_bf16,
    isa_level,
    keep_freed_heap_memory,
    numpy_blas_on_calling_thread,
)
from gpv_pose_core.model.heading_net import HeadingNet, load_heading_net, packaged_heading_path
from gpv_pose_core.model.ops import gcn3d_kernels
from gpv_pose_core.model.outputs import PoseOutput
from gpv_pose_core.model.up_net import UP_CATEGORIES, UpNet, load_up_net, packaged_up_path
from gpv_pose_core.refinement.axis import AxisRefinement, centre_on_axis, refine_axis
from gpv_pose_core.refinement.box import BoxRefinement, refine_box
from gpv_pose_core.refinement.faces import FaceRefinement, refine_faces
from gpv_pose_core.refinement.handle import HandleRefinement, refine_handle
from gpv_pose_core.refinement.heading import HeadingRefinement, heading_input, refine_heading
from gpv_pose_core.refinement.laptop import LaptopRefinement, refine_laptop
from gpv_pose_core.refinement.up import UpRefinement, refine_up
from gpv_pose_core.sampling import (
    CATEGORY_BAND_FLOOR_M,
    DEFAULT_MAX_DEPTH_M,
    DEFAULT_MIN_DEPTH_M,
    DEFAULT_MIN_POINTS,
    DEFAULT_NUM_POINTS,
    DEFAULT_OUTLIER_MAD_FACTOR,
    MAX_SAMPLES,
    SamplingError,
    category_outlier_band_m,
    depth_to_metres,
    label_pixel_groups,
    sample_point_sets_from_pixels,
    validate_intrinsics,
)

if TYPE_CHECKING:
    from torch import nn

__all__ = [
    "EstimatorInputError",
    "ObjectPose",
    "SkippedObject",
    "FrameResult",
    "PoseBatch",
    "PoseEstimator",
    "resolve_precision",
    "LABEL_CATEGORY_FACTOR",
]

#: ``label = category_id * LABEL_CATEGORY_FACTOR + instance_number``.
LABEL_CATEGORY_FACTOR = 1000
Precision = Literal["fp32", "bf16", "int8", "auto"]
#: Instruction-set levels on which ``precision="auto"`` takes int8 (no AMX there).
INT8_LEVELS = frozenset({"avx2", "avx512"})
_CATEGORY_BY_ID = {c.id: c for c in CATEGORIES}
_MUG_ID = next(c.id for c in CATEGORIES if c.name == "mug")
_CAMERA_ID = next(c.id for c in CATEGORIES if c.name == "camera")
_LAPTOP_ID = next(c.id for c in CATEGORIES if c.name == "laptop")
_BOTTLE_ID = next(c.id for c in CATEGORIES if c.name == "bottle")
_CAN_ID = next(c.id for c in CATEGORIES if c.name == "can")
_BOWL_ID = next(c.id for c in CATEGORIES if c.name == "bowl")


class _RotationStep(NamedTuple):
    """The step that turns a category's rotation, before the box step: the estimator attribute
    holding its settings, its function (whose result has ``rotation`` and, for the handle step,
    the ``translation_m`` it moved onto the mug's axis) and, where the step also places the
    centre after the box step, ``after_box(translation_m, size_m, result, settings) ->
    translation_m``."""

    attribute: str
    refine: Callable[..., Any]
    after_box: Callable[..., np.ndarray] | None = None


_AXIS_STEP = _RotationStep("axis_refinement", refine_axis, centre_on_axis)
_ROTATION_STEP: dict[int, _RotationStep] = {
    _MUG_ID: _RotationStep("handle_refinement", refine_handle),
    _CAMERA_ID: _RotationStep("face_refinement", refine_faces),
    _LAPTOP_ID: _RotationStep("laptop_refinement", refine_laptop),
    _BOTTLE_ID: _AXIS_STEP,
    _CAN_ID: _AXIS_STEP,
}


#: The categories whose rotation the heading check may turn first, by id: the settings field
#: naming a network file for it (cameras: the packaged one when None; mugs: only with a file).
_HEADING_WEIGHTS_FIELD = {_CAMERA_ID: "camera_weights", _MUG_ID: "mug_weights"}
#: The categories the up check may tilt, by id: the settings field naming a network file for
#: it (None: the packaged one where one ships, ``UP_CATEGORIES``; else not checked).
_UP_WEIGHTS_FIELD = {_CAMERA_ID: "camera_weights", _BOWL_ID: "bowl_weights",
                     _MUG_ID: "mug_weights"}

_Settings = TypeVar("_Settings", BoxRefinement, HandleRefinement, FaceRefinement, LaptopRefinement,
                    AxisRefinement, HeadingRefinement, UpRefinement)


def _settings(argument: str, value: object, kind: type[_Settings]) -> _Settings | None:
    """A refinement's settings from the estimator's ``refine_*`` argument: True = the defaults,
    False = None (off), or the given settings."""
    if isinstance(value, kind):
        return value
    if isinstance(value, bool):
        return kind() if value else None
    raise EstimatorInputError(
        f"{argument} must be a bool or a {kind.__name__}, got {value!r}")


def _usable(rotation: np.ndarray, translation_m: np.ndarray, size_m: np.ndarray) -> bool:
    """Whether a network pose can be refined: finite, with a positive size (a diverged model's
    pose is passed through unrefined, where the refinements would raise)."""
    return bool(np.isfinite(size_m).all() and (size_m > 0).all()
                and np.isfinite(translation_m).all() and np.isfinite(rotation).all())


def _network_file(chosen: str | None, category: str, packaged: Callable[[str], Path],
                  check: str, remedy: str) -> str:
    """The file of a ``check`` ("heading" / "up") network for ``category``: ``chosen`` (a
    settings field), else the packaged one; ``remedy`` completes the error's sentence.

    Raises:
        CheckpointError: the packaged file is not in this install.
    """
    path = str(chosen) if chosen else str(packaged(category))
    if not chosen and not os.path.isfile(path):
        raise CheckpointError(
            f"the packaged {check} network for {category}s is not in this install (looked for "
            f"{path}); {remedy}")
    return path


def _check_output(
    network: HeadingNet | UpNet,
    points_cam_m: np.ndarray,
    rotation: np.ndarray,
    translation_m: np.ndarray,
    size_m: np.ndarray,
    precision: CheckPrecision = "fp32",
) -> Tensor:
    """A check network's output for one object's pose (a heading network's logits, an up
    network's unit vector), float64, from its points ``(N, 3)`` (camera frame, metres) in the
    predicted frame; on the CPU in ``precision`` (``model.check_path.check_forward``)."""
    inputs = torch.from_numpy(heading_input(points_cam_m, rotation, translation_m, size_m))
    return check_forward(network, inputs[None], precision)[0].double()


def _turn_probabilities(
    network: HeadingNet,
    points_cam_m: np.ndarray,
    rotation: np.ndarray,
    translation_m: np.ndarray,
    size_m: np.ndarray,
    precision: CheckPrecision = "fp32",
) -> np.ndarray:
    """``(bins,)`` float64 a heading network's turn distribution (``_check_output``)."""
    logits = _check_output(network, points_cam_m, rotation, translation_m, size_m, precision)
    return torch.softmax(logits, dim=-1).numpy()


def _checked_heading(
    network: HeadingNet,
    settings: HeadingRefinement,
    points_cam_m: np.ndarray,
    rotation: np.ndarray,
    translation_m: np.ndarray,
    size_m: np.ndarray,
    precision: CheckPrecision = "fp32",
) -> np.ndarray:
    """A camera's (or mug's) rotation after the heading check
    (:mod:`gpv_pose_core.refinement.heading`): ``network`` on the first ``settings.points`` of
    its points, on the CPU in ``precision``."""
    points = points_cam_m.reshape(-1, 3)[: settings.points]
    probabilities = _turn_probabilities(network, points, rotation, translation_m, size_m,
                                        precision)
    return refine_heading(rotation, probabilities, settings).rotation


def _checked_up(
    network: UpNet,
    settings: UpRefinement,
    points_cam_m: np.ndarray,
    rotation: np.ndarray,
    translation_m: np.ndarray,
    size_m: np.ndarray,
    precision: CheckPrecision = "fp32",
) -> np.ndarray:
    """A camera's (bowl's, mug's) rotation after the up check
    (:mod:`gpv_pose_core.refinement.up`): ``network`` on the first ``settings.points`` of its
    points, on the CPU in ``precision``."""
    points = points_cam_m.reshape(-1, 3)[: settings.points]
    up = _check_output(network, points, rotation, translation_m, size_m, precision).numpy()
    return refine_up(rotation, up, settings).rotation


class EstimatorInputError(ValueError):
    """Frame-level input the estimator cannot use (shapes, types, intrinsics)."""


@dataclass(frozen=True)
class ObjectPose:
    """The pose and size of one object.

    Attributes:
        category: category name ("bottle", ...).
        category_id: NOCS id 1..6.
        instance_label: the object's value in the label image.
        rotation: ``(3, 3)`` float64 object -> camera rotation (det +1).
        translation: ``(3,)`` float64 metres, object centre in the camera frame.
        size: ``(3,)`` float64 metres, full box extents along the object's x, y, z.
        conf_y: network confidence of the object y axis, (0, 1).
        conf_x: network confidence of the object x axis, (0, 1); for rotationally symmetric
            categories it did not enter the rotation.
        num_points: valid depth points of the object (after outlier removal) that the network's
            input points were drawn from.
    """

    category: str
    category_id: int
    instance_label: int
    rotation: np.ndarray
    translation: np.ndarray
    size: np.ndarray
    conf_y: float
    conf_x: float
    num_points: int

    def matrix(self) -> np.ndarray:
        """``(4, 4)`` float64 homogeneous object -> camera transform (metres)."""
        transform = np.eye(4)
        transform[:3, :3] = self.rotation
        transform[:3, 3] = self.translation
        return transform


@dataclass(frozen=True)
class SkippedObject:
    """An object of the label image that got no pose, and why (a sentence for a warning)."""

    instance_label: int
    category_id: int
    reason: str


@dataclass
class FrameResult:
    """Everything ``estimate_frame`` found.

    Attributes:
        poses: one :class:`ObjectPose` per estimated object, ascending ``instance_label``.
        skipped: objects without a pose, ascending ``instance_label``.
        timings_ms: ``"sampling"`` (labels -> points), ``"network"`` (network + pose
            recovery), ``"total"`` (the whole call), milliseconds.
    """

    poses: list[ObjectPose]
    skipped: list[SkippedObject]
    timings_ms: dict[str, float] = field(default_factory=dict)


class PoseBatch(NamedTuple):
    """Poses of a batch of point sets, numpy arrays.

    Attributes:
        rotation: ``(B, 3, 3)`` float64 object -> camera rotations.
        translation: ``(B, 3)`` float64 metres, camera frame.
        size: ``(B, 3)`` float64 metres, full extents.
        conf_y: ``(B,)`` float64 y-axis confidences.
        conf_x: ``(B,)`` float64 x-axis confidences.
    """

    rotation: np.ndarray
    translation: np.ndarray
    size: np.ndarray
    conf_y: np.ndarray
    conf_x: np.ndarray


def resolve_precision(
    precision: str, device: torch.device
) -> Literal["fp32", "bf16", "int8"]:
    """Turn ``"fp32" | "bf16" | "int8" | "auto"`` into the precision used on ``device`` (module
    doc)."""
    if precision not in ("fp32", "bf16", "int8", "auto"):
        raise EstimatorInputError(
            f"precision must be 'fp32', 'bf16', 'int8' or 'auto', got {precision!r}")
    if precision != "auto":
        return precision  # type: ignore[return-value]
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    if device.type == "cpu":
        if cpu_supports_amx_bf16():
            return "bf16"
        # Without AMX the int8 heads are the fastest path that meets the accuracy limits on
        # AVX2 / AVX-512 CPUs (docs/performance.md); the scalar C build of other CPUs is not.
        if isa_level().name in INT8_LEVELS and gcn3d_kernels.native_kernels() is not None:
            return "int8"
    return "fp32"


def checkpoint_num_points(metadata: Mapping[str, Any]) -> int:
    """Points per object a checkpoint was trained with (``num_points_train``), else 1028."""
    value = metadata.get("num_points_train")
    try:
        count = int(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return DEFAULT_NUM_POINTS
    return count if count >= 1 else DEFAULT_NUM_POINTS


class PoseEstimator:
    """Category-level 6D pose and size of every labelled object of a depth frame.

    Args:
        network: a ``GPVNet`` (moved to ``device`` and put in eval mode).
        device: ``"cpu"``, ``"cuda"``, ``"cuda:1"`` or a ``torch.device``.
        precision: ``"fp32"``, ``"bf16"`` or ``"auto"`` (module docstring).
        num_points: points per object fed to the network (1028 as trained).
        min_points: objects with fewer valid depth points are skipped.
        max_objects: at most this many objects per frame (the largest masks); the others are
            skipped with a reason. None: no limit.
        seed: None: random sampling and the network's random pooling draw from fresh entropy
            (and torch's global generator). An int: every call is deterministic, each object's
            points are drawn from a generator seeded by ``(seed, instance_label)`` (so an object
            gets the same points whatever else is in the frame) and the network's pooling
            draws come from a generator seeded with ``seed`` for each call (the same draws as
            after ``torch.manual_seed(seed)``; torch's global state is not touched, so seeded
            calls from several threads at once give the same results as one after another).
        min_depth_m, max_depth_m, outlier_mad_factor, outlier_min_band_m: sampling settings
            (see :mod:`gpv_pose_core.sampling`); an object's outlier band floor is
            ``category_outlier_band_m(category_id, outlier_min_band_m)`` (1.25 x its category's
            mean box diagonal, at least ``outlier_min_band_m``).
        num_threads: if given, ``torch.set_num_threads(num_threads)`` (a process-wide setting).
        samples: point draws per object in :meth:`estimate_frame`, 1..``MAX_SAMPLES``; above 1
            the draws' estimates are averaged (module docstring), at ``samples`` times the
            network's work.
        refine_box: True (default): :meth:`estimate_frame` refines each box from the object's
            points with the default :class:`~gpv_pose_core.refinement.box.BoxRefinement`; a
            ``BoxRefinement``: with those settings; False: the network's boxes unchanged.
        refine_handle: True (default): :meth:`estimate_frame` turns each mug toward the handle
            its points show (module docstring) with the default
            :class:`~gpv_pose_core.refinement.handle.HandleRefinement`; a ``HandleRefinement``:
            with those settings; False: the network's mug rotations unchanged.
        refine_faces: True (default): :meth:`estimate_frame` snaps each camera's rotation to
            the flat faces its points show (module docstring) with the default
            :class:`~gpv_pose_core.refinement.faces.FaceRefinement`; a ``FaceRefinement``: with
            those settings; False: the network's camera rotations unchanged.
        refine_laptop: True (default): :meth:`estimate_frame` turns each laptop's rotation
            onto the planes of its base and lid (module docstring) with the default
            :class:`~gpv_pose_core.refinement.laptop.LaptopRefinement`; a
            ``LaptopRefinement``: with those settings; False: the network's laptop rotations
            unchanged.
        refine_axis: True (default): :meth:`estimate_frame` turns each bottle's and can's up
            axis onto the axis of revolution its points show (module docstring) with the
            default :class:`~gpv_pose_core.refinement.axis.AxisRefinement`; an
            ``AxisRefinement``: with those settings; False: the network's bottle and can
            rotations unchanged.
        refine_heading: True (default): :meth:`estimate_frame` first turns each camera about
            its predicted up axis where the packaged heading network is confident of a large
            turn (module docstring), with the default
            :class:`~gpv_pose_core.refinement.heading.HeadingRefinement`; a
            ``HeadingRefinement``: with those settings (and network files: a mug network
            checks mugs too); False: off.
        refine_up: True (default): :meth:`estimate_frame` then tilts each camera's, bowl's and
            mug's frame onto the up axis the packaged up network of its category reads from its
            points (module docstring), with the default
            :class:`~gpv_pose_core.refinement.up.UpRefinement`; an ``UpRefinement``: with those
            settings (and network files of one's own); False: off.
        handle_network: True (default): the mug handle step reads the packaged mug heading
            network (or ``HandleRefinement.weights``) as its prior; False: the step from the
            points alone (``HandleRefinement(use_network=False)``, whatever ``refine_handle``
            holds), which saves the network's ~1.5-2.6 ms a mug (Zen 1, int8).
    """

    #: The attributes holding the settings of the steps after the network (None = off), in
    #: the order they run: each may be set to None or to new settings between frames.
    REFINEMENT_ATTRIBUTES = ("heading_refinement", "up_refinement", "handle_refinement",
                             "face_refinement", "laptop_refinement", "axis_refinement",
                             "box_refinement")
    #: What :meth:`refinements_text` calls each of them, in the order it names them.
    REFINEMENT_LABELS = {"box_refinement": "box refinement",
                         "handle_refinement": "mug handle refinement",
                         "face_refinement": "camera face refinement",
                         "laptop_refinement": "laptop refinement",
                         "axis_refinement": "bottle and can axis refinement",
                         "heading_refinement": "camera heading check",
                         "up_refinement": "up check"}

    def __init__(
        self,
        network: nn.Module,
        device: str | torch.device = "cpu",
        precision: Precision = "auto",
        num_points: int = DEFAULT_NUM_POINTS,
        min_points: int = DEFAULT_MIN_POINTS,
        max_objects: int | None = None,
        seed: int | None = None,
        min_depth_m: float = DEFAULT_MIN_DEPTH_M,
        max_depth_m: float = DEFAULT_MAX_DEPTH_M,
        outlier_mad_factor: float | None = DEFAULT_OUTLIER_MAD_FACTOR,
        outlier_min_band_m: float = CATEGORY_BAND_FLOOR_M,
        num_threads: int | None = None,
        samples: int = 1,
        refine_box: bool | BoxRefinement = True,
        refine_handle: bool | HandleRefinement = True,
        refine_faces: bool | FaceRefinement = True,
        refine_laptop: bool | LaptopRefinement = True,
        refine_axis: bool | AxisRefinement = True,
        refine_heading: bool | HeadingRefinement = True,
        refine_up: bool | UpRefinement = True,
        handle_network: bool = True,
    ) -> None:
        try:
            self.device = torch.device(device)
        except (RuntimeError, TypeError) as err:
            raise EstimatorInputError(f"bad device {device!r}: {err}") from None
        self.precision = resolve_precision(precision, self.device)
        #: The check networks' precision (``model.check_path``): int8 with an int8 estimator,
        #: else fp32 (bf16 gains nothing on their small products).
        self.check_precision: CheckPrecision = "int8" if self.precision == "int8" else "fp32"
        if num_points < 1:
            raise EstimatorInputError(f"num_points must be >= 1, got {num_points}")
        if min_points < 1:
            raise EstimatorInputError(f"min_points must be >= 1, got {min_points}")
        if max_objects is not None and max_objects < 1:
            raise EstimatorInputError(f"max_objects must be >= 1 or None, got {max_objects}")
        if isinstance(samples, bool) or not isinstance(samples, int) or not (
            1 <= samples <= MAX_SAMPLES
        ):
            raise EstimatorInputError(
                f"samples must be an int in 1..{MAX_SAMPLES}, got {samples!r}")
        if seed is not None and (not isinstance(seed, int) or seed < 0):
            raise EstimatorInputError(f"seed must be a non-negative int or None, got {seed!r}")
        if num_threads is not None:
            if num_threads < 1:
                raise EstimatorInputError(f"num_threads must be >= 1, got {num_threads}")
            torch.set_num_threads(num_threads)
        if not callable(getattr(network, "forward_pose", None)):
            raise EstimatorInputError(
                f"network must be a GPVNet (with forward_pose), got {type(network).__name__}"
            )
        if self.device.type == "cpu":
            keep_freed_heap_memory()
        self.network = network.to(self.device).eval()
        self._forward_pose: Callable[..., Any] = getattr(self.network, "forward_pose")  # noqa: B009
        # A network whose forward_pose takes ``precision`` (GPVNet) runs its own bf16 path;
        # any other runs under torch.autocast.
        parameters: Mapping[str, inspect.Parameter]
        try:
            parameters = inspect.signature(self._forward_pose).parameters
        except (TypeError, ValueError):
            parameters = {}
        self._native_precision = "precision" in parameters
        # A network whose forward_pose takes ``generator`` (GPVNet) draws its pooling on a
        # generator of each call's own; any other under fork_rng + manual_seed.
        self._takes_generator = "generator" in parameters
        if self.precision == "int8" and not self._native_precision:
            raise EstimatorInputError(
                "precision='int8' needs a network whose forward_pose takes a precision (GPVNet)")
        self.num_points = int(num_points)
        self.min_points = int(min_points)
        self.max_objects = max_objects
        self.samples = samples
        # The steps after the network: None = off (REFINEMENT_ATTRIBUTES names them).
        self.box_refinement = _settings("refine_box", refine_box, BoxRefinement)
        self.handle_refinement = _settings("refine_handle", refine_handle, HandleRefinement)
        if not isinstance(handle_network, bool):
            raise EstimatorInputError(f"handle_network must be True or False, got "
                                      f"{handle_network!r}")
        if not handle_network and self.handle_refinement is not None:
            self.handle_refinement = replace(self.handle_refinement, use_network=False)
        self._heading_networks: dict[str, HeadingNet] = {}
        self._handle_network()  # a missing or bad file fails here
        self.face_refinement = _settings("refine_faces", refine_faces, FaceRefinement)
        self.laptop_refinement = _settings("refine_laptop", refine_laptop, LaptopRefinement)
        self.axis_refinement = _settings("refine_axis", refine_axis, AxisRefinement)
        self.heading_refinement = _settings("refine_heading", refine_heading, HeadingRefinement)
        if self.heading_refinement is not None:
            for category_id in _HEADING_WEIGHTS_FIELD:  # a missing or bad file fails here
                self._heading_network(category_id)
        self.up_refinement = _settings("refine_up", refine_up, UpRefinement)
        self._up_networks: dict[str, UpNet] = {}
        if self.up_refinement is not None:
            for category_id in _UP_WEIGHTS_FIELD:
                self._up_network(category_id)
        self.seed = seed
        self.min_depth_m = float(min_depth_m)
        self.max_depth_m = float(max_depth_m)
        self.outlier_mad_factor = outlier_mad_factor
        self.outlier_min_band_m = float(outlier_min_band_m)
        # Depth-outlier band per category: never tighter than the object can be deep.
        self._band_m = {
            c.id: category_outlier_band_m(c.id, self.outlier_min_band_m) for c in CATEGORIES
        }
        self.checkpoint_metadata: dict[str, Any] = {}
        self._rng = np.random.default_rng()
        self._mean_sizes_m = torch.from_numpy(mean_sizes_m()).to(self.device)

    @classmethod
    def from_checkpoint(
        cls,
        path: str | os.PathLike[str] | None = None,
        device: str | torch.device = "cpu",
        precision: Precision = "auto",
        **kwargs: Any,
    ) -> PoseEstimator:
        """Load a checkpoint (:func:`gpv_pose_core.model.checkpoints.load_network`) and wrap it.

        Args:
            path: ours (safetensors) or the authors' ``.pth``, or the name of a packaged model:
                None / ``"default"`` (1028 points) or ``"fast"`` (256 points); see
                :func:`gpv_pose_core.model.checkpoints.resolve_checkpoint`.
            device, precision, kwargs: as :class:`PoseEstimator`. ``num_points`` left out (or
                None) means the point count the checkpoint was trained with (its metadata's
                ``num_points_train``; 1028 for the authors' checkpoints, which carry none): the
                graph convolutions' neighbourhoods depend on the point density, so a model
                must run at its training point count.

        Raises:
            CheckpointError: a packaged model this install lacks, or a bad file.
        """
        path = resolve_checkpoint(path)
        metadata = read_metadata(path)
        if kwargs.get("num_points") is None:
            kwargs["num_points"] = checkpoint_num_points(metadata)
        estimator = cls(load_network(path, device=device), device, precision, **kwargs)
        estimator.checkpoint_metadata = metadata
        return estimator

    # -- points -> poses -------------------------------------------------------------------

    @contextlib.contextmanager
    def _network_context(self) -> Iterator[None]:
        with contextlib.ExitStack() as stack:
            if self.seed is not None and not self._takes_generator:
                devices: list[int] = []
                if self.device.type == "cuda":
                    index = self.device.index
                    devices = [torch.cuda.current_device() if index is None else index]
                stack.enter_context(torch.random.fork_rng(devices=devices))
                torch.manual_seed(self.seed)
            stack.enter_context(torch.inference_mode())
            if self.precision == "bf16" and not self._native_precision:
                stack.enter_context(torch.autocast(self.device.type, dtype=torch.bfloat16))
            yield

    def _run(self, points: Tensor, category_index: Tensor, samples: int = 1) -> PoseBatch:
        """Poses of ``points (B * samples, N, 3)``, each object's ``samples`` clouds one after
        another (``category_index`` one per cloud), averaged per object when ``samples > 1``."""
        options: dict[str, Any] = {}
        if self._native_precision:
            options["precision"] = self.precision
        if self._takes_generator and self.seed is not None:
            # the same draws as torch.manual_seed(seed), without touching global state
            options["generator"] = torch.Generator().manual_seed(self.seed)
        with self._network_context():
            output = self._forward_pose(points, category_index, **options)
        with torch.inference_mode():
            pose = PoseOutput(
                output.rot_y.float(),
                output.rot_x.float(),
                output.conf_y.float(),
                output.conf_x.float(),
                output.translation.float(),
                output.size_residual.float(),
            )
            y_only = symmetric_y_only(category_index)
            recovered = recover_pose(pose, category_index, self._mean_sizes_m, y_only)
            conf_y, conf_x = pose.conf_y, pose.conf_x
            if samples > 1:
                recovered = average_pose_samples(recovered, samples, y_only[::samples])
                conf_y = conf_y.view(-1, samples).mean(dim=1)
                conf_x = conf_x.view(-1, samples).mean(dim=1)
            arrays = [
                t.to("cpu", torch.float64).numpy()
                for t in (
                    recovered.rotation,
                    recovered.translation,
                    recovered.size,
                    conf_y,
                    conf_x,
                )
            ]
        return PoseBatch(*arrays)

    def warm_up(self, objects: int = 2) -> float:
        """Run one forward on synthetic points so the first real frame pays no start-up cost.

        Builds the native kernels (compiling them if no cached build fits), and lets torch and
        the allocator set up the fast path's buffers, with ``objects * samples`` clouds of
        ``num_points`` points (a mug and a bottle, ~0.6 m ahead, alternating). The caller's
        random state is untouched (the draws happen inside ``torch.random.fork_rng``), so
        results after it are the same as without it.

        Returns:
            Seconds it took.
        """
        start = time.perf_counter()
        with torch.random.fork_rng(devices=[]):
            generator = torch.Generator().manual_seed(0)
            count = max(1, int(objects)) * self.samples  # the batch a frame of them makes
            points = torch.randn(count, self.num_points, 3, generator=generator) * 0.04
            points[..., 2] += 0.6
            category = torch.tensor([5 if i % 2 == 0 else 0 for i in range(count)])
            self.estimate_points(points, category)
        return time.perf_counter() - start

    def estimate_points(
        self, points: np.ndarray | Tensor, category_index: np.ndarray | Tensor
    ) -> PoseBatch:
        """Poses of point sets the caller already has: the network's regression alone (no box
        refinement; :func:`gpv_pose_core.refinement.box.refine_box` applies it to one object).

        Args:
            points: ``(B, N, 3)`` metres, camera frame (N = ``num_points`` as trained).
            category_index: ``(B,)`` 0-based category index (NOCS id - 1).

        Returns:
            :class:`PoseBatch` of numpy arrays.

        Raises:
            EstimatorInputError: bad shapes or category indices.
        """
        points_t = torch.as_tensor(points)
        index_t = torch.as_tensor(category_index)
        if points_t.ndim != 3 or points_t.shape[-1] != 3:
            raise EstimatorInputError(f"points must be (B, N, 3), got {tuple(points_t.shape)}")
        if not points_t.is_floating_point():
            raise EstimatorInputError(f"points must be floating point, got {points_t.dtype}")
        if index_t.shape != points_t.shape[:1] or index_t.is_floating_point():
            raise EstimatorInputError(
                f"category_index must be ({points_t.shape[0]},) integers to match points, got "
                f"{tuple(index_t.shape)} {index_t.dtype}"
            )
        if index_t.numel() and (int(index_t.min()) < 0 or int(index_t.max()) >= len(CATEGORIES)):
            raise EstimatorInputError(
                f"category_index must lie in 0..{len(CATEGORIES) - 1} (NOCS id - 1), got "
                f"{index_t.tolist()}"
            )
        if points_t.shape[0] == 0:
            empty = np.zeros((0,))
            return PoseBatch(np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros((0, 3)), empty, empty)
        points_t = points_t.to(self.device, torch.float32)
        index_t = index_t.to(self.device, torch.long)
        return self._run(points_t, index_t)

    # -- frames ----------------------------------------------------------------------------

    def _check_frame(
        self, depth: np.ndarray, instances: np.ndarray, K: np.ndarray, depth_scale: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        depth = np.asarray(depth)
        instances = np.asarray(instances)
        if depth.ndim != 2:
            raise EstimatorInputError(f"depth must be a 2-D (H, W) image, got shape {depth.shape}")
        if instances.ndim != 2:
            raise EstimatorInputError(
                f"instances must be a 2-D (H, W) label image, got shape {instances.shape} (a "
                "colour image? labels are category_id * 1000 + instance, one channel)"
            )
        if depth.shape != instances.shape:
            raise EstimatorInputError(
                f"depth is {depth.shape} but instances is {instances.shape}: both must come from "
                "the same (registered) camera image"
            )
        if not np.issubdtype(instances.dtype, np.integer):
            raise EstimatorInputError(
                f"instances must be an integer label image, got dtype {instances.dtype}"
            )
        try:
            depth_m = depth_to_metres(depth, depth_scale)
            K_arr = validate_intrinsics(K)
        except SamplingError as err:
            raise EstimatorInputError(str(err)) from None
        return depth_m, instances, K_arr

    def _object_rng(self, label: int) -> np.random.Generator:
        if self.seed is None:
            return self._rng
        return np.random.default_rng((self.seed, label))

    @property
    def _refine_sets(self) -> int:
        """Draws per object for the box refinement alone, after the network's ``samples``, so
        that it sees ``box_refinement.cloud_points`` points at least (0 when it is off)."""
        return self._extra_sets(0)

    def _extra_sets(self, category_id: int) -> int:
        """Draws of an object for the refinements alone, after the network's ``samples``: enough
        for the box refinement's ``cloud_points`` and, for a mug, the handle refinement's, for a
        camera, the face refinement's, for a laptop, the laptop refinement's, for a bottle or a
        can, the axis refinement's."""
        steps: list[Any] = [self.box_refinement]
        if self._heading_checks(category_id):
            steps.append(self.heading_refinement)
        if self._up_checks(category_id):
            steps.append(self.up_refinement)
        if category_id in _ROTATION_STEP:
            steps.append(getattr(self, _ROTATION_STEP[category_id].attribute))
        wanted = max((step.cloud_points for step in steps if step is not None), default=0)
        return max(0, -(-wanted // self.num_points) - self.samples)

    def refinements_text(self) -> str:
        """Which steps after the network are on, for logs: ``"box refinement on, mug handle
        refinement on, camera face refinement off, laptop refinement on"``."""
        return ", ".join(f"{label} {self._refinement_state(name)}"
                         for name, label in self.REFINEMENT_LABELS.items())

    def _refinement_state(self, name: str) -> str:
        """The log word of step ``name``: ``off``, ``on``, or ``on (without its network)`` for
        the mug handle step without its network prior (``handle_network=False``)."""
        settings = getattr(self, name)
        if settings is None:
            return "off"
        if isinstance(settings, HandleRefinement) and not settings.use_network:
            return "on (without its network)"
        return "on"

    def _refined_rotation(
        self,
        category_id: int,
        points_cam_m: np.ndarray,
        rotation: np.ndarray,
        translation_m: np.ndarray,
        size_m: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, Any]:
        """(rotation, translation, the step's result) after the category's rotation step
        (``_ROTATION_STEP``: a mug's handle, which also centres it on its body, a camera's faces,
        a laptop's planes, a bottle's or can's axis of revolution), after the heading check and
        the up check before it where they check the category (a bowl has only the up check);
        unchanged, and None for the result, for other categories, when the steps are off, or
        when the network's pose is unusable (non-finite, or a size not positive)."""
        checked = category_id in _HEADING_WEIGHTS_FIELD or category_id in _UP_WEIGHTS_FIELD
        if (category_id not in _ROTATION_STEP and not checked) or not _usable(
                rotation, translation_m, size_m):
            return rotation, translation_m, None
        network = self._heading_network(category_id)
        if network is not None and self.heading_refinement is not None:
            rotation = _checked_heading(network, self.heading_refinement, points_cam_m,
                                        rotation, translation_m, size_m,
                                        self.check_precision)
        up_network = self._up_network(category_id)
        up_checked = False
        if up_network is not None and self.up_refinement is not None:
            rotation = _checked_up(up_network, self.up_refinement, points_cam_m, rotation,
                                   translation_m, size_m, self.check_precision)
            up_checked = True
        if category_id not in _ROTATION_STEP:
            return rotation, translation_m, None
        step = _ROTATION_STEP[category_id]
        settings = getattr(self, step.attribute)
        if settings is None:
            return rotation, translation_m, None
        points = points_cam_m.reshape(-1, 3)
        extra: dict[str, Any] = {}
        handle_network = self._handle_network() if category_id == _MUG_ID else None
        if handle_network is not None:
            extra["turn_probabilities"] = _turn_probabilities(
                handle_network, points[: settings.network_points], rotation, translation_m,
                size_m, self.check_precision)
        if category_id == _CAMERA_ID:
            extra["up_checked"] = up_checked
        refined = step.refine(points, rotation, translation_m, size_m, settings, **extra)
        return refined.rotation, getattr(refined, "translation_m", translation_m), refined

    def _heading_checks(self, category_id: int) -> bool:
        """Whether the heading check runs for this category: on, and a network for it (a
        camera's packaged one, or a file the settings name)."""
        settings = self.heading_refinement
        if settings is None or category_id not in _HEADING_WEIGHTS_FIELD:
            return False
        return category_id == _CAMERA_ID or bool(
            getattr(settings, _HEADING_WEIGHTS_FIELD[category_id]))

    def _heading_network(self, category_id: int) -> HeadingNet | None:
        """The heading network of a camera or mug: the file ``heading_refinement`` names for
        it, else the packaged one (cameras; None for a mug without a file); loaded once per
        file.

        Raises:
            CheckpointError: the file is missing or cannot be used.
        """
        settings = self.heading_refinement
        if settings is None or not self._heading_checks(category_id):
            return None
        category = _CATEGORY_BY_ID[category_id].name
        field = _HEADING_WEIGHTS_FIELD[category_id]
        path = _network_file(getattr(settings, field), category, packaged_heading_path,
                             "heading", "pass refine_heading=False, or a file of gpv-pose "
                             f"train-heading as HeadingRefinement({field}=FILE)")
        return self._loaded_heading_network(path, category)

    def _loaded_heading_network(self, path: str, category: str) -> HeadingNet:
        """The heading network in ``path`` (of ``category``), loaded once per file for the
        heading check and the handle step alike."""
        if path not in self._heading_networks:
            self._heading_networks[path] = load_heading_net(path, category)
        return self._heading_networks[path]

    def _handle_network(self) -> HeadingNet | None:
        """The mug heading network the handle step reads as its prior (step 5 of
        :mod:`gpv_pose_core.refinement.handle`): the file ``handle_refinement.weights`` names,
        else the packaged one; None when the step or its network is off; loaded once per file.

        Raises:
            CheckpointError: the file is missing or cannot be used.
        """
        settings = self.handle_refinement
        if settings is None or not settings.use_network:
            return None
        path = _network_file(settings.weights, "mug", packaged_heading_path, "heading",
                             "pass HandleRefinement(use_network=False), or a file of gpv-pose "
                             "train-heading --category mug as HandleRefinement(weights=FILE)")
        return self._loaded_heading_network(path, "mug")

    def _up_checks(self, category_id: int) -> bool:
        """Whether the up check runs for this category: on, and a network for it (a packaged
        one, ``UP_CATEGORIES``, or a file the settings name)."""
        settings = self.up_refinement
        if settings is None or category_id not in _UP_WEIGHTS_FIELD:
            return False
        return _CATEGORY_BY_ID[category_id].name in UP_CATEGORIES or bool(
            getattr(settings, _UP_WEIGHTS_FIELD[category_id]))

    def _up_network(self, category_id: int) -> UpNet | None:
        """The up network of a camera, bowl or mug: the file ``up_refinement`` names for it,
        else the packaged one; None when the up check is off, for other categories and for one
        with neither; loaded once per file.

        Raises:
            CheckpointError: the file is missing or cannot be used.
        """
        settings = self.up_refinement
        if settings is None or not self._up_checks(category_id):
            return None
        category = _CATEGORY_BY_ID[category_id].name
        field = _UP_WEIGHTS_FIELD[category_id]
        path = _network_file(getattr(settings, field), category, packaged_up_path, "up",
                             "pass refine_up=False, or a file of gpv-pose train-up as "
                             f"UpRefinement({field}=FILE)")
        if path not in self._up_networks:
            self._up_networks[path] = load_up_net(path, category)
        return self._up_networks[path]

    def _refined_box(
        self,
        points_cam_m: np.ndarray,
        rotation: np.ndarray,
        translation_m: np.ndarray,
        size_m: np.ndarray,
        category_id: int,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(translation, size) after the box refinement, or unchanged when it is off or the
        network's box is unusable (non-finite or not positive)."""
        if self.box_refinement is None or not _usable(rotation, translation_m, size_m):
            return translation_m, size_m
        refined = refine_box(
            points_cam_m.reshape(-1, 3),
            rotation,
            translation_m,
            size_m,
            is_rotationally_symmetric(category_id),
            self.box_refinement,
        )
        return refined.translation_m, refined.size_m

    def _refined_pose(
        self,
        points_cam_m: np.ndarray,
        category_id: int,
        rotation: np.ndarray,
        translation_m: np.ndarray,
        size_m: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One object's (rotation, translation, size) after the steps that are on, in the order
        of ``REFINEMENT_ATTRIBUTES``: its category's rotation step, then the box, then the
        rotation step's ``after_box`` where it has one (a bottle's or can's centre onto the axis
        it fitted)."""
        rotation, translation_m, step_result = self._refined_rotation(
            category_id, points_cam_m, rotation, translation_m, size_m)
        translation_m, size_m = self._refined_box(
            points_cam_m, rotation, translation_m, size_m, category_id)
        if step_result is not None:
            step = _ROTATION_STEP[category_id]
            if step.after_box is not None:
                translation_m = step.after_box(translation_m, size_m, step_result,
                                               getattr(self, step.attribute))
        return rotation, translation_m, size_m

    def estimate_frame(
        self,
        depth: np.ndarray,
        instances: np.ndarray,
        K: np.ndarray,
        depth_scale: float = 0.001,
    ) -> FrameResult:
        """Poses of all labelled objects of one frame, plus the skipped ones and timings.

        Each box is refined from the object's sampled points unless ``refine_box`` was False
        (module docstring).

        Args:
            depth: ``(H, W)`` integer depth in ``depth_scale`` metres, or float metres.
            instances: ``(H, W)`` integer labels ``category_id * 1000 + instance``, 0 background.
            K: ``(3, 3)`` camera matrix, pixels.
            depth_scale: metres per integer depth unit (0.001: millimetres).

        Returns:
            :class:`FrameResult`.

        Raises:
            EstimatorInputError: not 2-D, shapes differ, non-integer labels, bad K or depth_scale.
        """
        start = time.perf_counter()
        depth_m, labels, K_arr = self._check_frame(depth, instances, K, depth_scale)
        depth_flat = depth_m.reshape(-1)
        width = depth_m.shape[1]
        skipped: list[SkippedObject] = []
        candidates: list[tuple[int, int, np.ndarray]] = []
        for label, pixel_index in label_pixel_groups(labels).items():
            category_id = label // LABEL_CATEGORY_FACTOR
            if label < 0 or category_id not in _CATEGORY_BY_ID:
                skipped.append(
                    SkippedObject(
                        label,
                        category_id,
                        f"label {label} has category id {category_id} (label // 1000), not one "
                        f"of 1..6; labels must be category_id * 1000 + instance_number",
                    )
                )
                continue
            candidates.append((label, category_id, pixel_index))
        if self.max_objects is not None and len(candidates) > self.max_objects:
            by_size = sorted(candidates, key=lambda c: -c[2].size)
            kept = {c[0] for c in by_size[: self.max_objects]}
            for label, category_id, pixel_index in candidates:
                if label not in kept:
                    skipped.append(
                        SkippedObject(
                            label,
                            category_id,
                            f"more than max_objects={self.max_objects} objects in the frame and "
                            f"this mask ({pixel_index.size} pixels) is not among the largest",
                        )
                    )
            candidates = [c for c in candidates if c[0] in kept]

        points_list: list[np.ndarray] = []
        accepted: list[tuple[int, int, int]] = []
        for label, category_id, pixel_index in candidates:
            try:
                points, count = sample_point_sets_from_pixels(
                    depth_flat,
                    pixel_index,
                    width,
                    K_arr,
                    num_points=self.num_points,
                    sets=self.samples + self._extra_sets(category_id),
                    min_points=self.min_points,
                    rng=self._object_rng(label),
                    min_depth_m=self.min_depth_m,
                    max_depth_m=self.max_depth_m,
                    outlier_mad_factor=self.outlier_mad_factor,
                    outlier_min_band_m=self._band_m[category_id],
                )
            except SamplingError as err:
                skipped.append(SkippedObject(label, category_id, str(err)))
                continue
            points_list.append(points)  # (samples + refinement draws, N, 3)
            accepted.append((label, category_id, count))
        sampled = time.perf_counter()

        poses: list[ObjectPose] = []
        if accepted:
            # (objects * samples, N, 3): each object's draws one after another
            network_points = [p[: self.samples] for p in points_list]
            points_t = torch.from_numpy(np.concatenate(network_points)).to(self.device)
            index_t = torch.tensor([c - 1 for _, c, _ in accepted], device=self.device)
            batch = self._run(points_t, index_t.repeat_interleave(self.samples), self.samples)
            # (numpy's BLAS threads, started by a refinement's products, would spin on the
            # cores torch's threads need next: model.hardware.numpy_blas_on_calling_thread)
            with numpy_blas_on_calling_thread():
                refined = [
                    self._refined_pose(points_list[i], category_id, batch.rotation[i],
                                       batch.translation[i], batch.size[i])
                    for i, (_, category_id, _) in enumerate(accepted)
                ]
            for i, (label, category_id, count) in enumerate(accepted):
                rotation, translation, size = refined[i]
                poses.append(
                    ObjectPose(
                        category=_CATEGORY_BY_ID[category_id].name,
                        category_id=category_id,
                        instance_label=label,
                        rotation=rotation,
                        translation=translation,
                        size=size,
                        conf_y=float(batch.conf_y[i]),
                        conf_x=float(batch.conf_x[i]),
                        num_points=count,
                    )
                )
        done = time.perf_counter()
        skipped.sort(key=lambda s: s.instance_label)
        timings = {
            "sampling": (sampled - start) * 1e3,
            "network": (done - sampled) * 1e3,
            "total": (done - start) * 1e3,
        }
        return FrameResult(poses=poses, skipped=skipped, timings_ms=timings)

    def estimate(
        self,
        depth: np.ndarray,
        instances: np.ndarray,
        K: np.ndarray,
        depth_scale: float = 0.001,
    ) -> list[ObjectPose]:
        """The poses of :meth:`estimate_frame` (skipped objects are dropped silently)."""
        return self.estimate_frame(depth, instances, K, depth_scale).poses
