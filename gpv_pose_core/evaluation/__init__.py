"""Evaluating models: the NOCS metrics (CAMERA25 / REAL275 protocol), dataset evaluation
(``gpv-pose eval``), result files of other methods, AP plots, and the speed benchmark
(``gpv-pose bench``).

Uses the estimator, ``model`` and ``data``; never imports ``training``.
"""
