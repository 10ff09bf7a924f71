"""Frame readers: the NOCS layout (REAL275, CAMERA25, mempose-synth), the simple layout, and the
test-time segmentation pickles. NumPy and OpenCV only (the CPU runtime imports this module).

The file formats are specified in ``docs/data_formats.md``. A :class:`Frame` holds one decoded
RGB-D frame with its instance masks and the list of instances to process; every read failure raises
:class:`FrameError` with the offending file and the reason.

Conventions
-----------
* ``rgb`` (H, W, 3) uint8 **RGB** (converted from OpenCV's BGR), ``depth_m`` (H, W) float32 metres
  (0 = no depth, raw: hole filling happens in :mod:`mempose.data.preprocess`), ``instance_mask``
  (H, W) int32 instance ids with 0 = background (the NOCS value 255 is mapped to 0).
* Boxes are (y1, x1, y2, x2) with exclusive ends; boxes derived from a mask are its tight extent.
* Stems are POSIX paths relative to the dataset root without the ``_color.png`` suffix
  (``scene_1/0000``); simple-layout frames are named by their file stem (``000000``).
"""
from __future__ import annotations

import json
import os
import pickle
import pickletools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, NamedTuple, Sequence

import cv2
import numpy as np

from mempose.data.preprocess import CAMERA25, REAL275, Intrinsics
from mempose.model.config import NOCS_CATEGORIES

__all__ = [
    "CAMERA_NO_DEPTH",
    "Frame",
    "FrameError",
    "Instance",
    "SegmentationResults",
    "decode_nocs_depth",
    "find_nocs_frames",
    "find_segmentation_results",
    "find_simple_frames",
    "guess_nocs_intrinsics",
    "read_nocs_coord",
    "read_nocs_frame",
    "read_simple_frame",
]

CAMERA_NO_DEPTH = 32001  # value of the CAMERA 3-channel depth encoding that means "no depth"
NOCS_BACKGROUND = 255  # background value of NOCS _mask.png
_COLOR_EXTS = (".png", ".jpg", ".jpeg")
_LABEL_KEYS = ("instance_ids", "class_ids", "bboxes", "translations", "rotations", "scales", "sizes")


class FrameError(ValueError):
    """A frame cannot be read; the message names the file and the reason."""


class Instance(NamedTuple):
    """One object to process: its id in the frame's mask, category name, box (y1, x1, y2, x2), score."""

    instance_id: int
    category: str
    bbox: tuple[int, int, int, int]
    score: float


@dataclass
class Frame:
    """One decoded RGB-D frame (see the module docstring for units and conventions).

    Attributes:
        path: stem relative to the dataset root (simple layout: the frame name).
        rgb: (H, W, 3) uint8 RGB.
        depth_m: (H, W) float32 metres, 0 = no depth (not hole-filled).
        instance_mask: (H, W) int32 instance ids, 0 = background. With segmentation results whose
            masks overlap, later instances are drawn over earlier ones here; use :meth:`mask_of`.
        instances: the instances to process, in file order.
        intrinsics: the frame's camera.
        gt: ground truth in the ``_label.pkl`` schema (instance_ids, class_ids 1-indexed, bboxes,
            model_list, translations, rotations, scales, sizes, handle_visibility), or None.
        instance_masks: per-instance (H, W) bool masks by instance id when they come from
            segmentation results (they may overlap); None when ``instance_mask`` is authoritative.
        warnings: things a caller may want to log (e.g. mask ids without a label).
    """

    path: str
    rgb: np.ndarray
    depth_m: np.ndarray
    instance_mask: np.ndarray
    instances: list[Instance]
    intrinsics: Intrinsics
    gt: dict[str, Any] | None = None
    instance_masks: dict[int, np.ndarray] | None = None
    warnings: list[str] = field(default_factory=list)

    def mask_of(self, instance: Instance | int) -> np.ndarray:
        """(H, W) bool mask of an instance (an :class:`Instance` or its id)."""
        instance_id = int(instance.instance_id if isinstance(instance, Instance) else instance)
        if self.instance_masks is not None and instance_id in self.instance_masks:
            return self.instance_masks[instance_id]
        return self.instance_mask == instance_id


