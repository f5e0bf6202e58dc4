"""Approximate time synchronisation of depth, labels and camera info, and a one-slot mailbox.

Pure Python (no ROS graph), so it is unit-tested by feeding stamped items. The node feeds it
from its subscription callbacks and hands each synchronised frame to its worker thread through
``LatestMailbox``, which keeps only the newest frame (stale frames are dropped and counted).

Matching rule (a simplified ``message_filters.ApproximateTimeSynchronizer`` for two streams):
when a depth (or label) message arrives, the label (or depth) message in the small waiting queue
with the closest stamp within ``slop_s`` is its partner; the pair is emitted and every waiting
message of either stream older than the pair is dropped (counted as unmatched). Unmatched
messages wait in a queue of ``queue_size`` per stream (the oldest is dropped on overflow).
Camera info may be latched or sparse: the latest one per ``frame_id`` is kept and a pair uses
the one whose ``frame_id`` equals the depth image's. Per stream, a stamp equal to the previous
one is rejected as a duplicate and an older one as out of order, unless it is older by more
than ``jump_back_s`` (2 s): then the stream's time jumped back (a replayed bag started over, a
simulator or clock was reset) and the synchroniser starts over from that message (waiting
messages dropped as unmatched, camera info kept), reported once as ``time_jump_back``.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

__all__ = [
    "Stamped",
    "SyncedFrame",
    "SyncProblem",
    "SyncResult",
    "FrameSynchronizer",
    "LatestMailbox",
]

T = TypeVar("T")


@dataclass(frozen=True)
class Stamped:
    """A message with its header stamp (integer nanoseconds) and frame id."""

    stamp_ns: int
    frame_id: str
    msg: Any


@dataclass(frozen=True)
class SyncedFrame:
    """A depth image, its label image and the camera info that goes with the depth image."""

    depth: Stamped
    labels: Stamped
    camera_info: Stamped


@dataclass(frozen=True)
class SyncProblem:
    """Why a message or a pair was not used.

    ``kind`` is one of ``"duplicate_stamp"``, ``"out_of_order"``, ``"time_jump_back"`` (the
    message was used: pairing started over), ``"missing_camera_info"``, ``"unmatched"``;
    ``message`` says it in words (names the stream and the stamps).
    """

    kind: str
    message: str


@dataclass
class SyncResult:
    """The outcome of adding one message: at most one frame, and any problems."""

    frame: SyncedFrame | None = None
    problems: list[SyncProblem] = field(default_factory=list)


def _fmt(stamp_ns: int) -> str:
    return f"{stamp_ns // 1_000_000_000}.{stamp_ns % 1_000_000_000:09d}"


class FrameSynchronizer:
    """Pairs depth and label messages by stamp and attaches the matching camera info.

    Not thread-safe: call it from one thread (or under a lock).

    Args:
        slop_s: largest stamp difference (seconds) between a depth and a label image of a pair.
        queue_size: messages per stream that wait for a partner.
        jump_back_s: a stamp older than its stream's previous one by more than this (seconds)
            starts the synchroniser over instead of being rejected (module docstring).
    """

    MAX_CAMERA_FRAMES = 16

    def __init__(self, slop_s: float = 0.02, queue_size: int = 5,
                 jump_back_s: float = 2.0) -> None:
        if not slop_s >= 0:
            raise ValueError(f"slop_s must be >= 0 seconds, got {slop_s!r}")
        if int(queue_size) < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size!r}")
        if not jump_back_s > 0:
            raise ValueError(f"jump_back_s must be > 0 seconds, got {jump_back_s!r}")
        self.jump_back_ns = int(round(jump_back_s * 1e9))
        self.restarts = 0  # times the stamps jumped back and pairing started over
        self.slop_ns = int(round(slop_s * 1e9))
        self.queue_size = int(queue_size)
        self._queues: dict[str, deque[Stamped]] = {"depth": deque(), "labels": deque()}
        self._last_stamp: dict[str, int | None] = {"depth": None, "labels": None}
        self._camera_info: dict[str, Stamped] = {}
        self.unmatched = 0  # messages dropped without a partner
        self.emitted = 0

    def add_camera_info(self, stamp_ns: int, frame_id: str, msg: Any) -> SyncResult:
        """Keep ``msg`` as the latest camera info of ``frame_id``.

        At most ``MAX_CAMERA_FRAMES`` frame ids are remembered (the least recently updated one
        is forgotten first), so a publisher that changes frame ids cannot grow memory.
        """
        self._camera_info.pop(frame_id, None)
        self._camera_info[frame_id] = Stamped(int(stamp_ns), frame_id, msg)
        while len(self._camera_info) > self.MAX_CAMERA_FRAMES:
            del self._camera_info[next(iter(self._camera_info))]
        return SyncResult()

    def add_depth(self, stamp_ns: int, frame_id: str, msg: Any) -> SyncResult:
        """Add a depth image; returns the frame it completes, if any."""
        return self._add("depth", "labels", Stamped(int(stamp_ns), frame_id, msg))

    def add_labels(self, stamp_ns: int, frame_id: str, msg: Any) -> SyncResult:
        """Add a label image; returns the frame it completes, if any."""
        return self._add("labels", "depth", Stamped(int(stamp_ns), frame_id, msg))

    def _add(self, stream: str, other: str, item: Stamped) -> SyncResult:
        result = SyncResult()
        last = self._last_stamp[stream]
        if last is not None and last - item.stamp_ns > self.jump_back_ns:
            result.problems.append(SyncProblem(
                "time_jump_back",
                f"{stream} stamps jumped back {(last - item.stamp_ns) / 1e9:.1f} s (from "
                f"{_fmt(last)} to {_fmt(item.stamp_ns)}): a replayed bag started over or a "
                "clock was reset; pairing starts over",
            ))
            self._start_over()
            last = None
        if last is not None and item.stamp_ns <= last:
            kind = "duplicate_stamp" if item.stamp_ns == last else "out_of_order"
            what = "the same stamp as" if item.stamp_ns == last else "a stamp older than"
            result.problems.append(SyncProblem(
                kind,
                f"{stream} message at {_fmt(item.stamp_ns)} has {what} the previous one "
                f"({_fmt(last)}); ignored",
            ))
            return result
        self._last_stamp[stream] = item.stamp_ns

        waiting = self._queues[other]
        best = None
        best_dt = None
        for candidate in waiting:
            dt = abs(candidate.stamp_ns - item.stamp_ns)
            if dt <= self.slop_ns and (best_dt is None or dt < best_dt):
                best, best_dt = candidate, dt
        if best is None:
            own = self._queues[stream]
            own.append(item)
            while len(own) > self.queue_size:
                own.popleft()
                self.unmatched += 1
            return result

        # Drop everything at or before the pair in both queues.
        pair_stamp = max(item.stamp_ns, best.stamp_ns)
        for name in (stream, other):
            queue = self._queues[name]
            kept = deque(m for m in queue if m.stamp_ns > pair_stamp)
            self.unmatched += len(queue) - len(kept) - (1 if name == other else 0)
            self._queues[name] = kept

        depth, labels = (item, best) if stream == "depth" else (best, item)
        info = self._camera_info.get(depth.frame_id)
        if info is None:
            known = sorted(self._camera_info)
            detail = (
                f"camera info was received only for frames {known}"
                if known else "no camera info has been received yet"
            )
            result.problems.append(SyncProblem(
                "missing_camera_info",
                f"depth frame {depth.frame_id!r} at {_fmt(depth.stamp_ns)} has no camera info "
                f"({detail}); publish CameraInfo with the depth image's frame_id",
            ))
            return result
        self.emitted += 1
        result.frame = SyncedFrame(depth=depth, labels=labels, camera_info=info)
        return result

    def _start_over(self) -> None:
        """Forget both streams' waiting messages (counted unmatched) and last stamps."""
        for name, queue in self._queues.items():
            self.unmatched += len(queue)
            self._queues[name] = deque()
            self._last_stamp[name] = None
        self.restarts += 1


class LatestMailbox(Generic[T]):
    """A thread-safe one-slot mailbox: ``put`` replaces an unread item, ``get`` waits for one.

    ``dropped`` counts the items replaced before anyone read them.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: T | None = None
        self._has_item = False
        self._closed = False
        self.dropped = 0

    def put(self, item: T) -> bool:
        """Store ``item``; returns True if it replaced an unread item (which is then dropped)."""
        with self._cond:
            replaced = self._has_item
            if replaced:
                self.dropped += 1
            self._item, self._has_item = item, True
            self._cond.notify()
            return replaced

    def get(self, timeout_s: float | None = None) -> T | None:
        """Take the item, waiting up to ``timeout_s`` seconds; None on timeout or when closed."""
        with self._cond:
            if not self._has_item and not self._closed:
                self._cond.wait(timeout_s)
            if not self._has_item:
                return None
            item, self._item, self._has_item = self._item, None, False
            return item

    def close(self) -> None:
        """Wake every waiting ``get``; later gets return the remaining item, then None."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed
