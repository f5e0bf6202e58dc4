"""Bag round trips in both storage formats, and BagError for every failure we promise to name."""

from __future__ import annotations

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Pose, PoseArray
from sensor_msgs.msg import CameraInfo, Image
from visualization_msgs.msg import Marker, MarkerArray

from gpv_pose_ros.bags.bag_io import (
    STORAGE_FORMATS,
    BagError,
    BagReader,
    BagWriter,
    cdr_header,
    cdr_to_message,
    cdr_with_stamp,
    message_class,
    message_to_cdr,
    msgtype_of,
    ns_to_stamp,
    stamp_to_ns,
)


def _image(stamp_ns: int, values: np.ndarray) -> Image:
    msg = Image()
    msg.header.stamp = Time(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
    msg.header.frame_id = "camera_optical"
    msg.height, msg.width = values.shape
    msg.encoding = "16UC1"
    msg.step = values.shape[1] * 2
    msg.data = values.astype("<u2").tobytes()
    return msg


def _markers(n: int) -> MarkerArray:
    out = MarkerArray()
    out.markers.append(Marker(action=Marker.DELETEALL))
    for i in range(n):
        m = Marker(ns="mug", id=6000 + i, type=Marker.CUBE, action=Marker.ADD)
        m.pose.position.x = 0.1 * i
        m.scale.x, m.scale.y, m.scale.z = 0.1, 0.2, 0.3
        out.markers.append(m)
    return out


@pytest.mark.parametrize("storage", STORAGE_FORMATS)
def test_round_trip_preserves_messages_and_order(tmp_path, storage):
    rng = np.random.default_rng(3)
    frames = [rng.integers(0, 65535, size=(4, 5), dtype=np.uint16) for _ in range(3)]
    stamps = [1_700_000_000_000_000_000 + i * 33_333_333 for i in range(3)]
    path = tmp_path / "bag"
    with BagWriter(path, storage=storage) as bag:
        for stamp, values in zip(stamps, frames, strict=True):
            bag.write("/camera/depth", _image(stamp, values))
            info = CameraInfo(width=5, height=4, k=[500.0, 0, 2, 0, 500, 2, 0, 0, 1])
            info.header.stamp = ns_to_stamp(stamp)
            bag.write("/camera/info", info)
            bag.write("/gt", _markers(2), timestamp_ns=stamp + 1)

    with BagReader(path) as bag:
        assert bag.storage == storage
        assert bag.topics == {
            "/camera/depth": "sensor_msgs/msg/Image",
            "/camera/info": "sensor_msgs/msg/CameraInfo",
            "/gt": "visualization_msgs/msg/MarkerArray",
        }
        assert bag.message_counts() == {"/camera/depth": 3, "/camera/info": 3, "/gt": 3}
        assert bag.start_time_ns == stamps[0]
        depth = list(bag.messages(["/camera/depth"]))
        everything = list(bag.messages())
    assert [m.timestamp_ns for m in depth] == stamps
    for m, values, stamp in zip(depth, frames, stamps, strict=True):
        img = m.to_message()
        assert stamp_to_ns(img.header.stamp) == stamp
        assert img.header.frame_id == "camera_optical"
        got = np.frombuffer(bytes(img.data), dtype="<u2").reshape(img.height, img.width)
        np.testing.assert_array_equal(got, values)
    times = [m.timestamp_ns for m in everything]
    assert times == sorted(times) and len(everything) == 9
    gt = [m.to_message() for m in everything if m.topic == "/gt"]
    assert gt[0].markers[0].action == Marker.DELETEALL
    assert [mk.id for mk in gt[0].markers[1:]] == [6000, 6001]
    assert gt[0].markers[2].pose.position.x == pytest.approx(0.1)
    info_message = next(m for m in everything if m.topic == "/camera/info")
    assert list(info_message.to_message().k) == [500.0, 0, 2, 0, 500, 2, 0, 0, 1]
    as_dataclass = info_message.to_rosbags()  # the same payload through rosbags' deserializer
    assert as_dataclass.k.tolist() == [500.0, 0, 2, 0, 500, 2, 0, 0, 1]
    assert as_dataclass.header.stamp.sec == stamps[0] // 10**9


def test_cdr_is_shared_with_rosbags_typestore():
    """rosbags' Jazzy typestore and rclpy agree on the CDR bytes (what a recorded bag holds)."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    msg = _image(123_456_789_000, np.arange(20, dtype=np.uint16).reshape(4, 5))
    raw = message_to_cdr(msg)
    decoded = store.deserialize_cdr(raw, "sensor_msgs/msg/Image")
    assert decoded.header.frame_id == "camera_optical"
    assert decoded.header.stamp.nanosec == 456_789_000
    np.testing.assert_array_equal(decoded.data, np.frombuffer(bytes(msg.data), np.uint8))
    back = cdr_to_message(store.serialize_cdr(decoded, "sensor_msgs/msg/Image"), msgtype_of(msg))
    assert back == msg


def test_bare_storage_file_and_directory_without_metadata(tmp_path):
    path = tmp_path / "bag"
    with BagWriter(path, storage="mcap") as bag:
        bag.write("/a", PoseArray(poses=[Pose()]), timestamp_ns=5)
    (path / "metadata.yaml").unlink()
    with BagReader(path) as bag:  # falls back to the single .mcap inside
        assert bag.topics == {"/a": "geometry_msgs/msg/PoseArray"}
        assert [m.timestamp_ns for m in bag.messages()] == [5]


def test_missing_bag_names_the_path(tmp_path):
    with pytest.raises(BagError, match="does not exist") as info:
        BagReader(tmp_path / "nope").open()
    assert str(tmp_path / "nope") in str(info.value)


def test_directory_that_is_not_a_bag(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(BagError, match="not a rosbag2 bag"):
        BagReader(tmp_path / "empty").open()


def test_corrupt_metadata_names_the_bag(tmp_path):
    path = tmp_path / "bag"
    with BagWriter(path, storage="sqlite3") as bag:
        bag.write("/a", PoseArray(), timestamp_ns=1)
    (path / "metadata.yaml").write_text("rosbag2_bagfile_information: [this is: not valid")
    with pytest.raises(BagError, match="could not open bag") as info:
        BagReader(path).open()
    assert str(path) in str(info.value)


def test_unsupported_storage_identifier(tmp_path):
    path = tmp_path / "bag"
    with BagWriter(path, storage="sqlite3") as bag:
        bag.write("/a", PoseArray(), timestamp_ns=1)
    meta = path / "metadata.yaml"
    text = meta.read_text().replace("storage_identifier: sqlite3", "storage_identifier: foo")
    meta.write_text(text)
    with pytest.raises(BagError, match="supported storage"):
        BagReader(path).open()


@pytest.mark.parametrize("storage", STORAGE_FORMATS)
def test_truncated_storage_file_is_a_bag_error(tmp_path, storage):
    path = tmp_path / "bag"
    with BagWriter(path, storage=storage) as bag:
        for i in range(20):
            bag.write("/d", _image(i, np.full((8, 8), i, np.uint16)))
    data_file = next(p for p in path.iterdir() if p.suffix in (".mcap", ".db3"))
    data_file.write_bytes(data_file.read_bytes()[:300])
    with pytest.raises(BagError, match=str(path.name)):
        with BagReader(path) as bag:
            list(bag.messages())


def test_missing_topic_lists_what_the_bag_has(tmp_path):
    path = tmp_path / "bag"
    with BagWriter(path) as bag:
        bag.write("/present", PoseArray(), timestamp_ns=1)
    with BagReader(path) as bag, pytest.raises(BagError) as info:
        list(bag.messages(["/absent"]))
    text = str(info.value)
    assert "/absent" in text and "/present [geometry_msgs/msg/PoseArray]" in text


def test_writer_refuses_existing_path_and_unknown_storage(tmp_path):
    (tmp_path / "exists").mkdir()
    with pytest.raises(BagError, match="exists already"):
        BagWriter(tmp_path / "exists").open()
    with pytest.raises(BagError, match="unsupported storage"):
        BagWriter(tmp_path / "x", storage="rosbag1")
    with BagWriter(tmp_path / "exists", overwrite=True) as bag:
        bag.write("/a", PoseArray(), timestamp_ns=1)
    with BagReader(tmp_path / "exists") as bag:
        assert bag.message_counts() == {"/a": 1}


def test_header_less_message_needs_timestamp(tmp_path):
    with BagWriter(tmp_path / "b") as bag, pytest.raises(BagError, match="timestamp_ns"):
        bag.write("/m", MarkerArray())


def test_type_name_helpers():
    assert msgtype_of(Image()) == "sensor_msgs/msg/Image"
    assert message_class("visualization_msgs/msg/MarkerArray") is MarkerArray
    assert message_class("sensor_msgs/Image") is Image
    with pytest.raises(BagError, match="not available"):
        message_class("no_such_pkg/msg/Thing")
    with pytest.raises(BagError, match="malformed"):
        message_class("Image")
    assert stamp_to_ns(ns_to_stamp(12_000_000_007)) == 12_000_000_007


def test_cdr_header_reads_stamp_and_frame_id_without_deserializing():
    for frame_id in ("", "a", "camera_depth_optical_frame"):
        msg = _image(1_700_000_123_456_789_012, np.zeros((2, 2), np.uint16))
        msg.header.frame_id = frame_id
        assert cdr_header(message_to_cdr(msg)) == (1_700_000_123_456_789_012, frame_id)
        info = CameraInfo()
        info.header.stamp = Time(sec=3, nanosec=4)
        info.header.frame_id = frame_id
        assert cdr_header(message_to_cdr(info)) == (3_000_000_004, frame_id)
    with pytest.raises(BagError, match="not CDR"):
        cdr_header(b"\x01\x02")


@pytest.mark.parametrize(
    ("plugin", "mode"),
    [("MCAP", "NONE"), ("SQLITE3", "MESSAGE"), ("SQLITE3", "FILE"), ("MCAP", "FILE")],
)
def test_reads_bags_written_like_ros2_bag_record(tmp_path, plugin, mode):
    """A bag written by another rosbag2 writer (version 9, QoS profiles, zstd compression,
    payloads serialized by rosbags, record time = receive time after the header stamp)."""
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    Img = store.types["sensor_msgs/msg/Image"]
    Header = store.types["std_msgs/msg/Header"]
    Stamp = store.types["builtin_interfaces/msg/Time"]
    zero = QosTime(0, 0)
    qos = Qos(QosHistory.KEEP_LAST, 5, QosReliability.BEST_EFFORT, QosDurability.VOLATILE,
              zero, zero, QosLiveliness.AUTOMATIC, zero, False)
    path = tmp_path / "recorded"
    writer = Writer(path, version=9, storage_plugin=getattr(StoragePlugin, plugin))
    writer.set_compression(getattr(CompressionMode, mode), CompressionFormat.ZSTD)
    values = np.arange(12, dtype=np.uint16).reshape(3, 4)
    with writer:
        conn = writer.add_connection("/camera/depth/image_rect_raw", "sensor_msgs/msg/Image",
                                     typestore=store, offered_qos_profiles=[qos])
        for i in range(3):
            header = Header(stamp=Stamp(sec=100 + i, nanosec=5), frame_id="depth_optical")
            msg = Img(header=header, height=3, width=4, encoding="16UC1", is_bigendian=0,
                      step=8, data=(values + i).view(np.uint8).reshape(-1))
            raw = store.serialize_cdr(msg, "sensor_msgs/msg/Image")
            writer.write(conn, (100 + i) * 10**9 + 5 + 7_000_000, raw)
    with BagReader(path) as bag:
        assert bag.topics == {"/camera/depth/image_rect_raw": "sensor_msgs/msg/Image"}
        msgs = list(bag.messages())
    assert [m.timestamp_ns - cdr_header(m.raw)[0] for m in msgs] == [7_000_000] * 3
    for i, m in enumerate(msgs):
        img = m.to_message()
        assert img.header.frame_id == "depth_optical"
        got = np.frombuffer(bytes(img.data), "<u2").reshape(3, 4)
        np.testing.assert_array_equal(got, values + i)


def test_cdr_with_stamp_changes_only_the_stamp():
    msg = _image(5_000_000_001, np.arange(6, dtype=np.uint16).reshape(2, 3))
    raw = message_to_cdr(msg)
    moved = cdr_with_stamp(raw, 1_800_000_000_123_456_789)
    back = cdr_to_message(moved, "sensor_msgs/msg/Image")
    assert stamp_to_ns(back.header.stamp) == 1_800_000_000_123_456_789
    back.header.stamp = msg.header.stamp
    assert back == msg and len(moved) == len(raw)
    with pytest.raises(BagError, match="negative"):
        cdr_with_stamp(raw, -1)
