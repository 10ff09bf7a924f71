"""Sampling a coarse grid at chosen pixels == bilinear upsample (align_corners=False) + gather."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from onnx_helpers import export_onnx

from mempose.model.pixel_sampling import (
    GridPixelSampler,
    bilinear_axis_weights,
    bilinear_tap_table,
    sample_grid_at_pixels,
)
from mempose.runtime.ort_env import open_session

IMAGE = 224
CORNERS = [0, IMAGE - 1, (IMAGE - 1) * IMAGE, IMAGE * IMAGE - 1]


def upsample_then_gather(grid_feats, grid_hw, choose_idx, image_hw=(IMAGE, IMAGE)):
    """AG-Pose's order of operations: (B, h*w, C) -> (B, C, H, W) -> gather -> (B, N, C)."""
    batch, _, channels = grid_feats.shape
    grid = grid_feats.transpose(1, 2).reshape(batch, channels, *grid_hw)
    dense = F.interpolate(grid, size=image_hw, mode="bilinear", align_corners=False).flatten(2)
    gathered = torch.gather(dense, 2, choose_idx[:, None, :].expand(-1, channels, -1))
    return gathered.transpose(1, 2)


def naive_taps(grid_hw, image_hw):
    """Plain-loop twin of bilinear_tap_table, float64 maths, same tap order."""
    (grid_h, grid_w), (image_h, image_w) = grid_hw, image_hw

    def axis(src_len, dst_len, d):
        x = max((d + 0.5) * src_len / dst_len - 0.5, 0.0)
        lo = int(math.floor(x))
        hi = min(lo + 1, src_len - 1)
        return lo, hi, 1.0 - (x - lo), x - lo

    idx = np.zeros((image_h * image_w, 4), dtype=np.int64)
    weight = np.zeros((image_h * image_w, 4))
    for r in range(image_h):
        r_lo, r_hi, wr_lo, wr_hi = axis(grid_h, image_h, r)
        for c in range(image_w):
            c_lo, c_hi, wc_lo, wc_hi = axis(grid_w, image_w, c)
            p = r * image_w + c
            idx[p] = [r_lo * grid_w + c_lo, r_lo * grid_w + c_hi, r_hi * grid_w + c_lo, r_hi * grid_w + c_hi]
            weight[p] = [wr_lo * wc_lo, wr_lo * wc_hi, wr_hi * wc_lo, wr_hi * wc_hi]
    return idx, weight


def naive_sample(grid_feats: np.ndarray, grid_hw, choose_idx: np.ndarray, image_hw) -> np.ndarray:
    """Plain-loop twin of sample_grid_at_pixels."""
    idx, weight = naive_taps(grid_hw, image_hw)
    batch, num_points = choose_idx.shape
    out = np.zeros((batch, num_points, grid_feats.shape[-1]))
    for b in range(batch):
        for n in range(num_points):
            pixel = choose_idx[b, n]
            for tap in range(4):
                out[b, n] += weight[pixel, tap] * grid_feats[b, idx[pixel, tap]]
    return out


