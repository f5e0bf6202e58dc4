"""Command-line tools that drive the node: the demo (``demo``) and the node benchmark
(``node_bench``); ``bench`` joins it with the estimator benchmark for ``gpv-pose bench``.
"""
