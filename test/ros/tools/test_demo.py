"""``gpv-pose demo``: its pieces, and a quick full run (synthetic bag -> node -> results)."""

from __future__ import annotations

import argparse
import json
import math

import cv2
import numpy as np
import pytest
import torch

from gpv_pose_core.model.checkpoints import save_checkpoint
from gpv_pose_core.model.network import GPVNet
from gpv_pose_ros.bags.bag_io import BagReader, message_to_cdr
from gpv_pose_ros.bags.replay_live import ReceivedMessage
from gpv_pose_ros.bags.replay_records import FrameRecord, ObjectRecord
from gpv_pose_ros.tools import demo
from gpv_pose_ros.tools.node_bench import use_large_message_dds_profile

# Fast DDS reads its profile once per process, at the first participant: set it at collection,
# before any test of any module creates one, so 640x480 images reach best-effort readers.
use_large_message_dds_profile()


def _rec(category, label, t, size=(0.1, 0.2, 0.1), rot=None, handle=None):
    return ObjectRecord(category, label, np.eye(3) if rot is None else rot, np.array(t, float),
                        np.array(size, float), handle)


def test_format_frame_shows_pose_errors_and_misses():
    a = math.radians(30)
    tilt = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    frame = FrameRecord(1_700_000_000_500_000_000, "cam", [
        _rec("camera", 3001, (0.1, -0.2, 0.8), rot=tilt),
        _rec("bowl", 2001, (0.0, 0.0, 1.0)),
    ])
    truth = [_rec("camera", 3001, (0.1, -0.2, 0.85), size=(0.1, 0.2, 0.13)),
             _rec("mug", 6001, (0, 0, 1))]
    text = demo.format_frame(frame, truth)
    lines = text.splitlines()
    assert lines[0].startswith("frame 1700000000.500 (cam): 2 objects")
    assert "camera" in lines[1] and "(+0.100, -0.200, 0.800) m" in lines[1]
    assert "size 10.0 x 20.0 x 10.0 cm" in lines[1]
    assert "rot  30.0 deg" in lines[1] and "trans   5.0 cm" in lines[1]
    assert "size  1.0 cm" in lines[1]
    assert "no ground truth" in lines[2]
    assert "mug" in lines[3] and "missed" in lines[3]
    assert "error" not in demo.format_frame(frame, None)


def test_save_overlays_writes_evenly_spaced_pngs(tmp_path):
    from msg_adapters.image import numpy_to_image

    received = []
    for i in range(7):
        image = np.full((4, 5, 3), i * 10, np.uint8)
        image[..., 2] = 200  # red channel in BGR
        raw = message_to_cdr(numpy_to_image(image, "bgr8"))
        received.append(ReceivedMessage("/gpv_pose/overlay", "sensor_msgs/msg/Image", i, i, raw))
    received.append(ReceivedMessage("/gpv_pose/poses", "geometry_msgs/msg/PoseArray", 0, 0, b""))
    paths = demo.save_overlays(received, tmp_path, 3)
    assert [p.name for p in paths] == ["overlay_00.png", "overlay_01.png", "overlay_02.png"]
    firsts = [int(cv2.imread(str(p))[0, 0, 0]) for p in paths]
    assert firsts == [0, 30, 60]  # images 0, 3 and 6 of the 7
    assert all(int(cv2.imread(str(p))[0, 0, 2]) == 200 for p in paths)
    assert demo.save_overlays(received[-1:], tmp_path, 3) == []


def test_missing_model_is_explained(tmp_path, monkeypatch, capsys):
    from gpv_pose_core.model import checkpoints

    monkeypatch.setattr(checkpoints, "WEIGHTS_DIR", tmp_path / "no_weights")
    with pytest.raises(demo.DemoError, match="--checkpoint"):
        demo.resolve_checkpoint(None)
    with pytest.raises(demo.DemoError, match="does not exist"):
        demo.resolve_checkpoint(tmp_path / "nope.safetensors")
    parser = argparse.ArgumentParser()
    demo.add_arguments(parser)
    assert demo.run(parser.parse_args(["--out", str(tmp_path / "o")])) == 1
    assert "'default' is not in this install" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()  # nothing started or written


def test_diagnostics_text():
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    status = DiagnosticStatus(values=[KeyValue(key="processed_rate_hz", value="4.50"),
                                      KeyValue(key="frames_dropped_stale", value="3")])
    text = demo.diagnostics_text(DiagnosticArray(status=[status]))
    assert text == "node diagnostics: processed_rate_hz 4.50, frames_dropped_stale 3"
    assert "none received" in demo.diagnostics_text(None)
    status.values.append(KeyValue(key="last_warning/empty_mask", value="label 6001: 3 points"))
    text = demo.diagnostics_text(DiagnosticArray(status=[status]))
    assert text.endswith("node warnings (latest per kind):\n  empty_mask: label 6001: 3 points")


