"""PointNet++ MSG point branch of AG-Pose in pure torch (exportable to ONNX, no CUDA extension).

Four multi-scale set-abstraction (SA) levels shrink the cloud 1024 -> 512 -> 256 -> 128 -> 64
points, and four feature-propagation (FP) levels bring the features back to every input point:

====  =======  ============  ========  ===================  ======
SA    npoint   radii (m)     nsample   MLP per scale        out C
====  =======  ============  ========  ===================  ======
1     512      0.01, 0.02    16, 32    3 -> 16, 16, 32       64
2     256      0.02, 0.04    16, 32    67 -> 32, 32, 64      128
3     128      0.04, 0.08    16, 32    131 -> 64, 64, 128    256
4     64       0.08, 0.16    16, 32    259 -> 128, 128, 256  512
====  =======  ============  ========  ===================  ======

FP (coarse to fine): 64 -> 128 points [768 -> 512, 512], 128 -> 256 [640 -> 256, 256],
256 -> 512 [320 -> 256, 256], 512 -> 1024 [256 -> 128, 128] (the last has no skip features).

Conventions:
* points are (B, N, 3) rows in metres, centred on the object (not scaled); the radii are metres;
* features are channels last, (B, N, C) and (B, S, K, C), end to end: no transposes;
* SharedMLP layer = 1x1 convolution **without bias** + BatchNorm + ReLU, every layer including the
  last (votenet's ``pytorch_utils.SharedMLP`` with ``bn=True``). The parameters are stored as
  ``Conv2d`` / ``Conv1d`` + ``BatchNorm`` modules (AG-Pose's state dict), but a 1x1 convolution is a
  per-point linear map, so the layer runs as ``F.linear`` on the 2-D (rows, C) view of the
  channels-last tensor (in the exported graph a MatMul for an SA level's first layer, a Gemm carrying
  the folded BatchNorm's bias for every other, with the ReLU fused by onnxruntime; int8 / bf16
  kernels handle both, a Conv is not quantized);
* grouping uses ``use_xyz=True``: the neighbour-minus-centre offset (3 channels) comes **before**
  the grouped features of each neighbour;
* the FPS chain is an input: ``fps_idx[l]`` (B, npoints[l]) int64 indexes the level l-1 points
  (the input cloud for l = 0; see :mod:`mempose.geometry.fps`), so the exported graph holds no
  sampling loop.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mempose.conventions import DEFAULT_NUM_POINTS, FPS_NPOINTS
from mempose.model.ops.ball_query import ball_query
from mempose.model.ops.fps import fps_index_chain
from mempose.model.ops.group import gather_points, group_points
from mempose.model.ops.knn import interpolate_features, pairwise_sq_dists

__all__ = [
    "PointNet2MSG",
    "PointNetFeaturePropagation",
    "PointNetSetAbstractionMSG",
    "SharedMLP",
    "batch_norm_channels_last",
    "fold_eval_batch_norm",
]

#: AG-Pose defaults (agpose_spec.md section 3); the points per level are conventions.FPS_NPOINTS.
SA_RADII: tuple[tuple[float, ...], ...] = ((0.01, 0.02), (0.02, 0.04), (0.04, 0.08), (0.08, 0.16))
SA_NSAMPLES: tuple[tuple[int, ...], ...] = ((16, 32), (16, 32), (16, 32), (16, 32))
SA_MLPS: tuple[tuple[tuple[int, ...], ...], ...] = (
    ((16, 16, 32), (16, 16, 32)),
    ((32, 32, 64), (32, 32, 64)),
    ((64, 64, 128), (64, 64, 128)),
    ((128, 128, 256), (128, 128, 256)),
)
FP_MLPS: tuple[tuple[int, ...], ...] = ((512, 512), (256, 256), (256, 256), (128, 128))


class SharedMLP(nn.Module):
    """Per-element MLP: (1x1 conv without bias, BatchNorm, ReLU) for every layer, channels last.

    The bias is dropped because the BatchNorm that follows absorbs it. The modules (and so the state
    dict) are AG-Pose's ``Conv`` + ``BatchNorm``; :meth:`forward` applies each conv as the linear map
    it is, ``W.view(C_out, C_in)``, to the last axis.

    Args:
        in_channels: input width C_in.
        widths: output width of each layer; the last is C_out.
        dims: 2 for grouped (B, S, K, C) input (Conv2d / BatchNorm2d parameters), 1 for (B, N, C)
            input (Conv1d / BatchNorm1d parameters). Only the module types (state dict) depend on it.
    """

    def __init__(self, in_channels: int, widths: Sequence[int], dims: int = 2) -> None:
        super().__init__()
        if dims not in (1, 2):
            raise ValueError(f"dims must be 1 or 2, got {dims}")
        if in_channels < 1 or len(widths) == 0 or min(widths) < 1:
            raise ValueError(f"bad SharedMLP widths: {in_channels} -> {list(widths)}")
        conv = nn.Conv2d if dims == 2 else nn.Conv1d
        norm = nn.BatchNorm2d if dims == 2 else nn.BatchNorm1d
        layers: list[nn.Module] = []
        width_in = in_channels
        for width in widths:
            layers += [conv(width_in, width, kernel_size=1, bias=False), norm(width), nn.ReLU()]
            width_in = width
        self.layers = nn.Sequential(*layers)
        self.in_channels = in_channels
        self.out_channels = int(widths[-1])

    def forward(self, x: Tensor | None, first_pre_norm: Tensor | None = None) -> Tensor:
        """x: (..., C_in) channels last -> (..., C_out).

        In torch each layer is ``F.linear`` then the BatchNorm (bit-identical to the Conv + BatchNorm
        form in eval mode). An ONNX export folds the eval BatchNorm into the weight
        (:func:`fold_eval_batch_norm`), as the exporter did for the Conv form: one MatMul + Add.

        ``first_pre_norm``: the first layer's linear map ``F.linear(x, *self.layer_affine(0))``,
        computed by the caller in another (equal) way; ``x`` is then not read and may be None.
        """
        lead = (first_pre_norm if first_pre_norm is not None else x).shape[:-1]
        # Every layer on the 2-D (rows, C) view: exported, each is one Gemm with its bias, and
        # onnxruntime fuses the ReLU after it (FusedGemm); on (B, S, K, C) it is MatMul, Add, Relu.
        if first_pre_norm is not None:
            first_pre_norm = first_pre_norm.reshape(-1, first_pre_norm.shape[-1])
        else:
            x = x.reshape(-1, x.shape[-1])
        for layer in range(len(self.layers) // 3):
            if layer == 0 and first_pre_norm is not None:
                pre_norm = first_pre_norm
            else:
                pre_norm = F.linear(x, *self.layer_affine(layer))
            x = self.activate(layer, pre_norm)
        return x.reshape(*lead, x.shape[-1])

    def layer_affine(self, layer: int) -> tuple[Tensor, Tensor | None]:
        """``(W, b)`` of layer ``layer``'s linear map, (C_out, C_in) and (C_out,) or None.

        While exporting an eval-mode module the BatchNorm is folded in (:func:`fold_eval_batch_norm`);
        otherwise W is the conv weight as a matrix and there is no bias (the BatchNorm follows).
        """
        conv, norm = self.layers[3 * layer], self.layers[3 * layer + 1]
        weight = conv.weight.reshape(conv.weight.shape[0], -1)  # (C_out, C_in, 1[, 1]) -> (C_out, C_in)
        if self._folds_batch_norm(norm):
            return fold_eval_batch_norm(weight, norm)
        return weight, None

    def activate(self, layer: int, pre_norm: Tensor) -> Tensor:
        """The rest of layer ``layer`` after :meth:`layer_affine`'s map: BatchNorm (unless folded), ReLU."""
        norm, relu = self.layers[3 * layer + 1], self.layers[3 * layer + 2]
        if self._folds_batch_norm(norm):
            return relu(pre_norm)
        return relu(batch_norm_channels_last(norm, pre_norm))

    @staticmethod
    def _folds_batch_norm(norm: nn.Module) -> bool:
        return torch.onnx.is_in_onnx_export() and not norm.training


