"""``gpv-pose-node --lifecycle``: the managed node driven through its lifecycle services from
this (another) process: configure loads and warms up, activate serves, deactivate stops,
cleanup frees the model, shutdown works from every primary state."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import ros_helpers as rh  # noqa: E402

pytestmark = pytest.mark.ros

K = np.array([[591.0, 0.0, 322.5], [0.0, 590.0, 244.0], [0.0, 0.0, 1.0]])
OBJECTS = [rh.FlatObject(1001, (100, 100, 160, 220), 0.8),
           rh.FlatObject(6002, (300, 250, 380, 320), 1.0)]
TIMEOUT_S = 30.0


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return rh.make_known_checkpoint(tmp_path_factory.mktemp("ckpt") / "known.safetensors")


class Lifecycle:
    """The node's lifecycle services, called from the test client's rclpy node."""

    def __init__(self, client: rh.RosTestClient, node_name: str = "gpv_pose") -> None:
        from lifecycle_msgs.srv import ChangeState, GetState

        self.client = client
        self._change = client.node.create_client(ChangeState, f"/{node_name}/change_state")
        self._get = client.node.create_client(GetState, f"/{node_name}/get_state")
        self._types = (ChangeState, GetState)

    def wait(self, timeout_s: float = 90.0, process: rh.NodeProcess | None = None) -> None:
        deadline = time.monotonic() + timeout_s
        while not (self._change.service_is_ready() and self._get.service_is_ready()):
            if process is not None and not process.alive:
                raise RuntimeError(process.log_text())
            if time.monotonic() > deadline:
                raise RuntimeError("lifecycle services never appeared")
            time.sleep(0.1)

    def _call(self, service, request, timeout_s: float = 60.0):
        future = service.call_async(request)
        deadline = time.monotonic() + timeout_s
        while not future.done():
            if time.monotonic() > deadline:
                raise TimeoutError(f"{service.srv_name} did not answer")
            time.sleep(0.02)
        return future.result()

    def state(self) -> str:
        return self._call(self._get, self._types[1].Request()).current_state.label

    def change(self, transition: str) -> bool:
        from lifecycle_msgs.msg import Transition

        request = self._types[0].Request()
        request.transition = Transition(label=transition)
        return bool(self._call(self._change, request).success)


def _start(checkpoint, tmp_path):
    proc = rh.NodeProcess(
        params={"checkpoint": str(checkpoint), "num_points": 128, "min_valid_points": 20,
                "precision": "fp32", "seed": 0, **rh.RELIABLE_PARAMS},
        log_path=tmp_path / "node.log", node_args=["--lifecycle"]).start()
    client = rh.RosTestClient()
    lifecycle = Lifecycle(client)
    lifecycle.wait(90.0, proc)
    # one answered round trip before any transition: both directions of the services matched
    assert lifecycle.state() == "unconfigured", proc.log_text()[-2000:]
    return proc, client, lifecycle


def _serving(client) -> bool:
    return client.pub_depth.get_subscription_count() >= 1


def _request(client, depth, labels, tries: int = 3):
    """One frame's outputs; as in test_node's priming, the first frame after the node's
    subscriptions appear may miss its camera info (topics are matched independently)."""
    for _ in range(tries):
        out = client.request(depth, labels, K, timeout_s=10.0)
        if out is not None:
            return out
    return None


def test_transitions_load_serve_stop_and_free(checkpoint, tmp_path):
    proc, client, lc = _start(checkpoint, tmp_path)
    try:
        assert lc.state() == "unconfigured"
        time.sleep(1.0)
        assert not _serving(client) and "warmed up" not in proc.log_text()

        assert lc.change("configure") and lc.state() == "inactive"
        assert "model loaded and warmed up" in proc.log_text()
        time.sleep(1.0)
        assert not _serving(client)  # inactive: no subscriptions, nothing served

        assert lc.change("activate") and lc.state() == "active"
        client.wait_for_node(TIMEOUT_S, proc)
        depth, labels, _ = rh.make_flat_scene(OBJECTS, K)
        out = _request(client, depth, labels)
        assert out is not None and len(out.poses.poses) == 2, proc.log_text()[-3000:]

        assert lc.change("deactivate") and lc.state() == "inactive"
        deadline = time.monotonic() + 10
        while _serving(client) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _serving(client)
        assert client.node.count_publishers("/gpv_pose/poses") == 0
        stamp = client.publish_frame(depth, labels, K)
        assert client.wait_for_outputs(stamp, timeout_s=2.0) is None

        assert lc.change("activate") and lc.state() == "active"  # and back
        client.wait_for_node(TIMEOUT_S, proc)
        assert _request(client, depth, labels) is not None, proc.log_text()[-3000:]

        assert lc.change("deactivate") and lc.change("cleanup") and lc.state() == "unconfigured"
        assert "model freed" in proc.log_text()
        assert lc.change("configure") and lc.state() == "inactive"  # loads again
        assert lc.change("shutdown")
        assert proc.wait_exit(20.0) == 0, proc.log_text()[-2000:]  # finalized: it exits
        assert "finalized: exiting" in proc.log_text() and "Traceback" not in proc.log_text()
    finally:
        client.close()
        proc.stop()


@pytest.mark.parametrize("reach", [[], ["configure"], ["configure", "activate"]],
                         ids=["unconfigured", "inactive", "active"])
def test_shutdown_from_every_state(checkpoint, tmp_path, reach):
    proc, client, lc = _start(checkpoint, tmp_path)
    try:
        for transition in reach:
            assert lc.change(transition), proc.log_text()[-2000:]
        assert lc.change("shutdown")
        assert proc.wait_exit(20.0) == 0, proc.log_text()[-2000:]
        assert "finalized: exiting" in proc.log_text() and "Traceback" not in proc.log_text()
        time.sleep(0.5)
        assert not _serving(client)
    finally:
        client.close()
        proc.stop()


def test_configure_fails_cleanly_on_a_bad_checkpoint(tmp_path):
    bad = tmp_path / "broken.safetensors"
    bad.write_bytes(b"not a model")
    proc = rh.NodeProcess(params={"checkpoint": str(bad)}, log_path=tmp_path / "node.log",
                          node_args=["--lifecycle"]).start()
    client = rh.RosTestClient()
    try:
        lc = Lifecycle(client)
        lc.wait(90.0, proc)
        assert not lc.change("configure")
        assert lc.state() == "unconfigured"
        assert "configure failed: CheckpointError" in proc.log_text()
        assert proc.alive
    finally:
        client.close()
        proc.stop()


def test_activate_again_after_deactivate_keeps_rclpy_bookkeeping():
    """In-process: the serving state never shadows rclpy's own entity lists (a name clash once
    left a re-activated node deaf): each activate adds exactly its three input subscriptions
    to what the executor waits on, each deactivate removes them."""
    import rclpy
    from rclpy.context import Context

    from gpv_pose_core import PoseEstimator
    from gpv_pose_core.model.network import GPVNet
    from gpv_pose_ros.node.pose_node import GpvPoseLifecycleNode

    context = Context()
    rclpy.init(context=context, args=[])
    try:
        estimator = PoseEstimator(GPVNet().eval(), precision="fp32", num_points=128)
        node = GpvPoseLifecycleNode(estimator=estimator, context=context,
                                    node_name="gpv_pose_bookkeeping")
        base_subs = len(list(node.subscriptions))
        base_pubs = len(list(node.publishers))
        node.trigger_configure()
        for _ in range(2):
            node.trigger_activate()
            created = [node._sub_depth, node._sub_info, node._sub_labels]
            assert len(list(node.subscriptions)) == base_subs + 3
            assert len(list(node.publishers)) > base_pubs
            assert node.count_subscribers("/depth/camera_info") == 1
            node.trigger_deactivate()
            assert len(list(node.subscriptions)) == base_subs
            assert len(list(node.publishers)) == base_pubs
            # every input subscription really destroyed (its handle is gone), none left in DDS
            for subscription in created:
                with pytest.raises(Exception, match="(?i)invalid|destroy"):
                    subscription.topic_name  # noqa: B018
            assert node.count_subscribers("/depth/camera_info") == 0
        node.trigger_shutdown()
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