# --------------------------------------------------------------------------------- file decoding
def _read_image(path: Path, what: str) -> np.ndarray:
    """Decode an image file as stored (any depth / channel count); FrameError if missing or corrupt."""
    if not path.is_file():
        raise FrameError(f"{path}: missing {what} file")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FrameError(f"{path}: cannot read the {what} file ({exc})") from exc
    image = None
    if data:
        try:
            image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        except cv2.error:
            image = None
    if image is None:
        raise FrameError(f"{path}: cannot decode the {what} image (empty, corrupt or not an image file)")
    return image


def _to_rgb(image: np.ndarray, path: Path) -> np.ndarray:
    """8-bit colour image as decoded by OpenCV (BGR / BGRA / gray) -> (H, W, 3) uint8 RGB."""
    if image.dtype != np.uint8:
        raise FrameError(f"{path}: colour image must be 8-bit, got {image.dtype}")
    if image.ndim == 2:
        return np.repeat(image[:, :, None], 3, axis=2)
    if image.ndim == 3 and image.shape[2] in (3, 4):
        return np.ascontiguousarray(image[:, :, 2::-1])  # BGR(A) -> RGB, alpha dropped
    raise FrameError(f"{path}: colour image must have 1, 3 or 4 channels, got shape {image.shape}")


def decode_nocs_depth(image: np.ndarray, path: Path | str = "<depth>") -> np.ndarray:
    """NOCS ``_depth.png`` (as decoded by OpenCV) -> (H, W) float32 metres.

    uint16 single channel: millimetres. 8-bit 3-channel (CAMERA encoding): ``G * 256 + low`` where
    G is channel 1 and the low byte is **channel 2** of the BGR array (what NOCS, SPD, DPDN and AG-Pose
    ``load_depth`` read: ``depth[:, :, 1] * 256 + depth[:, :, 2]``); the value 32001 means no depth.
    """
    if image.ndim == 2 and image.dtype == np.uint16:
        millimetres = image.astype(np.float32)
    elif image.ndim == 3 and image.shape[2] >= 3 and image.dtype == np.uint8:
        encoded = image[:, :, 1].astype(np.int32) * 256 + image[:, :, 2].astype(np.int32)
        millimetres = np.where(encoded == CAMERA_NO_DEPTH, 0, encoded).astype(np.float32)
    else:
        raise FrameError(f"{path}: depth must be uint16 single-channel millimetres or the CAMERA 8-bit "
                         f"3-channel encoding, got shape {image.shape} dtype {image.dtype}")
    return millimetres / np.float32(1000.0)


def _check_depth(depth_m: np.ndarray, path: Path) -> np.ndarray:
    """FrameError for a depth map without any measurement; NaN/inf/negative values -> 0 (no depth)."""
    finite = np.isfinite(depth_m)
    if not finite.any():
        raise FrameError(f"{path}: depth is NaN/inf everywhere")
    measured = finite & (depth_m > 0)
    if not measured.any():
        raise FrameError(f"{path}: depth is zero everywhere (no measurement)")
    return np.where(measured, depth_m, np.float32(0.0)).astype(np.float32)


def _check_same_size(parts: Sequence[tuple[Path, np.ndarray]]) -> None:
    sizes = {tuple(array.shape[:2]) for _, array in parts}
    if len(sizes) > 1:
        listing = ", ".join(f"{p.name} {a.shape[0]}x{a.shape[1]}" for p, a in parts)
        raise FrameError(f"{parts[0][0].parent}: frames of mismatching sizes (HxW): {listing}")


def _mask_bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    return int(rows[0]), int(cols[0]), int(rows[-1]) + 1, int(cols[-1]) + 1


def _load_pickle(path: Path, what: str) -> Any:
    if not path.is_file():
        raise FrameError(f"{path}: missing {what} file")
    try:
        with open(path, "rb") as handle:
            # latin1 lets Python 2 pickles of NumPy arrays load (the NOCS tools date from then).
            return pickle.load(handle, encoding="latin1")
    except Exception as exc:  # pickle raises many types for corrupt input
        raise FrameError(f"{path}: cannot unpickle the {what} ({type(exc).__name__}: {exc})") from exc


def _category_name(class_id: int, categories: Sequence[str], path: Path) -> str:
    if not 1 <= class_id <= len(categories):
        known = ", ".join(f"{i + 1} {name}" for i, name in enumerate(categories))
        raise FrameError(f"{path}: unknown category id {class_id} (known NOCS class ids: {known})")
    return categories[class_id - 1]


