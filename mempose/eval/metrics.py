"""NOCS-protocol metrics: pose errors, greedy matching, VOC AP and :func:`evaluate`.

Reproduces the DPDN / AG-Pose ``compute_independent_mAP`` evaluator (the de-facto standard for
REAL275 / CAMERA25 tables, see ``nocs_eval.md``):

* per image and per class, predictions are ranked by score and matched greedily to GTs, once per
  IoU threshold (strict ``IoU > tau`` on the float32 IoU);
* pose APs use only the pairs matched at IoU 0.1 (``use_matches_for_pose``) and match greedily per
  (degree, cm) cell with inclusive ``<=`` tests;
* AP is VOC all-point interpolation with the reference's float32 recall, accumulated over all
  images per class; row ``-1`` of every AP array is the plain mean over the classes 1..C-1 (or the
  evaluated subset a protocol names, :mod:`mempose.eval.protocols`), absent
  classes included (AP 0; NaN for a class that has predictions but no GT anywhere).

Input: one dict per image (keys in :data:`REQUIRED_KEYS` / :data:`OPTIONAL_KEYS`, the NOCS result
pickle format). Poses are ``(4, 4)`` object -> camera matrices ``[[s R, t], [0, 0, 0, 1]]`` for column
vectors, ``t`` in metres; ``*_scales`` are the object-frame extents (metric box = ``s * scales``).
Class ids index ``synset_names`` (``BG`` = 0, bottle = 1, ..., mug = 6).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from mempose.categories import CategorySet
from mempose.conventions import NOCS_CATEGORIES, SYMMETRIC_CATEGORIES
from mempose.errors import MemPoseError
from mempose.eval.iou import IOU_VARIANTS, NUM_SYMMETRY_ROTATIONS, pairwise_iou_3d

__all__ = [
    "DEGREE_THRESHOLDS",
    "IOU_POSE_THRESHOLD",
    "IOU_THRESHOLDS",
    "OPTIONAL_KEYS",
    "REQUIRED_KEYS",
    "SHIFT_THRESHOLDS",
    "SYNSET_NAMES",
    "TABLE_COLUMNS",
    "ResultFormatError",
    "SymmetryRules",
    "average_precision",
    "evaluate",
    "iou_symmetric_flags",
    "match_by_iou",
    "match_by_pose",
    "pose_errors",
    "pose_symmetry_codes",
    "summary_table",
    "validate_result",
]

#: Class names of the 6-class NOCS setup; index = class id.
SYNSET_NAMES: tuple[str, ...] = ("BG",) + NOCS_CATEGORIES

#: AG-Pose / DPDN threshold lists. The evaluator appends 360 degrees and 100 cm.
IOU_THRESHOLDS = (0.10, 0.25, 0.50, 0.75)
DEGREE_THRESHOLDS = (5, 10)
SHIFT_THRESHOLDS = (2, 5)
#: IoU threshold whose matches select the pairs that enter the pose evaluation.
IOU_POSE_THRESHOLD = 0.1

#: Classes symmetric about the object y axis (mug too when its GT handle is not visible).
Y_SYMMETRIC_CLASSES: tuple[str, ...] = SYMMETRIC_CATEGORIES
#: The corrected (CATRE) IoU adds ``glass`` (HouseCat6D) and never treats mugs as symmetric.
Y_SYMMETRIC_CLASSES_CORRECTED: tuple[str, ...] = SYMMETRIC_CATEGORIES + ("glass",)
#: NOCS's 180-degrees-about-y branch of the rotation error; absent from the 6-class setup.
FLIP_SYMMETRIC_CLASSES = ("phone", "eggbox", "glue")
#: Classes that are y-symmetric when their GT handle is not visible (NOCS: the mug).
HANDLE_RULE_CLASSES = ("mug",)

#: Table columns: (name, kind, thresholds). IoU columns index ``iou_aps``; pose columns ``pose_aps``.
TABLE_COLUMNS = (
    ("IoU25", "iou", (0.25,)),
    ("IoU50", "iou", (0.50,)),
    ("IoU75", "iou", (0.75,)),
    ("5deg2cm", "pose", (5, 2)),
    ("5deg5cm", "pose", (5, 5)),
    ("10deg2cm", "pose", (10, 2)),
    ("10deg5cm", "pose", (10, 5)),
)

REQUIRED_KEYS = (
    "gt_class_ids", "gt_RTs", "gt_scales",
    "pred_class_ids", "pred_scores", "pred_RTs", "pred_scales",
)
#: ``gt_handle_visibility`` defaults to ones (as the reference loaders do); ``pred_bboxes`` is only
#: checked for all-zero rows (the reference asserts on them). ``gt_bboxes`` etc. are ignored.
OPTIONAL_KEYS = ("gt_handle_visibility", "pred_bboxes")

# Pose symmetry codes (per GT), see pose_symmetry_codes().
_SYM_NONE, _SYM_Y, _SYM_FLIP = 0, 1, 2


class ResultFormatError(ValueError, MemPoseError):
    """A result dict (or the file holding it) is unusable; the message names the source and key."""


@dataclass(frozen=True)
class SymmetryRules:
    """Which classes (by name) the evaluator treats as symmetric; the defaults are the NOCS evaluator's.

    Attributes:
        y_symmetric: rotation error = angle between the y axes; the original IoU searches turns about y.
        handle_rule: y-symmetric where the GT ``handle_visibility`` is 0 (and judged visible otherwise).
        flip_symmetric: the rotation error is the smaller one of the plain and the 180-degrees-about-y GT.
        corrected_y_symmetric: the classes the corrected (CATRE) IoU searches turns about y for; that
            IoU never applies the handle rule.
    """

    y_symmetric: tuple[str, ...] = Y_SYMMETRIC_CLASSES
    handle_rule: tuple[str, ...] = HANDLE_RULE_CLASSES
    flip_symmetric: tuple[str, ...] = FLIP_SYMMETRIC_CLASSES
    corrected_y_symmetric: tuple[str, ...] = Y_SYMMETRIC_CLASSES_CORRECTED

    @classmethod
    def from_category_set(cls, category_set: CategorySet, handle_rule: bool = True) -> SymmetryRules:
        """The rules of a category set: its ``"y"`` classes (for both IoU variants), its handle-rule
        classes (none when ``handle_rule`` is False: a protocol that sets every handle visible) and its
        ``"y_180"`` classes."""
        y_symmetric = tuple(c.name for c in category_set.categories if c.symmetry == "y")
        return cls(
            y_symmetric=y_symmetric,
            handle_rule=tuple(c.name for c in category_set.categories if c.symmetric_without_handle)
            if handle_rule else (),
            flip_symmetric=tuple(c.name for c in category_set.categories if c.symmetry == "y_180"),
            corrected_y_symmetric=y_symmetric,
        )


#: The rules of the NOCS evaluator (and of every call that names none).
NOCS_SYMMETRY = SymmetryRules()


# ----------------------------------------------------------------------------------------------
# Input validation
# ----------------------------------------------------------------------------------------------


def _as_class_ids(value: Any, source: str, key: str) -> np.ndarray:
    try:
        array = np.asarray(value)
    except Exception as exc:  # ragged lists and the like
        raise ResultFormatError(f"{source}: key '{key}': not an array ({exc})") from None
    if array.size == 0:
        return np.zeros(0, dtype=np.int64)
    if array.ndim != 1:
        raise ResultFormatError(f"{source}: key '{key}': expected shape (n,), got {array.shape}")
    if array.dtype.kind in "iu":
        return array.astype(np.int64)
    if array.dtype.kind in "fb":
        if array.dtype.kind == "f" and not np.all(np.isfinite(array) & (array == np.round(array))):
            raise ResultFormatError(f"{source}: key '{key}': class ids must be integers")
        return array.astype(np.int64)
    raise ResultFormatError(f"{source}: key '{key}': expected integer class ids, got dtype {array.dtype}")


def _as_numeric(value: Any, shape: tuple[int, ...], source: str, key: str) -> np.ndarray:
    """``value`` as a numeric array of ``shape``; an empty array of any shape is accepted for n = 0."""
    try:
        array = np.asarray(value)
    except Exception as exc:
        raise ResultFormatError(f"{source}: key '{key}': not a numeric array ({exc})") from None
    if array.dtype.kind not in "iufb":
        raise ResultFormatError(f"{source}: key '{key}': expected numbers, got dtype {array.dtype}")
    if shape[0] == 0 and array.size == 0:
        return array.reshape(shape)
    if array.shape != shape:
        expected = "(" + ", ".join(str(d) for d in shape) + ")"
        raise ResultFormatError(f"{source}: key '{key}': expected shape {expected}, got {array.shape}")
    return array


def _check_rts(rts: np.ndarray, source: str, key: str) -> None:
    # The reference prints and calls exit() on such a matrix; here it is an input error.
    bad = np.flatnonzero(np.any(rts[:, 3, :] != np.array([0.0, 0.0, 0.0, 1.0]), axis=1))
    if bad.size:
        raise ResultFormatError(
            f"{source}: key '{key}': row {int(bad[0])} has last row {rts[bad[0], 3].tolist()}, "
            "expected [0, 0, 0, 1]"
        )


def validate_result(result: Mapping[str, Any], source: str = "result") -> dict[str, np.ndarray]:
    """Check one per-image result dict and return its fields as arrays.

    Args:
        result: the dict (see the module docstring). ``n`` GT and ``m`` predictions.
        source: how errors name this dict (e.g. ``"results/0001.pkl"``).

    Returns:
        dict with ``gt_class_ids`` (n,) int64, ``gt_RTs`` (n, 4, 4) float64, ``gt_scales`` (n, 3)
        float64, ``gt_handle_visibility`` (n,) int64 (ones when absent), ``pred_class_ids`` (m,)
        int64, ``pred_scores`` (m,) in their own dtype (the per-image ranking sorts them as given),
        ``pred_RTs`` (m, 4, 4) float64, ``pred_scales`` (m, 3) float64.

    Raises:
        ResultFormatError: not a dict, a required key missing, a wrong shape or dtype, an RT whose
            last row is not exactly ``[0, 0, 0, 1]``, or an all-zero row in ``pred_bboxes``.
    """
    if not isinstance(result, Mapping):
        raise ResultFormatError(f"{source}: expected a dict, got {type(result).__name__}")
    for key in REQUIRED_KEYS:
        if key not in result:
            raise ResultFormatError(f"{source}: missing required key '{key}'")

    gt_class_ids = _as_class_ids(result["gt_class_ids"], source, "gt_class_ids")
    pred_class_ids = _as_class_ids(result["pred_class_ids"], source, "pred_class_ids")
    num_gt, num_pred = len(gt_class_ids), len(pred_class_ids)

    gt_rts = _as_numeric(result["gt_RTs"], (num_gt, 4, 4), source, "gt_RTs").astype(np.float64)
    gt_scales = _as_numeric(result["gt_scales"], (num_gt, 3), source, "gt_scales").astype(np.float64)
    if result.get("gt_handle_visibility") is None:
        handle_visibility = np.ones(num_gt, dtype=np.int64)
    else:
        handle_visibility = _as_numeric(
            result["gt_handle_visibility"], (num_gt,), source, "gt_handle_visibility"
        ).astype(np.int64)
    pred_scores = _as_numeric(result["pred_scores"], (num_pred,), source, "pred_scores")
    pred_rts = _as_numeric(result["pred_RTs"], (num_pred, 4, 4), source, "pred_RTs").astype(np.float64)
    pred_scales = _as_numeric(result["pred_scales"], (num_pred, 3), source, "pred_scales").astype(np.float64)
    if result.get("pred_bboxes") is not None:
        pred_bboxes = _as_numeric(result["pred_bboxes"], (num_pred, 4), source, "pred_bboxes")
        zero_rows = np.flatnonzero(np.all(pred_bboxes == 0, axis=1))
        if zero_rows.size:
            raise ResultFormatError(f"{source}: key 'pred_bboxes': row {int(zero_rows[0])} is all zeros")
    _check_rts(gt_rts, source, "gt_RTs")
    _check_rts(pred_rts, source, "pred_RTs")
    if pred_scores.dtype.kind == "b":
        pred_scores = pred_scores.astype(np.float64)
    return {
        "gt_class_ids": gt_class_ids,
        "gt_RTs": gt_rts,
        "gt_scales": gt_scales,
        "gt_handle_visibility": handle_visibility,
        "pred_class_ids": pred_class_ids,
        "pred_scores": pred_scores,
        "pred_RTs": pred_rts,
        "pred_scales": pred_scales,
    }


# ----------------------------------------------------------------------------------------------
# Symmetry rules
# ----------------------------------------------------------------------------------------------


def iou_symmetric_flags(class_name: str, handle_visibility: np.ndarray, variant: str = "original",
                        rules: SymmetryRules = NOCS_SYMMETRY) -> np.ndarray:
    """(G,) bool: which GTs of class ``class_name`` get the y-rotation IoU search.

    Default rules (NOCS): ``"original"``: bottle, bowl, can always; mug where the GT handle is not
    visible (0). ``"corrected"`` (CATRE): bottle, bowl, can, glass; mugs never.
    """
    handle_visibility = np.asarray(handle_visibility).reshape(-1)
    if variant == "corrected":
        return np.full(handle_visibility.shape, class_name in rules.corrected_y_symmetric)
    if class_name in rules.handle_rule:
        return handle_visibility == 0
    return np.full(handle_visibility.shape, class_name in rules.y_symmetric)


def pose_symmetry_codes(class_name: str, handle_visibility: np.ndarray,
                        rules: SymmetryRules = NOCS_SYMMETRY) -> np.ndarray:
    """(G,) int codes for :func:`pose_errors`: 0 none, 1 y-axis symmetric, 2 180 degrees about y.

    Judged by the GT class; default rules (NOCS): bottle, bowl, can -> 1; mug with handle_visibility
    0 -> 1; phone, eggbox, glue -> 2; everything else (camera, laptop, visible-handle mug) -> 0.
    """
    handle_visibility = np.asarray(handle_visibility).reshape(-1)
    if class_name in rules.y_symmetric:
        return np.full(handle_visibility.shape, _SYM_Y, dtype=np.int64)
    if class_name in rules.handle_rule:
        return np.where(handle_visibility == 0, _SYM_Y, _SYM_NONE).astype(np.int64)
    if class_name in rules.flip_symmetric:
        return np.full(handle_visibility.shape, _SYM_FLIP, dtype=np.int64)
    return np.full(handle_visibility.shape, _SYM_NONE, dtype=np.int64)


# ----------------------------------------------------------------------------------------------
# Pose errors
# ----------------------------------------------------------------------------------------------


def unit_rotations(rts: np.ndarray) -> np.ndarray:
    """(K, 4, 4) -> (K, 3, 3) ``sR / cbrt(det(sR))`` (assumes a uniform positive scale)."""
    blocks = rts[:, :3, :3]
    return blocks / np.cbrt(np.linalg.det(blocks))[:, None, None]


def _geodesic_cos(rot_1: np.ndarray, rot_2: np.ndarray) -> np.ndarray:
    """(P, 3, 3), (G, 3, 3) -> (P, G) ``(trace(R1 R2^T) - 1) / 2``."""
    relative = rot_1[:, None] @ np.swapaxes(rot_2, -1, -2)[None]
    return (np.trace(relative, axis1=-2, axis2=-1) - 1.0) / 2.0


def pose_errors(pred_rts: np.ndarray, gt_rts: np.ndarray, gt_symmetry: np.ndarray | None = None,
                clip_y_symmetric: bool = False) -> np.ndarray:
    """Rotation error (degrees) and translation error (cm) of every prediction/GT pair.

    Args:
        pred_rts: (P, 4, 4) predicted ``[[sR, t], [0, 0, 0, 1]]``, t in metres.
        gt_rts: (G, 4, 4) GT transforms.
        gt_symmetry: (G,) codes from :func:`pose_symmetry_codes` (None = all 0).
        clip_y_symmetric: clip the cosine of code 1 to [-1, 1] too (the SPD lineage, which Wild6D's
            evaluator copies); False is AG-Pose's unclipped branch.

    Returns:
        (P, G, 2) float64: ``[..., 0]`` rotation error in degrees, ``[..., 1]`` ``||t1 - t2|| * 100``.
        Code 0: geodesic angle ``arccos(clip((tr(R1 R2^T) - 1) / 2, -1, 1))``. Code 1: angle between
        the object y axes ``R1 e_y`` and ``R2 e_y``, **unclipped** (AG-Pose), so rounding past +-1
        gives NaN, which every later ``>`` test treats as within threshold. Code 2: the smaller of the
        unclipped geodesic angles to R2 and to R2 turned 180 degrees about y.
    """
    pred_rts = np.asarray(pred_rts, dtype=np.float64).reshape(-1, 4, 4)
    gt_rts = np.asarray(gt_rts, dtype=np.float64).reshape(-1, 4, 4)
    num_pred, num_gt = len(pred_rts), len(gt_rts)
    if gt_symmetry is None:
        gt_symmetry = np.zeros(num_gt, dtype=np.int64)
    gt_symmetry = np.asarray(gt_symmetry).reshape(num_gt)
    errors = np.zeros((num_pred, num_gt, 2))
    if num_pred == 0 or num_gt == 0:
        return errors
    rot_pred, rot_gt = unit_rotations(pred_rts), unit_rotations(gt_rts)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos_full = _geodesic_cos(rot_pred, rot_gt)
        theta = np.arccos(np.clip(cos_full, -1.0, 1.0))
        if np.any(gt_symmetry == _SYM_Y):
            axis_pred, axis_gt = rot_pred[:, :, 1], rot_gt[:, :, 1]  # R @ e_y = second column
            dot = np.sum(axis_pred[:, None, :] * axis_gt[None, :, :], axis=-1)
            norms = np.sqrt(np.sum(axis_pred * axis_pred, axis=-1))[:, None] * np.sqrt(
                np.sum(axis_gt * axis_gt, axis=-1)
            )[None, :]
            cos_axes = np.clip(dot / norms, -1.0, 1.0) if clip_y_symmetric else dot / norms
            theta = np.where(gt_symmetry[None] == _SYM_Y, np.arccos(cos_axes), theta)
        if np.any(gt_symmetry == _SYM_FLIP):
            flipped_gt = np.diag([-1.0, 1.0, -1.0])[None] @ np.swapaxes(rot_gt, -1, -2)
            cos_flip = (np.trace(rot_pred[:, None] @ flipped_gt[None], axis1=-2, axis2=-1) - 1.0) / 2.0
            plain, turned = np.arccos(cos_full), np.arccos(cos_flip)
            # Python's min(a, b): b only if b < a, so a NaN in `plain` survives.
            theta = np.where(gt_symmetry[None] == _SYM_FLIP, np.where(turned < plain, turned, plain), theta)
    errors[..., 0] = theta * (180.0 / np.pi)
    delta = pred_rts[:, None, :3, 3] - gt_rts[None, :, :3, 3]
    errors[..., 1] = np.sqrt(np.sum(delta * delta, axis=-1)) * 100.0
    return errors


# ----------------------------------------------------------------------------------------------
# Matching
# ----------------------------------------------------------------------------------------------


def match_by_iou(ious: np.ndarray, thresholds: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Greedy IoU matching of score-ranked predictions, independently per threshold.

    Args:
        ious: (P, G) float32 IoU; rows already ordered by descending score.
        thresholds: T IoU thresholds.

    Returns:
        ``(gt_match, pred_match)``: (T, G) and (T, P) int64, the matched partner's index or -1.
        For each prediction in row order, its GTs are visited by descending IoU (reversed
        ``argsort``), skipping GTs matched already: the first free GT with ``IoU < tau`` ends the
        search, ``IoU > tau`` (strict) matches, ``IoU == tau`` moves on to the next GT. The float32
        IoU is compared with the float64 threshold (as NumPy 1.x, under which the published
        numbers were produced, promotes the scalars).
    """
    ious = np.asarray(ious, dtype=np.float32)
    num_pred, num_gt = ious.shape
    gt_match = np.full((len(thresholds), num_gt), -1, dtype=np.int64)
    pred_match = np.full((len(thresholds), num_pred), -1, dtype=np.int64)
    if num_pred == 0 or num_gt == 0:
        return gt_match, pred_match
    ious64 = ious.astype(np.float64)
    order_per_pred = [np.argsort(ious[i])[::-1] for i in range(num_pred)]
    for level, threshold in enumerate(thresholds):
        threshold = float(threshold)
        for i in range(num_pred):
            for j in order_per_pred[i]:
                if gt_match[level, j] > -1:
                    continue
                value = ious64[i, j]
                if value < threshold:
                    break
                if value > threshold:
                    gt_match[level, j] = i
                    pred_match[level, i] = j
                    break
    return gt_match, pred_match


