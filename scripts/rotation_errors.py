#!/usr/bin/env python3
"""Where a run's rotation error sits, per class: the tilt of the up axis and the yaw about it.

    .venv/bin/python scripts/rotation_errors.py out/eval/tiny_next/run_frozen/results [--json OUT]

Reads mempose-run's result pickles (the safe loader of mempose-eval) of frames with ground truth.
Each ground-truth object is paired with the prediction of its class nearest to it in translation
(mempose-run with ground-truth masks predicts one per object); an object of a class with no
prediction left counts as missing. With R_rel = R_gt^T R_pred (the raw rotations, no symmetry rule):

* tilt = the angle between the predicted and the true up axis (object y);
* yaw = the signed angle about the true y axis of the predicted x axis, projected on the true
  xz-plane, in (-180, 180];
* error = the protocol's rotation error (mempose-eval's ``pose_errors`` under the set's symmetry rules):
  the tilt where the yaw is free (symmetry "y", and the handle rule's class with the handle hidden),
  the geodesic angle otherwise.

The yaw columns are left empty where the yaw is free; the handle rule's class (the mug) gets one row
per handle visibility. Medians and p90 in degrees; "within" = share of objects with |yaw| at most
10 / 30 / 60 degrees.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

from mempose.categories import CategorySet, CategorySetError, get_category_set
from mempose.cli_common import OneLineParser, UsageError, run_cli
from mempose.eval.cli import load_results
from mempose.eval.metrics import (
    ResultFormatError,
    SymmetryRules,
    pose_errors,
    pose_symmetry_codes,
    unit_rotations,
    validate_result,
)

YAW_BOUNDS = (10.0, 30.0, 60.0)
COLUMNS = ("objects", "missing", "error_median", "tilt_median", "tilt_p90", "abs_yaw_median") + tuple(
    f"yaw_within_{int(b)}" for b in YAW_BOUNDS)
MAX_TABLE_BYTES = 1 << 20  # a --json table is a few KB


def tilt_and_yaw_deg(rot_gt: np.ndarray, rot_pred: np.ndarray) -> tuple[float, float]:
    """(tilt, signed yaw) in degrees of one predicted rotation against the true one."""
    rel = rot_gt.T @ rot_pred  # the prediction's axes in the true object frame
    tilt = math.degrees(math.acos(float(np.clip(rel[1, 1], -1.0, 1.0))))
    x_axis = rel[:, 0]
    yaw = math.degrees(math.atan2(-float(x_axis[2]), float(x_axis[0])))  # +x toward -z is a positive turn about y
    return tilt, yaw


def row_key(name: str, handle_rule: bool, handle_visible: bool) -> str:
    if not handle_rule:
        return name
    return f"{name} (handle {'visible' if handle_visible else 'hidden'})"


def collect(results: list[dict], categories: CategorySet) -> dict[str, dict]:
    """Per row: lists of tilt, yaw, error and the missing count."""
    by_id = {c.class_id: c for c in categories.categories}
    rules = SymmetryRules.from_category_set(categories)
    rows: dict[str, dict] = {}
    for result in results:
        fields = validate_result(result)
        pred_rot = unit_rotations(fields["pred_RTs"])
        pred_t = fields["pred_RTs"][:, :3, 3]
        taken = np.zeros(len(pred_rot), dtype=bool)
        gt_rot = unit_rotations(fields["gt_RTs"])
        for k, class_id in enumerate(fields["gt_class_ids"]):
            category = by_id.get(int(class_id))
            if category is None:
                continue  # a class outside the set cannot be scored
            visible = bool(fields["gt_handle_visibility"][k])
            yaw_free = category.is_y_symmetric(handle_visible=visible)
            key = row_key(category.name, category.symmetric_without_handle, visible)
            row = rows.setdefault(key, {"tilt": [], "yaw": [], "error": [], "missing": 0, "yaw_free": yaw_free})
            candidates = np.flatnonzero((fields["pred_class_ids"] == class_id) & ~taken)
            if candidates.size == 0:
                row["missing"] += 1
                continue
            distance = np.linalg.norm(pred_t[candidates] - fields["gt_RTs"][k, :3, 3], axis=1)
            j = int(candidates[int(np.argmin(distance))])
            taken[j] = True
            tilt, yaw = tilt_and_yaw_deg(gt_rot[k], pred_rot[j])
            code = pose_symmetry_codes(category.name, np.array([int(visible)]), rules)
            # the evaluator's rule, its cosine clipped (a median needs no NaN from rounding)
            error = pose_errors(fields["pred_RTs"][j], fields["gt_RTs"][k], code, clip_y_symmetric=True)[0, 0, 0]
            row["tilt"].append(tilt)
            row["yaw"].append(yaw)
            row["error"].append(float(error))
    return rows


def summarise(rows: dict[str, dict]) -> dict[str, dict[str, float | int | None]]:
    out: dict[str, dict[str, float | int | None]] = {}
    for key in sorted(rows):
        row = rows[key]
        tilt, yaw, error = (np.asarray(row[n], dtype=np.float64) for n in ("tilt", "yaw", "error"))
        values = np.concatenate([tilt, yaw, error])
        if not np.all(np.isfinite(values)):
            raise UsageError(f"{key}: a rotation is not finite")
        stats: dict[str, float | int | None] = {"objects": int(tilt.size), "missing": int(row["missing"])}
        has = tilt.size > 0
        stats["error_median"] = float(np.median(error)) if has else None
        stats["tilt_median"] = float(np.median(tilt)) if has else None
        stats["tilt_p90"] = float(np.percentile(tilt, 90)) if has else None
        yaw_stats = has and not row["yaw_free"]
        stats["abs_yaw_median"] = float(np.median(np.abs(yaw))) if yaw_stats else None
        for bound in YAW_BOUNDS:
            stats[f"yaw_within_{int(bound)}"] = float(np.mean(np.abs(yaw) <= bound) * 100) if yaw_stats else None
        out[key] = stats
    return out


def markdown(summary: dict[str, dict]) -> list[str]:
    lines = ["| class | objects | missing | error median | tilt median | tilt p90 | abs yaw median | "
             + " | ".join(f"yaw within {int(b)} deg %" for b in YAW_BOUNDS) + " |",
             "|---|" + "---:|" * (len(COLUMNS))]
    for key, stats in summary.items():
        cells = [str(stats["objects"]), str(stats["missing"])]
        cells += ["" if stats[c] is None else f"{stats[c]:.1f}" for c in COLUMNS[2:]]
        lines.append(f"| {key} | " + " | ".join(cells) + " |")
    return lines


def check_replaceable(out: Path, overwrite: bool) -> None:
    """An existing --json file is replaced only with --overwrite and only when it is this script's table."""
    if not overwrite:
        raise UsageError(f"--json {out}: exists; pass --overwrite to replace it")
    try:
        if not out.is_file() or out.is_symlink() or out.stat().st_size > MAX_TABLE_BYTES:
            raise ValueError
        table = json.loads(out.read_text(encoding="utf-8"))
        if not (isinstance(table, dict) and table
                and all(isinstance(v, dict) and set(v) == set(COLUMNS) for v in table.values())):
            raise ValueError
    except (OSError, UnicodeDecodeError, ValueError):
        raise UsageError(f"--json {out}: not a table this script wrote; refusing to replace it") from None


