"""The lost-image check: camera info streaming while depth / instance images are missing."""

from __future__ import annotations

import pytest

from gpv_pose_ros.node.input_monitor import LOST_IMAGE_FIX, InputMonitor


def _feed(monitor, start, stop, hz, streams):
    t = start
    while t < stop:
        for stream in streams:
            monitor.record(stream, t)
        t += 1.0 / hz


def test_healthy_inputs_give_no_problem_and_their_rates():
    m = InputMonitor(window_s=5.0)
    _feed(m, 0.0, 10.0, 30.0, ("depth", "instances", "camera_info"))
    assert m.problems(10.0) == []
    rates = m.rates_hz(10.0)
    assert rates == pytest.approx({"depth": 30.0, "instances": 30.0, "camera_info": 30.0},
                                  abs=0.5)


def test_depth_at_a_fraction_of_the_camera_info_rate_is_lost_images():
    m = InputMonitor(window_s=5.0)
    _feed(m, 0.0, 10.0, 30.0, ("camera_info", "instances"))
    _feed(m, 0.0, 10.0, 15.0, ("depth",))  # half the frames lost (fragments)
    (problem,) = m.problems(10.0)
    assert problem.kind == "lost_depth_images"
    assert "info arrives at 30." in problem.message and "depth images at 15." in problem.message
    assert LOST_IMAGE_FIX in problem.message


def test_no_instance_images_while_camera_info_streams():
    m = InputMonitor(window_s=5.0)
    _feed(m, 0.0, 10.0, 10.0, ("camera_info", "depth"))
    (problem,) = m.problems(10.0)
    assert problem.kind == "lost_instance_images" and "segmenter" in problem.message


def test_nothing_is_judged_before_a_whole_window_or_for_a_sparse_camera_info():
    m = InputMonitor(window_s=5.0)
    _feed(m, 0.0, 3.0, 30.0, ("camera_info",))
    assert m.problems(3.0) == []  # camera info seen for less than a window
    sparse = InputMonitor(window_s=5.0)
    _feed(sparse, 0.0, 20.0, 0.5, ("camera_info",))  # latched / sparse: 2-3 per window
    assert sparse.problems(20.0) == []


def test_slow_instances_are_not_lost_images_and_old_messages_leave_the_window():
    m = InputMonitor(window_s=5.0)
    _feed(m, 0.0, 10.0, 30.0, ("camera_info", "depth"))
    _feed(m, 0.0, 10.0, 3.0, ("instances",))  # a slow segmenter is not an error
    assert m.problems(10.0) == []
    assert m.rates_hz(30.0) == {"depth": 0.0, "instances": 0.0, "camera_info": 0.0}


def test_rates_at_start_up_count_over_the_time_seen():
    m = InputMonitor(window_s=5.0)
    _feed(m, 0.0, 2.0, 10.0, ("depth",))
    assert m.rates_hz(2.0)["depth"] == pytest.approx(10.0, abs=0.6)