def test_diagnostics_while_streaming_picks_the_last_one_before_the_last_answer():
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import PoseArray

    from gpv_pose_ros.bags.replay_live import DIAGNOSTICS_TOPIC, DIAGNOSTICS_TYPE, LiveResult

    def diag(name, mono_s, processed=1):
        status = DiagnosticStatus(
            name=name, values=[KeyValue(key="frames_processed", value=str(processed))])
        raw = message_to_cdr(DiagnosticArray(status=[status]))
        return ReceivedMessage(DIAGNOSTICS_TOPIC, DIAGNOSTICS_TYPE, 0, mono_s, raw)

    poses = [ReceivedMessage("/gpv_pose/poses", "geometry_msgs/msg/PoseArray", 0, s,
                             message_to_cdr(PoseArray())) for s in (1.0, 2.0, 3.0)]
    received = [diag("before", 0.5, 0), poses[0], diag("during", 1.5), poses[1],
                diag("late", 2.9), poses[2], diag("after", 4.0)]
    result = LiveResult([], {}, received, 3.0, {})
    assert result.diagnostics_while_streaming().status[0].name == "late"
    assert result.last_diagnostics().status[0].name == "after"
    only_after = LiveResult([], {}, [poses[0], diag("after", 4.0)], 1.0, {})
    assert only_after.diagnostics_while_streaming().status[0].name == "after"
    assert LiveResult([], {}, poses, 1.0, {}).diagnostics_while_streaming() is None
    # A slow node: every status sent while it answered predates its first finished frame
    # (0 processed); the first one after the last answer counts them.
    slow = [diag("inputs only", 0.8, 0), poses[0], diag("after", 1.5, 1)]
    assert LiveResult([], {}, slow, 1.0, {}).diagnostics_while_streaming().status[0].name \
        == "after"
    # Nothing after the answers: the last one while answering, even with 0 processed.
    early = [diag("inputs only", 0.8, 0), poses[0]]
    assert LiveResult([], {}, early, 1.0, {}).diagnostics_while_streaming().status[0].name \
        == "inputs only"


def test_quick_demo_run(tmp_path):
    """The whole demo on 3 frames with a network of known outputs (rotation = identity)."""
    torch.manual_seed(0)
    net = GPVNet().eval()
    with torch.no_grad():
        for head, axis in ((net.posenet.rot_green, [0.0, 1.0, 0.0]),
                           (net.posenet.rot_red, [1.0, 0.0, 0.0])):
            head.conv4.weight.zero_()
            head.conv4.bias.copy_(torch.tensor([3.0, *axis]))
    checkpoint = tmp_path / "known.safetensors"
    save_checkpoint(checkpoint, net)
    lines: list[str] = []
    out = tmp_path / "demo"
    # the steps after the network that turn rotations are off, so the node's output must be the
    # network's identity (the handle step turns a mug whose handle the points show)
    summary = demo.run_demo(out_dir=out, frames=3, rate_hz=2.0, objects=2, checkpoint=checkpoint,
                            overlays=2, echo=lines.append,
                            node_params={"precision": "fp32", "refine_handle": False,
                                         "refine_faces": False, "refine_laptop": False,
                                         "refine_axis": False, "refine_heading": False,
                                         "refine_up": False})
    text = "\n".join(lines)
    assert summary["frames_sent"] == 3
    assert 1 <= summary["frames_answered"] <= 3
    assert summary["node_exit_code"] == 0
    assert "errors against ground truth" in text and "achieved output" in text
    assert sum(s.startswith("frame 170000000") for s in lines) == summary["frames_answered"]
    assert len(summary["overlays"]) == 2
    for path in summary["overlays"]:
        assert cv2.imread(path).shape == (480, 640, 3)
    records = [json.loads(s) for s in (out / "poses.jsonl").read_text().splitlines()]
    assert len(records) == summary["frames_answered"]
    for record in records:
        for obj in record["objects"]:
            np.testing.assert_allclose(obj["rotation"], np.eye(3), atol=1e-5)
    with BagReader(out / "output_bag") as reader:
        counts = reader.message_counts()
    assert counts["/gpv_pose/poses"] == summary["frames_answered"]
    assert counts["/gpv_pose/overlay"] >= 1 and counts["/diagnostics"] >= 1
    assert "node stopped (exit code 0)" in text
    (diag_line,) = [s for s in lines if s.startswith("node diagnostics:")]
    assert "input_rate_hz 0.00" not in diag_line and "processed_rate_hz 0.00" not in diag_line


def test_demo_fails_clearly_when_the_node_dies(tmp_path):
    bad = tmp_path / "corrupt.safetensors"
    bad.write_bytes(b"this is not a model")
    with pytest.raises(demo.DemoError, match="the node died before it was ready") as info:
        demo.run_demo(out_dir=tmp_path / "o", frames=1, objects=1, checkpoint=bad,
                      echo=lambda _: None)
    assert "corrupt.safetensors" in str(info.value)  # the node's own error is shown
