"""Object poses -> vision_msgs/Detection3DArray and TF frames (TransformStamped)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from std_msgs.msg import Header

from msg_adapters import AdapterError, object_frame_id, object_poses_to_transforms, pose_to_matrix


@dataclass
class _Obj:
    category: str
    category_id: int
    instance_label: int
    rotation: np.ndarray
    translation: np.ndarray
    size: np.ndarray
    conf_y: float = 0.9
    conf_x: float = 0.4


def _rotation_about_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _objects() -> list[_Obj]:
    return [
        _Obj("bottle", 1, 1003, _rotation_about_z(0.3), np.array([0.1, -0.05, 0.7]),
             np.array([0.08, 0.2, 0.08])),
        _Obj("mug", 6, 6001, _rotation_about_z(-1.2), np.array([-0.2, 0.1, 0.9]),
             np.array([0.12, 0.09, 0.1]), conf_y=0.64, conf_x=0.25),
    ]


def _header() -> Header:
    header = Header(frame_id="cam_optical")
    header.stamp.sec, header.stamp.nanosec = 12, 345
    return header


def test_detection_score_uses_the_axes_that_decide_the_pose():
    detections = pytest.importorskip("msg_adapters.detections", reason="vision_msgs not built")
    assert detections.detection_score(1, 0.9, 0.1) == pytest.approx(0.9)  # bottle: y only
    assert detections.detection_score(6, 0.64, 0.25) == pytest.approx(0.4)  # mug: sqrt(y x)
    assert detections.detection_score(5, 1.2, -0.3) == 0.0  # clamped to [0, 1]
    assert detections.detection_score(3, float("nan"), 0.5) == 0.0


def test_detection_array_fields():
    detections = pytest.importorskip("msg_adapters.detections", reason="vision_msgs not built")
    header = _header()
    msg = detections.object_poses_to_detection_array(_objects(), header)
    assert msg.header == header and len(msg.detections) == 2
    for det, obj in zip(msg.detections, _objects(), strict=True):
        assert det.header == header and det.id == str(obj.instance_label)
        (hyp,) = det.results
        assert hyp.hypothesis.class_id == obj.category
        assert hyp.hypothesis.score == pytest.approx(
            detections.detection_score(obj.category_id, obj.conf_y, obj.conf_x))
        R, t = pose_to_matrix(hyp.pose.pose)
        np.testing.assert_allclose(R, obj.rotation, atol=1e-12)
        np.testing.assert_allclose(t, obj.translation, atol=1e-12)
        assert det.bbox.center == hyp.pose.pose
        np.testing.assert_allclose([det.bbox.size.x, det.bbox.size.y, det.bbox.size.z], obj.size)
        cov = np.asarray(hyp.pose.covariance)
        assert cov.shape == (36,) and cov[0] == -1.0 and not cov[1:].any()
    empty = detections.object_poses_to_detection_array([], header)
    assert empty.header == header and len(empty.detections) == 0


def test_detection_array_refuses_bad_sizes():
    detections = pytest.importorskip("msg_adapters.detections", reason="vision_msgs not built")
    obj = _objects()[0]
    obj.size = np.array([0.1, np.nan, 0.1])
    with pytest.raises(AdapterError, match="size"):
        detections.object_poses_to_detection_array([obj], _header())


def test_transforms_one_frame_per_object():
    header = _header()
    tfs = object_poses_to_transforms(_objects(), header, prefix="robot1/")
    assert [tf.child_frame_id for tf in tfs] == ["robot1/bottle_3", "robot1/mug_1"]
    for tf, obj in zip(tfs, _objects(), strict=True):
        assert tf.header == header
        t = [tf.transform.translation.x, tf.transform.translation.y, tf.transform.translation.z]
        np.testing.assert_allclose(t, obj.translation)
        q = tf.transform.rotation
        # independent check: a unit quaternion (x, y, z, w) of a rotation about z
        angle = math.atan2(obj.rotation[1, 0], obj.rotation[0, 0])
        np.testing.assert_allclose([q.x, q.y, q.z, q.w],
                                   [0.0, 0.0, math.sin(angle / 2), math.cos(angle / 2)],
                                   atol=1e-12)
    assert object_frame_id("can", 4012) == "can_12"


def test_transforms_refuse_no_frame_and_duplicate_children():
    with pytest.raises(AdapterError, match="frame_id"):
        object_poses_to_transforms(_objects(), Header())
    twin = _objects()[0]
    twin.instance_label = 2003  # bottle_3 again under another category id
    with pytest.raises(AdapterError, match="map to the TF frame"):
        object_poses_to_transforms([_objects()[0], twin], _header())