def match_by_pose(
    errors: np.ndarray, degree_thresholds: Sequence[float], shift_thresholds: Sequence[float]
) -> tuple[np.ndarray, np.ndarray]:
    """Greedy pose matching of score-ranked predictions, independently per (degree, cm) cell.

    Args:
        errors: (P, G, 2) from :func:`pose_errors`; rows ordered by descending score.
        degree_thresholds: D rotation thresholds (degrees). shift_thresholds: S (cm).

    Returns:
        ``(gt_match, pred_match)``: (D, S, G) and (D, S, P) int64 partner index or -1. Each
        prediction visits its GTs by ascending ``degrees + cm`` (``argsort``, NaN last) and takes the
        first free one with ``rot <= d`` and ``shift <= c``; failing GTs are skipped, not a stop.
        A NaN error is never ``> threshold``, so it counts as within.
    """
    errors = np.asarray(errors, dtype=np.float64)
    num_pred, num_gt = errors.shape[:2]
    cells = (len(degree_thresholds), len(shift_thresholds))
    gt_match = np.full(cells + (num_gt,), -1, dtype=np.int64)
    pred_match = np.full(cells + (num_pred,), -1, dtype=np.int64)
    if num_pred == 0 or num_gt == 0:
        return gt_match, pred_match
    order_per_pred = [np.argsort(np.sum(errors[i], axis=-1)) for i in range(num_pred)]
    for d, degree_threshold in enumerate(degree_thresholds):
        for s, shift_threshold in enumerate(shift_thresholds):
            for i in range(num_pred):
                for j in order_per_pred[i]:
                    if gt_match[d, s, j] > -1:
                        continue
                    if errors[i, j, 0] > degree_threshold or errors[i, j, 1] > shift_threshold:
                        continue
                    gt_match[d, s, j] = i
                    pred_match[d, s, i] = j
                    break
    return gt_match, pred_match


