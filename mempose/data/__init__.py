"""Data generation and I/O for the NOCS layout (REAL275, CAMERA25 and ``mempose-synth`` output).

* :mod:`mempose.data.shapes` builds procedural triangle meshes of the six NOCS categories in the
  NOCS canonical frame.
* :mod:`mempose.data.synth` composes table-top scenes from them, renders depth, instance masks,
  NOCS maps and colour on the CPU with open3d's ``RaycastingScene`` and writes the NOCS file layout
  (``mempose-synth``).

These modules use NumPy, OpenCV and open3d only; nothing in this package imports torch.
"""
