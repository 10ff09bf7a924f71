"""Instance masks from any segmenter: per-frame detections in the COCO results style (NumPy only).

Most segmenters (Detectron2, MMDetection, YOLO's segment mode, SAM pipelines, Mask R-CNN ports) can
write their output as COCO "results" records. ``mempose-run --detections DIR`` reads one JSON file per
frame, ``DIR/<frame>.json`` (the frame's name: the NOCS stem such as ``scene_1/0000`` or the simple
layout's file stem), holding a list of records (or ``{"detections": [...]}``)::

    [{"category": "mug", "score": 0.97,
      "segmentation": {"size": [480, 640], "counts": "Yc`61O..."}},          # COCO RLE (compressed)
     {"category_id": 2, "score": 0.88,
      "segmentation": [[x1, y1, x2, y2, ...], ...]}]                        # polygons in pixels

* ``category`` (or ``category_name``) is the category name. A record with ``category_id`` instead needs
  ``DIR/categories.json`` (``{"2": "bowl"}`` or COCO's ``[{"id": 2, "name": "bowl"}]``) to name it.
* ``segmentation``: COCO RLE with ``counts`` as the compressed string or a list of run lengths
  (uncompressed RLE), column-major like pycocotools; or a list of polygons ``[x1, y1, x2, y2, ...]`` in
  pixel coordinates (rasterised as pycocotools ``frPyObjects`` does, their union is the mask).
* ``score`` defaults to 1.0; ``bbox`` (COCO ``[x, y, w, h]``) is ignored: the box comes from the mask.

Every malformed file raises :class:`DetectionError` naming the file, the record and the reason.
"""
from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mempose.errors import MemPoseError

__all__ = [
    "Detection",
    "DetectionError",
    "decode_rle",
    "encode_rle",
    "polygon_mask",
    "read_category_names",
    "read_detections",
]

MAX_DETECTION_FILE_BYTES = 256 << 20  # a frame's detections; larger is not a segmenter's output


class DetectionError(ValueError, MemPoseError):
    """A detections file cannot be used; the message names the file and the reason."""


@dataclass(frozen=True)
class Detection:
    """One detected instance: (H, W) bool mask, category name, score."""

    mask: np.ndarray
    category: str
    score: float


# ------------------------------------------------------------------------------------------ RLE
def _counts_from_string(text: str) -> list[int]:
    """pycocotools' compressed counts: 5-bit groups (LEB128-like, 0x20 = more, 0x10 = sign), chars + 48,
    and from the fourth count on the value is stored as the difference to the count two before."""
    counts: list[int] = []
    position = 0
    while position < len(text):
        value, shift, more = 0, 0, True
        while more:
            if position >= len(text):
                raise ValueError("compressed RLE ends inside a number")
            char = ord(text[position]) - 48
            if not 0 <= char < 64:
                raise ValueError(f"character {text[position]!r} is not in the compressed RLE alphabet")
            value |= (char & 0x1F) << shift
            more = bool(char & 0x20)
            position += 1
            shift += 5
            if not more and char & 0x10:
                value |= -1 << shift
        if len(counts) > 2:
            value += counts[-2]
        counts.append(value)
    return counts


def _counts_to_string(counts: Sequence[int]) -> str:
    chars = []
    for i, count in enumerate(counts):
        value = int(count) - (int(counts[i - 2]) if i > 2 else 0)
        more = True
        while more:
            char = value & 0x1F
            value >>= 5
            more = value != -1 if char & 0x10 else value != 0
            if more:
                char |= 0x20
            chars.append(chr(char + 48))
    return "".join(chars)


