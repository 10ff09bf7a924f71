"""MemPose: memory-augmented category-level 9-DoF object pose estimation."""

__version__ = "0.1.0"