def main(argv: list[str] | None = None) -> int:
    return run_cli("rotation_errors.py", lambda: _main(argv))


def _main(argv: list[str] | None) -> int:
    parser = OneLineParser(prog="rotation_errors.py", description=__doc__.splitlines()[0])
    parser.add_argument("results", help="mempose-run's results/ folder (searched for *.pkl) or one pickle")
    parser.add_argument("--categories", default="nocs", metavar="NAME|FILE",
                        help="the category set whose class ids the pickles use")
    parser.add_argument("--json", dest="json_out", default=None, metavar="OUT", help="also write the table here")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --json file")
    args = parser.parse_args(argv)
    try:
        categories = get_category_set(args.categories)
    except CategorySetError as exc:
        raise UsageError(f"--categories: {exc}") from None
    out = Path(args.json_out) if args.json_out else None
    if out is not None and (out.exists() or out.is_symlink()):
        check_replaceable(out, args.overwrite)
    try:
        results, _ = load_results(args.results)
        summary = summarise(collect(results, categories))
    except ResultFormatError as exc:
        raise UsageError(str(exc)) from None
    if not summary:
        raise UsageError(f"{args.results}: no ground-truth object of the set's classes")
    print("\n".join(markdown(summary)))
    if out is not None:
        from mempose.atomic import atomic_write_bytes

        atomic_write_bytes(out, (json.dumps(summary, indent=2, allow_nan=False) + "\n").encode())
    return 0


if __name__ == "__main__":
    sys.exit(main())
