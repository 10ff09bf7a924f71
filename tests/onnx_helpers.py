"""The ``torch.onnx.export`` + onnxruntime session steps that the per-module ONNX parity tests share."""
from __future__ import annotations

import io
import warnings

import onnxruntime as ort
import torch

from mempose.runtime.ort_env import open_session


def export_onnx(module: torch.nn.Module, args: tuple, input_names, output_names,
                dynamic_axes: dict | None = None, opset: int = 17) -> bytes:
    """``module`` traced at ``args`` (TorchScript exporter) as serialized ONNX bytes.

    ``dynamic_axes`` defaults to axis 0 named ``batch`` on every input and output, so that a test can
    run the graph at another batch size than the one it was exported at.
    """
    names = [*input_names, *output_names]
    if dynamic_axes is None:
        dynamic_axes = {name: {0: "batch"} for name in names}
    buffer = io.BytesIO()
    with warnings.catch_warnings():  # tracer warnings about Python control flow on shapes
        warnings.simplefilter("ignore")
        torch.onnx.export(module, args, buffer, dynamo=False, opset_version=opset,
                          input_names=list(input_names), output_names=list(output_names),
                          dynamic_axes=dynamic_axes)
    return buffer.getvalue()


def export_and_open(module: torch.nn.Module, args: tuple, input_names, output_names,
                    dynamic_axes: dict | None = None, opset: int = 17) -> ort.InferenceSession:
    """``export_onnx`` opened as a CPU session the way the runtime opens its graphs."""
    return open_session(export_onnx(module, args, input_names, output_names, dynamic_axes, opset))