def fold_eval_batch_norm(weight: Tensor, norm: nn.Module) -> tuple[Tensor, Tensor]:
    """``(W', b')`` with ``W' x + b' = BN_eval(W x)``: the running statistics folded into the weight.

    ``scale = gamma / sqrt(var + eps)``, ``W' = scale * W`` (per output row), ``b' = beta - scale *
    mean``. Same function up to float rounding; in an exported graph W' and b' are constants.
    """
    scale = norm.weight * torch.rsqrt(norm.running_var + norm.eps)
    return weight * scale.unsqueeze(1), norm.bias - norm.running_mean * scale


def project_xyz(xyz: Tensor, weight: Tensor) -> Tensor:
    """``F.linear(xyz, weight)`` for 3-wide coordinates as broadcast products: (..., 3), (H, 3) -> (..., H).

    Not a MatMul on purpose: an int8 export quantizes MatMuls with constant weights (per-tensor uint8
    activations), and coordinates in metres would lose their precision; this stays fp32.
    """
    return (xyz.unsqueeze(-1) * weight.t()).sum(dim=-2)


def batch_norm_channels_last(norm: nn.Module, x: Tensor) -> Tensor:
    """``norm`` (a BatchNorm1d / BatchNorm2d) over the last axis of a channels-last (..., C) tensor.

    The statistics are per channel over every other position, as the module takes them over
    (B, [S, K,] ...) in the channels-first layout; the module's own forward runs (running-stat updates
    and momentum as usual) on a (rows, C[, 1, 1]) view of the same values.
    """
    flat = x.reshape(-1, x.shape[-1])
    if isinstance(norm, nn.BatchNorm2d):
        return norm(flat[:, :, None, None]).reshape(x.shape)
    return norm(flat).reshape(x.shape)


