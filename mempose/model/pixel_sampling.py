"""Sample a coarse feature grid at chosen pixels of a larger image, as bilinear upsampling would.

AG-Pose upsamples the 16x16 DINOv2 patch map to the 224x224 crop (bilinear, align_corners=False),
projects it 384 -> 128 with a 1x1 conv and gathers the 1024 pixels in ``choose``. Upsampling, the
projection and the gather are all linear, so gathering the four bilinear taps of each chosen pixel
straight from the coarse grid, before the projection, gives the same result without ever building
the (B, C, 224, 224) tensor (agpose_spec.md section 2.1).

Conventions
-----------
* ``grid_feats``: (B, h*w, C) channels-last, grid cells in row-major order (cell = y * w + x), e.g.
  DINOv2 patch tokens without the class token.
* ``choose_idx``: (B, N) int64 flat pixel indices ``row * image_w + col`` into the image_h x image_w
  image (224 x 224 in AG-Pose). Values must lie in [0, image_h * image_w); they are not checked
  (that would need value-dependent control flow), an out-of-range index fails inside the gather.
* The sampling matches ``F.interpolate(grid, size=(image_h, image_w), mode="bilinear",
  align_corners=False)``: output row r reads source row y = (r + 0.5) * h / image_h - 0.5, clamped
  below at 0; the lower tap is floor(y), the upper tap floor(y) + 1 clamped to h - 1; the same for
  columns. For 16 -> 224 that is y = (r + 0.5) / 14 - 0.5.
* The per-pixel taps depend only on the static sizes, so they are tabulated once: four cell indices
  and four weights per image pixel. Forward then costs two table gathers, one feature gather and a
  weighted sum, which export to plain ONNX Gather/Mul/ReduceSum (no GridSample or Resize).
"""
from __future__ import annotations

from functools import lru_cache

import torch
from torch import Tensor, nn

__all__ = ["GridPixelSampler", "bilinear_tap_table", "sample_grid_at_pixels"]


def _pair(size: int | tuple[int, int]) -> tuple[int, int]:
    if isinstance(size, int):
        return size, size
    height, width = size
    return int(height), int(width)


