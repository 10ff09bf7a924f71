"""Pose parity of two runtimes of one model: the same rendered objects, their pose differences.

The check behind ``mempose-export --int8`` (int8 graphs against fp32), the OpenVINO bf16 backbone and
``benchmarks/fps.py``'s accuracy columns: two :class:`~mempose.runtime.session.PoseSession` (frozen
memory, so both read the same bank) pose the same objects, rendered by ``mempose-synth`` (test split,
fixed seed, one batch per rendered frame as ``mempose-run`` batches them, so per-tensor activation
ranges are those of real use). Per object: rotation (geodesic angle between the two rotations,
degrees), translation (cm) and size (L2 norm of the extents' difference, cm). The candidate passes when
at least 95 % of the objects are within 1 degree AND 0.5 cm of the reference.

Any category set: the rendered objects are of the six NOCS classes. An object of a class the model
knows is posed as that class; when the model's set has classes the renderer lacks (``housecat6d``'s box,
a user's jar), the objects of the NOCS classes outside the set stand in for them, labelled with those
classes in turn (:func:`parity_category_indices`), so every memory buffer and NOCS head bin of the model
is compared. Parity compares two runtimes on the same inputs, not pose accuracy, so a stand-in's class
need not match its shape; the record's ``test_set`` names the stand-ins. A set made of NOCS classes only
(``nocs``, or a part of it) has none: objects of other classes are skipped.

NumPy only (no torch, no onnx): the sessions are passed in.
"""
from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from mempose.conventions import REAL275_INTRINSICS
from mempose.data import synth
from mempose.data.preprocess import InstanceError, instance_inputs, prepare_depth
from mempose.data.shapes import CATEGORIES
from mempose.errors import MemPoseError
from mempose.geometry.pose_solver import solve_batch

DEFAULT_TEST_OBJECTS = 64
TEST_SET_SEED = 9001  # mempose-synth test split; training used seeds 1 and 2 (models/README.md)
TEST_VIEWS_PER_SCENE = 2
ROTATION_TOLERANCE_DEG = 1.0
TRANSLATION_TOLERANCE_CM = 0.5
MIN_PASS_FRACTION = 0.95


class ParityError(RuntimeError, MemPoseError):
    """The rendered test set could not be made for the model's categories."""


def stand_in_categories(categories: Sequence[str]) -> list[str]:
    """The classes of ``categories`` the rendered test set has no objects of, in the set's order."""
    return [name for name in categories if name not in CATEGORIES]


def parity_category_indices(names: Sequence[str], categories: Sequence[str]) -> list[int | None]:
    """The index into ``categories`` each rendered object (NOCS class ``names``, in rendering order) is
    posed as (module docstring): its own class when the set has it, else the next of
    :func:`stand_in_categories` in turn, else None (skipped)."""
    stand_ins = stand_in_categories(categories)
    indices: list[int | None] = []
    turn = 0
    for name in names:
        if name in categories:
            indices.append(list(categories).index(name))
        elif stand_ins:
            indices.append(list(categories).index(stand_ins[turn % len(stand_ins)]))
            turn += 1
        else:
            indices.append(None)
    return indices


def rendered_test_batches(count: int, num_points: int, image_size: int, categories: list[str],
                          seed: int = TEST_SET_SEED) -> Iterator[dict[str, np.ndarray]]:
    """``count`` objects of rendered ``mempose-synth`` test scenes, one batch per frame.

    Each batch: ``rgb`` (B, 3, S, S) float32, ``points`` (B, N, 3) float32, ``choose_idx`` (B, N)
    int64, ``category`` (B,) int64 indices into ``categories`` (:func:`parity_category_indices` over
    the objects in rendering order: the class, a stand-in for a class the renderer lacks, or skipped;
    objects with too few depth pixels are skipped, taking no turn). Deterministic for a seed.
    """
    intrinsics = REAL275_INTRINSICS
    camera = synth.RenderCamera(intrinsics)
    done = 0
    posed: list[str] = []  # NOCS classes of the objects taken so far: the stand-ins' turns follow them
    scene_index = 0
    while done < count:
        scene_index += 1
        if scene_index > 100 + count:
            raise ParityError(f"rendered scenes gave only {done} usable objects of {categories}")
        rng = synth.scene_rng(seed, "test", scene_index)
        scene = synth.compose_scene(rng, "test")
        for view, frame in enumerate(synth.render_scene_frames(scene, rng, TEST_VIEWS_PER_SCENE, camera)):
            depth = prepare_depth(frame.depth.astype(np.float32) / 1000.0)  # mm -> m, holes filled once
            sample_rng = np.random.default_rng((seed, scene_index, view))
            objects = []
            for instance_id, class_id, bbox in zip(frame.labels["instance_ids"], frame.labels["class_ids"],
                                                   frame.labels["bboxes"]):
                name = CATEGORIES[int(class_id) - 1]
                index = parity_category_indices([*posed, name], categories)[-1]
                if index is None or done + len(objects) >= count:
                    continue
                try:
                    inputs = instance_inputs(frame.color, depth, frame.mask == instance_id, bbox, intrinsics,
                                             num_points=num_points, image_size=image_size, rng=sample_rng,
                                             fill_holes=False)
                except InstanceError:
                    continue
                posed.append(name)
                objects.append((index, inputs))
            if not objects:
                continue
            done += len(objects)
            yield {
                "rgb": np.stack([p["rgb"] for _, p in objects]),
                "points": np.stack([p["points"] for _, p in objects]),
                "choose_idx": np.stack([p["choose_idx"] for _, p in objects]),
                "category": np.array([c for c, _ in objects], dtype=np.int64),
            }
            if done >= count:
                return