class PointNetSetAbstractionMSG(nn.Module):
    """One multi-scale set-abstraction level: ball query + group + SharedMLP + max-pool per scale.

    The centres are given as indices (a precomputed FPS level). The squared-distance matrix
    between centres and points is computed once and shared by all radii. With incoming features,
    the first layer of every scale runs on the N points before grouping (:meth:`_first_layer_terms`).

    Args:
        in_channels: feature width C of the incoming points (0 for xyz only).
        radii: ball radius per scale (metres), strictly positive.
        nsamples: neighbours per scale.
        mlp_widths: per scale, the SharedMLP widths applied to the (3 + C)-channel groups.
    """

    def __init__(
        self,
        in_channels: int,
        radii: Sequence[float],
        nsamples: Sequence[int],
        mlp_widths: Sequence[Sequence[int]],
    ) -> None:
        super().__init__()
        if not (len(radii) == len(nsamples) == len(mlp_widths)) or len(radii) == 0:
            raise ValueError(
                f"radii, nsamples and mlp_widths need one entry per scale, got "
                f"{len(radii)}, {len(nsamples)}, {len(mlp_widths)}"
            )
        if min(radii) <= 0 or min(nsamples) < 1:
            raise ValueError(f"radii must be > 0 and nsamples >= 1, got {radii}, {nsamples}")
        self.radii = tuple(float(r) for r in radii)
        self.nsamples = tuple(int(k) for k in nsamples)
        self.in_channels = in_channels
        # use_xyz=True: every group carries the 3 relative coordinates in front of the features.
        self.mlps = nn.ModuleList(SharedMLP(3 + in_channels, widths) for widths in mlp_widths)
        self.out_channels = sum(mlp.out_channels for mlp in self.mlps)

    def forward(
        self, xyz: Tensor, feats: Tensor | None, centre_idx: Tensor
    ) -> tuple[Tensor, Tensor]:
        """
        Args:
            xyz: (B, N, 3) incoming points.
            feats: (B, N, C) their features (channels last), or None when C = 0.
            centre_idx: (B, S) int64 indices into N of the centres (FPS level).

        Returns:
            centre_xyz: (B, S, 3) centre coordinates.
            centre_feats: (B, S, sum of the scales' C_out), scales concatenated in order.
        """
        centre_xyz = gather_points(xyz, centre_idx)
        sq_dists = pairwise_sq_dists(centre_xyz.detach(), xyz.detach())  # shared by all radii
        nbr_idx = [
            ball_query(centre_xyz, xyz, radius, nsample, sq_dists=sq_dists)
            for radius, nsample in zip(self.radii, self.nsamples)
        ]  # (B, S, K) per scale
        if feats is None:
            # xyz only: 3-wide groups, so grouping first is the cheaper order (and the offsets are
            # formed before any rounding of a projection)
            first_pre_norms = [
                F.linear(group_points(xyz, idx) - centre_xyz.unsqueeze(2), *mlp.layer_affine(0))
                for idx, mlp in zip(nbr_idx, self.mlps)
            ]
        else:
            point_terms, centre_terms = self._first_layer_terms(xyz, feats, centre_idx)
            first_pre_norms = [
                group_points(point_term, idx) - centre_term.unsqueeze(2)
                for idx, point_term, centre_term in zip(nbr_idx, point_terms, centre_terms)
            ]  # (B, S, K, h) per scale
        scale_feats = [mlp(None, pre).amax(dim=2) for mlp, pre in zip(self.mlps, first_pre_norms)]
        return centre_xyz, torch.cat(scale_feats, dim=-1)  # (B, S, sum of C_out)

    def _first_layer_terms(
        self, xyz: Tensor, feats: Tensor, centre_idx: Tensor
    ) -> tuple[list[Tensor], list[Tensor]]:
        """Every scale's first layer, computed on the N points before grouping.

        The first layer maps a neighbour j of centre i, ``[p_j - c_i, f_j]``, to
        ``W [p_j - c_i, f_j] + b = (W_x p_j + W_f f_j) - (W_x c_i - b)``: a per-point term, picked by
        the grouping like the points themselves (a row-wise map commutes with picking rows), minus
        a per-centre term. So the map runs on N rows instead of S * K (8-16x fewer at K = 16-32,
        S = N / 2) and the (3 + C)-wide groups are never built. The centre is one of the points, so
        its xyz term is the same picked row: the centre's own offset still cancels exactly. All scales
        share one projection. Same function and parameters, exact up to float rounding (in float64
        the two orders agree to 1e-13; tests/test_point_branch_parity.py).

        Returns per scale ``point_term`` (B, N, h) and ``centre_term`` (B, S, h).
        """
        affines = [mlp.layer_affine(0) for mlp in self.mlps]
        weight = torch.cat([w for w, _ in affines], dim=0)  # (sum h, 3 + C)
        xyz_term = project_xyz(xyz, weight[:, :3])  # (B, N, sum h), fp32 even in int8 graphs
        centre_term = gather_points(xyz_term, centre_idx)  # (B, S, sum h): W_x c_i
        point_term = xyz_term + F.linear(feats, weight[:, 3:])  # (B, N, sum h)
        biases = [b for _, b in affines]
        if biases[0] is not None:  # folded BatchNorm (export): the bias rides on the centre term
            centre_term = centre_term - torch.cat(biases)
        widths = [w.shape[0] for w, _ in affines]
        return list(point_term.split(widths, dim=-1)), list(centre_term.split(widths, dim=-1))