# ------------------------------------------------------------------------------------ NOCS layout
def _nocs_depth_path(root: Path, stem: str) -> Path:
    """``<stem>_composed.png`` (CAMERA depth composed over a real background) if present, else ``_depth.png``."""
    composed = root / f"{stem}_composed.png"
    return composed if composed.is_file() else root / f"{stem}_depth.png"


def _synth_intrinsics(root: Path, stem: str) -> Intrinsics | None:
    """The camera recorded by ``mempose-synth`` in ``dataset.json`` (at the root or one level up)."""
    stem_parts = [p for p in stem.split("/") if p]
    for folder, split in ((root, stem_parts[0] if len(stem_parts) > 1 else None), (root.parent, root.name)):
        path = folder / "dataset.json"
        if not path.is_file():
            continue
        try:
            splits = json.loads(path.read_text()).get("splits", {})
            if split not in splits and len(splits) == 1:
                split = next(iter(splits))
            if split in splits:
                return Intrinsics.from_mapping(splits[split]["intrinsics"])
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            raise FrameError(f"{path}: cannot read the split's intrinsics ({exc!r})") from exc
    return None


def guess_nocs_intrinsics(root: str | os.PathLike, stem: str = "") -> Intrinsics:
    """Intrinsics of a NOCS-layout dataset when none are given.

    In order: ``<root>/camera.json`` (keys fx, fy, cx, cy); the split's intrinsics in a
    ``mempose-synth`` ``dataset.json`` (in ``root``, split = first stem component, or in the parent
    of a split folder); CAMERA25's camera when a path component of ``root/stem`` is ``camera`` (the
    NOCS folder name of the synthetic data); else REAL275's.
    """
    root = Path(root)
    camera_file = root / "camera.json"
    if camera_file.is_file():
        try:
            return Intrinsics.from_mapping(json.loads(camera_file.read_text()))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise FrameError(f"{camera_file}: must be JSON with fx, fy, cx, cy ({exc})") from exc
    synth = _synth_intrinsics(root, stem)
    if synth is not None:
        return synth
    parts = [p.lower() for p in (root.resolve() / stem).parts]
    return CAMERA25 if "camera" in parts else REAL275


def find_nocs_frames(root: str | os.PathLike, segmentation: Mapping[str, Any] | None = None) -> list[str]:
    """Sorted stems of all NOCS-layout frames under ``root`` (recursively).

    A frame is any stem with a ``_color.png``, ``_depth.png`` or ``_mask.png`` file: a frame missing
    one of its parts is still listed, so that reading it fails with the missing file named instead of
    the frame silently disappearing from the run. (``segmentation`` is accepted for callers that
    pass it; frames are found from their image files either way.)
    """
    root = Path(root)
    if not root.is_dir():
        raise FrameError(f"{root}: dataset folder not found")
    stems = set()
    for suffix in ("_color.png", "_depth.png", "_mask.png"):
        for path in root.rglob(f"*{suffix}"):
            stems.add(path.relative_to(root).as_posix()[: -len(suffix)])
    return sorted(stems)


def _normalise_label(raw: Any, path: Path, categories: Sequence[str]) -> dict[str, Any]:
    if not isinstance(raw, Mapping):
        raise FrameError(f"{path}: label must be a dict, got {type(raw).__name__}")
    missing = [k for k in _LABEL_KEYS if k not in raw]
    if missing:
        raise FrameError(f"{path}: label lacks {missing}")
    try:
        label = {
            "instance_ids": np.asarray(raw["instance_ids"], dtype=np.int64).reshape(-1),
            "class_ids": np.asarray(raw["class_ids"], dtype=np.int64).reshape(-1),
            "bboxes": np.asarray(raw["bboxes"], dtype=np.int64).reshape(-1, 4),
            "translations": np.asarray(raw["translations"], dtype=np.float32).reshape(-1, 3),
            "rotations": np.asarray(raw["rotations"], dtype=np.float32).reshape(-1, 3, 3),
            "scales": np.asarray(raw["scales"], dtype=np.float32).reshape(-1),
            "sizes": np.asarray(raw["sizes"], dtype=np.float32).reshape(-1, 3),
        }
    except (ValueError, TypeError) as exc:
        raise FrameError(f"{path}: label arrays have wrong shapes ({exc})") from exc
    count = len(label["instance_ids"])
    label["model_list"] = list(raw.get("model_list", [""] * count))
    visibility = raw.get("handle_visibility")
    label["handle_visibility"] = (np.ones(count, dtype=np.int64) if visibility is None
                                  else np.asarray(visibility, dtype=np.int64).reshape(-1))
    lengths = {k: len(v) for k, v in label.items()}
    if len(set(lengths.values())) != 1:
        raise FrameError(f"{path}: label fields have different lengths {lengths}")
    for class_id in label["class_ids"]:
        _category_name(int(class_id), categories, path)
    return label


