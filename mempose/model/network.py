"""MemPose: AG-Pose's keypoint network with a category memory between GAFA and the pose head.

The forward pass is three stateless seams, each exported to its own ONNX graph, with the stateful
memory step between them (it runs in Python: in torch here, in NumPy at deployment)::

    encode(rgb, points, choose_idx, fps_idx)  -> F_global, keypoints, mem_entry, centroid (+ training extras)
    (memory: entry -> update when the mode says so -> rows of the object's category)
    read_memory(F_global, memory_rows)        -> F_aug
    pose_head(F_aug, keypoints, category, centroid) -> R, t, s, kpt_nocs

Conventions
-----------
* ``points``: (B, N, 3) back-projected depth points in the camera frame, metres (not centred).
* ``choose_idx``: (B, N) int64 flat pixel index row * 224 + col of each point in the 224x224 crop.
* ``fps_idx``: the farthest-point-sampling chain of ``points`` (as given, not centred: FPS is
  translation invariant and this keeps the input bit-identical across implementations), 4 tensors
  (B, 512), (B, 256), (B, 128), (B, 64), each indexing the previous level's points
  (``mempose.geometry.fps.fps_index_chain``); computed in torch when not given.
* ``category``: (B,) int64, index into ``config.categories``.
* Rotation R (B, 3, 3) maps object (NOCS) axes to camera axes, column vectors: p_cam = s_diag * R p + t.
  ``size`` (B, 3) is the metric box extents; t (B, 3) the box centre in the camera frame, metres.
* ``keypoints`` returned by ``encode`` are in the centred frame (camera frame minus ``centroid``).
"""
from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any, NamedTuple

import torch
from torch import Tensor, nn

from mempose.conventions import MEMORY_MODES
from mempose.model.checkpoint import CheckpointError, atomic_torch_save, make_checkpoint, read_checkpoint
from mempose.model.config import MemPoseConfig, get_preset
from mempose.model.gafa import GeometricAwareFeatureAggregation
from mempose.model.heads import NOCSPredictor, PoseSizeEstimator, Reconstructor
from mempose.model.image_branch import ImageBranch
from mempose.model.keypoints import InstanceAdaptiveKeypointDetector
from mempose.model.memory import CategoryMemory
from mempose.model.ops.fps import fps_index_chain
from mempose.model.pointnet2 import PointNet2MSG


class EncoderOutput(NamedTuple):
    """What ``encode`` produces. The first four are the exported encoder graph's outputs."""

    global_feats: Tensor  # F_global (B, M, C), GAFA output
    keypoints: Tensor  # (B, M, 3) centred (and, in training, augmented) frame
    mem_entry: Tensor  # (B, D) memory entry Norm(MLP(AvgPool(F_local))); zeros (B, 0) without memory
    centroid: Tensor  # (B, 3) mean of the input points, camera frame
    kpt_feats: Tensor  # F_local (B, M, C), IAKD output (training extras from here on)
    heatmap: Tensor  # (B, M, N)
    centred_points: Tensor  # (B, N, 3) what the point branch saw


class PoseOutput(NamedTuple):
    rotation: Tensor  # (B, 3, 3)
    translation: Tensor  # (B, 3)
    size: Tensor  # (B, 3)
    kpt_nocs: Tensor  # (B, M, 3)


