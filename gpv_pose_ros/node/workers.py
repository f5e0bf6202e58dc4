"""How many frames the node estimates at once, and the gate that keeps its outputs in order.

One frame on all cores (``workers: 1``, the default) or several frames at once, one worker
thread each with a share of torch's threads (``workers: 2`` ...). Standalone, two frames at once
keep 2 cores busier: a frame is a few hundred short parallel regions, and whenever another
thread takes a core for a moment the region's other thread waits. Measured on a 2-core Intel
Xeon capped at AVX2 (``GPV_POSE_ISA=avx2``, ``fast`` model, int8, 5 objects), estimator alone:
one worker with 2 torch threads 18.8-19.8 frames/s (p50 47 ms per frame), two workers with one
thread each 25.5-27.3 frames/s (p50 69-73 ms). In the node over DDS on the same machine, with
the benchmark's client on the same 2 cores (``gpv-pose bench --node --node-workers N``, 30 Hz):
one worker 15.7 / 18.5 frames/s, p95 112 / 93 ms; two workers 16.7 / 19.0 frames/s, p95 167 /
153 ms: a little more throughput for much more latency, so the default stays one worker.

With several workers a frame that started later can finish first; the older result is then
dropped (``OrderedGate``) so that every output topic only moves forward in time.
"""

from __future__ import annotations

import threading
from typing import NamedTuple

__all__ = ["MAX_WORKERS", "WorkerPlan", "plan_workers", "OrderedGate"]

#: More workers than this only add memory and latency on the CPUs this node targets.
MAX_WORKERS = 8


class WorkerPlan(NamedTuple):
    """``workers`` frames at once, each computed with ``threads`` torch threads."""

    workers: int
    threads: int

    def describe(self) -> str:
        workers = "worker" if self.workers == 1 else "workers"
        threads = "thread" if self.threads == 1 else "threads"
        return f"{self.workers} {workers} x {self.threads} torch {threads}"


def plan_workers(workers: int, threads_per_worker: int, available_threads: int) -> WorkerPlan:
    """The node's worker plan from its ``workers`` and ``threads_per_worker`` parameters.

    Args:
        workers: frames at once, 1 .. ``MAX_WORKERS``.
        threads_per_worker: torch threads of each worker; 0 = ``available_threads // workers``
            (at least 1).
        available_threads: torch's thread count before the node sets one (its default: the
            usable cores, or ``OMP_NUM_THREADS``).

    Raises:
        ValueError: a value out of range.
    """
    if workers < 1 or workers > MAX_WORKERS:
        raise ValueError(f"workers={workers} must be 1 .. {MAX_WORKERS}")
    if threads_per_worker < 0:
        raise ValueError(f"threads_per_worker={threads_per_worker} must be >= 0 (0 = auto)")
    threads = threads_per_worker or max(1, int(available_threads) // workers)
    return WorkerPlan(workers, threads)


class OrderedGate:
    """Lets a result through only if its stamp is newer than every result let through before.

    ``admit`` is atomic: hold the returned decision's publication under ``lock`` (the same
    lock) so that two workers' outputs never interleave on the topics. When the input's time
    jumps back (a bag replayed again), ``start_over`` begins a new ``generation``: results of
    frames taken before it are refused, later ones compared among themselves only.
    """

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self._last_ns: int | None = None
        self.generation = 0
        self.refused = 0

    def admit(self, stamp_ns: int, generation: int = 0) -> bool:
        """True (and remembered) if ``stamp_ns`` is newer than the last admitted stamp and the
        frame belongs to the current generation; the caller must hold ``lock``."""
        if generation != self.generation or (
                self._last_ns is not None and stamp_ns <= self._last_ns):
            self.refused += 1
            return False
        self._last_ns = stamp_ns
        return True

    def start_over(self) -> None:
        """A new generation (the caller must hold ``lock``): forget the last stamp."""
        self.generation += 1
        self._last_ns = None