def _instances_from_label(label: dict[str, Any], categories: Sequence[str]) -> list[Instance]:
    return [
        Instance(int(iid), categories[int(cid) - 1], tuple(int(v) for v in box), 1.0)
        for iid, cid, box in zip(label["instance_ids"], label["class_ids"], label["bboxes"])
    ]


def _instances_from_meta(path: Path, instance_mask: np.ndarray, categories: Sequence[str]) -> list[Instance]:
    """``_meta.txt`` lines ``instance_id class_id ...``; class 0 (distractors) and ids absent from the mask skipped."""
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise FrameError(f"{path}: cannot read the meta file ({exc})") from exc
    instances = []
    present = set(np.unique(instance_mask).tolist())
    for number, line in enumerate(lines, start=1):
        fields = line.split()
        if not fields:
            continue
        try:
            instance_id, class_id = int(fields[0]), int(fields[1])
        except (IndexError, ValueError):
            raise FrameError(f"{path}: line {number} is not 'instance_id class_id ...': {line!r}") from None
        if class_id == 0 or instance_id not in present or instance_id == 0:
            continue
        category = _category_name(class_id, categories, path)
        instances.append(Instance(instance_id, category, _mask_bbox(instance_mask == instance_id), 1.0))
    return instances


def _strip_data_prefix(image_path: str) -> str:
    path = image_path.replace("\\", "/")
    while path.startswith("./"):
        path = path[2:]
    if path.startswith("data/"):
        path = path[len("data/"):]
    return path.strip("/")


def _peek_image_path(path: Path) -> str | None:
    """Read ``image_path`` from a results pickle without building its (large) mask arrays.

    Walks the pickle opcodes until the string ``image_path`` has been followed by its value; None
    when the pickle stores it in an unexpected way (the caller then loads the whole file).
    """
    string_ops = {"STRING", "BINSTRING", "SHORT_BINSTRING", "UNICODE", "BINUNICODE", "SHORT_BINUNICODE",
                  "BINUNICODE8", "BINBYTES", "SHORT_BINBYTES"}
    skip_ops = {"MEMOIZE", "BINPUT", "LONG_BINPUT", "PUT", "FRAME"}
    try:
        with open(path, "rb") as handle:
            key_seen = False
            for opcode, arg, _ in pickletools.genops(handle):
                if key_seen:
                    if opcode.name in skip_ops:
                        continue
                    if opcode.name in string_ops:
                        return arg.decode("latin1") if isinstance(arg, bytes) else str(arg)
                    return None
                if opcode.name in string_ops and arg in ("image_path", b"image_path"):
                    key_seen = True
                if opcode.name == "STOP":
                    return None
    except Exception:
        return None
    return None


class SegmentationResults(dict):
    """``results_*.pkl`` files by frame stem (``image_path`` without the leading ``data/``).

    Lookups also accept any stem that matches on the trailing path components, so that
    ``scene_1/0000`` (a stem relative to ``.../real/test``) finds ``real/test/scene_1/0000``; an
    ambiguous match raises :class:`FrameError`.
    """

    def _by_last_part(self) -> dict[str, list[tuple[str, tuple[str, ...]]]]:
        # Rebuilt when keys were added; keeps each lookup proportional to the frames sharing a file name.
        index = getattr(self, "_index", None)
        if index is None or getattr(self, "_index_size", -1) != len(self):
            index = {}
            for key in dict.keys(self):
                parts = tuple(key.split("/"))
                index.setdefault(parts[-1], []).append((key, parts))
            self._index, self._index_size = index, len(self)
        return index

    def _match(self, stem: str) -> str | None:
        parts = tuple(p for p in str(stem).replace("\\", "/").split("/") if p)
        if not parts:
            return None
        hits = []
        for key, key_parts in self._by_last_part().get(parts[-1], []):
            shorter = min(len(parts), len(key_parts))
            if parts[-shorter:] == key_parts[-shorter:]:
                hits.append(key)
        if len(hits) > 1:
            raise FrameError(f"segmentation results: stem {stem!r} matches several image paths: {sorted(hits)[:5]}")
        return hits[0] if hits else None

    def __setitem__(self, stem: str, path: Any) -> None:
        self._index = None
        dict.__setitem__(self, stem, path)

    def __delitem__(self, stem: str) -> None:
        self._index = None
        dict.__delitem__(self, stem)

    def __getitem__(self, stem: str) -> Path:
        if dict.__contains__(self, stem):
            return dict.__getitem__(self, stem)
        key = self._match(stem)
        if key is None:
            raise KeyError(stem)
        return dict.__getitem__(self, key)

    def get(self, stem: str, default: Any = None) -> Any:  # type: ignore[override]
        try:
            return self[stem]
        except KeyError:
            return default

    def __contains__(self, stem: object) -> bool:
        return dict.__contains__(self, stem) or (isinstance(stem, str) and self._match(stem) is not None)


