"""Held-out pose metrics during training: every ground-truth instance of a few frames, ground-truth masks.

This is the learning curve's measure, not the benchmark: detections are the ground-truth masks, so
there is no matching and no average precision. Per class it gives the median rotation error (with the
evaluator's symmetry rules, :func:`mempose.eval.metrics.pose_symmetry_codes`), the median translation
error and the share of instances within 10 degrees and 5 cm and within 5 degrees and 2 cm. The
symmetric classes are the category set's (:meth:`SymmetryRules.from_category_set`). The
benchmark table comes from ``mempose-run`` + ``mempose-eval`` on the exported model.

The trainer logs them for two pose solvers (:mod:`mempose.geometry.pose_solver`) of the same forward
pass: the regression (``val_*``) and the umeyama fit of the head's keypoint NOCS (``val_umeyama_*``),
which is how the shipped model is exported, so a change of the recipe that acts on the NOCS (their loss
weight) shows on the curve of the solver that reads them.

The inputs are built once (no augmentation, one fixed generator per instance), so every validation
of a run sees the same points, and a resumed run logs the same numbers as an uninterrupted one.
"""
from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from mempose.categories import CategorySet
from mempose.data.frames import FrameError
from mempose.data.pose_labels import label_similarity_transforms
from mempose.data.preprocess import InstanceError, instance_inputs, prepare_depth
from mempose.eval.metrics import SymmetryRules, pose_errors, pose_symmetry_codes
from mempose.geometry.fps import fps_index_chain
from mempose.geometry.pose_solver import check_pose_solver, solve_poses
from mempose.train.dataset import NocsTrainDataset

VAL_BATCH = 16


@dataclass
class HeldOutSet:
    """Network inputs and ground truth of every usable instance (tensors stacked on the first axis)."""

    rgb: torch.Tensor  # (K, 3, S, S)
    points: torch.Tensor  # (K, N, 3)
    choose_idx: torch.Tensor  # (K, N)
    category: torch.Tensor  # (K,) network ids
    gt_rts: np.ndarray  # (K, 4, 4) [[sR, t], [0, 0, 0, 1]]
    symmetry: np.ndarray  # (K,) pose_symmetry_codes
    categories: tuple[str, ...]
    frames: int

    def __len__(self) -> int:
        return len(self.category)


def load_heldout(roots: Sequence[str | os.PathLike], categories: CategorySet, num_points: int,
                 image_size: int, seed: int = 0) -> HeldOutSet:
    """Read every labelled frame under ``roots`` (class ids by ``categories``' numbering) and build the
    inputs of all their instances."""
    rules = SymmetryRules.from_category_set(categories)
    reader = NocsTrainDataset(list(roots), num_points=num_points, image_size=image_size, augment=False,
                              categories=categories)
    columns: dict[str, list] = {"rgb": [], "points": [], "choose_idx": [], "category": [], "gt_rts": [],
                                "symmetry": []}
    for frame_index in range(len(reader)):
        try:
            frame = reader.read_frame(frame_index)
        except FrameError:
            continue
        if frame.gt is None:
            continue
        depth = prepare_depth(frame.depth_m, fill_holes=reader.fill_holes)
        frame_rts = label_similarity_transforms(frame.gt)
        for k, instance in enumerate(frame.instances):
            rng = np.random.default_rng((seed, frame_index, k))
            try:
                inputs = instance_inputs(frame.rgb, depth, frame.mask_of(instance), instance.bbox, frame.intrinsics,
                                         num_points=num_points, image_size=image_size, rng=rng,
                                         min_points=reader.min_points, fill_holes=False)
            except InstanceError:
                continue
            gt = frame.gt
            columns["rgb"].append(inputs["rgb"])
            columns["points"].append(inputs["points"])
            columns["choose_idx"].append(inputs["choose_idx"])
            columns["category"].append(reader.categories.index(instance.category))
            columns["gt_rts"].append(frame_rts[k])
            columns["symmetry"].append(int(pose_symmetry_codes(instance.category,
                                                               np.array([gt["handle_visibility"][k]]), rules)[0]))
    if not columns["category"]:
        raise ValueError(f"no labelled instance to validate on under {', '.join(str(r) for r in roots)}")
    return HeldOutSet(
        rgb=torch.from_numpy(np.stack(columns["rgb"]).astype(np.float32)),
        points=torch.from_numpy(np.stack(columns["points"]).astype(np.float32)),
        choose_idx=torch.from_numpy(np.stack(columns["choose_idx"]).astype(np.int64)),
        category=torch.tensor(columns["category"], dtype=torch.int64),
        gt_rts=np.stack(columns["gt_rts"]),
        symmetry=np.asarray(columns["symmetry"], dtype=np.int64),
        categories=tuple(reader.categories),
        frames=len(reader),
    )


