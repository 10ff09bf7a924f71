"""The MemPose network in PyTorch (training side): ``from mempose.model import MemPose``.

The names are imported on first use: importing the package itself imports no torch.
"""
from __future__ import annotations

import importlib
from typing import Any

_LAZY = {"MemPose": "mempose.model.network", "MemPoseConfig": "mempose.model.config",
         "get_preset": "mempose.model.config"}
__all__ = list(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'mempose.model' has no attribute {name!r}")
