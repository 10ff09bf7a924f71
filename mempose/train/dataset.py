"""The training Dataset: one random ground-truth instance per frame (AG-Pose recipe), from NOCS-layout
roots or benchmark-layout roots (HouseCat6D; :mod:`mempose.data.benchmark_layouts`).

Every sample goes through :func:`mempose.data.preprocess.instance_inputs`, the function the CPU
runtime calls, so training and deployment see identical crops, points and pixel indices. On top of
it come AG-Pose's training-only steps: Gaussian point noise (sigma 1 mm, clipped at 5 mm), a
ColorJitter-like colour jitter and ``rgb_add_noise`` (both re-written with NumPy/OpenCV), and the
symmetric-rotation canonicalisation of the labels. The geometric augmentation is not here: it
happens inside the network (``mempose.model.network.PointAugmentation``).

Determinism: the randomness of item ``index`` in epoch ``epoch`` comes from one
``np.random.default_rng((seed, epoch, index))``, drawn in a fixed order (instance order, point
sampling, point noise, colour jitter, ``rgb_add_noise``), so an item is a pure function of
(seed, epoch, index) and a resumed run reproduces it exactly. Call :meth:`NocsTrainDataset.set_epoch`
at the start of each epoch.

Labels (column-vector convention, camera frame, metres): ``p_cam = R (s * p_nocs) + t``.
"""
from __future__ import annotations

import logging
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from mempose.categories import BUILTIN_CATEGORY_SETS, NOCS, CategorySet

# SYMMETRIC_CATEGORIES: the NOCS categories whose rotation about the object y-axis is free (AG-Pose sym_ids
# 0, 1, 3), re-exported. The labels of a set's symmetry "y" classes are canonicalised (the NOCS set's are
# these); the mug keeps its labelled yaw, whatever its handle visibility (AG-Pose), unless the dataset is
# asked for ``symmetric_hidden_handle``.
from mempose.conventions import (
    DEFAULT_IMAGE_SIZE,
    DEFAULT_MIN_VALID_POINTS,
    DEFAULT_NUM_POINTS,
    SYMMETRIC_CATEGORIES,
    Intrinsics,
)
from mempose.data.benchmark_layouts import (
    BENCHMARKS,
    detect_benchmark_layout,
    find_benchmark_frames,
    read_benchmark_frame,
)
from mempose.data.frames import Frame, FrameError, find_nocs_frames, read_nocs_coord, read_nocs_frame
from mempose.data.preprocess import InstanceError, instance_inputs, normalise_rgb, prepare_depth

__all__ = [
    "SYMMETRIC_CATEGORIES",
    "NocsTrainDataset",
    "canonical_symmetric_rotation",
    "color_jitter",
    "rgb_add_noise",
]

logger = logging.getLogger(__name__)

# Categories whose _coord.png may be in another NOCS frame than the label: REAL275 / CAMERA25 mug
# labels (DPDN / SPD) are re-centred on the body axis and rescaled, their coord maps are not.
COORD_FRAME_FIT_CATEGORIES: tuple[str, ...] = ("mug",)
POINT_NOISE_SIGMA = 0.001  # metres
POINT_NOISE_CLIP = 0.005  # metres


def training_category_set(categories: CategorySet | Sequence[str]) -> CategorySet:
    """The set a dataset labels with: a :class:`CategorySet` as given, or the built-in set with exactly
    these names in this order (a user set must be passed as the set: its symmetries are not in names)."""
    if isinstance(categories, CategorySet):
        return categories
    names = tuple(categories)
    for builtin in BUILTIN_CATEGORY_SETS.values():
        if builtin.names == names:
            return builtin
    raise ValueError(f"categories {list(names)} are not the names of a built-in category set "
                     f"({', '.join(BUILTIN_CATEGORY_SETS)}); pass the CategorySet itself")


