"""Geometric-aware feature aggregation (GAFA), AG-Pose spec section 5.

Each :class:`GAFABlock` refines the keypoint features in three residual steps:

1. local: every keypoint pools its k nearest input points (features + relative
   position encoding), weighted by a softmax over k of cosine similarity / tau;
2. global: an absolute keypoint position encoding plus the mean relative
   encoding over all keypoint pairs, and the mean keypoint feature, are fused
   with the local feature by ``fuse_mlp``;
3. output: a two-layer ReLU MLP with a residual.

Shape conventions (channels-last at every module boundary):

* ``B`` batch, ``N`` points (1024), ``M`` keypoints (96), ``C`` width (256), ``k`` neighbours.
* Keypoint features ``(B, M, C)``, keypoints ``(B, M, 3)``, point features
  ``(B, N, C)``, points ``(B, N, 3)``; points are rows, all xyz in the same
  centred frame and units (metres).

AG-Pose writes the BN-carrying MLPs as ``Conv1d(kernel_size=1)`` on ``(B, C, M)``.
Here they are ``nn.Linear`` on ``(B, M, C)`` followed by
:class:`ChannelsLastBatchNorm1d`, which runs ``BatchNorm1d`` on a (B*L, C) view:
a 1x1 Conv1d is the same affine map, and the BN statistics are taken over the
same (B, M) positions per channel, so the two are numerically identical (only
the weight tensor shape differs: (C_out, C_in) instead of (C_out, C_in, 1)).

Name map to AG-Pose's ``GAFA_block``: ``query_mlp`` = fc_in, ``nbr_pos_mlp`` =
fc_delta, ``nbr_feat_mlp`` = fc_delta_1, ``kpt_rel_pos_mlp`` = fc_delta_l,
``kpt_abs_pos_mlp`` = fc_delta_abs, ``fuse_mlp`` = fuse_mlp, ``out_mlp`` = out_mlp.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from mempose.model.ops.group import group_points
from mempose.model.ops.knn import knn

__all__ = ["ChannelsLastBatchNorm1d", "GAFABlock", "GeometricAwareFeatureAggregation"]

# Per-vector norm clamp used by torch.nn.functional.cosine_similarity.
COSINE_EPS = 1e-8


class ChannelsLastBatchNorm1d(nn.BatchNorm1d):
    """``BatchNorm1d`` over the last axis of a channels-last ``(B, L, C)`` tensor.

    Statistics are per channel over all B*L positions, exactly as ``BatchNorm1d``
    on the ``(B, C, L)`` layout. The state dict is that of ``nn.BatchNorm1d``.
    """

    def forward(self, x: Tensor) -> Tensor:  # (B, L, C) -> (B, L, C)
        # BatchNorm1d on (B*L, C) takes the same per-channel statistics as on (B, C, L), without
        # the two transposes (copies in an exported graph).
        return super().forward(x.reshape(-1, x.shape[-1])).reshape(x.shape)


def _knn_indices(query_xyz: Tensor, points: Tensor, k: int) -> Tensor:
    """Indices of the k nearest points (Euclidean) to each query, nearest first.

    Args:
        query_xyz: (B, M, 3).
        points: (B, N, 3).
        k: neighbours per query (static, k <= N).

    Returns:
        (B, M, k) int64 indices into the N axis.
    """
    return knn(query_xyz, points, k)[1]


def _gather_rows(values: Tensor, idx: Tensor) -> Tensor:
    """Pick rows of ``values`` per batch element.

    Args:
        values: (B, N, D).
        idx: (B, M, k) int64 indices into N.

    Returns:
        (B, M, k, D) with ``out[b, m, j] = values[b, idx[b, m, j]]``.
    """
    return group_points(values, idx)


def _with_unit_channel(pre_act: Tensor, unit: float) -> Tensor:
    """Append one channel of constant ``unit`` to a (..., h) tensor of pre-activations (first-layer
    outputs) -> (..., h + 1)."""
    return torch.cat([pre_act, pre_act.new_full((*pre_act.shape[:-1], 1), unit)], dim=-1)


def _bias_as_column(layer: nn.Linear) -> Tensor:
    """``[W | b]`` (C_out, C_in + 1): the layer applied to inputs with a trailing constant-1 channel.

    Used after a ReLU whose input got a constant 1 channel (ReLU(1) = 1): the Linear then needs no
    separate bias Add, which on GAFA's (B, M, M, C) and (B, M, k, C) tensors is a full pass over
    memory (onnxruntime fuses a bias into MatMul only for 2-D inputs).
    """
    return torch.cat([layer.weight, layer.bias.unsqueeze(1)], dim=1)


def _rows_linear(x: Tensor, weight: Tensor, bias: Tensor | None = None, addend: Tensor | None = None) -> Tensor:
    """``x @ weight.T`` plus ``bias`` or plus ``addend`` (any tensor with as many elements as the
    output) on the 2-D (rows, C_in) view of ``x`` -> (rows, C_out).

    On 2-D rows the export is one ``Gemm`` with the bias or the addend as its C input, and
    onnxruntime fuses a ReLU that follows it (``FusedGemm``; not across a reshape, so callers apply
    it to the rows); on GAFA's 4-D (B, M, k, C) tensors a Linear exports as MatMul and Add(s), and
    its ReLU as a node of its own.
    """
    rows = x.reshape(-1, x.shape[-1])
    if addend is not None:
        return torch.addmm(addend.reshape(rows.shape[0], -1), rows, weight.t())
    return F.linear(rows, weight, bias)


def _cosine_to_neighbours(query: Tensor, nbr_feats: Tensor) -> Tensor:
    """Cosine similarity of every keypoint's query with each of its k neighbours' features.

    ``F.normalize(q) . F.normalize(n)`` (norms clamped at ``COSINE_EPS``, as ``F.normalize`` does)
    computed as ``(q . n) / (max(|q|, eps) max(|n|, eps))``: the dot products are one batched MatMul
    and the norms one reduction over the (B, M, k, C) neighbour features, instead of a normalised copy
    of them, a broadcast product and a sum (three more passes over the block's largest tensor).
    Same function up to float rounding.

    Shapes: query (B, M, C), nbr_feats (B, M, k, C) -> (B, M, k).
    """
    dots = torch.matmul(nbr_feats, query.unsqueeze(-1)).squeeze(-1)  # (B, M, k)
    query_norm = torch.linalg.vector_norm(query, dim=-1, keepdim=True).clamp_min(COSINE_EPS)  # (B, M, 1)
    nbr_norm = torch.linalg.vector_norm(nbr_feats, dim=-1).clamp_min(COSINE_EPS)  # (B, M, k)
    return dots / (query_norm * nbr_norm)


def _pos_mlp(d_model: int, hidden: int) -> nn.Sequential:
    """xyz encoder 3 -> hidden -> C -> C with ReLU between layers (none at the end)."""
    return nn.Sequential(
        nn.Linear(3, hidden),
        nn.ReLU(),
        nn.Linear(hidden, d_model),
        nn.ReLU(),
        nn.Linear(d_model, d_model),
    )


class GAFABlock(nn.Module):
    """One local + global aggregation block.

    Args:
        d_model: keypoint / point feature width C.
        k: nearest neighbours pooled by every keypoint.
        tau: softmax temperature of the local cosine weights. AG-Pose uses 5.0;
            since cosine lies in [-1, 1] the weights are close to uniform.
        pos_hidden: first hidden width of the three xyz encoders (AG-Pose: 64).
    """

    def __init__(self, d_model: int = 256, k: int = 16, tau: float = 5.0, pos_hidden: int = 64) -> None:
        super().__init__()
        self.k = k
        self.tau = tau
        self.query_mlp = nn.Sequential(
            nn.Linear(d_model, d_model),
            ChannelsLastBatchNorm1d(d_model),
            nn.ReLU(),
            nn.Linear(d_model, d_model),
        )
        self.nbr_pos_mlp = _pos_mlp(d_model, pos_hidden)
        self.nbr_feat_mlp = nn.Sequential(
            nn.Linear(2 * d_model, d_model),
            nn.ReLU(),
            nn.Linear(d_model, d_model),
        )
        self.kpt_rel_pos_mlp = _pos_mlp(d_model, pos_hidden)
        self.kpt_abs_pos_mlp = _pos_mlp(d_model, pos_hidden)
        self.fuse_mlp = nn.Sequential(
            nn.Linear(3 * d_model, d_model),
            ChannelsLastBatchNorm1d(d_model),
            nn.ReLU(),
            nn.Linear(d_model, d_model),
            ChannelsLastBatchNorm1d(d_model),
            nn.ReLU(),
        )
        self.out_mlp = nn.Sequential(
            nn.Linear(d_model, d_model),
            nn.ReLU(),
            nn.Linear(d_model, d_model),
        )

    def forward(self, kpt_feats: Tensor, keypoints: Tensor, point_feats: Tensor, points: Tensor,
                nearest: Tensor | None = None) -> Tensor:
        """
        Args:
            kpt_feats: (B, M, C) keypoint features.
            keypoints: (B, M, 3) keypoint positions. AG-Pose feeds them
                *detached*; detaching is the caller's job, not done here.
            point_feats: (B, N, C) fused point features (not updated by GAFA).
            points: (B, N, 3) points, same frame as ``keypoints``.
            nearest: optional (B, M, k') indices of each keypoint's k' >= k nearest points, nearest
                first, shared by the blocks; the block uses the first k (searched when None).

        Returns:
            (B, M, C) refined keypoint features.
        """
        # 1. local kNN aggregation
        knn_idx = _knn_indices(keypoints, points, self.k) if nearest is None else nearest[..., :self.k]  # (B, M, k)
        nbr_xyz = _gather_rows(points, knn_idx)  # (B, M, k, 3)

        query = self.query_mlp(kpt_feats)  # (B, M, C)
        nbr_feats = self._neighbour_feats(point_feats, knn_idx, keypoints.unsqueeze(2) - nbr_xyz)  # (B, M, k, C)

        cosine = _cosine_to_neighbours(query, nbr_feats)  # (B, M, k)
        weights = torch.softmax(cosine / self.tau, dim=-1)
        local_feats = torch.matmul(weights.unsqueeze(2), nbr_feats).squeeze(2)  # (B, M, C)
        feats = F.relu(local_feats + kpt_feats)

        # 2. global aggregation over keypoints
        abs_pos = self.kpt_abs_pos_mlp(keypoints)  # (B, M, C)
        rel_pos = self._mean_pair_encoding(keypoints)  # (B, M, C)
        global_feat = feats.mean(dim=1, keepdim=True).expand_as(feats)  # (B, M, C)
        fused = self.fuse_mlp(torch.cat([feats, global_feat, abs_pos + rel_pos], dim=-1))
        feats = F.relu(fused + feats)

        # 3. output MLP
        return F.relu(feats + self.out_mlp(feats))

    def _neighbour_feats(self, point_feats: Tensor, knn_idx: Tensor, nbr_offsets: Tensor) -> Tensor:
        """``nbr_feat_mlp(cat([gathered point feats, nbr_pos_mlp(offsets)]))``, reassociated.

        The first Linear of ``nbr_feat_mlp`` splits as ``W_f f + W_p p + b``. A row-wise linear map
        commutes with picking rows, so ``W_f`` and the bias run on the N points once instead of on the
        M*k gathered copies (1.5-3x more rows at k = 16-32). ``p`` is the output of ``nbr_pos_mlp``,
        which ends in a Linear ``W_3 h + b_3``, so ``W_p p = (W_p W_3) h + W_p b_3``: one (C x C)
        product of weights instead of a matmul over M*k rows. Same function, same parameters.

        The layers over the M*k rows run on their (B*M*k, C) view (:func:`_rows_linear`): each exports
        as one ``Gemm`` that carries its bias, or the gathered per-point part as its C input, with the
        ReLU after it fused in, instead of MatMul, Add and Relu nodes over (B, M, k, C) tensors: fewer
        passes over the block's largest tensors (docs/performance.md, GAFA and keypoint detector
        pairwise tensors).

        Shapes: point_feats (B, N, C), knn_idx (B, M, k), nbr_offsets (B, M, k, 3) keypoint - neighbour.
        """
        first, relu, last = self.nbr_feat_mlp
        width = point_feats.shape[-1]
        feat_weight, pos_weight = first.weight[:, :width], first.weight[:, width:]
        pos_first, pos_relu1, pos_second, pos_relu2, pos_last = self.nbr_pos_mlp
        point_part = F.linear(point_feats, feat_weight, pos_weight @ pos_last.bias + first.bias)  # (B, N, C)
        gathered = _gather_rows(point_part, knn_idx)  # (B, M, k, C)
        hidden = pos_relu1(_rows_linear(nbr_offsets, pos_first.weight, pos_first.bias))  # (B*M*k, hidden)
        hidden = pos_relu2(_rows_linear(hidden, pos_second.weight, pos_second.bias))  # (B*M*k, C)
        hidden = relu(_rows_linear(hidden, pos_weight @ pos_last.weight, addend=gathered))  # (B*M*k, C)
        return _rows_linear(hidden, last.weight, last.bias).reshape(gathered.shape)

    def _mean_pair_encoding(self, keypoints: Tensor) -> Tensor:
        """``kpt_rel_pos_mlp(K_i - K_j)`` averaged over j, computed without the (M*M, C) last layer.

        The MLP ends in a Linear, and the mean over j commutes with it, so it runs on M rows instead
        of M*M (the largest matmul of the block otherwise). The first Linear on ``K_i - K_j`` is
        ``(W K_i + b) - W K_j``: a broadcast difference of per-keypoint projections; the second
        Linear's bias rides on a constant channel (:func:`_bias_as_column`). keypoints (B, M, 3) ->
        (B, M, C).
        """
        first, relu1, second, relu2, last = self.kpt_rel_pos_mlp
        proj = F.linear(keypoints, first.weight)  # (B, M, hidden)
        # A constant channel (1 for i, 0 for j: difference 1, ReLU 1) carries second's bias.
        query_side = _with_unit_channel(proj + first.bias, 1.0).unsqueeze(2)  # (B, M, 1, hidden + 1)
        key_side = _with_unit_channel(proj, 0.0).unsqueeze(1)  # (B, 1, M, hidden + 1)
        hidden = relu1(query_side - key_side)  # (B, M, M, hidden + 1): pair (i, j)
        return last(relu2(torch.matmul(hidden, _bias_as_column(second).t())).mean(dim=2))


class GeometricAwareFeatureAggregation(nn.Module):
    """A chain of :class:`GAFABlock`, one per entry of ``ks``.

    Only the keypoint features are carried from block to block; every block sees
    the same keypoints, the same raw point features and the same points.

    Args:
        d_model: feature width C.
        ks: neighbours per block (AG-Pose: (16, 32)).
        tau: local softmax temperature of every block.
        pos_hidden: first hidden width of the xyz encoders.
    """

    def __init__(
        self,
        d_model: int = 256,
        ks: Sequence[int] = (16, 32),
        tau: float = 5.0,
        pos_hidden: int = 64,
    ) -> None:
        super().__init__()
        self.blocks = nn.ModuleList([GAFABlock(d_model, int(k), tau, pos_hidden) for k in ks])

    def forward(self, kpt_feats: Tensor, keypoints: Tensor, point_feats: Tensor, points: Tensor) -> Tensor:
        """
        Args:
            kpt_feats: (B, M, C) keypoint features from the detector.
            keypoints: (B, M, 3) keypoints; the caller passes them detached
                (AG-Pose stops the GAFA gradient into keypoint positions).
            point_feats: (B, N, C) fused point features.
            points: (B, N, 3) points in the keypoints' frame.

        Returns:
            (B, M, C) aggregated keypoint features.
        """
        # Every block searches the same keypoints among the same points: one search for the largest
        # k; the k nearest of a smaller block are the first k of those (nearest first; among exactly
        # equal distances ONNX TopK keeps the lower index first either way).
        nearest = _knn_indices(keypoints, points, max(block.k for block in self.blocks))  # (B, M, max k)
        for block in self.blocks:
            kpt_feats = block(kpt_feats, keypoints, point_feats, points, nearest)
        return kpt_feats
