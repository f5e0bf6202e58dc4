"""Image <-> numpy: every encoding, both byte orders, padded rows and every malformed message."""

from __future__ import annotations

import array

import numpy as np
import pytest
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from msg_adapters import (
    AdapterError,
    depth_image_to_array,
    depth_scale_of,
    image_to_numpy,
    label_image_to_array,
    numpy_to_image,
)
from msg_adapters.image import ENCODINGS


def _random(encoding: str, h: int = 5, w: int = 7, seed: int = 0) -> np.ndarray:
    dtype, channels = ENCODINGS[encoding]
    rng = np.random.default_rng(seed)
    shape = (h, w) if channels == 1 else (h, w, channels)
    if dtype.kind == "f":
        return rng.normal(size=shape).astype(dtype)
    return rng.integers(0, np.iinfo(dtype).max, size=shape, endpoint=True).astype(dtype)


def _manual_msg(arr: np.ndarray, encoding: str, big: bool, pad_bytes: int) -> Image:
    """Build an Image by hand (independent of numpy_to_image): explicit byte order and padding."""
    h, w = arr.shape[:2]
    wire = arr.astype(arr.dtype.newbyteorder(">" if big else "<"))
    row = wire.reshape(h, -1).view(np.uint8).reshape(h, -1)
    padded = np.concatenate([row, np.full((h, pad_bytes), 0xAB, np.uint8)], axis=1)
    return Image(
        height=h, width=w, encoding=encoding, is_bigendian=int(big),
        step=row.shape[1] + pad_bytes, data=array.array("B", padded.tobytes()),
    )


@pytest.mark.parametrize("encoding", sorted(ENCODINGS))
@pytest.mark.parametrize("big", [False, True])
@pytest.mark.parametrize("pad_bytes", [0, 2, 3, 8])
def test_read_every_encoding_byte_order_and_padding(encoding, big, pad_bytes):
    arr = _random(encoding)
    msg = _manual_msg(arr, encoding, big, pad_bytes)
    out = image_to_numpy(msg)
    assert out.dtype == arr.dtype and out.dtype.isnative
    assert out.shape == arr.shape
    np.testing.assert_array_equal(out, arr)


@pytest.mark.parametrize("encoding", sorted(ENCODINGS))
@pytest.mark.parametrize("big", [False, True])
def test_round_trip(encoding, big):
    arr = _random(encoding, seed=3)
    header = Header(frame_id="cam")
    header.stamp.sec, header.stamp.nanosec = 12, 345
    msg = numpy_to_image(arr, encoding, header=header, is_bigendian=big)
    assert msg.header.frame_id == "cam" and msg.header.stamp.nanosec == 345
    assert msg.step == arr.shape[1] * arr.dtype.itemsize * (arr.shape[2] if arr.ndim == 3 else 1)
    assert len(msg.data) == msg.height * msg.step
    np.testing.assert_array_equal(image_to_numpy(msg), arr)


def test_native_unpadded_read_is_zero_copy_view():
    arr = _random("16UC1", 4, 6)
    msg = numpy_to_image(arr, "16UC1")
    out = image_to_numpy(msg)
    buffer = np.frombuffer(msg.data, np.uint8)
    assert np.shares_memory(out, buffer)
    padded = _manual_msg(arr, "16UC1", big=False, pad_bytes=4)
    out_padded = image_to_numpy(padded)
    assert np.shares_memory(out_padded, np.frombuffer(padded.data, np.uint8))
    np.testing.assert_array_equal(out_padded, arr)


def test_known_bytes_decode_as_expected():
    # 2x1 16UC1 big endian: bytes 0x01 0x02 -> 258, 0x00 0xff -> 255
    msg = Image(height=1, width=2, encoding="16UC1", is_bigendian=1, step=4,
                data=array.array("B", [1, 2, 0, 255]))
    np.testing.assert_array_equal(image_to_numpy(msg), [[258, 255]])
    msg.is_bigendian = 0
    np.testing.assert_array_equal(image_to_numpy(msg), [[513, 65280]])


