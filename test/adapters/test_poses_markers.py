"""Object poses -> PoseStamped / PoseArray / MarkerArray, the marker convention, and back."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from geometry_msgs.msg import Pose
from std_msgs.msg import Header
from visualization_msgs.msg import Marker, MarkerArray

from msg_adapters import (
    AdapterError,
    marker_array_to_objects,
    matrix_to_pose,
    object_pose_to_pose_stamped,
    object_poses_to_marker_array,
    object_poses_to_pose_array,
    pose_to_matrix,
)


@dataclass
class _Obj:
    category: str
    instance_label: int
    rotation: np.ndarray
    translation: np.ndarray
    size: np.ndarray


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


def _objects(n: int = 3, seed: int = 0) -> list[_Obj]:
    rng = np.random.default_rng(seed)
    names = ["bottle", "mug", "laptop", "can", "camera", "bowl"]
    ids = {"bottle": 1, "bowl": 2, "camera": 3, "can": 4, "laptop": 5, "mug": 6}
    return [
        _Obj(names[i], ids[names[i]] * 1000 + i + 1, _random_rotation(rng),
             rng.uniform(-0.3, 0.3, 3) + [0, 0, 1.0], rng.uniform(0.05, 0.3, 3))
        for i in range(n)
    ]


def _header() -> Header:
    h = Header(frame_id="camera_depth_optical_frame")
    h.stamp.sec, h.stamp.nanosec = 100, 5000
    return h


def _quat_rotate(q_xyzw, v):
    """Rotate v by the quaternion with the Hamilton product (independent of rotations.py)."""
    x, y, z, w = q_xyzw
    qv = np.array([x, y, z])
    return v + 2 * w * np.cross(qv, v) + 2 * np.cross(qv, np.cross(qv, v))


def test_pose_quaternion_rotates_like_the_matrix():
    obj = _objects(1, seed=4)[0]
    pose = matrix_to_pose(obj.rotation, obj.translation)
    q = [pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w]
    assert np.isclose(np.linalg.norm(q), 1.0)
    for v in np.eye(3):
        np.testing.assert_allclose(_quat_rotate(q, v), obj.rotation @ v, atol=1e-12)
    np.testing.assert_allclose(
        [pose.position.x, pose.position.y, pose.position.z], obj.translation)
    R, t = pose_to_matrix(pose)
    np.testing.assert_allclose(R, obj.rotation, atol=1e-12)
    np.testing.assert_allclose(t, obj.translation)


def test_pose_stamped_and_array_carry_header_and_order():
    objs = _objects(4)
    header = _header()
    ps = object_pose_to_pose_stamped(objs[1], header)
    assert ps.header.frame_id == header.frame_id and ps.header.stamp == header.stamp
    arr = object_poses_to_pose_array(objs, header)
    assert arr.header == header and len(arr.poses) == 4
    for obj, pose in zip(objs, arr.poses, strict=True):
        R, t = pose_to_matrix(pose)
        np.testing.assert_allclose(R, obj.rotation, atol=1e-12)
        np.testing.assert_allclose(t, obj.translation)
    assert object_poses_to_pose_array([], header).poses == []


def test_bad_pose_inputs():
    with pytest.raises(AdapterError, match="shape|\\(3, 3\\)"):
        matrix_to_pose(np.eye(2), np.zeros(3))
    with pytest.raises(AdapterError, match="non-finite"):
        matrix_to_pose(np.eye(3), np.array([0, np.nan, 1]))
    with pytest.raises(AdapterError, match="not a rotation"):
        zero = Pose()
        zero.orientation.w = 0.0
        pose_to_matrix(zero)  # all-zero quaternion


def test_marker_convention():
    objs = _objects(3)
    header = _header()
    msg = object_poses_to_marker_array(objs, header)
    markers = msg.markers
    assert len(markers) == 1 + 3 * len(objs)
    assert markers[0].action == Marker.DELETEALL
    assert all(m.header == header for m in markers)
    for k, obj in enumerate(objs):
        cube, edges, text = markers[1 + 3 * k: 4 + 3 * k]
        assert (cube.type, cube.ns, cube.id) == (Marker.CUBE, obj.category, obj.instance_label)
        assert (edges.type, edges.ns, edges.id) == (
            Marker.LINE_LIST, f"{obj.category}/edges", obj.instance_label)
        assert (text.type, text.ns, text.id) == (
            Marker.TEXT_VIEW_FACING, f"{obj.category}/label", obj.instance_label)
        assert cube.action == edges.action == text.action == Marker.ADD
        np.testing.assert_allclose([cube.scale.x, cube.scale.y, cube.scale.z], obj.size)
        R, t = pose_to_matrix(cube.pose)
        np.testing.assert_allclose(R, obj.rotation, atol=1e-12)
        np.testing.assert_allclose(t, obj.translation)
        assert edges.pose == cube.pose
        # 12 edges, each joining two corners of the box that differ along exactly one axis by
        # the full extent of that axis.
        pts = np.array([[p.x, p.y, p.z] for p in edges.points])
        assert pts.shape == (24, 3)
        np.testing.assert_allclose(np.abs(pts), np.broadcast_to(obj.size / 2, (24, 3)))
        diffs = np.abs(pts[0::2] - pts[1::2])
        assert sorted(np.argmax(diffs, axis=1).tolist()) == [0] * 4 + [1] * 4 + [2] * 4
        np.testing.assert_allclose(diffs.max(axis=1), obj.size[np.argmax(diffs, axis=1)])
        assert obj.category in text.text and str(obj.instance_label) in text.text
        # label sits above the box along the object's +y
        offset = np.array([text.pose.position.x, text.pose.position.y, text.pose.position.z]) - t
        assert np.dot(offset, obj.rotation[:, 1]) > obj.size[1] / 2


def test_empty_marker_array_still_clears():
    msg = object_poses_to_marker_array([], _header())
    assert [m.action for m in msg.markers] == [Marker.DELETEALL]


def test_marker_round_trip_and_delete_semantics():
    objs = _objects(3, seed=7)
    msg = object_poses_to_marker_array(objs, _header())
    back = marker_array_to_objects(msg)
    assert [(b.category, b.instance_label) for b in back] == [
        (o.category, o.instance_label) for o in objs]
    for b, o in zip(back, objs, strict=True):
        np.testing.assert_allclose(b.rotation, o.rotation, atol=1e-12)
        np.testing.assert_allclose(b.translation, o.translation)
        np.testing.assert_allclose(b.size, o.size)
    # a second array appended after the first: DELETEALL clears the earlier objects
    second = object_poses_to_marker_array(objs[:1], _header())
    both = MarkerArray(markers=list(msg.markers) + list(second.markers))
    assert [b.instance_label for b in marker_array_to_objects(both)] == [objs[0].instance_label]
    delete = Marker(ns=objs[1].category, id=objs[1].instance_label, type=Marker.CUBE,
                    action=Marker.DELETE)
    kept = marker_array_to_objects(MarkerArray(markers=list(msg.markers) + [delete]))
    assert [b.instance_label for b in kept] == [objs[0].instance_label, objs[2].instance_label]


def test_bad_sizes_raise():
    obj = _objects(1)[0]
    obj.size = np.array([0.1, 0.0, 0.1])
    with pytest.raises(AdapterError, match="size"):
        object_poses_to_marker_array([obj], _header())
    cube = Marker(ns="mug", id=6001, type=Marker.CUBE, action=Marker.ADD)
    cube.pose.orientation.w = 1.0
    with pytest.raises(AdapterError, match="non-positive scale"):
        marker_array_to_objects(MarkerArray(markers=[cube]))