def canonical_symmetric_rotation(rotation: np.ndarray) -> np.ndarray:
    """Remove the free yaw of a y-symmetric object: ``R S`` with S a rotation about the object y-axis.

    With ``a_x = R00 + R22``, ``a_y = R02 - R20`` and ``r = sqrt(a_x^2 + a_y^2)`` (AG-Pose),
    ``S = [[a_x/r, 0, -a_y/r], [0, 1, 0], [a_y/r, 0, a_x/r]]``. Among all ``R Ry(psi)`` this is the
    one that maximises ``(R')00 + (R')22``; every yaw variant of ``R`` maps to the same matrix and
    the y column (the symmetry axis) is unchanged. When ``r`` is ~0 (the x-z block is a reflection
    of itself, every yaw ties) ``R`` is returned unchanged instead of AG-Pose's NaN.

    Args:
        rotation: (3, 3) rotation, columns = object axes in the camera frame.

    Returns:
        (3, 3) rotation of the same dtype.
    """
    rot = np.asarray(rotation, dtype=np.float64)
    a_x = rot[0, 0] + rot[2, 2]
    a_y = rot[0, 2] - rot[2, 0]
    norm = math.hypot(a_x, a_y)
    if norm < 1e-8:
        return np.array(rotation, copy=True)
    cos, sin = a_x / norm, a_y / norm
    yaw_fix = np.array([[cos, 0.0, -sin], [0.0, 1.0, 0.0], [sin, 0.0, cos]])
    return (rot @ yaw_fix).astype(np.asarray(rotation).dtype)


# ------------------------------------------------------------------------------ colour jitter
def _to_uint8(image: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def _grayscale(image: np.ndarray) -> np.ndarray:
    """(H, W) float32 ITU-R 601 luma of an RGB uint8 image (PIL's 'L' weights)."""
    rgb = image.astype(np.float32)
    return rgb[:, :, 0] * 0.299 + rgb[:, :, 1] * 0.587 + rgb[:, :, 2] * 0.114


def _blend(image: np.ndarray, degenerate: np.ndarray | float, factor: float) -> np.ndarray:
    """``degenerate + factor * (image - degenerate)``, as PIL's ImageEnhance, rounded to uint8."""
    return _to_uint8(degenerate + factor * (image.astype(np.float32) - degenerate))


def adjust_brightness(image: np.ndarray, factor: float) -> np.ndarray:
    return _blend(image, 0.0, factor)


def adjust_contrast(image: np.ndarray, factor: float) -> np.ndarray:
    return _blend(image, float(_grayscale(image).mean()), factor)


def adjust_saturation(image: np.ndarray, factor: float) -> np.ndarray:
    return _blend(image, _grayscale(image)[:, :, None], factor)


def adjust_hue(image: np.ndarray, shift: float) -> np.ndarray:
    """Rotate the hue by ``shift`` turns (in [-0.5, 0.5]) on OpenCV's full-range 8-bit HSV."""
    hsv = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2HSV_FULL)
    hue = hsv[:, :, 0].astype(np.int32) + int(round(shift * 255))
    hsv[:, :, 0] = np.mod(hue, 256).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB_FULL)


def color_jitter(
    image: np.ndarray,
    rng: np.random.Generator,
    brightness: float = 0.4,
    contrast: float = 0.4,
    saturation: float = 0.4,
    hue: float = 0.3,
) -> np.ndarray:
    """torchvision ``ColorJitter(0.4, 0.4, 0.4, 0.3)`` semantics on an (H, W, 3) uint8 RGB image.

    The four adjustments run in a random order with factors U(1 - b, 1 + b) (brightness, contrast,
    saturation) and a hue shift U(-h, h) turns; each step rounds back to uint8 as the PIL path does.
    """
    order = rng.permutation(4)
    factors = (
        rng.uniform(max(0.0, 1 - brightness), 1 + brightness),
        rng.uniform(max(0.0, 1 - contrast), 1 + contrast),
        rng.uniform(max(0.0, 1 - saturation), 1 + saturation),
        rng.uniform(-hue, hue),
    )
    steps = (adjust_brightness, adjust_contrast, adjust_saturation, adjust_hue)
    out = np.asarray(image, dtype=np.uint8)
    for op in order:
        out = steps[op](out, factors[op])
    return out


def _motion_blur(image: np.ndarray, angle_deg: float, length: int) -> np.ndarray:
    """Average along a line of ``length`` pixels from each pixel in direction ``angle_deg``."""
    size = 2 * length + 1
    kernel = np.zeros((size, size), dtype=np.float32)
    end = (int(round(length + length * math.cos(math.radians(angle_deg)))),
           int(round(length + length * math.sin(math.radians(angle_deg)))))
    cv2.line(kernel, (length, length), end, 1.0)
    kernel /= kernel.sum()
    return cv2.filter2D(image, -1, kernel)


