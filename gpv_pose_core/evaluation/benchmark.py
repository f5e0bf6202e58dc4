"""``gpv-pose bench``: end-to-end estimator speed, depth + labels -> poses, on generated scenes.

For each object count it generates a 640 x 480 synthetic scene (``gpv_pose_core.data.synth``) and
times ``PoseEstimator.estimate_frame`` (sampling, network, pose recovery) for these variants of
the same weights (with the box refinement of ``gpv_pose_core.refinement.box``, the mug handle
refinement of ``gpv_pose_core.refinement.handle``, the camera face refinement of
``gpv_pose_core.refinement.faces`` and the laptop refinement of
``gpv_pose_core.refinement.laptop``, as users run them, unless ``--no-refine-box`` /
``--no-refine-handle`` / ``--no-refine-faces`` / ``--no-refine-laptop``):

- ``full_forward``: the authors' full forward (``GPVNet.forward``, all heads) in fp32;
- ``fast_fp32``: the fast inference path ``GPVNet.forward_pose`` in fp32;
- ``fast_bf16``: the fast path with bf16 head products, where the device supports bf16
  (AMX-BF16 CPUs, CUDA with bf16).

All variants use the same estimator seed, so they see the same sampled points and pooling
draws; the accuracy figures are the largest differences of each variant's poses against
``full_forward`` (rotation angle in degrees, translation and size in millimetres; on the
network's poses, before the refinements), judged
against the project's tolerances: fp32 within ``FP32_TOLERANCE`` (float rounding), bf16 within
``BF16_TOLERANCE`` (0.5 degrees, 2 mm). A bf16 run outside it is reported as such, not hidden.

Timings on a shared machine: the 1-minute load average at start and end and the OpenMP wait
settings are part of the report. With libgomp's unbounded spin (``OMP_WAIT_POLICY=ACTIVE``)
and more runnable threads than cores, torch's parallel regions can be 5-10x slower; the
``gpv-pose`` tools default to a bounded spin (``GOMP_SPINCOUNT=30000``, see ``gpv_pose_ros``),
and ``OMP_WAIT_POLICY=PASSIVE`` or ``--threads 1`` avoid spinning altogether.

``--cost-of STEP ...`` also times, frame by frame in turn with each variant's frames, an
estimator without those steps (``heading``, ``up``, ``handle-network``: the small networks of
the heading and up checks and the mug handle step's prior; any of ``box``, ``handle``,
``faces``, ``laptop``, ``axis``): each row then says what they cost, the median of the paired
frames' differences, which a shared host's drift between separate runs cannot hide.

``gpv-pose bench --node`` runs the ROS node benchmark instead (``gpv_pose_ros.tools.bench``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from gpv_pose_core.evaluation.refinement_flags import (
    add_refinement_flags,
    refinement_options,
)
from gpv_pose_core.model import hardware
from gpv_pose_core.model.network import GPVNet, PoseOutput
from gpv_pose_core.model.ops import gcn3d_kernels
from gpv_pose_core.sampling import MAX_SAMPLES

__all__ = [
    "BenchError",
    "VariantResult",
    "SceneResult",
    "BenchReport",
    "FullForwardNet",
    "make_scene",
    "run_bench",
    "add_arguments",
    "run",
]

VARIANTS = ("full_forward", "fast_fp32", "fast_bf16")
#: Largest accepted pose differences against the full forward: (degrees, millimetres).
FP32_TOLERANCE = (1e-2, 1e-2)
BF16_TOLERANCE = (0.5, 2.0)
#: int8 against the full forward: its 7-bit activations move poses a little more than bf16.
INT8_TOLERANCE = (1.5, 3.0)


#: ``--cost-of`` names: the estimator argument each turns off (``handle-network``: the mug
#: handle step without its network prior, ``handle_network=False``).
COST_STEPS: dict[str, str] = {
    "box": "refine_box", "handle": "refine_handle", "faces": "refine_faces",
    "laptop": "refine_laptop", "axis": "refine_axis", "heading": "refine_heading",
    "up": "refine_up", "handle-network": "handle_network",
}


class BenchError(RuntimeError):
    """The benchmark cannot run (bad option, missing module, unusable checkpoint)."""


class FullForwardNet(nn.Module):
    """Wraps a ``GPVNet`` so that ``forward_pose`` runs the authors' full forward.

    The estimator calls ``forward_pose``; this gives it the straightforward computation (all
    heads, reference graph convolutions) with the same weights and the same random draws.
    """

    def __init__(self, network: GPVNet) -> None:
        super().__init__()
        self.network = network

    def forward_pose(self, points: Tensor, category_index: Tensor) -> PoseOutput:
        """Pose fields of ``GPVNet.forward``: points ``(B, N, 3)`` m, category ``(B,)``."""
        out = self.network(points, category_index)
        return PoseOutput(*out[: len(PoseOutput._fields)])


@dataclass
class VariantResult:
    """Timings of one variant at one object count (milliseconds per frame)."""

    variant: str
    precision: str
    iterations: int
    ms_median: float
    ms_p95: float
    ms_min: float
    objects_per_s: float
    frames_per_s: float
    sampling_ms_median: float
    network_ms_median: float
    max_rotation_diff_deg: float | None = None
    max_translation_diff_mm: float | None = None
    max_size_diff_mm: float | None = None
    within_tolerance: bool | None = None
    tolerance_deg_mm: tuple[float, float] | None = None
    isa: str = ""  # instruction-set level of the native kernels this row ran
    # --cost-of: the steps left out of the interleaved estimator, and what they cost
    cost_of: tuple[str, ...] = ()
    without_ms_median: float | None = None
    cost_ms_median: float | None = None


@dataclass
class SceneResult:
    """All variants on one scene."""

    objects_requested: int
    objects: int
    scene_seed: int
    variants: list[VariantResult] = field(default_factory=list)


@dataclass
class BenchReport:
    """What ``gpv-pose bench`` measured."""

    cpu: str
    device: str
    torch_version: str
    torch_threads: int
    torch_interop_threads: int
    omp_wait_policy: str
    heap_tuning: str
    weights: str
    num_points: int
    bf16_supported: bool
    native_kernels: str
    isa: str = ""
    samples: int = 1
    # (named as PoseEstimator.REFINEMENT_ATTRIBUTES: whether each step ran)
    box_refinement: bool = True
    handle_refinement: bool = True
    face_refinement: bool = True
    laptop_refinement: bool = True
    axis_refinement: bool = True
    heading_refinement: bool = True
    up_refinement: bool = True
    handle_network: bool = True
    load_average_start: float | None = None
    load_average_end: float | None = None
    scenes: list[SceneResult] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def make_scene(objects: int, seed: int = 0, max_tries: int = 40) -> tuple[Any, int]:
    """A generated 640 x 480 scene with ``objects`` labelled objects (or the closest found).

    Returns the scene and the seed that made it. Seeds ``seed, seed + 1, ...`` are tried until
    one labels exactly ``objects`` objects (occlusion can hide some).
    """
    try:
        from gpv_pose_core.data.synth import SceneConfig, generate_scene
    except ImportError as err:  # pragma: no cover - the synth package is part of the project
        raise BenchError(f"gpv_pose_core.data.synth is needed for the scene: {err}") from None
    config = SceneConfig(
        split="test",
        objects_min=objects,
        objects_max=objects,
        distractors_min=0,
        distractors_max=0,
        model_points=0,
    )
    if max_tries < 1:
        raise BenchError(f"max_tries must be >= 1, got {max_tries}")
    best = None
    for s in range(seed, seed + max_tries):
        scene = generate_scene(s, config)
        if len(scene.objects) == objects:
            return scene, s
        if best is None or abs(len(scene.objects) - objects) < abs(len(best[0].objects) - objects):
            best = (scene, s)
    if best is None:  # unreachable: max_tries >= 1
        raise BenchError("no scene generated")
    return best


def _load_weights(checkpoint: str | Path | None, device: str) -> tuple[GPVNet, str, int]:
    """The network, a description of its weights and the point count it was trained with."""
    from gpv_pose_core.estimator import checkpoint_num_points
    from gpv_pose_core.model import checkpoints

    name = checkpoints.packaged_name(checkpoint)
    try:
        path = checkpoints.resolve_checkpoint(checkpoint)
    except checkpoints.CheckpointError:
        if checkpoint is not None:
            raise BenchError(f"no packaged model {name!r} in this install; pass a file") from None
        torch.manual_seed(0)
        return (GPVNet().to(device).eval(), "random weights (no packaged model found)",
                checkpoint_num_points({}))
    try:
        net = checkpoints.load_network(path, device=device)
        trained_points = checkpoint_num_points(checkpoints.read_metadata(path))
    except (checkpoints.CheckpointError, OSError) as err:
        raise BenchError(f"cannot load checkpoint {path}: {err}") from None
    what = f"packaged model {name!r} ({path.name})" if name else f"checkpoint {path}"
    return net.eval(), what, trained_points


def _load_average() -> float | None:
    """The 1-minute load average (other work on the machine skews timings), if known."""
    try:
        return float(os.getloadavg()[0])
    except (OSError, AttributeError):
        return None


def _native_status(dev: torch.device) -> str:
    if dev.type != "cpu":
        return "not used (device is not the CPU)"
    gcn3d_kernels.native_kernels()
    info = gcn3d_kernels.native_kernels_info()
    status = gcn3d_kernels.native_kernels_status()
    if status == "ready" and info:
        return (f"ready, level {info['level']} ({info['how']}), int8 sums: "
                f"{info.get('int8_dot', 'multiply-add')}")
    return status


def _row_isa(dev: torch.device, precision: str) -> str:
    """A row's instruction set: the native level (``+vnni`` on int8 rows whose products take
    the dot-product instruction), ``torch`` without native kernels, or the device type."""
    if dev.type != "cpu":
        return dev.type
    info = gcn3d_kernels.native_kernels_info()
    level = info.get("level", "torch")
    if precision == "int8" and info.get("int8_dot", "").startswith("vnni"):
        return f"{level}+vnni"
    return level


def isa_text() -> str:
    """The instruction-set levels in use: native kernels, ATen, oneDNN's cap."""
    info = gcn3d_kernels.native_kernels_info()
    level = info.get("level", "none (torch path)")
    capability = torch.backends.cpu.get_cpu_capability()
    onednn = os.environ.get("ONEDNN_MAX_CPU_ISA", "uncapped")
    mkl = os.environ.get("MKL_ENABLE_INSTRUCTIONS", "uncapped")
    forced = os.environ.get("GPV_POSE_ISA", "")
    return (f"native kernels {level}, ATen {capability}, oneDNN max ISA {onednn}, MKL {mkl}"
            + (f" (GPV_POSE_ISA={forced})" if forced else ""))


