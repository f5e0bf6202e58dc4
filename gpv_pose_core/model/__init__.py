"""The GPV-Pose network: its architecture, the fast inference path, checkpoints and the
packaged weights.

- ``network``: :class:`GPVNet` (the authors' layout and state-dict keys), ``forward`` (the full
  network) and ``forward_pose`` (the fast inference path, in ``fast_path``: fused weights,
  native kernels, precisions); ``outputs``: sizes, output types, input checks.
- ``ops/``: the 3D-GCN operations: torch references, native C kernels and their dispatch.
- ``checkpoints``: safetensors / authors' ``.pth`` loading and saving, metadata.
- ``hardware``: what the CPU offers (flags, AMX, bf16) and process tuning for inference.
- ``weights/``: the packaged model files (data).

Imports nothing of ``training``, ``data`` or ``evaluation``.
"""
