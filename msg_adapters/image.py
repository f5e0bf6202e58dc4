"""``sensor_msgs/Image`` <-> numpy arrays, without cv_bridge.

Supported encodings (one table, ``ENCODINGS``):

- ``16UC1`` / ``mono16``: uint16, one channel (depth in millimetres, or panoptic labels);
- ``32FC1``: float32, one channel (depth in metres);
- ``8UC1`` / ``mono8``: uint8, one channel (labels);
- ``bgr8`` / ``rgb8``: uint8, three channels (the overlay image).

Reading honours ``step`` (row padding) and ``is_bigendian``. When the message's byte order is the
machine's and the rows are not padded, the returned array is a zero-copy view of ``msg.data``
(keep the message alive and do not modify the array if the message is shared); padded rows give a
strided view (still no copy); only a foreign byte order costs one copy (byte swap).
"""

from __future__ import annotations

import array
import sys
from collections.abc import Iterable

import numpy as np
from builtin_interfaces.msg import Time
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from msg_adapters.errors import AdapterError

__all__ = [
    "ENCODINGS",
    "DEPTH_ENCODINGS",
    "LABEL_ENCODINGS",
    "image_to_numpy",
    "numpy_to_image",
    "depth_image_to_array",
    "depth_scale_of",
    "label_image_to_array",
]

# encoding -> (numpy dtype, channels)
ENCODINGS: dict[str, tuple[np.dtype, int]] = {
    "16UC1": (np.dtype(np.uint16), 1),
    "mono16": (np.dtype(np.uint16), 1),
    "32FC1": (np.dtype(np.float32), 1),
    "8UC1": (np.dtype(np.uint8), 1),
    "mono8": (np.dtype(np.uint8), 1),
    "bgr8": (np.dtype(np.uint8), 3),
    "rgb8": (np.dtype(np.uint8), 3),
}
DEPTH_ENCODINGS: tuple[str, ...] = ("16UC1", "mono16", "32FC1")
LABEL_ENCODINGS: tuple[str, ...] = ("16UC1", "mono16", "8UC1", "mono8")

_NATIVE_BIG_ENDIAN = sys.byteorder == "big"