class PointAugmentation(NamedTuple):
    """AG-Pose's in-network geometric augmentation of the centred points (training only).

    P_aug = R_aug^T (P - t_aug) / s_aug in column form (``((P - t_aug) / s_aug) @ R_aug`` for row
    vectors); predictions made in the augmented frame are mapped back with the inverse
    p = s_aug R_aug p_aug + t_aug. rotation (B, 3, 3), translation (B, 3) metres, scale (B,) isotropic.
    """

    rotation: Tensor
    translation: Tensor
    scale: Tensor

    def apply(self, centred_points: Tensor) -> Tensor:
        """(B, N, 3) centred points -> augmented frame."""
        shifted = (centred_points - self.translation.unsqueeze(1)) / self.scale.view(-1, 1, 1)
        return shifted @ self.rotation

    def invert_points(self, aug_points: Tensor) -> Tensor:
        """(B, K, 3) points in the augmented frame -> centred camera frame."""
        return self.scale.view(-1, 1, 1) * (aug_points @ self.rotation.transpose(1, 2)) + self.translation.unsqueeze(1)

    def invert_pose(self, rotation: Tensor, translation: Tensor, size: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """A pose (R (B,3,3), t (B,3), s (B,3)) in the augmented frame -> centred camera frame."""
        return (
            self.rotation @ rotation,
            self.invert_points(translation.unsqueeze(1))[:, 0],
            size * self.scale.view(-1, 1),
        )


def random_point_augmentation(
    batch: int,
    generator: torch.Generator | None = None,
    max_angle_deg: float = 20.0,
    max_shift: float = 0.02,
    scale_range: tuple[float, float] = (0.8, 1.2),
) -> PointAugmentation:
    """δr = Rx Ry Rz with angles ~ U(-20°, 20°), δt ~ U(-2 cm, 2 cm), δs ~ U(0.8, 1.2) (spec 8.7)."""
    angles = (torch.rand(batch, 3, generator=generator) * 2 - 1) * torch.deg2rad(torch.tensor(max_angle_deg))
    cos, sin = angles.cos(), angles.sin()
    one, zero = torch.ones(batch), torch.zeros(batch)
    rx = torch.stack([one, zero, zero, zero, cos[:, 0], -sin[:, 0], zero, sin[:, 0], cos[:, 0]], -1)
    ry = torch.stack([cos[:, 1], zero, sin[:, 1], zero, one, zero, -sin[:, 1], zero, cos[:, 1]], -1)
    rz = torch.stack([cos[:, 2], -sin[:, 2], zero, sin[:, 2], cos[:, 2], zero, zero, zero, one], -1)
    rotation = rx.view(-1, 3, 3) @ ry.view(-1, 3, 3) @ rz.view(-1, 3, 3)
    translation = (torch.rand(batch, 3, generator=generator) * 2 - 1) * max_shift
    low, high = scale_range
    scale = low + torch.rand(batch, generator=generator) * (high - low)
    return PointAugmentation(rotation, translation, scale)


class MemPose(nn.Module):
    """The full network. Build from a config (``MemPose(get_preset("vits14"))``) or a checkpoint."""

    def __init__(self, config: MemPoseConfig, dinov2_weights: str | os.PathLike | None = None) -> None:
        super().__init__()
        self.config = config
        cfg = config
        c = cfg.feat_dim
        self.image_branch = ImageBranch(cfg, dinov2_weights=dinov2_weights)
        self.point_branch = PointNet2MSG(
            npoints=cfg.sa_npoints,
            radii=cfg.sa_radii,
            nsamples=tuple(cfg.sa_nsamples for _ in cfg.sa_npoints),  # same two scales at every level
            sa_mlps=tuple((widths, widths) for widths in cfg.sa_mlps),  # both scales share widths (spec: x2)
            fp_mlps=cfg.fp_mlps,
            num_input_points=cfg.num_points,
        )
        self.keypoint_detector = InstanceAdaptiveKeypointDetector(
            d_model=c,
            num_keypoints=cfg.num_keypoints,
            num_blocks=cfg.iakd_blocks,
            num_heads=cfg.attn_heads,
            ffn_dim=cfg.ffn_dim,
            temperature=cfg.heatmap_temperature,
        )
        self.aggregation = GeometricAwareFeatureAggregation(d_model=c, ks=cfg.gafa_ks)
        self.memory = (
            CategoryMemory(
                num_categories=cfg.num_categories,
                length=cfg.memory_length,
                feat_dim=c,
                entry_dim=c,
                strategy=cfg.memory_strategy,  # type: ignore[arg-type]
                gumbel_scale=cfg.memory_gumbel_scale,
                topk=cfg.memory_topk,
                init=cfg.memory_init,  # type: ignore[arg-type]
            )
            if cfg.uses_memory
            else None
        )
        self.nocs_predictor = NOCSPredictor(
            d_model=c,
            num_categories=cfg.num_categories,
            num_bins=cfg.num_bins,
            hidden=cfg.nocs_hidden,
            num_attn_blocks=cfg.nocs_attn_blocks,
            num_heads=cfg.attn_heads,
        )
        self.pose_estimator = PoseSizeEstimator(d_model=c, hidden=cfg.pose_hidden, embed=cfg.pose_embed)
        self.reconstructor = Reconstructor(d_model=c, pts_per_kpt=cfg.recon_pts_per_kpt, hidden=cfg.recon_hidden)
        self.train_meta: dict[str, Any] = {}

    # ------------------------------------------------------------------ seams
    def encode(
        self,
        rgb: Tensor,
        points: Tensor,
        choose_idx: Tensor,
        fps_idx: Sequence[Tensor] | None = None,
        point_aug: PointAugmentation | None = None,
    ) -> EncoderOutput:
        """Image branch, PointNet++, keypoints (IAKD), GAFA and the memory entry.

        Args:
            rgb: (B, 3, 224, 224) ImageNet-normalised RGB crop.
            points: (B, N, 3) camera frame, metres.
            choose_idx: (B, N) int64 pixel indices into the 224x224 crop.
            fps_idx: FPS index chain of ``points`` (see module docstring); computed when None.
            point_aug: training-only augmentation applied to the centred points after the image
                features are gathered, as in AG-Pose. A given ``fps_idx`` is used as is (FPS is
                invariant to the rotation, shift and isotropic scale, up to float ties).
        """
        centroid = points.mean(dim=1)
        centred = points - centroid.unsqueeze(1)
        image_feats = self.image_branch(rgb, choose_idx)  # (B, N, C2)
        # The canonical chain is taken on the input points as given (bit-identical in every
        # implementation; centring first would add float rounding that differs between libraries).
        fps_cloud = points
        if point_aug is not None:
            # A similarity transform keeps every distance ratio, so a chain computed on the
            # un-augmented points (e.g. by the data loader) stays valid; otherwise sample the
            # cloud the point branch actually sees.
            centred = point_aug.apply(centred)
            fps_cloud = centred
        if fps_idx is None:
            with torch.no_grad():
                fps_idx = fps_index_chain(fps_cloud.detach(), self.config.sa_npoints)
        point_feats = self.point_branch(centred, fps_idx)  # (B, N, C1)
        fused = torch.cat([point_feats, image_feats], dim=-1)  # point features first, as in AG-Pose
        keypoints, kpt_feats, heatmap = self.keypoint_detector(fused, centred)
        # GAFA sees detached keypoint positions (AG-Pose); the heads below get the live ones.
        global_feats = self.aggregation(kpt_feats, keypoints.detach(), fused, centred)
        if self.memory is not None:
            mem_entry = self.memory.make_entry(kpt_feats)
        else:
            mem_entry = global_feats.new_zeros(global_feats.shape[0], 0)
        return EncoderOutput(global_feats, keypoints, mem_entry, centroid, kpt_feats, heatmap, centred)

    def read_memory(self, global_feats: Tensor, memory_rows: Tensor) -> Tensor:
        """Attention read over the category's L rows + gated fusion: (B, M, C), (B, L, D) -> (B, M, C).

        Without memory (length 0) this is the identity on F_global.
        """
        if self.memory is None:
            return global_feats
        return self.memory.read(global_feats, memory_rows)

    def pose_head(self, aug_feats: Tensor, keypoints: Tensor, category: Tensor, centroid: Tensor) -> PoseOutput:
        """NOCS bins + pose/size regression; translation gets the centroid added back.

        Args:
            aug_feats: F_aug (B, M, C). keypoints: (B, M, 3) centred frame. category: (B,) int64.
            centroid: (B, 3) added to the regressed offset (pass zeros for the centred frame).
        """
        kpt_nocs = self.nocs_predictor(aug_feats, category)
        # The pose estimator sees detached NOCS (AG-Pose): NOCS is trained by its own loss.
        rotation, offset, size = self.pose_estimator(keypoints, kpt_nocs.detach(), aug_feats)
        return PoseOutput(rotation, offset + centroid, size, kpt_nocs)

    # ------------------------------------------------------------------ composition
    def memory_step(
        self,
        global_feats: Tensor,
        mem_entry: Tensor,
        category: Tensor,
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Update (training / updating inference) then read; F_global for categories not yet warm."""
        if self.memory is None:
            return global_feats
        return self.memory(global_feats, mem_entry, category, noise=noise, generator=generator)

    def forward(
        self,
        rgb: Tensor,
        points: Tensor,
        choose_idx: Tensor,
        category: Tensor,
        fps_idx: Sequence[Tensor] | None = None,
        point_aug: PointAugmentation | None = None,
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> dict[str, Tensor]:
        """encode -> memory step -> pose head; every pose output in the camera frame.

        Returns a dict with ``rotation`` (B,3,3), ``translation`` (B,3), ``size`` (B,3), ``keypoints``
        (B,M,3) camera frame, ``kpt_nocs`` (B,M,3), ``heatmap`` (B,M,N), ``global_feats``,
        ``aug_feats``, ``mem_entry``; in training mode also ``recon`` and ``recon_delta`` (B,M*10,3)
        in the camera frame.
        """
        enc = self.encode(rgb, points, choose_idx, fps_idx=fps_idx, point_aug=point_aug)
        aug_feats = self.memory_step(enc.global_feats, enc.mem_entry, category, noise=noise, generator=generator)
        zero = torch.zeros_like(enc.centroid)
        head = self.pose_head(aug_feats, enc.keypoints, category, zero)

        keypoints, rotation, translation, size = enc.keypoints, head.rotation, head.translation, head.size
        recon = recon_delta = None
        if self.training:
            recon, recon_delta = self.reconstructor(enc.keypoints, enc.global_feats)
        if point_aug is not None:
            rotation, translation, size = point_aug.invert_pose(rotation, translation, size)
            keypoints = point_aug.invert_points(keypoints)
            if recon is not None:
                recon = point_aug.invert_points(recon)
        centre = enc.centroid.unsqueeze(1)
        out = {
            "rotation": rotation,
            "translation": translation + enc.centroid,
            "size": size,
            "keypoints": keypoints + centre,
            "kpt_nocs": head.kpt_nocs,
            "heatmap": enc.heatmap,
            "global_feats": enc.global_feats,
            "aug_feats": aug_feats,
            "mem_entry": enc.mem_entry,
        }
        if recon is not None:
            out["recon"] = recon + centre
            out["recon_delta"] = recon_delta
        return out

    # ------------------------------------------------------------------ modes and persistence
    def set_inference_memory(self, mode: str) -> None:
        """``frozen`` (paper default: buffers fixed at inference) or ``update`` (update before read)."""
        if self.memory is not None:
            self.memory.set_inference_mode(mode)  # type: ignore[arg-type]
        elif mode not in MEMORY_MODES:
            raise ValueError(f"inference memory mode must be one of {MEMORY_MODES}, got {mode!r}")

    def train(self, mode: bool = True) -> MemPose:
        super().train(mode)
        self.image_branch.keep_frozen_parts_in_eval()
        return self

    def checkpoint_dict(self, train_meta: dict[str, Any] | None = None, extra: dict[str, Any] | None = None) -> dict:
        return make_checkpoint(self.config.to_dict(), list(self.config.categories), self.state_dict(),
                               train_meta=train_meta, extra=extra)

    def save_checkpoint(self, path: str | os.PathLike, train_meta: dict[str, Any] | None = None,
                        extra: dict[str, Any] | None = None) -> None:
        """Write ``ckpt.pt`` atomically (format in :mod:`mempose.model.checkpoint`)."""
        atomic_torch_save(self.checkpoint_dict(train_meta, extra), path)

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, map_location: str | torch.device = "cpu") -> MemPose:
        """Rebuild a model (weights and memory buffers) from ``ckpt.pt``; eval mode, frozen memory."""
        payload = read_checkpoint(path)
        try:
            config = MemPoseConfig.from_dict(payload["config"])
        except (TypeError, ValueError) as exc:
            raise CheckpointError(f"{path}: invalid config in checkpoint: {exc}") from exc
        if list(config.categories) != list(payload["categories"]):
            raise CheckpointError(f"{path}: category list does not match the config")
        model = cls(config)
        try:
            model.load_state_dict(payload["state_dict"], strict=True)
        except RuntimeError as exc:
            raise CheckpointError(f"{path}: weights do not match the config: {exc}") from exc
        model.train_meta = payload.get("train_meta", {})
        return model.to(map_location).eval()

    @classmethod
    def from_preset(cls, name: str, dinov2_weights: str | os.PathLike | None = None) -> MemPose:
        return cls(get_preset(name), dinov2_weights=dinov2_weights)

