"""``gpv-pose demo``: synthetic bag -> the real node over DDS -> poses, errors, FPS, overlays.

One command from a fresh checkout:

1. write a synthetic camera bag (``gpv-pose synth-bag``: depth, camera info, panoptic labels,
   ground truth markers) into ``OUT/input_bag``;
2. start the ``gpv_pose`` node as its own process (``python -m gpv_pose_ros.node.pose_node``, log
in
   ``OUT/node.log``) with the packaged model or ``--checkpoint``;
3. replay the bag into it over DDS at the recorded rate (``gpv-pose replay --live``) and record
   what it publishes;
4. print every answered frame's objects (category, position, size, errors against ground truth),
   the per-category errors, the NOCS metrics, the achieved output rate and the latency; save the
   node's topics to ``OUT/output_bag``, one JSON line per frame to ``OUT/poses.jsonl`` and a few
   ``~/overlay`` images to ``OUT/overlay_NN.png``.

The node is always stopped (SIGINT, then SIGTERM, then SIGKILL). The exit status is non-zero with
a clear message when there is no model, the node dies, or nothing comes back.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gpv_pose_ros.bags.replay_errors import (
    ErrorSummary,
    evaluation_text,
    percentile_text,
    rotation_error_deg,
)
from gpv_pose_ros.bags.replay_records import FrameRecord, ObjectRecord, write_json_lines

DEFAULT_OUT = Path("demo_output")


class DemoError(RuntimeError):
    """The demo cannot run or produced nothing; the message says why and what to do."""


def resolve_checkpoint(checkpoint: str | Path | None) -> Path:
    """The model file: ``checkpoint`` (a packaged model name or a file), else the packaged
    ``default`` model; DemoError (saying so) if it does not exist."""
    from gpv_pose_core.model.checkpoints import CheckpointError
    from gpv_pose_core.model.checkpoints import resolve_checkpoint as resolve

    try:
        path = resolve(checkpoint)
    except CheckpointError as err:
        raise DemoError(f"{err} with --checkpoint FILE") from None
    if not path.is_file():
        raise DemoError(f"checkpoint {checkpoint} does not exist")
    return path


def format_frame(frame: FrameRecord, truth: Sequence[ObjectRecord] | None) -> str:
    """A frame's objects: category, label, position (m), size (cm), errors against truth."""
    by_label = {(t.category, t.instance_label): t for t in truth or ()}
    lines = [f"frame {frame.stamp_ns / 1e9:.3f} ({frame.frame_id}): {len(frame.objects)} objects"]
    for o in frame.objects:
        x, y, z = (float(v) for v in o.translation)
        sx, sy, sz = (100.0 * float(v) for v in o.size)
        text = (f"  {o.category:<7} {o.instance_label:>5}  at ({x:+.3f}, {y:+.3f}, {z:.3f}) m  "
                f"size {sx:.1f} x {sy:.1f} x {sz:.1f} cm")
        t = by_label.get((o.category, o.instance_label))
        if t is not None:
            rot = rotation_error_deg(o.rotation, t.rotation, t.category, t.handle_visible)
            tra = 100.0 * float(np.linalg.norm(o.translation - t.translation))
            siz = 100.0 * float(np.mean(np.abs(o.size - t.size)))
            text += f"  | error rot {rot:5.1f} deg, trans {tra:5.1f} cm, size {siz:4.1f} cm"
        elif truth is not None:
            text += "  | no ground truth"
        lines.append(text)
    if truth is not None:
        found = {(o.category, o.instance_label) for o in frame.objects}
        for t in truth:
            if (t.category, t.instance_label) not in found:
                lines.append(f"  {t.category:<7} {t.instance_label:>5}  missed (in ground truth)")
    return "\n".join(lines)


def save_overlays(received: Sequence[Any], out_dir: Path, count: int) -> list[Path]:
    """Write up to ``count`` evenly spaced ``~/overlay`` images as PNGs; returns the paths."""
    import cv2

    from gpv_pose_ros.bags.bag_io import cdr_to_message
    from msg_adapters.image import image_to_numpy

    overlays = [r for r in received if r.topic.endswith("/overlay")]
    if not overlays or count < 1:
        return []
    picks = sorted({int(i) for i in np.linspace(0, len(overlays) - 1, min(count, len(overlays)))})
    paths = []
    for n, i in enumerate(picks):
        msg = cdr_to_message(overlays[i].raw, overlays[i].msgtype)
        image = np.ascontiguousarray(image_to_numpy(msg))
        if msg.encoding == "rgb8":
            image = image[..., ::-1]
        path = out_dir / f"overlay_{n:02d}.png"
        if not cv2.imwrite(str(path), image):
            raise DemoError(f"could not write {path}")
        paths.append(path)
    return paths


def diagnostics_text(diag: Any) -> str:
    """One line of a ``/diagnostics`` status of the node (rates, drops, its own latency)."""
    if diag is None or not diag.status:
        return "node diagnostics: none received"
    values = {kv.key: kv.value for kv in diag.status[0].values}
    keys = ["input_rate_hz", "processed_rate_hz", "frames_in", "frames_processed",
            "frames_dropped_stale", "latency_p50_ms", "latency_p95_ms", "objects_skipped"]
    shown = ", ".join(f"{k} {values[k]}" for k in keys if k in values)
    text = f"node diagnostics: {shown}"
    warnings = [f"  {k[len('last_warning/'):]}: {v}" for k, v in values.items()
                if k.startswith("last_warning/")]
    if warnings:
        text += "\nnode warnings (latest per kind):\n" + "\n".join(warnings[:5])
    return text