def image_to_numpy(msg: Image, allowed_encodings: Iterable[str] | None = None) -> np.ndarray:
    """Convert an Image to a numpy array ``(H, W)`` (one channel) or ``(H, W, C)``.

    Args:
        msg: the image. ``step`` must be at least ``width * channels * itemsize`` and
            ``len(data)`` must equal ``height * step``.
        allowed_encodings: if given, only these encodings are accepted.

    Returns:
        An array in native byte order: a view of ``msg.data`` where possible (see the module
        docstring), else a byte-swapped copy.

    Raises:
        AdapterError: unsupported or disallowed encoding, zero or inconsistent
            width / height / step / data length.
    """
    encoding = msg.encoding
    if allowed_encodings is not None:
        allowed = tuple(allowed_encodings)
        if encoding not in allowed:
            raise AdapterError(
                f"image encoding {encoding!r} is not accepted here: publish one of {list(allowed)}"
            )
    if encoding not in ENCODINGS:
        raise AdapterError(
            f"unsupported image encoding {encoding!r}: supported are {sorted(ENCODINGS)}"
        )
    dtype, channels = ENCODINGS[encoding]
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if height <= 0 or width <= 0:
        raise AdapterError(f"image has no pixels (width={width}, height={height})")
    row_bytes = width * channels * dtype.itemsize
    if step < row_bytes:
        raise AdapterError(
            f"image step {step} is smaller than width * bytes per pixel = {row_bytes} "
            f"({width} x {channels * dtype.itemsize}) for encoding {encoding!r}"
        )
    data = np.frombuffer(msg.data, dtype=np.uint8)
    if data.size != height * step:
        raise AdapterError(
            f"image data has {data.size} bytes but height x step = {height} x {step} = "
            f"{height * step} were expected for a {width}x{height} {encoding!r} image"
        )
    big = bool(msg.is_bigendian)
    wire_dtype = dtype.newbyteorder(">" if big else "<") if dtype.itemsize > 1 else dtype
    if step % dtype.itemsize == 0:
        # A (possibly strided) view: no copy.
        out = data.view(wire_dtype).reshape(height, step // dtype.itemsize)[:, : width * channels]
    else:
        # Padding that breaks element alignment: crop the rows byte-wise (one copy).
        rows = np.ascontiguousarray(data.reshape(height, step)[:, :row_bytes])
        out = rows.view(wire_dtype)
    if channels > 1:
        out = out.reshape(height, width, channels)
    if dtype.itemsize > 1 and big != _NATIVE_BIG_ENDIAN:
        out = out.astype(dtype)  # byte swap into native order (one copy)
    elif out.dtype != dtype:
        out = out.view(dtype)
    return out


def numpy_to_image(
    array_hw: np.ndarray,
    encoding: str,
    header: Header | None = None,
    stamp: Time | None = None,
    frame_id: str | None = None,
    is_bigendian: bool = False,
) -> Image:
    """Build an Image from an array ``(H, W)`` or ``(H, W, C)``.

    Args:
        array_hw: pixel data; its dtype must match the encoding (``ENCODINGS``).
        encoding: one of ``ENCODINGS``.
        header: header to copy (stamp and frame_id); ``stamp``/``frame_id`` override its fields.
        is_bigendian: byte order of the written data (default little endian, as most drivers).

    Raises:
        AdapterError: unsupported encoding, or an array whose dtype/shape does not fit it.
    """
    if encoding not in ENCODINGS:
        raise AdapterError(
            f"unsupported image encoding {encoding!r}: supported are {sorted(ENCODINGS)}"
        )
    dtype, channels = ENCODINGS[encoding]
    arr = np.asarray(array_hw)
    if arr.dtype != dtype:
        raise AdapterError(
            f"array dtype {arr.dtype} does not match encoding {encoding!r} ({dtype}); "
            f"convert it with .astype(np.{dtype.name}) first"
        )
    expected_ndim = 2 if channels == 1 else 3
    if arr.ndim != expected_ndim or (channels > 1 and arr.shape[2] != channels):
        raise AdapterError(
            f"array of shape {arr.shape} does not fit encoding {encoding!r} "
            f"({'(H, W)' if channels == 1 else f'(H, W, {channels})'} expected)"
        )
    height, width = arr.shape[:2]
    wire = arr.astype(dtype.newbyteorder(">" if is_bigendian else "<"), copy=False)
    msg = Image()
    if header is not None:
        msg.header.stamp = header.stamp
        msg.header.frame_id = header.frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    if frame_id is not None:
        msg.header.frame_id = frame_id
    msg.height = int(height)
    msg.width = int(width)
    msg.encoding = encoding
    msg.is_bigendian = int(bool(is_bigendian))
    msg.step = int(width * channels * dtype.itemsize)
    buf = array.array("B")
    buf.frombytes(np.ascontiguousarray(wire).tobytes())
    msg.data = buf
    return msg


def depth_image_to_array(msg: Image) -> np.ndarray:
    """Depth image -> ``(H, W)`` array: uint16 millimetres (16UC1/mono16) or float32 metres.

    Pass the result to the estimator with ``depth_scale=depth_scale_of(msg)``.

    Raises:
        AdapterError: not a depth encoding, or an inconsistent message.
    """
    return image_to_numpy(msg, DEPTH_ENCODINGS)


def depth_scale_of(msg: Image) -> float:
    """Metres per depth unit of a depth image: 0.001 for 16-bit millimetres, 1.0 for 32FC1."""
    if msg.encoding == "32FC1":
        return 1.0
    if msg.encoding in ("16UC1", "mono16"):
        return 0.001
    raise AdapterError(
        f"depth image encoding {msg.encoding!r} is not supported: use 16UC1 (mm) or 32FC1 (m)"
    )


def label_image_to_array(
    msg: Image,
    category_id_map: dict[int, int] | None = None,
    eight_bit_mode: str = "category",
) -> np.ndarray:
    """Instance-label image -> ``(H, W)`` panoptic labels ``category_id * 1000 + instance``.

    Args:
        msg: 16UC1/mono16 panoptic labels (value = category_id * 1000 + instance_number,
            0 = background), or 8UC1/mono8 labels.
        category_id_map: optional remapping ``{from_category_id: to_category_id}`` applied to the
            category part of each label; mapping to 0 turns those pixels into background.
        eight_bit_mode: how 8-bit values are read. ``"category"``: the value is the category id
            and there is one instance per category (label = value * 1000 + 1); ``"panoptic"``:
            the value is already a panoptic label (only useful for tests with tiny ids).

    Returns:
        uint16 or int32 labels; for 16-bit input without a map this is a view of ``msg.data``.

    Raises:
        AdapterError: not a label encoding, an unknown ``eight_bit_mode``, or a bad message.
    """
    labels = image_to_numpy(msg, LABEL_ENCODINGS)
    if labels.dtype == np.uint8:
        if eight_bit_mode == "category":
            lut = np.arange(256, dtype=np.int32) * 1000 + 1
            lut[0] = 0
            if category_id_map:
                lut = _remap_lut(lut, category_id_map)
            return lut[labels]
        if eight_bit_mode != "panoptic":
            raise AdapterError(
                f"unknown 8-bit label mode {eight_bit_mode!r}: use 'category' or 'panoptic'"
            )
    if not category_id_map:
        return labels
    lut = _remap_lut(np.arange(2 ** (8 * labels.dtype.itemsize), dtype=np.int32), category_id_map)
    return lut[labels]


def _remap_lut(lut: np.ndarray, category_id_map: dict[int, int]) -> np.ndarray:
    """Apply ``{from: to}`` to the category part (``// 1000``) of a label lookup table."""
    category = lut // 1000
    instance = lut % 1000
    out = lut.copy()
    for src, dst in category_id_map.items():
        sel = (category == int(src)) & (lut != 0)
        out[sel] = 0 if int(dst) == 0 else int(dst) * 1000 + instance[sel]
    return out
