"""Tests of mempose.eval: the NOCS / AG-Pose evaluation protocol (nocs_eval.md).

Hand-computed cases, plus plain-loop twins of every vectorised function (IoU, pose errors, AP and
the whole evaluator) bound to the NumPy code by parity tests on random inputs.
"""

from __future__ import annotations

import copy
import json
import math
import pickle

import numpy as np
import pytest

from mempose.eval import cli
from mempose.eval.iou import box_corners_nocs_order, iou_3d, pairwise_iou_3d, y_rotations
from mempose.eval.metrics import (
    SYNSET_NAMES,
    ResultFormatError,
    average_precision,
    evaluate,
    iou_symmetric_flags,
    match_by_iou,
    match_by_pose,
    pose_errors,
    pose_symmetry_codes,
    validate_result,
)

COLUMNS = ("IoU25", "IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm")
CLASSES = SYNSET_NAMES[1:]
CLASS_ID = {name: i for i, name in enumerate(SYNSET_NAMES)}


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------


def rot_x(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def rot_y(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def rot_z(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


def make_rt(rotation=None, translation=(0.0, 0.0, 0.6), scale=1.0) -> np.ndarray:
    """[[scale * R, t], [0, 0, 0, 1]] (column vectors, metres)."""
    rt = np.eye(4)
    rt[:3, :3] = scale * (np.eye(3) if rotation is None else np.asarray(rotation))
    rt[:3, 3] = translation
    return rt


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def image(gt=(), pred=()):
    """One result dict. gt: (class, rt, scales[, handle_visible]); pred: (class, rt, scales, score)."""
    gt, pred = list(gt), list(pred)
    return {
        "image_path": "fake/0000",
        "gt_class_ids": np.array([CLASS_ID[g[0]] for g in gt], dtype=np.int32),
        "gt_bboxes": np.ones((len(gt), 4), dtype=np.int32),
        "gt_RTs": np.array([g[1] for g in gt], dtype=np.float64).reshape(-1, 4, 4),
        "gt_scales": np.array([g[2] for g in gt], dtype=np.float64).reshape(-1, 3),
        "gt_handle_visibility": np.array([g[3] if len(g) > 3 else 1 for g in gt], dtype=np.int32),
        "pred_class_ids": np.array([p[0] if isinstance(p[0], int) else CLASS_ID[p[0]] for p in pred],
                                   dtype=np.int32),
        "pred_bboxes": np.ones((len(pred), 4), dtype=np.int32),
        "pred_scores": np.array([p[3] for p in pred], dtype=np.float32),
        "pred_RTs": np.array([p[1] for p in pred], dtype=np.float32).reshape(-1, 4, 4),
        "pred_scales": np.array([p[2] for p in pred], dtype=np.float32).reshape(-1, 3),
    }


def perfect_image(rng: np.random.Generator, names=CLASSES) -> dict:
    gt, pred = [], []
    for k, name in enumerate(names):
        rt = make_rt(random_rotation(rng), (0.3 * k - 0.75, 0.05 * k, 0.8 + 0.1 * k), scale=0.2 + 0.02 * k)
        scales = rng.uniform(0.3, 0.8, 3)
        scales /= np.linalg.norm(scales)
        gt.append((name, rt, scales, 1))
        pred.append((name, rt, scales, 0.9 - 0.1 * k))
    return image(gt, pred)


def random_results(rng: np.random.Generator, num_images: int, jitter: float = 0.02) -> list[dict]:
    """Random images: GTs of random classes, predictions near some GTs plus random false positives."""
    results = []
    for _ in range(num_images):
        num_gt = int(rng.integers(0, 5))
        gt, pred = [], []
        for _ in range(num_gt):
            name = CLASSES[int(rng.integers(0, 6))]
            rt = make_rt(random_rotation(rng), rng.uniform([-0.2, -0.2, 0.5], [0.2, 0.2, 1.0]),
                         scale=rng.uniform(0.1, 0.3))
            scales = rng.uniform(0.3, 1.0, 3)
            gt.append((name, rt, scales, int(rng.integers(0, 2))))
            if rng.uniform() < 0.8:  # a detection near this GT
                # Half the detections are also turned about y: free for symmetric classes only.
                turn = rng.uniform(0, 360) if rng.uniform() < 0.5 else 0.0
                noise = make_rt(rot_x(rng.normal(0, 4)) @ rot_z(rng.normal(0, 4)) @ rot_y(turn),
                                rng.normal(0, jitter, 3), 1.0)
                prt = rt.copy()
                prt[:3, :3] = noise[:3, :3] @ rt[:3, :3] * rng.uniform(0.9, 1.1)
                prt[:3, 3] = rt[:3, 3] + noise[:3, 3]
                pred.append((name, prt, scales * rng.uniform(0.85, 1.15, 3), float(rng.uniform())))
        for _ in range(int(rng.integers(0, 3))):  # false positives
            name = CLASSES[int(rng.integers(0, 6))]
            rt = make_rt(random_rotation(rng), rng.uniform([-0.3, -0.3, 0.4], [0.3, 0.3, 1.2]),
                         scale=rng.uniform(0.1, 0.3))
            pred.append((name, rt, rng.uniform(0.3, 1.0, 3), float(rng.uniform())))
        results.append(image(gt, pred))
    results.append(image())  # an empty image, skipped by the protocol
    return results


# ----------------------------------------------------------------------------------------------
# naive twins (plain loops, written from the protocol text)
# ----------------------------------------------------------------------------------------------

SIGNS = [(sx, sy, sz) for sy in (1, -1) for sx in (1, -1) for sz in (1, -1)]


def naive_corners(rt, scales):
    corners = []
    for sx, sy, sz in SIGNS:
        local = [sx * scales[0] / 2, sy * scales[1] / 2, sz * scales[2] / 2, 1.0]
        cam = [sum(rt[r][k] * local[k] for k in range(4)) for r in range(4)]
        corners.append([cam[0] / cam[3], cam[1] / cam[3], cam[2] / cam[3]])
    return corners


def naive_box_iou(rt_1, scales_1, rt_2, scales_2, variant):
    c1, c2 = naive_corners(rt_1, scales_1), naive_corners(rt_2, scales_2)
    if variant == "original":  # per corner, over its coordinates
        lo1, hi1 = [min(c) for c in c1], [max(c) for c in c1]
        lo2, hi2 = [min(c) for c in c2], [max(c) for c in c2]
    else:  # per coordinate, over the corners
        lo1 = [min(c[k] for c in c1) for k in range(3)]
        hi1 = [max(c[k] for c in c1) for k in range(3)]
        lo2 = [min(c[k] for c in c2) for k in range(3)]
        hi2 = [max(c[k] for c in c2) for k in range(3)]
    overlaps = [min(hi1[k], hi2[k]) - max(lo1[k], lo2[k]) for k in range(len(lo1))]
    inter = 0.0 if min(overlaps) < 0 else float(np.prod(overlaps))
    v1 = float(np.prod([hi1[k] - lo1[k] for k in range(len(lo1))]))
    v2 = float(np.prod([hi2[k] - lo2[k] for k in range(len(lo2))]))
    return inter / (v1 + v2 - inter)


def naive_iou(rt_1, scales_1, rt_2, scales_2, symmetric, variant):
    if not symmetric:
        return naive_box_iou(rt_1, scales_1, rt_2, scales_2, variant)
    best = 0.0
    for i in range(20):
        a = 2 * math.pi * i / 20
        turn = np.array([[math.cos(a), 0, math.sin(a), 0], [0, 1, 0, 0],
                         [-math.sin(a), 0, math.cos(a), 0], [0, 0, 0, 1]])
        best = max(best, naive_box_iou(np.asarray(rt_1) @ turn, scales_1, rt_2, scales_2, variant))
    return best


def naive_pose_error(rt_1, rt_2, class_name, handle_visible):
    r1 = rt_1[:3, :3] / np.cbrt(np.linalg.det(rt_1[:3, :3]))
    r2 = rt_2[:3, :3] / np.cbrt(np.linalg.det(rt_2[:3, :3]))
    with np.errstate(invalid="ignore"):
        if class_name in ("bottle", "bowl", "can") or (class_name == "mug" and handle_visible == 0):
            y1, y2 = r1[:, 1], r2[:, 1]
            theta = math.degrees(np.arccos(np.dot(y1, y2) / (np.linalg.norm(y1) * np.linalg.norm(y2))))
        else:
            cos = (np.trace(r1 @ r2.T) - 1) / 2
            theta = math.degrees(math.acos(min(1.0, max(-1.0, cos))))
    shift = math.sqrt(sum((rt_1[k, 3] - rt_2[k, 3]) ** 2 for k in range(3))) * 100
    return theta, shift


def naive_ap(matched, scores, num_gt):
    order = sorted(range(len(scores)), key=lambda i: -scores[i])
    tp, precisions, recalls = 0, [0.0], [0.0]
    for rank, i in enumerate(order, start=1):
        tp += bool(matched[i])
        precisions.append(tp / rank)
        recalls.append(float(np.float32(tp) / np.float32(num_gt)) if num_gt else math.nan)
    precisions.append(0.0)
    recalls.append(1.0)
    for i in range(len(precisions) - 2, -1, -1):
        precisions[i] = max(precisions[i], precisions[i + 1])
    ap = 0.0
    for i in range(1, len(recalls)):
        if recalls[i] != recalls[i - 1]:
            ap += (recalls[i] - recalls[i - 1]) * precisions[i]
    return ap


def naive_evaluate(results, variant="original", iou_thr=(0.1, 0.25, 0.5, 0.75), deg=(5, 10, 360),
                   cm=(2, 5, 100)):
    """The protocol of nocs_eval.md sections 5-8 as plain loops (no ties in the random data)."""
    n_cls = len(SYNSET_NAMES)
    iou_rows = {c: [] for c in range(1, n_cls)}   # (score, [matched per thr])
    pose_rows = {c: [] for c in range(1, n_cls)}  # (score, {(d, s): matched})
    iou_gt = {c: 0 for c in range(1, n_cls)}
    pose_gt = {c: 0 for c in range(1, n_cls)}
    for res in results:
        if len(res["gt_class_ids"]) == 0 and len(res["pred_class_ids"]) == 0:
            continue
        hv_all = res.get("gt_handle_visibility", np.ones(len(res["gt_class_ids"])))
        for c in range(1, n_cls):
            name = SYNSET_NAMES[c]
            gts = [j for j in range(len(res["gt_class_ids"])) if res["gt_class_ids"][j] == c]
            preds = [i for i in range(len(res["pred_class_ids"])) if res["pred_class_ids"][i] == c]
            preds.sort(key=lambda i: -float(res["pred_scores"][i]))
            hv = [int(hv_all[j]) if name == "mug" else 1 for j in gts]

            def ious_for(var):
                table = []
                for i in preds:
                    row = []
                    for jj, j in enumerate(gts):
                        sym = (name in ("bottle", "bowl", "can")) or (name == "mug" and hv[jj] == 0)
                        if var == "corrected":
                            sym = name in ("bottle", "bowl", "can", "glass")
                        row.append(float(np.float32(naive_iou(res["pred_RTs"][i], res["pred_scales"][i],
                                                              res["gt_RTs"][j], res["gt_scales"][j], sym, var))))
                    table.append(row)
                return table

            def greedy(table, thr):
                gt_taken, pred_ok = [False] * len(gts), [False] * len(preds)
                for a in range(len(preds)):
                    for b in sorted(range(len(gts)), key=lambda b: -table[a][b]):
                        if gt_taken[b]:
                            continue
                        if table[a][b] > thr:
                            gt_taken[b], pred_ok[a] = True, True
                        break
                return gt_taken, pred_ok

            table = ious_for(variant)
            per_thr = [greedy(table, t)[1] for t in iou_thr]
            for a, i in enumerate(preds):
                iou_rows[c].append((float(res["pred_scores"][i]), [per_thr[k][a] for k in range(len(iou_thr))]))
            iou_gt[c] += len(gts)

            gt_ok, pred_ok = greedy(ious_for("original"), 0.1)
            kept_p = [i for a, i in enumerate(preds) if pred_ok[a]]
            kept_g = [jj for jj in range(len(gts)) if gt_ok[jj]]
            pose_gt[c] += len(kept_g)
            err = {(i, jj): naive_pose_error(res["pred_RTs"][i].astype(np.float64), res["gt_RTs"][gts[jj]],
                                             name, hv[jj]) for i in kept_p for jj in kept_g}
            matched = {i: {} for i in kept_p}
            for d in deg:
                for s in cm:
                    taken = set()
                    for i in kept_p:
                        matched[i][(d, s)] = False
                        for jj in sorted(kept_g, key=lambda jj: sum(err[(i, jj)])):
                            e = err[(i, jj)]
                            if jj in taken or e[0] > d or e[1] > s:
                                continue
                            taken.add(jj)
                            matched[i][(d, s)] = True
                            break
            for i in kept_p:
                pose_rows[c].append((float(res["pred_scores"][i]), matched[i]))

    iou_aps = np.zeros((n_cls + 1, len(iou_thr)))
    pose_aps = np.zeros((n_cls + 1, len(deg), len(cm)))
    for c in range(1, n_cls):
        scores = [r[0] for r in iou_rows[c]]
        for k in range(len(iou_thr)):
            iou_aps[c, k] = naive_ap([r[1][k] for r in iou_rows[c]], scores, iou_gt[c])
        scores = [r[0] for r in pose_rows[c]]
        for a, d in enumerate(deg):
            for b, s in enumerate(cm):
                pose_aps[c, a, b] = naive_ap([r[1][(d, s)] for r in pose_rows[c]], scores, pose_gt[c])
    iou_aps[-1] = iou_aps[1:-1].mean(axis=0)
    pose_aps[-1] = pose_aps[1:-1].mean(axis=0)
    return iou_aps, pose_aps


# ----------------------------------------------------------------------------------------------
# 3D IoU
# ----------------------------------------------------------------------------------------------

CUBE = np.array([0.2, 0.2, 0.2])


@pytest.mark.parametrize("variant", ["original", "corrected"])
@pytest.mark.parametrize("symmetric", [False, True])
def test_identical_boxes_have_iou_one(variant, symmetric):
    rt = make_rt(rot_x(30) @ rot_z(-50), (0.1, -0.05, 0.7), scale=0.25)
    scales = np.array([0.5, 0.7, 0.4])
    assert iou_3d(rt, scales, rt, scales, symmetric, variant) == pytest.approx(1.0, abs=1e-6)


def test_offset_cube_original_and_corrected_by_hand():
    # Cube of side 0.2 at z = 1, shifted 5 cm along x. Corner (x, y, z) with x, y = +-0.1, z = 1 +- 0.1:
    # the original IoU's interval of a corner is [min(x, y), z]. The shift only changes the two
    # corners with x = -0.1, y = +0.1: [-0.1, z] -> [-0.05, z], one for z = 0.9 and one for z = 1.1.
    # The prediction's 8-D box lies inside the GT's, so IoU = V_pred / V_gt = (0.95 / 1.0) (1.15 / 1.2).
    gt, pred = make_rt(translation=(0, 0, 1.0)), make_rt(translation=(0.05, 0, 1.0))
    assert iou_3d(pred, CUBE, gt, CUBE, variant="original") == pytest.approx(0.95 * 1.15 / 1.2, abs=1e-6)
    # Corrected: ordinary axis-aligned IoU, (0.2 - 0.05) / (0.2 + 0.05).
    assert iou_3d(pred, CUBE, gt, CUBE, variant="corrected") == pytest.approx(0.6, abs=1e-6)


def test_offset_box_corrected_by_hand_and_disjoint():
    scales = np.array([0.2, 0.1, 0.3])
    gt, pred = make_rt(translation=(0, 0, 0.8)), make_rt(translation=(0.05, 0.02, 0.0 + 0.8))
    inter = 0.15 * 0.08 * 0.3
    expected = inter / (2 * 0.2 * 0.1 * 0.3 - inter)
    assert iou_3d(pred, scales, gt, scales, variant="corrected") == pytest.approx(expected, abs=1e-6)
    # 30 cm sideways at 0.6 m: disjoint, corrected 0, yet the original IoU stays positive (note section 4).
    far = make_rt(translation=(0.3, 0, 0.6))
    box = np.array([0.08, 0.20, 0.08])
    assert iou_3d(far, box, make_rt(translation=(0, 0, 0.6)), box, variant="corrected") == 0.0
    assert iou_3d(far, box, make_rt(translation=(0, 0, 0.6)), box) == pytest.approx(0.485, abs=1e-3)


def test_original_iou_depends_on_depth_as_measured_in_the_note():
    box = np.array([0.08, 0.20, 0.08])  # 8 x 20 x 8 cm, shifted 1 cm
    for depth, expected in ((0.3, 0.869), (0.6, 0.934), (1.2, 0.967)):
        pred, gt = make_rt(translation=(0.01, 0, depth)), make_rt(translation=(0, 0, depth))
        assert iou_3d(pred, box, gt, box) == pytest.approx(expected, abs=1e-3)
        assert iou_3d(pred, box, gt, box, variant="corrected") == pytest.approx(7 / 9, abs=1e-6)


def test_split_between_scale_and_extents_does_not_matter():
    rng = np.random.default_rng(3)
    rotation = random_rotation(rng)
    extents = np.array([0.12, 0.2, 0.1])
    a = make_rt(rotation, (0.02, 0.0, 0.7), scale=1.0)
    b = make_rt(rotation, (0.02, 0.0, 0.7), scale=np.linalg.norm(extents))
    gt = make_rt(rot_y(10), (0.0, 0.01, 0.7), scale=1.0)
    for variant in ("original", "corrected"):
        assert iou_3d(a, extents, gt, extents, variant=variant) == pytest.approx(
            iou_3d(b, extents / np.linalg.norm(extents), gt, extents, variant=variant), abs=1e-6)
    np.testing.assert_allclose(pose_errors(a[None], gt[None]), pose_errors(b[None], gt[None]), atol=1e-9)


def test_symmetric_search_over_18_degree_steps():
    gt = make_rt(rot_x(20), (0.0, 0.0, 0.7), scale=0.3)
    scales = np.array([0.4, 0.8, 0.6])  # not square in x-z: a y-turn really moves the box
    pred = gt.copy()
    pred[:3, :3] = gt[:3, :3] @ rot_y(36)  # a multiple of 18 degrees: the search undoes it
    assert iou_3d(pred, scales, gt, scales, symmetric=True) == pytest.approx(1.0, abs=1e-6)
    plain = iou_3d(pred, scales, gt, scales, symmetric=False)
    assert plain < 0.99
    # 12 degrees is off the grid: the -18 degree step (6 degrees off) beats the plain pose, but no
    # step reaches 1.
    half = gt.copy()
    half[:3, :3] = gt[:3, :3] @ rot_y(12)
    assert iou_3d(half, scales, gt, scales, symmetric=False) < iou_3d(half, scales, gt, scales, symmetric=True) < 1.0


def test_y_rotations_are_rotations_and_start_at_identity():
    rotations = y_rotations(20)
    assert rotations.shape == (20, 4, 4)
    np.testing.assert_array_equal(rotations[0], np.eye(4))
    np.testing.assert_allclose(rotations[5, :3, :3], rot_y(90), atol=1e-12)
    for m in rotations:
        np.testing.assert_allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3), atol=1e-12)


def test_box_corners_by_hand():
    rt = make_rt(rot_z(90), (1.0, 2.0, 3.0), scale=2.0)
    corners = box_corners_nocs_order(rt, np.array([1.0, 0.5, 0.25]))
    # corner 0 = (+0.5, +0.25, +0.125) -> 2 * Rz(90) = (-0.5, 1.0, 0.25) -> + t
    np.testing.assert_allclose(corners[0], [0.5, 3.0, 3.25], atol=1e-12)
    assert corners.shape == (8, 3)


@pytest.mark.parametrize("variant", ["original", "corrected"])
def test_pairwise_iou_matches_naive_twin(variant):
    rng = np.random.default_rng(11)
    num_pred, num_gt = 5, 4
    base = [make_rt(random_rotation(rng), rng.uniform([-0.1, -0.1, 0.5], [0.1, 0.1, 0.9]), rng.uniform(0.1, 0.3))
            for _ in range(num_gt)]
    gt_rts = np.stack(base)
    pred_rts = np.stack([base[k % num_gt] @ make_rt(rot_y(rng.uniform(0, 360)) @ rot_x(rng.normal(0, 5)),
                                                    rng.normal(0, 0.1, 3), 1.0) for k in range(num_pred)])
    gt_scales, pred_scales = rng.uniform(0.3, 1, (num_gt, 3)), rng.uniform(0.3, 1, (num_pred, 3))
    symmetric = np.array([True, False, True, False])
    fast = pairwise_iou_3d(pred_rts, pred_scales, gt_rts, gt_scales, symmetric, variant)
    assert fast.dtype == np.float32 and fast.shape == (num_pred, num_gt)
    slow = np.array([[naive_iou(pred_rts[i], pred_scales[i], gt_rts[j], gt_scales[j], symmetric[j], variant)
                      for j in range(num_gt)] for i in range(num_pred)], dtype=np.float32)
    np.testing.assert_allclose(fast, slow, atol=1e-6)
    assert np.all(fast >= 0) and np.any(fast > 0)


def test_iou_symmetry_flags():
    hv = np.array([1, 0])
    assert iou_symmetric_flags("bottle", hv).tolist() == [True, True]
    assert iou_symmetric_flags("camera", hv).tolist() == [False, False]
    assert iou_symmetric_flags("mug", hv).tolist() == [False, True]
    assert iou_symmetric_flags("mug", hv, "corrected").tolist() == [False, False]
    assert iou_symmetric_flags("glass", hv, "corrected").tolist() == [True, True]


# ----------------------------------------------------------------------------------------------
# pose errors
# ----------------------------------------------------------------------------------------------


def test_rotation_error_7_degrees_camera_vs_bottle():
    gt = make_rt(rot_z(25), (0.0, 0.0, 0.6), scale=0.3)
    about_x, about_y = gt.copy(), gt.copy()
    about_x[:3, :3] = gt[:3, :3] @ rot_x(7)
    about_y[:3, :3] = gt[:3, :3] @ rot_y(7)
    pred = np.stack([about_x, about_y])
    camera = pose_errors(pred, gt[None], pose_symmetry_codes("camera", np.ones(1)))
    bottle = pose_errors(pred, gt[None], pose_symmetry_codes("bottle", np.ones(1)))
    assert camera[0, 0, 0] == pytest.approx(7.0, abs=1e-6)
    assert camera[1, 0, 0] == pytest.approx(7.0, abs=1e-6)
    assert bottle[0, 0, 0] == pytest.approx(7.0, abs=1e-6)  # tilting the y axis counts
    # Turning about y is free. The symmetric branch is unclipped (AG-Pose): a cosine rounded just
    # above 1 gives NaN, which the matching counts as within every threshold.
    assert math.isnan(bottle[1, 0, 0]) or bottle[1, 0, 0] == pytest.approx(0.0, abs=1e-5)
    assert camera[0, 0, 1] == pytest.approx(0.0, abs=1e-12)


def test_mug_rotation_error_depends_on_handle_visibility():
    gt = make_rt(rot_x(-15), (0.0, 0.0, 0.6), scale=0.2)
    pred = gt.copy()
    pred[:3, :3] = gt[:3, :3] @ rot_y(7)
    visible = pose_errors(pred[None], gt[None], pose_symmetry_codes("mug", np.array([1])))
    hidden = pose_errors(pred[None], gt[None], pose_symmetry_codes("mug", np.array([0])))
    assert visible[0, 0, 0] == pytest.approx(7.0, abs=1e-6)
    assert math.isnan(hidden[0, 0, 0]) or hidden[0, 0, 0] == pytest.approx(0.0, abs=1e-5)
    tilted = gt.copy()
    tilted[:3, :3] = gt[:3, :3] @ rot_z(7)
    assert pose_errors(tilted[None], gt[None], pose_symmetry_codes("mug", np.array([0])))[0, 0, 0] == \
        pytest.approx(7.0, abs=1e-6)


def test_translation_error_in_cm():
    gt = make_rt(translation=(0.1, 0.2, 0.7))
    pred = make_rt(translation=(0.13, 0.24, 0.7))
    assert pose_errors(pred[None], gt[None])[0, 0, 1] == pytest.approx(5.0, abs=1e-9)  # 3-4-5 cm


def test_pose_errors_match_naive_twin():
    rng = np.random.default_rng(5)
    names = ["bottle", "camera", "mug", "mug", "laptop"]
    hv = np.array([1, 1, 0, 1, 1])
    gt_rts = np.stack([make_rt(random_rotation(rng), rng.uniform(-0.3, 0.3, 3), rng.uniform(0.1, 0.3))
                       for _ in names])
    pred_rts = np.stack([make_rt(random_rotation(rng), rng.uniform(-0.3, 0.3, 3), rng.uniform(0.1, 0.3))
                         for _ in range(3)])
    codes = np.array([pose_symmetry_codes(n, hv[j:j + 1])[0] for j, n in enumerate(names)])
    fast = pose_errors(pred_rts, gt_rts, codes)
    for i in range(3):
        for j, name in enumerate(names):
            np.testing.assert_allclose(fast[i, j], naive_pose_error(pred_rts[i], gt_rts[j], name, hv[j]), atol=1e-9)


def test_flip_branch_for_phone_like_classes():
    gt = make_rt(rot_x(10))
    pred = gt.copy()
    pred[:3, :3] = gt[:3, :3] @ rot_y(180) @ rot_x(3)
    assert pose_symmetry_codes("phone", np.ones(1)).tolist() == [2]
    err = pose_errors(pred[None], gt[None], pose_symmetry_codes("phone", np.ones(1)))
    assert err[0, 0, 0] == pytest.approx(3.0, abs=1e-5)
    assert pose_errors(pred[None], gt[None])[0, 0, 0] > 170


# ----------------------------------------------------------------------------------------------
# matching
# ----------------------------------------------------------------------------------------------


def test_iou_matching_greedy_in_row_order_and_strict_threshold():
    # Row 0 (highest score) takes GT 0, its best; row 1 then has only GT 1 left.
    ious = np.array([[0.8, 0.6], [0.9, 0.55]], dtype=np.float32)
    gt_match, pred_match = match_by_iou(ious, [0.5, 0.58])
    assert pred_match.tolist() == [[0, 1], [0, -1]]
    assert gt_match.tolist() == [[0, 1], [0, -1]]
    # IoU exactly at the threshold does not match (strict >), and the search goes on to a GT that
    # then cannot match either.
    gt_match, pred_match = match_by_iou(np.array([[0.5, 0.3]], dtype=np.float32), [0.5, 0.25])
    assert pred_match.tolist() == [[-1], [0]]
    # A taken best GT is skipped, not a stop.
    gt_match, pred_match = match_by_iou(np.array([[0.9, 0.2], [0.9, 0.7]], dtype=np.float32), [0.5])
    assert pred_match.tolist() == [[0, 1]]
    empty_gt, empty_pred = match_by_iou(np.zeros((0, 3), np.float32), [0.1])
    assert empty_gt.tolist() == [[-1, -1, -1]] and empty_pred.shape == (1, 0)


def test_pose_matching_inclusive_skip_and_nan():
    errors = np.array([
        [[4.0, 1.0], [5.0, 2.0]],    # pred 0: best GT 0 (sum 5)
        [[3.0, 1.0], [5.0, 2.0]],    # pred 1: GT 0 taken -> GT 1 at exactly (5, 2): inclusive
    ])
    gt_match, pred_match = match_by_pose(errors, [5, 3], [2])
    assert pred_match[0, 0].tolist() == [0, 1]
    # At 3 degrees: pred 0 fails GT 0 (4 > 3) and GT 1, pred 1 takes GT 0.
    assert pred_match[1, 0].tolist() == [-1, 0]
    # A GT that fails is skipped (the loop does not stop): pred's best-sum GT fails on shift.
    gt_match, pred_match = match_by_pose(np.array([[[0.0, 9.0], [4.0, 6.0], [1.0, 1.0]]]), [5], [2])
    assert pred_match[0, 0].tolist() == [2]
    # The visiting order is by degrees + cm: pred 0 prefers GT 1 (3 + 0.5) over GT 0 (1 + 4), which
    # leaves pred 1 without a partner (its GT 0 fails).
    errors = np.array([[[1.0, 4.0], [3.0, 0.5]], [[10.0, 10.0], [1.0, 1.0]]])
    assert match_by_pose(errors, [5], [5])[1][0, 0].tolist() == [1, -1]
    # NaN counts as within threshold (it is never > threshold).
    gt_match, pred_match = match_by_pose(np.array([[[np.nan, 0.0]]]), [5], [2])
    assert pred_match[0, 0].tolist() == [0]


# ----------------------------------------------------------------------------------------------
# average precision
# ----------------------------------------------------------------------------------------------


def test_average_precision_by_hand():
    # TP, FP, TP with 2 GT: precision 1, 1/2, 2/3; recall 1/2, 1/2, 1. Envelope at the recall steps:
    # 1 (to recall 1/2) and 2/3 (to 1) -> AP = 1/2 + 1/3 = 5/6.
    assert average_precision([True, False, True], [0.9, 0.8, 0.7], 2) == pytest.approx(5 / 6, abs=1e-6)
    # FP then TP, one GT: AP = 1/2.
    assert average_precision([False, True], [0.9, 0.8], 1) == pytest.approx(0.5, abs=1e-6)
    # Ranked by score, not by list order.
    assert average_precision([True, False], [0.1, 0.9], 1) == pytest.approx(0.5, abs=1e-6)
    # Recall never reaches 1: 1 of 3 GT found at rank 1 -> 1/3.
    assert average_precision([True, False], [0.9, 0.8], 3) == pytest.approx(1 / 3, abs=1e-6)
    assert average_precision([], [], 4) == 0.0
    assert math.isnan(average_precision([False, False], [0.5, 0.4], 0))


def test_average_precision_reproduces_float32_recall():
    # Recall steps of 1/36 are not exact in float32: the AP is off the exact fraction by ~1e-8,
    # like the reference (nocs_eval.md section 7), and equals the float32 loop twin.
    rng = np.random.default_rng(2)
    matched = np.ones(36, dtype=bool)
    matched[rng.choice(36, 7, replace=False)] = False
    scores = np.linspace(1, 0, 36)
    ap = average_precision(matched, scores, 36)
    assert ap == pytest.approx(naive_ap(matched, scores, 36), abs=1e-15)
    # Exact rational AP: each TP adds 1/36 at the envelope precision of its rank.
    from fractions import Fraction
    precision = [Fraction(int(matched[: k + 1].sum()), k + 1) for k in range(36)]
    exact = sum(max(precision[k:]) / 36 for k in range(36) if matched[k])
    assert 1e-10 < abs(ap - float(exact)) < 1e-6


def test_average_precision_matches_naive_twin():
    rng = np.random.default_rng(7)
    for _ in range(30):
        k = int(rng.integers(0, 25))
        matched = rng.uniform(size=k) < 0.6
        scores = rng.permutation(k).astype(np.float64)  # no ties
        num_gt = int(matched.sum() + rng.integers(0, 4))
        fast, slow = average_precision(matched, scores, num_gt), naive_ap(list(matched), list(scores), num_gt)
        if math.isnan(slow):
            assert math.isnan(fast)
        else:
            assert fast == pytest.approx(slow, abs=1e-12)


# ----------------------------------------------------------------------------------------------
# the evaluator
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("variant", ["original", "corrected"])
def test_perfect_results_give_100_everywhere(variant):
    rng = np.random.default_rng(0)
    results = [perfect_image(rng) for _ in range(3)]
    out = evaluate(results, iou=variant)
    assert out["iou_aps"].shape == (8, 4) and out["pose_aps"].shape == (8, 3, 3)
    for row in [out["table"]["mean"], *out["table"]["per_class"].values()]:
        for column in COLUMNS:
            assert row[column] == pytest.approx(100.0, abs=1e-4), (row, column)
    assert out["num_images"] == 3 and out["num_gt_instances"] == 18 and out["num_pred_instances"] == 18
    assert np.all(out["iou_aps"][0] == 0)  # background row stays 0


def test_two_predictions_greedy_score_order_and_ap_by_hand():
    # One camera GT (20 cm cube at 60 cm), two predictions shifted along x. With the corrected IoU:
    # A (score 0.9, 4 cm): (0.2 - 0.04) / (0.2 + 0.04) = 2/3; B (score 0.8, 1 cm): 0.19 / 0.21 = 0.905.
    gt_rt = make_rt(translation=(0.0, 0.0, 0.6))
    a = make_rt(translation=(0.04, 0.0, 0.6))
    b = make_rt(translation=(0.01, 0.0, 0.6))
    assert iou_3d(a, CUBE, gt_rt, CUBE, variant="corrected") == pytest.approx(2 / 3, abs=1e-6)
    results = [image([("camera", gt_rt, CUBE)], [("camera", a, CUBE, 0.9), ("camera", b, CUBE, 0.8)])]
    out = evaluate(results, iou="corrected")
    camera = out["table"]["per_class"]["camera"]
    # IoU 0.25 and 0.5: A comes first and takes the GT; B is a false positive ranked second -> AP 1.
    assert camera["IoU25"] == pytest.approx(100.0, abs=1e-4)
    assert camera["IoU50"] == pytest.approx(100.0, abs=1e-4)
    # IoU 0.75: A fails, B takes the GT. Ranking FP, TP: precision 0, 1/2 at recall 0, 1 -> AP 1/2.
    assert camera["IoU75"] == pytest.approx(50.0, abs=1e-4)
    # Pose: at IoU 0.1 A took the GT, so only A (0 deg, 4 cm) is evaluated: fails 2 cm, passes 5 cm.
    assert camera["5deg2cm"] == pytest.approx(0.0, abs=1e-9)
    assert camera["5deg5cm"] == pytest.approx(100.0, abs=1e-4)
    assert camera["10deg2cm"] == pytest.approx(0.0, abs=1e-9)
    assert camera["10deg5cm"] == pytest.approx(100.0, abs=1e-4)
    # The mean is over all six classes; the five absent ones count as 0.
    assert out["table"]["mean"]["IoU75"] == pytest.approx(50.0 / 6, abs=1e-4)
    assert out["table"]["per_class"]["bottle"]["IoU25"] == 0.0
    # Swapping the scores lets B take the GT at every threshold: all IoU APs 100, and 1 cm passes 2 cm.
    swapped = [image([("camera", gt_rt, CUBE)], [("camera", a, CUBE, 0.8), ("camera", b, CUBE, 0.9)])]
    camera = evaluate(swapped, iou="corrected")["table"]["per_class"]["camera"]
    assert camera["IoU75"] == pytest.approx(100.0, abs=1e-4)
    assert camera["5deg2cm"] == pytest.approx(100.0, abs=1e-4)


def one_camera_frame(rotation_error_deg: float, score: float) -> dict:
    gt_rt = make_rt()
    return image([("camera", gt_rt, CUBE)], [("camera", make_rt(rot_y(rotation_error_deg)), CUBE, score)])


def test_tied_scores_the_ap_follows_the_order_and_the_recall_does_not():
    # Four frames of one camera each: two poses exact, two 20 degrees off. Score 1 everywhere, as from
    # ground-truth masks: the ranked list is the sort's order of the ties, here the frames reversed.
    hits_first = [one_camera_frame(0, 1.0)] * 2 + [one_camera_frame(20, 1.0)] * 2
    aps, recalls = [], []
    for results in (hits_first, hits_first[::-1]):
        out = evaluate(results)
        assert out["tied_score_classes"] == ["camera"]
        aps.append(out["table"]["per_class"]["camera"]["10deg5cm"])
        recalls.append(out["recall_table"]["per_class"]["camera"]["10deg5cm"])
        assert out["pose_recall"][CLASS_ID["camera"], 1, 1] == pytest.approx(0.5)  # (10 deg, 5 cm) cell
        assert out["recall_table"]["mean"]["10deg5cm"] == pytest.approx(50.0 / 6)  # absent classes count 0
        assert set(out["recall_table"]["mean"]) == {"5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm"}
    # Misses ranked first: precision 1/3, 1/2 at recall 1/4, 1/2 -> AP 1/4; hits first: AP 1/2.
    assert sorted(aps) == [pytest.approx(25.0, abs=1e-4), pytest.approx(50.0, abs=1e-4)]
    assert recalls == [pytest.approx(50.0)] * 2
    # Scores that rank the frames: no tie; the recall is the same, the AP follows the scores.
    ranked = [one_camera_frame(0, 0.9), one_camera_frame(0, 0.8), one_camera_frame(20, 0.7),
              one_camera_frame(20, 0.6)]
    out = evaluate(ranked)
    assert out["tied_score_classes"] == []
    assert out["table"]["per_class"]["camera"]["10deg5cm"] == pytest.approx(50.0, abs=1e-4)
    assert out["recall_table"]["per_class"]["camera"]["10deg5cm"] == pytest.approx(50.0)
    # Predictions but no GT: 0 like the pose AP (nothing passes the IoU-0.1 pre-match), NaN like the AP
    # where every prediction is pose-evaluated; a single prediction is no tie.
    no_gt = [image([], [("camera", make_rt(), CUBE, 1.0)])]
    out = evaluate(no_gt)
    assert out["recall_table"]["per_class"]["camera"]["10deg5cm"] == 0.0 == out["table"]["per_class"]["camera"]["10deg5cm"]
    out = evaluate(no_gt, use_matches_for_pose=False)
    assert math.isnan(out["recall_table"]["per_class"]["camera"]["10deg5cm"])
    assert math.isnan(out["table"]["per_class"]["camera"]["10deg5cm"])
    assert out["tied_score_classes"] == []


def test_mug_with_invisible_handle_is_symmetric_end_to_end():
    gt_rt = make_rt(rot_x(10), (0.0, 0.05, 0.7), scale=0.15)
    scales = np.array([0.8, 0.5, 0.6])
    pred_rt = gt_rt.copy()
    pred_rt[:3, :3] = gt_rt[:3, :3] @ rot_y(90)  # turned about the mug's own axis
    for visible, expected_pose in ((0, 100.0), (1, 0.0)):
        results = [image([("mug", gt_rt, scales, visible)], [("mug", pred_rt, scales, 0.7)])]
        mug = evaluate(results)["table"]["per_class"]["mug"]
        assert mug["10deg5cm"] == pytest.approx(expected_pose, abs=1e-4)
        if visible == 0:  # 90 deg = 5 steps of 18: the symmetric search finds IoU 1
            assert mug["IoU75"] == pytest.approx(100.0, abs=1e-4)
    # A bottle turned the same way is symmetric whatever its handle flag says.
    results = [image([("bottle", gt_rt, scales, 1)], [("bottle", pred_rt, scales, 0.7)])]
    assert evaluate(results)["table"]["per_class"]["bottle"]["5deg2cm"] == pytest.approx(100.0, abs=1e-4)


def test_missed_detections_do_not_lower_pose_ap():
    rng = np.random.default_rng(1)
    results = [perfect_image(rng, ["camera"])]
    gt_only = perfect_image(rng, ["camera"])
    for key in ("pred_class_ids", "pred_scores", "pred_bboxes", "pred_RTs", "pred_scales"):
        gt_only[key] = gt_only[key][:0]
    camera = evaluate(results + [gt_only])["table"]["per_class"]["camera"]
    # Recall 1/2 at precision 1 for IoU; the missed GT never reaches the pose evaluation.
    assert camera["IoU50"] == pytest.approx(50.0, abs=1e-4)
    assert camera["5deg2cm"] == pytest.approx(100.0, abs=1e-4)


def test_class_with_predictions_but_no_gt_is_nan_and_mean_nan():
    rng = np.random.default_rng(4)
    res = perfect_image(rng)
    res["pred_class_ids"] = res["pred_class_ids"].copy()
    keep = res["gt_class_ids"] != CLASS_ID["laptop"]
    for key in ("gt_class_ids", "gt_bboxes", "gt_RTs", "gt_scales", "gt_handle_visibility"):
        res[key] = res[key][keep]
    out = evaluate([res])
    laptop = out["table"]["per_class"]["laptop"]
    assert math.isnan(laptop["IoU25"]) and math.isnan(out["table"]["mean"]["IoU50"])
    assert laptop["5deg2cm"] == 0.0  # its predictions never pass IoU 0.1
    assert out["table"]["mean"]["5deg2cm"] == pytest.approx(500.0 / 6, abs=1e-4)
    assert out["table"]["per_class"]["camera"]["IoU75"] == pytest.approx(100.0, abs=1e-4)


def test_empty_image_skipped_and_missing_handle_visibility_defaults_to_visible():
    rng = np.random.default_rng(6)
    res = perfect_image(rng, ["mug"])
    del res["gt_handle_visibility"]
    out = evaluate([res, image()])
    assert out["num_images"] == 1 and out["num_empty_images"] == 1
    assert out["table"]["per_class"]["mug"]["IoU50"] == pytest.approx(100.0, abs=1e-4)


@pytest.mark.parametrize("variant", ["original", "corrected"])
def test_evaluate_matches_naive_twin_on_random_results(variant):
    rng = np.random.default_rng(42 if variant == "original" else 43)
    results = random_results(rng, 40)
    before = copy.deepcopy(results)
    out = evaluate(results, iou=variant)
    iou_aps, pose_aps = naive_evaluate(results, variant)
    np.testing.assert_allclose(out["iou_aps"], iou_aps, atol=1e-9)
    np.testing.assert_allclose(out["pose_aps"], pose_aps, atol=1e-9)
    # Non-trivial data: neither all 0 nor all 100.
    assert 0.05 < out["iou_aps"][-1, 2] < 0.95 and 0.05 < out["pose_aps"][-1, 1, 1] < 0.95
    # Inputs are not modified.
    for a, b in zip(before, results):
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a if k != "image_path")