def decode_rle(rle: Mapping[str, Any]) -> np.ndarray:
    """COCO RLE (``size`` [h, w], ``counts`` compressed string or list) -> (h, w) bool mask.

    Runs alternate background / foreground starting with background, in column-major order.
    """
    try:
        height, width = (int(v) for v in rle["size"])
    except (KeyError, TypeError, ValueError):
        raise ValueError("RLE needs 'size': [height, width]") from None
    if height < 0 or width < 0:
        raise ValueError(f"RLE size {[height, width]} is negative")
    counts = rle.get("counts")
    if isinstance(counts, bytes):
        counts = counts.decode("ascii")
    if isinstance(counts, str):
        runs = _counts_from_string(counts)
    elif isinstance(counts, (list, tuple)) and all(isinstance(c, int) and not isinstance(c, bool) for c in counts):
        runs = list(counts)
    else:
        raise ValueError("RLE 'counts' must be a compressed string or a list of integers")
    if any(run < 0 for run in runs):
        raise ValueError("RLE has a negative run length")
    total = height * width
    if sum(runs) != total:
        raise ValueError(f"RLE run lengths sum to {sum(runs)}, not height * width = {total}")
    values = np.zeros(len(runs), dtype=bool)
    values[1::2] = True
    flat = np.repeat(values, runs)
    return flat.reshape(width, height).T.copy()


def encode_rle(mask: np.ndarray) -> dict[str, Any]:
    """(h, w) bool mask -> COCO RLE with compressed ``counts`` (what pycocotools ``encode`` writes)."""
    mask = np.asarray(mask, dtype=bool)
    height, width = mask.shape
    flat = mask.T.reshape(-1)
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    edges = np.concatenate([[0], change, [flat.size]])
    runs = np.diff(edges).tolist()
    if flat.size and flat[0]:
        runs = [0] + runs
    return {"size": [height, width], "counts": _counts_to_string(runs)}


# -------------------------------------------------------------------------------------- polygons
def _polygon_runs(xy: Sequence[float], height: int, width: int) -> list[int]:
    """pycocotools ``rleFrPoly``: the boundary, upsampled 5x, walked densely; the pixel column crossings
    (x, ceil(y)) become run starts and ends in column-major order."""
    scale = 5.0
    k = len(xy) // 2
    x = [int(scale * xy[2 * j] + 0.5) for j in range(k)] + [0]
    y = [int(scale * xy[2 * j + 1] + 0.5) for j in range(k)] + [0]
    x[k], y[k] = x[0], y[0]
    u: list[int] = []
    v: list[int] = []
    for j in range(k):
        xs, xe, ys, ye = x[j], x[j + 1], y[j], y[j + 1]
        dx, dy = abs(xe - xs), abs(ys - ye)
        flip = (dx >= dy and xs > xe) or (dx < dy and ys > ye)
        if flip:
            xs, xe, ys, ye = xe, xs, ye, ys
        if dx >= dy:
            slope = (ye - ys) / dx if dx else 0.0
            for d in range(dx + 1):
                t = dx - d if flip else d
                u.append(t + xs)
                v.append(int(ys + slope * t + 0.5))
        else:
            slope = (xe - xs) / dy
            for d in range(dy + 1):
                t = dy - d if flip else d
                v.append(t + ys)
                u.append(int(xs + slope * t + 0.5))
    starts = []
    for j in range(1, len(u)):
        if u[j] == u[j - 1]:
            continue
        xd = float(u[j] if u[j] < u[j - 1] else u[j] - 1)
        xd = (xd + 0.5) / scale - 0.5
        if math.floor(xd) != xd or xd < 0 or xd > width - 1:
            continue
        yd = float(v[j] if v[j] < v[j - 1] else v[j - 1])
        yd = (yd + 0.5) / scale - 0.5
        yd = math.ceil(min(max(yd, 0.0), float(height)))
        starts.append(int(xd) * height + int(yd))
    starts.append(height * width)
    starts.sort()
    deltas, previous = [], 0
    for value in starts:
        deltas.append(value - previous)
        previous = value
    runs = [deltas[0]]
    j = 1
    while j < len(deltas):  # a zero-length run merges its neighbours
        if deltas[j] > 0:
            runs.append(deltas[j])
            j += 1
        else:
            j += 1
            if j < len(deltas):
                runs[-1] += deltas[j]
                j += 1
    return runs


def polygon_mask(polygons: Sequence[Sequence[float]], height: int, width: int) -> np.ndarray:
    """Union of COCO polygons (each ``[x1, y1, x2, y2, ...]``, pixel coordinates) as an (h, w) bool mask."""
    mask = np.zeros((height, width), dtype=bool)
    for polygon in polygons:
        coords = [float(c) for c in polygon]
        if len(coords) < 6 or len(coords) % 2 or not all(math.isfinite(c) for c in coords):
            raise ValueError("a polygon needs at least 3 finite (x, y) points")
        runs = _polygon_runs(coords, height, width)
        mask |= decode_rle({"size": [height, width], "counts": runs})
    return mask