def find_segmentation_results(
    seg_dir: str | os.PathLike, stems: Iterable[str] | None = None
) -> SegmentationResults | dict[str, Path]:
    """Map every ``results_*.pkl`` under ``seg_dir`` (recursively) to its frame via its ``image_path``.

    Args:
        seg_dir: folder of segmentation pickles.
        stems: optional frame stems (e.g. from :func:`find_nocs_frames`); when given, the result is a
            plain dict keyed by those stems (the ones with a matching pickle).

    Returns:
        :class:`SegmentationResults`: stem (``image_path`` minus a leading ``data/``) -> pickle path,
        whose lookups match on trailing path components; or, with ``stems``, ``{stem: path}``.
    """
    seg_dir = Path(seg_dir)
    if not seg_dir.is_dir():
        raise FrameError(f"{seg_dir}: segmentation folder not found")
    results = SegmentationResults()
    for path in sorted(seg_dir.rglob("results_*.pkl")):
        image_path = _peek_image_path(path)
        if image_path is None:
            data = _load_pickle(path, "segmentation results")
            if not isinstance(data, Mapping) or "image_path" not in data:
                raise FrameError(f"{path}: segmentation results lack 'image_path'")
            image_path = str(data["image_path"])
        stem = _strip_data_prefix(image_path)
        if dict.__contains__(results, stem):
            raise FrameError(f"{path}: image_path {image_path!r} also in {dict.__getitem__(results, stem)}")
        results[stem] = path
    if stems is None:
        return results
    matched = {}
    for stem in stems:
        path = results.get(stem)
        if path is not None:
            matched[stem] = path
    return matched


def _instances_from_segmentation(
    seg: Any, source: Path | str, stem: str, image_hw: tuple[int, int], categories: Sequence[str]
) -> tuple[list[Instance], dict[int, np.ndarray], np.ndarray]:
    if not isinstance(seg, Mapping):
        raise FrameError(f"{source}: segmentation results must be a dict")
    for key in ("pred_masks", "pred_class_ids", "pred_scores", "pred_bboxes"):
        if key not in seg:
            raise FrameError(f"{source}: segmentation results lack {key!r}")
    if "image_path" in seg:
        seg_parts = _strip_data_prefix(str(seg["image_path"])).split("/")
        stem_parts = [p for p in stem.split("/") if p]
        shorter = min(len(seg_parts), len(stem_parts))
        if seg_parts[-shorter:] != stem_parts[-shorter:]:
            raise FrameError(f"{source}: image_path {seg['image_path']!r} is not frame {stem!r}")
    masks = np.asarray(seg["pred_masks"])
    class_ids = np.asarray(seg["pred_class_ids"]).reshape(-1)
    scores = np.asarray(seg["pred_scores"], dtype=np.float64).reshape(-1)
    boxes = np.asarray(seg["pred_bboxes"]).reshape(-1, 4)
    count = len(class_ids)
    if masks.ndim == 2 and count == 1:
        masks = masks[:, :, None]
    if masks.ndim != 3 or masks.shape[:2] != tuple(image_hw) or masks.shape[2] != count:
        raise FrameError(f"{source}: pred_masks has shape {masks.shape}, expected {tuple(image_hw) + (count,)}")
    if len(scores) != count or len(boxes) != count:
        raise FrameError(f"{source}: pred_* fields have different lengths "
                         f"({count} classes, {len(scores)} scores, {len(boxes)} boxes)")
    instances, per_instance = [], {}
    combined = np.zeros(image_hw, dtype=np.int32)
    for k in range(count):
        instance_id = k + 1
        category = _category_name(int(class_ids[k]), categories, Path(str(source)))
        mask = masks[:, :, k].astype(bool)
        per_instance[instance_id] = mask
        combined[mask] = instance_id
        instances.append(Instance(instance_id, category, tuple(int(v) for v in boxes[k]), float(scores[k])))
    return instances, per_instance, combined


