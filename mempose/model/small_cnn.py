"""A small from-scratch CNN image encoder for the CPU-sized presets.

It replaces the DINOv2 / PSP-ResNet image branch when the whole network has to train on two CPU
cores. It returns a coarse feature grid as row-major tokens; sampling that grid at the chosen
pixels is done elsewhere (``GridPixelSampler``).

Conventions:

* Input images ``(B, 3, H, W)``, ImageNet-normalised RGB, H = W = 224 in the project.
* Output tokens ``(B, h·w, C)``, channels-last, token ``r·w + c`` is grid cell (row r, col c).
* Grid cell (r, c) is centred on input pixel (row 8r, col 8c) (stride 8 at the defaults): a 3x3
  stride-2 conv with padding 1 centres output i on input 2i, so the grid is corner-aligned, not
  half-pixel aligned. To read the grid at pixel (row, col), sample at grid coordinate (row / 8,
  col / 8), i.e. ``grid_sample(..., align_corners=True)`` at x = 2·(col / 8) / (w − 1) − 1; the last
  pixels (col > 8·(w − 1) = 216) lie beyond the last cell centre and need border clamping.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence

import torch.nn as nn
from torch import Tensor

__all__ = ["SmallCNN", "conv_bn_relu"]


def conv_bn_relu(
    in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1, dilation: int = 1
) -> nn.Sequential:
    """Conv2d (no bias; BN follows) + BatchNorm2d + ReLU with 'same' padding for odd kernels."""
    padding = dilation * (kernel_size - 1) // 2
    return nn.Sequential(
        OrderedDict(
            conv=nn.Conv2d(
                in_channels, out_channels, kernel_size, stride=stride, padding=padding, dilation=dilation,
                bias=False,
            ),
            bn=nn.BatchNorm2d(out_channels),
            relu=nn.ReLU(),
        )
    )


class SmallCNN(nn.Module):
    """Strided conv encoder: (B, 3, H, W) -> tokens (B, h·w, out_channels) on an H/8 x W/8 grid.

    Layers (all conv + BN + ReLU, 3x3 unless noted):

    1. one stride-2 conv per entry of ``widths`` (3 -> 32 -> 64 -> 96 at the defaults), so the
       grid is 224 / 2^len(widths) = 28;
    2. one stride-1 conv per entry of ``context_dilations`` at the grid resolution (widths[-1] ->
       widths[-1], dilation 2 at the defaults), to widen the receptive field at no resolution cost;
    3. a 1x1 conv widths[-1] -> out_channels.

    Receptive field at the defaults: 47 x 47 input pixels per grid cell (3, 7, 15 after the three
    stride-2 convs, + 2·2·8 for the dilated conv); in general ``receptive_field``.

    Cost at the defaults for a 224 crop: 10.8 + 57.8 + 43.4 (strided) + 65.0 (context) + 9.6 (1x1)
    = 186.6 M multiply-adds, i.e. 0.37 GFLOP (2 FLOP per MAC; BN and ReLU not counted), and 170,656
    parameters (0.17 M). The ``tiny`` preset's widths (16, 32, 48) with out_channels 32 cost 0.10 GFLOP.
    ``macs`` gives the count for any config and size.

    Args:
        out_channels: C of the output tokens.
        widths: output width of each stride-2 stage.
        context_dilations: dilation of each stride-1 3x3 conv at the grid resolution (may be empty).
        in_channels: image channels (3).
    """

    def __init__(
        self,
        out_channels: int = 128,
        widths: Sequence[int] = (32, 64, 96),
        context_dilations: Sequence[int] = (2,),
        in_channels: int = 3,
    ) -> None:
        super().__init__()
        if len(widths) < 1:
            raise ValueError("SmallCNN needs at least one stride-2 stage")
        self.out_channels = int(out_channels)
        self.widths = tuple(int(w) for w in widths)
        self.context_dilations = tuple(int(d) for d in context_dilations)
        self.in_channels = int(in_channels)
        chans = [self.in_channels, *self.widths]
        self.down_stages = nn.ModuleList(
            conv_bn_relu(chans[i], chans[i + 1], stride=2) for i in range(len(self.widths))
        )
        self.context = nn.ModuleList(
            conv_bn_relu(chans[-1], chans[-1], dilation=d) for d in self.context_dilations
        )
        self.head = conv_bn_relu(chans[-1], self.out_channels, kernel_size=1)

    @property
    def stride(self) -> int:
        """Input pixels per grid cell along each axis (8 at the defaults)."""
        return 2 ** len(self.widths)

    @property
    def receptive_field(self) -> int:
        """Side, in input pixels, of the window one grid cell sees (47 at the defaults).

        Standard recursion r <- r + (k_eff - 1)·j, j <- j·s over the layers, k_eff = d·(k - 1) + 1.
        """
        field, jump = 1, 1
        for _ in self.widths:
            field, jump = field + 2 * jump, jump * 2
        for dilation in self.context_dilations:
            field += 2 * dilation * jump
        return field

    def grid_size(self, image_size: tuple[int, int] = (224, 224)) -> tuple[int, int]:
        """(h, w) of the token grid for an (H, W) input; each stride-2 conv maps n -> ceil(n / 2)."""
        height, width = image_size
        for _ in self.widths:
            height, width = (height + 1) // 2, (width + 1) // 2
        return height, width

    def macs(self, image_size: tuple[int, int] = (224, 224)) -> int:
        """Multiply-accumulates of the convs for one (H, W) crop (FLOPs ~ 2x this)."""
        height, width = image_size
        chans = [self.in_channels, *self.widths]
        total = 0
        for i in range(len(self.widths)):
            height, width = (height + 1) // 2, (width + 1) // 2
            total += 9 * chans[i] * chans[i + 1] * height * width
        total += len(self.context_dilations) * 9 * chans[-1] * chans[-1] * height * width
        total += chans[-1] * self.out_channels * height * width
        return total

    def forward_map(self, images: Tensor) -> Tensor:
        """Feature map (B, out_channels, h, w) before flattening."""
        x = images
        for stage in self.down_stages:
            x = stage(x)
        for layer in self.context:
            x = layer(x)
        return self.head(x)

    def forward(self, images: Tensor) -> Tensor:
        """Grid tokens.

        Args:
            images: (B, 3, H, W).

        Returns:
            (B, h·w, out_channels), row-major over the (h, w) = ``grid_size((H, W))`` grid;
            (B, 784, 128) for a 224 crop at the defaults.
        """
        return self.forward_map(images).flatten(2).transpose(1, 2)

    def forward_with_grid(self, images: Tensor) -> tuple[Tensor, tuple[int, int]]:
        """``forward`` plus the grid size (h, w) as Python ints (eager use; export ``forward``)."""
        feature_map = self.forward_map(images)
        height, width = feature_map.shape[-2:]
        return feature_map.flatten(2).transpose(1, 2), (int(height), int(width))
