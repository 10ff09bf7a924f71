"""The root of mempose's own errors (stdlib only, a leaf: it imports nothing from mempose).

Each per-format error class (``FrameError``, ``ManifestError``, ``UsageError``, ...) derives from
:class:`MemPoseError` as well as from the built-in it always had (``ValueError`` or ``RuntimeError``), so
``except ValueError`` callers keep working and ``except MemPoseError`` catches every refusal at once.
"""
from __future__ import annotations

__all__ = ["MemPoseError"]


class MemPoseError(Exception):
    """The base of every error mempose raises on purpose; catch it to catch them all."""
