"""Tests for mempose.model.resnet: key layout, dilation, PSP head, ImageNet loader, ONNX parity."""

from __future__ import annotations

import functools
import math

import numpy as np
import onnx
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F
from onnx_helpers import export_onnx

from mempose.model.resnet import (
    BasicBlock,
    PSPResNet18,
    PSPUpsample,
    PyramidPooling,
    ResNet18,
    ResNetLoadError,
    adaptive_avg_pool_matrix,
    load_resnet18_imagenet,
    make_synthetic_resnet18_state_dict,
)
from mempose.runtime.ort_env import open_session

# torchvision.models.resnet18().state_dict(), written out by hand: name and shape, in order.
TORCHVISION_RESNET18_ENTRIES = [
    ("conv1.weight", (64, 3, 7, 7)),
    ("bn1.weight", (64,)),
    ("bn1.bias", (64,)),
    ("bn1.running_mean", (64,)),
    ("bn1.running_var", (64,)),
    ("bn1.num_batches_tracked", ()),
    ("layer1.0.conv1.weight", (64, 64, 3, 3)),
    ("layer1.0.bn1.weight", (64,)),
    ("layer1.0.bn1.bias", (64,)),
    ("layer1.0.bn1.running_mean", (64,)),
    ("layer1.0.bn1.running_var", (64,)),
    ("layer1.0.bn1.num_batches_tracked", ()),
    ("layer1.0.conv2.weight", (64, 64, 3, 3)),
    ("layer1.0.bn2.weight", (64,)),
    ("layer1.0.bn2.bias", (64,)),
    ("layer1.0.bn2.running_mean", (64,)),
    ("layer1.0.bn2.running_var", (64,)),
    ("layer1.0.bn2.num_batches_tracked", ()),
    ("layer1.1.conv1.weight", (64, 64, 3, 3)),
    ("layer1.1.bn1.weight", (64,)),
    ("layer1.1.bn1.bias", (64,)),
    ("layer1.1.bn1.running_mean", (64,)),
    ("layer1.1.bn1.running_var", (64,)),
    ("layer1.1.bn1.num_batches_tracked", ()),
    ("layer1.1.conv2.weight", (64, 64, 3, 3)),
    ("layer1.1.bn2.weight", (64,)),
    ("layer1.1.bn2.bias", (64,)),
    ("layer1.1.bn2.running_mean", (64,)),
    ("layer1.1.bn2.running_var", (64,)),
    ("layer1.1.bn2.num_batches_tracked", ()),
    ("layer2.0.conv1.weight", (128, 64, 3, 3)),
    ("layer2.0.bn1.weight", (128,)),
    ("layer2.0.bn1.bias", (128,)),
    ("layer2.0.bn1.running_mean", (128,)),
    ("layer2.0.bn1.running_var", (128,)),
    ("layer2.0.bn1.num_batches_tracked", ()),
    ("layer2.0.conv2.weight", (128, 128, 3, 3)),
    ("layer2.0.bn2.weight", (128,)),
    ("layer2.0.bn2.bias", (128,)),
    ("layer2.0.bn2.running_mean", (128,)),
    ("layer2.0.bn2.running_var", (128,)),
    ("layer2.0.bn2.num_batches_tracked", ()),
    ("layer2.0.downsample.0.weight", (128, 64, 1, 1)),
    ("layer2.0.downsample.1.weight", (128,)),
    ("layer2.0.downsample.1.bias", (128,)),
    ("layer2.0.downsample.1.running_mean", (128,)),
    ("layer2.0.downsample.1.running_var", (128,)),
    ("layer2.0.downsample.1.num_batches_tracked", ()),
    ("layer2.1.conv1.weight", (128, 128, 3, 3)),
    ("layer2.1.bn1.weight", (128,)),
    ("layer2.1.bn1.bias", (128,)),
    ("layer2.1.bn1.running_mean", (128,)),
    ("layer2.1.bn1.running_var", (128,)),
    ("layer2.1.bn1.num_batches_tracked", ()),
    ("layer2.1.conv2.weight", (128, 128, 3, 3)),
    ("layer2.1.bn2.weight", (128,)),
    ("layer2.1.bn2.bias", (128,)),
    ("layer2.1.bn2.running_mean", (128,)),
    ("layer2.1.bn2.running_var", (128,)),
    ("layer2.1.bn2.num_batches_tracked", ()),
    ("layer3.0.conv1.weight", (256, 128, 3, 3)),
    ("layer3.0.bn1.weight", (256,)),
    ("layer3.0.bn1.bias", (256,)),
    ("layer3.0.bn1.running_mean", (256,)),
    ("layer3.0.bn1.running_var", (256,)),
    ("layer3.0.bn1.num_batches_tracked", ()),
    ("layer3.0.conv2.weight", (256, 256, 3, 3)),
    ("layer3.0.bn2.weight", (256,)),
    ("layer3.0.bn2.bias", (256,)),
    ("layer3.0.bn2.running_mean", (256,)),
    ("layer3.0.bn2.running_var", (256,)),
    ("layer3.0.bn2.num_batches_tracked", ()),
    ("layer3.0.downsample.0.weight", (256, 128, 1, 1)),
    ("layer3.0.downsample.1.weight", (256,)),
    ("layer3.0.downsample.1.bias", (256,)),
    ("layer3.0.downsample.1.running_mean", (256,)),
    ("layer3.0.downsample.1.running_var", (256,)),
    ("layer3.0.downsample.1.num_batches_tracked", ()),
    ("layer3.1.conv1.weight", (256, 256, 3, 3)),
    ("layer3.1.bn1.weight", (256,)),
    ("layer3.1.bn1.bias", (256,)),
    ("layer3.1.bn1.running_mean", (256,)),
    ("layer3.1.bn1.running_var", (256,)),
    ("layer3.1.bn1.num_batches_tracked", ()),
    ("layer3.1.conv2.weight", (256, 256, 3, 3)),
    ("layer3.1.bn2.weight", (256,)),
    ("layer3.1.bn2.bias", (256,)),
    ("layer3.1.bn2.running_mean", (256,)),
    ("layer3.1.bn2.running_var", (256,)),
    ("layer3.1.bn2.num_batches_tracked", ()),
    ("layer4.0.conv1.weight", (512, 256, 3, 3)),
    ("layer4.0.bn1.weight", (512,)),
    ("layer4.0.bn1.bias", (512,)),
    ("layer4.0.bn1.running_mean", (512,)),
    ("layer4.0.bn1.running_var", (512,)),
    ("layer4.0.bn1.num_batches_tracked", ()),
    ("layer4.0.conv2.weight", (512, 512, 3, 3)),
    ("layer4.0.bn2.weight", (512,)),
    ("layer4.0.bn2.bias", (512,)),
    ("layer4.0.bn2.running_mean", (512,)),
    ("layer4.0.bn2.running_var", (512,)),
    ("layer4.0.bn2.num_batches_tracked", ()),
    ("layer4.0.downsample.0.weight", (512, 256, 1, 1)),
    ("layer4.0.downsample.1.weight", (512,)),
    ("layer4.0.downsample.1.bias", (512,)),
    ("layer4.0.downsample.1.running_mean", (512,)),
    ("layer4.0.downsample.1.running_var", (512,)),
    ("layer4.0.downsample.1.num_batches_tracked", ()),
    ("layer4.1.conv1.weight", (512, 512, 3, 3)),
    ("layer4.1.bn1.weight", (512,)),
    ("layer4.1.bn1.bias", (512,)),
    ("layer4.1.bn1.running_mean", (512,)),
    ("layer4.1.bn1.running_var", (512,)),
    ("layer4.1.bn1.num_batches_tracked", ()),
    ("layer4.1.conv2.weight", (512, 512, 3, 3)),
    ("layer4.1.bn2.weight", (512,)),
    ("layer4.1.bn2.bias", (512,)),
    ("layer4.1.bn2.running_mean", (512,)),
    ("layer4.1.bn2.running_var", (512,)),
    ("layer4.1.bn2.num_batches_tracked", ()),
    ("fc.weight", (1000, 512)),
    ("fc.bias", (1000,)),
]


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


