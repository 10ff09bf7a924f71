"""``Predictor``: poses for the objects of one RGB-D frame given as arrays, for programs that embed mempose.

    from mempose import Predictor
    predictor = Predictor("model_dir")                      # frozen memory, fp32, onnxruntime
    poses = predictor.predict(rgb, depth, K, [(mask, "mug")])
    poses[0].T                                             # 4x4, camera <- object, metres

It hides what the network needs: the model directory's manifest is the preprocessing contract (crop
size, N points, RGB mean/std, FPS levels, minimum valid points, depth limit, categories), so a model
exported with other values runs with its own. Per call: depth to metres, IP-Basic hole filling once per
frame, per object AG-Pose's square crop, masked back-projection and point sampling, then one batch
through :class:`~mempose.runtime.session.PoseSession` (FPS chain, the three graphs in chunks of
``max_batch`` objects, memory, memory read, pose head). torch is never imported.

Seed rule: the point sampling of a call draws from ``np.random.default_rng(seed)`` when ``seed`` is
given (an int or a tuple of ints), else from the predictor's own generator, seeded once at construction
(so a sequence of calls is reproducible, and each call's draws depend on the calls before it).
``mempose-run`` passes ``seed=(run seed, crc32(frame name))``: a frame's poses do not depend on which
frames were processed before it. The memory update's noise (``memory="update"``) always comes from the
session's generator, seeded at construction.

Failures: a wrong argument (shape, dtype, type) raises ``ValueError`` naming it, before any work; an
object that cannot be posed (empty mask, too few valid depth pixels, unknown category, non-finite
output) gets ``status="error"`` and the reason in its :class:`ObjectPose`, and the others are posed.
"""
from __future__ import annotations

import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from mempose.conventions import Backend, Intrinsics, MemoryMode, PoseSolver, Precision
from mempose.data.preprocess import (
    InstanceError,
    depth_to_metres,
    instance_inputs,
    mask_bbox,
    prepare_depth_regions,
    square_crop_box,
)
from mempose.geometry.pose_solver import check_pose_solver, solve_batch
from mempose.memory_bank import MemoryBank, MemoryBankError
from mempose.runtime.manifest import ManifestError
from mempose.runtime.session import DEFAULT_MAX_BATCH, PoseSession

__all__ = ["InstanceMask", "ObjectPose", "Predictor", "pose_matrices"]

# Per-call stages, in order (``sampling`` is the FPS index chain; ``fps`` stays free for frames/s).
STAGES = ("preprocess", "sampling", "encoder", "memory_update", "memory_read", "pose_head", "postprocess")


class InstanceMask(NamedTuple):
    """One object to pose: (H, W) bool mask, category name, optional score, id and box.

    ``bbox`` (y1, x1, y2, x2, exclusive ends) sets the crop; None: the mask's tight box.
    """

    mask: np.ndarray
    category: str
    score: float = 1.0
    instance_id: int | None = None
    bbox: tuple[int, int, int, int] | None = None


