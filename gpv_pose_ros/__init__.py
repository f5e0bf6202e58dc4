"""gpv_pose_ros: the rclpy node, bag replay, synthetic bags, the demo and the `gpv-pose` CLI.

Importing this package does not import rclpy; the modules that need it import it themselves.

OpenMP's wait policy decides what torch's worker threads do between parallel regions:
libgomp's default spins about 2 ms, ``ACTIVE`` for ever (while the cores were shared that ran
our node 5x slower on 2 cores), ``PASSIVE`` sleeps at once, and then each of a frame's few
hundred parallel regions pays a wake-up (~80 us here, against ~11 us when the worker spins).
So the tools default to a short bounded spin, ``GOMP_SPINCOUNT=30000`` (about 0.5 ms here; with
more threads than cores libgomp lowers it to 100 spins by itself). It only takes effect when set
before torch is imported, which is the case for the console scripts; an explicit
``OMP_WAIT_POLICY`` or ``GOMP_SPINCOUNT`` in the environment wins.
"""

import os as _os

#: The tools' default spin of torch's OpenMP workers (libgomp spin iterations, ~0.5 ms here).
DEFAULT_GOMP_SPINCOUNT = "30000"

if "OMP_WAIT_POLICY" not in _os.environ and "GOMP_SPINCOUNT" not in _os.environ:
    _os.environ["GOMP_SPINCOUNT"] = DEFAULT_GOMP_SPINCOUNT
