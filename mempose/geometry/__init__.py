"""Torch-free numerics shared by training and the CPU runtime (NumPy only).

* :mod:`mempose.geometry.fps`: the farthest-point-sampling index chain the exported point encoder
  takes as input; the trainer, the exporter and the runtime all compute it here.
* :mod:`mempose.geometry.umeyama`: the batched least-squares similarity fit of point correspondences
  (the runtime's ``umeyama`` pose solver, :mod:`mempose.runtime.pose_solver`).
"""
