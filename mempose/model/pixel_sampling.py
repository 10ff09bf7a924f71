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
* The weights depend only on the static sizes and are separable: pixel (r, c) gives cell (y, x) the
  weight ``row_weight[r, y] * col_weight[c, x]``, with (image_h, h) and (image_w, w) tables of two
  non-zeros per row (the "hat" of linear interpolation). Forward picks the two rows of each chosen
  pixel, forms their outer product (B, N, h*w) and multiplies it with the grid (B, h*w, C): one
  MatMul in the exported graph (no GridSample or Resize), cheaper than gathering four C-wide taps
  per pixel and weighting them, because the (B, N, 4, C) tap tensor is never written. Cells outside
  a pixel's four taps get weight 0, so the sum is the bilinear one.
* :func:`bilinear_tap_table` lists the same weights as four (cell, weight) taps per pixel: the
  form the tests check against a plain loop.
"""
from __future__ import annotations

from functools import lru_cache

import torch
from torch import Tensor, nn

__all__ = ["GridPixelSampler", "bilinear_axis_weights", "bilinear_tap_table", "sample_grid_at_pixels"]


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


def bilinear_axis_weights(src_len: int, dst_len: int, cell_stride: int | None = None) -> Tensor:
    """Dense 1-D interpolation weights: (dst_len, src_len) float64, two non-zeros per row summing to 1.

    Row d holds the weights of output d over the source cells (see ``_axis_taps`` for the geometry);
    at the clamped border both taps are the same cell and their weights add up.
    """
    lower, upper, w_lower, w_upper = _axis_taps(src_len, dst_len, cell_stride)
    table = torch.zeros(dst_len, src_len, dtype=torch.float64)
    rows = torch.arange(dst_len)
    table.index_put_((rows, lower), w_lower, accumulate=True)
    table.index_put_((rows, upper), w_upper, accumulate=True)
    return table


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


def _sample_separable(grid_feats: Tensor, row_weight: Tensor, col_weight: Tensor, choose_idx: Tensor) -> Tensor:
    """(B, h*w, C) grid, (image_h, h) / (image_w, w) axis weights, (B, N) pixels -> (B, N, C)."""
    if grid_feats.dim() != 3:
        raise ValueError(f"grid_feats must be (B, h*w, C), got {tuple(grid_feats.shape)}")
    if choose_idx.dim() != 2:
        raise ValueError(f"choose_idx must be (B, N), got {tuple(choose_idx.shape)}")
    image_w = col_weight.shape[0]
    rows = torch.div(choose_idx, image_w, rounding_mode="trunc")  # indices are >= 0: trunc == floor
    cols = choose_idx - rows * image_w
    pixel_rows = row_weight.to(grid_feats.dtype)[rows]  # (B, N, h)
    pixel_cols = col_weight.to(grid_feats.dtype)[cols]  # (B, N, w)
    weights = (pixel_rows.unsqueeze(-1) * pixel_cols.unsqueeze(-2)).flatten(2)  # (B, N, h*w), row-major cells
    return torch.matmul(weights, grid_feats)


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
    image_hw = _pair(image_size)
    _check_cells(grid_feats, grid_hw)
    device = grid_feats.device
    row_weight = bilinear_axis_weights(grid_hw[0], image_hw[0]).to(device)
    col_weight = bilinear_axis_weights(grid_hw[1], image_hw[1]).to(device)
    return _sample_separable(grid_feats, row_weight, col_weight, choose_idx.to(device))


class GridPixelSampler(nn.Module):
    """Module form of :func:`sample_grid_at_pixels` with the tap tables held as buffers.

    Args:
        grid_hw: (h, w) of the coarse grid (16x16 for DINOv2 at 224, 28x28 for a stride-8 CNN).
        image_size: side of the square image (or (image_h, image_w)); 224 in AG-Pose.

    Buffers (non-persistent, derived from the sizes): ``row_weight`` (image_h, h) and ``col_weight``
    (image_w, w) float32 axis weights (:func:`bilinear_axis_weights`); they follow ``.to(device)``.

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
        row_weight = bilinear_axis_weights(self.grid_hw[0], self.image_hw[0], cell_stride)
        col_weight = bilinear_axis_weights(self.grid_hw[1], self.image_hw[1], cell_stride)
        self.register_buffer("row_weight", row_weight.to(torch.float32), persistent=False)
        self.register_buffer("col_weight", col_weight.to(torch.float32), persistent=False)

    def forward(self, grid_feats: Tensor, choose_idx: Tensor) -> Tensor:
        _check_cells(grid_feats, self.grid_hw)
        return _sample_separable(grid_feats, self.row_weight, self.col_weight, choose_idx)

    def extra_repr(self) -> str:
        return f"grid_hw={self.grid_hw}, image_size={self.image_hw}, cell_stride={self.cell_stride}"
