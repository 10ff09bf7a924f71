"""Data generation and I/O for the NOCS layout (REAL275, CAMERA25 and ``mempose-synth`` output).

* :mod:`mempose.data.shapes` builds procedural triangle meshes of the six NOCS categories in the
  NOCS canonical frame.
* :mod:`mempose.data.synth` composes table-top scenes from them, renders depth, instance masks,
  NOCS maps and colour on the CPU with open3d's ``RaycastingScene`` and writes the NOCS file layout
  (``mempose-synth``).

* :mod:`mempose.data.frames`, :mod:`mempose.data.segmentation`, :mod:`mempose.data.preprocess` and
  :mod:`mempose.data.detections` read frames and build the network's inputs, for training and the CPU
  runtime alike.

Shared constants (categories, intrinsics, defaults) come from :mod:`mempose.conventions`. Every module
here is torch-free: NumPy, OpenCV and, at render time only, open3d (tests/test_boundary.py checks it);
the torch training ``Dataset`` built on them is :mod:`mempose.train.dataset`.
"""