def run_demo(
    out_dir: Path = DEFAULT_OUT,
    frames: int = 20,
    rate_hz: float = 5.0,
    objects: int = 4,
    seed: int = 0,
    checkpoint: Path | None = None,
    rate_factor: float = 1.0,
    overlays: int = 3,
    node_params: dict[str, Any] | None = None,
    progress: bool = False,
    echo: Callable[[str], Any] = print,
) -> dict[str, Any]:
    """Run the demo (module docstring); returns a summary dict (also the figures printed).

    Raises:
        DemoError: no model, the node died, or it answered no frame.
    """
    from gpv_pose_ros.bags.bag_io import BagWriter
    from gpv_pose_ros.bags.replay import read_ground_truth
    from gpv_pose_ros.bags.replay_live import LiveReplayError, replay_live
    from gpv_pose_ros.bags.replay_records import InputTopics
    from gpv_pose_ros.bags.synth_bag import write_synth_bag
    from gpv_pose_ros.tools.node_bench import NodeProcess

    model = resolve_checkpoint(checkpoint)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    bag_path = out_dir / "input_bag"
    echo(f"[1/4] writing {frames} synthetic frames ({objects} objects, {rate_hz:g} Hz) "
         f"to {bag_path}")
    write_synth_bag(bag_path, frames=frames, rate_hz=rate_hz, objects=objects, seed=seed,
                    overwrite=True, progress=progress)
    truth = read_ground_truth(bag_path)

    node = NodeProcess({"checkpoint": str(model), **(node_params or {})},
                       log_path=out_dir / "node.log")
    echo(f"[2/4] starting the node (model {model}; log {node.log_path})")
    node.start()
    try:
        echo("[3/4] replaying the bag into the node over DDS")
        try:
            live = replay_live(bag_path, InputTopics(), node_name="/" + node.node_name,
                               rate_factor=rate_factor, record_overlay=overlays > 0,
                               discovery_timeout_s=120.0, node_alive=node.alive,
                               progress=progress)
        except LiveReplayError as err:
            raise DemoError(f"{err}\nlast node output:\n{node.log_text(3000)}") from None
        if not node.alive():
            raise DemoError(f"the node died during the demo; last output:\n{node.log_text(3000)}")
    finally:
        code = node.stop()
    answered = live.frames()
    if not answered:
        raise DemoError(
            f"the node answered none of {len(live.published_stamps_ns)} frames; its output:\n"
            f"{node.log_text(3000)}"
        )

    echo("[4/4] results")
    summary = ErrorSummary()
    for f in answered:
        echo(format_frame(f, truth.get(f.stamp_ns)))
        if f.stamp_ns in truth:
            summary.add(f.objects, truth[f.stamp_ns])
    echo("")
    echo(evaluation_text(answered, truth))
    latency = list(live.latency_ms().values())
    fps = live.output_fps()
    echo("")
    echo(f"sent {len(live.published_stamps_ns)} frames at {rate_hz * rate_factor:g} Hz, "
         f"answered {len(answered)}; achieved output {fps:.1f} frames/s")
    echo(percentile_text(latency, "end-to-end latency (last input sent -> ~/poses received)"))
    echo(diagnostics_text(live.diagnostics_while_streaming()))

    out_bag = out_dir / "output_bag"
    with BagWriter(out_bag, overwrite=True) as writer:
        live.write_bag(writer)
    json_path = out_dir / "poses.jsonl"
    write_json_lines(json_path, answered)
    pngs = save_overlays(live.received, out_dir, overlays)
    echo(f"saved: {out_bag} (the node's topics), {json_path}, "
         + (", ".join(str(p) for p in pngs) if pngs else "no overlay images"))
    echo(f"node stopped (exit code {code})")
    return {
        "frames_sent": len(live.published_stamps_ns),
        "frames_answered": len(answered),
        "output_fps": fps,
        "latency_ms": latency,
        "errors": summary.per_category(),
        "overlays": [str(p) for p in pngs],
        "output_bag": str(out_bag),
        "json": str(json_path),
        "node_exit_code": code,
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``gpv-pose demo``."""
    parser.add_argument("--frames", type=int, default=20, help="frames to replay (default 20)")
    parser.add_argument("--rate", type=float, default=5.0, help="camera rate Hz (default 5)")
    parser.add_argument("--objects", type=int, default=4, help="objects per scene (default 4)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first scene")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT,
                        help="output directory (default ./demo_output)")
    parser.add_argument("--checkpoint",
                        help="packaged model name (default, fast) or a model file (default: "
                        "the packaged default model)")
    parser.add_argument("--rate-factor", type=float, default=1.0,
                        help="replay speed relative to --rate (default 1)")
    parser.add_argument("--overlays", type=int, default=3,
                        help="overlay PNGs to save (default 3; 0 = do not render overlays)")


def run(args: argparse.Namespace) -> int:
    """Run ``gpv-pose demo``; returns the exit status."""
    from gpv_pose_ros.bags.bag_io import BagError

    try:
        run_demo(out_dir=args.out, frames=args.frames, rate_hz=args.rate, objects=args.objects,
                 seed=args.seed, checkpoint=args.checkpoint, rate_factor=args.rate_factor,
                 overlays=args.overlays, progress=sys.stderr.isatty())
    except (DemoError, BagError) as err:
        print(f"gpv-pose demo: {err}", file=sys.stderr)
        return 1
    return 0