def _gt_from_segmentation(seg: Mapping[str, Any]) -> dict[str, Any] | None:
    """The label-schema ground truth rebuilt from a results pickle's ``gt_*`` fields (no model names)."""
    if "gt_RTs" not in seg or "gt_class_ids" not in seg:
        return None
    rts = np.asarray(seg["gt_RTs"], dtype=np.float64).reshape(-1, 4, 4)
    scales = np.linalg.norm(rts[:, :3, 0], axis=1)  # the 3x3 block is scale * R
    count = len(rts)
    return {
        "instance_ids": np.arange(1, count + 1, dtype=np.int64),
        "class_ids": np.asarray(seg["gt_class_ids"], dtype=np.int64).reshape(-1),
        "bboxes": np.asarray(seg.get("gt_bboxes", np.zeros((count, 4))), dtype=np.int64).reshape(-1, 4),
        "model_list": [""] * count,
        "translations": rts[:, :3, 3].astype(np.float32),
        "rotations": (rts[:, :3, :3] / np.maximum(scales, 1e-12)[:, None, None]).astype(np.float32),
        "scales": scales.astype(np.float32),
        "sizes": np.asarray(seg.get("gt_scales", np.ones((count, 3))), dtype=np.float32).reshape(-1, 3),
        "handle_visibility": np.asarray(seg.get("gt_handle_visibility", np.ones(count)), dtype=np.int64).reshape(-1),
    }


def read_nocs_frame(
    root: str | os.PathLike,
    stem: str,
    segmentation: str | os.PathLike | Mapping[str, Any] | None = None,
    intrinsics: Intrinsics | None = None,
    categories: Sequence[str] = NOCS_CATEGORIES,
) -> Frame:
    """Read one NOCS-layout frame.

    Instances come from ``segmentation`` when given (a ``results_*.pkl`` path or its loaded dict:
    pred_masks / pred_class_ids / pred_scores / pred_bboxes, masks kept per instance), else from
    ``<stem>_label.pkl`` (ground-truth instances with the masks of ``_mask.png``), else from
    ``<stem>_meta.txt`` (boxes from the mask). ``gt`` is the label (or, without one, the results
    pickle's ``gt_*`` fields in the label schema).

    Args:
        root: dataset root; files are ``root/<stem>_color.png`` etc.
        stem: frame stem relative to ``root``.
        segmentation: test-time segmentation of this frame, or None.
        intrinsics: the camera; None -> :func:`guess_nocs_intrinsics`.
        categories: category names by 0-indexed id (NOCS class_id = index + 1).

    Raises:
        FrameError: a file is missing, unreadable, of the wrong type or size, or names an unknown category.
    """
    root = Path(root)
    stem = str(stem)
    color_path = root / f"{stem}_color.png"
    depth_path = _nocs_depth_path(root, stem)
    mask_path = root / f"{stem}_mask.png"
    label_path = root / f"{stem}_label.pkl"
    meta_path = root / f"{stem}_meta.txt"

    rgb = _to_rgb(_read_image(color_path, "colour"), color_path)
    depth_m = _check_depth(decode_nocs_depth(_read_image(depth_path, "depth"), depth_path), depth_path)
    parts = [(color_path, rgb), (depth_path, depth_m)]

    instance_mask = None
    if segmentation is None or mask_path.is_file():
        raw_mask = _read_image(mask_path, "mask")
        if raw_mask.ndim == 3:
            if raw_mask.shape[2] < 3:
                raise FrameError(f"{mask_path}: mask must have 1, 3 or 4 channels, got shape {raw_mask.shape}")
            raw_mask = raw_mask[:, :, 2]
        if raw_mask.dtype not in (np.uint8, np.uint16):
            raise FrameError(f"{mask_path}: mask must be 8- or 16-bit, got {raw_mask.dtype}")
        instance_mask = raw_mask.astype(np.int32)
        instance_mask[instance_mask == NOCS_BACKGROUND] = 0
        parts.append((mask_path, instance_mask))
    _check_same_size(parts)
    image_hw = rgb.shape[:2]

    gt = _normalise_label(_load_pickle(label_path, "label"), label_path, categories) if label_path.is_file() else None
    instance_masks = None
    if segmentation is not None:
        if isinstance(segmentation, Mapping):
            seg, source = segmentation, f"{stem} (segmentation results)"
        else:
            source = Path(segmentation)
            seg = _load_pickle(source, "segmentation results")
        instances, instance_masks, combined = _instances_from_segmentation(seg, source, stem, image_hw, categories)
        if instance_mask is None:
            instance_mask = combined
        if gt is None:
            gt = _gt_from_segmentation(seg)
    elif gt is not None:
        instances = _instances_from_label(gt, categories)
    elif meta_path.is_file():
        instances = _instances_from_meta(meta_path, instance_mask, categories)
    else:
        raise FrameError(f"{root / stem}: no instances: need {label_path.name}, {meta_path.name} "
                         f"or segmentation results")
    if intrinsics is None:
        intrinsics = guess_nocs_intrinsics(root, stem)
    return Frame(path=stem, rgb=rgb, depth_m=depth_m, instance_mask=instance_mask, instances=instances,
                 intrinsics=intrinsics, gt=gt, instance_masks=instance_masks)