# ----------------------------------------------------------------------------------------------
# Average precision
# ----------------------------------------------------------------------------------------------


def average_precision(pred_matched: np.ndarray, pred_scores: np.ndarray, num_gt: int) -> float:
    """VOC all-point AP of a ranked detection list.

    Args:
        pred_matched: (K,) bool, True = true positive.
        pred_scores: (K,) ranking key; sorted by reversed ``argsort`` (ties implementation-defined).
        num_gt: number of GT instances (recall denominator).

    Returns:
        AP as a float in [0, 1]: precision_k = cumTP_k / k (float64), recall_k = cumTP_k / num_gt
        **in float32** (as the reference), both padded (recall 0 / precision 0 in front, recall 1 /
        precision 0 at the end), precision replaced by its running maximum from the end, then
        ``sum(delta recall * precision)`` where the recall changes. ``K = 0`` gives 0; predictions
        with ``num_gt = 0`` give NaN (recall 0 / 0), as the reference does.
    """
    pred_matched = np.asarray(pred_matched, dtype=bool).reshape(-1)
    pred_scores = np.asarray(pred_scores).reshape(-1)
    if pred_matched.shape != pred_scores.shape:
        raise ValueError(f"pred_matched {pred_matched.shape} and pred_scores {pred_scores.shape} differ")
    order = np.argsort(pred_scores)[::-1]
    cum_tp = np.cumsum(pred_matched[order])
    precision = cum_tp / np.arange(1, len(cum_tp) + 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        recall = cum_tp.astype(np.float32) / np.float32(num_gt)
    precision = np.concatenate([[0.0], precision, [0.0]])
    recall = np.concatenate([[0.0], recall.astype(np.float64), [1.0]])
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    steps = np.flatnonzero(recall[:-1] != recall[1:]) + 1
    return float(np.sum((recall[steps] - recall[steps - 1]) * envelope[steps]))


# ----------------------------------------------------------------------------------------------
# The evaluator
# ----------------------------------------------------------------------------------------------


def _pose_recall(
    pose_matched: list[list[np.ndarray]],
    pose_scores: list[list[np.ndarray]],
    pose_num_gt: np.ndarray,
    class_ids: Sequence[int],
    all_classes: bool,
    cells: tuple[int, int],
) -> tuple[np.ndarray, list[int]]:
    """Per class and (degree, cm) cell: matched predictions / GTs of the pose evaluation, the final
    recall of the AP's ranked list and so independent of the scores; and the classes whose ranked
    list (two predictions or more) has one score only. The AP of such a class depends on how the
    ties are broken, which the reference leaves to the sort (ground-truth masks give every object
    score 1; with a fraction r of the objects within a cell, a random tie order gives about r**2).
    Row -1 is the mean like the AP's; a class with predictions but no GT gets NaN, one with neither 0.
    """
    recall = np.zeros((len(pose_matched) + 1,) + cells)
    tied = []
    for class_id in class_ids:
        if not pose_matched[class_id]:
            continue
        matched = np.concatenate(pose_matched[class_id], axis=-1)
        scores = np.concatenate(pose_scores[class_id])
        if pose_num_gt[class_id] > 0:
            recall[class_id] = matched.sum(axis=-1) / pose_num_gt[class_id]
        elif scores.size:
            recall[class_id] = np.nan
        if scores.size > 1 and np.all(scores == scores[0]):
            tied.append(class_id)
    recall[-1] = np.mean(recall[1:-1] if all_classes else recall[list(class_ids)], axis=0)
    return recall, tied


def _index_of(values: Sequence[float], wanted: float, what: str) -> int:
    # Exact lookup, like the reference's list.index: 0.25 must be in the list as 0.25.
    for index, value in enumerate(values):
        if value == wanted:
            return index
    raise ValueError(f"the {what} thresholds {list(values)} must contain {wanted} for the table")


def summary_table(
    iou_aps: np.ndarray,
    pose_aps: np.ndarray,
    synset_names: Sequence[str],
    iou_thresholds: Sequence[float],
    degree_thresholds: Sequence[float],
    shift_thresholds: Sequence[float],
    columns: Sequence[tuple[str, str, tuple]] = TABLE_COLUMNS,
    class_ids: Sequence[int] | None = None,
) -> dict[str, Any]:
    """The headline numbers in percent.

    Args:
        iou_aps: (C + 1, T) fractions; pose_aps: (C + 1, D, S) fractions (row -1 = mean).
        synset_names: the C names (index 0 = background, not reported).
        iou_thresholds, degree_thresholds, shift_thresholds: the axes of the arrays (the degree and
            cm lists including the appended 360 / 100).
        columns: (name, kind, thresholds) of the columns, in order (default :data:`TABLE_COLUMNS`).
        class_ids: the classes listed in ``per_class`` (default: all of 1..C-1).

    Returns:
        ``{"mean": {col: pct}, "per_class": {name: {col: pct}}}`` with the ``columns``
        (default ``IoU25 ... 10deg5cm``) as floats (NaN kept).
    """
    cells = []
    for name, kind, thresholds in columns:
        if kind == "iou":
            cells.append((name, "iou", (_index_of(iou_thresholds, thresholds[0], "IoU"),)))
        else:
            cells.append((name, "pose", (_index_of(degree_thresholds, thresholds[0], "degree"),
                                         _index_of(shift_thresholds, thresholds[1], "cm"))))

    def row(index: int) -> dict[str, float]:
        values = {}
        for name, kind, where in cells:
            ap = iou_aps[index, where[0]] if kind == "iou" else pose_aps[index, where[0], where[1]]
            values[name] = float(ap) * 100.0
        return values

    if class_ids is None:
        class_ids = range(1, len(synset_names))
    return {
        "mean": row(-1),
        "per_class": {synset_names[c]: row(c) for c in class_ids},
    }


def evaluate(
    results: Sequence[Mapping[str, Any]],
    iou: str = "original",
    synset_names: Sequence[str] = SYNSET_NAMES,
    *,
    iou_thresholds: Sequence[float] = IOU_THRESHOLDS,
    degree_thresholds: Sequence[float] = DEGREE_THRESHOLDS,
    shift_thresholds: Sequence[float] = SHIFT_THRESHOLDS,
    use_matches_for_pose: bool = True,
    iou_pose_threshold: float = IOU_POSE_THRESHOLD,
    num_rotations: int = NUM_SYMMETRY_ROTATIONS,
    sources: Sequence[str] | None = None,
    classes: Sequence[str] | None = None,
    symmetry: SymmetryRules = NOCS_SYMMETRY,
    pose_match_iou: str = "original",
    clip_y_symmetric: bool = False,
    columns: Sequence[tuple[str, str, tuple]] = TABLE_COLUMNS,
) -> dict[str, Any]:
    """Evaluate per-image NOCS result dicts with the reference protocol.

    Args:
        results: one dict per image (see :func:`validate_result`); not modified. Images with neither
            GT nor predictions are skipped; instances whose class id is outside 1..C-1 are ignored.
        iou: ``"original"`` (reference per-corner IoU, default, comparable with published tables) or
            ``"corrected"`` (camera-frame axis-aligned IoU, CATRE: mugs never symmetric). The choice
            only changes the IoU APs: the IoU-0.1 pre-matching for the pose APs always uses the
            original IoU, as AG-Pose does when it reports both.
        synset_names: class names, index = class id, index 0 background.
        iou_thresholds: T IoU thresholds (fractions). Must contain 0.25, 0.5, 0.75 for the table.
        degree_thresholds, shift_thresholds: degrees / cm; 360 and 100 are appended.
            Must contain 5, 10 and 2, 5 for the table.
        use_matches_for_pose: only pairs matched at ``iou_pose_threshold`` enter the pose APs
            (True in every published caller).
        iou_pose_threshold: see above.
        num_rotations: steps of the symmetric IoU search.
        sources: optional names of the results (for error messages), default ``results[i]``.
        classes: the class names evaluated, listed and averaged in the mean (default: every name of
            ``synset_names`` but the background). GT and predictions of other classes are ignored.
        symmetry: which classes are symmetric (default: the NOCS evaluator's rules).
        pose_match_iou: the IoU variant whose ``iou_pose_threshold`` matches select the pose pairs
            (``"original"``: AG-Pose, also when it reports the corrected IoU; Wild6D's evaluator uses
            the table's own variant).
        clip_y_symmetric: see :func:`pose_errors`.
        columns: the table's columns (:func:`summary_table`).

    Returns:
        dict with
        ``iou_aps`` (C + 1, T) and ``pose_aps`` (C + 1, D + 1, S + 1) float64 fractions (row 0
        background = 0, rows 1..C-1 classes, row C = -1 the mean of rows 1..C-1, or of the ``classes`` rows; the
        rows of other classes stay 0);
        ``iou_thresholds``, ``degree_thresholds``, ``shift_thresholds`` (lists, the last two with
        360 / 100 appended); ``synset_names``; ``iou`` (the variant);
        ``table`` (:func:`summary_table`, percent); ``pose_recall`` (C + 1, D + 1, S + 1) fractions of
        the pose-evaluated GTs that a prediction puts within each cell (the ranked list's final recall:
        an upper bound of the AP that does not depend on the scores); ``recall_table`` (its pose
        columns, percent); ``tied_score_classes`` (names of the classes whose two or more pose-ranked
        predictions all have one score, e.g. from ground-truth masks: their APs depend on the order
        the sort gives ties, and the recall says more); ``num_images`` (evaluated),
        ``num_empty_images`` (skipped: no GT and no prediction), ``num_gt_instances``,
        ``num_pred_instances``, ``gt_per_class`` / ``pred_per_class`` ({name: count}).

    Raises:
        ResultFormatError: a result fails :func:`validate_result`.
        ValueError: an unknown IoU variant or threshold lists without the table's thresholds.
    """
    for variant in (iou, pose_match_iou):
        if variant not in IOU_VARIANTS:
            raise ValueError(f"unknown IoU variant {variant!r}; expected one of {IOU_VARIANTS}")
    synset_names = list(synset_names)
    iou_thresholds = [float(t) for t in iou_thresholds]
    degree_list = list(degree_thresholds) + [360]
    shift_list = list(shift_thresholds) + [100]
    num_classes = len(synset_names)
    if classes is None:
        class_ids = list(range(1, num_classes))
    else:
        unknown = [name for name in classes if name not in synset_names[1:]]
        if unknown:
            raise ValueError(f"classes {unknown} are not among the synset names {synset_names[1:]}")
        class_ids = [c for c in range(1, num_classes) if synset_names[c] in classes]
    # Fail before the work, not after it.
    summary_table(np.zeros((num_classes + 1, len(iou_thresholds))),
                  np.zeros((num_classes + 1, len(degree_list), len(shift_list))),
                  synset_names, iou_thresholds, degree_list, shift_list, columns, class_ids)

    # Reuse the table's IoU-0.1 matches for the pose pre-matching when they are the same matches.
    reuse_pose_level = None
    if iou == pose_match_iou and float(iou_pose_threshold) in iou_thresholds:
        reuse_pose_level = iou_thresholds.index(float(iou_pose_threshold))

    iou_matched = [[] for _ in range(num_classes)]  # per class: list of (T, P_img) bool
    iou_scores = [[] for _ in range(num_classes)]
    iou_num_gt = np.zeros(num_classes, dtype=np.int64)
    pose_matched = [[] for _ in range(num_classes)]  # per class: list of (D, S, P_img) bool
    pose_scores = [[] for _ in range(num_classes)]
    pose_num_gt = np.zeros(num_classes, dtype=np.int64)
    pred_per_class = np.zeros(num_classes, dtype=np.int64)
    num_images = num_empty = 0

    for index, raw in enumerate(results):
        source = sources[index] if sources is not None else f"results[{index}]"
        record = validate_result(raw, source)
        gt_class_ids, pred_class_ids = record["gt_class_ids"], record["pred_class_ids"]
        if len(gt_class_ids) == 0 and len(pred_class_ids) == 0:
            num_empty += 1
            continue
        num_images += 1
        for class_id in class_ids:
            name = synset_names[class_id]
            gt_sel = gt_class_ids == class_id
            pred_sel = pred_class_ids == class_id
            if not gt_sel.any() and not pred_sel.any():
                continue
            gt_rts, gt_scales = record["gt_RTs"][gt_sel], record["gt_scales"][gt_sel]
            # Handle visibility only matters for the handle-rule classes (NOCS: mugs); others count as visible.
            visibility = record["gt_handle_visibility"][gt_sel]
            if name not in symmetry.handle_rule:
                visibility = np.ones_like(visibility)
            scores = record["pred_scores"][pred_sel]
            order = np.argsort(scores)[::-1]
            pred_rts, pred_scales = record["pred_RTs"][pred_sel][order], record["pred_scales"][pred_sel][order]
            scores = scores[order].astype(np.float64)
            pred_per_class[class_id] += len(scores)

            ious = pairwise_iou_3d(pred_rts, pred_scales, gt_rts, gt_scales,
                                   iou_symmetric_flags(name, visibility, iou, symmetry), iou, num_rotations)
            gt_match, pred_match = match_by_iou(ious, iou_thresholds)
            iou_matched[class_id].append(pred_match > -1)
            iou_scores[class_id].append(scores)
            iou_num_gt[class_id] += len(gt_rts)

            keep_pred = np.ones(len(scores), dtype=bool)
            keep_gt = np.ones(len(gt_rts), dtype=bool)
            if use_matches_for_pose:
                if reuse_pose_level is not None:
                    pose_gt_match, pose_pred_match = gt_match[reuse_pose_level], pred_match[reuse_pose_level]
                else:
                    match_ious = pairwise_iou_3d(pred_rts, pred_scales, gt_rts, gt_scales,
                                                 iou_symmetric_flags(name, visibility, pose_match_iou, symmetry),
                                                 pose_match_iou, num_rotations)
                    pose_gt_match, pose_pred_match = (
                        m[0] for m in match_by_iou(match_ious, [float(iou_pose_threshold)])
                    )
                keep_pred, keep_gt = pose_pred_match > -1, pose_gt_match > -1
            errors = pose_errors(pred_rts[keep_pred], gt_rts[keep_gt],
                                 pose_symmetry_codes(name, visibility[keep_gt], symmetry), clip_y_symmetric)
            _, pose_pred_match = match_by_pose(errors, degree_list, shift_list)
            pose_matched[class_id].append(pose_pred_match > -1)
            pose_scores[class_id].append(scores[keep_pred])
            pose_num_gt[class_id] += int(keep_gt.sum())

    iou_aps = np.zeros((num_classes + 1, len(iou_thresholds)))
    pose_aps = np.zeros((num_classes + 1, len(degree_list), len(shift_list)))
    for class_id in class_ids:
        matched = np.concatenate(iou_matched[class_id] + [np.zeros((len(iou_thresholds), 0), bool)], axis=-1)
        scores = np.concatenate(iou_scores[class_id] + [np.zeros(0)])
        for level in range(len(iou_thresholds)):
            iou_aps[class_id, level] = average_precision(matched[level], scores, iou_num_gt[class_id])
        matched = np.concatenate(pose_matched[class_id] + [np.zeros((len(degree_list), len(shift_list), 0), bool)],
                                 axis=-1)
        scores = np.concatenate(pose_scores[class_id] + [np.zeros(0)])
        for d in range(len(degree_list)):
            for s in range(len(shift_list)):
                pose_aps[class_id, d, s] = average_precision(matched[d, s], scores, pose_num_gt[class_id])
    # Plain mean over the evaluated classes: absent ones count as 0, a NaN class makes the mean NaN.
    if classes is None:
        iou_aps[-1] = np.mean(iou_aps[1:-1], axis=0)
        pose_aps[-1] = np.mean(pose_aps[1:-1], axis=0)
    else:
        iou_aps[-1] = np.mean(iou_aps[class_ids], axis=0)
        pose_aps[-1] = np.mean(pose_aps[class_ids], axis=0)
    pose_recall, tied = _pose_recall(pose_matched, pose_scores, pose_num_gt, class_ids, classes is None,
                                      (len(degree_list), len(shift_list)))
    pose_columns = [column for column in columns if column[1] == "pose"]

    return {
        "iou_aps": iou_aps,
        "pose_aps": pose_aps,
        "iou_thresholds": iou_thresholds,
        "degree_thresholds": degree_list,
        "shift_thresholds": shift_list,
        "synset_names": synset_names,
        "iou": iou,
        "table": summary_table(iou_aps, pose_aps, synset_names, iou_thresholds, degree_list, shift_list,
                               columns, class_ids),
        "pose_recall": pose_recall,
        "recall_table": summary_table(iou_aps, pose_recall, synset_names, iou_thresholds, degree_list,
                                      shift_list, pose_columns, class_ids),
        "tied_score_classes": [synset_names[c] for c in tied],
        "num_images": num_images,
        "num_empty_images": num_empty,
        "num_gt_instances": int(iou_num_gt.sum()),
        "num_pred_instances": int(pred_per_class.sum()),
        "gt_per_class": {synset_names[c]: int(iou_num_gt[c]) for c in class_ids},
        "pred_per_class": {synset_names[c]: int(pred_per_class[c]) for c in class_ids},
    }
