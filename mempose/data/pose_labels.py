"""Checked reading of the pose annotations of the HouseCat6D and Wild6D readers, and the label schema's
poses as similarity transforms (NumPy only).

Both datasets store metric poses as a rotation, a translation and the metric box extents. The readers
turn them into mempose's ``_label.pkl`` schema (``docs/data_formats.md``, NOCS layout):
``p_cam = scales[i] * rotations[i] @ p + translations[i]`` with ``scales[i] = |extents|`` (the box
diagonal, metres) and ``sizes[i] = extents / |extents|`` (NOCS units, norm 1), the split AG-Pose's
HouseCat6D test loader makes (``gt_RTs = R * |gt_scales|``, ``gt_scales / |gt_scales|``).

Every value is checked: its shape, that it holds finite numbers, rotations orthonormal to
:data:`ROTATION_TOLERANCE`, extents positive. A rotation with determinant -1 (a reflection) is negated:
``-R`` maps the box centred at the origin onto itself, and it is what the NOCS-lineage evaluators read
from ``sR`` (they divide by ``cbrt(det(sR))``; GPV-Pose's Wild6D loader negates Wild6D's rotations
explicitly). Failures raise :class:`~mempose.data.frames.FrameError` naming the file and the field.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from mempose.data.frames import FrameError

__all__ = ["ROTATION_TOLERANCE", "label_array", "label_similarity_transforms", "metric_box_to_label", "proper_rotations"]

# A stored rotation is a float32/float64 round trip of an orthonormal matrix: 1e-3 is far above
# rounding and far below any real mistake (a scaled or sheared matrix).
ROTATION_TOLERANCE = 1e-3


def label_array(value: Any, path: Path, key: str, dtype: type, shape: tuple[int | None, ...]) -> np.ndarray:
    """``value`` as a ``dtype`` array of ``shape`` (None = any length), finite; FrameError naming ``key``.

    Integer fields must hold whole numbers (a float 2.0 is accepted, 2.5 is not).
    """
    try:
        array = np.asarray(value)
    except (ValueError, TypeError) as exc:  # ragged lists
        raise FrameError(f"{path}: {key} is not an array ({exc})") from None
    if array.dtype.kind not in "iufb":
        if array.size == 0 and shape[0] == 0:  # an empty list of an object-free frame
            return np.zeros((0, *shape[1:]), dtype=dtype)
        raise FrameError(f"{path}: {key} must hold numbers, got dtype {array.dtype}")
    if array.size == 0 and shape[0] == 0:
        return np.zeros((0, *shape[1:]), dtype=dtype)
    if array.ndim != len(shape) or any(want is not None and got != want for got, want in zip(array.shape, shape)):
        expected = "(" + ", ".join("n" if want is None else str(want) for want in shape) + ("," if len(shape) == 1 else "") + ")"
        raise FrameError(f"{path}: {key} must have shape {expected}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise FrameError(f"{path}: {key} holds NaN or infinite values")
    if np.issubdtype(dtype, np.integer):
        if array.dtype.kind == "f" and not np.all(array == np.round(array)):
            raise FrameError(f"{path}: {key} must hold integers")
        if array.size and (array.min() < np.iinfo(dtype).min or array.max() > np.iinfo(dtype).max):
            raise FrameError(f"{path}: {key} holds integers out of range")
    return array.astype(dtype)


def proper_rotations(rotations: np.ndarray, path: Path, key: str) -> np.ndarray:
    """(n, 3, 3) orthonormal matrices with determinant +1 (a reflection negated, module docstring)."""
    rotations = np.asarray(rotations, dtype=np.float64)
    gram = np.swapaxes(rotations, -1, -2) @ rotations
    error = np.abs(gram - np.eye(3)).max(axis=(-2, -1)) if len(rotations) else np.zeros(0)
    bad = np.flatnonzero(error > ROTATION_TOLERANCE)
    if bad.size:
        raise FrameError(f"{path}: {key}[{int(bad[0])}] is not a rotation (|R^T R - I| = {error[bad[0]]:.3g}, "
                         f"more than {ROTATION_TOLERANCE})")
    signs = np.sign(np.linalg.det(rotations)) if len(rotations) else np.zeros(0)
    return rotations * signs[:, None, None]


def metric_box_to_label(extents: np.ndarray, path: Path, key: str) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) metric box extents (metres) -> ``(scales (n,) = |extents|, sizes (n, 3) = extents / |extents|)``."""
    extents = np.asarray(extents, dtype=np.float64)
    bad = np.flatnonzero(np.any(extents <= 0, axis=-1)) if len(extents) else np.zeros(0, dtype=int)
    if bad.size:
        raise FrameError(f"{path}: {key}[{int(bad[0])}] = {extents[bad[0]].tolist()}: box extents must be positive")
    scales = np.linalg.norm(extents, axis=-1)
    return scales.astype(np.float32), (extents / scales[:, None]).astype(np.float32)


def label_similarity_transforms(label: dict[str, Any]) -> np.ndarray:
    """(K, 4, 4) float64 ``[[scales[i] * rotations[i], translations[i]], [0, 0, 0, 1]]`` of a label in the
    ``_label.pkl`` schema: the ``gt_RTs`` the NOCS evaluator reads (it takes the scale back out as
    ``cbrt(det(sR))``)."""
    rotations = np.asarray(label["rotations"], dtype=np.float64).reshape(-1, 3, 3)
    scales = np.asarray(label["scales"], dtype=np.float64).reshape(-1)
    rts = np.tile(np.eye(4), (len(scales), 1, 1))
    rts[:, :3, :3] = rotations * scales[:, None, None]
    rts[:, :3, 3] = np.asarray(label["translations"], dtype=np.float64).reshape(-1, 3)
    return rts
