"""The pose of each object from the pose head's outputs, by the model's pose solver.

``regression`` (the paper's, the default): the rotation, translation and size the pose head regresses.

``umeyama``: the rotation and translation of the least-squares similarity fit
(:func:`mempose.geometry.umeyama.umeyama_similarity`) that maps the head's keypoint NOCS coordinates
onto the keypoints in the camera frame (the classical NOCS solver on the network's own
correspondences), for each object whose correspondences the fit explains: RMS residual at most
``max_residual`` (:data:`~mempose.conventions.UMEYAMA_MAX_RESIDUAL`, 5 %) of the regressed box
diagonal. The other objects keep the regression, as do those whose fit is undefined (coincident or
non-finite NOCS). The size is always the regressed one (the fit's scale gives the diagonal only).

Why: a network trained far less than the paper's (the CPU preset) predicts the keypoint NOCS more
precisely than it regresses the pose from them, except where its NOCS are not a rigid copy of the
object (the mug, whose handle yaw it has not learned: RMS residuals of 7-8 % against 2-5 % for the
other classes); docs/shipped_model.md has the measurements and how the 5 % was chosen. The NOCS frame
is the one the NOCS loss trains, ``R^T (k - t) / |size|``, so a perfect head gives the true pose under
both solvers.

The solver is recorded in the model directory's manifest (``mempose-export --pose-solver``) and can be
overridden per run (``mempose-run --pose-solver``, ``Predictor(pose_solver=...)``).
"""
from __future__ import annotations

import numpy as np

from mempose.conventions import POSE_SOLVERS, UMEYAMA_MAX_RESIDUAL
from mempose.geometry.umeyama import umeyama_similarity

__all__ = ["check_pose_solver", "solve_batch", "solve_poses"]


def check_pose_solver(solver: object) -> str:
    """``solver`` if it is one of :data:`~mempose.conventions.POSE_SOLVERS`, else ValueError."""
    if solver not in POSE_SOLVERS:
        raise ValueError(f"pose solver must be one of {', '.join(POSE_SOLVERS)}, got {solver!r}")
    return str(solver)


def solve_poses(solver: str, rotation: np.ndarray, translation: np.ndarray, size: np.ndarray,
                kpt_nocs: np.ndarray, keypoints: np.ndarray, max_residual: float = UMEYAMA_MAX_RESIDUAL,
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(rotation (B, 3, 3), translation (B, 3), size (B, 3), fitted (B,) bool), float64, camera frame.

    Args:
        solver: one of :data:`~mempose.conventions.POSE_SOLVERS`.
        rotation, translation, size: the pose head's regressed pose, (B, 3, 3), (B, 3), (B, 3) metres.
        kpt_nocs: (B, M, 3) the head's NOCS coordinates of the keypoints.
        keypoints: (B, M, 3) the keypoints in the camera frame, metres.
        max_residual: ``umeyama`` only: the largest RMS fit residual, as a fraction of ``|size|``, for
            which the fit replaces the regressed R and t.

    ``fitted`` marks the objects whose R and t are the fit's (all False for ``regression``).
    """
    check_pose_solver(solver)
    rotation = np.array(rotation, dtype=np.float64)
    translation = np.array(translation, dtype=np.float64)
    size = np.asarray(size, dtype=np.float64)
    fitted = np.zeros(len(rotation), dtype=bool)
    if solver == "regression" or len(rotation) == 0:
        return rotation, translation, size, fitted
    kpt_nocs = np.asarray(kpt_nocs, dtype=np.float64)
    keypoints = np.asarray(keypoints, dtype=np.float64)
    scale, fit_rotation, fit_translation = umeyama_similarity(kpt_nocs, keypoints)
    mapped = scale[:, None, None] * np.einsum("bij,bmj->bmi", fit_rotation, kpt_nocs) + fit_translation[:, None, :]
    rms = np.sqrt(np.mean(np.sum((mapped - keypoints) ** 2, axis=-1), axis=-1))
    with np.errstate(invalid="ignore"):  # NaN (an undefined fit) compares False: the regression stays
        fitted = rms <= max_residual * np.linalg.norm(size, axis=-1)
    rotation[fitted] = fit_rotation[fitted]
    translation[fitted] = fit_translation[fitted]
    return rotation, translation, size, fitted


def solve_batch(batch, solver: str, max_residual: float | None = None,
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`solve_poses` of a :class:`~mempose.runtime.session.PoseBatch` (the graphs' outputs of
    one call); ``max_residual`` None: :data:`~mempose.conventions.UMEYAMA_MAX_RESIDUAL`."""
    limit = UMEYAMA_MAX_RESIDUAL if max_residual is None else max_residual
    return solve_poses(solver, batch.rotation, batch.translation, batch.size, batch.kpt_nocs, batch.keypoints, limit)
