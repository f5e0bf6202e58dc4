"""Node statistics, per-kind warning throttling and the DiagnosticArray they become."""

from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticStatus

from gpv_pose_ros.node.diagnostics import NodeStats, WarningThrottle, snapshot_to_diagnostics


def test_throttle_is_per_kind():
    throttle = WarningThrottle(period_s=2.0)
    assert throttle.allow("bad_message", now_s=10.0)
    assert not throttle.allow("bad_message", now_s=11.0)
    assert throttle.allow("missing_camera_info", now_s=11.0)  # another kind is not hidden
    assert throttle.allow("bad_message", now_s=12.0)
    zero = WarningThrottle(period_s=0.0)
    assert zero.allow("x", now_s=1.0) and zero.allow("x", now_s=1.0)


def test_rates_percentiles_and_counts():
    stats = NodeStats(window_s=5.0)
    rng = np.random.default_rng(0)
    latencies = rng.uniform(0.02, 0.2, 40)
    for i, lat in enumerate(latencies):
        t = 100.0 + i * 0.25  # 4 Hz for 10 s
        stats.record_input(now_s=t)
        stats.record_processed(lat, num_objects=i % 3, num_skipped=1, stamp_age_s=lat + 0.01,
                               now_s=t, estimator_ms=lat * 500)
    stats.record_dropped_stale(3)
    stats.record_rejected()
    stats.record_failed()
    snap = stats.snapshot(now_s=100.0 + 39 * 0.25)
    # the last 5 s hold 21 events (t - 5 <= event time): rate = 21 / 5
    assert snap.input_rate_hz == snap.processed_rate_hz == 21 / 5.0
    np.testing.assert_allclose(snap.latency_p50_ms, np.percentile(latencies, 50) * 1e3)
    np.testing.assert_allclose(snap.latency_p95_ms, np.percentile(latencies, 95) * 1e3)
    np.testing.assert_allclose(snap.stamp_age_p95_ms, np.percentile(latencies + 0.01, 95) * 1e3)
    np.testing.assert_allclose(snap.estimator_p50_ms, np.percentile(latencies * 500, 50))
    np.testing.assert_allclose(snap.objects_per_frame, np.mean([i % 3 for i in range(40)]))
    assert (snap.frames_in, snap.frames_processed, snap.frames_dropped_stale) == (40, 40, 3)
    assert (snap.messages_rejected, snap.frames_failed, snap.objects_skipped) == (1, 1, 40)


def test_diagnostics_message_levels_and_keys():
    stats = NodeStats(window_s=5.0)
    stats.record_processed(0.05, 2, now_s=1.0)
    ok = snapshot_to_diagnostics(stats.snapshot(now_s=1.0), Time(sec=5), "/gpv_pose", "cpu/fp32")
    status = ok.status[0]
    assert status.level == DiagnosticStatus.OK and ok.header.stamp.sec == 5
    values = {kv.key: kv.value for kv in status.values}
    assert values["frames_processed"] == "1" and values["latency_p50_ms"] == "50.0"
    assert status.hardware_id == "cpu/fp32" and "/gpv_pose" in status.name
    stats.record_warning("bad_message", "depth image: unsupported encoding 'rgb16'", now_s=2.0)
    warn = snapshot_to_diagnostics(stats.snapshot(now_s=3.0), Time(), "/gpv_pose", "cpu")
    values = {kv.key: kv.value for kv in warn.status[0].values}
    assert warn.status[0].level == DiagnosticStatus.WARN
    assert "bad_message" in warn.status[0].message
    assert values["warnings/bad_message"] == "1"

    assert "rgb16" in values["last_warning/bad_message"]
    # once the warning has left the window the level returns to OK, the counts stay
    later = snapshot_to_diagnostics(stats.snapshot(now_s=20.0), Time(), "/gpv_pose", "cpu",
                                    extra_values={"messages_unmatched": "7"})
    assert later.status[0].level == DiagnosticStatus.OK
    later_values = {kv.key: kv.value for kv in later.status[0].values}
    assert later_values["warnings/bad_message"] == "1"
    assert later_values["messages_unmatched"] == "7"


def test_rates_right_after_start_count_over_the_time_seen():
    stats = NodeStats(window_s=5.0)
    for i in range(11):  # 5 Hz for 2 s
        stats.record_input(now_s=50.0 + i * 0.2)
        stats.record_processed(0.01, 1, now_s=50.0 + i * 0.2)
    snap = stats.snapshot(now_s=52.0)
    assert snap.input_rate_hz == snap.processed_rate_hz == 11 / 2.0
    fresh = NodeStats(window_s=5.0)
    fresh.record_input(now_s=50.0)
    fresh.record_input(now_s=50.2)
    assert fresh.snapshot(now_s=50.2).input_rate_hz == 2 / 1.0  # over at least 1 s
    assert stats.snapshot(now_s=60.0).input_rate_hz == 0.0  # stopped: nothing in the window