@dataclass
class ObjectPose:
    """The pose of one object, camera frame, metres (conventions: :mod:`mempose.conventions`).

    ``R`` (3, 3), ``t`` (3,), ``size`` (3,) box extents, ``T`` (4, 4) rigid camera <- object,
    ``sRT`` (4, 4) the NOCS form (upper block ``|size| R``); ``pose_from``: where R and t come from,
    ``"regression"`` or ``"umeyama"`` (the fit, :mod:`mempose.geometry.pose_solver`). They are None
    when ``status`` is ``"error"``; ``error`` then says why. ``timing_ms`` is the per-stage time of the call that posed it
    (shared by the objects of one call).
    """

    category: str
    instance_id: int
    score: float
    bbox: tuple[int, int, int, int] | None
    status: str = "ok"
    error: str | None = None
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    size: np.ndarray | None = None
    T: np.ndarray | None = None
    sRT: np.ndarray | None = None
    pose_from: str | None = None
    timing_ms: dict[str, float] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def pose_matrices(rotation: np.ndarray, translation: np.ndarray, size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, sRT): the 4x4 rigid transform camera <- object, and the NOCS form with R scaled by |size|."""
    rigid = np.eye(4)
    rigid[:3, :3] = rotation
    rigid[:3, 3] = translation
    scaled = rigid.copy()
    scaled[:3, :3] = rotation * float(np.linalg.norm(size))
    return rigid, scaled


class Predictor:
    """A model directory ready to pose objects in RGB-D frames (see the module docstring).

    Args:
        model_dir: directory written by ``mempose-export`` (validated against its manifest).
        memory: ``"frozen"`` (the paper's protocol: the bank never changes) or ``"update"`` (each call
            updates the bank before reading it, as in training).
        precision, backend: see :class:`~mempose.runtime.session.PoseSession` (``fp32`` / ``int8`` /
            ``bf16``; ``onnxruntime`` / ``openvino``).
        threads: intra-op threads per graph (None: one per physical core). Sessions get their own
            non-spinning pools, so other onnxruntime sessions of the process keep working.
        max_batch: most objects per graph run (memory stays bounded; poses do not change).
        memory_bank: a bank file to start from instead of the model's own (e.g. one written by
            :meth:`save_memory` or ``mempose-run --save-memory``); its checksum, shape, strategy and
            categories are checked against the model.
        seed: seeds the sampling generator and the memory update's noise.
        max_depth: the hole filling's depth limit in metres (default: the manifest's, AG-Pose's 3 m).
        allow_unverified: run a model directory whose export was not verified against torch.
        pose_solver: how R and t come out of the pose head (:mod:`mempose.geometry.pose_solver`:
            ``regression`` or ``umeyama``); None: the manifest's (``mempose-export --pose-solver``).
    """

    def __init__(
        self,
        model_dir: str | os.PathLike,
        memory: MemoryMode = "frozen",
        precision: Precision = "fp32",
        backend: Backend = "onnxruntime",
        threads: int | None = None,
        max_batch: int | None = DEFAULT_MAX_BATCH,
        memory_bank: str | os.PathLike | None = None,
        seed: int = 0,
        max_depth: float | None = None,
        allow_unverified: bool = False,
        pose_solver: PoseSolver | None = None,
    ) -> None:
        _check_max_depth(max_depth)
        if pose_solver is not None:
            check_pose_solver(pose_solver)
        session = PoseSession(model_dir, memory_mode=memory, threads=threads, seed=seed, backend=backend,
                              precision=precision, max_batch=max_batch, allow_unverified=allow_unverified)
        self._attach(session, memory_bank, seed, max_depth, pose_solver)

    @classmethod
    def from_session(cls, session: PoseSession, seed: int = 0, max_depth: float | None = None,
                     pose_solver: PoseSolver | None = None) -> Predictor:
        """A Predictor around a :class:`PoseSession` opened elsewhere (e.g. a benchmark's); ``seed`` seeds
        the sampling generator only (the session's memory noise was seeded when it was opened)."""
        _check_max_depth(max_depth)
        if pose_solver is not None:
            check_pose_solver(pose_solver)
        predictor = cls.__new__(cls)
        predictor._attach(session, None, seed, max_depth, pose_solver)
        return predictor

    def _attach(self, session: PoseSession, memory_bank: str | os.PathLike | None, seed: int,
                max_depth: float | None, pose_solver: PoseSolver | None) -> None:
        self.session = session
        self.model_dir = Path(session.model_dir)
        self.manifest = self.session.manifest
        solver = self.manifest.pose_solver
        self.pose_solver: str = pose_solver if pose_solver is not None else solver["name"]
        # the manifest's residual limit when it names umeyama (null for regression: the library's)
        self.pose_solver_max_residual: float | None = solver["max_residual"]
        prep = self.manifest.preprocessing
        self.category_set = self.manifest.category_set  # the labels this model knows (mempose.categories)
        self.categories: list[str] = list(self.category_set.names)
        self.image_size = int(prep["image_size"])
        self.num_points = int(prep["num_points"])
        self.rgb_mean = tuple(float(v) for v in prep["rgb_mean"])
        self.rgb_std = tuple(float(v) for v in prep["rgb_std"])
        self.min_valid_points = int(prep["min_valid_points"])
        self.max_depth = float(max_depth if max_depth is not None else prep["max_depth"])
        self.memory_bank_path: Path | None = None
        if memory_bank is not None:
            self._load_bank(Path(memory_bank))
        self._rng = np.random.default_rng(seed)

    # ------------------------------------------------------------------------------------ memory
    @property
    def memory(self) -> MemoryMode:
        return self.session.memory_mode

    def _load_bank(self, path: Path) -> None:
        memory = self.manifest.memory
        if not memory["enabled"]:
            raise ValueError(f"memory_bank: the model in {self.model_dir} has no memory")
        shape = (len(self.categories), int(memory["length"]), int(memory["dim"]))
        try:
            bank = MemoryBank.load(path, expected_shape=shape, expected_categories=self.categories)
        except MemoryBankError as exc:
            raise ManifestError(str(exc)) from exc
        if bank.strategy != memory["strategy"]:
            raise ManifestError(f"{path}: bank strategy {bank.strategy!r} is not the model's {memory['strategy']!r}")
        self.session.bank = bank
        self.memory_bank_path = path

    def save_memory(self, path: str | os.PathLike) -> None:
        """Write the current bank atomically to ``path`` (never the model directory's own bank)."""
        if self.session.bank is None:
            raise ValueError("save_memory: this model has no memory")
        target = Path(path)
        own = self.manifest.path(self.manifest.memory["file"])
        if target.resolve() == own.resolve():
            raise ValueError(f"save_memory: {target} is the model's own bank; choose another path")
        self.session.bank.save(target)

    # ----------------------------------------------------------------------------------- checking
    @staticmethod
    def _check_frame(rgb: Any, depth: Any, depth_scale: float | None) -> tuple[np.ndarray, np.ndarray]:
        if not isinstance(rgb, np.ndarray) or rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be an (H, W, 3) uint8 RGB array, got {_describe(rgb)}")
        if not isinstance(depth, np.ndarray) or depth.ndim != 2:
            raise ValueError(f"depth must be an (H, W) array, got {_describe(depth)}")
        if depth.shape != rgb.shape[:2]:
            raise ValueError(f"depth {depth.shape} and rgb {rgb.shape[:2]} differ in size (depth must be "
                             f"registered to the colour image)")
        if depth.dtype == np.uint16:
            if depth_scale is None:
                raise ValueError("depth_scale is needed with uint16 depth (metres per unit, e.g. 0.001 for mm)")
            if not (np.isfinite(depth_scale) and depth_scale > 0):
                raise ValueError(f"depth_scale must be a positive number, got {depth_scale!r}")
            depth_m = depth_to_metres(depth, depth_scale)
        elif depth.dtype in (np.float32, np.float64):
            if depth_scale is not None:
                raise ValueError("depth_scale applies to uint16 depth only; float depth is in metres")
            depth_m = depth.astype(np.float32, copy=False)
        else:
            raise ValueError(f"depth must be float32/float64 metres or uint16 with depth_scale, got {depth.dtype}")
        return rgb, depth_m

    @staticmethod
    def _intrinsics(K: Any) -> Intrinsics:
        if isinstance(K, Intrinsics):
            return K
        try:
            return Intrinsics.from_matrix(K)
        except (ValueError, TypeError) as exc:
            raise ValueError(f"K: {exc}") from None

    @staticmethod
    def _instances(instances: Any, hw: tuple[int, int], scores: Any) -> list[InstanceMask]:
        # An instance-id map: (ids (H, W) integer array, {id: category}).
        if (isinstance(instances, tuple) and len(instances) == 2 and isinstance(instances[0], np.ndarray)
                and isinstance(instances[1], Mapping)):
            ids, names = instances
            if ids.shape != hw or not np.issubdtype(ids.dtype, np.integer):
                raise ValueError(f"instances: the id map must be an integer array of the frame's size {hw}, "
                                 f"got {_describe(ids)}")
            out = []
            for key, category in names.items():
                if isinstance(key, bool) or not isinstance(key, (int, np.integer)) or int(key) == 0:
                    raise ValueError(f"instances: id map keys must be non-zero integer ids, got {key!r}")
                score = 1.0 if scores is None else scores[key]
                out.append(InstanceMask(ids == int(key), category, float(score), int(key)))
            return out
        if isinstance(instances, (str, bytes, np.ndarray, Mapping)) or not isinstance(instances, Sequence):
            raise ValueError("instances must be a list of (mask, category[, score]) or (id_map, {id: category})")
        out = []
        for index, item in enumerate(instances):
            if not isinstance(item, (tuple, list)) or not 2 <= len(item) <= 5:
                raise ValueError(f"instances[{index}] must be (mask, category[, score[, instance_id[, bbox]]])")
            entry = InstanceMask(*item)
            mask = entry.mask
            if not isinstance(mask, np.ndarray) or mask.shape != hw or mask.dtype != np.bool_:
                raise ValueError(f"instances[{index}]: mask must be an (H, W) bool array of the frame's size "
                                 f"{hw}, got {_describe(mask)}")
            score = entry.score if scores is None else scores[index]
            instance_id = index + 1 if entry.instance_id is None else int(entry.instance_id)
            out.append(entry._replace(score=float(score), instance_id=instance_id))
        return out

    # ---------------------------------------------------------------------------------- predicting
    def predict(
        self,
        rgb: np.ndarray,
        depth: np.ndarray,
        K: Intrinsics | np.ndarray | Sequence[Sequence[float]],
        instances: Any,
        *,
        scores: Sequence[float] | Mapping[int, float] | None = None,
        depth_scale: float | None = None,
        seed: int | Sequence[int] | None = None,
    ) -> list[ObjectPose]:
        """Poses of the given instances in one frame (see the module docstring for conventions).

        Args:
            rgb: (H, W, 3) uint8 RGB.
            depth: (H, W) float metres (0 / NaN = none), or uint16 with ``depth_scale``.
            K: :class:`~mempose.conventions.Intrinsics` or the 3x3 camera matrix of the colour camera.
            instances: a list of ``(mask, category)`` / ``(mask, category, score)`` (bool masks) or
                :class:`InstanceMask`, or ``(id_map, {id: category})`` with an integer id map.
            scores: optional scores by position (list) or by id (id map); override per-item scores.
            depth_scale: metres per unit of uint16 depth.
            seed: the sampling seed of this call (see the module docstring).

        Returns:
            One :class:`ObjectPose` per instance, in order (``[]`` for no instances).
        """
        start = time.perf_counter()
        rgb, depth_m = self._check_frame(rgb, depth, depth_scale)
        intrinsics = self._intrinsics(K)
        items = self._instances(instances, rgb.shape[:2], scores)
        if not items:
            return []
        rng = np.random.default_rng(seed) if seed is not None else self._rng
        timing = {stage: 0.0 for stage in STAGES}
        # Holes are filled once per frame, only in the column strips the objects' crops depend on:
        # bit-identical to the whole-frame fill inside every crop (prepare_depth_regions).
        bboxes = [item.bbox if item.bbox is not None else mask_bbox(item.mask) for item in items]
        crops = []
        for bbox in bboxes:
            if bbox is not None:
                try:
                    crops.append(square_crop_box(bbox, rgb.shape[:2]))
                except InstanceError:
                    pass  # reported by that object's own instance_inputs below
        depth_filled = prepare_depth_regions(depth_m, crops, max_depth=self.max_depth)
        poses: list[ObjectPose] = []
        ready: list[tuple[ObjectPose, dict[str, Any]]] = []
        for item, bbox in zip(items, bboxes):
            pose = ObjectPose(str(item.category), int(item.instance_id), float(item.score),
                              None if bbox is None else tuple(int(v) for v in bbox), timing_ms=timing)
            poses.append(pose)
            try:
                if pose.category not in self.categories:
                    raise InstanceError(f"unknown category {pose.category!r}: not in the model's category set "
                                        f"{self.category_set.label} {self.categories}")
                if bbox is None:
                    raise InstanceError("empty mask")
                prepared = instance_inputs(rgb, depth_filled, item.mask, bbox, intrinsics,
                                           num_points=self.num_points, image_size=self.image_size, rng=rng,
                                           min_points=self.min_valid_points, fill_holes=False,
                                           rgb_mean=self.rgb_mean, rgb_std=self.rgb_std)
                ready.append((pose, prepared))
            except InstanceError as exc:
                pose.status, pose.error = "error", self._explain(str(exc), depth_m, item.mask)
        timing["preprocess"] = (time.perf_counter() - start) * 1e3
        if ready:
            batch = self.session.predict(
                np.stack([p["rgb"] for _, p in ready]), np.stack([p["points"] for _, p in ready]),
                np.stack([p["choose_idx"] for _, p in ready]),
                np.array([self.categories.index(pose.category) for pose, _ in ready], dtype=np.int64),
            )
            timing.update({("sampling" if stage == "fps" else stage): ms for stage, ms in batch.timing_ms.items()})
            post = time.perf_counter()
            rotations, translations, sizes, fitted = solve_batch(batch, self.pose_solver,
                                                                 self.pose_solver_max_residual)
            for k, (pose, _) in enumerate(ready):
                rotation, translation, size = rotations[k], translations[k], sizes[k]
                if not (np.all(np.isfinite(rotation)) and np.all(np.isfinite(translation))
                        and np.all(np.isfinite(size))):
                    pose.status, pose.error = "error", "non-finite pose from the network (NaN or inf in R, t or size)"
                    continue
                pose.R, pose.t, pose.size = (rotation.astype(np.float64), translation.astype(np.float64),
                                             size.astype(np.float64))
                pose.T, pose.sRT = pose_matrices(pose.R, pose.t, pose.size)
                pose.pose_from = "umeyama" if fitted[k] else "regression"
            timing["postprocess"] = (time.perf_counter() - post) * 1e3
        return poses

    def _explain(self, reason: str, depth_m: np.ndarray, mask: np.ndarray) -> str:
        """Name the depth limit when it is what emptied the mask (objects beyond ``max_depth``)."""
        if "valid depth pixels" not in reason:
            return reason
        far = int(np.count_nonzero(mask & np.isfinite(depth_m) & (depth_m >= self.max_depth - 0.01)))
        if far:
            reason += (f"; {far} mask pixels lie at or beyond the {self.max_depth:g} m depth limit "
                       f"(max_depth / --max-depth)")
        return reason


def _check_max_depth(max_depth: Any) -> None:
    if max_depth is not None and not (isinstance(max_depth, (int, float)) and np.isfinite(max_depth)
                                      and max_depth > 0):
        raise ValueError(f"max_depth must be a positive number of metres, got {max_depth!r}")


def _describe(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return f"shape {value.shape} dtype {value.dtype}"
    return type(value).__name__
