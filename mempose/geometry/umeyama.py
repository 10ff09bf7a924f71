"""Umeyama's least-squares similarity transform, batched (NumPy only).

For each of B point sets, the scale s > 0, rotation R and translation t that minimise
``sum_i w_i |dst_i - (s R src_i + t)|^2`` (Umeyama 1991, the solver of the NOCS paper):

* column vectors: ``dst ~ s * R @ src + t``, so with ``src`` in an object's NOCS frame and ``dst`` in
  the camera frame, R's columns are the object's axes in the camera frame (mempose.conventions);
* R is a proper rotation (det +1): where the best orthogonal fit is a reflection, the sign of its
  smallest singular direction is flipped, as Umeyama prescribes;
* computed in float64 whatever the input dtype.

A set whose weighted ``src`` points all coincide (their RMS spread about their mean below
:data:`DEGENERATE_SPREAD` times their RMS distance from the origin) has no defined fit, and a set with
a NaN or inf point none: their s, R and t are NaN (never an exception), so a caller's finite check
sees them.
"""
from __future__ import annotations

import numpy as np

__all__ = ["DEGENERATE_SPREAD", "umeyama_similarity"]

DEGENERATE_SPREAD = 1e-6  # RMS spread of the src points about their mean, relative to their RMS norm


def umeyama_similarity(src: np.ndarray, dst: np.ndarray,
                       weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fit ``dst ~ s R src + t`` for each of B sets of M corresponding points.

    Args:
        src: (B, M, 3) source points (e.g. predicted NOCS coordinates).
        dst: (B, M, 3) target points (e.g. the keypoints in the camera frame), row i paired with src's.
        weights: (B, M) non-negative weights, each row with a positive sum; None: all equal.

    Returns:
        ``(scale (B,), rotation (B, 3, 3), translation (B, 3))``, float64; NaN for a degenerate set.

    Raises:
        ValueError: shapes that do not pair up, or weights that are negative or sum to zero in a row.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim != 3 or src.shape[-1] != 3 or src.shape != dst.shape:
        raise ValueError(f"src and dst must both be (B, M, 3), got {src.shape} and {dst.shape}")
    if weights is None:
        weights = np.ones(src.shape[:2])
    weights = np.asarray(weights, dtype=np.float64)
    if weights.shape != src.shape[:2]:
        raise ValueError(f"weights must be (B, M) = {src.shape[:2]}, got {weights.shape}")
    total = weights.sum(axis=1, keepdims=True)
    if np.any(weights < 0) or np.any(total <= 0):
        raise ValueError("weights must be non-negative with a positive sum per set")
    weights = weights / total
    finite = np.isfinite(src).all(axis=(1, 2)) & np.isfinite(dst).all(axis=(1, 2)) & np.isfinite(weights).all(axis=1)
    if not finite.all():  # the SVD would fail on them; the others are fitted alone
        scale = np.full(len(src), np.nan)
        rotation = np.full((len(src), 3, 3), np.nan)
        translation = np.full((len(src), 3), np.nan)
        if finite.any():
            scale[finite], rotation[finite], translation[finite] = umeyama_similarity(
                src[finite], dst[finite], weights[finite])
        return scale, rotation, translation
    src_mean = np.einsum("bm,bmk->bk", weights, src)
    dst_mean = np.einsum("bm,bmk->bk", weights, dst)
    src_c = src - src_mean[:, None, :]
    dst_c = dst - dst_mean[:, None, :]
    cov = np.einsum("bm,bmi,bmj->bij", weights, dst_c, src_c)  # sum_i w_i dst_i src_i^T
    u, sing, vt = np.linalg.svd(cov)
    sign = np.where(np.linalg.det(u) * np.linalg.det(vt) < 0, -1.0, 1.0)
    u[:, :, 2] *= sign[:, None]  # U diag(1, 1, sign) V^T: the nearest proper rotation
    sing[:, 2] *= sign
    rotation = u @ vt
    src_var = np.einsum("bm,bm->b", weights, np.sum(src_c * src_c, axis=-1))
    # coincident points leave rounding residue in src_c: a spread below 1e-6 of the points' RMS distance
    # from the origin counts as none
    src_power = np.einsum("bm,bm->b", weights, np.sum(src * src, axis=-1))
    spread = src_var > DEGENERATE_SPREAD ** 2 * src_power
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(spread, sing.sum(axis=1) / src_var, np.nan)
    rotation[~np.isfinite(scale)] = np.nan
    translation = dst_mean - scale[:, None] * np.einsum("bij,bj->bi", rotation, src_mean)
    return scale, rotation, translation
