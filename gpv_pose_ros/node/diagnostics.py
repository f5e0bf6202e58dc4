"""The node's statistics (rates, drops, latency, warnings) and their ``/diagnostics`` message.

``NodeStats`` is thread-safe: the subscription callbacks record inputs, the worker records
processed frames and warnings, a timer turns a snapshot into a ``DiagnosticArray``.
Times are ``time.monotonic()`` seconds unless a name says otherwise.
"""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "NodeStats",
    "StatsSnapshot",
    "WarningThrottle",
    "snapshot_to_diagnostics",
    "window_rate_hz",
]


def window_rate_hz(count: int, first_s: float | None, now_s: float, window_s: float) -> float:
    """Events per second: ``count`` events in the last ``window_s`` seconds, divided by the
    window, or by the time since the first event ever (``first_s``, at least 1 s) while that is
    shorter, so a stream that started 2 s ago at 10 Hz reads 10 Hz, not 4."""
    if first_s is None:
        return count / window_s
    return count / min(window_s, max(now_s - first_s, 1.0))


class WarningThrottle:
    """Allows each kind of warning at most once per ``period_s`` seconds (per kind, not global)."""

    def __init__(self, period_s: float) -> None:
        self.period_s = float(period_s)
        self._last: dict[str, float] = {}
        self._lock = threading.Lock()

    def allow(self, kind: str, now_s: float | None = None) -> bool:
        """True if a warning of ``kind`` may be logged now (and remember that it was)."""
        now = time.monotonic() if now_s is None else now_s
        with self._lock:
            last = self._last.get(kind)
            if last is not None and now - last < self.period_s:
                return False
            self._last[kind] = now
            return True


@dataclass(frozen=True)
class StatsSnapshot:
    """A consistent copy of the statistics (rates in Hz over the window, see
    :func:`window_rate_hz`; latencies in ms)."""

    window_s: float
    input_rate_hz: float
    processed_rate_hz: float
    frames_in: int
    frames_processed: int
    frames_dropped_stale: int
    frames_failed: int
    messages_rejected: int
    latency_p50_ms: float
    latency_p95_ms: float
    stamp_age_p50_ms: float
    stamp_age_p95_ms: float
    estimator_p50_ms: float
    estimator_p95_ms: float
    objects_per_frame: float
    objects_skipped: int
    warning_counts: dict[str, int]
    last_warnings: dict[str, str]
    recent_warning_kinds: tuple[str, ...]


class NodeStats:
    """Counters and sliding windows of the node.

    Args:
        window_s: rates and "recent warnings" are computed over this many seconds.
        history: number of processed frames kept for the latency percentiles.
    """

    def __init__(self, window_s: float = 5.0, history: int = 500) -> None:
        self.window_s = float(window_s)
        self._lock = threading.Lock()
        self._inputs: deque[float] = deque()
        self._processed: deque[float] = deque()
        self._latency_s: deque[float] = deque(maxlen=history)
        self._stamp_age_s: deque[float] = deque(maxlen=history)
        self._estimator_ms: deque[float] = deque(maxlen=history)
        self._objects: deque[int] = deque(maxlen=history)
        self._warning_times: deque[tuple[float, str]] = deque()
        self._first_input_s: float | None = None
        self._first_processed_s: float | None = None
        self.frames_in = 0
        self.frames_processed = 0
        self.frames_dropped_stale = 0
        self.frames_failed = 0
        self.messages_rejected = 0
        self.objects_skipped = 0
        self._warning_counts: Counter[str] = Counter()
        self._last_warnings: dict[str, str] = {}

    def _trim(self, now: float) -> None:
        cutoff = now - self.window_s
        for q in (self._inputs, self._processed):
            while q and q[0] < cutoff:
                q.popleft()
        while self._warning_times and self._warning_times[0][0] < cutoff:
            self._warning_times.popleft()

    def record_input(self, now_s: float | None = None) -> None:
        """A synchronised frame arrived (before the mailbox)."""
        now = time.monotonic() if now_s is None else now_s
        with self._lock:
            self.frames_in += 1
            if self._first_input_s is None:
                self._first_input_s = now
            self._inputs.append(now)
            self._trim(now)

    def record_dropped_stale(self, count: int = 1) -> None:
        """Frames replaced in the mailbox before the worker took them."""
        with self._lock:
            self.frames_dropped_stale += count

    def record_rejected(self, count: int = 1) -> None:
        """Messages the synchroniser refused (duplicate or old stamps, no camera info)."""
        with self._lock:
            self.messages_rejected += count

    def record_processed(
        self,
        latency_s: float,
        num_objects: int,
        num_skipped: int = 0,
        stamp_age_s: float | None = None,
        now_s: float | None = None,
        estimator_ms: float | None = None,
    ) -> None:
        """A frame was processed and published.

        Args:
            latency_s: from the arrival of the frame's last message to publishing its outputs.
            stamp_age_s: from the header stamp to publishing (needs synchronised clocks).
            estimator_ms: time spent in the estimator (the rest of the latency is the node's).
        """
        now = time.monotonic() if now_s is None else now_s
        with self._lock:
            self.frames_processed += 1
            if self._first_processed_s is None:
                self._first_processed_s = now
            self._processed.append(now)
            self._latency_s.append(float(latency_s))
            if stamp_age_s is not None:
                self._stamp_age_s.append(float(stamp_age_s))
            if estimator_ms is not None:
                self._estimator_ms.append(float(estimator_ms))
            self._objects.append(int(num_objects))
            self.objects_skipped += int(num_skipped)
            self._trim(now)

    def record_failed(self) -> None:
        """A frame that could not be processed at all (bad message, estimator input error)."""
        with self._lock:
            self.frames_failed += 1

    def record_warning(self, kind: str, message: str, now_s: float | None = None) -> None:
        """Count a warning of ``kind`` and keep its latest text."""
        now = time.monotonic() if now_s is None else now_s
        with self._lock:
            self._warning_counts[kind] += 1
            self._last_warnings[kind] = message
            self._warning_times.append((now, kind))
            self._trim(now)

    def snapshot(self, now_s: float | None = None) -> StatsSnapshot:
        """A consistent copy of everything, rates over the last ``window_s`` seconds."""
        now = time.monotonic() if now_s is None else now_s
        with self._lock:
            self._trim(now)
            lat = np.asarray(self._latency_s, dtype=np.float64) * 1e3
            age = np.asarray(self._stamp_age_s, dtype=np.float64) * 1e3
            est = np.asarray(self._estimator_ms, dtype=np.float64)

            def pct(a: np.ndarray, q: float) -> float:
                return float(np.percentile(a, q)) if a.size else float("nan")

            return StatsSnapshot(
                window_s=self.window_s,
                input_rate_hz=window_rate_hz(
                    len(self._inputs), self._first_input_s, now, self.window_s),
                processed_rate_hz=window_rate_hz(
                    len(self._processed), self._first_processed_s, now, self.window_s),
                frames_in=self.frames_in,
                frames_processed=self.frames_processed,
                frames_dropped_stale=self.frames_dropped_stale,
                frames_failed=self.frames_failed,
                messages_rejected=self.messages_rejected,
                latency_p50_ms=pct(lat, 50),
                latency_p95_ms=pct(lat, 95),
                stamp_age_p50_ms=pct(age, 50),
                stamp_age_p95_ms=pct(age, 95),
                estimator_p50_ms=pct(est, 50),
                estimator_p95_ms=pct(est, 95),
                objects_per_frame=float(np.mean(self._objects)) if self._objects else 0.0,
                objects_skipped=self.objects_skipped,
                warning_counts=dict(self._warning_counts),
                last_warnings=dict(self._last_warnings),
                recent_warning_kinds=tuple(sorted({k for _, k in self._warning_times})),
            )


