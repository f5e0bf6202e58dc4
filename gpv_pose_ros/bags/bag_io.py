"""Read and write rosbag2 bags (mcap or sqlite3) without rosbag2_py.

Bags are handled with the ``rosbags`` library; message payloads stay in their serialized CDR form
(the wire format of ``ros2 bag record``) and are converted to rclpy message objects on demand with
``rclpy.serialization`` -- rosbags and rclpy produce and accept the same CDR bytes. Message
definitions written into new bags come from rosbags' ROS 2 Jazzy type store, so ``ros2 bag info``
and ``ros2 bag play`` on Jazzy read our bags, and we read theirs.

Every failure (no bag at the path, corrupt metadata or storage, a missing topic, an unsupported
storage format, a message type rclpy does not know) raises :class:`BagError` with the bag's path in
the message.

Time stamps are integer nanoseconds (``*_ns``); a bag's record time of a message is its
``timestamp_ns`` (for bags we write it equals the message header stamp).
"""

from __future__ import annotations

import importlib
import shutil
import struct
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

__all__ = [
    "STORAGE_FORMATS",
    "BagError",
    "BagMessage",
    "BagReader",
    "BagWriter",
    "cdr_header",
    "cdr_with_stamp",
    "cdr_to_message",
    "message_class",
    "message_to_cdr",
    "msgtype_of",
    "ns_to_stamp",
    "stamp_to_ns",
]

#: Storage formats we write (and read); mcap is the Jazzy default of ``ros2 bag record``.
STORAGE_FORMATS: tuple[str, ...] = ("mcap", "sqlite3")

#: rosbag2 metadata version we write: 8 is read by Jazzy's rosbag2 and by rosbags.
_BAG_VERSION: Literal[8] = 8


class BagError(RuntimeError):
    """A bag could not be read or written; the message names the bag and what to do."""


@lru_cache(maxsize=1)
def _typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def message_class(msgtype: str) -> type:
    """Return the rclpy message class of a ROS type name such as ``"sensor_msgs/msg/Image"``.

    Raises:
        BagError: the name is malformed or its package is not importable here.
    """
    parts = msgtype.split("/")
    if len(parts) == 2:  # ROS 1 style "pkg/Type"
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or not all(parts):
        raise BagError(f"malformed message type name {msgtype!r}; expected 'pkg/msg/Type'")
    package, kind, name = parts
    try:
        module = importlib.import_module(f"{package}.{kind}")
        return getattr(module, name)
    except (ImportError, AttributeError):
        raise BagError(
            f"message type {msgtype!r} is not available to rclpy here; install its interface "
            f"package (e.g. the ros-jazzy-{package.replace('_', '-')} wheel)"
        ) from None


def msgtype_of(msg: Any) -> str:
    """Return the ROS type name (``"pkg/msg/Type"``) of an rclpy message object."""
    module = type(msg).__module__.split(".")
    if len(module) < 2 or module[1] not in ("msg", "srv", "action"):
        raise BagError(f"{type(msg).__name__} is not an rclpy message class")
    return f"{module[0]}/{module[1]}/{type(msg).__name__}"


def message_to_cdr(msg: Any) -> bytes:
    """Serialize an rclpy message object to CDR bytes (the bag payload)."""
    from rclpy.serialization import serialize_message

    return serialize_message(msg)


def cdr_to_message(raw: bytes | memoryview, msgtype: str) -> Any:
    """Deserialize CDR bytes of type ``msgtype`` (``"pkg/msg/Type"``) into an rclpy message."""
    from rclpy.serialization import deserialize_message

    return deserialize_message(bytes(raw), message_class(msgtype))


def cdr_header(raw: bytes | memoryview) -> tuple[int, str]:
    """(stamp ns, frame_id) of a serialized message whose first field is a ``std_msgs/Header``.

    Reads only the first bytes of the CDR payload (no full deserialization), so large images can
    be sorted and synchronised cheaply. Valid for Image, CameraInfo, PoseArray, PoseStamped, ...

    Raises:
        BagError: the payload is too short or not plain CDR.
    """
    data = memoryview(raw)
    if len(data) < 16 or data[0] != 0 or data[1] not in (0, 1):
        raise BagError("payload is not CDR starting with a std_msgs/Header")
    order = "<" if data[1] == 1 else ">"
    sec, nanosec, length = struct.unpack_from(order + "iII", data, 4)
    if length < 1 or 16 + length > len(data):
        raise BagError("payload is too short for its header frame_id")
    frame_id = bytes(data[16 : 16 + length - 1]).decode("utf-8", errors="replace")
    return int(sec) * 1_000_000_000 + int(nanosec), frame_id


def cdr_with_stamp(raw: bytes | memoryview, stamp_ns: int) -> bytes:
    """A copy of a serialized header-first message (see :func:`cdr_header`) with its header
    stamp set to ``stamp_ns``; every other byte is unchanged."""
    cdr_header(raw)  # validates
    out = bytearray(raw)
    order = "<" if out[1] == 1 else ">"
    if stamp_ns < 0:
        raise BagError(f"negative time stamp {stamp_ns} ns; stamps must be >= 0")
    struct.pack_into(order + "iI", out, 4, stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000)
    return bytes(out)


def stamp_to_ns(stamp: Any) -> int:
    """``builtin_interfaces/Time`` (rclpy or rosbags object) -> integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(time_ns: int) -> Any:
    """Integer nanoseconds -> rclpy ``builtin_interfaces.msg.Time``."""
    from builtin_interfaces.msg import Time

    if time_ns < 0:
        raise BagError(f"negative time stamp {time_ns} ns; stamps must be >= 0")
    return Time(sec=int(time_ns // 1_000_000_000), nanosec=int(time_ns % 1_000_000_000))


@dataclass(frozen=True)
class BagMessage:
    """One message of a bag, still serialized.

    Attributes:
        topic: topic name, e.g. ``"/camera/depth/image_rect_raw"``.
        msgtype: ROS type name, e.g. ``"sensor_msgs/msg/Image"``.
        timestamp_ns: the bag's record time of the message (ns).
        raw: the CDR payload.
    """

    topic: str
    msgtype: str
    timestamp_ns: int
    raw: bytes

    def to_message(self) -> Any:
        """The payload as an rclpy message object."""
        return cdr_to_message(self.raw, self.msgtype)

    def to_rosbags(self) -> Any:
        """The payload as a rosbags dataclass (ROS 2 Jazzy type store; no rclpy needed)."""
        try:
            return _typestore().deserialize_cdr(self.raw, self.msgtype)
        except KeyError:
            raise BagError(
                f"message type {self.msgtype!r} on {self.topic} is not in the Jazzy type store"
            ) from None


class BagReader:
    """Context manager reading a rosbag2 bag (a directory with metadata.yaml, or a .mcap/.db3).

    Example:
        >>> with BagReader("my_bag") as bag:                     # doctest: +SKIP
        ...     bag.require_topics(["/depth"])
        ...     for m in bag.messages(["/depth"]):
        ...         image = m.to_message()
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._reader: Any = None

    # -- opening ---------------------------------------------------------------------------
    def open(self) -> BagReader:
        """Open the bag; raises BagError if it is missing, corrupt or of an unknown storage."""
        from rosbags.rosbag2 import Reader, ReaderError

        if not self.path.exists():
            raise BagError(f"no bag at {self.path}: the path does not exist")
        if self.path.is_dir() and not (self.path / "metadata.yaml").exists():
            storage = sorted(self.path.glob("*.mcap")) + sorted(self.path.glob("*.db3"))
            if len(storage) != 1:
                raise BagError(
                    f"{self.path} is not a rosbag2 bag: it has no metadata.yaml "
                    "(pass the bag directory written by `ros2 bag record` or a .mcap/.db3 file)"
                )
            self.path = storage[0]
        try:
            reader = Reader(self.path)
            reader.open()
        except (ReaderError, FileNotFoundError, OSError, KeyError, ValueError) as err:
            raise BagError(
                f"could not open bag {self.path}: {err} (supported storage: "
                f"{', '.join(STORAGE_FORMATS)})"
            ) from None
        self._reader = reader
        return self

    def close(self) -> None:
        """Close the bag (idempotent)."""
        if self._reader is not None:
            try:
                self._reader.close()
            finally:
                self._reader = None

    def __enter__(self) -> BagReader:
        return self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _open_reader(self) -> Any:
        if self._reader is None:
            raise BagError(f"bag {self.path} is not open; use `with BagReader(path) as bag:`")
        return self._reader

    # -- metadata ---------------------------------------------------------------------------
    @property
    def topics(self) -> dict[str, str]:
        """Topic name -> ROS type name of every topic in the bag."""
        return {name: info.msgtype for name, info in self._open_reader().topics.items()}

    def message_counts(self) -> dict[str, int]:
        """Topic name -> number of messages."""
        return {name: int(info.msgcount) for name, info in self._open_reader().topics.items()}

    @property
    def storage(self) -> str:
        """Storage format of the bag (``"mcap"`` or ``"sqlite3"``)."""
        self._open_reader()
        if self.path.is_dir():
            if any(self.path.glob("*.mcap")):
                return "mcap"
            return "sqlite3"
        return "mcap" if self.path.suffix == ".mcap" else "sqlite3"

    @property
    def start_time_ns(self) -> int:
        """Record time of the first message (ns)."""
        return int(self._open_reader().start_time)

    @property
    def duration_ns(self) -> int:
        """Record time span of the bag (ns)."""
        return int(self._open_reader().duration)

    def require_topics(self, topics: Iterable[str]) -> None:
        """Raise BagError listing the bag's topics if any of ``topics`` is absent."""
        have = self.topics
        missing = [t for t in topics if t not in have]
        if missing:
            listing = ", ".join(f"{n} [{t}]" for n, t in sorted(have.items())) or "none"
            raise BagError(
                f"bag {self.path} has no topic {', '.join(missing)}; its topics are: {listing}. "
                "Pass the right names with the --*-topic options."
            )

    def has_topic(self, topic: str) -> bool:
        """Whether the bag has ``topic``."""
        return topic in self.topics

    # -- messages --------------------------------------------------------------------------
    def messages(self, topics: Sequence[str] | None = None) -> Iterator[BagMessage]:
        """Yield messages of ``topics`` (all when None) in record-time order.

        Raises:
            BagError: a requested topic is absent, or the storage is corrupt.
        """
        from rosbags.rosbag2 import ReaderError

        reader = self._open_reader()
        if topics is not None:
            self.require_topics(topics)
            wanted = set(topics)
            connections = [c for c in reader.connections if c.topic in wanted]
        else:
            connections = list(reader.connections)
        if not connections:
            return
        try:
            for connection, timestamp_ns, raw in reader.messages(connections=connections):
                yield BagMessage(connection.topic, connection.msgtype, int(timestamp_ns), raw)
        except (ReaderError, OSError, ValueError) as err:
            raise BagError(f"bag {self.path} is corrupt or truncated: {err}") from None