def read_nocs_coord(root: str | os.PathLike, stem: str) -> tuple[np.ndarray, np.ndarray] | None:
    """``<stem>_coord.png`` decoded to NOCS coordinates, or None when the frame has no coord map.

    Decoding (original NOCS convention): ``c = bgr[:, :, (2, 1, 0)] / 255``, ``c_z = 1 - c_z``,
    NOCS = c - 0.5, in the object's canonical frame (unit box diagonal, centred at 0).

    Returns:
        (coords (H, W, 3) float32, valid (H, W) bool) where valid marks non-background pixels
        (background pixels are 0 in all three channels).
    """
    path = Path(root) / f"{stem}_coord.png"
    if not path.is_file():
        return None
    image = _read_image(path, "NOCS coord")
    if image.ndim != 3 or image.shape[2] < 3 or image.dtype != np.uint8:
        raise FrameError(f"{path}: coord map must be 8-bit with 3 channels, got {image.shape} {image.dtype}")
    rgb = image[:, :, 2::-1].astype(np.float32) / np.float32(255.0)
    rgb[:, :, 2] = 1.0 - rgb[:, :, 2]
    valid = image[:, :, :3].any(axis=2)
    return (rgb - np.float32(0.5)).astype(np.float32), valid


# ---------------------------------------------------------------------------------- simple layout
def find_simple_frames(root: str | os.PathLike) -> list[str]:
    """Sorted names (file stems) of the colour images in ``root/color/`` (.png / .jpg)."""
    root = Path(root)
    color_dir = root / "color"
    if not color_dir.is_dir():
        raise FrameError(f"{color_dir}: missing colour folder of the simple layout")
    names = {p.stem for p in color_dir.iterdir() if p.is_file() and p.suffix.lower() in _COLOR_EXTS}
    return sorted(names)


def _read_json(path: Path, what: str) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FrameError(f"{path}: cannot read the {what} as JSON ({exc})") from exc


def _first_existing(folder: Path, name: str, exts: Iterable[str], what: str) -> Path:
    for ext in exts:
        candidate = folder / f"{name}{ext}"
        if candidate.is_file():
            return candidate
    raise FrameError(f"{folder / name}{'|'.join(exts)}: missing {what} file")


