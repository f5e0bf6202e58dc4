"""gpv_pose_ros: the rclpy node, bag replay, synthetic bags, the demo and the `gpv-pose` CLI.

Importing this package does not import rclpy; the modules that need it import it themselves.
"""