class BagWriter:
    """Context manager writing a new rosbag2 bag directory.

    Args:
        path: the bag directory to create (must not exist unless ``overwrite``).
        storage: ``"mcap"`` (default) or ``"sqlite3"``.
        overwrite: remove an existing directory at ``path`` first.

    Example:
        >>> with BagWriter(tmp / "out", storage="mcap") as bag:    # doctest: +SKIP
        ...     bag.write("/depth", image_msg)                   # timestamp = header stamp
    """

    def __init__(self, path: str | Path, storage: str = "mcap", overwrite: bool = False) -> None:
        if storage not in STORAGE_FORMATS:
            raise BagError(
                f"unsupported storage {storage!r} for bag {path}; choose one of "
                f"{', '.join(STORAGE_FORMATS)}"
            )
        self.path = Path(path)
        self.storage = storage
        self.overwrite = overwrite
        self._writer: Any = None
        self._connections: dict[str, Any] = {}

    def open(self) -> BagWriter:
        """Create the bag directory and open its storage file."""
        from rosbags.rosbag2 import StoragePlugin, Writer, WriterError

        if self.path.exists():
            if not self.overwrite:
                raise BagError(
                    f"{self.path} exists already; choose a new output path or remove it"
                )
            if self.path.is_dir():
                shutil.rmtree(self.path)
            else:
                self.path.unlink()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        plugin = StoragePlugin.MCAP if self.storage == "mcap" else StoragePlugin.SQLITE3
        try:
            writer = Writer(self.path, version=_BAG_VERSION, storage_plugin=plugin)
            writer.open()
        except (WriterError, OSError) as err:
            raise BagError(f"could not create bag {self.path}: {err}") from None
        self._writer = writer
        return self

    def close(self) -> None:
        """Finish the bag (writes metadata.yaml); idempotent."""
        if self._writer is not None:
            try:
                self._writer.close()
            finally:
                self._writer = None

    def __enter__(self) -> BagWriter:
        return self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def add_topic(self, topic: str, msgtype: str) -> None:
        """Declare ``topic`` of ROS type ``msgtype``; write() declares topics on first use."""
        from rosbags.rosbag2 import WriterError

        if self._writer is None:
            raise BagError(f"bag {self.path} is not open; use `with BagWriter(path) as bag:`")
        known = self._connections.get(topic)
        if known is not None:
            if known.msgtype != msgtype:
                raise BagError(
                    f"topic {topic} of bag {self.path} already has type {known.msgtype}, "
                    f"not {msgtype}"
                )
            return
        try:
            self._connections[topic] = self._writer.add_connection(
                topic, msgtype, typestore=_typestore()
            )
        except (WriterError, KeyError) as err:
            raise BagError(
                f"cannot add topic {topic} of type {msgtype} to bag {self.path}: {err} "
                "(only ROS 2 Jazzy standard message types can be written)"
            ) from None

    def write(self, topic: str, msg: Any, timestamp_ns: int | None = None) -> None:
        """Write an rclpy message; ``timestamp_ns`` defaults to its ``header.stamp``.

        Messages without a header (e.g. ``MarkerArray``) need an explicit ``timestamp_ns``.
        """
        if timestamp_ns is None:
            header = getattr(msg, "header", None)
            if header is None:
                raise BagError(
                    f"{type(msg).__name__} on {topic} has no header; pass timestamp_ns"
                )
            timestamp_ns = stamp_to_ns(header.stamp)
        self.write_raw(topic, msgtype_of(msg), message_to_cdr(msg), timestamp_ns)

    def write_raw(self, topic: str, msgtype: str, raw: bytes, timestamp_ns: int) -> None:
        """Write an already serialized CDR payload of type ``msgtype`` at ``timestamp_ns``."""
        self.add_topic(topic, msgtype)
        self._writer.write(self._connections[topic], int(timestamp_ns), raw)