def test_pose_aps_identical_under_both_iou_variants():
    results = random_results(np.random.default_rng(9), 20)
    original, corrected = evaluate(results), evaluate(results, iou="corrected")
    np.testing.assert_array_equal(original["pose_aps"], corrected["pose_aps"])
    assert not np.array_equal(original["iou_aps"], corrected["iou_aps"])


def test_superset_threshold_lists_give_identical_shared_cells():
    results = random_results(np.random.default_rng(10), 15)
    base = evaluate(results)
    wide = evaluate(results, iou_thresholds=list(np.linspace(0, 1, 101)), degree_thresholds=[5, 10, 15],
                    shift_thresholds=[2, 5, 10])
    assert wide["table"] == base["table"]
    assert wide["iou_aps"].shape == (8, 101) and wide["pose_aps"].shape == (8, 4, 4)
    assert np.all(wide["iou_aps"][1:, -1] == 0)  # IoU 1.0 can never be met


# ----------------------------------------------------------------------------------------------
# validation
# ----------------------------------------------------------------------------------------------


def test_validation_errors_name_source_and_key():
    good = perfect_image(np.random.default_rng(0), ["can"])
    missing = {k: v for k, v in good.items() if k != "pred_RTs"}
    with pytest.raises(ResultFormatError, match=r"img7: missing required key 'pred_RTs'"):
        validate_result(missing, "img7")
    bad_shape = dict(good, gt_scales=np.ones((1, 4)))
    with pytest.raises(ResultFormatError, match="'gt_scales'.*shape"):
        validate_result(bad_shape, "x")
    bad_row = dict(good, gt_RTs=good["gt_RTs"].copy())
    bad_row["gt_RTs"][0, 3, 3] = 2.0
    with pytest.raises(ResultFormatError, match=r"'gt_RTs'.*\[0, 0, 0, 1\]"):
        validate_result(bad_row, "x")
    zero_box = dict(good, pred_bboxes=np.zeros((1, 4)))
    with pytest.raises(ResultFormatError, match="'pred_bboxes'.*all zeros"):
        validate_result(zero_box, "x")
    with pytest.raises(ResultFormatError, match=r"results\[1\]: missing required key 'gt_class_ids'"):
        evaluate([good, {"pred_class_ids": np.zeros(0)}])
    with pytest.raises(ValueError, match="unknown IoU variant"):
        evaluate([good], iou="oriented")
    with pytest.raises(ValueError, match="must contain 0.75"):
        evaluate([good], iou_thresholds=[0.1, 0.25, 0.5])


