"""The ``ckpt.pt`` format: one torch pickle holding everything needed to rebuild a MemPose model.

Layout (format version 1)::

    {
      "format": "mempose-checkpoint",
      "format_version": 1,
      "config": MemPoseConfig.to_dict(),
      "categories": ["bottle", ...],            # index = category id used by the network
      "state_dict": {...},                      # weights + memory buffers (bank, fill, fifo_ptr)
      "train_meta": {...},                      # free-form: iteration, seed, command, losses, versions
      "extra": {...},                           # optimizer / scheduler / RNG state for resume (optional)
    }

Writes are atomic (temporary file in the same directory, fsync, rename) so an interrupted save never
leaves a truncated checkpoint under the final name.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from mempose.atomic import atomic_write

CHECKPOINT_FORMAT = "mempose-checkpoint"
CHECKPOINT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint file is missing, unreadable, or not a MemPose checkpoint we can read."""


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> None:
    """``torch.save`` through :func:`mempose.atomic.atomic_write` (temporary file, fsync, rename)."""
    atomic_write(path, lambda handle: torch.save(obj, handle))


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Load and validate a checkpoint dict (on CPU). Raises :class:`CheckpointError` with the reason."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file not found")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for truncated / foreign files
        raise CheckpointError(f"{path}: not a readable torch checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a MemPose checkpoint (missing format tag {CHECKPOINT_FORMAT!r})")
    version = payload.get("format_version")
    if version != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint format version {version!r} is not supported by this mempose "
            f"(it reads version {CHECKPOINT_VERSION}); re-export it with a matching mempose release"
        )
    for key in ("config", "categories", "state_dict"):
        if key not in payload:
            raise CheckpointError(f"{path}: checkpoint lacks the {key!r} entry")
    return payload


def make_checkpoint(
    config: dict[str, Any],
    categories: list[str],
    state_dict: dict[str, torch.Tensor],
    train_meta: dict[str, Any] | None = None,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    return {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "config": config,
        "categories": list(categories),
        "state_dict": state_dict,
        "train_meta": dict(train_meta or {}),
        "extra": dict(extra or {}),
    }