def _choose(batch: int, num_points: int, image_hw=(IMAGE, IMAGE), seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    num_pixels = image_hw[0] * image_hw[1]
    choose = torch.randint(0, num_pixels, (batch, num_points), generator=gen)
    image_w = image_hw[1]
    corners = [0, image_w - 1, num_pixels - image_w, num_pixels - 1]
    choose[:, : len(corners)] = torch.tensor(corners)
    return choose


# ------------------------------------------------------------------ tables
@pytest.mark.parametrize(
    "grid_hw, image_hw", [((16, 16), (IMAGE, IMAGE)), ((28, 28), (IMAGE, IMAGE)), ((5, 7), (20, 31)), ((9, 4), (9, 4))]
)
def test_tap_table_matches_naive_loops(grid_hw, image_hw):
    idx, weight = bilinear_tap_table(grid_hw, image_hw)
    ref_idx, ref_weight = naive_taps(grid_hw, image_hw)
    assert idx.dtype == torch.int64 and idx.shape == (image_hw[0] * image_hw[1], 4)
    np.testing.assert_array_equal(idx.numpy(), ref_idx)
    np.testing.assert_allclose(weight.numpy(), ref_weight, atol=1e-12, rtol=0)
    np.testing.assert_allclose(weight.sum(1).numpy(), 1.0, atol=1e-12)
    assert weight.min() >= 0 and idx.min() >= 0 and idx.max() < grid_hw[0] * grid_hw[1]


@pytest.mark.parametrize("grid_hw, image_hw, stride", [((16, 16), (IMAGE, IMAGE), None), ((5, 7), (20, 31), None),
                                                      ((28, 28), (IMAGE, IMAGE), 8)])
def test_separable_axis_weights_equal_the_tap_table(grid_hw, image_hw, stride):
    # The sampler uses row_weight[r] x col_weight[c]; the tap table (checked against loops above)
    # lists the same weights as four (cell, weight) pairs per pixel.
    rows = bilinear_axis_weights(grid_hw[0], image_hw[0], stride)
    cols = bilinear_axis_weights(grid_hw[1], image_hw[1], stride)
    dense = torch.einsum("ry,cx->rcyx", rows, cols).reshape(image_hw[0] * image_hw[1], -1)
    idx, weight = bilinear_tap_table(grid_hw, image_hw, stride)
    from_taps = torch.zeros_like(dense).scatter_add_(1, idx, weight)
    torch.testing.assert_close(dense, from_taps, atol=1e-12, rtol=0)


def test_dino_source_coordinate_is_r_plus_half_over_14():
    # 16 -> 224: y = (r + 0.5) / 14 - 0.5, clamped at 0 and at the last cell (spec section 2.1).
    idx, weight = bilinear_tap_table((16, 16), IMAGE)
    for r in (0, 6, 7, 20, 216, 223):
        y = max((r + 0.5) / 14 - 0.5, 0.0)
        lo, hi = int(y), min(int(y) + 1, 15)
        p = r * IMAGE  # column 0: x clamps to 0, so the right-hand taps (column 1) get weight 0
        assert idx[p].tolist() == [lo * 16, lo * 16 + 1, hi * 16, hi * 16 + 1]
        assert weight[p].tolist() == pytest.approx([1 - (y - lo), 0.0, y - lo, 0.0], abs=1e-12)
    last = IMAGE * IMAGE - 1  # bottom-right pixel: y = x = 15.46..., every tap on cell 255
    assert idx[last].tolist() == [255, 255, 255, 255]


# ------------------------------------------------------------------ hand-made known answers
def test_known_answer_2x2_to_4x4():
    # Grid value 2*y + x; along each axis the 4 outputs read 0, 0.25, 0.75, 1 of the way across.
    grid = torch.tensor([[0.0, 1.0, 2.0, 3.0]]).unsqueeze(-1)  # (1, 4, 1)
    frac = [0.0, 0.25, 0.75, 1.0]
    choose = torch.arange(16).unsqueeze(0)
    out = sample_grid_at_pixels(grid, (2, 2), choose, image_size=4)
    want = torch.tensor([[2 * frac[r] + frac[c] for r in range(4) for c in range(4)]]).unsqueeze(-1)
    torch.testing.assert_close(out, want, atol=1e-7, rtol=0)


def test_identity_when_grid_equals_image():
    grid = torch.randn(2, IMAGE * IMAGE, 3, generator=torch.Generator().manual_seed(1))
    choose = _choose(2, 300)
    out = GridPixelSampler((IMAGE, IMAGE), IMAGE)(grid, choose)
    assert torch.equal(out, torch.gather(grid, 1, choose[..., None].expand(-1, -1, 3)))


# ------------------------------------------------------------------ parity with interpolate + gather
@pytest.mark.parametrize("grid_hw", [(16, 16), (28, 28), (IMAGE, IMAGE), (12, 20), (1, 1)])
def test_matches_upsample_then_gather(grid_hw):
    torch.manual_seed(0)
    grid = torch.randn(2, grid_hw[0] * grid_hw[1], 24)
    choose = _choose(2, 1024, seed=grid_hw[0])
    want = upsample_then_gather(grid, grid_hw, choose)
    module_out = GridPixelSampler(grid_hw, IMAGE)(grid, choose)
    function_out = sample_grid_at_pixels(grid, grid_hw, choose, IMAGE)
    assert module_out.shape == (2, 1024, 24)
    # PyTorch's float32 kernel rounds the source coordinate (~1e-6 relative); the tables are exact.
    torch.testing.assert_close(module_out, want, atol=1e-5, rtol=0)
    assert torch.equal(module_out, function_out)


def test_matches_naive_loops_non_square_image():
    torch.manual_seed(2)
    grid_hw, image_hw = (6, 9), (40, 57)
    grid = torch.randn(2, 54, 5)
    choose = _choose(2, 64, image_hw, seed=3)
    out = sample_grid_at_pixels(grid, grid_hw, choose, image_hw)
    want = naive_sample(grid.double().numpy(), grid_hw, choose.numpy(), image_hw)
    np.testing.assert_allclose(out.numpy(), want, atol=1e-6, rtol=0)
    torch.testing.assert_close(out, upsample_then_gather(grid, grid_hw, choose, image_hw), atol=1e-5, rtol=0)


def test_sampling_commutes_with_the_projection():
    # The reason for the module: project-upsample-gather (AG-Pose) == sample-then-project.
    torch.manual_seed(3)
    grid = torch.randn(1, 256, 384)
    proj = torch.nn.Linear(384, 128)
    choose = _choose(1, 1024, seed=4)
    with torch.no_grad():
        agpose = upsample_then_gather(proj(grid), (16, 16), choose)
        ours = proj(GridPixelSampler((16, 16))(grid, choose))
    torch.testing.assert_close(ours, agpose, atol=1e-5, rtol=0)


def test_gradients_match_upsample_then_gather():
    torch.manual_seed(4)
    grid = torch.randn(2, 28 * 28, 8, requires_grad=True)
    choose = _choose(2, 500, seed=5)
    upstream = torch.randn(2, 500, 8)
    (ours,) = torch.autograd.grad((GridPixelSampler((28, 28))(grid, choose) * upstream).sum(), grid)
    (want,) = torch.autograd.grad((upsample_then_gather(grid, (28, 28), choose) * upstream).sum(), grid)
    torch.testing.assert_close(ours, want, atol=1e-5, rtol=0)


def test_dtype_and_errors():
    grid = torch.randn(1, 256, 4, dtype=torch.float64)
    choose = _choose(1, 10)
    out = sample_grid_at_pixels(grid, (16, 16), choose)
    assert out.dtype == torch.float64
    torch.testing.assert_close(out, upsample_then_gather(grid, (16, 16), choose), atol=1e-12, rtol=0)
    # The module's float32 buffer promotes under .double(), exact to float32 rounding of the weights.
    torch.testing.assert_close(GridPixelSampler((16, 16)).double()(grid, choose), out, atol=1e-6, rtol=0)
    sampler = GridPixelSampler((16, 16))
    assert sampler.state_dict() == {}
    with pytest.raises(ValueError, match="cells"):
        sampler(torch.randn(1, 255, 4), choose)
    with pytest.raises(ValueError, match=r"\(B, N\)"):
        sampler(torch.randn(1, 256, 4), choose[0])


# ------------------------------------------------------------------ ONNX
@pytest.mark.parametrize("grid_hw", [(16, 16), (28, 28)])
def test_onnx_export_parity(grid_hw):
    import onnx
    
    sampler = GridPixelSampler(grid_hw, IMAGE).eval()
    cells = grid_hw[0] * grid_hw[1]
    blob = export_onnx(sampler, (torch.randn(1, cells, 384), _choose(1, 1024)), ["grid_feats", "choose_idx"],
                       ["pixel_feats"])
    ops = {node.op_type for node in onnx.load_from_string(blob).graph.node}
    assert not ops & {"Resize", "GridSample", "Upsample"}
    session = open_session(blob)
    for batch in (1, 2, 3):
        grid = torch.randn(batch, cells, 384, generator=torch.Generator().manual_seed(batch))
        choose = _choose(batch, 1024, seed=10 + batch)
        (got,) = session.run(None, {"grid_feats": grid.numpy(), "choose_idx": choose.numpy()})
        want = sampler(grid, choose).numpy()
        assert got.shape == (batch, 1024, 384)
        np.testing.assert_allclose(got, want, atol=1e-4, rtol=0)
        np.testing.assert_allclose(got, upsample_then_gather(grid, grid_hw, choose).numpy(), atol=1e-4, rtol=0)


def test_corner_aligned_grid_matches_grid_sample_align_corners():
    # A stride-8 CNN grid: cell k is centred on pixel 8k, so pixel (r, c) reads grid (r/8, c/8).
    torch.manual_seed(11)
    grid = torch.randn(2, 5, 28, 28)
    tokens = grid.flatten(2).transpose(1, 2)
    choose = torch.cat([torch.tensor([[0, 223, 224 * 223, 224 * 224 - 1, 8 * 224 + 16]] * 2),
                        torch.randint(0, 224 * 224, (2, 60))], dim=1)
    sampler = GridPixelSampler((28, 28), 224, cell_stride=8)
    got = sampler(tokens, choose)
    rows, cols = (choose // 224).double(), (choose % 224).double()
    # grid_sample with align_corners=True maps -1..1 onto cell centres 0..27; border clamps beyond.
    xy = torch.stack([2 * (cols / 8) / 27 - 1, 2 * (rows / 8) / 27 - 1], dim=-1).unsqueeze(1)
    ref = torch.nn.functional.grid_sample(grid.double(), xy, mode="bilinear", padding_mode="border",
                                          align_corners=True)[:, :, 0].transpose(1, 2)
    assert torch.allclose(got.double(), ref, atol=1e-5)
    # Pixel (8, 16) sits exactly on cell (1, 2).
    assert torch.allclose(got[:, 4], grid[:, :, 1, 2], atol=1e-6)
