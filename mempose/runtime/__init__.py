"""CPU deployment runtime: onnxruntime, NumPy, OpenCV and open3d only (never torch)."""
