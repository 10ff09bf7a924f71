"""Image branch: backbone features of the 224x224 crop read at the N chosen pixels -> (B, N, C2).

Three backbones (``config.image_backbone``):

* ``dinov2_vits14`` (the paper's): frozen DINOv2 ViT-S/14, last block output *before* the final norm
  (``x_prenorm``) without the class token, a 16x16 grid of 384-d tokens. AG-Pose upsamples it
  bilinearly to 224x224, projects 384 -> 128 with a 1x1 conv and gathers the chosen pixels; both maps
  are linear, so we sample the 16x16 grid at the chosen pixels first and project afterwards
  (identical result, no (B, 384, 224, 224) tensor). The position embedding is baked for the crop size.
* ``resnet18``: trainable PSP ResNet-18 producing a full 224x224 map of C2 channels; gathered directly.
* ``small_cnn``: a cheap trainable CNN giving a coarse grid of C2 channels, sampled like DINOv2's.
"""
from __future__ import annotations

import os

import torch
from torch import Tensor, nn

from mempose.model.config import MemPoseConfig
from mempose.model.dinov2 import load_dinov2_vits14
from mempose.model.pixel_sampling import GridPixelSampler
from mempose.model.resnet import PSPResNet18, load_resnet18_imagenet
from mempose.model.small_cnn import SmallCNN

DINOV2_DIM = 384
DINOV2_PATCH = 14


class ImageBranch(nn.Module):
    """``forward(rgb (B, 3, S, S), choose_idx (B, N) int64) -> (B, N, C2)``, S = config.image_size."""

    def __init__(self, config: MemPoseConfig, dinov2_weights: str | os.PathLike | None = None) -> None:
        super().__init__()
        self.kind = config.image_backbone
        self.image_size = config.image_size
        out_channels = config.image_channels
        if dinov2_weights is not None and self.kind != "dinov2_vits14":
            raise ValueError("dinov2_weights given but the image backbone is not DINOv2")
        if self.kind == "dinov2_vits14":
            self.backbone = load_dinov2_vits14(dinov2_weights)
            # A constant position embedding for the fixed crop: no Resize in the exported graph.
            self.backbone.bake_pos_embed(self.image_size, self.image_size)
            grid = self.image_size // DINOV2_PATCH
            self.sampler = GridPixelSampler((grid, grid), self.image_size)
            self.project = nn.Linear(DINOV2_DIM, out_channels)  # AG-Pose's feature_mlp (1x1 conv, bias)
        elif self.kind == "resnet18":
            self.backbone = PSPResNet18(out_channels=out_channels, image_size=self.image_size)
            self.sampler = None
            self.project = None
        else:
            self.backbone = SmallCNN(out_channels=out_channels, widths=config.small_cnn_widths)
            grid_hw = self.backbone.grid_size((self.image_size, self.image_size))
            # SmallCNN's cells are centred on pixels k * stride (corner geometry), not half-pixel.
            self.sampler = GridPixelSampler(grid_hw, self.image_size, cell_stride=self.backbone.stride)
            self.project = None

    @property
    def frozen_backbone(self) -> bool:
        return self.kind == "dinov2_vits14"

    def keep_frozen_parts_in_eval(self) -> None:
        """The frozen DINOv2 stays in eval mode even while the rest of the model trains."""
        if self.frozen_backbone:
            self.backbone.eval()

    def load_pretrained_resnet18(self, path: str | os.PathLike) -> None:
        if self.kind != "resnet18":
            raise ValueError("ImageNet ResNet-18 weights apply to the resnet18 backbone only")
        load_resnet18_imagenet(self.backbone, path)

    def forward(self, rgb: Tensor, choose_idx: Tensor) -> Tensor:
        if self.kind == "dinov2_vits14":
            with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen_backbone):
                tokens = self.backbone.forward_features(rgb)["x_prenorm"][:, 1:]  # (B, 256, 384)
            return self.project(self.sampler(tokens, choose_idx))
        if self.kind == "resnet18":
            feature_map = self.backbone(rgb)  # (B, C2, S, S)
            flat = feature_map.flatten(2).transpose(1, 2)  # (B, S*S, C2) row-major pixels
            index = choose_idx.unsqueeze(-1).expand(-1, -1, flat.shape[-1])
            return torch.gather(flat, 1, index)
        return self.sampler(self.backbone(rgb), choose_idx)
