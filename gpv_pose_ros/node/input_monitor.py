"""Arrival rates of the node's three inputs, and the lost-image check.

A camera driver publishes its ``CameraInfo`` with every depth image; the info is tiny, the
image is not. When the images are larger than the DDS transport's shared-memory segment (a
640x480 16-bit image is, with Fast DDS's defaults) they are fragmented over UDP, fragments get
lost, and whole images vanish without an error anywhere — only their rate shows it: camera
info keeps arriving, depth (or instance) images arrive at a fraction of its rate, or not at all.
:class:`InputMonitor` counts arrivals per stream over a sliding window and names that cause and
its fix. Times are ``time.monotonic()`` seconds.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

from gpv_pose_ros.node.diagnostics import window_rate_hz

__all__ = ["STREAMS", "InputMonitor", "InputProblem", "LOST_IMAGE_FIX"]

#: The monitored inputs, by the node's topic names.
STREAMS = ("depth", "instances", "camera_info")

#: What to do about lost large images (said in every lost-image warning).
LOST_IMAGE_FIX = (
    "large images are probably fragmented and lost by the DDS transport: set "
    "FASTRTPS_DEFAULT_PROFILES_FILE to the Fast DDS profile for large data "
    "(config/fastdds_large_data.xml, installed in share/gpv_pose/config/) in EVERY process of "
    "the pipeline (camera driver, segmenter and this node) and restart them"
)


@dataclass(frozen=True)
class InputProblem:
    """A problem with the inputs' rates: a warning kind and its message."""

    kind: str
    message: str


class InputMonitor:
    """Per-stream arrival counts over ``window_s`` and the lost-image check.

    Args:
        window_s: the sliding window (s).
        depth_fraction: depth images arriving at less than this fraction of the camera info's
            rate count as lost (the driver sends both at the same rate).
        min_info: camera-info messages needed in the window before anything is judged (a
            latched or sparse camera info never triggers the check).
    """

    def __init__(self, window_s: float = 5.0, depth_fraction: float = 0.9, min_info: int = 5):
        self.window_s = float(window_s)
        self.depth_fraction = float(depth_fraction)
        self.min_info = int(min_info)
        self._lock = threading.Lock()
        self._times: dict[str, deque[float]] = {s: deque() for s in STREAMS}
        self._first: dict[str, float] = {}

    def record(self, stream: str, now_s: float) -> None:
        """One message of ``stream`` (one of :data:`STREAMS`) arrived at ``now_s``."""
        with self._lock:
            self._times[stream].append(now_s)
            self._first.setdefault(stream, now_s)
            self._trim(now_s)

    def _trim(self, now_s: float) -> None:
        cutoff = now_s - self.window_s
        for q in self._times.values():
            while q and q[0] < cutoff:
                q.popleft()

    def rates_hz(self, now_s: float) -> dict[str, float]:
        """Messages per second of each stream over the window (``window_rate_hz``)."""
        with self._lock:
            self._trim(now_s)
            return {stream: window_rate_hz(len(q), self._first.get(stream), now_s, self.window_s)
                    for stream, q in self._times.items()}

    def problems(self, now_s: float) -> list[InputProblem]:
        """The lost-image problems visible now (empty when the inputs look healthy)."""
        with self._lock:
            self._trim(now_s)
            info_first = self._first.get("camera_info")
            counts = {s: len(q) for s, q in self._times.items()}
        info = counts["camera_info"]
        # Judge only a camera info that has streamed for a whole window at a useful rate.
        if info < self.min_info or info_first is None or now_s - info_first < self.window_s:
            return []
        out: list[InputProblem] = []
        info_hz = info / self.window_s
        depth_hz = counts["depth"] / self.window_s
        if counts["depth"] < self.depth_fraction * info:
            out.append(InputProblem(
                "lost_depth_images",
                f"camera info arrives at {info_hz:.1f} Hz but depth images at {depth_hz:.1f} Hz "
                f"(last {self.window_s:g} s): {LOST_IMAGE_FIX}",
            ))
        if counts["instances"] == 0:
            out.append(InputProblem(
                "lost_instance_images",
                f"camera info arrives at {info_hz:.1f} Hz but no instance image arrived in the "
                f"last {self.window_s:g} s: the segmenter is not publishing on the instances "
                f"topic (check the remapping), or {LOST_IMAGE_FIX}",
            ))
        return out
