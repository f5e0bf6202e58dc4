"""3D-GCN operations (Lin et al., CVPR 2020) as GPV-Pose uses them, with their native kernels.

- ``reference``: the torch reference of each distance and row operation.
- ``gcn3d``: neighbourhoods, gathers, pooling draws and the layers (``SurfaceConv``,
  ``GraphConv``, ``GraphPool``) in the authors' formulation.
- ``gcn3d_kernels``: the fused native row kernels (C, ``native/``), compiled on first use, and
  the dispatch to ``reference`` wherever they do not apply.
- ``neighbor_max``: the neighbour maximum (and its sum over the supports) with a winners-only
  backward pass (training).
- ``batch_norm_relu``: ``ReLU(BatchNorm1d)`` over rows, fused natively while training.
- ``row_pair_sum``: two table rows summed per output row (the heads' factored first layer).
- ``isa``: the instruction-set levels and the choice among them at run time.
"""