def report_device(dev: torch.device) -> str:
    """The device in words (the GPU's name on CUDA)."""
    return torch.cuda.get_device_name(dev) if dev.type == "cuda" else str(dev)


def _rotation_angle_deg(r1: np.ndarray, r2: np.ndarray) -> float:
    cos = (np.trace(r1.T @ r2) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def _pose_differences(ref: list[Any], other: list[Any]) -> tuple[float, float, float]:
    by_label = {p.instance_label: p for p in ref}
    rot = trans = size = 0.0
    for pose in other:
        base = by_label.get(pose.instance_label)
        if base is None:
            raise BenchError(f"object {pose.instance_label} missing from the full forward")
        rot = max(rot, _rotation_angle_deg(base.rotation, pose.rotation))
        trans = max(trans, float(np.abs(base.translation - pose.translation).max()) * 1e3)
        size = max(size, float(np.abs(base.size - pose.size).max()) * 1e3)
    return rot, trans, size


def _time_variant(
    estimator: Any, scene: Any, iterations: int, warmup: int, without: Any = None
) -> tuple[list[float], list[dict[str, float]], list[Any], list[float]]:
    """Frame times (ms) of ``estimator`` and its frames' timings and last poses; with
    ``without`` (an estimator lacking some steps), its frame times too, one frame each in
    turn (which goes first alternates)."""
    for _ in range(warmup):
        estimator.estimate_frame(scene.depth_mm, scene.instances, scene.K)
        if without is not None:
            without.estimate_frame(scene.depth_mm, scene.instances, scene.K)
    wall, parts, poses, wall_without = [], [], [], []
    for i in range(iterations):
        if without is not None and i % 2:
            start = time.perf_counter()
            without.estimate_frame(scene.depth_mm, scene.instances, scene.K)
            wall_without.append((time.perf_counter() - start) * 1e3)
        start = time.perf_counter()
        result = estimator.estimate_frame(scene.depth_mm, scene.instances, scene.K)
        wall.append((time.perf_counter() - start) * 1e3)
        parts.append(result.timings_ms)
        poses = result.poses
        if without is not None and not i % 2:
            start = time.perf_counter()
            without.estimate_frame(scene.depth_mm, scene.instances, scene.K)
            wall_without.append((time.perf_counter() - start) * 1e3)
    settings = {name: getattr(estimator, name, None)
                for name in getattr(estimator, "REFINEMENT_ATTRIBUTES", ())}
    if any(value is not None for value in settings.values()):
        # The accuracy columns compare the network paths: on the network's poses, since the
        # refinements' tests are thresholds that can turn rounding into a jump.
        for name in settings:
            setattr(estimator, name, None)
        try:
            poses = estimator.estimate_frame(scene.depth_mm, scene.instances, scene.K).poses
        finally:
            for name, value in settings.items():
                setattr(estimator, name, value)
    return wall, parts, poses, wall_without


def _percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def run_bench(
    objects: list[int],
    iterations: int = 20,
    warmup: int = 3,
    reference_iterations: int = 5,
    precision: str = "all",
    device: str = "cpu",
    checkpoint: str | Path | None = None,
    include_reference: bool = True,
    scene_seed: int = 0,
    log: Any = None,
    num_points: int | None = None,
    samples: int = 1,
    refine_box: bool = True,
    refine_handle: bool = True,
    refine_faces: bool = True,
    refine_laptop: bool = True,
    refine_axis: bool = True,
    refine_heading: bool = True,
    refine_up: bool = True,
    handle_network: bool = True,
    cost_of: tuple[str, ...] = (),
) -> BenchReport:
    """Measure the variants (module docstring) at each object count.

    Args:
        objects: object counts per frame, e.g. ``[1, 5, 10]``.
        iterations: timed frames per fast variant; ``warmup`` untimed frames before them.
        reference_iterations: timed frames of the (slow) full forward.
        precision: ``"all"`` (fp32, where supported bf16, and int8), ``"fp32"``, ``"bf16"``,
            ``"int8"`` or
            ``"auto"`` (bf16 where supported, else fp32) for the fast path.
        device: torch device string.
        checkpoint: packaged model name or model file; None = the packaged ``default`` model
            if present, else random weights.
        include_reference: also time the full forward (needed for the accuracy figures).
        scene_seed: first seed tried for the generated scenes.
        log: a text stream for progress lines (None: quiet).
        num_points: points per object; None = the checkpoint's training point count (1028
            for random weights and the authors' models).
        samples: point draws per object, their poses averaged (every variant, the reference
            too, so the differences compare like with like); objects/s counts objects.
        refine_box, refine_handle, refine_faces, refine_laptop, refine_axis, refine_heading,
        refine_up: time the box / mug handle / camera face / laptop / bottle and can axis
            refinement and the camera heading and up checks too (as the estimator's default);
            the accuracy columns are on the network's poses either way.
        handle_network: False: the mug handle step without its network prior.
        cost_of: names of ``COST_STEPS`` (each on): every fast variant also times an
            estimator without them, frame by frame in turn, and reports their cost.

    Raises:
        BenchError: bad options, a missing estimator module or an unusable checkpoint.
    """
    try:
        from gpv_pose_core.estimator import PoseEstimator
    except ImportError as err:
        raise BenchError(f"gpv_pose_core.estimator is needed: {err}") from None
    if iterations < 1 or reference_iterations < 1 or warmup < 0:
        raise BenchError("iterations and reference iterations must be >= 1, warmup >= 0")
    if not objects or min(objects) < 1:
        raise BenchError(f"object counts must be >= 1, got {objects}")
    if not 1 <= samples <= MAX_SAMPLES:
        raise BenchError(f"samples must be 1..{MAX_SAMPLES}, got {samples}")
    if precision not in ("all", "fp32", "bf16", "int8", "auto"):
        raise BenchError(f"precision must be all, fp32, bf16, int8 or auto, got {precision!r}")
    steps: dict[str, Any] = dict(
        refine_box=refine_box, refine_handle=refine_handle, refine_faces=refine_faces,
        refine_laptop=refine_laptop, refine_axis=refine_axis, refine_heading=refine_heading,
        refine_up=refine_up, handle_network=handle_network)
    cost_of = tuple(dict.fromkeys(cost_of))
    for step in cost_of:
        if step not in COST_STEPS:
            raise BenchError(f"--cost-of takes {', '.join(COST_STEPS)}; got {step!r}")
        if not steps[COST_STEPS[step]] or (step == "handle-network"
                                           and not steps["refine_handle"]):
            raise BenchError(f"--cost-of {step}: that step is off (its --no-refine-* or "
                             "--no-handle-network flag), so there is nothing to compare; drop "
                             "one of the two")
    without_steps: dict[str, Any] = dict(steps)
    for step in cost_of:
        without_steps[COST_STEPS[step]] = False
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise BenchError(f"bad device {device!r}: {err}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise BenchError("--device cuda given but CUDA is not available")
    if dev.type == "cuda":
        bf16_ok = bool(torch.cuda.is_bf16_supported())
    else:
        bf16_ok = hardware.cpu_supports_amx_bf16()
    net, weights, trained_points = _load_weights(checkpoint, device)
    points_per_object = trained_points if num_points is None else int(num_points)
    if points_per_object < 128:
        raise BenchError(f"num_points must be >= 128, got {points_per_object}")
    if precision == "all":
        fast = ["fp32", "bf16", "int8"] if bf16_ok else ["fp32", "int8"]
    elif precision == "auto":
        from gpv_pose_core.estimator import resolve_precision

        fast = [resolve_precision("auto", dev)]
    elif precision == "bf16" and not bf16_ok:
        raise BenchError(f"bf16 requested but {report_device(dev)} does not support it")
    else:
        fast = [precision]
    report = BenchReport(
        cpu=hardware.cpu_description(),
        device=report_device(dev),
        torch_version=torch.__version__,
        torch_threads=torch.get_num_threads(),
        torch_interop_threads=torch.get_num_interop_threads(),
        omp_wait_policy=os.environ.get("OMP_WAIT_POLICY", "unset")
        + f", GOMP_SPINCOUNT {os.environ.get('GOMP_SPINCOUNT', 'unset')}",
        heap_tuning=(
            "applied" if dev.type == "cpu" and hardware.keep_freed_heap_memory()
            else hardware.heap_tuning_status()
        ),
        weights=weights,
        num_points=points_per_object,
        samples=samples,
        box_refinement=refine_box,
        handle_refinement=refine_handle,
        face_refinement=refine_faces,
        laptop_refinement=refine_laptop,
        axis_refinement=refine_axis,
        heading_refinement=refine_heading,
        up_refinement=refine_up,
        handle_network=handle_network,
        bf16_supported=bf16_ok,
        native_kernels=_native_status(dev),
        isa=isa_text(),
        load_average_start=_load_average(),
    )
    seed = 1234
    for count in objects:
        scene, used_seed = make_scene(count, scene_seed)
        entry = SceneResult(
            objects_requested=count, objects=len(scene.objects), scene_seed=used_seed
        )
        variants: list[tuple[str, nn.Module, str, int]] = []
        if include_reference:
            variants.append(("full_forward", FullForwardNet(net), "fp32", reference_iterations))
        variants += [(f"fast_{p}", net, p, iterations) for p in fast]
        reference_poses = None
        for name, model, prec, iters in variants:
            common: dict[str, Any] = dict(
                device=device,
                precision=prec,  # one of fp32 / bf16 / int8
                seed=seed,
                num_points=points_per_object,
                samples=samples,
            )
            estimator = PoseEstimator(model, **common, **steps)
            without = None
            if cost_of and name != "full_forward":
                without = PoseEstimator(model, **common, **without_steps)
            warm = min(warmup, 1) if name == "full_forward" else warmup
            wall, parts, poses, wall_without = _time_variant(estimator, scene, iters, warm,
                                                             without)
            median = statistics.median(wall)
            result = VariantResult(
                isa=_row_isa(estimator.device, prec),
                variant=name,
                precision=prec,
                iterations=iters,
                ms_median=median,
                ms_p95=_percentile(wall, 95),
                ms_min=min(wall),
                objects_per_s=len(poses) / (median / 1e3) if median > 0 else float("inf"),
                frames_per_s=1e3 / median if median > 0 else float("inf"),
                sampling_ms_median=statistics.median(p.get("sampling", 0.0) for p in parts),
                network_ms_median=statistics.median(p.get("network", 0.0) for p in parts),
            )
            if wall_without:
                result.cost_of = cost_of
                result.without_ms_median = statistics.median(wall_without)
                result.cost_ms_median = statistics.median(
                    a - b for a, b in zip(wall, wall_without, strict=True))
            if name == "full_forward":
                reference_poses = poses
            elif reference_poses is not None:
                rot, trans, size = _pose_differences(reference_poses, poses)
                result.max_rotation_diff_deg = rot
                result.max_translation_diff_mm = trans
                result.max_size_diff_mm = size
                tol = {"bf16": BF16_TOLERANCE, "int8": INT8_TOLERANCE}.get(prec, FP32_TOLERANCE)
                result.tolerance_deg_mm = tol
                result.within_tolerance = rot <= tol[0] and max(trans, size) <= tol[1]
            entry.variants.append(result)
            if log is not None:
                print(_format_row(entry, result), file=log, flush=True)
        report.scenes.append(entry)
    report.load_average_end = _load_average()
    return report


def _format_row(scene: SceneResult, v: VariantResult) -> str:
    acc = ""
    if v.max_rotation_diff_deg is not None:
        acc = (
            f"  vs full: rot {v.max_rotation_diff_deg:.2e} deg, "
            f"t {v.max_translation_diff_mm:.2e} mm, size {v.max_size_diff_mm:.2e} mm"
        )
        if v.tolerance_deg_mm is not None:
            verdict = "within" if v.within_tolerance else "OUTSIDE"
            acc += f" ({verdict} {v.tolerance_deg_mm[0]:g} deg / {v.tolerance_deg_mm[1]:g} mm)"
    cost = ""
    if v.cost_ms_median is not None:
        cost = (f"; {'+'.join(v.cost_of)}: {v.cost_ms_median:.1f} ms a frame "
                f"({v.without_ms_median:.1f} ms median without, frames in turn)")
    return (
        f"{scene.objects:>3} obj  {v.variant:<13} {'[' + v.isa + '/' + v.precision + ']':<18}"
        f"{v.ms_median:9.1f} ms median "
        f"{v.ms_p95:9.1f} ms p95  {v.objects_per_s:7.1f} obj/s "
        f"(sampling {v.sampling_ms_median:.1f} ms, network {v.network_ms_median:.1f} ms)"
        f"{cost}{acc}"
    )


def format_report(report: BenchReport) -> str:
    """Human-readable table of a report."""
    from gpv_pose_core.estimator import PoseEstimator

    lines = [
        f"CPU: {report.cpu}",
        f"device: {report.device}; weights: {report.weights}; "
        f"{report.num_points} points per object"
        + (f" x {report.samples} draws averaged" if report.samples > 1 else "")
        + "".join(f"; {label}: {'on' if getattr(report, name) else 'off'}"
                  for name, label in PoseEstimator.REFINEMENT_LABELS.items())
        + ("" if report.handle_network else "; mug handle network: off")
        + f"; bf16 supported: {report.bf16_supported}; "
        f"native kernels: {report.native_kernels}",
        f"instruction sets: {report.isa}",
        f"load average (1 min) at start / end: {report.load_average_start} / "
        f"{report.load_average_end}",
        f"torch threads: {report.torch_threads} (interop {report.torch_interop_threads}); "
        f"OMP_WAIT_POLICY {report.omp_wait_policy}; heap tuning (keep freed memory): "
        f"{report.heap_tuning}",
    ]
    for scene in report.scenes:
        for v in scene.variants:
            lines.append(_format_row(scene, v))
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``gpv-pose bench`` (estimator benchmark)."""
    parser.add_argument(
        "--objects",
        type=int,
        nargs="+",
        default=[1, 5, 10],
        help="objects per frame, one scene each (default: 1 5 10)",
    )
    parser.add_argument(
        "--iterations", type=int, default=20, help="timed frames per fast variant (default 20)"
    )
    parser.add_argument(
        "--warmup",
        type=int,
        default=3,
        help="untimed frames before timing (default 3; full forward: 1)",
    )
    parser.add_argument(
        "--reference-iterations",
        type=int,
        default=5,
        help="timed frames of the slow full forward (default 5)",
    )
    parser.add_argument(
        "--no-reference",
        action="store_true",
        help="skip the full-forward variant (no accuracy figures)",
    )
    parser.add_argument(
        "--precision",
        choices=("all", "fp32", "bf16", "int8", "auto"),
        default="all",
        help="fast-path precisions: all = fp32, bf16 where supported, and int8",
    )
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    parser.add_argument(
        "--checkpoint",
        default=None,
        help="packaged model name (default, fast) or a model file (default: the packaged "
        "default model if present, else random weights; the output says which)",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch.set_num_threads before timing (default: torch's choice)",
    )
    parser.add_argument("--scene-seed", type=int, default=0, help="first scene seed tried")
    parser.add_argument(
        "--num-points",
        type=int,
        default=None,
        help="points per object (default: the checkpoint's training point count; 1028 for "
        "random weights)",
    )
    parser.add_argument(
        "--samples", type=int, default=1, metavar="S",
        help="point draws per object, their poses averaged (S times the network's work; "
        "default 1)",
    )
    add_refinement_flags(parser, "time ")
    parser.add_argument(
        "--cost-of", nargs="+", default=[], choices=tuple(COST_STEPS), metavar="STEP",
        help="also time each frame without these steps, in turn with the rows' frames, and "
        "print their cost (median of the paired differences): "
        f"{', '.join(COST_STEPS)} (handle-network: the mug handle step without its network "
        "prior); e.g. --cost-of heading up handle-network for the check networks")
    parser.add_argument("--json", type=Path, default=None, help="write the figures as JSON")


def run(args: argparse.Namespace) -> int:
    """Entry point of ``gpv-pose bench``."""
    if args.threads is not None:
        if args.threads < 1:
            print("gpv-pose bench: --threads must be >= 1", file=sys.stderr)
            return 2
        torch.set_num_threads(args.threads)
    try:
        report = run_bench(
            objects=list(args.objects),
            iterations=args.iterations,
            warmup=args.warmup,
            reference_iterations=getattr(args, "reference_iterations", 5),
            precision=args.precision,
            device=args.device,
            checkpoint=args.checkpoint,
            include_reference=not getattr(args, "no_reference", False),
            scene_seed=getattr(args, "scene_seed", 0),
            log=sys.stdout,
            num_points=getattr(args, "num_points", None),
            samples=getattr(args, "samples", 1),
            cost_of=tuple(getattr(args, "cost_of", ())),
            **refinement_options(args),
        )
    except BenchError as err:
        print(f"gpv-pose bench: {err}", file=sys.stderr)
        return 1
    print("\n".join(format_report(report).split("\n")[:5]))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report.to_json(), indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0