# ----------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------


def write_pickle(path, payload):
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as handle:
        pickle.dump(payload, handle)


def test_cli_directory_json_and_table(tmp_path, capsys):
    rng = np.random.default_rng(0)
    results = random_results(rng, 6)
    for k, res in enumerate(results):
        write_pickle(tmp_path / "results" / f"scene_{k % 2}" / f"results_{k:04d}.pkl", res)
    out_json = tmp_path / "out" / "metrics.json"
    assert cli.main([str(tmp_path / "results"), "--json", str(out_json)]) == 0
    printed = capsys.readouterr().out
    expected = evaluate(results)
    assert f"{expected['num_images']} images evaluated" in printed
    assert f"{expected['num_gt_instances']} GT instances" in printed
    assert "| class | IoU25 | IoU50 | IoU75 | 5°2cm | 5°5cm | 10°2cm | 10°5cm |" in printed
    lines = [line for line in printed.splitlines() if line.startswith("| ")]
    assert [line.split("|")[1].strip() for line in lines[1:]] == ["mean", *CLASSES]
    data = json.loads(out_json.read_text())
    assert set(data) == {"mean", "per_class", "pose_recall", "tied_score_classes"}
    assert list(data["per_class"]) == list(CLASSES) == list(data["pose_recall"]["per_class"])
    assert data["tied_score_classes"] == expected["tied_score_classes"]
    for name in CLASSES:
        want, got = expected["recall_table"]["per_class"][name]["10deg5cm"], data["pose_recall"]["per_class"][name]
        assert (got["10deg5cm"] is None) if math.isnan(want) else got["10deg5cm"] == pytest.approx(want)
    for row in [data["mean"], *data["per_class"].values()]:
        assert set(row) == set(COLUMNS)
    for column in COLUMNS:
        want = expected["table"]["mean"][column]
        assert (data["mean"][column] is None) if math.isnan(want) else data["mean"][column] == pytest.approx(want)
    mean_cells = lines[1].split("|")[2:-1]
    iou25 = expected["table"]["mean"]["IoU25"]
    assert mean_cells[0].strip() == ("NaN" if math.isnan(iou25) else f"{iou25:.1f}")