class PointNetFeaturePropagation(nn.Module):
    """One feature-propagation level: 3-NN inverse-distance interpolation, skip concat, SharedMLP.

    Args:
        in_channels: width of the interpolated coarse features plus the skip features.
        mlp_widths: SharedMLP widths.
    """

    def __init__(self, in_channels: int, mlp_widths: Sequence[int]) -> None:
        super().__init__()
        self.mlp = SharedMLP(in_channels, mlp_widths, dims=1)
        self.in_channels = in_channels
        self.out_channels = self.mlp.out_channels

    def forward(
        self,
        fine_xyz: Tensor,
        coarse_xyz: Tensor,
        fine_feats: Tensor | None,
        coarse_feats: Tensor,
    ) -> Tensor:
        """
        Args:
            fine_xyz: (B, S, 3) points receiving features.
            coarse_xyz: (B, R, 3) points carrying features, R >= 3.
            fine_feats: (B, S, C_skip) skip features of the fine level, or None.
            coarse_feats: (B, R, C) features of the coarse level.

        Returns:
            (B, S, C_out) features of the fine level, channels last.
        """
        merged = interpolate_features(fine_xyz, coarse_xyz, coarse_feats)
        if fine_feats is not None:
            merged = torch.cat([merged, fine_feats], dim=-1)  # interpolated first, then skip
        return self.mlp(merged)