# --------------------------------------------------------------------------------------------
# naive reference twins


def naive_adaptive_avg_pool_1d(values: np.ndarray, out_size: int) -> np.ndarray:
    """Plain-loop adaptive average pooling over the last axis (PyTorch bin rule)."""
    in_size = values.shape[-1]
    out = np.zeros(values.shape[:-1] + (out_size,), dtype=np.float64)
    for i in range(out_size):
        start = (i * in_size) // out_size
        end = -((-(i + 1) * in_size) // out_size)
        out[..., i] = values[..., start:end].mean(axis=-1)
    return out


def naive_adaptive_avg_pool_2d(image: np.ndarray, out_size: int) -> np.ndarray:
    """(C, H, W) -> (C, s, s) by looping over output cells."""
    channels, height, width = image.shape
    out = np.zeros((channels, out_size, out_size))
    for i in range(out_size):
        r0, r1 = (i * height) // out_size, -((-(i + 1) * height) // out_size)
        for j in range(out_size):
            c0, c1 = (j * width) // out_size, -((-(j + 1) * width) // out_size)
            out[:, i, j] = image[:, r0:r1, c0:c1].mean(axis=(1, 2))
    return out


def naive_bilinear(image: np.ndarray, out_h: int, out_w: int, align_corners: bool) -> np.ndarray:
    """(C, H, W) bilinear resize with explicit per-pixel loops (PyTorch's source-coordinate rules)."""
    channels, height, width = image.shape
    out = np.zeros((channels, out_h, out_w))

    def source(dst: int, in_len: int, out_len: int) -> float:
        if align_corners:
            return dst * (in_len - 1) / (out_len - 1) if out_len > 1 else 0.0
        return max((dst + 0.5) * in_len / out_len - 0.5, 0.0)

    for r in range(out_h):
        y = source(r, height, out_h)
        y0 = min(int(math.floor(y)), height - 1)
        y1 = min(y0 + 1, height - 1)
        wy = y - y0
        for c in range(out_w):
            x = source(c, width, out_w)
            x0 = min(int(math.floor(x)), width - 1)
            x1 = min(x0 + 1, width - 1)
            wx = x - x0
            out[:, r, c] = (
                (1 - wy) * (1 - wx) * image[:, y0, x0]
                + (1 - wy) * wx * image[:, y0, x1]
                + wy * (1 - wx) * image[:, y1, x0]
                + wy * wx * image[:, y1, x1]
            )
    return out


# --------------------------------------------------------------------------------------------
# helpers


def calibrate_bn(module: nn.Module, *inputs: torch.Tensor) -> nn.Module:
    """Give every BN realistic running stats (one cumulative train-mode pass), then eval()."""
    for sub in module.modules():
        if isinstance(sub, nn.modules.batchnorm._BatchNorm):
            sub.reset_running_stats()
            sub.momentum = None
    module.train()
    with torch.no_grad():
        module(*inputs)
    return module.eval()


def onnx_parity(module: nn.Module, inputs: torch.Tensor, check_batches=(None,), expected_shape=None) -> float:
    """Export (legacy, opset 17, dynamic batch), run onnxruntime, return max |torch - ort|.

    ``check_batches``: batch sizes to run (None = the export batch); other sizes are made by
    repeating / slicing ``inputs`` to exercise the dynamic batch axis.
    """
    module.eval()
    blob = export_onnx(module, (inputs,), ["input"], ["output"])
    model = onnx.load_from_string(blob)
    assert model.graph.input[0].type.tensor_type.shape.dim[0].dim_param == "batch"
    session = open_session(blob)
    worst = 0.0
    for batch in check_batches:
        feed = inputs if batch is None else inputs.repeat(math.ceil(batch / inputs.shape[0]), 1, 1, 1)[:batch]
        with torch.no_grad():
            expected = module(feed).numpy()
        (got,) = session.run(None, {"input": feed.numpy()})
        assert got.shape == expected.shape and np.isfinite(got).all()
        if expected_shape is not None and batch is None:
            assert got.shape == expected_shape
        worst = max(worst, float(np.abs(got - expected).max()))
    return worst


# --------------------------------------------------------------------------------------------
# key layout


def test_torchvision_key_layout_122_entries():
    assert len(TORCHVISION_RESNET18_ENTRIES) == 122
    state = ResNet18(num_classes=1000).state_dict()
    assert [(k, tuple(v.shape)) for k, v in state.items()] == TORCHVISION_RESNET18_ENTRIES
    bn_counters = [k for k in state if k.endswith("num_batches_tracked")]
    assert len(bn_counters) == 20 and all(state[k].dtype == torch.int64 for k in bn_counters)


def test_psp_trunk_has_layout_without_fc():
    trunk_state = PSPResNet18().trunk.state_dict()
    expected = [entry for entry in TORCHVISION_RESNET18_ENTRIES if not entry[0].startswith("fc.")]
    assert len(expected) == 120
    assert [(k, tuple(v.shape)) for k, v in trunk_state.items()] == expected


def test_synthetic_state_dict_layout_and_determinism():
    first = make_synthetic_resnet18_state_dict(seed=3)
    again = make_synthetic_resnet18_state_dict(seed=3)
    other = make_synthetic_resnet18_state_dict(seed=4)
    assert [(k, tuple(v.shape)) for k, v in first.items()] == TORCHVISION_RESNET18_ENTRIES
    assert all(torch.equal(first[k], again[k]) for k in first)
    assert not torch.equal(first["conv1.weight"], other["conv1.weight"])
    assert all((first[k] > 0).all() for k in first if k.endswith("running_var"))
    assert first["layer1.0.bn1.num_batches_tracked"].dtype == torch.int64
    # N(0, 1/fan_in) weights: std of conv1 (fan_in 147) is about 1/sqrt(147)
    assert abs(first["conv1.weight"].std().item() * math.sqrt(147) - 1.0) < 0.1


# --------------------------------------------------------------------------------------------
# trunk geometry


def test_dilation_gives_28x28_at_layer4_for_224():
    trunk = ResNet18(num_classes=None).eval()
    sizes = {}
    for name in ("maxpool", "layer1", "layer2", "layer3", "layer4"):
        getattr(trunk, name).register_forward_hook(
            lambda m, i, o, name=name: sizes.__setitem__(name, tuple(o.shape))
        )
    with torch.no_grad():
        out = trunk(torch.randn(1, 3, 224, 224))
    assert out.shape == (1, 512, 28, 28)
    assert sizes == {
        "maxpool": (1, 64, 56, 56),
        "layer1": (1, 64, 56, 56),
        "layer2": (1, 128, 28, 28),
        "layer3": (1, 256, 28, 28),
        "layer4": (1, 512, 28, 28),
    }
    assert trunk.output_stride == 8


def test_conv_strides_and_dilations_per_layer():
    trunk = ResNet18(num_classes=None)
    expected = {"layer1": (1, 1), "layer2": (2, 1), "layer3": (1, 2), "layer4": (1, 4)}
    for layer, (stride, dilation) in expected.items():
        for block_idx, block in enumerate(getattr(trunk, layer)):
            first_stride = stride if block_idx == 0 else 1
            assert block.conv1.stride == (first_stride, first_stride)
            assert block.conv2.stride == (1, 1)
            for conv in (block.conv1, block.conv2):
                assert conv.dilation == (dilation, dilation) and conv.padding == (dilation, dilation)
        assert (getattr(trunk, layer)[0].downsample is None) == (layer == "layer1")
    assert trunk.layer3[0].downsample[0].stride == (1, 1)
    assert trunk.layer2[0].downsample[0].stride == (2, 2)


def _receptive_extent(module: nn.Module, channels: int, size: int) -> int:
    """Side of the input window that the centre output cell depends on (positive weights, so
    every ReLU passes and every tap contributes a non-zero gradient)."""
    for sub in module.modules():
        if isinstance(sub, nn.Conv2d):
            nn.init.constant_(sub.weight, 0.01)
    module.eval()
    x = torch.rand(1, channels, size, size, requires_grad=True)
    out = module(x)
    out[0, 0, size // 2, size // 2].backward()
    rows = torch.nonzero(x.grad[0].abs().sum(0).sum(1)).flatten()
    assert rows.numel() > 0
    return int(rows.max() - rows.min() + 1)


def test_layer3_layer4_receptive_field_matches_dilation():
    # layer3: 4 convs at dilation 2 add 4 cells each; layer4: 4 convs at dilation 4 add 8 each.
    dilated = ResNet18(num_classes=None, channels=(4, 4, 4, 4))
    plain = ResNet18(num_classes=None, channels=(4, 4, 4, 4), dilations=(1, 1, 1, 1))
    for trunk, expected in ((dilated, 1 + 4 * 4 + 4 * 8), (plain, 1 + 4 * 2 + 4 * 2)):
        tail = nn.Sequential(trunk.layer3, trunk.layer4)
        assert _receptive_extent(tail, 4, 64) == expected


def test_basic_block_matches_hand_written_reference():
    block = calibrate_bn(BasicBlock(8, 16, stride=1, dilation=2), torch.randn(4, 8, 12, 12))
    x = torch.randn(2, 8, 12, 12)

    def bn(t, layer):
        return F.batch_norm(
            t, layer.running_mean, layer.running_var, layer.weight, layer.bias, False, 0.0, layer.eps
        )

    ref = F.relu(bn(F.conv2d(x, block.conv1.weight, padding=2, dilation=2), block.bn1))
    ref = bn(F.conv2d(ref, block.conv2.weight, padding=2, dilation=2), block.bn2)
    shortcut = bn(F.conv2d(x, block.downsample[0].weight), block.downsample[1])
    with torch.no_grad():
        torch.testing.assert_close(block(x), F.relu(ref + shortcut))


def test_classify_uses_fc_and_trunk_without_fc_refuses():
    model = ResNet18(num_classes=10, channels=(8, 8, 16, 16)).eval()
    x = torch.randn(2, 3, 32, 32)
    with torch.no_grad():
        expected = model.fc(model(x).mean(dim=(2, 3)))
        torch.testing.assert_close(model.classify(x), expected)
    with pytest.raises(RuntimeError, match="num_classes=None"):
        ResNet18(num_classes=None).classify(x)


# --------------------------------------------------------------------------------------------
# pyramid pooling


def test_pool_matrix_hand_made_5_to_3():
    expected = torch.tensor(
        [[1 / 2, 1 / 2, 0, 0, 0], [0, 1 / 3, 1 / 3, 1 / 3, 0], [0, 0, 0, 1 / 2, 1 / 2]], dtype=torch.float32
    )
    torch.testing.assert_close(adaptive_avg_pool_matrix(5, 3), expected)


@pytest.mark.parametrize("in_size,out_size", [(28, 1), (28, 2), (28, 3), (28, 6), (7, 6), (8, 3), (3, 5)])
def test_pool_matrix_parity_with_loop_and_torch(in_size, out_size):
    matrix = adaptive_avg_pool_matrix(in_size, out_size)
    values = torch.randn(3, in_size, dtype=torch.float64)
    pooled = values @ matrix.double().T
    ref = naive_adaptive_avg_pool_1d(values.numpy(), out_size)
    np.testing.assert_allclose(pooled.numpy(), ref, atol=1e-12)
    image = torch.randn(2, 4, in_size, in_size)
    torch.testing.assert_close(matrix @ image @ matrix.T, F.adaptive_avg_pool2d(image, out_size))
    reference = naive_adaptive_avg_pool_2d(image[1].double().numpy(), out_size)
    np.testing.assert_allclose((matrix @ image @ matrix.T)[1].numpy(), reference, atol=1e-5)


def test_pyramid_matrix_path_equals_fallback_path():
    fast = PyramidPooling(16, 32, grid_size=28)
    slow = PyramidPooling(16, 32, grid_size=None)
    slow.load_state_dict(fast.state_dict())
    x = torch.randn(2, 16, 28, 28)
    torch.testing.assert_close(fast(x), slow(x))
    # another size takes the fallback and still works
    assert fast(torch.randn(1, 16, 12, 12)).shape == (1, 32, 12, 12)
    # derived buffers are not in the state dict
    assert not any("pool_matrix" in k for k in fast.state_dict())
    assert {k for k, _ in fast.named_buffers()} == {f"pool_matrix_{i}" for i in range(4)}


def test_pyramid_hand_made_single_stage_is_pool_then_half_pixel_bilinear():
    pyramid = PyramidPooling(1, 1, pool_sizes=(3,), grid_size=8)
    with torch.no_grad():
        pyramid.stage_convs[0].weight.fill_(1.0)
        pyramid.bottleneck.weight.copy_(torch.tensor([1.0, 0.0]).view(1, 2, 1, 1))  # keep the prior only
        pyramid.bottleneck.bias.zero_()
    x = torch.rand(1, 1, 8, 8) + 0.1  # positive: the ReLU passes everything
    with torch.no_grad():
        got = pyramid(x)[0].numpy()
    pooled = naive_adaptive_avg_pool_2d(x[0].double().numpy(), 3)
    np.testing.assert_allclose(got, naive_bilinear(pooled, 8, 8, align_corners=False), atol=1e-6)


def test_pyramid_concat_order_stages_then_input():
    pyramid = PyramidPooling(2, 1, pool_sizes=(1, 2), grid_size=4)
    with torch.no_grad():
        for conv in pyramid.stage_convs:
            conv.weight.copy_(torch.eye(2).view(2, 2, 1, 1))
        weight = torch.zeros(1, 6, 1, 1)
        weight[0, 4, 0, 0] = 1.0  # channel 4 = first channel of the raw input, concatenated last
        pyramid.bottleneck.weight.copy_(weight)
        pyramid.bottleneck.bias.zero_()
    x = torch.rand(1, 2, 4, 4)
    with torch.no_grad():
        torch.testing.assert_close(pyramid(x), x[:, :1])


# --------------------------------------------------------------------------------------------
# decoder and full head


def test_psp_upsample_is_align_corners_bilinear_then_conv_bn_prelu():
    stage = PSPUpsample(1, 1).eval()
    with torch.no_grad():
        stage.conv.weight.zero_()
        stage.conv.weight[0, 0, 1, 1] = 1.0  # centre tap only: conv = identity
        stage.conv.bias.zero_()
        stage.act.weight.fill_(1.0)  # PReLU slope 1 = identity
    stage.bn.eps = 0.0
    x = torch.randn(1, 1, 5, 7)
    with torch.no_grad():
        doubled = stage(x)[0].numpy()
        sized = stage(x, out_size=9)[0].numpy()
    np.testing.assert_allclose(doubled, naive_bilinear(x[0].double().numpy(), 10, 14, True), atol=1e-6)
    np.testing.assert_allclose(sized, naive_bilinear(x[0].double().numpy(), 9, 9, True), atol=1e-6)


def test_psp_forward_order_of_dropout_and_final_layer():
    model = PSPResNet18(image_size=32, trunk_channels=(8, 8, 8, 8), psp_channels=16, up_channels=(8, 8, 8))
    calls = []
    names = ["trunk", "pyramid", "pyramid_dropout", "up_stages.0", "up_stages.1", "up_stages.2", "up_dropout",
             "final_conv", "final_bn", "final_act"]
    for name in names:
        model.get_submodule(name).register_forward_hook(lambda m, i, o, name=name: calls.append(name))
    model.train()
    model(torch.randn(2, 3, 32, 32))
    assert calls == [
        "trunk", "pyramid", "pyramid_dropout",
        "up_stages.0", "up_dropout", "up_stages.1", "up_dropout", "up_stages.2",
        "final_conv", "final_bn", "final_act",
    ]
    assert model.pyramid_dropout.p == pytest.approx(0.3) and model.up_dropout.p == pytest.approx(0.15)


def test_psp_default_widths():
    model = PSPResNet18()
    assert [s.conv.in_channels for s in model.up_stages] == [1024, 256, 64]
    assert [s.conv.out_channels for s in model.up_stages] == [256, 64, 64]
    assert model.pyramid.bottleneck.in_channels == 2560 and model.pyramid.bottleneck.out_channels == 1024
    assert model.pyramid.pool_sizes == (1, 2, 3, 6)
    assert (model.final_conv.in_channels, model.final_conv.out_channels) == (64, 128)
    assert model.grid_size == 28 and model.output_size == 224
    assert sum(p.numel() for p in model.parameters()) == 17_400_900
    assert all(p.requires_grad for p in model.parameters())


def test_psp_output_shapes_small_configs():
    narrow = dict(trunk_channels=(8, 8, 16, 16), psp_channels=32)
    model = PSPResNet18(image_size=64, up_channels=(16, 8, 8), **narrow).eval()
    with torch.no_grad():
        assert model(torch.randn(2, 3, 64, 64)).shape == (2, 128, 64, 64)
    small = PSPResNet18(out_channels=32, image_size=64, out_size=48, up_channels=(32, 16), **narrow).eval()
    assert small.output_size == 48
    with torch.no_grad():
        assert small(torch.randn(1, 3, 64, 64)).shape == (1, 32, 48, 48)


def test_gradients_reach_every_parameter():
    # Default widths, small crop: 32 -> 4x4 trunk grid (pool sizes 6 > 4 still work) -> 32x32 out.
    model = PSPResNet18(image_size=32).train()
    out = model(torch.randn(2, 3, 32, 32))
    assert out.shape == (2, 128, 32, 32)
    out.square().mean().backward()
    dead = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()
            or p.grad.abs().sum() == 0]
    assert dead == []


# --------------------------------------------------------------------------------------------
# ImageNet loader


@functools.cache
def _synthetic(seed: int = 0) -> dict:
    return make_synthetic_resnet18_state_dict(seed=seed)


def synthetic(seed: int = 0) -> dict:
    """A fresh (shallow) copy of a cached synthetic state dict, safe to mutate."""
    return dict(_synthetic(seed))


def _assert_trunk_equals(trunk: nn.Module, source: dict) -> None:
    for key, value in trunk.state_dict().items():
        if key.startswith("fc."):
            continue
        assert torch.equal(value, source[key].to(value.dtype)), key


@pytest.mark.parametrize("packing", ["plain", "wrapped", "prefixed", "wrapped_prefixed"])
def test_load_from_real_pth(tmp_path, packing):
    source = synthetic(1)
    payload = dict(source)
    if "prefixed" in packing:
        payload = {f"module.{k}": v for k, v in payload.items()}
    if "wrapped" in packing:
        payload = {"state_dict": payload, "epoch": 90}
    path = tmp_path / f"r18_{packing}.pth"
    torch.save(payload, path)

    model = PSPResNet18()
    result = load_resnet18_imagenet(model, path)
    _assert_trunk_equals(model.trunk, source)
    assert len(result.loaded) == 120 and result.ignored == ("fc.bias", "fc.weight") and result.filled == ()


def test_load_into_resnet18_keeps_its_fc_and_fills_missing_counters(tmp_path):
    source = synthetic(2)
    legacy = {k: v for k, v in source.items() if not k.endswith("num_batches_tracked")}  # 2017-style file
    assert len(legacy) == 102
    path = tmp_path / "old_style.pth"
    torch.save(legacy, str(path))
    trunk = ResNet18(num_classes=1000)
    fc_before = trunk.fc.weight.detach().clone()
    result = load_resnet18_imagenet(trunk, str(path))
    zeros = {k: torch.tensor(0) for k in source if k.endswith("num_batches_tracked")}
    _assert_trunk_equals(trunk, legacy | zeros)
    assert torch.equal(trunk.fc.weight, fc_before)
    assert len(result.filled) == 20 and len(result.loaded) == 100


def test_loaded_trunk_gives_reference_output(tmp_path):
    source = synthetic(5)
    path = tmp_path / "r18.pth"
    torch.save(source, path)
    small_input = torch.randn(1, 3, 32, 32)
    trunk = ResNet18(num_classes=None)
    load_resnet18_imagenet(trunk, path)
    reference = ResNet18(num_classes=1000)
    reference.load_state_dict(source)
    with torch.no_grad():
        torch.testing.assert_close(trunk.eval()(small_input), reference.eval()(small_input))


def _save(tmp_path, payload, name="bad.pth"):
    path = tmp_path / name
    torch.save(payload, path)
    return path


def test_load_error_missing_key(tmp_path):
    source = synthetic()
    del source["layer3.1.bn2.running_var"]
    path = _save(tmp_path, source)
    with pytest.raises(ResNetLoadError) as info:
        load_resnet18_imagenet(PSPResNet18(), path)
    message = str(info.value)
    assert str(path) in message and "missing keys" in message and "layer3.1.bn2.running_var" in message


def test_load_error_unexpected_key(tmp_path):
    source = synthetic()
    source["layer5.0.conv1.weight"] = torch.zeros(1)
    path = _save(tmp_path, source)
    with pytest.raises(ResNetLoadError, match=r"unexpected keys \['layer5.0.conv1.weight'\]"):
        load_resnet18_imagenet(PSPResNet18(), path)


def test_load_error_misshaped_key_and_narrow_trunk(tmp_path):
    source = synthetic()
    source["layer2.0.conv1.weight"] = torch.zeros(128, 64, 1, 1)
    path = _save(tmp_path, source)
    expected = r"mis-shaped keys \['layer2.0.conv1.weight' file \(128, 64, 1, 1\) vs trunk \(128, 64, 3, 3\)"
    with pytest.raises(ResNetLoadError, match=expected):
        load_resnet18_imagenet(PSPResNet18(), path)
    good = _save(tmp_path, synthetic(), "good.pth")
    with pytest.raises(ResNetLoadError, match=r"mis-shaped keys .*\(100 in all\)"):
        load_resnet18_imagenet(PSPResNet18(image_size=32, trunk_channels=(8, 16, 32, 64)), good)


def test_load_error_missing_file(tmp_path):
    path = tmp_path / "nope.pth"
    with pytest.raises(ResNetLoadError, match="not found") as info:
        load_resnet18_imagenet(PSPResNet18(), path)
    assert str(path) in str(info.value)


def test_load_error_corrupt_file(tmp_path):
    path = tmp_path / "corrupt.pth"
    path.write_bytes(b"this is not a torch file" * 10)
    with pytest.raises(ResNetLoadError, match="not a readable torch checkpoint") as info:
        load_resnet18_imagenet(PSPResNet18(), path)
    assert str(path) in str(info.value)
    truncated = tmp_path / "truncated.pth"
    torch.save(synthetic(), truncated)
    truncated.write_bytes(truncated.read_bytes()[:5000])
    with pytest.raises(ResNetLoadError, match="not a readable torch checkpoint"):
        load_resnet18_imagenet(PSPResNet18(), truncated)


def test_load_error_wrong_content_and_wrong_module(tmp_path):
    with pytest.raises(ResNetLoadError, match="expected a state dict"):
        load_resnet18_imagenet(PSPResNet18(), _save(tmp_path, torch.zeros(3), "tensor.pth"))
    with pytest.raises(ResNetLoadError, match="not tensors"):
        load_resnet18_imagenet(PSPResNet18(), _save(tmp_path, {"conv1.weight": [1, 2]}, "list.pth"))
    with pytest.raises(TypeError):
        load_resnet18_imagenet(nn.Linear(2, 2), _save(tmp_path, {}, "empty.pth"))


# --------------------------------------------------------------------------------------------
# ONNX export + onnxruntime parity (eval mode)


def test_onnx_basic_block_and_small_trunk():
    block = calibrate_bn(BasicBlock(8, 16, stride=2, dilation=2), torch.randn(4, 8, 20, 20))
    assert onnx_parity(block, torch.randn(2, 8, 20, 20), (None, 3)) < 1e-4
    trunk = ResNet18(num_classes=None, channels=(8, 16, 32, 64))
    calibrate_bn(trunk, torch.randn(4, 3, 64, 64))
    assert onnx_parity(trunk, torch.randn(2, 3, 64, 64), (None, 1)) < 1e-4


def test_onnx_pyramid_with_non_divisible_pool_sizes():
    # 28 / 3 and 28 / 6 are what the exporter cannot do with adaptive_avg_pool2d.
    pyramid = PyramidPooling(32, 64, grid_size=28).eval()
    assert onnx_parity(pyramid, torch.randn(2, 32, 28, 28), (None, 1)) < 1e-4


@pytest.mark.parametrize("out_size", [None, 13])
def test_onnx_psp_upsample(out_size):
    class Wrapper(nn.Module):
        def __init__(self):
            super().__init__()
            self.stage = PSPUpsample(8, 4)

        def forward(self, x):
            return self.stage(x, out_size)

    wrapper = calibrate_bn(Wrapper(), torch.randn(4, 8, 6, 6))
    assert onnx_parity(wrapper, torch.randn(2, 8, 6, 6), (None, 1)) < 1e-4


def test_onnx_full_psp_resnet18_224():
    # Batch 1 only (about 46 GFLOP per crop); the dynamic batch axis is exercised on the parts above.
    model = PSPResNet18()
    calibrate_bn(model, torch.randn(1, 3, 160, 160))  # BN stats from a cheaper crop, close to 224's
    images = torch.randn(1, 3, 224, 224)
    assert onnx_parity(model, images, expected_shape=(1, 128, 224, 224)) < 1e-4
