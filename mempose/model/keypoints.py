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
import torch.nn.functional as F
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
    # (|q| |f| + eps) * temperature as one K = 2 product, [t |q|, t eps] . [|f|, 1]: the eps Add and
    # the temperature Div on the (B, M, N) logits become part of the MatMul.
    query_side = torch.cat([query_norm, torch.full_like(query_norm, eps)], dim=-1) * temperature  # (B, M, 2)
    point_side = torch.cat([point_norm, torch.ones_like(point_norm)], dim=-1)  # (B, N, 2)
    return torch.softmax(dots / torch.matmul(query_side, point_side.transpose(1, 2)), dim=-1)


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

    def forward(self, queries: Tensor, point_feats: Tensor, point_feats_t: Tensor | None = None) -> Tensor:
        """
        Args:
            queries: (B, M, C) keypoint queries.
            point_feats: (B, N, C) fused point features (keys and values).
            point_feats_t: optional ``point_feats.transpose(1, 2)`` (B, C, N), shared by the blocks.

        Returns:
            (B, M, C) refined queries.
        """
        if point_feats_t is None:
            point_feats_t = point_feats.transpose(1, 2)
        normed = self.norm1(queries)
        queries = queries + self.dropout1(self._cross_attend(normed, point_feats_t))

        normed = self.norm2(queries)
        attended, _ = self.self_attn(normed, normed, normed, need_weights=False)
        queries = queries + self.dropout2(attended)

        queries = queries + self.dropout3(self.ffn(self.norm3(queries)))
        return queries

    def _cross_attend(self, normed: Tensor, point_feats_t: Tensor) -> Tensor:
        """``self.cross_attn(normed, F, F)`` computed from the transposed point features.

        With keys and values projected as ``W (B, C, N)``, the head split is a free reshape of the
        channel axis: no per-block transposes of the (B, N, C) keys and values, which is what
        ``nn.MultiheadAttention`` exports (seq-first layout, in-projection and head split). Keys and
        values are two products (no Split copy of a (B, 2C, N) one), and no (B, h, M, N) or (B, C, N)
        tensor gets an elementwise pass: the ``1 / sqrt(d)`` score scale is folded into the query
        projection; the key bias adds ``q . b_k`` to a whole row of scores, which the softmax cancels,
        so it is left out; the value bias is added to the (B, h, M, d) output, since the attention
        rows sum to 1 (times their sums when dropout rescales them). Same parameters
        (``in_proj_weight``, ``in_proj_bias``, ``out_proj``) and same function.

        normed (B, M, C), point_feats_t (B, C, N) -> (B, M, C).
        """
        mha = self.cross_attn
        batch, num_queries, width = normed.shape
        heads = mha.num_heads
        head_dim = width // heads
        weight, bias = mha.in_proj_weight, mha.in_proj_bias
        scale = head_dim**-0.5
        query = F.linear(normed, weight[:width] * scale, bias[:width] * scale)
        query = query.reshape(batch, num_queries, heads, head_dim).transpose(1, 2)  # (B, h, M, d)
        key_t = torch.matmul(weight[width:2 * width], point_feats_t).reshape(batch, heads, head_dim, -1)  # (B, h, d, N)
        value_t = torch.matmul(weight[2 * width:], point_feats_t).reshape(batch, heads, head_dim, -1)
        attn = F.dropout(torch.softmax(torch.matmul(query, key_t), dim=-1), p=mha.dropout, training=self.training)
        value_bias = bias[2 * width:].reshape(heads, 1, head_dim)
        if self.training and mha.dropout > 0:
            value_bias = value_bias * attn.sum(dim=-1, keepdim=True)
        mixed = torch.matmul(attn, value_t.transpose(-1, -2)) + value_bias  # (B, h, M, d)
        return mha.out_proj(mixed.transpose(1, 2).reshape(batch, num_queries, width))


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
        point_feats_t = point_feats.transpose(1, 2)  # (B, C, N): one transpose for every block's keys
        for block in self.blocks:
            queries = block(queries, point_feats, point_feats_t)
        heatmap = cosine_heatmap(queries, point_feats, self.temperature)
        keypoints = torch.matmul(heatmap, points)
        kpt_feats = torch.matmul(heatmap, point_feats)
        return keypoints, kpt_feats, heatmap
