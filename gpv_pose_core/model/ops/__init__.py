"""3D-GCN operations (Lin et al., CVPR 2020) as GPV-Pose uses them, with their native kernels.

- ``reference``: the torch reference of each distance and row operation.
- ``gcn3d``: neighbourhoods, gathers, pooling draws and the layers (``SurfaceConv``,
  ``GraphConv``, ``GraphPool``) in the authors' formulation.
- ``gcn3d_kernels``: the fused native row kernels (C, ``native/``), compiled on first use, and
  the dispatch to ``reference`` wherever they do not apply.
- ``neighbor_max``: the neighbour maximum with a winners-only backward pass (training).
"""
