"""Ball query: the first ``nsample`` points within a radius of every query, in point order.

Semantics of the pointnet2 CUDA ``ball_query`` (the op AG-Pose uses), rewritten in tensor ops:

* a point is a hit when its squared distance is **strictly** below ``radius**2``;
* hits are taken in ascending point index, the first ``nsample`` of them;
* unused slots repeat the first hit, so max-pooling over the slots is unaffected;
* a query that is itself one of the points is always a hit (its distance is exactly 0);
* a query with no hit at all gets index 0 in every slot (the CUDA op's zero-initialised output).

Vectorised form: rank every point by the key ``index + N * (not hit)`` and keep the ``nsample``
smallest keys with ``topk``; hits come first in index order, and no loop runs over the points.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from mempose.model.ops.knn import pairwise_sq_dists

__all__ = ["ball_query", "ball_query_naive"]


def ball_query(
    query_xyz: Tensor,
    points_xyz: Tensor,
    radius: float,
    nsample: int,
    sq_dists: Tensor | None = None,
) -> Tensor:
    """Indices of the first ``nsample`` points inside the ball around each query.

    Args:
        query_xyz: (B, S, 3) ball centres.
        points_xyz: (B, N, 3) points to search, N >= nsample.
        radius: ball radius, same unit as the coordinates (metres in MemPose).
        nsample: slots per ball.
        sq_dists: optional (B, S, N) squared distances from
            :func:`mempose.model.ops.knn.pairwise_sq_dists`; pass it to share one distance matrix
            between the radii of one multi-scale layer. When given, the coordinates are not read.

    Returns:
        (B, S, nsample) int64 indices into N (no gradient).
    """
    num_points = points_xyz.shape[1]
    # Shapes are static in the exported graph; checking them while tracing only adds warnings.
    if not torch.jit.is_tracing() and nsample > num_points:
        raise ValueError(f"nsample={nsample} exceeds the number of points N={num_points}")
    if sq_dists is None:
        sq_dists = pairwise_sq_dists(query_xyz.detach(), points_xyz.detach())
    # Keys in float32 (exact for N < 2**23): the mask-multiply and float TopK run about 1.8x faster
    # in onnxruntime than an int64 Where + TopK on this (B, S, N) tensor, the layer's largest.
    point_ids = torch.arange(num_points, device=sq_dists.device, dtype=torch.float32)
    is_miss = (sq_dists.detach() >= radius * radius).to(torch.float32)
    # Misses are pushed behind every hit while keeping their own index order.
    keys = point_ids + is_miss * num_points
    first_keys = keys.topk(nsample, dim=-1, largest=False, sorted=True).values.to(torch.int64)  # (B, S, nsample)
    first_hit = first_keys[..., :1]
    first_hit = torch.where(first_hit < num_points, first_hit, torch.zeros_like(first_hit))
    return torch.where(first_keys < num_points, first_keys, first_hit)


def ball_query_naive(
    query_xyz: Tensor, points_xyz: Tensor, radius: float, nsample: int
) -> Tensor:
    """Plain-loop reference twin of :func:`ball_query` (float32 NumPy scalars, same rounding)."""
    q = query_xyz.detach().cpu().numpy()
    p = points_xyz.detach().cpu().numpy()
    radius_sq = np.asarray(radius * radius, dtype=q.dtype)
    batch, num_queries, _ = q.shape
    out = np.zeros((batch, num_queries, nsample), dtype=np.int64)
    for b in range(batch):
        for s in range(num_queries):
            hits = []
            for j in range(p.shape[1]):
                dx, dy, dz = q[b, s] - p[b, j]
                if dx * dx + dy * dy + dz * dz < radius_sq:
                    hits.append(j)
                    if len(hits) == nsample:
                        break
            if hits:
                out[b, s] = hits + [hits[0]] * (nsample - len(hits))
    return torch.from_numpy(out).to(query_xyz.device)