def read_simple_frame(
    root: str | os.PathLike,
    name: str,
    intrinsics: Intrinsics | None = None,
    categories: Sequence[str] = NOCS_CATEGORIES,
) -> Frame:
    """Read one frame of the simple layout (``color/``, ``depth/``, ``masks/``, ``camera.json``).

    Depth ``depth/<name>.png`` is uint16 with metres = value * ``depth_scale`` (camera.json, default
    0.001); ``depth/<name>.tiff`` (float32 metres, NaN = none) is accepted too. Masks are 8/16-bit
    ids with 0 = background. Labels ``{"id": "category"}`` come from ``labels/<name>.json``, else
    ``labels.json``; instances are the labelled ids present in the mask, in id order (unlabelled
    ids are skipped and reported in ``Frame.warnings``).

    Args:
        root: the capture folder.
        name: frame name (file stem).
        intrinsics: overrides the fx, fy, cx, cy of camera.json (which may then be absent).
        categories: the category names labels may use.
    """
    root = Path(root)
    camera_path = root / "camera.json"
    depth_scale = 0.001
    if camera_path.is_file():
        camera = _read_json(camera_path, "camera file")
        if not isinstance(camera, Mapping):
            raise FrameError(f"{camera_path}: must be a JSON object with fx, fy, cx, cy, depth_scale")
        try:
            depth_scale = float(camera.get("depth_scale", depth_scale))
            if intrinsics is None:
                intrinsics = Intrinsics.from_mapping(camera)
        except (KeyError, TypeError, ValueError) as exc:
            raise FrameError(f"{camera_path}: needs numeric fx, fy, cx, cy ({exc!r})") from exc
        if not depth_scale > 0:
            raise FrameError(f"{camera_path}: depth_scale must be positive, got {depth_scale}")
    elif intrinsics is None:
        raise FrameError(f"{camera_path}: missing camera file (fx, fy, cx, cy, depth_scale)")

    color_path = _first_existing(root / "color", name, _COLOR_EXTS, "colour")
    rgb = _to_rgb(_read_image(color_path, "colour"), color_path)

    depth_path = _first_existing(root / "depth", name, (".png", ".tiff", ".tif"), "depth")
    raw_depth = _read_image(depth_path, "depth")
    if raw_depth.ndim == 2 and raw_depth.dtype == np.uint16:
        depth_m = raw_depth.astype(np.float32) * np.float32(depth_scale)
    elif raw_depth.ndim == 2 and raw_depth.dtype == np.float32 and depth_path.suffix.lower() != ".png":
        depth_m = raw_depth
    else:
        raise FrameError(f"{depth_path}: depth must be a uint16 single-channel PNG (or a float32 TIFF in "
                         f"metres), got shape {raw_depth.shape} dtype {raw_depth.dtype}")
    depth_m = _check_depth(depth_m, depth_path)

    mask_path = _first_existing(root / "masks", name, (".png",), "mask")
    raw_mask = _read_image(mask_path, "mask")
    if raw_mask.ndim == 3:
        if not all(np.array_equal(raw_mask[:, :, 0], raw_mask[:, :, c]) for c in range(1, raw_mask.shape[2])):
            raise FrameError(f"{mask_path}: mask must be single-channel instance ids (got {raw_mask.shape[2]} "
                             f"channels that differ)")
        raw_mask = raw_mask[:, :, 0]
    if raw_mask.dtype not in (np.uint8, np.uint16):
        raise FrameError(f"{mask_path}: mask must be 8- or 16-bit instance ids, got {raw_mask.dtype}")
    instance_mask = raw_mask.astype(np.int32)
    _check_same_size([(color_path, rgb), (depth_path, depth_m), (mask_path, instance_mask)])

    label_path = root / "labels" / f"{name}.json"
    if not label_path.is_file():
        label_path = root / "labels.json"
    if not label_path.is_file():
        raise FrameError(f"{root / 'labels' / (name + '.json')}: missing labels (need it or {root / 'labels.json'})")
    raw_labels = _read_json(label_path, "labels")
    if not isinstance(raw_labels, Mapping):
        raise FrameError(f"{label_path}: labels must be a JSON object {{\"instance id\": \"category\"}}")
    known = {c.lower(): c for c in categories}
    labels: dict[int, str] = {}
    for key, value in raw_labels.items():
        try:
            instance_id = int(key)
        except (TypeError, ValueError):
            raise FrameError(f"{label_path}: instance id {key!r} is not an integer") from None
        # An unknown name is kept as written: the caller reports that one object and goes on
        # with the frame's other objects.
        labels[instance_id] = known.get(str(value).strip().lower(), str(value).strip())

    warnings = []
    instances = []
    for instance_id in (int(v) for v in np.unique(instance_mask) if v != 0):
        if instance_id not in labels:
            warnings.append(f"{mask_path}: instance id {instance_id} has no label in {label_path.name}; skipped")
            continue
        bbox = _mask_bbox(instance_mask == instance_id)
        instances.append(Instance(instance_id, labels[instance_id], bbox, 1.0))
    return Frame(path=name, rgb=rgb, depth_m=depth_m, instance_mask=instance_mask, instances=instances,
                 intrinsics=intrinsics, gt=None, warnings=warnings)
