"""The MemPose network in PyTorch (training side)."""
