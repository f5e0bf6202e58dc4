"""The approximate-time synchroniser and the one-slot mailbox, fed directly (no ROS graph)."""

from __future__ import annotations

import threading
import time

import pytest

from gpv_pose_ros.node.sync import FrameSynchronizer, LatestMailbox

MS = 1_000_000


def _sync_with_info(slop_s=0.01, queue_size=5, frame="cam"):
    sync = FrameSynchronizer(slop_s=slop_s, queue_size=queue_size)
    sync.add_camera_info(0, frame, "info0")
    return sync


def test_exact_stamps_pair_in_either_arrival_order():
    sync = _sync_with_info()
    assert sync.add_depth(100 * MS, "cam", "d1").frame is None
    frame = sync.add_labels(100 * MS, "cam", "l1").frame
    assert (frame.depth.msg, frame.labels.msg, frame.camera_info.msg) == ("d1", "l1", "info0")
    assert sync.add_labels(200 * MS, "cam", "l2").frame is None
    frame = sync.add_depth(200 * MS, "cam", "d2").frame
    assert (frame.depth.msg, frame.labels.msg) == ("d2", "l2")
    assert sync.emitted == 2 and sync.unmatched == 0


def test_slop_is_respected_and_closest_partner_wins():
    sync = _sync_with_info(slop_s=0.010)
    sync.add_depth(100 * MS, "cam", "d100")
    sync.add_depth(108 * MS, "cam", "d108")
    # labels at 111 ms: 100 is 11 ms away (outside slop), 108 is 3 ms away
    frame = sync.add_labels(111 * MS, "cam", "l111").frame
    assert frame.depth.msg == "d108"
    assert sync.unmatched == 1  # d100 was older than the pair and is dropped
    # outside the slop: nothing
    assert sync.add_depth(200 * MS, "cam", "d200").frame is None
    assert sync.add_labels(211 * MS, "cam", "l211").frame is None
    # exactly at the slop boundary pairs
    assert sync.add_depth(221 * MS, "cam", "d221").frame.labels.msg == "l211"


def test_slow_segmenter_with_late_labels_at_a_lower_rate():
    # depth at 30 Hz; labels for every third depth frame, same stamps, arriving 300 ms late
    sync = _sync_with_info(queue_size=30)
    period = 33 * MS
    events = [(k * period, "depth", k) for k in range(60)]
    events += [(k * period + 300 * MS, "labels", k) for k in range(0, 60, 3)]
    frames = []
    for _, stream, k in sorted(events):
        add = sync.add_depth if stream == "depth" else sync.add_labels
        result = add(k * period, "cam", f"{stream}{k}")
        assert result.problems == []
        if result.frame is not None:
            frames.append((result.frame.depth.msg, result.frame.labels.msg))
    assert frames == [(f"depth{k}", f"labels{k}") for k in range(0, 60, 3)]


def test_queue_is_bounded():
    sync = _sync_with_info(queue_size=3)
    for k in range(10):
        sync.add_depth(k * 100 * MS, "cam", f"d{k}")
    assert sync.unmatched == 7
    assert sync.add_labels(900 * MS, "cam", "l9").frame.depth.msg == "d9"


def test_duplicate_and_out_of_order_stamps_are_rejected():
    sync = _sync_with_info()
    sync.add_depth(100 * MS, "cam", "d1")
    dup = sync.add_depth(100 * MS, "cam", "d1-again")
    assert dup.frame is None and [p.kind for p in dup.problems] == ["duplicate_stamp"]
    assert "depth" in dup.problems[0].message and "0.100000000" in dup.problems[0].message
    old = sync.add_depth(50 * MS, "cam", "d-old")
    assert [p.kind for p in old.problems] == ["out_of_order"]
    # the good stream continues
    assert sync.add_labels(100 * MS, "cam", "l1").frame.depth.msg == "d1"
    late = sync.add_labels(90 * MS, "cam", "l-late")
    assert [p.kind for p in late.problems] == ["out_of_order"]


