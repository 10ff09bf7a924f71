"""Instance-adaptive keypoint detector (IAKD), AG-Pose spec section 4.

A fixed set of ``M`` learnable queries, shared by every category, attends to
the fused per-point features of one object instance. The refined queries are
compared with every point feature by cosine similarity; a temperature softmax
over the ``N`` points turns each query into a soft point selection (a heatmap
row). Keypoint positions and features are the heatmap-weighted means of the
points and their features.

Shape conventions (channels-last at every module boundary):

* ``B`` batch, ``N`` points (1024), ``M`` keypoints (96), ``C`` feature width (256).
* Point features ``(B, N, C)``, points ``(B, N, 3)``, keypoint features ``(B, M, C)``.
* Points are rows (row-vector convention). They are expected in the centred
  object frame, metres, as produced by the caller; nothing here depends on the
  frame because keypoints are convex combinations of the input points.
"""

from __future__ import annotations

import torch
import torch.nn as nn
from torch import Tensor

__all__ = ["AttnBlock", "InstanceAdaptiveKeypointDetector", "cosine_heatmap"]

# AG-Pose adds this to the product of the norms (not a clamp) in the heatmap.
HEATMAP_EPS = 1e-7


def cosine_heatmap(
    queries: Tensor,
    point_feats: Tensor,
    temperature: float = 0.1,
    eps: float = HEATMAP_EPS,
) -> Tensor:
    """Soft assignment of every query to the points by cosine similarity.

    ``H[b, m, n] = softmax_n( <q_bm, f_bn> / ((|q_bm| |f_bn| + eps) * temperature) )``

    Args:
        queries: (B, M, C) refined keypoint queries.
        point_feats: (B, N, C) per-point features.
        temperature: softmax temperature; the cosine logits are divided by it.
        eps: added to the product of the two L2 norms (AG-Pose: 1e-7).

    Returns:
        heatmap: (B, M, N); non-negative, every row sums to 1 over the N points.
    """
    query_norm = torch.linalg.vector_norm(queries, dim=-1, keepdim=True)  # (B, M, 1)
    point_norm = torch.linalg.vector_norm(point_feats, dim=-1, keepdim=True)  # (B, N, 1)
    dots = torch.matmul(queries, point_feats.transpose(1, 2))  # (B, M, N)
    cosine = dots / (torch.matmul(query_norm, point_norm.transpose(1, 2)) + eps)
    return torch.softmax(cosine / temperature, dim=-1)


class AttnBlock(nn.Module):
    """Pre-LayerNorm query block: cross-attention, self-attention, FFN.

    Each sub-layer normalises only the queries and adds its output back to the
    un-normalised queries (residual). The keys/values of the cross-attention are
    the raw point features: no LayerNorm and no positional encoding on them, as
    in AG-Pose. There is no final LayerNorm.

    Args:
        d_model: query and point-feature width C.
        num_heads: attention heads (C must be divisible by it).
        ffn_dim: hidden width of the two-layer ReLU feed-forward network.
        dropout: dropout in attention and after each sub-layer (AG-Pose: 0).
    """

    def __init__(
        self,
        d_model: int = 256,
        num_heads: int = 4,
        ffn_dim: int = 256,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        self.cross_attn = nn.MultiheadAttention(d_model, num_heads, dropout=dropout, batch_first=True)
        self.self_attn = nn.MultiheadAttention(d_model, num_heads, dropout=dropout, batch_first=True)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.norm3 = nn.LayerNorm(d_model)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)
        self.dropout3 = nn.Dropout(dropout)
        self.ffn = nn.Sequential(
            nn.Linear(d_model, ffn_dim),
            nn.ReLU(),
            nn.Dropout(dropout),
            nn.Linear(ffn_dim, d_model),
        )

    def forward(self, queries: Tensor, point_feats: Tensor) -> Tensor:
        """
        Args:
            queries: (B, M, C) keypoint queries.
            point_feats: (B, N, C) fused point features (keys and values).

        Returns:
            (B, M, C) refined queries.
        """
        normed = self.norm1(queries)
        attended, _ = self.cross_attn(normed, point_feats, point_feats, need_weights=False)
        queries = queries + self.dropout1(attended)

        normed = self.norm2(queries)
        attended, _ = self.self_attn(normed, normed, normed, need_weights=False)
        queries = queries + self.dropout2(attended)

        queries = queries + self.dropout3(self.ffn(self.norm3(queries)))
        return queries


class InstanceAdaptiveKeypointDetector(nn.Module):
    """Detects M soft keypoints of one object instance from its point cloud.

    The queries are a single (M, C) parameter shared by all categories: the
    category id is deliberately not an input (AG-Pose uses it only in the NOCS
    head). Attention weights of the blocks are not used.

    Args:
        d_model: feature width C of the fused point features and the queries.
        num_keypoints: number of keypoints M.
        num_blocks: number of stacked :class:`AttnBlock`.
        num_heads: attention heads per block.
        ffn_dim: FFN hidden width per block.
        temperature: heatmap softmax temperature (cosine logits are divided by it).
    """

    def __init__(
        self,
        d_model: int = 256,
        num_keypoints: int = 96,
        num_blocks: int = 4,
        num_heads: int = 4,
        ffn_dim: int = 256,
        temperature: float = 0.1,
    ) -> None:
        super().__init__()
        self.temperature = temperature
        self.kpt_queries = nn.Parameter(torch.empty(num_keypoints, d_model))
        nn.init.xavier_normal_(self.kpt_queries)
        self.blocks = nn.ModuleList(
            [AttnBlock(d_model, num_heads, ffn_dim, dropout=0.0) for _ in range(num_blocks)]
        )

    def forward(self, point_feats: Tensor, points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """
        Args:
            point_feats: (B, N, C) fused point features F (point branch first,
                image branch second, as built by the caller).
            points: (B, N, 3) centred (and, in training, augmented) points P.

        Returns:
            keypoints: (B, M, 3) K = H P, in the same frame and units as ``points``.
            kpt_feats: (B, M, C) F_local = H F.
            heatmap: (B, M, N) H, rows sum to 1 over the points.
        """
        queries = self.kpt_queries.unsqueeze(0).expand(point_feats.shape[0], -1, -1)
        for block in self.blocks:
            queries = block(queries, point_feats)
        heatmap = cosine_heatmap(queries, point_feats, self.temperature)
        keypoints = torch.matmul(heatmap, points)
        kpt_feats = torch.matmul(heatmap, point_feats)
        return keypoints, kpt_feats, heatmap
