"""Torch-free numerics shared by training and the CPU runtime (NumPy only).

* :mod:`mempose.geometry.fps`: the farthest-point-sampling index chain the exported point encoder
  takes as input; the trainer, the exporter and the runtime all compute it here.
* :mod:`mempose.geometry.umeyama`: the batched least-squares similarity fit of point correspondences
  (the ``umeyama`` pose solver).
* :mod:`mempose.geometry.pose_solver`: each object's pose from the pose head's outputs, by the model's
  pose solver (``regression`` or ``umeyama``); the runtime, the precision checks and the scripts use it.
"""