def _good_msg() -> Image:
    return numpy_to_image(np.arange(12, dtype=np.uint16).reshape(3, 4), "16UC1")


@pytest.mark.parametrize(
    "change, words",
    [
        (dict(encoding="rgba16"), "unsupported image encoding"),
        (dict(encoding=""), "unsupported image encoding"),
        (dict(width=0), "no pixels"),
        (dict(height=0), "no pixels"),
        (dict(step=7), "step 7 is smaller"),
        (dict(step=10), "were expected"),
        (dict(height=4), "were expected"),
        (dict(width=5), "step 8 is smaller"),
        (dict(data=array.array("B", bytes(23))), "23 bytes"),
        (dict(data=array.array("B", bytes(25))), "25 bytes"),
    ],
)
def test_malformed_messages_raise_adapter_error(change, words):
    msg = _good_msg()
    for key, value in change.items():
        setattr(msg, key, value)
    with pytest.raises(AdapterError, match=words):
        image_to_numpy(msg)


def test_allowed_encodings_and_depth_helpers():
    depth_mm = np.array([[0, 1000], [1500, 65535]], np.uint16)
    msg = numpy_to_image(depth_mm, "16UC1")
    np.testing.assert_array_equal(depth_image_to_array(msg), depth_mm)
    assert depth_scale_of(msg) == 0.001
    depth_m = depth_mm.astype(np.float32) / 1000
    msg32 = numpy_to_image(depth_m, "32FC1")
    np.testing.assert_array_equal(depth_image_to_array(msg32), depth_m)
    assert depth_scale_of(msg32) == 1.0
    with pytest.raises(AdapterError, match="not accepted here"):
        depth_image_to_array(numpy_to_image(np.zeros((2, 2), np.uint8), "8UC1"))
    with pytest.raises(AdapterError, match="not supported"):
        depth_scale_of(numpy_to_image(np.zeros((2, 2), np.uint8), "mono8"))
    with pytest.raises(AdapterError, match="not accepted here"):
        label_image_to_array(msg32)


def test_numpy_to_image_rejects_mismatched_arrays():
    with pytest.raises(AdapterError, match="dtype"):
        numpy_to_image(np.zeros((2, 2), np.float64), "32FC1")
    with pytest.raises(AdapterError, match="shape"):
        numpy_to_image(np.zeros((2, 2, 3), np.uint16), "16UC1")
    with pytest.raises(AdapterError, match="shape"):
        numpy_to_image(np.zeros((2, 2), np.uint8), "bgr8")
    with pytest.raises(AdapterError, match="unsupported"):
        numpy_to_image(np.zeros((2, 2), np.uint8), "yuv422")


def test_labels_16bit_panoptic_and_remap():
    labels = np.array([[0, 1001, 1002], [5001, 6003, 0]], np.uint16)
    msg = numpy_to_image(labels, "16UC1")
    np.testing.assert_array_equal(label_image_to_array(msg), labels)
    remapped = label_image_to_array(msg, {5: 6, 1: 0})
    expected = np.array([[0, 0, 0], [6001, 6003, 0]])
    np.testing.assert_array_equal(remapped, expected)


def test_labels_8bit_category_mode_and_remap():
    labels = np.array([[0, 1, 6], [3, 3, 0]], np.uint8)
    msg = numpy_to_image(labels, "mono8")
    out = label_image_to_array(msg)
    np.testing.assert_array_equal(out, [[0, 1001, 6001], [3001, 3001, 0]])
    out = label_image_to_array(msg, {3: 4})
    np.testing.assert_array_equal(out, [[0, 1001, 6001], [4001, 4001, 0]])
    np.testing.assert_array_equal(label_image_to_array(msg, eight_bit_mode="panoptic"), labels)
    with pytest.raises(AdapterError, match="8-bit label mode"):
        label_image_to_array(msg, eight_bit_mode="nonsense")
