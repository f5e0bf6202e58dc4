"""The node's parameters: names, defaults, descriptions, validation, and a frozen dataclass.

Set them with ``--ros-args -p name:=value`` or a YAML file (``config/gpv_pose.yaml``, a
``/**: ros__parameters:`` block, passed with ``--ros-args --params-file FILE``). They are read
once at start-up and are read-only afterwards (restart the node to change them).

``category_id_map`` is a list of ``"from:to"`` strings, e.g. ``["7:1", "9:6", "3:0"]``: the
category part (``label // 1000``) of each incoming label ``from`` becomes ``to``; ``to = 0`` turns
those pixels into background. Use it when a segmenter's class ids differ from NOCS ids
(1 bottle, 2 bowl, 3 camera, 4 can, 5 laptop, 6 mug).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

from gpv_pose_core.sampling import MAX_SAMPLES
from gpv_pose_ros.node.workers import MAX_WORKERS

__all__ = [
    "NodeParams",
    "ParameterError",
    "PARAMETER_DESCRIPTIONS",
    "parse_category_id_map",
    "declare_node_parameters",
]


class ParameterError(ValueError):
    """A node parameter with an invalid value; the message names it and the allowed values."""


@dataclass(frozen=True)
class NodeParams:
    """The node's configuration (see ``PARAMETER_DESCRIPTIONS`` for each field)."""

    checkpoint: str = ""
    device: str = "cpu"
    precision: str = "auto"
    num_points: int = 0
    min_valid_points: int = 50
    max_objects: int = 0
    samples: int = 1
    refine_box: bool = True
    refine_handle: bool = True
    refine_faces: bool = True
    refine_laptop: bool = True
    refine_axis: bool = True
    refine_heading: bool = True
    refine_up: bool = True
    handle_network: bool = True
    category_id_map: tuple[str, ...] = ()
    label_8bit_mode: str = "category"
    sync_slop_s: float = 0.02
    sync_queue_size: int = 30
    qos_depth: int = 5
    qos_reliability: str = "best_effort"
    camera_info_latched: bool = False
    publish_overlay: bool = False
    publish_tf: bool = True
    tf_prefix: str = ""
    warning_throttle_s: float = 5.0
    diagnostics_period_s: float = 1.0
    seed: int = -1
    workers: int = 1
    threads_per_worker: int = 0

    @property
    def category_map(self) -> dict[int, int]:
        """``category_id_map`` parsed into ``{from_id: to_id}``."""
        return parse_category_id_map(self.category_id_map)

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> NodeParams:
        """Build and validate from ``{name: value}`` (missing names keep their defaults).

        Raises:
            ParameterError: an unknown name or an invalid value.
        """
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ParameterError(f"unknown parameters {unknown}: known are {sorted(known)}")
        data = dict(values)
        if data.get("category_id_map") is None:
            data.pop("category_id_map", None)
        else:
            data["category_id_map"] = tuple(str(v) for v in data["category_id_map"])
        defaults = cls()
        for name, value in list(data.items()):
            data[name] = _coerce(name, value, getattr(defaults, name))
        params = cls(**data)
        params.validate()
        return params

    def validate(self) -> None:
        """Raise ParameterError naming the first invalid value."""
        if self.precision not in ("auto", "fp32", "bf16", "int8"):
            raise ParameterError(
                f"precision={self.precision!r}: use 'auto', 'fp32', 'bf16' or 'int8'")
        if self.qos_reliability not in ("best_effort", "reliable"):
            raise ParameterError(
                f"qos_reliability={self.qos_reliability!r}: use 'best_effort' or 'reliable'")
        if self.label_8bit_mode not in ("category", "panoptic"):
            raise ParameterError(
                f"label_8bit_mode={self.label_8bit_mode!r}: use 'category' or 'panoptic'")
        if self.num_points != 0 and self.num_points < 128:
            raise ParameterError(
                f"num_points={self.num_points!r} must be 0 (as the checkpoint was trained) "
                "or >= 128")
        if not 1 <= self.samples <= MAX_SAMPLES:
            raise ParameterError(f"samples={self.samples!r} must be 1 .. {MAX_SAMPLES}")
        if not 1 <= self.workers <= MAX_WORKERS:
            raise ParameterError(f"workers={self.workers!r} must be 1 .. {MAX_WORKERS}")
        for name, low in (("min_valid_points", 1), ("max_objects", 0),
                          ("sync_queue_size", 1), ("qos_depth", 1), ("threads_per_worker", 0)):
            if int(getattr(self, name)) < low:
                raise ParameterError(f"{name}={getattr(self, name)!r} must be >= {low}")
        for name in ("sync_slop_s", "warning_throttle_s"):
            if not float(getattr(self, name)) >= 0.0:
                raise ParameterError(f"{name}={getattr(self, name)!r} must be >= 0 seconds")
        if not self.diagnostics_period_s > 0.0:
            raise ParameterError(
                f"diagnostics_period_s={self.diagnostics_period_s!r} must be > 0 seconds")
        parse_category_id_map(self.category_id_map)


