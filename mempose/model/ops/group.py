"""Gather and group channels-last features by index (pure torch, exportable to ONNX).

These replace the ``gather_operation`` / ``grouping_operation`` CUDA ops of the pointnet2 extension.
Both are differentiable with respect to ``feats`` (the gradient scatters back to the indexed rows)
and never with respect to the integer indices.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["gather_points", "gather_points_naive", "group_points", "group_points_naive"]


def gather_points(feats: Tensor, idx: Tensor) -> Tensor:
    """Pick rows of a per-point tensor.

    Args:
        feats: (B, N, C) per-point values (coordinates or features), channels last.
        idx: (B, S) int64 indices into N, each in [0, N).

    Returns:
        (B, S, C) with ``out[b, s] = feats[b, idx[b, s]]``.
    """
    batch, num_points, channels = feats.shape
    # Row picks on the flattened (B*N, C) tensor: an ONNX Gather on axis 0. torch.gather would need
    # the index expanded to (B, S, C) first, which materialises an int64 tensor as large as the
    # output; this form is about 2x faster in onnxruntime and 7x in torch eager.
    offsets = torch.arange(batch, device=idx.device).unsqueeze(1) * num_points  # (B, 1)
    flat_idx = (idx + offsets).reshape(-1)
    picked = feats.reshape(batch * num_points, channels).index_select(0, flat_idx)
    return picked.reshape(batch, idx.shape[1], channels)


def group_points(feats: Tensor, idx: Tensor) -> Tensor:
    """Pick K rows per query, e.g. the ball-query neighbourhood of every centre.

    Args:
        feats: (B, N, C) per-point values, channels last.
        idx: (B, S, K) int64 indices into N.

    Returns:
        (B, S, K, C) with ``out[b, s, k] = feats[b, idx[b, s, k]]``.
    """
    batch, num_queries, k = idx.shape
    flat = gather_points(feats, idx.reshape(batch, num_queries * k))
    return flat.reshape(batch, num_queries, k, feats.shape[-1])


def gather_points_naive(feats: Tensor, idx: Tensor) -> Tensor:
    """Plain-loop reference twin of :func:`gather_points` (same shapes)."""
    batch, num_queries = idx.shape
    out = feats.new_zeros(batch, num_queries, feats.shape[-1])
    for b in range(batch):
        for s in range(num_queries):
            out[b, s] = feats[b, int(idx[b, s])]
    return out


def group_points_naive(feats: Tensor, idx: Tensor) -> Tensor:
    """Plain-loop reference twin of :func:`group_points` (same shapes)."""
    batch, num_queries, k = idx.shape
    out = feats.new_zeros(batch, num_queries, k, feats.shape[-1])
    for b in range(batch):
        for s in range(num_queries):
            for j in range(k):
                out[b, s, j] = feats[b, int(idx[b, s, j])]
    return out
