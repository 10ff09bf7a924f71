"""Nearest-neighbour ops: pairwise squared distances, k-nearest search, three-NN interpolation.

``three_nn`` + ``three_interpolate`` replace the pointnet2 CUDA ops used by the feature-propagation
layers; ``knn`` serves any k (GAFA's local aggregation uses k = 16 / 32).

Conventions:
* coordinates are (B, *, 3) rows (points are rows), features are channels last (B, R, C);
* squared distances are evaluated element-wise as ``dx*dx + dy*dy + dz*dz`` (left to right), not
  through ``|q|^2 + |r|^2 - 2 q.r``: a point is at distance exactly 0 from itself, and torch and
  onnxruntime produce the same bits, so radius tests and neighbour ranks agree across backends;
* neighbours come nearest first (``topk(largest=False)``). Among exactly equal distances the order
  is left to the backend (ONNX TopK puts the lower index first; torch does not promise one);
* distances and indices carry no gradient (like the CUDA ops); interpolation is differentiable
  with respect to the features.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from mempose.model.ops.group import group_points

__all__ = [
    "INTERP_EPS",
    "interpolate_features",
    "interpolate_features_naive",
    "knn",
    "knn_naive",
    "pairwise_sq_dists",
    "pairwise_sq_dists_naive",
    "three_interpolate",
    "three_interpolate_weights",
    "three_nn",
    "three_nn_naive",
]

#: Added to the distance before inversion (pointnet2 ``three_interpolate`` convention).
INTERP_EPS = 1e-8


def pairwise_sq_dists(query: Tensor, ref: Tensor) -> Tensor:
    """Squared Euclidean distance between every query and every reference point.

    Args:
        query: (B, S, 3) query coordinates.
        ref: (B, R, 3) reference coordinates.

    Returns:
        (B, S, R) squared distances, same dtype as the inputs.
    """
    diff_x = query[..., 0:1] - ref[..., 0].unsqueeze(1)
    diff_y = query[..., 1:2] - ref[..., 1].unsqueeze(1)
    diff_z = query[..., 2:3] - ref[..., 2].unsqueeze(1)
    return diff_x * diff_x + diff_y * diff_y + diff_z * diff_z


def knn(
    query: Tensor, ref: Tensor, k: int, sq_dists: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """The k nearest reference points of every query point.

    Args:
        query: (B, S, 3) query coordinates.
        ref: (B, R, 3) reference coordinates, R >= k.
        k: number of neighbours.
        sq_dists: optional precomputed (B, S, R) output of :func:`pairwise_sq_dists`.

    Returns:
        sq_dists: (B, S, k) squared distances, ascending (no gradient).
        idx: (B, S, k) int64 indices into R, nearest first.
    """
    # Shapes are static in the exported graph; checking them while tracing only adds warnings.
    if not torch.jit.is_tracing() and ref.shape[1] < k:
        raise ValueError(f"knn needs at least k={k} reference points, got {ref.shape[1]}")
    if sq_dists is None:
        sq_dists = pairwise_sq_dists(query.detach(), ref.detach())
    near_sq, idx = sq_dists.detach().topk(k, dim=-1, largest=False, sorted=True)
    return near_sq, idx


def three_nn(query: Tensor, ref: Tensor) -> tuple[Tensor, Tensor]:
    """The three nearest reference points of every query point.

    Args:
        query: (B, S, 3) query coordinates (the fine level).
        ref: (B, R, 3) reference coordinates (the coarse level), R >= 3.

    Returns:
        dist: (B, S, 3) Euclidean distances (square root of the squared distance), ascending.
        idx: (B, S, 3) int64 indices into R.
    """
    near_sq, idx = knn(query, ref, 3)
    return near_sq.sqrt(), idx


def three_interpolate_weights(dist: Tensor) -> Tensor:
    """Inverse-distance weights ``1 / (d + 1e-8)``, normalised to sum to 1 over the last axis.

    Args:
        dist: (B, S, 3) Euclidean distances from :func:`three_nn`.

    Returns:
        (B, S, 3) weights. A reference point at distance 0 gets (almost exactly) weight 1.
    """
    recip = 1.0 / (dist + INTERP_EPS)
    return recip / recip.sum(dim=-1, keepdim=True)


def three_interpolate(ref_feats: Tensor, idx: Tensor, weight: Tensor) -> Tensor:
    """Blend reference features with per-neighbour weights.

    Args:
        ref_feats: (B, R, C) features of the reference points, channels last.
        idx: (B, S, 3) int64 indices into R.
        weight: (B, S, 3) blend weights.

    Returns:
        (B, S, C) with ``out[b, s] = sum_j weight[b, s, j] * ref_feats[b, idx[b, s, j]]``.
    """
    grouped = group_points(ref_feats, idx)  # (B, S, 3, C)
    return (grouped * weight.unsqueeze(-1)).sum(dim=2)


def interpolate_features(query: Tensor, ref: Tensor, ref_feats: Tensor) -> Tensor:
    """Three-NN inverse-distance interpolation of reference features onto query points.

    Args:
        query: (B, S, 3) points that receive features.
        ref: (B, R, 3) points that carry features, R >= 3.
        ref_feats: (B, R, C) their features, channels last.

    Returns:
        (B, S, C) interpolated features.
    """
    dist, idx = three_nn(query, ref)
    return three_interpolate(ref_feats, idx, three_interpolate_weights(dist))


# ----------------------------------------------------------------------------------------------
# Naive reference twins (plain loops in float32 NumPy scalars: the same rounding as the ops).
# ----------------------------------------------------------------------------------------------


def pairwise_sq_dists_naive(query: Tensor, ref: Tensor) -> Tensor:
    """Plain-loop twin of :func:`pairwise_sq_dists` (same shapes and dtype)."""
    q = query.detach().cpu().numpy()
    r = ref.detach().cpu().numpy()
    batch, num_queries, _ = q.shape
    out = np.zeros((batch, num_queries, r.shape[1]), dtype=q.dtype)
    for b in range(batch):
        for s in range(num_queries):
            for j in range(r.shape[1]):
                dx, dy, dz = q[b, s] - r[b, j]
                out[b, s, j] = dx * dx + dy * dy + dz * dz
    return torch.from_numpy(out).to(query.device)


def knn_naive(query: Tensor, ref: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """Plain-loop twin of :func:`knn`: ranks by (distance, index), so ties go to the lower index."""
    sq = pairwise_sq_dists_naive(query, ref).cpu().numpy()
    batch, num_queries, num_ref = sq.shape
    near_sq = np.zeros((batch, num_queries, k), dtype=sq.dtype)
    idx = np.zeros((batch, num_queries, k), dtype=np.int64)
    for b in range(batch):
        for s in range(num_queries):
            ranked = sorted(range(num_ref), key=lambda j: (sq[b, s, j], j))[:k]
            for slot, j in enumerate(ranked):
                near_sq[b, s, slot] = sq[b, s, j]
                idx[b, s, slot] = j
    return torch.from_numpy(near_sq).to(query.device), torch.from_numpy(idx).to(query.device)


def three_nn_naive(query: Tensor, ref: Tensor) -> tuple[Tensor, Tensor]:
    """Plain-loop twin of :func:`three_nn`."""
    near_sq, idx = knn_naive(query, ref, 3)
    return near_sq.sqrt(), idx


def interpolate_features_naive(query: Tensor, ref: Tensor, ref_feats: Tensor) -> Tensor:
    """Plain-loop twin of :func:`interpolate_features`."""
    dist, idx = three_nn_naive(query, ref)
    batch, num_queries, _ = idx.shape
    out = ref_feats.new_zeros(batch, num_queries, ref_feats.shape[-1])
    for b in range(batch):
        for s in range(num_queries):
            recips = [1.0 / (float(dist[b, s, j]) + INTERP_EPS) for j in range(3)]
            total = sum(recips)
            for j in range(3):
                out[b, s] += (recips[j] / total) * ref_feats[b, int(idx[b, s, j])]
    return out
