"""MemPose: memory-augmented category-level 9-DoF object pose estimation.

The public API is small and torch-free (names are imported on first use, so ``import mempose`` stays
cheap and never imports torch)::

    from mempose import Predictor          # poses from RGB-D arrays (mempose.runtime.predictor)
    from mempose import PoseSession        # the three graphs + memory bank on preprocessed batches
    from mempose import Intrinsics, ObjectPose, InstanceMask

Training users import the network explicitly: ``from mempose.model import MemPose``.
"""
from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_LAZY = {
    "Predictor": "mempose.runtime.predictor",
    "ObjectPose": "mempose.runtime.predictor",
    "InstanceMask": "mempose.runtime.predictor",
    "PoseSession": "mempose.runtime.session",
    "Intrinsics": "mempose.conventions",
}
__all__ = ["__version__", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'mempose' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
