"""mempose.geometry.umeyama: the batched similarity fit against a per-set naive twin (Umeyama 1991, eq.
34-42 written out with plain sums), exact recovery, reflections, weights and degenerate sets."""
from __future__ import annotations

import numpy as np
import pytest

from mempose.geometry.umeyama import umeyama_similarity


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def naive_umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """One set, the paper's formulas: mu, sigma^2 and Sigma as plain means over the n points."""
    n = len(src)
    mu_x = sum(src) / n
    mu_y = sum(dst) / n
    var_x = sum(float(np.dot(x - mu_x, x - mu_x)) for x in src) / n
    sigma = sum(np.outer(y - mu_y, x - mu_x) for x, y in zip(src, dst)) / n
    u, d, vt = np.linalg.svd(sigma)
    s_mat = np.eye(3)
    if np.linalg.det(sigma) < 0:  # eq. 39/40: the sign that makes R a rotation
        s_mat[2, 2] = -1.0
    rotation = u @ s_mat @ vt
    scale = float(np.trace(np.diag(d) @ s_mat)) / var_x
    return scale, rotation, mu_y - scale * rotation @ mu_x


def test_recovers_a_known_similarity_exactly_in_a_batch():
    rng = np.random.default_rng(0)
    batch = 5
    rotations = np.stack([random_rotation(rng) for _ in range(batch)])
    scales = rng.uniform(0.05, 2.0, size=batch)
    translations = rng.normal(size=(batch, 3))
    src = rng.uniform(-0.5, 0.5, size=(batch, 96, 3))
    dst = scales[:, None, None] * np.einsum("bij,bmj->bmi", rotations, src) + translations[:, None, :]
    scale, rotation, translation = umeyama_similarity(src.astype(np.float32), dst.astype(np.float32))
    assert scale.dtype == rotation.dtype == translation.dtype == np.float64
    np.testing.assert_allclose(scale, scales, rtol=1e-5)
    np.testing.assert_allclose(rotation, rotations, atol=1e-5)
    np.testing.assert_allclose(translation, translations, atol=1e-5)


def test_equals_the_naive_twin_on_noisy_and_mirrored_sets():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(8, 24, 3))
    dst = np.einsum("ij,bmj->bmi", random_rotation(rng), src) * 0.3 + rng.normal(scale=0.05, size=src.shape)
    dst[:4, :, 0] *= -1  # half the sets mirrored: the best orthogonal fit is a reflection there
    scale, rotation, translation = umeyama_similarity(src, dst)
    for b in range(len(src)):
        want_s, want_r, want_t = naive_umeyama(src[b], dst[b])
        assert scale[b] == pytest.approx(want_s, rel=1e-10)
        np.testing.assert_allclose(rotation[b], want_r, atol=1e-10)
        np.testing.assert_allclose(translation[b], want_t, atol=1e-10)
        assert np.linalg.det(rotation[b]) == pytest.approx(1.0)
        np.testing.assert_allclose(rotation[b] @ rotation[b].T, np.eye(3), atol=1e-12)


def test_zero_weights_leave_outliers_out():
    rng = np.random.default_rng(2)
    rotation = random_rotation(rng)
    src = rng.normal(size=(1, 30, 3))
    dst = 0.7 * src @ rotation.T + np.array([0.1, -0.2, 0.9])
    dst[0, :5] += rng.normal(scale=1.0, size=(5, 3))  # five wild correspondences
    weights = np.ones((1, 30))
    weights[0, :5] = 0.0
    scale, fitted, translation = umeyama_similarity(src, dst, weights)
    np.testing.assert_allclose(fitted[0], rotation, atol=1e-10)
    assert scale[0] == pytest.approx(0.7)
    np.testing.assert_allclose(translation[0], [0.1, -0.2, 0.9], atol=1e-10)
    unweighted = umeyama_similarity(src, dst)[1]
    assert not np.allclose(unweighted[0], rotation, atol=1e-3)


def test_degenerate_and_non_finite_sets_give_nan_and_leave_the_others_alone():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(3, 10, 3))
    dst = src + 1.0
    src[1] = 0.25  # every source point the same: no rotation is defined
    dst[2, 4, 1] = np.nan
    scale, rotation, translation = umeyama_similarity(src, dst)
    assert np.isnan(scale[1:]).all() and np.isnan(rotation[1:]).all() and np.isnan(translation[1:]).all()
    np.testing.assert_allclose(rotation[0], np.eye(3), atol=1e-10)
    np.testing.assert_allclose(translation[0], [1.0, 1.0, 1.0], atol=1e-10)
    assert umeyama_similarity(np.zeros((0, 5, 3)), np.zeros((0, 5, 3)))[1].shape == (0, 3, 3)


@pytest.mark.parametrize("src_shape, dst_shape, weights, match", [
    ((2, 5, 3), (2, 6, 3), None, "both be"),
    ((5, 3), (5, 3), None, "both be"),
    ((2, 5, 2), (2, 5, 2), None, "both be"),
    ((2, 5, 3), (2, 5, 3), np.ones((2, 4)), "weights must be"),
    ((2, 5, 3), (2, 5, 3), -np.ones((2, 5)), "non-negative"),
    ((2, 5, 3), (2, 5, 3), np.zeros((2, 5)), "positive sum"),
])
def test_bad_arguments_raise_value_error(src_shape, dst_shape, weights, match):
    with pytest.raises(ValueError, match=match):
        umeyama_similarity(np.ones(src_shape), np.ones(dst_shape), weights)