def _axis_taps(src_len: int, dst_len: int, cell_stride: int | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """1-D bilinear taps of dst_len outputs over src_len inputs.

    ``cell_stride=None``: half-pixel geometry (align_corners=False upsampling, cell k covers pixels
    [k*s, (k+1)*s) and is centred at k*s + (s-1)/2; a ViT patch grid). ``cell_stride=s``: corner
    geometry, cell k centred on pixel k*s (a CNN of stride-2 3x3 convs with padding 1), so pixel r
    reads grid coordinate r / s.

    Returns (lower, upper) int64 source indices and their float64 weights (w_lower, w_upper),
    each (dst_len,).
    """
    # Exact arithmetic in float64: PyTorch's float32 kernel rounds the source coordinate itself, so
    # it differs from this by about one float32 ulp of the coordinate (~1e-6 relative at 16 -> 224).
    dst = torch.arange(dst_len, dtype=torch.float64)
    if cell_stride is None:
        src = ((dst + 0.5) * (src_len / dst_len) - 0.5).clamp(min=0.0)
    else:
        src = (dst / cell_stride).clamp(min=0.0)
    lower = src.floor().to(torch.int64).clamp(max=src_len - 1)
    upper = (lower + 1).clamp(max=src_len - 1)
    w_upper = src - lower.to(torch.float64)
    return lower, upper, 1.0 - w_upper, w_upper


@lru_cache(maxsize=16)
def _cached_table(
    grid_hw: tuple[int, int], image_hw: tuple[int, int], cell_stride: int | None = None
) -> tuple[Tensor, Tensor]:
    grid_h, grid_w = grid_hw
    image_h, image_w = image_hw
    if min(grid_h, grid_w, image_h, image_w) < 1:
        raise ValueError(f"sizes must be positive, got grid {grid_hw} and image {image_hw}")
    row_lo, row_hi, row_w_lo, row_w_hi = _axis_taps(grid_h, image_h, cell_stride)  # each (image_h,)
    col_lo, col_hi, col_w_lo, col_w_hi = _axis_taps(grid_w, image_w, cell_stride)  # each (image_w,)
    # Tap order: (row_lo, col_lo), (row_lo, col_hi), (row_hi, col_lo), (row_hi, col_hi).
    rows = torch.stack((row_lo, row_lo, row_hi, row_hi), dim=-1)[:, None, :]  # (image_h, 1, 4)
    cols = torch.stack((col_lo, col_hi, col_lo, col_hi), dim=-1)[None, :, :]  # (1, image_w, 4)
    row_w = torch.stack((row_w_lo, row_w_lo, row_w_hi, row_w_hi), dim=-1)[:, None, :]
    col_w = torch.stack((col_w_lo, col_w_hi, col_w_lo, col_w_hi), dim=-1)[None, :, :]
    tap_idx = (rows * grid_w + cols).reshape(image_h * image_w, 4)
    tap_weight = (row_w * col_w).reshape(image_h * image_w, 4)
    return tap_idx, tap_weight


def bilinear_tap_table(
    grid_hw: tuple[int, int], image_size: int | tuple[int, int] = 224, cell_stride: int | None = None
) -> tuple[Tensor, Tensor]:
    """Bilinear taps of every image pixel into a (h, w) grid.

    Args:
        grid_hw: (h, w) of the coarse grid.
        image_size: side of the square image (or (image_h, image_w)).
        cell_stride: None for half-pixel grids (default), s for corner-aligned grids (see _axis_taps).

    Returns:
        tap_idx: (image_h * image_w, 4) int64 row-major grid-cell indices, indexed by flat pixel.
        tap_weight: (image_h * image_w, 4) float64 weights; each row sums to 1.
        Fresh CPU tensors (safe to modify).
    """
    tap_idx, tap_weight = _cached_table(_pair(grid_hw), _pair(image_size), cell_stride)
    return tap_idx.clone(), tap_weight.clone()


def _gather_taps(grid_feats: Tensor, tap_idx: Tensor, tap_weight: Tensor, choose_idx: Tensor) -> Tensor:
    """Weighted sum of the 4 taps of each chosen pixel: -> (B, N, C)."""
    if grid_feats.dim() != 3:
        raise ValueError(f"grid_feats must be (B, h*w, C), got {tuple(grid_feats.shape)}")
    if choose_idx.dim() != 2:
        raise ValueError(f"choose_idx must be (B, N), got {tuple(choose_idx.shape)}")
    batch, num_cells, channels = grid_feats.shape
    num_points = choose_idx.shape[1]
    point_taps = tap_idx[choose_idx]  # (B, N, 4)
    point_weights = tap_weight[choose_idx].to(grid_feats.dtype)  # (B, N, 4)
    # One flat gather over all batch items: offset each item's cell indices by b * h*w.
    batch_offset = torch.arange(batch, device=grid_feats.device, dtype=point_taps.dtype) * num_cells
    flat_taps = (point_taps + batch_offset.view(-1, 1, 1)).reshape(-1)
    tap_feats = grid_feats.reshape(-1, channels).index_select(0, flat_taps)
    tap_feats = tap_feats.reshape(-1, num_points, 4, channels)  # (B, N, 4, C)
    return (tap_feats * point_weights.unsqueeze(-1)).sum(dim=2)


def _check_cells(grid_feats: Tensor, grid_hw: tuple[int, int]) -> None:
    if grid_feats.dim() == 3 and grid_feats.shape[1] != grid_hw[0] * grid_hw[1]:
        raise ValueError(
            f"grid_feats has {grid_feats.shape[1]} cells, grid_hw {grid_hw} needs "
            f"{grid_hw[0] * grid_hw[1]}"
        )


def sample_grid_at_pixels(
    grid_feats: Tensor,
    grid_hw: tuple[int, int],
    choose_idx: Tensor,
    image_size: int | tuple[int, int] = 224,
) -> Tensor:
    """Bilinearly upsample a grid to the image size and gather chosen pixels, without the upsample.

    Equal (to float rounding) to ``F.interpolate(grid_feats as (B, C, h, w), size=image_size,
    mode="bilinear", align_corners=False)`` flattened to (B, C, image_h*image_w), then gathered at
    ``choose_idx`` and moved channels-last.

    Args:
        grid_feats: (B, h*w, C) row-major grid features.
        grid_hw: (h, w), static.
        choose_idx: (B, N) int64 flat pixel indices row * image_w + col.
        image_size: image side (or (image_h, image_w)), static; 224 in AG-Pose.

    Returns:
        (B, N, C) features, dtype and device of ``grid_feats``.
    """
    grid_hw = _pair(grid_hw)
    _check_cells(grid_feats, grid_hw)
    tap_idx, tap_weight = _cached_table(grid_hw, _pair(image_size))
    device = grid_feats.device
    return _gather_taps(
        grid_feats,
        tap_idx.to(device),
        tap_weight.to(device=device, dtype=grid_feats.dtype),
        choose_idx.to(device),
    )


class GridPixelSampler(nn.Module):
    """Module form of :func:`sample_grid_at_pixels` with the tap tables held as buffers.

    Args:
        grid_hw: (h, w) of the coarse grid (16x16 for DINOv2 at 224, 28x28 for a stride-8 CNN).
        image_size: side of the square image (or (image_h, image_w)); 224 in AG-Pose.

    Buffers (non-persistent, derived from the sizes): ``tap_idx`` (image_h*image_w, 4) int64 and
    ``tap_weight`` (image_h*image_w, 4) float32; they follow ``.to(device)``.

    forward(grid_feats (B, h*w, C), choose_idx (B, N) int64) -> (B, N, C).
    """

    def __init__(
        self,
        grid_hw: tuple[int, int] = (16, 16),
        image_size: int | tuple[int, int] = 224,
        cell_stride: int | None = None,
    ) -> None:
        super().__init__()
        self.grid_hw = _pair(grid_hw)
        self.image_hw = _pair(image_size)
        self.cell_stride = cell_stride
        tap_idx, tap_weight = bilinear_tap_table(self.grid_hw, self.image_hw, cell_stride)
        self.register_buffer("tap_idx", tap_idx, persistent=False)
        self.register_buffer("tap_weight", tap_weight.to(torch.float32), persistent=False)

    def forward(self, grid_feats: Tensor, choose_idx: Tensor) -> Tensor:
        _check_cells(grid_feats, self.grid_hw)
        return _gather_taps(grid_feats, self.tap_idx, self.tap_weight, choose_idx)

    def extra_repr(self) -> str:
        return f"grid_hw={self.grid_hw}, image_size={self.image_hw}, cell_stride={self.cell_stride}"
