"""MemPose: memory-augmented category-level 9-DoF object pose estimation."""
