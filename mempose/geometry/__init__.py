"""Torch-free numerics shared by training and the CPU runtime (NumPy only).

* :mod:`mempose.geometry.fps`: the farthest-point-sampling index chain the exported point encoder
  takes as input; the trainer, the exporter and the runtime all compute it here.
"""