def predict_heldout(model: torch.nn.Module, heldout: HeldOutSet, device: torch.device | str = "cpu") -> np.ndarray:
    """(K, 4, 4) predicted ``[[sR, t], ...]`` of the regression (:func:`predict_heldout_poses`)."""
    return predict_heldout_poses(model, heldout, device)["regression"]


@torch.no_grad()
def predict_heldout_poses(model: torch.nn.Module, heldout: HeldOutSet, device: torch.device | str = "cpu",
                          solvers: Sequence[str] = ("regression",)) -> dict[str, np.ndarray]:
    """Per pose solver, (K, 4, 4) predicted ``[[sR, t], ...]`` from one forward pass in eval mode with
    frozen memory; the model's mode is restored.

    The scale of ``sR`` is the predicted box's diagonal, as the runtime writes it (NOCS boxes have unit
    diagonal); only its rotation and translation enter :func:`pose_errors`.
    """
    for solver in solvers:
        check_pose_solver(solver)
    was_training = model.training
    model.eval()
    try:
        blocks: dict[str, list[np.ndarray]] = {solver: [] for solver in solvers}
        for start in range(0, len(heldout), VAL_BATCH):
            part = slice(start, start + VAL_BATCH)
            points = heldout.points[part]
            fps = [torch.from_numpy(level).to(device) for level in
                   fps_index_chain(points.numpy(), model.config.sa_npoints, backend="open3d")]
            out = model(heldout.rgb[part].to(device), points.to(device), heldout.choose_idx[part].to(device),
                        heldout.category[part].to(device), fps_idx=fps)
            heads = {key: out[key].double().cpu().numpy()
                     for key in ("rotation", "translation", "size", "kpt_nocs", "keypoints")}
            for solver in solvers:
                rotation, translation, size, _ = solve_poses(solver, heads["rotation"], heads["translation"],
                                                             heads["size"], heads["kpt_nocs"], heads["keypoints"])
                rts = np.tile(np.eye(4), (len(points), 1, 1))
                rts[:, :3, :3] = np.linalg.norm(size, axis=-1)[:, None, None] * rotation
                rts[:, :3, 3] = translation
                blocks[solver].append(rts)
    finally:
        model.train(was_training)
    return {solver: np.concatenate(parts) for solver, parts in blocks.items()}


def _finite_or_none(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def heldout_metrics(pred_rts: np.ndarray, heldout: HeldOutSet, prefix: str = "val_") -> dict[str, float | None]:
    """Flat ``{prefix}*`` metrics: per class and mean (over the classes present) of
    ``rot_med`` (degrees), ``trans_med`` (cm), ``10d5cm`` and ``5d2cm`` (%), and ``val_instances``
    (with the default prefix). Non-finite becomes None."""
    errors = np.stack([pose_errors(pred_rts[i:i + 1], heldout.gt_rts[i:i + 1], heldout.symmetry[i:i + 1])[0, 0]
                       for i in range(len(heldout))])
    rotation, translation = errors[:, 0], errors[:, 1]
    # A NaN rotation (only the unclipped symmetric angle can give one) counts as within threshold, as
    # in the evaluator; a non-finite prediction is never within.
    finite = np.isfinite(pred_rts).all(axis=(1, 2))
    rot_ok = lambda limit: finite & ~(rotation > limit)  # noqa: E731
    within_10_5 = rot_ok(10.0) & (translation <= 5.0)
    within_5_2 = rot_ok(5.0) & (translation <= 2.0)
    metrics: dict[str, float | None] = {}
    per_class: dict[str, list[float]] = {"rot_med": [], "trans_med": [], "10d5cm": [], "5d2cm": []}
    for class_id, name in enumerate(heldout.categories):
        rows = heldout.category.numpy() == class_id
        if not rows.any():
            continue
        values = {
            "rot_med": float(np.nanmedian(np.where(finite[rows], rotation[rows], np.inf))),
            "trans_med": float(np.median(np.where(finite[rows], translation[rows], np.inf))),
            "10d5cm": 100.0 * float(within_10_5[rows].mean()),
            "5d2cm": 100.0 * float(within_5_2[rows].mean()),
        }
        for key, value in values.items():
            metrics[f"{prefix}{key}_{name}"] = _finite_or_none(value)
            per_class[key].append(value)
    for key, values in per_class.items():
        metrics[f"{prefix}{key}"] = _finite_or_none(float(np.mean(values)))
    if prefix == "val_":
        metrics["val_instances"] = float(len(heldout))
    return metrics