PARAMETER_DESCRIPTIONS: dict[str, str] = {
    "checkpoint": "packaged model name (default: 1028 points, fast: 256 points) or a model file "
    "(.safetensors of ours or the authors' .pth); '' = default",
    "device": "torch device for inference, e.g. 'cpu' or 'cuda:0'",
    "precision": "inference precision: auto | fp32 | bf16 | int8 (auto: bf16 where the CPU has "
                 "AMX or on capable GPUs, else fp32; int8: the heads in int8, CPU)",
    "num_points": "points sampled per object mask; 0 = the checkpoint's training point count "
                  "(1028 for the authors' models); otherwise >= 128",
    "min_valid_points": "objects whose mask has fewer valid depth pixels are skipped (warning)",
    "max_objects": "largest number of objects per frame (largest masks first); 0 = no limit",
    "samples": "point draws per object whose poses are averaged (1 .. 16): steadier poses for "
               "samples times the network's work per object (1 = one draw, the fastest)",
    "refine_box": "refine each box's centre and size from the object's own depth points where "
                  "they fit the network's box (the rotation is kept); false = the network's "
                  "boxes as regressed",
    "refine_handle": "turn each mug about its up axis toward the handle its depth points show "
                     "(searched where the packaged mug heading network expects it; that "
                     "network's turn where no handle shows) and centre it on its body's axis "
                     "(before refine_box); false = the network's mug rotations as regressed",
    "refine_faces": "snap each camera's rotation to the flat faces its depth points show "
                    "(before refine_box); false = the network's camera rotations as regressed",
    "refine_laptop": "turn each laptop's rotation onto the planes of its base and lid that its "
                     "depth points show (before refine_box); false = the network's laptop "
                     "rotations as regressed",
    "refine_axis": "turn each bottle's and can's up axis onto the axis of revolution its depth "
                   "points show (before refine_box); false = the network's bottle and can "
                   "rotations as regressed",
    "refine_heading": "turn each camera about its up axis where the heading check's network, "
                      "reading its depth points, is confident of a large turn (before "
                      "refine_faces); false = the network's camera headings",
    "refine_up": "tilt each camera's, bowl's and mug's frame onto the up axis the up check's "
                 "network reads from its depth points (after refine_heading, before "
                 "refine_faces / refine_handle); false = the network's up axes",
    "handle_network": "the mug handle step (refine_handle) reads the mug heading network as "
                      "the prior of its search; false = the step from the depth points alone "
                      "(saves that network's time, ~1.5-2.6 ms a mug on a 2-core AMD EPYC Zen 1)",
    "category_id_map": "list of 'from:to' strings remapping label category ids to NOCS ids "
                       "(1 bottle, 2 bowl, 3 camera, 4 can, 5 laptop, 6 mug); to=0 ignores",
    "label_8bit_mode": "8-bit label images: 'category' (value = category id, one instance per "
                       "category) or 'panoptic' (value = category_id*1000+instance)",
    "sync_slop_s": "largest stamp difference between a depth and a label image of one frame (s)",
    "sync_queue_size": "messages per input stream waiting for a partner (30: 1 s of 30 Hz "
                       "depth, for a segmenter that answers up to 1 s late)",
    "qos_depth": "subscription history depth",
    "qos_reliability": "subscription reliability: best_effort (sensor data, default) | reliable",
    "camera_info_latched": "subscribe camera info reliable + transient local, to receive a "
                           "latched CameraInfo published once (its publisher must be transient "
                           "local too); false: the same QoS as the images",
    "publish_overlay": "always publish ~/overlay (else only while it has subscribers)",
    "publish_tf": "publish one TF frame per object on /tf (camera optical frame -> "
                  "<tf_prefix><category>_<instance>)",
    "tf_prefix": "prefix of the objects' TF frame names, e.g. 'robot1/' (default none)",
    "warning_throttle_s": "the same kind of warning is logged at most once per this period (s)",
    "diagnostics_period_s": "period of /diagnostics messages (s)",
    "seed": "seed of the point sampling (reproducible results); -1 = unseeded",
    "workers": "frames estimated at once, one worker thread each (1 .. 8). On 2 cores 2 "
               "workers gave ~5 % more frames/s than 1 in the node, at ~50 % more latency",
    "threads_per_worker": "torch threads of each worker (a process-wide torch setting); 0 = "
                          "torch's thread count (the usable cores) divided by the workers",
}


