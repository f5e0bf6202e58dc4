"""Rosbag2 files: reading and writing them (``bag_io``, via ``rosbags``), synthetic camera bags
(``synth_bag``), and replaying a bag through the estimator offline or into a live node
(``replay``, ``replay_live``, ``replay_records``, ``replay_errors``).
"""
