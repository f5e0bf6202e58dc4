"""The node's worker plan and its output-order gate (pure Python, no ROS graph)."""

from __future__ import annotations

import threading

import pytest

from gpv_pose_ros.node.params import NodeParams, ParameterError
from gpv_pose_ros.node.workers import MAX_WORKERS, OrderedGate, WorkerPlan, plan_workers


@pytest.mark.parametrize(
    "workers, threads, available, want",
    [
        (1, 0, 2, WorkerPlan(1, 2)),   # the default: one frame on all of torch's threads
        (2, 0, 2, WorkerPlan(2, 1)),   # two frames at once share them
        (2, 0, 16, WorkerPlan(2, 8)),
        (3, 0, 2, WorkerPlan(3, 1)),   # never below one thread
        (2, 4, 2, WorkerPlan(2, 4)),   # explicit threads win
        (1, 0, 0, WorkerPlan(1, 1)),
    ],
)
def test_plan_workers(workers, threads, available, want):
    assert plan_workers(workers, threads, available) == want


def test_plan_workers_refuses_bad_values():
    for workers in (0, -1, MAX_WORKERS + 1):
        with pytest.raises(ValueError, match="workers"):
            plan_workers(workers, 0, 2)
    with pytest.raises(ValueError, match="threads_per_worker"):
        plan_workers(1, -2, 2)


def test_node_params_validate_workers():
    assert NodeParams.from_mapping({"workers": 2, "threads_per_worker": 1}).workers == 2
    for bad, words in (({"workers": 0}, "workers"), ({"workers": MAX_WORKERS + 1}, "workers"),
                       ({"threads_per_worker": -1}, "threads_per_worker")):
        with pytest.raises(ParameterError, match=words):
            NodeParams.from_mapping(bad)


def test_describe():
    assert WorkerPlan(2, 1).describe() == "2 workers x 1 torch thread"
    assert WorkerPlan(1, 4).describe() == "1 worker x 4 torch threads"


def test_gate_admits_only_newer_stamps():
    gate = OrderedGate()
    with gate.lock:
        assert gate.admit(100)
        assert not gate.admit(100)  # the same frame twice
        assert not gate.admit(50)   # finished after a later frame
        assert gate.admit(101)
    assert gate.refused == 2


def test_gate_under_threads_keeps_a_strictly_increasing_record():
    gate = OrderedGate()
    published: list[int] = []

    def work(stamps: range) -> None:
        for stamp in stamps:
            with gate.lock:
                if gate.admit(stamp):
                    published.append(stamp)

    threads = [threading.Thread(target=work, args=(range(i, 4000, 3),)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(a < b for a, b in zip(published, published[1:], strict=False))
    assert len(published) + gate.refused == 4000


def test_gate_starts_over_when_time_jumps_back():
    gate = OrderedGate()
    with gate.lock:
        assert gate.admit(10_000, 0)
        gate.start_over()
        assert not gate.admit(10_500, 0)  # taken before the jump: dropped
        assert gate.admit(1_000, 1)      # the replay, older stamps, new generation
        assert not gate.admit(900, 1)
        assert gate.admit(1_033, 1)
    assert gate.generation == 1 and gate.refused == 2