def rotation_angle_deg_chord(rot_a: np.ndarray, rot_b: np.ndarray) -> np.ndarray:
    """Geodesic angle (degrees) between rotations (..., 3, 3).

    ``||A - B||_F = 2 sqrt(2) sin(theta / 2)``; unlike ``arccos((trace(A^T B) - 1) / 2)`` this keeps
    its precision at the hundredths of a degree that int8 differences are.
    """
    diff = np.asarray(rot_a, np.float64) - np.asarray(rot_b, np.float64)
    chord = np.sqrt(np.einsum("...ij,...ij->...", diff, diff)) / (2.0 * np.sqrt(2.0))
    return np.degrees(2.0 * np.arcsin(np.clip(chord, 0.0, 1.0)))


def _stats(values: np.ndarray) -> dict[str, float]:
    return {"median": float(np.median(values)), "p95": float(np.percentile(values, 95)),
            "max": float(np.max(values))}


def compare_sessions(reference: Any, candidate: Any, objects: int = DEFAULT_TEST_OBJECTS,
                     rotation_tol_deg: float = ROTATION_TOLERANCE_DEG,
                     translation_tol_cm: float = TRANSLATION_TOLERANCE_CM,
                     min_fraction: float = MIN_PASS_FRACTION, seed: int = TEST_SET_SEED,
                     batches: list[dict[str, np.ndarray]] | None = None) -> dict[str, Any]:
    """Pose differences between two :class:`PoseSession` of one model on rendered test objects.

    ``reference`` is the fp32 session, ``candidate`` the one under test (int8 graphs, OpenVINO
    bf16, ...); both must run frozen memory, so that both see the same bank. The poses compared are
    those the runtime reports: the graphs' outputs through the model manifest's pose solver
    (:mod:`mempose.geometry.pose_solver`), so that a fit near its residual limit that one precision
    takes and the other does not counts too. ``batches``: the
    :func:`rendered_test_batches` of (``objects``, ``seed``) when already rendered (several
    candidates), else rendered here. Returns the accuracy record: per-object differences, their
    median / p95 / max, the fraction within both tolerances and ``passed`` (that fraction >=
    ``min_fraction``).
    """
    if batches is None:
        batches = list(rendered_test_batches(objects, reference.num_points, reference.image_size,
                                             reference.categories, seed))
    solver = reference.manifest.pose_solver
    rotation, translation, size, category = [], [], [], []
    for batch in batches:
        args = (batch["rgb"], batch["points"], batch["choose_idx"], batch["category"])
        ref_r, ref_t, ref_s, _ = solve_batch(reference.predict(*args), solver["name"], solver["max_residual"])
        got_r, got_t, got_s, _ = solve_batch(candidate.predict(*args), solver["name"], solver["max_residual"])
        rotation.append(rotation_angle_deg_chord(ref_r, got_r))
        translation.append(np.linalg.norm(ref_t - got_t, axis=1) * 100)
        size.append(np.linalg.norm(ref_s - got_s, axis=1) * 100)
        category.extend(reference.categories[c] for c in batch["category"])
    rot, trans, sz = np.concatenate(rotation), np.concatenate(translation), np.concatenate(size)
    within = (rot <= rotation_tol_deg) & (trans <= translation_tol_cm)
    fraction = float(within.mean())
    stand_ins = stand_in_categories(reference.categories)
    return {
        "objects": int(rot.size),
        "pose_solver": solver["name"],
        "test_set": f"mempose-synth test split, seed {seed}, {TEST_VIEWS_PER_SCENE} views per scene, "
                    f"one batch per frame, frozen memory"
                    + (f"; objects of NOCS classes outside the set stand in for {', '.join(stand_ins)}"
                       if stand_ins else ""),
        "rotation_deg": _stats(rot),
        "translation_cm": _stats(trans),
        "size_cm": _stats(sz),
        "criterion": {"rotation_deg": rotation_tol_deg, "translation_cm": translation_tol_cm,
                      "min_fraction": min_fraction},
        "fraction_within": fraction,
        "passed": bool(fraction >= min_fraction),
        "per_object": {"category": category, "rotation_deg": [round(float(v), 5) for v in rot],
                       "translation_cm": [round(float(v), 5) for v in trans],
                       "size_cm": [round(float(v), 5) for v in sz]},
    }


def accuracy_table(accuracy: dict[str, Any], label: str = "int8") -> list[str]:
    """The log lines of an accuracy record (``label``: what was compared with fp32)."""
    crit = accuracy["criterion"]
    lines = [f"  {label} vs fp32 on {accuracy['objects']} objects ({accuracy['test_set']}):",
             f"    {'':16s} {'median':>9s} {'p95':>9s} {'max':>9s}"]
    for key, label in (("rotation_deg", "rotation (deg)"), ("translation_cm", "translation (cm)"),
                       ("size_cm", "size (cm)")):
        s = accuracy[key]
        lines.append(f"    {label:16s} {s['median']:9.4f} {s['p95']:9.4f} {s['max']:9.4f}")
    lines.append(f"    within {crit['rotation_deg']:g} deg and {crit['translation_cm']:g} cm: "
                 f"{accuracy['fraction_within']:.1%} (need {crit['min_fraction']:.0%}): "
                 f"{'passed' if accuracy['passed'] else 'FAILED'}")
    return lines
