#!/usr/bin/env python3
"""How the umeyama pose solver's residual limit was chosen: per class, the share of objects within
10deg5cm and 5deg2cm for the regression, the umeyama solver at each limit, and the fit for every object.

    .venv/bin/python scripts/choose_pose_solver.py MODEL_DIR FRAMES [FRAMES ...] [--limits 0.04,0.05,...]

MODEL_DIR is an exported model directory; each FRAMES folder holds labelled frames in the NOCS layout
(mempose-synth writes them). Every labelled object is posed once with ground-truth masks (the
Predictor, the runtime's preprocessing and graphs; sampling seed (0, frame index)), and the pose head's
outputs of each frame are put through :func:`mempose.geometry.pose_solver.solve_poses` with every
solver and limit, so the rows differ by the solver alone. Errors are the evaluator's
(``pose_errors`` under the category set's symmetry rules); the shares are those of the trainer's
validation, not an AP. Choose on frames that are not the set you report on: the shipped limit (5 %)
was chosen on 60 training frames (out/data/train_a60) and 60 frames of held-out instances from another
scene seed (out/data/val200), and the held-out set of the README was only scored afterwards.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from mempose.cli_common import OneLineParser, UsageError, run_cli
from mempose.data.frames import FrameError
from mempose.data.pose_labels import label_similarity_transforms
from mempose.eval.metrics import SymmetryRules, pose_errors, pose_symmetry_codes
from mempose.geometry.pose_solver import solve_poses

DEFAULT_LIMITS = "0.03,0.04,0.05,0.06,0.08"


def collect(model_dir: str, folder: str) -> list[dict]:
    """One entry per posed object: the head's outputs, its class and ground truth."""
    from mempose import Predictor
    from mempose.train.dataset import NocsTrainDataset

    predictor = Predictor(model_dir, threads=1, pose_solver="regression")
    batches = []
    run_graphs = predictor.session.predict
    predictor.session.predict = lambda *args, **kwargs: batches.append(run_graphs(*args, **kwargs)) or batches[-1]
    rules = SymmetryRules.from_category_set(predictor.category_set)
    reader = NocsTrainDataset([folder], num_points=predictor.num_points, image_size=predictor.image_size,
                              augment=False, categories=predictor.category_set)
    objects = []
    for index in range(len(reader)):
        try:
            frame = reader.read_frame(index)
        except FrameError:
            continue
        if frame.gt is None or not frame.instances:
            continue
        batches.clear()
        items = [(frame.mask_of(inst), inst.category, 1.0, int(inst.instance_id), inst.bbox) for inst in frame.instances]
        poses = predictor.predict(frame.rgb, frame.depth_m, frame.intrinsics, items, seed=(0, index))
        if not batches:
            continue
        (batch,) = batches
        ok = [k for k, pose in enumerate(poses) if pose.status == "ok"]
        if len(ok) != len(batch.rotation):  # an object failed after the graphs: rows no longer pair up
            print(f"choose_pose_solver.py: {folder} frame {index}: a non-finite pose, frame left out", file=sys.stderr)
            continue
        gt = frame.gt
        gt_rts = label_similarity_transforms(gt)
        for row, k in enumerate(ok):  # the batch holds the posed objects, in order
            category = frame.instances[k].category
            objects.append({
                "category": category, "gt": gt_rts[k],
                "symmetry": pose_symmetry_codes(category, np.array([gt["handle_visibility"][k]]), rules),
                **{key: getattr(batch, key)[row] for key in ("rotation", "translation", "size", "kpt_nocs",
                                                             "keypoints")}})
    if not objects:
        raise UsageError(f"{folder}: no labelled object was posed")
    return objects


def shares(objects: list[dict], solver: str, limit: float) -> dict[str, tuple[float, float]]:
    stack = {key: np.stack([o[key] for o in objects]) for key in ("rotation", "translation", "size", "kpt_nocs",
                                                                    "keypoints")}
    rotation, translation, _, _ = solve_poses(solver, stack["rotation"], stack["translation"], stack["size"],
                                              stack["kpt_nocs"], stack["keypoints"], limit)
    errors = []
    for k, obj in enumerate(objects):
        rts = np.eye(4)
        rts[:3, :3], rts[:3, 3] = rotation[k], translation[k]
        errors.append(pose_errors(rts[None], obj["gt"][None], obj["symmetry"], clip_y_symmetric=True)[0, 0])
    errors = np.array(errors)
    out = {}
    for name in sorted({o["category"] for o in objects}):
        rows = np.array([o["category"] == name for o in objects])
        rot, shift = errors[rows, 0], errors[rows, 1]
        out[name] = (100 * float(np.mean((rot <= 10) & (shift <= 5))), 100 * float(np.mean((rot <= 5) & (shift <= 2))))
    return out


def main(argv: list[str] | None = None) -> int:
    return run_cli("choose_pose_solver.py", lambda: _main(argv))


def _main(argv: list[str] | None) -> int:
    parser = OneLineParser(prog="choose_pose_solver.py", description=__doc__.splitlines()[0])
    parser.add_argument("model", help="an exported model directory")
    parser.add_argument("frames", nargs="+", help="folders of labelled frames (NOCS layout)")
    parser.add_argument("--limits", default=DEFAULT_LIMITS,
                        help=f"the umeyama residual limits to compare, comma-separated (default {DEFAULT_LIMITS})")
    args = parser.parse_args(argv)
    try:
        limits = [float(v) for v in args.limits.split(",")]
    except ValueError:
        raise UsageError(f"--limits {args.limits!r}: comma-separated numbers expected") from None
    if not limits or not all(np.isfinite(v) and v >= 0 for v in limits):
        raise UsageError(f"--limits {args.limits!r}: limits must be finite and >= 0")
    for folder in args.frames:
        if not Path(folder).is_dir():
            raise UsageError(f"{folder}: not a folder")
    rows = [("regression", "regression", 0.0)] + [(f"umeyama {v:g}", "umeyama", v) for v in limits]
    rows.append(("umeyama, every fit", "umeyama", float("inf")))
    for folder in args.frames:
        objects = collect(args.model, folder)
        table = [(label, shares(objects, solver, limit)) for label, solver, limit in rows]
        names = list(table[0][1])
        print(f"\n{folder}: {len(objects)} objects; % within 10deg5cm / 5deg2cm (trainer's validation shares)\n")
        print("| solver | " + " | ".join(names) + " | mean |")
        print("|---|" + "---:|" * (len(names) + 1))
        for label, result in table:
            cells = [f"{result[n][0]:.1f} / {result[n][1]:.1f}" for n in names]
            mean = [float(np.mean([result[n][i] for n in names])) for i in (0, 1)]
            print(f"| {label} | " + " | ".join(cells) + f" | {mean[0]:.1f} / {mean[1]:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