def rgb_add_noise(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """AG-Pose's ``rgb_add_noise`` on an (H, W, 3) uint8 RGB image, driven by ``rng``.

    Always: HSV saturation x U(1.25, 1.45) and value x U(1.15, 1.35). Then with p 0.2 each a
    sharpening kernel, a linear motion blur (length 1-15 px, random angle) and a Gaussian blur
    (3x3 with p 0.8, else 5x5, sigma U(0, 1)); Gaussian pixel noise with sigma randint(15)
    (p 0.8) or randint(25); with p 0.2 extra N(0, 7) noise.
    (AG-Pose converts with COLOR_BGR2HSV on RGB data; saturation and value do not depend on the
    channel order, so the RGB conversion used here scales the same quantities.)
    """
    hsv = cv2.cvtColor(np.ascontiguousarray(image, dtype=np.uint8), cv2.COLOR_RGB2HSV).astype(np.float32)
    hsv[:, :, 1] = np.floor(hsv[:, :, 1] * rng.uniform(1.25, 1.45))
    hsv[:, :, 2] = np.floor(hsv[:, :, 2] * rng.uniform(1.15, 1.35))
    out = cv2.cvtColor(np.clip(hsv, 0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB)

    if rng.random() > 0.8:
        kernel = -np.ones((3, 3), dtype=np.float32)
        kernel[1, 1] = rng.random() * 3 + 9
        out = cv2.filter2D(out, -1, kernel / kernel.sum())
    if rng.random() > 0.8:
        angle = int(rng.random() * 360)
        length = int(rng.random() * 15) + 1
        out = _motion_blur(out, angle, length)
    if rng.random() > 0.8:
        ksize = (3, 3) if rng.random() > 0.2 else (5, 5)
        out = cv2.GaussianBlur(out, ksize, rng.random())
    sigma = rng.integers(15) if rng.random() > 0.2 else rng.integers(25)
    noisy = out.astype(np.float32) + rng.standard_normal(out.shape, dtype=np.float32) * np.float32(sigma)
    out = np.clip(noisy, 0, 255).astype(np.uint8)
    if rng.random() > 0.8:
        noisy = out.astype(np.float32) + rng.normal(0.0, 7.0, size=out.shape).astype(np.float32)
        out = np.clip(noisy, 0, 255).astype(np.uint8)
    return out


def _fit_similarity(source: np.ndarray, target: np.ndarray, keep: np.ndarray, threshold: float,
                    rounds: int = 3) -> np.ndarray:
    """``a * source + b`` with the isotropic scale a and offset b fitted to ``target`` (least squares).

    Maps coord-map values given in the tight-box NOCS frame onto the label's NOCS frame (the mug
    case). Refitted on the points within ``threshold`` so that bad depths do not pull the fit;
    returns ``source`` unchanged when fewer than 8 points support a fit.

    Args:
        source, target: (N, 3) NOCS positions; keep: (N,) bool points that may take part.
    """
    support = keep.copy()
    fitted = source
    for _ in range(rounds):
        if support.sum() < 8:
            return source
        src, dst = source[support], target[support]
        src_mean, dst_mean = src.mean(axis=0), dst.mean(axis=0)
        spread = ((src - src_mean) ** 2).sum()
        if spread < 1e-12:
            return source
        gain = ((src - src_mean) * (dst - dst_mean)).sum() / spread
        fitted = gain * (source - src_mean) + dst_mean
        support = keep & (np.linalg.norm(fitted - target, axis=1) < threshold)
    return fitted


def nocs_box_distance(nocs: np.ndarray, nocs_size: np.ndarray) -> np.ndarray:
    """(N,) Euclidean distance of NOCS positions to the solid box of extents ``nocs_size`` centred at the
    origin (0 inside it)."""
    excess = np.abs(np.asarray(nocs, dtype=np.float64)) - np.asarray(nocs_size, dtype=np.float64) / 2
    return np.linalg.norm(np.maximum(excess, 0.0), axis=-1)


# -------------------------------------------------------------------------------------- dataset
class NocsTrainDataset(Dataset):
    """Training frames: NOCS-layout roots (every ``*_color.png`` with depth, ``_mask.png`` and ``_label.pkl``)
    and benchmark-layout roots (a root :func:`~mempose.data.benchmark_layouts.detect_benchmark_layout`
    names, e.g. HouseCat6D scenes: every frame it lists, read with its own intrinsics and labels).

    Item ``index`` reads frame ``index`` and picks one of its ground-truth instances at random; if
    that instance has fewer than ``min_points`` valid pixels the next instance of a random order is
    tried, then the next frame (``index + 1``, ...), all with the same generator, so the fallback is
    deterministic too (each fallback is logged).

    Args:
        roots: dataset roots (NOCS layout, searched recursively, or a benchmark layout, detected per
            root); a single path is accepted. A benchmark root's files are numbered by its layout's
            category set (``BENCHMARKS[layout].category_set``): it must be the model's set
            (``categories``), else ValueError naming both (a HouseCat6D root needs ``housecat6d``).
        num_points: N, points per sample.
        image_size: side of the RGB crop.
        augment: point noise and colour augmentation (the labels never change).
        seed: non-negative base seed.
        intrinsics: one camera for all roots, one per root, or None to use
            :func:`mempose.data.frames.guess_nocs_intrinsics` (``camera.json`` at the root, else
            CAMERA25 under a ``camera`` folder, else REAL275). A benchmark root has its own per-scene
            intrinsics: giving one for it is a ValueError.
        inlier_threshold: NOCS-space distance below which a point counts as an inlier (AG-Pose
            ``outlier_th`` 0.1).
        min_points: instances with fewer valid pixels are skipped.
        fill_holes: IP-Basic depth completion before sampling (AG-Pose: yes).
        categories: the model's category set (``MemPoseConfig.category_set``), or the names of a
            built-in set in network order (the set's names are the network ids; its symmetry "y"
            classes get canonicalised labels).
        depth_cache_bytes: keep the hole-filled depth of frames in memory up to this many bytes (the
            fill is deterministic and the costliest step of an item; 0 = no cache). Frames past the
            budget are filled every time, so memory stays bounded whatever the dataset's size.
        symmetric_hidden_handle: also canonicalise the label of a handle-rule object (the NOCS mug)
            whose ``handle_visibility`` is 0, as for a symmetry "y" class. Its yaw cannot be seen, and
            the evaluation scores it as y-symmetric (:meth:`mempose.categories.Category.is_y_symmetric`);
            labelled as is (AG-Pose, the default) it asks the network for a yaw nothing in the input
            shows, and for NOCS that depend on it.
        instance_weights: class name -> weight (> 0) for picking a frame's instance: an item is one
            instance of its frame, drawn uniformly (AG-Pose, the default: none given); with weights, an
            instance of a class of weight ``w`` is drawn ``w`` times as often as one of weight 1 (classes
            not named weigh 1). It shifts the training mix toward a class, e.g. the mug, whose yaw rests
            on a small part, without repeating frames (:meth:`instance_order`).

    Item (dict; tensors unless noted):
        ``rgb`` (3, S, S) float32 ImageNet-normalised; ``points`` (N, 3) float32 camera frame metres;
        ``choose_idx`` (N,) int64 in the S x S grid; ``category`` () int64; ``rotation`` (3, 3)
        float32 (canonicalised for the set's symmetry "y" classes: NOCS bottle/bowl/can; with
        ``symmetric_hidden_handle`` also for a hidden-handle mug); ``translation`` (3,) float32 metres; ``size``
        (3,) float32 metric box extents (scale * sizes); ``point_mask`` (N,) bool inliers;
        ``handle_visibility`` () int64; ``stem`` str ``<root>/<stem>``.

    ``point_mask`` substitutes AG-Pose's CAD-model test (distance of the point's NOCS position to
    the nearest model point < 0.1) with the frame's own NOCS map: a point is an inlier when its NOCS
    position ``R^T (p - t) / scale`` (label R before canonicalisation, the frame the coord map is in)
    lies within ``inlier_threshold`` of the ``_coord.png`` value at its pixel (a background coord
    pixel makes it an outlier). For mugs, whose REAL275 / CAMERA25 labels are re-centred and rescaled
    relative to the coord map's tight-box frame (docs/data_formats.md), the coord values are first
    mapped onto the label frame by a fitted isotropic scale + offset. NOCS-layout frames without
    ``_coord.png`` get all True.

    Benchmark roots have no coord maps, so their ``point_mask`` comes from the label's pose alone: a
    point is an inlier when its NOCS position lies within ``inlier_threshold`` of the label's NOCS box
    (``sizes``, centred at the origin). The object lies inside its box, so the distance to the box is
    at most the distance to the object: every point this calls an outlier is one for AG-Pose's model
    test too, but a point in the box's empty space near the object (off the surface) still counts as
    an inlier. It removes background and mask-bleed points, not fine model misfits.
    """

    def __init__(
        self,
        roots: Sequence[str | os.PathLike] | str | os.PathLike,
        num_points: int = DEFAULT_NUM_POINTS,
        image_size: int = DEFAULT_IMAGE_SIZE,
        augment: bool = True,
        seed: int = 0,
        *,
        intrinsics: Intrinsics | Sequence[Intrinsics] | None = None,
        inlier_threshold: float = 0.1,
        min_points: int = DEFAULT_MIN_VALID_POINTS,
        fill_holes: bool = True,
        categories: CategorySet | Sequence[str] = NOCS,
        depth_cache_bytes: int = 0,
        symmetric_hidden_handle: bool = False,
        instance_weights: Mapping[str, float] | None = None,
    ) -> None:
        if isinstance(roots, (str, os.PathLike)):
            roots = [roots]
        self.roots = [Path(r) for r in roots]
        if not self.roots:
            raise ValueError("NocsTrainDataset needs at least one dataset root")
        if seed < 0:
            raise ValueError(f"seed must be non-negative, got {seed}")
        if isinstance(intrinsics, Intrinsics) or intrinsics is None:
            self.root_intrinsics = [intrinsics] * len(self.roots)
        else:
            self.root_intrinsics = list(intrinsics)
            if len(self.root_intrinsics) != len(self.roots):
                raise ValueError(f"{len(self.root_intrinsics)} intrinsics for {len(self.roots)} roots")
        self.num_points = int(num_points)
        self.image_size = int(image_size)
        self.augment = bool(augment)
        self.seed = int(seed)
        self.inlier_threshold = float(inlier_threshold)
        self.min_points = int(min_points)
        self.fill_holes = bool(fill_holes)
        self.category_set = training_category_set(categories)
        self.categories = self.category_set.names
        self.symmetric_categories = self.category_set.y_symmetric_names
        self.symmetric_hidden_handle = bool(symmetric_hidden_handle)
        self.instance_weights = {str(name): float(w) for name, w in (instance_weights or {}).items()}
        for name, weight in self.instance_weights.items():
            if name not in self.categories:
                raise ValueError(f"instance weight for {name!r}: not a class of the set "
                                 f"{self.category_set.label} ({', '.join(self.categories)})")
            if not (math.isfinite(weight) and weight > 0):
                raise ValueError(f"instance weight {name}={weight!r}: must be a finite number above 0")
        self.epoch = 0
        self.depth_cache_bytes = int(depth_cache_bytes)
        self._depth_cache: dict[int, np.ndarray] = {}
        self._depth_cache_used = 0
        self.frames: list[tuple[int, str]] = []
        # per root: its benchmark layout (mempose.data.benchmark_layouts), None for the NOCS layout
        self.root_layouts: list[str | None] = [detect_benchmark_layout(root) for root in self.roots]
        for root_index, (root, layout) in enumerate(zip(self.roots, self.root_layouts)):
            if layout is not None:
                self._check_benchmark_root(root, layout, self.root_intrinsics[root_index])
            try:
                if layout is not None:  # a frame without its label is skipped when read (logged)
                    self.frames.extend((root_index, s) for s in find_benchmark_frames(layout, root))
                    continue
                stems = find_nocs_frames(root)
            except FrameError as exc:
                raise ValueError(str(exc)) from exc
            self.frames.extend((root_index, s) for s in stems if (root / f"{s}_label.pkl").is_file())
        if not self.frames:
            raise ValueError(f"no training frames (colour + depth + mask + _label.pkl) under "
                             f"{', '.join(str(r) for r in self.roots)}")

    def _check_benchmark_root(self, root: Path, layout: str, intrinsics: Intrinsics | None) -> None:
        layout_set = BENCHMARKS[layout].category_set
        if layout_set != self.category_set:
            raise ValueError(f"{root}: a {layout}-layout root, its labels numbered by the category set "
                             f"{layout_set.label}; the model's set is {self.category_set.label} (train on it with "
                             f"--categories {layout_set.name})")
        if intrinsics is not None:
            raise ValueError(f"{root}: a {layout}-layout root has its own intrinsics per scene; give none for it")

    def __len__(self) -> int:
        return len(self.frames)

    def set_epoch(self, epoch: int) -> None:
        """Select the randomness of epoch ``epoch`` (non-negative) for all following items."""
        if epoch < 0:
            raise ValueError(f"epoch must be non-negative, got {epoch}")
        self.epoch = int(epoch)

    def item_rng(self, index: int) -> np.random.Generator:
        """The generator item ``index`` of the current epoch draws from."""
        return np.random.default_rng((self.seed, self.epoch, int(index)))

    def read_frame(self, frame_index: int) -> Frame:
        root_index, stem = self.frames[frame_index]
        layout = self.root_layouts[root_index]
        if layout is not None:  # numbered by the layout's set, which __init__ checked is the model's
            return read_benchmark_frame(layout, self.roots[root_index], stem)
        # class ids by the set's numbering; the NOCS set keeps the reader's NOCS numbering (and messages)
        by_set = {} if self.category_set == NOCS else {"category_set": self.category_set}
        return read_nocs_frame(self.roots[root_index], stem, intrinsics=self.root_intrinsics[root_index],
                               categories=self.categories, **by_set)

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} frames")
        index = int(index) % len(self)
        rng = self.item_rng(index)
        for attempt in range(len(self)):
            frame_index = (index + attempt) % len(self)
            try:
                item = self._sample_frame(frame_index, rng)
            except FrameError as exc:
                logger.warning("skipping frame %s: %s", self._name(frame_index), exc)
                continue
            if item is not None:
                return item
            logger.info("frame %s has no instance with >= %d valid points; using the next frame",
                        self._name(frame_index), self.min_points)
        raise RuntimeError(f"no frame of the dataset has an instance with >= {self.min_points} valid points")

    def _name(self, frame_index: int) -> str:
        root_index, stem = self.frames[frame_index]
        return (self.roots[root_index] / stem).as_posix()

    def _sample_frame(self, frame_index: int, rng: np.random.Generator) -> dict[str, Any] | None:
        frame = self.read_frame(frame_index)
        if frame.gt is None:
            raise FrameError(f"{self._name(frame_index)}: no _label.pkl")
        depth = self._prepared_depth(frame_index, frame)
        for k in self.instance_order(frame, rng):
            instance = frame.instances[int(k)]
            try:
                inputs = instance_inputs(frame.rgb, depth, frame.mask_of(instance), instance.bbox, frame.intrinsics,
                                         num_points=self.num_points, image_size=self.image_size, rng=rng,
                                         min_points=self.min_points, fill_holes=False)
            except InstanceError as exc:
                logger.info("frame %s instance %d skipped: %s", self._name(frame_index), instance.instance_id, exc)
                continue
            return self._make_item(frame_index, frame, int(k), inputs, rng)
        return None

    def instance_order(self, frame: Frame, rng: np.random.Generator) -> np.ndarray:
        """The order in which ``frame``'s instances are tried (the item is the first usable one).

        Without ``instance_weights``: a uniform permutation. With them: a weighted draw without
        replacement, each next instance taken with probability proportional to its class's weight among
        those left (Efraimidis-Spirakis: the instances sorted by ``log(u) / w``, u uniform in [0, 1)).
        """
        if not self.instance_weights:
            return rng.permutation(len(frame.instances))
        weights = np.array([self.instance_weights.get(inst.category, 1.0) for inst in frame.instances])
        with np.errstate(divide="ignore"):  # u = 0 gives -inf: tried last
            keys = np.log(rng.random(len(weights))) / weights
        return np.argsort(-keys, kind="stable")

    def _prepared_depth(self, frame_index: int, frame: Frame) -> np.ndarray:
        cached = self._depth_cache.get(frame_index)
        if cached is not None:
            return cached
        depth = prepare_depth(frame.depth_m, fill_holes=self.fill_holes)
        if self._depth_cache_used + depth.nbytes <= self.depth_cache_bytes:
            depth.setflags(write=False)  # shared by later items: nothing may write into it
            self._depth_cache[frame_index] = depth
            self._depth_cache_used += depth.nbytes
        return depth

    def _make_item(self, frame_index: int, frame: Frame, k: int, inputs: dict[str, Any],
                   rng: np.random.Generator) -> dict[str, Any]:
        gt = frame.gt
        category = frame.instances[k].category
        rotation = np.asarray(gt["rotations"][k], dtype=np.float64)
        translation = np.asarray(gt["translations"][k], dtype=np.float64)
        scale = float(gt["scales"][k])
        size = (scale * np.asarray(gt["sizes"][k], dtype=np.float64)).astype(np.float32)

        points = inputs["points"]
        rgb = inputs["rgb"]
        if self.augment:
            noise = np.clip(POINT_NOISE_SIGMA * rng.standard_normal(points.shape), -POINT_NOISE_CLIP, POINT_NOISE_CLIP)
            points = (points + noise).astype(np.float32)
            crop = color_jitter(inputs["rgb_crop"], rng)
            rgb = normalise_rgb(rgb_add_noise(crop, rng))

        point_mask = self._inliers(frame_index, frame, category, points, inputs, rotation, translation, scale,
                                   np.asarray(gt["sizes"][k], dtype=np.float64))
        handle_visibility = int(gt["handle_visibility"][k])
        yaw_free = (self.category_set.category(category).is_y_symmetric(handle_visibility != 0)
                    if self.symmetric_hidden_handle else category in self.symmetric_categories)
        label_rotation = canonical_symmetric_rotation(rotation) if yaw_free else rotation
        return {
            "rgb": torch.from_numpy(np.ascontiguousarray(rgb, dtype=np.float32)),
            "points": torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32)),
            "choose_idx": torch.from_numpy(np.ascontiguousarray(inputs["choose_idx"], dtype=np.int64)),
            "category": torch.tensor(self.categories.index(category), dtype=torch.int64),
            "rotation": torch.from_numpy(label_rotation.astype(np.float32)),
            "translation": torch.from_numpy(translation.astype(np.float32)),
            "size": torch.from_numpy(size),
            "point_mask": torch.from_numpy(point_mask),
            "handle_visibility": torch.tensor(handle_visibility, dtype=torch.int64),
            "stem": self._name(frame_index),
        }

    def _inliers(self, frame_index: int, frame: Frame, category: str, points: np.ndarray, inputs: dict[str, Any],
                 rotation: np.ndarray, translation: np.ndarray, scale: float, nocs_size: np.ndarray) -> np.ndarray:
        """``point_mask`` by the class docstring's rule (coord map; the pose alone on benchmark roots)."""
        root_index, stem = self.frames[frame_index]
        # Row-vector form of R^T (p - t) / s.
        nocs = ((points.astype(np.float64) - translation) @ rotation) / max(scale, 1e-12)
        if self.root_layouts[root_index] is not None:
            return nocs_box_distance(nocs, nocs_size) < self.inlier_threshold
        coord = read_nocs_coord(self.roots[root_index], stem)
        if coord is None:
            return np.ones(len(points), dtype=bool)
        coords, valid = coord
        if coords.shape[:2] != frame.rgb.shape[:2]:
            raise FrameError(f"{self._name(frame_index)}_coord.png: size {coords.shape[:2]} differs from the "
                             f"colour image {frame.rgb.shape[:2]}")
        rows, cols = inputs["pixel_rows"], inputs["pixel_cols"]
        reference = coords[rows, cols].astype(np.float64)
        keep = valid[rows, cols]
        if category in COORD_FRAME_FIT_CATEGORIES:
            reference = _fit_similarity(reference, nocs, keep, self.inlier_threshold)
        distance = np.linalg.norm(nocs - reference, axis=1)
        return keep & (distance < self.inlier_threshold)
