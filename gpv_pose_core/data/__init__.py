"""Datasets: the NOCS CAMERA25 / REAL275 reader (``nocs``) and the synthetic table-top
generator that writes the same layout (``synth/``, ``gpv-pose synth``).

Never imports ``training`` or ``evaluation``.
"""
