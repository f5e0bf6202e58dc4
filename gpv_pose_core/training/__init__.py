"""Training the network: losses and their targets, box planes, symmetry, augmentation, the
optimiser and schedule, the configuration, training batches and the loop (``gpv-pose train``).

Uses ``model``, ``data`` and (for validation during a run) ``evaluation``; nothing else in the
package imports ``training``.
"""