def snapshot_to_diagnostics(
    snap: StatsSnapshot,
    stamp: Any,
    node_name: str,
    hardware_id: str,
    extra_values: Mapping[str, str] | None = None,
) -> Any:
    """Build a ``diagnostic_msgs/DiagnosticArray`` with one status for the node.

    Level: WARN while any warning happened in the last window, else OK. Keys (values as
    strings): input_rate_hz, processed_rate_hz, frames_in, frames_processed,
    frames_dropped_stale, frames_failed, messages_rejected, latency_p50_ms, latency_p95_ms,
    stamp_age_p50_ms, stamp_age_p95_ms, estimator_p50_ms, estimator_p95_ms, objects_per_frame,
    objects_skipped, then
    ``warnings/<kind>`` = count and ``last_warning/<kind>`` = its latest text, then
    ``extra_values`` (the node adds ``messages_unmatched``: images dropped by the synchroniser
    without a partner).
    """
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    status = DiagnosticStatus()
    status.name = f"{node_name}: pose estimation"
    status.hardware_id = hardware_id
    if snap.recent_warning_kinds:
        status.level = DiagnosticStatus.WARN
        status.message = "warnings: " + ", ".join(snap.recent_warning_kinds)
    else:
        status.level = DiagnosticStatus.OK
        status.message = (
            f"{snap.processed_rate_hz:.1f} Hz processed of {snap.input_rate_hz:.1f} Hz in"
        )
    values = {
        "input_rate_hz": f"{snap.input_rate_hz:.2f}",
        "processed_rate_hz": f"{snap.processed_rate_hz:.2f}",
        "frames_in": str(snap.frames_in),
        "frames_processed": str(snap.frames_processed),
        "frames_dropped_stale": str(snap.frames_dropped_stale),
        "frames_failed": str(snap.frames_failed),
        "messages_rejected": str(snap.messages_rejected),
        "latency_p50_ms": f"{snap.latency_p50_ms:.1f}",
        "latency_p95_ms": f"{snap.latency_p95_ms:.1f}",
        "stamp_age_p50_ms": f"{snap.stamp_age_p50_ms:.1f}",
        "stamp_age_p95_ms": f"{snap.stamp_age_p95_ms:.1f}",
        "estimator_p50_ms": f"{snap.estimator_p50_ms:.1f}",
        "estimator_p95_ms": f"{snap.estimator_p95_ms:.1f}",
        "objects_per_frame": f"{snap.objects_per_frame:.2f}",
        "objects_skipped": str(snap.objects_skipped),
    }
    for kind, count in sorted(snap.warning_counts.items()):
        values[f"warnings/{kind}"] = str(count)
    for kind, text in sorted(snap.last_warnings.items()):
        values[f"last_warning/{kind}"] = text
    values.update(extra_values or {})
    status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
    msg = DiagnosticArray()
    msg.header.stamp = stamp
    msg.status = [status]
    return msg