def test_cli_prints_the_recall_table_only_when_scores_tie(tmp_path, capsys):
    tied = tmp_path / "tied.pkl"
    write_pickle(tied, [one_camera_frame(0, 1.0), one_camera_frame(0, 1.0), one_camera_frame(20, 1.0)])
    assert cli.main([str(tied)]) == 0
    printed = capsys.readouterr().out
    assert "every prediction of camera has the same score" in printed
    recall_rows = printed.split("has the same score")[1].splitlines()
    assert "| class | 5°2cm | 5°5cm | 10°2cm | 10°5cm |" in recall_rows
    assert "| camera | 66.7 | 66.7 | 66.7 | 66.7 |" in recall_rows
    assert cli.main([str(tied), "--quiet"]) == 0
    assert "same score" not in capsys.readouterr().out
    ranked = tmp_path / "ranked.pkl"
    write_pickle(ranked, [one_camera_frame(0, 0.9), one_camera_frame(20, 0.5)])
    assert cli.main([str(ranked)]) == 0
    assert "same score" not in capsys.readouterr().out


def test_cli_json_percent_and_null_for_nan(tmp_path):
    rng = np.random.default_rng(4)
    res = perfect_image(rng)
    keep = res["gt_class_ids"] != CLASS_ID["bowl"]  # bowl: predictions without GT -> NaN
    for key in ("gt_class_ids", "gt_bboxes", "gt_RTs", "gt_scales", "gt_handle_visibility"):
        res[key] = res[key][keep]
    write_pickle(tmp_path / "one.pkl", [res])  # a single pickle holding a list
    out_json = tmp_path / "m.json"
    assert cli.main([str(tmp_path / "one.pkl"), "--json", str(out_json)]) == 0
    data = json.loads(out_json.read_text())
    assert data["per_class"]["camera"]["IoU50"] == pytest.approx(100.0, abs=1e-4)  # percent
    assert data["per_class"]["bowl"]["IoU25"] is None and data["mean"]["IoU25"] is None
    assert data["per_class"]["bowl"]["5deg2cm"] == 0.0
    assert "NaN" not in out_json.read_text()


