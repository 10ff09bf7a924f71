"""Frame readers: the NOCS layout (REAL275, CAMERA25, mempose-synth) and the simple layout, with the
instances of test-time segmentation pickles (read by :mod:`mempose.data.segmentation`) or of
detections files. NumPy and OpenCV only (the CPU runtime imports this module).

The file formats are specified in ``docs/data_formats.md``. A :class:`Frame` holds one decoded
RGB-D frame with its instance masks and the list of instances to process; every read failure raises
:class:`FrameError` with the offending file and the reason.

Hostile files: pickles go through :mod:`mempose.safe_pickle` (they never run code). Images are
sized from their header before they are decoded: PNG (IHDR), JPEG (SOF marker) and TIFF (first
IFD) headers are read here, and an image of more than ``max_pixels`` pixels (default
:data:`MAX_IMAGE_PIXELS`) is refused without decoding it, as is a file larger than an image of its
claimed size can be (:data:`IMAGE_BYTES_PER_PIXEL` per pixel plus :data:`IMAGE_METADATA_BYTES`).
A file whose header these readers cannot parse (another format OpenCV knows, or a JPEG without a
height before its scan) is decoded only when it is at most :data:`UNPARSED_IMAGE_MAX_BYTES`: an
uncompressed one then decodes to about its size, a compressed one to at most OpenCV's own limit.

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
import math
import os
import struct
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np

from mempose.conventions import (
    CAMERA25_INTRINSICS,
    DEFAULT_DEPTH_SCALE,
    NOCS_CATEGORIES,
    NOCS_CLASS_IDS,
    REAL275_INTRINSICS,
    Intrinsics,
    nocs_category,
)
from mempose.data.detections import DetectionError, read_detections
from mempose.data.preprocess import depth_to_metres, mask_bbox
from mempose.errors import MemPoseError
from mempose.safe_pickle import DataPickleError, load_data_pickle

__all__ = [
    "CAMERA_NO_DEPTH",
    "MAX_IMAGE_PIXELS",
    "Frame",
    "FrameError",
    "Instance",
    "check_simple_layout",
    "decode_nocs_depth",
    "find_nocs_frames",
    "find_simple_frames",
    "guess_nocs_intrinsics",
    "read_nocs_coord",
    "read_camera_file",
    "read_nocs_frame",
    "read_simple_frame",
]

CAMERA_NO_DEPTH = 32001  # value of the CAMERA 3-channel depth encoding that means "no depth"
NOCS_BACKGROUND = 255  # background value of NOCS _mask.png
_COLOR_EXTS = (".png", ".jpg", ".jpeg")
_LABEL_KEYS = ("instance_ids", "class_ids", "bboxes", "translations", "rotations", "scales", "sizes")

# 32 megapixels: 2.6x the largest RGB-D colour stream (Azure Kinect, 4096x3072 = 12.6 MP; RealSense and
# Orbbec colour streams are at most 8.3 MP, their depth streams 1 MP), while a decoded frame costs about
# 67 bytes per pixel at peak here (an 8000x8000 PNG: 4.3 GB), so about 2.2 GB at the cap.
MAX_IMAGE_PIXELS = 32 * 2**20
IMAGE_BYTES_PER_PIXEL = 32  # the widest pixel OpenCV decodes (4 channels of float64): bounds a file's size
IMAGE_METADATA_BYTES = 16 * 2**20  # room for colour profiles, EXIF and text chunks
UNPARSED_IMAGE_MAX_BYTES = 64 * 2**20  # decode a file whose header is not read here only up to this size
SMALL_FILE_MAX_BYTES = 16 * 2**20  # camera.json, labels, _meta.txt: kilobytes in practice


class FrameError(ValueError, MemPoseError):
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
        depth_scale: metres per unit applied to the stored depth (None: the file held float metres).
        files: the files the frame was read from by role (``color``, ``depth``, ``mask``, ``labels``,
            ``label``, ``segmentation``, ``detections``; only those used).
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
    depth_scale: float | None = None
    files: dict[str, Path] = field(default_factory=dict)

    def mask_of(self, instance: Instance | int) -> np.ndarray:
        """(H, W) bool mask of an instance (an :class:`Instance` or its id)."""
        instance_id = int(instance.instance_id if isinstance(instance, Instance) else instance)
        if self.instance_masks is not None and instance_id in self.instance_masks:
            return self.instance_masks[instance_id]
        return self.instance_mask == instance_id


# --------------------------------------------------------------------------------- file decoding
def _read_image(path: Path, what: str, max_pixels: int = MAX_IMAGE_PIXELS) -> np.ndarray:
    """Decode an image file as stored (any depth / channel count); FrameError if missing, corrupt or too large.

    The size is checked from the header before the file is read whole (see the module docstring).
    """
    if not path.is_file():
        raise FrameError(f"{path}: missing {what} file")
    try:
        with open(path, "rb") as handle:
            file_bytes = os.fstat(handle.fileno()).st_size
            size = _image_header_size(handle)
            if size is None:
                if file_bytes > UNPARSED_IMAGE_MAX_BYTES:
                    raise FrameError(f"{path}: refused the {what} image: not a PNG, JPEG or TIFF header this reader "
                                     f"can size, and {file_bytes} bytes is above the {UNPARSED_IMAGE_MAX_BYTES} it "
                                     f"decodes unsized")
            else:
                width, height = size
                if width * height > max_pixels:
                    raise FrameError(f"{path}: refused the {what} image: {width}x{height} = {width * height} pixels "
                                     f"is above the cap of {max_pixels} (max_pixels)")
                most = width * height * IMAGE_BYTES_PER_PIXEL + IMAGE_METADATA_BYTES
                if file_bytes > most:
                    raise FrameError(f"{path}: refused the {what} image: {file_bytes} bytes is more than a "
                                     f"{width}x{height} image can take ({most})")
            handle.seek(0)
            data = handle.read()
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


def _image_header_size(handle: Any) -> tuple[int, int] | None:
    """(width, height) from a PNG, JPEG or TIFF header, read from ``handle`` (a binary file at its start);
    None when the file is none of these or its header does not say (it is then not decoded unless small)."""
    head = handle.read(32)
    if head.startswith(b"\x89PNG\r\n\x1a\n") and head[12:16] == b"IHDR":
        width, height = struct.unpack(">II", head[16:24])
        return (width, height) if width and height else None
    if head.startswith(b"\xff\xd8"):
        return _jpeg_size(handle)
    if head[:4] in (b"II*\x00", b"MM\x00*"):
        return _tiff_size(handle, "<" if head[:2] == b"II" else ">")
    return None


# JPEG start-of-frame markers (baseline, progressive, lossless, arithmetic...): C0-CF except DHT, JPG, DAC.
_JPEG_SOF = set(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_JPEG_NO_LENGTH = set(range(0xD0, 0xD9)) | {0x01}  # RSTn, SOI, TEM: markers without a segment


_JPEG_MAX_SEGMENTS = 4096  # more before the frame header is no camera's JPEG: left unsized


def _jpeg_size(handle: Any) -> tuple[int, int] | None:
    """Walk the JPEG segments (seeking over their contents) to the first SOF: its height and width."""
    handle.seek(2)
    for _ in range(_JPEG_MAX_SEGMENTS):
        byte = handle.read(1)
        if byte != b"\xff":
            return None
        marker = b"\xff"
        while marker == b"\xff":  # fill bytes
            marker = handle.read(1)
        if not marker:
            return None
        code = marker[0]
        if code in _JPEG_NO_LENGTH:
            continue
        if code in (0xD9, 0xDA):  # end of image, or a scan before any frame header
            return None
        length_bytes = handle.read(2)
        if len(length_bytes) != 2:
            return None
        length = struct.unpack(">H", length_bytes)[0]
        if code in _JPEG_SOF:
            frame = handle.read(5)
            if len(frame) != 5:
                return None
            height, width = struct.unpack(">HH", frame[1:5])
            return (width, height) if width and height else None  # height 0: set later by DNL
        if length < 2:
            return None
        handle.seek(length - 2, os.SEEK_CUR)
    return None


_TIFF_WIDTH, _TIFF_HEIGHT = 256, 257
_TIFF_SHORT, _TIFF_LONG = 3, 4


def _tiff_size(handle: Any, order: str) -> tuple[int, int] | None:
    """ImageWidth and ImageLength of the first IFD of a classic TIFF (the page OpenCV decodes)."""
    handle.seek(4)
    offset_bytes = handle.read(4)
    if len(offset_bytes) != 4:
        return None
    handle.seek(struct.unpack(order + "I", offset_bytes)[0])
    count_bytes = handle.read(2)
    if len(count_bytes) != 2:
        return None
    found = {}
    for _ in range(struct.unpack(order + "H", count_bytes)[0]):
        entry = handle.read(12)
        if len(entry) != 12:
            return None
        tag, kind = struct.unpack(order + "HH", entry[:4])
        if tag in (_TIFF_WIDTH, _TIFF_HEIGHT) and kind == _TIFF_SHORT:
            found[tag] = struct.unpack(order + "H", entry[8:10])[0]
        elif tag in (_TIFF_WIDTH, _TIFF_HEIGHT) and kind == _TIFF_LONG:
            found[tag] = struct.unpack(order + "I", entry[8:12])[0]
    if found.get(_TIFF_WIDTH) and found.get(_TIFF_HEIGHT):
        return found[_TIFF_WIDTH], found[_TIFF_HEIGHT]
    return None


def _to_rgb(image: np.ndarray, path: Path) -> np.ndarray:
    """8-bit colour image as decoded by OpenCV (BGR / BGRA / gray) -> (H, W, 3) uint8 RGB."""
    if image.dtype != np.uint8:
        raise FrameError(f"{path}: colour image must be 8-bit, got {image.dtype}")
    if image.ndim == 2:
        return np.repeat(image[:, :, None], 3, axis=2)
    if image.ndim == 3 and image.shape[2] in (3, 4):
        return np.ascontiguousarray(image[:, :, 2::-1])  # BGR(A) -> RGB, alpha dropped
    raise FrameError(f"{path}: colour image must have 1, 3 or 4 channels, got shape {image.shape}")


def decode_nocs_depth(image: np.ndarray, path: Path | str = "<depth>",
                      depth_scale: float = DEFAULT_DEPTH_SCALE) -> np.ndarray:
    """NOCS ``_depth.png`` (as decoded by OpenCV) -> (H, W) float32 metres.

    uint16 single channel: ``depth_scale`` metres per unit (NOCS: millimetres). 8-bit 3-channel (CAMERA
    encoding): ``G * 256 + low`` millimetres where G is channel 1 and the low byte is **channel 2** of the
    BGR array (what NOCS, SPD, DPDN and AG-Pose ``load_depth`` read: ``depth[:, :, 1] * 256 +
    depth[:, :, 2]``); the value 32001 means no depth.
    """
    if image.ndim == 2 and image.dtype == np.uint16:
        return depth_to_metres(image, depth_scale)
    if image.ndim == 3 and image.shape[2] >= 3 and image.dtype == np.uint8:
        encoded = image[:, :, 1].astype(np.int32) * 256 + image[:, :, 2].astype(np.int32)
        millimetres = np.where(encoded == CAMERA_NO_DEPTH, 0, encoded).astype(np.float32)
        return millimetres / np.float32(1000.0)
    raise FrameError(f"{path}: depth must be uint16 single-channel millimetres or the CAMERA 8-bit "
                     f"3-channel encoding, got shape {image.shape} dtype {image.dtype}")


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
        # Each file with its folder (the simple layout's parts share their name: color/0.png, depth/0.png).
        root = Path(os.path.commonpath([p.parent.parent for p, _ in parts]))
        listing = ", ".join(f"{p.relative_to(root).as_posix()} {a.shape[0]}x{a.shape[1]}" for p, a in parts)
        raise FrameError(f"{root}: frames of mismatching sizes (HxW): {listing}")


def _load_pickle(path: Path, what: str) -> Any:
    if not path.is_file():
        raise FrameError(f"{path}: missing {what} file")
    try:
        return load_data_pickle(path, what)
    except DataPickleError as exc:
        raise FrameError(str(exc)) from None


def _read_small_text(path: Path, what: str) -> str:
    """A small text file (JSON, _meta.txt) read whole; FrameError above :data:`SMALL_FILE_MAX_BYTES`."""
    size = path.stat().st_size
    if size > SMALL_FILE_MAX_BYTES:
        raise FrameError(f"{path}: the {what} has {size} bytes, above the {SMALL_FILE_MAX_BYTES} one may have")
    return path.read_text()


def _category_name(class_id: int, path: Path) -> str:
    """The category of a NOCS class id (by the NOCS numbering, never a model's own order)."""
    try:
        return nocs_category(class_id)
    except ValueError:
        known = ", ".join(f"{i} {name}" for name, i in NOCS_CLASS_IDS.items())
        raise FrameError(f"{path}: unknown category id {class_id} (known NOCS class ids: {known})") from None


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
            splits = json.loads(_read_small_text(path, "dataset description")).get("splits", {})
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
        return read_camera_file(camera_file)[0]
    synth = _synth_intrinsics(root, stem)
    if synth is not None:
        return synth
    parts = [p.lower() for p in (root.resolve() / stem).parts]
    return CAMERA25_INTRINSICS if "camera" in parts else REAL275_INTRINSICS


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


def _normalise_label(raw: Any, path: Path) -> dict[str, Any]:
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
        _category_name(int(class_id), path)
    return label


def _instances_from_label(label: dict[str, Any]) -> list[Instance]:
    return [
        Instance(int(iid), nocs_category(int(cid)), tuple(int(v) for v in box), 1.0)
        for iid, cid, box in zip(label["instance_ids"], label["class_ids"], label["bboxes"])
    ]


def _instances_from_meta(path: Path, instance_mask: np.ndarray) -> list[Instance]:
    """``_meta.txt`` lines ``instance_id class_id ...``; class 0 (distractors) and ids absent from the mask skipped."""
    try:
        lines = _read_small_text(path, "meta file").splitlines()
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
        category = _category_name(class_id, path)
        instances.append(Instance(instance_id, category, mask_bbox(instance_mask == instance_id), 1.0))
    return instances


def read_nocs_frame(
    root: str | os.PathLike,
    stem: str,
    segmentation: str | os.PathLike | Mapping[str, Any] | None = None,
    intrinsics: Intrinsics | None = None,
    categories: Sequence[str] = NOCS_CATEGORIES,
    max_pixels: int = MAX_IMAGE_PIXELS,
    depth_scale: float | None = None,
    detections: str | os.PathLike | None = None,
    category_names: Mapping[int, str] | None = None,
) -> Frame:
    """Read one NOCS-layout frame.

    Instances come from ``segmentation`` when given (a ``results_*.pkl`` path or its loaded dict:
    pred_masks / pred_class_ids / pred_scores / pred_bboxes, masks kept per instance), else from
    ``<stem>_label.pkl`` (ground-truth instances with the masks of ``_mask.png``), else from
    ``<stem>_meta.txt`` (boxes from the mask). With ``detections`` (a COCO-results JSON file,
    :mod:`mempose.data.detections`) the instances are its records (ids 1.. in file order, boxes from
    the masks). ``gt`` is the label (or, without one, the results pickle's ``gt_*`` fields in the label
    schema).

    Args:
        root: dataset root; files are ``root/<stem>_color.png`` etc.
        stem: frame stem relative to ``root``.
        segmentation: test-time segmentation of this frame, or None.
        intrinsics: the camera; None -> :func:`guess_nocs_intrinsics`.
        categories: the category names detections may use (matched ignoring case). Class ids of labels,
            meta files and segmentation results are NOCS class ids (:func:`~mempose.conventions.nocs_category`).
        max_pixels: images with more pixels are refused from their header, before decoding.
        depth_scale: metres per unit of a uint16 ``_depth.png``; None: ``root/camera.json``'s
            depth_scale when it has one, else 0.001 (NOCS: millimetres). The CAMERA 3-channel encoding
            is always millimetres.
        detections: this frame's detections file, or None.
        category_names: id -> name for detections that give ``category_id`` only.

    Raises:
        FrameError: a file is missing, unreadable, of the wrong type or size, or names an unknown
            category; a pickle is refused (it names a global that data never needs).
    """
    root = Path(root)
    stem = str(stem)
    color_path = root / f"{stem}_color.png"
    depth_path = _nocs_depth_path(root, stem)
    mask_path = root / f"{stem}_mask.png"
    label_path = root / f"{stem}_label.pkl"
    meta_path = root / f"{stem}_meta.txt"

    if depth_scale is None:
        camera_path = root / "camera.json"
        depth_scale = read_camera_file(camera_path, need_intrinsics=False)[1] if camera_path.is_file() else None
    depth_scale = DEFAULT_DEPTH_SCALE if depth_scale is None else depth_scale
    rgb = _to_rgb(_read_image(color_path, "colour", max_pixels), color_path)
    raw_depth = _read_image(depth_path, "depth", max_pixels)
    depth_m = _check_depth(decode_nocs_depth(raw_depth, depth_path, depth_scale), depth_path)
    if raw_depth.ndim == 3:
        depth_scale = 0.001  # the CAMERA encoding is millimetres
    parts = [(color_path, rgb), (depth_path, depth_m)]
    files = {"color": color_path, "depth": depth_path}

    instance_mask = None
    if (segmentation is None and detections is None) or mask_path.is_file():
        raw_mask = _read_image(mask_path, "mask", max_pixels)
        if raw_mask.ndim == 3:
            if raw_mask.shape[2] < 3:
                raise FrameError(f"{mask_path}: mask must have 1, 3 or 4 channels, got shape {raw_mask.shape}")
            raw_mask = raw_mask[:, :, 2]
        if raw_mask.dtype not in (np.uint8, np.uint16):
            raise FrameError(f"{mask_path}: mask must be 8- or 16-bit, got {raw_mask.dtype}")
        instance_mask = raw_mask.astype(np.int32)
        instance_mask[instance_mask == NOCS_BACKGROUND] = 0
        parts.append((mask_path, instance_mask))
        files["mask"] = mask_path
    _check_same_size(parts)
    image_hw = rgb.shape[:2]

    gt = _normalise_label(_load_pickle(label_path, "label"), label_path) if label_path.is_file() else None
    if label_path.is_file():
        files["label"] = label_path
    instance_masks = None
    if detections is not None:
        instances, instance_masks, combined = _instances_from_detections(Path(detections), image_hw, categories,
                                                                         category_names)
        files["detections"] = Path(detections)
        if instance_mask is None:
            instance_mask = combined
    elif segmentation is not None:
        # Imported here: the segmentation reader builds on this module's FrameError and Instance.
        from mempose.data.segmentation import _gt_from_segmentation, _instances_from_segmentation

        if isinstance(segmentation, Mapping):
            seg, source = segmentation, f"{stem} (segmentation results)"
        else:
            source = Path(segmentation)
            seg = _load_pickle(source, "segmentation results")
            files["segmentation"] = source
        instances, instance_masks, combined = _instances_from_segmentation(seg, source, stem, image_hw)
        if instance_mask is None:
            instance_mask = combined
        if gt is None:
            gt = _gt_from_segmentation(seg)
    elif gt is not None:
        instances = _instances_from_label(gt)
    elif meta_path.is_file():
        instances = _instances_from_meta(meta_path, instance_mask)
    else:
        raise FrameError(f"{root / stem}: no instances: need {label_path.name}, {meta_path.name} "
                         f"or segmentation results")
    if intrinsics is None:
        intrinsics = guess_nocs_intrinsics(root, stem)
    return Frame(path=stem, rgb=rgb, depth_m=depth_m, instance_mask=instance_mask, instances=instances,
                 intrinsics=intrinsics, gt=gt, instance_masks=instance_masks, depth_scale=depth_scale, files=files)


def read_nocs_coord(root: str | os.PathLike, stem: str,
                    max_pixels: int = MAX_IMAGE_PIXELS) -> tuple[np.ndarray, np.ndarray] | None:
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
    image = _read_image(path, "NOCS coord", max_pixels)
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
        return json.loads(_read_small_text(path, what))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FrameError(f"{path}: cannot read the {what} as JSON ({exc})") from exc


def _finite_number(value: Any) -> bool:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        return math.isfinite(float(value))
    except OverflowError:  # a JSON integer beyond float range
        return False


def read_camera_file(path: str | os.PathLike, need_intrinsics: bool = True) -> tuple[Intrinsics | None, float | None]:
    """(intrinsics, depth_scale) of a camera JSON file (``camera.json``, ``mempose-run --camera``).

    fx, fy must be positive finite JSON numbers, cx, cy finite ones (None when not ``need_intrinsics``:
    then they are not read); depth_scale, metres per unit of uint16 depth, is optional (None when
    absent: the caller's default applies) and positive and finite when given. FrameError names the
    field.
    """
    path = Path(path)
    camera = _read_json(path, "camera file")
    if not isinstance(camera, Mapping):
        raise FrameError(f"{path}: must be a JSON object with fx, fy, cx, cy, depth_scale")
    depth_scale = camera.get("depth_scale", DEFAULT_DEPTH_SCALE)
    if not _finite_number(depth_scale) or depth_scale <= 0:
        raise FrameError(f"{path}: depth_scale must be a positive finite number, got {depth_scale!r}")
    depth_scale = float(depth_scale) if "depth_scale" in camera else None
    if not need_intrinsics:
        return None, depth_scale
    for key in ("fx", "fy", "cx", "cy"):
        if key not in camera:
            raise FrameError(f"{path}: lacks {key} (needs numeric fx, fy, cx, cy)")
        if not _finite_number(camera[key]):
            raise FrameError(f"{path}: {key} must be a finite number, got {camera[key]!r}")
        if key in ("fx", "fy") and camera[key] <= 0:
            raise FrameError(f"{path}: {key} must be positive, got {camera[key]!r}")
    return Intrinsics.from_mapping(camera), depth_scale


def _read_labels_file(path: Path, categories: Sequence[str]) -> dict[int, str]:
    """``{"instance id": "category"}`` -> {id: name}; FrameError for another shape, an id that is no
    integer or a name that is no string. An unknown name is kept as written: the caller reports that
    one object and goes on with the frame's other objects."""
    raw = _read_json(path, "labels")
    if not isinstance(raw, Mapping):
        raise FrameError(f"{path}: labels must be a JSON object {{\"instance id\": \"category\"}}")
    known = {c.lower(): c for c in categories}
    labels: dict[int, str] = {}
    for key, value in raw.items():
        try:
            instance_id = int(key)
        except (TypeError, ValueError):
            raise FrameError(f"{path}: instance id {key!r} is not an integer") from None
        if not isinstance(value, str):
            raise FrameError(f"{path}: the category of instance {key!r} must be a string, got {value!r}")
        labels[instance_id] = known.get(value.strip().lower(), value.strip())
    return labels


def check_simple_layout(root: str | os.PathLike, intrinsics: Intrinsics | None = None,
                        categories: Sequence[str] = NOCS_CATEGORIES) -> None:
    """Validate the files of the simple layout that apply to every frame, once, before any frame is read.

    ``camera.json`` (required unless ``intrinsics`` is given; then only its depth_scale is used) and
    ``labels.json`` when present, under the rules of :func:`read_simple_frame`.

    Raises:
        FrameError: naming the file and the reason.
    """
    root = Path(root)
    camera_path = root / "camera.json"
    if camera_path.is_file():
        read_camera_file(camera_path, need_intrinsics=intrinsics is None)
    elif intrinsics is None:
        raise FrameError(f"{camera_path}: missing camera file (fx, fy, cx, cy, depth_scale)")
    labels_path = root / "labels.json"
    if labels_path.is_file():
        _read_labels_file(labels_path, categories)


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
    max_pixels: int = MAX_IMAGE_PIXELS,
    depth_scale: float | None = None,
    detections: str | os.PathLike | None = None,
    category_names: Mapping[int, str] | None = None,
) -> Frame:
    """Read one frame of the simple layout (``color/``, ``depth/``, ``masks/``, ``camera.json``).

    Depth ``depth/<name>.png`` is uint16 with metres = value * depth_scale (the ``depth_scale``
    argument, else camera.json's, else 0.001); ``depth/<name>.tiff`` (float32 metres, NaN = none) is
    accepted too. Depth must be registered to the colour image and the intrinsics are the colour
    camera's. Masks are 8/16-bit ids with 0 = background. Labels ``{"id": "category"}``:
    ``labels.json`` applies to every frame and ``labels/<name>.json`` is merged over it (the per-frame
    file wins for the ids it names). Instances are the labelled ids present in the mask, in id order;
    unlabelled ids are skipped and reported in ``Frame.warnings``. With ``detections`` (a COCO-results
    JSON file, :mod:`mempose.data.detections`) the instances come from it instead and masks/labels are
    not read.

    Args:
        root: the capture folder.
        name: frame name (file stem).
        intrinsics: overrides the fx, fy, cx, cy of camera.json (which may then be absent).
        categories: the category names labels may use.
        max_pixels: images with more pixels are refused from their header, before decoding.
        depth_scale: metres per unit of uint16 depth; overrides camera.json's.
        detections: this frame's detections file, or None.
        category_names: id -> name for detections that give ``category_id`` only.

    camera.json and labels files are checked as :func:`check_simple_layout` describes.
    """
    root = Path(root)
    camera_path = root / "camera.json"
    if camera_path.is_file():
        camera_intrinsics, camera_scale = read_camera_file(camera_path, need_intrinsics=intrinsics is None)
        intrinsics = intrinsics or camera_intrinsics
        if depth_scale is None:
            depth_scale = camera_scale
    elif intrinsics is None:
        raise FrameError(f"{camera_path}: missing camera file (fx, fy, cx, cy, depth_scale)")
    if depth_scale is None:
        depth_scale = DEFAULT_DEPTH_SCALE

    color_path = _first_existing(root / "color", name, _COLOR_EXTS, "colour")
    rgb = _to_rgb(_read_image(color_path, "colour", max_pixels), color_path)

    depth_path = _first_existing(root / "depth", name, (".png", ".tiff", ".tif"), "depth")
    raw_depth = _read_image(depth_path, "depth", max_pixels)
    if raw_depth.ndim == 2 and raw_depth.dtype == np.uint16:
        depth_m = depth_to_metres(raw_depth, depth_scale)
    elif raw_depth.ndim == 2 and raw_depth.dtype == np.float32 and depth_path.suffix.lower() != ".png":
        depth_m, depth_scale = raw_depth, None
    else:
        raise FrameError(f"{depth_path}: depth must be a uint16 single-channel PNG (or a float32 TIFF in "
                         f"metres), got shape {raw_depth.shape} dtype {raw_depth.dtype}")
    depth_m = _check_depth(depth_m, depth_path)
    files = {"color": color_path, "depth": depth_path}

    if detections is not None:
        _check_same_size([(color_path, rgb), (depth_path, depth_m)])
        instances, instance_masks, instance_mask = _instances_from_detections(
            Path(detections), rgb.shape[:2], categories, category_names)
        files["detections"] = Path(detections)
        return Frame(path=name, rgb=rgb, depth_m=depth_m, instance_mask=instance_mask, instances=instances,
                     intrinsics=intrinsics, instance_masks=instance_masks, depth_scale=depth_scale, files=files)

    mask_path = _first_existing(root / "masks", name, (".png",), "mask")
    raw_mask = _read_image(mask_path, "mask", max_pixels)
    if raw_mask.ndim == 3:
        if not all(np.array_equal(raw_mask[:, :, 0], raw_mask[:, :, c]) for c in range(1, raw_mask.shape[2])):
            raise FrameError(f"{mask_path}: mask must be single-channel instance ids (got {raw_mask.shape[2]} "
                             f"channels that differ)")
        raw_mask = raw_mask[:, :, 0]
    if raw_mask.dtype not in (np.uint8, np.uint16):
        raise FrameError(f"{mask_path}: mask must be 8- or 16-bit instance ids, got {raw_mask.dtype}")
    instance_mask = raw_mask.astype(np.int32)
    _check_same_size([(color_path, rgb), (depth_path, depth_m), (mask_path, instance_mask)])
    files["mask"] = mask_path

    # labels.json for every frame, labels/<name>.json merged over it (per-frame wins per id).
    label_paths = [path for path in (root / "labels.json", root / "labels" / f"{name}.json") if path.is_file()]
    if not label_paths:
        raise FrameError(f"{root / 'labels' / (name + '.json')}: missing labels (need it or {root / 'labels.json'})")
    labels: dict[int, str] = {}
    for path in label_paths:
        labels.update(_read_labels_file(path, categories))
    files["labels"] = label_paths[-1]
    label_names = " or ".join(path.relative_to(root).as_posix() for path in label_paths)

    warnings = []
    instances = []
    for instance_id in (int(v) for v in np.unique(instance_mask) if v != 0):
        if instance_id not in labels:
            warnings.append(f"{mask_path.relative_to(root).as_posix()}: instance id {instance_id} has no label "
                            f"in {label_names}; skipped")
            continue
        bbox = mask_bbox(instance_mask == instance_id)
        instances.append(Instance(instance_id, labels[instance_id], bbox, 1.0))
    return Frame(path=name, rgb=rgb, depth_m=depth_m, instance_mask=instance_mask, instances=instances,
                 intrinsics=intrinsics, gt=None, warnings=warnings, depth_scale=depth_scale, files=files)


# ------------------------------------------------------------------------------------- detections
def _instances_from_detections(
    path: Path, image_hw: tuple[int, int], categories: Sequence[str], category_names: Mapping[int, str] | None
) -> tuple[list[Instance], dict[int, np.ndarray], np.ndarray]:
    """Instances (ids 1.. in file order), their masks and the combined id map of a detections file.

    Category names are matched to ``categories`` ignoring case (an unknown one is kept as written: the
    caller reports that object). An empty mask keeps the box (0, 0, 0, 0) and is reported by the caller.
    """
    if not path.is_file():
        raise FrameError(f"{path}: missing detections file")
    try:
        detections = read_detections(path, image_hw, category_names)
    except DetectionError as exc:
        raise FrameError(str(exc)) from None
    known = {c.lower(): c for c in categories}
    instances, masks = [], {}
    combined = np.zeros(image_hw, dtype=np.int32)
    for number, detection in enumerate(detections, start=1):
        masks[number] = detection.mask
        combined[detection.mask] = number
        bbox = mask_bbox(detection.mask) or (0, 0, 0, 0)
        instances.append(Instance(number, known.get(detection.category.lower(), detection.category), bbox,
                                  detection.score))
    return instances, masks, combined