class PointNet2MSG(nn.Module):
    """AG-Pose's PointNet++ MSG encoder: per-point features for a centred object cloud.

    Args:
        npoints: centres per SA level; level l samples the level l-1 points.
        radii: per SA level, the ball radius of each scale (metres).
        nsamples: per SA level, the neighbours of each scale.
        sa_mlps: per SA level, per scale, the SharedMLP output widths (the 3 + C input width is
            implied by the previous level).
        fp_mlps: per FP level in application order (coarsest first), the SharedMLP widths; the input
            width (interpolated + skip) is implied. The last level's last width is ``out_channels``.
        num_input_points: N of the clouds this network is built for (checked against nsample).
    """

    def __init__(
        self,
        npoints: Sequence[int] = FPS_NPOINTS,
        radii: Sequence[Sequence[float]] = SA_RADII,
        nsamples: Sequence[Sequence[int]] = SA_NSAMPLES,
        sa_mlps: Sequence[Sequence[Sequence[int]]] = SA_MLPS,
        fp_mlps: Sequence[Sequence[int]] = FP_MLPS,
        num_input_points: int = DEFAULT_NUM_POINTS,
    ) -> None:
        super().__init__()
        num_levels = len(npoints)
        per_level = (len(radii), len(nsamples), len(sa_mlps), len(fp_mlps))
        if num_levels == 0 or any(count != num_levels for count in per_level):
            raise ValueError(
                f"npoints, radii, nsamples, sa_mlps and fp_mlps need one entry per level, got "
                f"{len(npoints)}, {len(radii)}, {len(nsamples)}, {len(sa_mlps)}, {len(fp_mlps)}"
            )
        if min(npoints) < 3:
            raise ValueError(f"every level needs >= 3 points for three-NN, got {npoints}")
        level_sizes = [int(num_input_points)] + [int(n) for n in npoints]
        for level, ks in enumerate(nsamples):
            if max(ks) > level_sizes[level]:
                raise ValueError(
                    f"SA level {level}: nsample {max(ks)} exceeds the "
                    f"{level_sizes[level]} points it searches"
                )
        self.npoints = tuple(int(n) for n in npoints)

        self.sa_layers = nn.ModuleList()
        sa_widths = [0]  # feature width per level; the input cloud carries xyz only
        for level in range(num_levels):
            sa = PointNetSetAbstractionMSG(
                sa_widths[-1], radii[level], nsamples[level], sa_mlps[level]
            )
            self.sa_layers.append(sa)
            sa_widths.append(sa.out_channels)

        # FP step i goes from level L-i to level L-i-1; the level-0 skip (input cloud) is empty.
        self.fp_layers = nn.ModuleList()
        coarse_width = sa_widths[-1]
        for step in range(num_levels):
            skip_width = sa_widths[num_levels - 1 - step]
            fp = PointNetFeaturePropagation(coarse_width + skip_width, fp_mlps[step])
            self.fp_layers.append(fp)
            coarse_width = fp.out_channels
        self.out_channels = coarse_width

    def forward(self, points: Tensor, fps_idx: Sequence[Tensor] | None = None) -> Tensor:
        """
        Args:
            points: (B, N, 3) centred object points in metres.
            fps_idx: the FPS chain, one (B, npoints[l]) int64 tensor per level, ``fps_idx[l]``
                indexing the level l-1 points (:func:`mempose.geometry.fps.fps_index_chain`). When
                None it is computed here with the torch FPS (training convenience; never exported).

        Returns:
            (B, N, out_channels) per-point features, channels last (128 by default).
        """
        if fps_idx is None:
            fps_idx = fps_index_chain(points, self.npoints)
        if len(fps_idx) != len(self.sa_layers):
            raise ValueError(f"expected {len(self.sa_layers)} FPS levels, got {len(fps_idx)}")
        level_xyz: list[Tensor] = [points]
        level_feats: list[Tensor | None] = [None]
        for sa, centre_idx in zip(self.sa_layers, fps_idx):
            xyz, feats = sa(level_xyz[-1], level_feats[-1], centre_idx)
            level_xyz.append(xyz)
            level_feats.append(feats)

        feats = level_feats[-1]
        num_levels = len(self.sa_layers)
        for step, fp in enumerate(self.fp_layers):
            fine = num_levels - 1 - step
            feats = fp(level_xyz[fine], level_xyz[fine + 1], level_feats[fine], feats)
        return feats
