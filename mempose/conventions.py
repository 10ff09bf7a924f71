"""The conventions every part of mempose shares, in one torch-free leaf module (NumPy only).

Training (``mempose.model``, ``mempose.train``), export, the CPU runtime, the data readers, the memory
bank and the evaluator import these names from here; the only mempose module imported here is the leaf
:mod:`mempose.categories` (the category sets; the NOCS names below are views of its ``nocs`` set).

Frames and units
----------------
* Camera frame: OpenCV's (x right, y down, z forward), metres. Pixel (row v, column u) with depth z
  back-projects to ``x = (u - cx) z / fx``, ``y = (v - cy) z / fy`` (no half-pixel offset).
* Depth is registered to the colour image, and the intrinsics are the colour camera's.
* Object pose: column vectors, ``p_cam = R (size * p_nocs_unit) + t``; ``T`` is the 4x4 rigid
  transform camera <- object (``[[R, t], [0, 0, 0, 1]]``) and ``sRT`` the NOCS form
  ``[[|size| R, t], [0, 0, 0, 1]]`` (the scale is the box diagonal). ``size`` is the metric box extents.
* NOCS canonical frame: y up, +x the object's front (mug handle, camera lens on +x, laptop screen at -x).

Categories
----------
Categories are named; datasets number them with class ids (NOCS: 1-based in the order below). Code maps
names to ids with :func:`nocs_class_id` (or a model's :class:`mempose.categories.CategorySet`), never by a
model's own index. Which categories a model knows is its category set (``mempose.categories``).
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Literal, get_args

import numpy as np

from mempose.categories import NOCS

__all__ = [
    "BACKENDS",
    "Backend",
    "CAMERA25_INTRINSICS",
    "DEFAULT_DEPTH_SCALE",
    "DEFAULT_IMAGE_SIZE",
    "DEFAULT_MAX_DEPTH",
    "DEFAULT_MIN_VALID_POINTS",
    "DEFAULT_NUM_POINTS",
    "FPS_NPOINTS",
    "GUMBEL_EPS",
    "Intrinsics",
    "MEMORY_MODES",
    "MEMORY_STRATEGIES",
    "MemoryMode",
    "MemoryStrategy",
    "NOCS_CATEGORIES",
    "NOCS_CLASS_IDS",
    "PRECISIONS",
    "Precision",
    "REAL275_INTRINSICS",
    "RGB_MEAN",
    "RGB_STD",
    "SYMMETRIC_CATEGORIES",
    "nocs_class_id",
    "nocs_category",
]

# ------------------------------------------------------------------------------------- categories
# The NOCS set (REAL275, CAMERA25) is data in mempose.categories; these names are its views.
# NOCS category order; label files store class_id = index + 1.
NOCS_CATEGORIES: tuple[str, ...] = NOCS.names
NOCS_CLASS_IDS: dict[str, int] = NOCS.class_ids
# Rotationally symmetric about the object's y axis (NOCS / AG-Pose): their yaw is undefined.
SYMMETRIC_CATEGORIES: tuple[str, ...] = NOCS.y_symmetric_names


def nocs_class_id(category: str) -> int:
    """NOCS class id of a category name (``mug`` -> 6); ValueError for a name outside NOCS."""
    try:
        return NOCS_CLASS_IDS[category]
    except KeyError:
        raise ValueError(f"{category!r} is not a NOCS category {NOCS_CATEGORIES}") from None


def nocs_category(class_id: int) -> str:
    """Category name of a NOCS class id (6 -> ``mug``); ValueError outside 1..6."""
    if not 1 <= int(class_id) <= len(NOCS_CATEGORIES):
        known = ", ".join(f"{i} {name}" for name, i in NOCS_CLASS_IDS.items())
        raise ValueError(f"unknown NOCS class id {class_id} (known: {known})")
    return NOCS_CATEGORIES[int(class_id) - 1]


# ---------------------------------------------------------------------------------- preprocessing
# ImageNet normalisation of the RGB crop (AG-Pose, DINOv2): RGB / 255, then (x - mean) / std.
RGB_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
RGB_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)
DEFAULT_IMAGE_SIZE = 224  # square crop fed to the network
DEFAULT_NUM_POINTS = 1024  # N points per object
DEFAULT_MIN_VALID_POINTS = 16  # fewer valid depth pixels in a mask: the object is not posed
DEFAULT_MAX_DEPTH = 3.0  # metres: AG-Pose's IP-Basic hole-filling limit; farther depth is ignored
DEFAULT_DEPTH_SCALE = 0.001  # metres per unit of a uint16 depth PNG (millimetres)
# FPS chain of PointNet++'s four set-abstraction levels (each indexes the previous level).
FPS_NPOINTS: tuple[int, ...] = (512, 256, 128, 64)

# ------------------------------------------------------------------------------------------ memory
# Each tuple is its Literal's values (one list to edit): the tuples check arguments at run time.
MemoryMode = Literal["frozen", "update"]  # frozen: the paper's inference protocol
MEMORY_MODES: tuple[str, ...] = get_args(MemoryMode)
MemoryStrategy = Literal["merge", "merge_gumbel", "merge_topk", "fifo"]
MEMORY_STRATEGIES: tuple[str, ...] = get_args(MemoryStrategy)
GUMBEL_EPS = 1e-12  # uniforms are clamped to [eps, 1 - eps] before -log(-log(u))

# ------------------------------------------------------------------------------------------ runtime
# How PoseSession runs the graphs: the engine, and the weights' number format (bf16: OpenVINO only).
Backend = Literal["onnxruntime", "openvino"]
BACKENDS: tuple[str, ...] = get_args(Backend)
Precision = Literal["fp32", "int8", "bf16"]
PRECISIONS: tuple[str, ...] = get_args(Precision)
# How R and t come out of the pose head (mempose.geometry.pose_solver): "regression" = its regressed R
# and t (the paper's); "umeyama" = the similarity fit of its keypoint NOCS to the keypoints where the
# fit's RMS residual is at most UMEYAMA_MAX_RESIDUAL of the box diagonal, else the regression.
PoseSolver = Literal["regression", "umeyama"]
POSE_SOLVERS: tuple[str, ...] = get_args(PoseSolver)
DEFAULT_POSE_SOLVER: PoseSolver = "regression"
UMEYAMA_MAX_RESIDUAL = 0.05  # chosen on validation frames, not the held-out set (docs/shipped_model.md)


# -------------------------------------------------------------------------------------- intrinsics
@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of the colour camera in pixels: focal lengths ``fx``, ``fy``, principal point
    ``cx``, ``cy`` (see the module docstring for the projection).

    ``Intrinsics.REAL275`` and ``Intrinsics.CAMERA25`` are the NOCS datasets' cameras (640x480).
    """

    REAL275: ClassVar[Intrinsics]
    CAMERA25: ClassVar[Intrinsics]

    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
                    or not math.isfinite(value):
                raise ValueError(f"intrinsics {name} must be a finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> Intrinsics:
        """From a dict with keys fx, fy, cx, cy (extra keys such as depth_scale are ignored)."""
        return cls(*(float(data[k]) for k in ("fx", "fy", "cx", "cy")))

    @classmethod
    def from_matrix(cls, matrix: Any) -> Intrinsics:
        """From a 3x3 camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` (skew must be 0)."""
        k = np.asarray(matrix, dtype=np.float64)
        if k.shape != (3, 3) or not np.all(np.isfinite(k)):
            raise ValueError(f"K must be a finite 3x3 matrix, got shape {k.shape}")
        if k[0, 1] != 0 or k[1, 0] != 0 or not np.allclose(k[2], (0.0, 0.0, 1.0)):
            raise ValueError(f"K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {k.tolist()}")
        return cls(k[0, 0], k[1, 1], k[0, 2], k[1, 2])

    def to_dict(self) -> dict[str, float]:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}

    def as_matrix(self) -> np.ndarray:
        """The 3x3 camera matrix K (float64) that maps camera points to homogeneous pixels (u, v, 1)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


REAL275_INTRINSICS = Intrinsics(591.0125, 590.16775, 322.525, 244.11084)
CAMERA25_INTRINSICS = Intrinsics(577.5, 577.5, 319.5, 239.5)
Intrinsics.REAL275 = REAL275_INTRINSICS
Intrinsics.CAMERA25 = CAMERA25_INTRINSICS