def test_a_jump_back_in_time_starts_pairing_over():
    """A bag played again: stamps more than jump_back_s older than the last are not out of
    order; the synchroniser starts over from them (camera info kept), once per jump."""
    sync = _sync_with_info()
    sync.add_depth(10_000 * MS, "cam", "d-end")
    assert sync.add_labels(10_000 * MS, "cam", "l-end").frame is not None
    sync.add_depth(10_100 * MS, "cam", "d-waiting")  # never gets its labels
    small = sync.add_depth(9_000 * MS, "cam", "d-1s-older")  # within 2 s: out of order
    assert [p.kind for p in small.problems] == ["out_of_order"]
    jump = sync.add_depth(1_000 * MS, "cam", "d-again")
    assert jump.frame is None and [p.kind for p in jump.problems] == ["time_jump_back"]
    assert "depth" in jump.problems[0].message and "9.1 s" in jump.problems[0].message
    assert sync.restarts == 1 and sync.unmatched == 1  # the waiting depth image
    res = sync.add_labels(1_000 * MS, "cam", "l-again")  # the labels stream follows, no report
    assert res.problems == [] and res.frame.depth.msg == "d-again"
    assert res.frame.labels.msg == "l-again" and res.frame.camera_info.msg == "info0"
    assert sync.add_depth(1_033 * MS, "cam", "d-next").problems == []
    assert sync.restarts == 1
    with pytest.raises(ValueError, match="jump_back_s"):
        FrameSynchronizer(jump_back_s=0)


def test_camera_info_latest_per_frame_and_missing():
    sync = FrameSynchronizer(slop_s=0.01)
    sync.add_depth(100 * MS, "cam", "d1")
    res = sync.add_labels(100 * MS, "cam", "l1")
    assert res.frame is None and res.problems[0].kind == "missing_camera_info"
    assert "no camera info has been received" in res.problems[0].message
    sync.add_camera_info(0, "other_cam", "info-other")
    sync.add_depth(200 * MS, "cam", "d2")
    res = sync.add_labels(200 * MS, "cam", "l2")
    assert res.frame is None and "other_cam" in res.problems[0].message
    # latched info arriving once, older than the images, is used for all later frames
    sync.add_camera_info(5 * MS, "cam", "info-a")
    sync.add_depth(300 * MS, "cam", "d3")
    assert sync.add_labels(300 * MS, "cam", "l3").frame.camera_info.msg == "info-a"
    sync.add_camera_info(350 * MS, "cam", "info-b")
    sync.add_depth(400 * MS, "cam", "d4")
    assert sync.add_labels(400 * MS, "cam", "l4").frame.camera_info.msg == "info-b"


def test_camera_info_memory_is_bounded():
    sync = FrameSynchronizer(slop_s=0.01)
    for k in range(100):
        sync.add_camera_info(k, f"frame{k}", f"info{k}")
    sync.add_camera_info(200, "frame99", "info99b")
    assert len(sync._camera_info) == FrameSynchronizer.MAX_CAMERA_FRAMES
    sync.add_depth(300 * MS, "frame99", "d")
    assert sync.add_labels(300 * MS, "frame99", "l").frame.camera_info.msg == "info99b"
    sync.add_depth(400 * MS, "frame0", "d")
    assert sync.add_labels(400 * MS, "frame0", "l").problems[0].kind == "missing_camera_info"


def test_invalid_arguments():
    with pytest.raises(ValueError, match="slop_s"):
        FrameSynchronizer(slop_s=-1)
    with pytest.raises(ValueError, match="queue_size"):
        FrameSynchronizer(queue_size=0)


def test_mailbox_keeps_newest_and_counts_drops():
    box: LatestMailbox[int] = LatestMailbox()
    assert box.get(timeout_s=0.01) is None
    assert box.put(1) is False
    assert box.put(2) is True
    assert box.put(3) is True
    assert box.dropped == 2
    assert box.get(0.01) == 3
    assert box.get(0.01) is None


def test_mailbox_wakes_a_waiting_consumer_and_closes():
    box: LatestMailbox[str] = LatestMailbox()
    got: list[str | None] = []

    def consumer():
        got.append(box.get(timeout_s=5.0))
        got.append(box.get(timeout_s=5.0))

    thread = threading.Thread(target=consumer)
    thread.start()
    time.sleep(0.05)
    box.put("frame")
    time.sleep(0.05)
    t0 = time.monotonic()
    box.close()
    thread.join(timeout=2.0)
    assert not thread.is_alive() and time.monotonic() - t0 < 1.0
    assert got == ["frame", None] and box.closed
