"""The pose of each object from the pose head's outputs, by the model's pose solver.

``regression`` (the paper's, the default): the rotation, translation and size the pose head regresses.

``umeyama``: the rotation and translation of the least-squares similarity fit
(:func:`mempose.geometry.umeyama.umeyama_similarity`) that maps the head's keypoint NOCS coordinates
onto the keypoints in the camera frame, the classical NOCS solver applied to the network's own
correspondences; the size stays the regressed one (the fit's scale only says the diagonal, the head
gives the extents). Why a second solver: a network trained far less than the paper's (the CPU preset,
docs/shipped_model.md) predicts the correspondences more precisely than it regresses the pose from
them. The fit's NOCS frame is the one the NOCS loss trains: ``R^T (k - t) / |size|``, so a perfect
head gives the true pose under both solvers.

The solver is recorded in the model directory's manifest (``mempose-export --pose-solver``) and can be
overridden per run (``mempose-run --pose-solver``, ``Predictor(pose_solver=...)``).
"""
from __future__ import annotations

import numpy as np

from mempose.conventions import POSE_SOLVERS
from mempose.geometry.umeyama import umeyama_similarity

__all__ = ["check_pose_solver", "solve_poses"]


def check_pose_solver(solver: object) -> str:
    """``solver`` if it is one of :data:`~mempose.conventions.POSE_SOLVERS`, else ValueError."""
    if solver not in POSE_SOLVERS:
        raise ValueError(f"pose solver must be one of {', '.join(POSE_SOLVERS)}, got {solver!r}")
    return str(solver)


def solve_poses(solver: str, rotation: np.ndarray, translation: np.ndarray, size: np.ndarray,
                kpt_nocs: np.ndarray, keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rotation (B, 3, 3), translation (B, 3), size (B, 3)) in float64, camera frame, metres.

    Args:
        solver: one of :data:`~mempose.conventions.POSE_SOLVERS`.
        rotation, translation, size: the pose head's regressed pose, (B, 3, 3), (B, 3), (B, 3).
        kpt_nocs: (B, M, 3) the head's NOCS coordinates of the keypoints.
        keypoints: (B, M, 3) the keypoints in the camera frame.

    A set of keypoint NOCS that all coincide has no fit: its rotation and translation are NaN
    (the caller's finite check reports the object).
    """
    check_pose_solver(solver)
    rotation = np.asarray(rotation, dtype=np.float64)
    translation = np.asarray(translation, dtype=np.float64)
    size = np.asarray(size, dtype=np.float64)
    if solver == "regression" or len(rotation) == 0:
        return rotation, translation, size
    _, rotation, translation = umeyama_similarity(kpt_nocs, keypoints)
    return rotation, translation, size