def test_cli_single_dict_pickle_and_corrected_iou(tmp_path, capsys):
    gt_rt, pred_rt = make_rt(translation=(0, 0, 1.0)), make_rt(translation=(0.05, 0, 1.0))
    write_pickle(tmp_path / "frame.pkl", image([("camera", gt_rt, CUBE)], [("camera", pred_rt, CUBE, 0.5)]))
    out_json = tmp_path / "o.json"
    assert cli.main([str(tmp_path / "frame.pkl"), "--json", str(out_json)]) == 0
    assert json.loads(out_json.read_text())["per_class"]["camera"]["IoU75"] == pytest.approx(100.0, abs=1e-4)
    # Corrected IoU of the same pair is 0.6: IoU75 fails, IoU50 passes (--overwrite: the same OUT again).
    assert cli.main([str(tmp_path / "frame.pkl"), "--iou", "corrected", "--json", str(out_json), "--overwrite"]) == 0
    camera = json.loads(out_json.read_text())["per_class"]["camera"]
    assert camera["IoU75"] == 0.0 and camera["IoU50"] == pytest.approx(100.0, abs=1e-4)
    assert "corrected" in capsys.readouterr().out


def test_cli_corrupt_pickle_and_missing_key(tmp_path, capsys):
    good = perfect_image(np.random.default_rng(0), ["can"])
    write_pickle(tmp_path / "a_good.pkl", good)
    (tmp_path / "b_corrupt.pkl").write_bytes(b"\x80\x04 this is not a pickle")
    assert cli.main([str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "b_corrupt.pkl" in err and "cannot read pickle" in err

    (tmp_path / "b_corrupt.pkl").unlink()
    write_pickle(tmp_path / "c_missing.pkl", {k: v for k, v in good.items() if k != "pred_scores"})
    assert cli.main([str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "c_missing.pkl" in err and "'pred_scores'" in err

    # --skip-bad reports and goes on with the good file.
    (tmp_path / "b_corrupt.pkl").write_bytes(b"garbage")
    out_json = tmp_path / "m.json"
    assert cli.main([str(tmp_path), "--skip-bad", "--json", str(out_json)]) == 0
    captured = capsys.readouterr()
    assert "skipped" in captured.err and "b_corrupt.pkl" in captured.err and "c_missing.pkl" in captured.err
    assert "1 images evaluated" in captured.out
    assert json.loads(out_json.read_text())["per_class"]["can"]["IoU75"] == pytest.approx(100.0, abs=1e-4)


def test_cli_empty_directory_missing_path_and_wrong_payload(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert cli.main([str(tmp_path / "empty")]) == 2
    assert "no *.pkl" in capsys.readouterr().err
    assert cli.main([str(tmp_path / "nowhere")]) == 2
    assert "no such file" in capsys.readouterr().err
    write_pickle(tmp_path / "num.pkl", 42)
    assert cli.main([str(tmp_path / "num.pkl")]) == 2
    assert "num.pkl" in capsys.readouterr().err
    write_pickle(tmp_path / "bad_only.pkl", [{"gt_class_ids": np.zeros(0)}])
    assert cli.main([str(tmp_path / "bad_only.pkl"), "--skip-bad"]) == 2
    assert "no valid result dicts" in capsys.readouterr().err


def test_package_never_imports_torch_and_runs_as_module(tmp_path):
    import subprocess
    import sys

    write_pickle(tmp_path / "r.pkl", perfect_image(np.random.default_rng(0), ["bowl"]))
    code = ("import sys, mempose.eval, mempose.eval.iou, mempose.eval.metrics, mempose.eval.cli; "
            "assert 'torch' not in sys.modules, 'torch imported'; "
            f"raise SystemExit(mempose.eval.cli.main([{str(tmp_path / 'r.pkl')!r}]))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert "| bowl | 100.0 | 100.0 | 100.0 | 100.0 | 100.0 | 100.0 | 100.0 |" in done.stdout


def test_cli_json_never_replaces_a_file_without_overwrite(tmp_path):
    import subprocess
    import sys

    from fsguard import assert_unchanged, snapshot

    write_pickle(tmp_path / "frame.pkl", perfect_image(np.random.default_rng(0), ["bowl"]))
    mine = tmp_path / "notes.json"
    mine.write_text("my own notes\n")
    before = snapshot(tmp_path)
    for target in (mine, tmp_path):  # an existing file, a folder
        done = subprocess.run([sys.executable, "-m", "mempose.eval.cli", str(tmp_path / "frame.pkl"),
                               "--json", str(target)], capture_output=True, text=True, timeout=60)
        assert done.returncode == 2 and done.stdout == ""  # refused before any result was read
        (line,) = done.stderr.splitlines()
        assert line.startswith(f"mempose-eval: error: --json {target}: ")
        assert ("exists; pass --overwrite" if target == mine else "is a directory") in line
    assert_unchanged(before, tmp_path)
    # --overwrite replaces it atomically: the new table, no temporary file left beside it
    assert cli.main([str(tmp_path / "frame.pkl"), "--json", str(mine), "--overwrite"]) == 0
    assert json.loads(mine.read_text())["per_class"]["bowl"]["IoU25"] == pytest.approx(100.0, abs=1e-4)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frame.pkl", "notes.json"]


def test_cli_skip_bad_skips_a_refused_pickle_without_running_it(tmp_path, capsys):
    import os

    sentinel = tmp_path / "ran"

    class Hostile:
        def __reduce__(self):
            return os.system, (f"touch {sentinel}",)

    write_pickle(tmp_path / "a_good.pkl", perfect_image(np.random.default_rng(0), ["can"]))
    write_pickle(tmp_path / "b_hostile.pkl", {"image_path": "x", "pred_scores": Hostile()})
    assert cli.main([str(tmp_path)]) == 2
    assert "b_hostile.pkl: refused to load the results: pickle wants to call posix.system" in capsys.readouterr().err
    assert cli.main([str(tmp_path), "--skip-bad"]) == 0
    captured = capsys.readouterr()
    assert "skipped" in captured.err and "b_hostile.pkl: refused" in captured.err
    assert "1 images evaluated" in captured.out
    assert not sentinel.exists()
