"""Tests for mempose.model.small_cnn: shapes, token order, receptive field, cost, ONNX parity."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch
import torch.nn as nn
from onnx_helpers import export_onnx

from mempose.model.small_cnn import SmallCNN
from mempose.runtime.ort_env import open_session


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def calibrate_bn(module: nn.Module, images: torch.Tensor) -> nn.Module:
    """Realistic BN running stats from one cumulative train-mode pass, then eval()."""
    for sub in module.modules():
        if isinstance(sub, nn.BatchNorm2d):
            sub.reset_running_stats()
            sub.momentum = None
    module.train()
    with torch.no_grad():
        module(images)
    return module.eval()


def naive_tokens(feature_map: np.ndarray) -> np.ndarray:
    """(B, C, h, w) -> (B, h*w, C) with explicit loops, token index r*w + c."""
    batch, channels, height, width = feature_map.shape
    out = np.zeros((batch, height * width, channels), dtype=feature_map.dtype)
    for b in range(batch):
        for r in range(height):
            for c in range(width):
                out[b, r * width + c, :] = feature_map[b, :, r, c]
    return out


def test_default_output_shape_and_grid():
    model = SmallCNN().eval()
    images = torch.randn(2, 3, 224, 224)
    with torch.no_grad():
        tokens = model(images)
        tokens_again, grid = model.forward_with_grid(images)
    assert tokens.shape == (2, 28 * 28, 128)
    assert grid == (28, 28) == model.grid_size((224, 224))
    torch.testing.assert_close(tokens, tokens_again)
    assert model.stride == 8


def test_non_square_and_odd_sizes_use_ceil_halving():
    model = SmallCNN(out_channels=16, widths=(8, 8, 8)).eval()
    with torch.no_grad():
        tokens, grid = model.forward_with_grid(torch.randn(1, 3, 50, 36))
    # 50 -> 25 -> 13 -> 7 and 36 -> 18 -> 9 -> 5
    assert grid == (7, 5) == model.grid_size((50, 36))
    assert tokens.shape == (1, 35, 16)


def test_tokens_are_row_major_against_loop_reference():
    model = SmallCNN(out_channels=6, widths=(4, 5, 6)).eval()
    images = torch.randn(2, 3, 40, 24)
    with torch.no_grad():
        feature_map = model.forward_map(images)
        tokens = model(images)
    assert feature_map.shape == (2, 6, 5, 3)
    np.testing.assert_array_equal(tokens.numpy(), naive_tokens(feature_map.numpy()))


def test_hand_made_single_stage_samples_even_pixels():
    # One stride-2 stage whose conv keeps only the centre tap, identity BN, identity 1x1 head:
    # cell i must be input pixel 2i (the grid is corner-aligned, as the module docstring says).
    model = SmallCNN(out_channels=1, widths=(1,), context_dilations=(), in_channels=1).eval()
    with torch.no_grad():
        conv = model.down_stages[0].conv
        conv.weight.zero_()
        conv.weight[0, 0, 1, 1] = 1.0
        model.head.conv.weight.fill_(1.0)
    for bn in (model.down_stages[0].bn, model.head.bn):
        bn.eps = 0.0
    images = torch.rand(1, 1, 10, 8)
    with torch.no_grad():
        tokens, grid = model.forward_with_grid(images)
    assert grid == (5, 4)
    torch.testing.assert_close(tokens[0, :, 0], images[0, 0, ::2, ::2].reshape(-1))


def _input_window(model: SmallCNN, size: int, row: int, col: int) -> tuple[int, int, int, int]:
    """Rows/cols of input pixels (min, max) that grid cell (row, col) depends on."""
    for sub in model.modules():
        if isinstance(sub, nn.Conv2d):
            nn.init.constant_(sub.weight, 0.01)  # positive: every ReLU passes, every tap counts
    model.eval()
    images = torch.rand(1, 3, size, size, requires_grad=True)
    feature_map = model.forward_map(images)
    feature_map[0, 0, row, col].backward()
    support = images.grad[0].abs().sum(0) > 0
    rows = torch.nonzero(support.any(1)).flatten()
    cols = torch.nonzero(support.any(0)).flatten()
    return int(rows.min()), int(rows.max()), int(cols.min()), int(cols.max())


@pytest.mark.parametrize(
    "context_dilations,expected", [((2,), 47), ((), 15), ((1,), 31), ((2, 4), 111)]
)
def test_receptive_field_and_cell_centre(context_dilations, expected):
    model = SmallCNN(out_channels=4, widths=(4, 4, 4), context_dilations=context_dilations)
    assert model.receptive_field == expected
    r0, r1, c0, c1 = _input_window(model, 256, 16, 15)
    assert r1 - r0 + 1 == expected and c1 - c0 + 1 == expected
    # window centred on input pixel (8 * 16, 8 * 15)
    assert (r0 + r1) / 2 == 8 * 16 and (c0 + c1) / 2 == 8 * 15


def _count_macs_with_hooks(model: nn.Module, images: torch.Tensor) -> int:
    total = [0]

    def hook(module, inputs, output):
        kernel = module.kernel_size[0] * module.kernel_size[1] * module.in_channels // module.groups
        total[0] += kernel * output.numel() // output.shape[0]

    handles = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, nn.Conv2d)]
    with torch.no_grad():
        model.eval()(images)
    for handle in handles:
        handle.remove()
    return total[0]


def test_cost_matches_docstring_and_budget():
    model = SmallCNN()
    assert model.macs() == _count_macs_with_hooks(model, torch.randn(1, 3, 224, 224)) == 186_654_720
    assert 2 * model.macs() < 0.4e9  # well under the 0.5 GFLOP budget
    assert sum(p.numel() for p in model.parameters()) == 170_656
    tiny = SmallCNN(out_channels=32, widths=(16, 32, 48))  # the "tiny" preset
    assert tiny.macs() == _count_macs_with_hooks(tiny, torch.randn(1, 3, 224, 224))
    assert 2 * tiny.macs() < 0.1e9
    odd = SmallCNN(out_channels=8, widths=(4, 6), context_dilations=(1, 3))
    assert odd.macs((50, 36)) == _count_macs_with_hooks(odd, torch.randn(1, 3, 50, 36))


def test_gradients_reach_every_parameter():
    model = SmallCNN().train()
    tokens = model(torch.randn(2, 3, 64, 64))
    tokens.square().mean().backward()
    dead = [n for n, p in model.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert dead == []
    assert all(torch.isfinite(p.grad).all() for p in model.parameters())


def test_rejects_empty_widths():
    with pytest.raises(ValueError):
        SmallCNN(widths=())


@pytest.mark.parametrize("out_channels,widths", [(128, (32, 64, 96)), (32, (16, 32, 48))])
def test_onnx_export_and_onnxruntime_parity(out_channels, widths):
    model = SmallCNN(out_channels=out_channels, widths=widths)
    calibrate_bn(model, torch.randn(4, 3, 224, 224))
    images = torch.randn(2, 3, 224, 224)
    blob = export_onnx(model, (images,), ["rgb"], ["tokens"])
    graph = onnx.load_from_string(blob).graph
    assert graph.input[0].type.tensor_type.shape.dim[0].dim_param == "batch"
    session = open_session(blob)
    for feed in (images, torch.randn(3, 3, 224, 224)):  # export batch, then another batch size
        with torch.no_grad():
            expected = model(feed).numpy()
        (got,) = session.run(None, {"rgb": feed.numpy()})
        assert got.shape == (feed.shape[0], 784, out_channels)
        assert np.abs(got - expected).max() < 1e-4
