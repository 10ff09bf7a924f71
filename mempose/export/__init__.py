"""``mempose-export``: checkpoint -> encoder / memory_read / pose_head ONNX graphs, bank, manifest."""
