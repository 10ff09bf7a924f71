"""The point branch's matrix-unit form computes AG-Pose's Conv form: same state dict, same function.

``conv_form_forward`` is the reference twin: PointNet2MSG as it ran before (channels-first tensors,
the 1x1 ``Conv2d`` / ``Conv1d`` + ``BatchNorm`` modules called as modules, transposes in and out),
driving the very same modules, with every SA level's first layer on the grouped (3 + C)-wide
tensors. Checked for the tiny and vits14 widths in eval and training mode (outputs, gradients,
running statistics; float64 for exactness, float32 against the Conv form's own rounding), for the
shipped ``models/tiny.pt`` through the whole encoder, and for the exported graph (no Conv, no
Transpose, MatMuls and Gemms only).
"""
from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from onnx_helpers import export_onnx
from torch import Tensor, nn

from mempose.export.graphs import random_valid_inputs
from mempose.geometry.fps import fps_index_chain as numpy_fps_chain
from mempose.model.config import get_preset
from mempose.model.network import MemPose
from mempose.model.ops.ball_query import ball_query
from mempose.model.ops.group import gather_points, group_points
from mempose.model.ops.knn import interpolate_features, pairwise_sq_dists
from mempose.model.pointnet2 import PointNet2MSG, SharedMLP
from mempose.runtime.ort_env import open_session

SHIPPED_TINY = Path(__file__).resolve().parents[1] / "models" / "tiny.pt"

pytestmark = pytest.mark.usefixtures("one_torch_thread")


# ------------------------------------------------------------------ the reference twin (Conv form)
def _conv_form_sa(sa, xyz: Tensor, feats: Tensor | None, centre_idx: Tensor) -> tuple[Tensor, Tensor]:
    centre_xyz = gather_points(xyz, centre_idx)
    sq_dists = pairwise_sq_dists(centre_xyz.detach(), xyz.detach())
    scale_feats = []
    for radius, nsample, mlp in zip(sa.radii, sa.nsamples, sa.mlps):
        nbr_idx = ball_query(centre_xyz, xyz, radius, nsample, sq_dists=sq_dists)
        grouped = group_points(xyz, nbr_idx) - centre_xyz.unsqueeze(2)
        if feats is not None:
            grouped = torch.cat([grouped, group_points(feats, nbr_idx)], dim=-1)
        scale_feats.append(mlp.layers(grouped.permute(0, 3, 1, 2)).amax(dim=-1))  # (B, C_out, S)
    return centre_xyz, torch.cat(scale_feats, dim=1).transpose(1, 2)


def _conv_form_fp(fp, fine_xyz, coarse_xyz, fine_feats, coarse_feats) -> Tensor:
    merged = interpolate_features(fine_xyz, coarse_xyz, coarse_feats)
    if fine_feats is not None:
        merged = torch.cat([merged, fine_feats], dim=-1)
    return fp.mlp.layers(merged.transpose(1, 2)).transpose(1, 2)


def conv_form_forward(net: PointNet2MSG, points: Tensor, fps_idx) -> Tensor:
    """PointNet2MSG.forward in the Conv form it had before the matrix-unit rewrite."""
    level_xyz, level_feats = [points], [None]
    for sa, centre_idx in zip(net.sa_layers, fps_idx):
        xyz, feats = _conv_form_sa(sa, level_xyz[-1], level_feats[-1], centre_idx)
        level_xyz.append(xyz)
        level_feats.append(feats)
    feats = level_feats[-1]
    levels = len(net.sa_layers)
    for step, fp in enumerate(net.fp_layers):
        fine = levels - 1 - step
        feats = _conv_form_fp(fp, level_xyz[fine], level_xyz[fine + 1], level_feats[fine], feats)
    return feats


class ConvFormPointBranch(nn.Module):
    """Wraps a PointNet2MSG so that it runs :func:`conv_form_forward` (for a twin MemPose)."""

    def __init__(self, net: PointNet2MSG) -> None:
        super().__init__()
        self.net = net

    def forward(self, points: Tensor, fps_idx) -> Tensor:
        return conv_form_forward(self.net, points, fps_idx)


