"""msg_adapters: ROS 2 messages <-> numpy arrays and gpv_pose_core types (no node logic)."""