def _coerce(name: str, value: Any, default: Any) -> Any:
    """Convert ``value`` to the type of ``default`` (ints are accepted for float parameters)."""
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ParameterError(f"{name}={value!r} must be true or false")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParameterError(f"{name}={value!r} must be an integer")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParameterError(f"{name}={value!r} must be a number")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ParameterError(f"{name}={value!r} must be a string")
        return value
    return value


def parse_category_id_map(entries: Any) -> dict[int, int]:
    """Parse ``["from:to", ...]`` into ``{from: to}`` (ids are integers >= 0, from >= 1).

    Raises:
        ParameterError: an entry that is not ``"int:int"``, a negative id or a repeated ``from``.
    """
    out: dict[int, int] = {}
    for entry in entries or ():
        text = str(entry).strip()
        parts = text.split(":")
        try:
            if len(parts) != 2:
                raise ValueError
            src, dst = int(parts[0]), int(parts[1])
        except ValueError:
            raise ParameterError(
                f"category_id_map entry {entry!r} is not 'from:to' with integer ids, "
                "e.g. '7:1'") from None
        if src < 1 or dst < 0 or src > 65 or dst > 65:
            raise ParameterError(
                f"category_id_map entry {entry!r}: ids must be 1..65 (from) and 0..65 (to)")
        if src in out:
            raise ParameterError(f"category_id_map maps category {src} twice")
        out[src] = dst
    return out


def declare_node_parameters(node: Any) -> NodeParams:
    """Declare every parameter on ``node`` (an rclpy Node) read-only, and read them.

    Raises:
        ParameterError: an invalid value was given.
    """
    from rcl_interfaces.msg import ParameterDescriptor
    from rclpy.parameter import Parameter

    defaults = NodeParams()
    values: dict[str, Any] = {}
    for f in fields(NodeParams):
        default = getattr(defaults, f.name)
        descriptor = ParameterDescriptor(
            description=PARAMETER_DESCRIPTIONS[f.name],
            read_only=True,
            # float parameters also accept integers ("-p sync_slop_s:=1"); checked in _coerce
            dynamic_typing=isinstance(default, float),
        )
        if f.name == "category_id_map":
            # An empty list has no ROS type; declare the type and treat "unset" as empty.
            declared = node.declare_parameter(f.name, Parameter.Type.STRING_ARRAY, descriptor)
            values[f.name] = list(declared.value) if declared.value is not None else []
        else:
            values[f.name] = node.declare_parameter(f.name, default, descriptor).value
    return NodeParams.from_mapping(values)
