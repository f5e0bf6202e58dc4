"""gpv_pose_ros: the rclpy node, bag replay, synthetic bags, the demo and the `gpv-pose` CLI.

Importing this package does not import rclpy; the modules that need it import it themselves.

OpenMP's default busy-waiting makes torch's CPU threads spin while the cores are shared (a robot
runs other processes; a 2-core machine ran 5x slower with it in our node benchmark), so the
tools default ``OMP_WAIT_POLICY`` to ``PASSIVE``. It only takes effect when set before torch is
imported, which is the case for the console scripts; an explicit setting in the environment wins.
"""

import os as _os

_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
