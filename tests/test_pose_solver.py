"""mempose.geometry.pose_solver: which objects get the Umeyama fit, on correspondences made to order."""
from __future__ import annotations

import numpy as np
import pytest

from mempose.conventions import UMEYAMA_MAX_RESIDUAL
from mempose.geometry.pose_solver import check_pose_solver, solve_poses
from mempose.geometry.umeyama import umeyama_similarity


def rot_y(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])


def head_outputs(rng: np.random.Generator, noise: list[float]):
    """Objects whose keypoints are their NOCS under a true pose plus isotropic noise of the given RMS
    (a fraction of the diagonal), and a regressed pose 20 degrees off in yaw."""
    batch, m = len(noise), 96
    true_r = np.stack([rot_y(30.0 * k) for k in range(batch)])
    true_t = rng.normal(size=(batch, 3)) * 0.1 + [0.0, 0.0, 0.8]
    size = np.tile([0.12, 0.1, 0.08], (batch, 1))
    diag = np.linalg.norm(size, axis=1)
    nocs = rng.uniform(-0.5, 0.5, size=(batch, m, 3)) * (size / diag[:, None])[:, None, :]
    keypoints = diag[:, None, None] * np.einsum("bij,bmj->bmi", true_r, nocs) + true_t[:, None, :]
    for b, level in enumerate(noise):
        keypoints[b] += rng.normal(size=(m, 3)) * level * diag[b] / np.sqrt(3)
    regressed_r = np.einsum("bij,jk->bik", true_r, rot_y(20.0))
    regressed_t = true_t + 0.01
    return regressed_r, regressed_t, size, nocs, keypoints, true_r


def test_umeyama_fits_the_objects_within_the_residual_limit_and_regresses_the_rest():
    rng = np.random.default_rng(0)
    regressed_r, regressed_t, size, nocs, keypoints, true_r = head_outputs(rng, [0.0, 0.01, 0.03, 0.2])
    nocs[3, 0] = np.nan  # and an object whose fit is undefined
    rotation, translation, out_size, fitted = solve_poses("umeyama", regressed_r, regressed_t, size, nocs, keypoints)
    assert UMEYAMA_MAX_RESIDUAL == 0.05
    assert fitted.tolist() == [True, True, True, False]
    _, fit_r, fit_t = umeyama_similarity(nocs[:3], keypoints[:3])
    np.testing.assert_array_equal(rotation[:3], fit_r)
    np.testing.assert_array_equal(translation[:3], fit_t)
    np.testing.assert_allclose(rotation[0], true_r[0], atol=1e-9)  # exact correspondences: the true pose
    np.testing.assert_array_equal(rotation[3], regressed_r[3])
    np.testing.assert_array_equal(translation[3], regressed_t[3])
    np.testing.assert_array_equal(out_size, size)
    # the limit is a fraction of the box diagonal: noise of 10 % is fitted under a limit of 15 %, not 5 %
    regressed_r, regressed_t, size, nocs, keypoints, _ = head_outputs(rng, [0.1])
    assert not solve_poses("umeyama", regressed_r, regressed_t, size, nocs, keypoints)[3][0]
    assert solve_poses("umeyama", regressed_r, regressed_t, size, nocs, keypoints, max_residual=0.15)[3][0]


def test_regression_returns_the_heads_pose_and_inputs_are_not_modified():
    rng = np.random.default_rng(1)
    outputs = head_outputs(rng, [0.0, 0.0])[:5]
    before = [a.copy() for a in outputs]
    rotation, translation, size, fitted = solve_poses("regression", *outputs)
    assert not fitted.any()
    np.testing.assert_array_equal(rotation, outputs[0])
    np.testing.assert_array_equal(translation, outputs[1])
    assert solve_poses("umeyama", *outputs)[3].all()
    for a, b in zip(outputs, before):
        np.testing.assert_array_equal(a, b)
    empty = solve_poses("umeyama", np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 5, 3)),
                        np.zeros((0, 5, 3)))
    assert [a.shape for a in empty] == [(0, 3, 3), (0, 3), (0, 3), (0,)]


def test_an_unknown_solver_is_refused():
    with pytest.raises(ValueError, match="pose solver must be one of regression, umeyama, got 'ransac'"):
        check_pose_solver("ransac")
    with pytest.raises(ValueError, match="pose solver must be one of"):
        solve_poses("fit", np.eye(3)[None], np.zeros((1, 3)), np.ones((1, 3)), np.zeros((1, 4, 3)), np.zeros((1, 4, 3)))
