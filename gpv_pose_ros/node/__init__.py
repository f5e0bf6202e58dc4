"""The ROS 2 node (``pose_node``, console script ``gpv-pose-node``) and its parts: parameters
(``params``), the input synchroniser (``sync``), the worker plan and output order (``workers``)
and diagnostics (``diagnostics``).

Importing this package imports nothing; ``pose_node`` imports rclpy and the estimator.
"""