# ----------------------------------------------------------------------------------------- files
def _read_json(path: Path, what: str) -> Any:
    try:
        size = path.stat().st_size
        if size > MAX_DETECTION_FILE_BYTES:
            raise DetectionError(f"{path}: {what} file is {size} bytes, above the {MAX_DETECTION_FILE_BYTES}-byte cap")
        return json.loads(path.read_text(encoding="utf-8"))
    except DetectionError:
        raise
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise DetectionError(f"{path}: cannot read the {what} as JSON ({exc})") from None


def read_category_names(detections_dir: str | os.PathLike) -> dict[int, str] | None:
    """``DIR/categories.json`` as id -> name (``{"2": "bowl"}`` or ``[{"id": 2, "name": "bowl"}]``), or None."""
    path = Path(detections_dir) / "categories.json"
    if not path.is_file():
        return None
    data = _read_json(path, "categories")
    try:
        if isinstance(data, Mapping):
            pairs = [(int(k), v) for k, v in data.items()]
        elif isinstance(data, list):
            pairs = [(int(item["id"]), item["name"]) for item in data]
        else:
            raise TypeError
        if not all(isinstance(name, str) and name for _, name in pairs):
            raise TypeError
    except (KeyError, TypeError, ValueError):
        raise DetectionError(f"{path}: must map category ids to names: {{\"2\": \"bowl\"}} or "
                             f"[{{\"id\": 2, \"name\": \"bowl\"}}]") from None
    return dict(pairs)


def read_detections(path: str | os.PathLike, image_hw: tuple[int, int],
                    category_names: Mapping[int, str] | None = None) -> list[Detection]:
    """The detections of one frame, in file order (see the module docstring for the format).

    Args:
        path: the frame's JSON file.
        image_hw: (H, W) of the frame; every mask must have this size.
        category_names: id -> name for records that give ``category_id`` only.
    """
    path = Path(path)
    data = _read_json(path, "detections")
    if isinstance(data, Mapping) and "detections" in data:
        data = data["detections"]
    if not isinstance(data, list):
        raise DetectionError(f"{path}: must hold a list of detection records (COCO results style)")
    height, width = (int(v) for v in image_hw)
    detections = []
    for number, record in enumerate(data):
        where = f"{path}: detection {number}"
        if not isinstance(record, Mapping):
            raise DetectionError(f"{where}: must be a JSON object")
        category = record.get("category", record.get("category_name"))
        if category is None and "category_id" in record:
            cid = record["category_id"]
            if category_names is None:
                raise DetectionError(f"{where}: has category_id {cid!r} but no name; add a 'category' field or "
                                     f"{path.parent / 'categories.json'}")
            try:
                category = category_names[int(cid)]
            except (KeyError, TypeError, ValueError):
                raise DetectionError(f"{where}: category_id {cid!r} is not in categories.json") from None
        if not isinstance(category, str) or not category.strip():
            raise DetectionError(f"{where}: needs a category name ('category') or a 'category_id'")
        score = record.get("score", 1.0)
        if isinstance(score, bool) or not isinstance(score, (int, float)) or not math.isfinite(score):
            raise DetectionError(f"{where}: score must be a finite number, got {score!r}")
        segmentation = record.get("segmentation")
        try:
            if isinstance(segmentation, Mapping):
                mask = decode_rle(segmentation)
                if mask.shape != (height, width):
                    raise ValueError(f"RLE size {list(mask.shape)} is not the frame's {[height, width]}")
            elif isinstance(segmentation, list) and segmentation:
                mask = polygon_mask(segmentation, height, width)
            else:
                raise ValueError("'segmentation' must be a COCO RLE object or a list of polygons")
        except (TypeError, ValueError) as exc:
            raise DetectionError(f"{where}: {exc}") from None
        detections.append(Detection(mask, category.strip(), float(score)))
    return detections