# ------------------------------------------------------------------ helpers
def _point_branch(preset: str, seed: int) -> PointNet2MSG:
    """The point branch MemPose builds for ``preset``, random weights and non-trivial BN statistics."""
    torch.manual_seed(seed)
    net = MemPose(get_preset(preset).replace(image_backbone="small_cnn")).point_branch
    for module in net.modules():
        if isinstance(module, nn.modules.batchnorm._BatchNorm):
            module.running_mean.uniform_(-0.5, 0.5)
            module.running_var.uniform_(0.3, 2.0)
            module.weight.data.uniform_(0.5, 1.5)
            module.bias.data.uniform_(-0.2, 0.2)
    return net


def _cloud_and_chain(batch: int, seed: int, npoints=(512, 256, 128, 64)):
    rng = np.random.default_rng(seed)
    pts = (rng.normal(size=(batch, 1024, 3)) * np.array([0.05, 0.04, 0.03])).astype(np.float32)
    pts -= pts.mean(axis=1, keepdims=True)
    return torch.from_numpy(pts), [torch.from_numpy(idx) for idx in numpy_fps_chain(pts, npoints)]


PRESETS = ("tiny", "vits14")


# ------------------------------------------------------------------ tests
@pytest.mark.parametrize("preset", PRESETS)
def test_eval_outputs_equal_the_conv_form(preset):
    net = _point_branch(preset, seed=1).eval()
    points, chain = _cloud_and_chain(2, seed=2)
    with torch.no_grad():
        got = net(points, chain)
        expected = conv_form_forward(net, points, chain)
    assert got.shape == (2, 1024, get_preset(preset).point_channels)
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=0)


def _training_step(net, forward, points, chain, weights):
    """One forward + backward in training mode: the output, every parameter's gradient, the state."""
    out = forward(net, points, chain)
    (out * weights).sum().backward()
    return out.detach(), {name: p.grad for name, p in net.named_parameters()}, net.state_dict()


def _max_abs(a: dict, b: dict) -> float:
    return max(float((a[k].double() - b[k].double()).abs().max()) for k in a)


@pytest.mark.parametrize("preset", PRESETS)
def test_training_step_equals_the_conv_form(preset):
    """One forward + backward in training mode (batch statistics): outputs, every parameter's gradient
    and the updated running statistics are the Conv form's.

    In float64 they agree to rounding (1e-9 of the scale). In float32 this freshly initialised net in
    training mode is badly conditioned (BatchNorm over a batch of two clouds, max-pool ties): the Conv
    form's own float32 gradients are several % off its float64 ones, so the float32 check is that the
    new form is no farther from float64 than the Conv form is (plus the same bound on the outputs).
    """
    points, chain = _cloud_and_chain(2, seed=3)
    net = _point_branch(preset, seed=4).train()
    weights = torch.randn(2, 1024, get_preset(preset).point_channels, generator=torch.Generator().manual_seed(5))
    new_form = PointNet2MSG.__call__

    def conv_form(module, pts, idx):
        return conv_form_forward(module, pts, idx)

    out64, grads64, state64 = _training_step(copy.deepcopy(net).double(), new_form, points.double(), chain, weights.double())
    twin64, twin_grads64, twin_state64 = _training_step(copy.deepcopy(net).double(), conv_form, points.double(), chain,
                                                        weights.double())
    grad_scale = max(float(g.abs().max()) for g in twin_grads64.values())
    assert set(grads64) == set(twin_grads64) and all(g is not None for g in grads64.values())
    torch.testing.assert_close(out64, twin64, atol=1e-9 * float(twin64.abs().max()), rtol=0)
    for name, grad in grads64.items():
        torch.testing.assert_close(grad, twin_grads64[name], atol=1e-9 * grad_scale, rtol=0, msg=lambda m, n=name: f"{n}: {m}")
    torch.testing.assert_close(state64, twin_state64, atol=1e-12, rtol=1e-9)

    out32, grads32, _ = _training_step(copy.deepcopy(net), new_form, points, chain, weights)
    twin32, twin_grads32, _ = _training_step(copy.deepcopy(net), conv_form, points, chain, weights)
    assert float((out32.double() - twin64).abs().max()) <= 2 * float((twin32.double() - twin64).abs().max()) + 1e-6
    assert _max_abs(grads32, twin_grads64) <= 2 * _max_abs(twin_grads32, twin_grads64) + 1e-6 * grad_scale


def test_state_dict_is_the_conv_forms():
    """Keys and shapes are AG-Pose's: (O, I, 1, 1) / (O, I, 1) conv weights, BatchNorm per layer."""
    net = _point_branch("tiny", seed=0)
    state = net.state_dict()
    first = state["sa_layers.1.mlps.0.layers.0.weight"]
    assert first.shape == (16, 3 + 32, 1, 1)
    assert state["fp_layers.0.mlp.layers.0.weight"].shape == (128, 256 + 128, 1)  # SA4 + SA3 widths
    assert {"sa_layers.0.mlps.1.layers.1.running_var", "fp_layers.3.mlp.layers.4.num_batches_tracked"} <= set(state)
    shipped = torch.load(SHIPPED_TINY, map_location="cpu", weights_only=True)["state_dict"]
    shipped_branch = {k[len("point_branch."):]: v for k, v in shipped.items() if k.startswith("point_branch.")}
    assert {k: tuple(v.shape) for k, v in shipped_branch.items()} == {k: tuple(v.shape) for k, v in state.items()}


def test_shipped_tiny_encoder_equals_the_conv_form():
    """models/tiny.pt loads strictly and its whole encoder computes the Conv form's function.

    float64: equal to 1e-9. float32: the reassociated first layers round differently, and the trained
    network amplifies that (the Conv form's own float32 encoder is about 4e-5 off its float64 one), so
    float32 is held to the export tolerance (1e-4) and to no more error than the Conv form's.
    """
    model = MemPose.from_checkpoint(SHIPPED_TINY)  # load_state_dict(strict=True) inside
    twin = copy.deepcopy(model)
    twin.point_branch = ConvFormPointBranch(twin.point_branch)
    feeds = random_valid_inputs(model, 3, np.random.default_rng(11))
    chain = [torch.from_numpy(i) for i in numpy_fps_chain(feeds["points"], model.config.sa_npoints)]
    args = [torch.from_numpy(feeds[k]) for k in ("rgb", "points", "choose_idx")]
    args64 = [a.double() if a.is_floating_point() else a for a in args]
    with torch.no_grad():
        got = model.encode(*args, chain)._asdict()
        expected = twin.encode(*args, chain)._asdict()
        got64 = copy.deepcopy(model).double().encode(*args64, chain)._asdict()
        expected64 = copy.deepcopy(twin).double().encode(*args64, chain)._asdict()
    for name, value in got64.items():
        torch.testing.assert_close(value, expected64[name], atol=1e-9, rtol=0, msg=lambda m, n=name: f"{n}: {m}")
        torch.testing.assert_close(got[name], expected[name], atol=1e-4, rtol=0, msg=lambda m, n=name: f"{n}: {m}")
        new_error = float((got[name].double() - value).abs().max())
        conv_error = float((expected[name].double() - expected64[name]).abs().max())
        assert new_error <= 2 * conv_error + 1e-6, (name, new_error, conv_error)


def test_exported_point_branch_is_matmuls_without_transposes():
    net = _point_branch("tiny", seed=6).eval()
    points, chain = _cloud_and_chain(2, seed=7)
    names = ["points", "fps_idx0", "fps_idx1", "fps_idx2", "fps_idx3"]
    blob = export_onnx(net, (points[:1], tuple(idx[:1] for idx in chain)), names, ["point_feats"])
    ops = [node.op_type for node in onnx.load_from_string(blob).graph.node]
    layers = sum(len(m.layers) // 3 for m in net.modules() if isinstance(m, SharedMLP))
    # the scales of an SA level with features share one MatMul for their first layers
    shared_first = sum(len(sa.mlps) - 1 for sa in net.sa_layers[1:])
    assert "Conv" not in ops and "Transpose" not in ops and "BatchNormalization" not in ops
    # BatchNorms folded in. A SharedMLP's layers run on 2-D rows: one Gemm with its bias each (onnxruntime
    # fuses the ReLU), except the SA levels' first layers (a MatMul on the grouped xyz for level 0, one
    # shared MatMul on the N points for the others)
    first_layers = sum(len(sa.mlps) for sa in net.sa_layers)
    assert ops.count("Gemm") == layers - first_layers
    assert ops.count("MatMul") == first_layers - shared_first
    feeds = {"points": points.numpy(), **{n: idx.numpy() for n, idx in zip(names[1:], chain)}}
    (got,) = open_session(blob).run(None, feeds)
    with torch.no_grad():
        expected = conv_form_forward(net, points, chain)
    np.testing.assert_allclose(got, expected.numpy(), atol=1e-4, rtol=0)
