"""Tests for mempose.model.heads: NOCS predictor, pose/size estimator, reconstructor, attention block."""

from __future__ import annotations

import numpy as np
import torch
from onnx_helpers import export_and_open
from torch import nn

from mempose.model.heads import NOCSPredictor, PoseSizeEstimator, Reconstructor, SelfAttentionBlock

NUM_KPTS = 96


def _randomise_bn(module: nn.Module) -> None:
    """Give every BatchNorm non-trivial running statistics and affine terms so eval mode matters."""
    for layer in module.modules():
        if isinstance(layer, nn.BatchNorm1d):
            with torch.no_grad():
                layer.running_mean.uniform_(-0.5, 0.5)
                layer.running_var.uniform_(0.5, 2.0)
                layer.weight.uniform_(0.5, 1.5)
                layer.bias.uniform_(-0.2, 0.2)


def _check_onnx(module: nn.Module, export_inputs: tuple, run_inputs: tuple, input_names, output_names):
    """Export at one batch size, run onnxruntime at another, compare every output with torch."""
    module.eval()
    session = export_and_open(module, export_inputs, input_names, output_names)
    feeds = {name: tensor.numpy() for name, tensor in zip(input_names, run_inputs)}
    ort_outs = session.run(None, feeds)
    with torch.no_grad():
        torch_outs = module(*run_inputs)
    if isinstance(torch_outs, torch.Tensor):
        torch_outs = (torch_outs,)
    assert len(ort_outs) == len(torch_outs)
    for ort_out, torch_out in zip(ort_outs, torch_outs):
        assert ort_out.shape == tuple(torch_out.shape)
        np.testing.assert_allclose(ort_out, torch_out.numpy(), atol=1e-4, rtol=0)


# ----------------------------------------------------------------------------- attention block


def _layer_norm_np(x, weight, bias, eps=1e-5):
    mean = x.mean(-1, keepdims=True)
    var = ((x - mean) ** 2).mean(-1, keepdims=True)
    return (x - mean) / np.sqrt(var + eps) * weight + bias


def _attention_block_numpy(block: SelfAttentionBlock, feats: np.ndarray) -> np.ndarray:
    """Pre-LN self-attention + FFN, one sample and one head at a time, in float64."""
    params = {k: v.detach().double().numpy() for k, v in block.state_dict().items()}
    num_heads = block.self_attn.num_heads
    d_model = feats.shape[-1]
    head_dim = d_model // num_heads
    out = np.zeros_like(feats)
    for b in range(feats.shape[0]):
        x = feats[b]
        normed = _layer_norm_np(x, params["norm_attn.weight"], params["norm_attn.bias"])
        qkv = normed @ params["self_attn.in_proj_weight"].T + params["self_attn.in_proj_bias"]
        q, k, v = qkv[:, :d_model], qkv[:, d_model : 2 * d_model], qkv[:, 2 * d_model :]
        heads = []
        for h in range(num_heads):
            sl = slice(h * head_dim, (h + 1) * head_dim)
            scores = q[:, sl] @ k[:, sl].T / np.sqrt(head_dim)
            scores = np.exp(scores - scores.max(-1, keepdims=True))
            scores /= scores.sum(-1, keepdims=True)
            heads.append(scores @ v[:, sl])
        attn = np.concatenate(heads, -1) @ params["self_attn.out_proj.weight"].T + params["self_attn.out_proj.bias"]
        x = x + attn
        hidden = _layer_norm_np(x, params["norm_ffn.weight"], params["norm_ffn.bias"])
        hidden = np.maximum(hidden @ params["ffn.0.weight"].T + params["ffn.0.bias"], 0.0)
        out[b] = x + hidden @ params["ffn.2.weight"].T + params["ffn.2.bias"]
    return out


def test_attention_block_matches_numpy_twin():
    torch.manual_seed(0)
    block = SelfAttentionBlock(d_model=32, num_heads=4, ffn_dim=48).eval()
    feats = torch.randn(2, 10, 32)
    with torch.no_grad():
        out = block(feats)
    np.testing.assert_allclose(out.numpy(), _attention_block_numpy(block, feats.double().numpy()), atol=1e-5)


def test_attention_block_onnx():
    torch.manual_seed(1)
    block = SelfAttentionBlock()
    _check_onnx(block, (torch.randn(2, NUM_KPTS, 256),), (torch.randn(3, NUM_KPTS, 256),), ["kpt_feats"], ["out"])


# ----------------------------------------------------------------------------- NOCS predictor


def test_nocs_bin_centres_buffer():
    predictor = NOCSPredictor(d_model=32, hidden=64, num_bins=64)
    expected = np.linspace(-0.5 + 1 / 128, 0.5 - 1 / 128, 64)
    np.testing.assert_allclose(predictor.bin_centres.numpy(), expected, atol=1e-7)
    assert predictor.bin_centres[0].item() == -0.4921875
    assert predictor.bin_centres[-1].item() == 0.4921875
    assert "bin_centres" not in predictor.state_dict()
    assert "bin_centres" in dict(predictor.named_buffers())
    assert predictor.double().bin_centres.dtype == torch.float64


def test_nocs_shapes_and_defaults():
    torch.manual_seed(2)
    predictor = NOCSPredictor()
    assert predictor.logit_mlp[-1].out_features == 6 * 3 * 64
    assert len(predictor.attn_blocks) == 2
    assert sum(p.numel() for p in predictor.parameters()) == 2_304_896  # spec 6.4: 2.30 M
    out = predictor(torch.randn(2, NUM_KPTS, 256), torch.tensor([0, 5]))
    assert out.shape == (2, NUM_KPTS, 3)
    out.sum().backward()  # training-mode BN path works


def test_nocs_stays_inside_unit_cube_for_extreme_logits():
    torch.manual_seed(3)
    predictor = NOCSPredictor(d_model=32, hidden=64).eval()
    with torch.no_grad():
        predictor.logit_mlp[-1].weight.mul_(1e4)
        out = predictor(10.0 * torch.randn(4, NUM_KPTS, 32), torch.tensor([0, 1, 2, 3]))
    assert torch.isfinite(out).all()
    assert (out > -0.5).all() and (out < 0.5).all()
    assert (out >= -0.4921875 - 1e-6).all() and (out <= 0.4921875 + 1e-6).all()


def test_nocs_hand_made_logits_follow_category_axis_bin_layout():
    num_categories, num_bins = 3, 8
    predictor = NOCSPredictor(d_model=16, num_categories=num_categories, num_bins=num_bins, hidden=32).eval()
    # Per category, the bin that wins on each axis (x, y, z).
    winning_bins = {0: (0, 7, 3), 1: (5, 2, 6), 2: (1, 1, 4)}
    last = predictor.logit_mlp[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(-1e4)
        for cat, bins in winning_bins.items():
            for axis, bin_idx in enumerate(bins):
                last.bias[(cat * 3 + axis) * num_bins + bin_idx] = 1e4
        category = torch.tensor([2, 0, 1, 0])
        out = predictor(torch.randn(4, NUM_KPTS, 16), category)
    centres = -0.5 + (np.arange(num_bins) + 0.5) / num_bins
    for b, cat in enumerate(category.tolist()):
        expected = centres[list(winning_bins[cat])]
        np.testing.assert_allclose(out[b].numpy(), np.broadcast_to(expected, (NUM_KPTS, 3)), atol=1e-7)


def _nocs_numpy_twin(predictor: NOCSPredictor, kpt_feats: torch.Tensor, category: torch.Tensor) -> np.ndarray:
    """Recompute the head selection, softmax and expectation with plain loops in float64."""
    with torch.no_grad():
        feats = predictor.nocs_mlp(kpt_feats.transpose(1, 2)).transpose(1, 2)
        for block in predictor.attn_blocks:
            feats = block(feats)
        all_logits = predictor.logit_mlp(feats).double().numpy()  # (B, M, K * 3 * bins)
    num_bins = predictor.num_bins
    centres = -0.5 + (np.arange(num_bins) + 0.5) / num_bins
    out = np.zeros((kpt_feats.shape[0], kpt_feats.shape[1], 3))
    for b in range(out.shape[0]):
        cat = int(category[b])
        for m in range(out.shape[1]):
            for axis in range(3):
                start = (cat * 3 + axis) * num_bins
                logits = all_logits[b, m, start : start + num_bins]
                probs = np.exp(logits - logits.max())
                probs /= probs.sum()
                out[b, m, axis] = float((probs * centres).sum())
    return out


def test_nocs_parity_with_loop_twin():
    torch.manual_seed(4)
    predictor = NOCSPredictor(d_model=32, hidden=64, num_bins=16, num_heads=2).eval()
    _randomise_bn(predictor)
    with torch.no_grad():
        predictor.logit_mlp[-1].weight.mul_(20.0)  # spread the softmax so the selection matters
    kpt_feats = torch.randn(3, 12, 32)
    category = torch.tensor([4, 0, 5])
    with torch.no_grad():
        out = predictor(kpt_feats, category)
    np.testing.assert_allclose(out.numpy(), _nocs_numpy_twin(predictor, kpt_feats, category), atol=1e-6)


def test_nocs_category_selects_the_right_head():
    torch.manual_seed(5)
    num_bins = 16
    predictor = NOCSPredictor(d_model=32, hidden=64, num_bins=num_bins).eval()
    block = 3 * num_bins
    last = predictor.logit_mlp[-1]
    with torch.no_grad():
        last.weight.mul_(20.0)
        # Category 4 becomes an exact copy of category 1.
        last.weight[4 * block : 5 * block] = last.weight[1 * block : 2 * block]
        last.bias[4 * block : 5 * block] = last.bias[1 * block : 2 * block]
        feats = torch.randn(1, NUM_KPTS, 32).expand(3, -1, -1)
        out = predictor(feats, torch.tensor([1, 4, 0]))
    torch.testing.assert_close(out[0], out[1], atol=0, rtol=0)
    assert (out[0] - out[2]).abs().max() > 1e-3


def test_nocs_is_per_sample_in_eval():
    torch.manual_seed(6)
    predictor = NOCSPredictor(d_model=32, hidden=64).eval()
    feats = torch.randn(3, NUM_KPTS, 32)
    category = torch.tensor([2, 3, 1])
    with torch.no_grad():
        batched = predictor(feats, category)
        single = predictor(feats[1:2], category[1:2])
    torch.testing.assert_close(batched[1:2], single, atol=1e-6, rtol=0)


def test_nocs_onnx():
    torch.manual_seed(7)
    predictor = NOCSPredictor()
    _randomise_bn(predictor)
    _check_onnx(
        predictor,
        (torch.randn(2, NUM_KPTS, 256), torch.tensor([0, 3])),
        (torch.randn(3, NUM_KPTS, 256), torch.tensor([5, 1, 2])),
        ["kpt_feats", "category"],
        ["kpt_nocs"],
    )


# ----------------------------------------------------------------------------- pose / size


def _pose_loop_twin(estimator: PoseSizeEstimator, keypoints, kpt_nocs, kpt_feats):
    """Per-sample loop with explicit keypoint means (checks the concat / pool plumbing)."""
    rotations, translations, sizes = [], [], []
    with torch.no_grad():
        for b in range(keypoints.shape[0]):
            feats = torch.cat(
                (estimator.kpt_embed(keypoints[b]), kpt_feats[b], estimator.nocs_embed(kpt_nocs[b])), dim=-1
            )
            local = estimator.pose_mlp1(feats)  # (M, hidden/2)
            global_mean = sum(local[m] for m in range(local.shape[0])) / local.shape[0]
            fused = estimator.pose_mlp2(torch.cat((local, global_mean.expand_as(local)), dim=-1))
            pooled = sum(fused[m] for m in range(fused.shape[0])) / fused.shape[0]
            rot6d = estimator.rotation_head(pooled)
            rotations.append(rot6d)
            translations.append(estimator.translation_head(pooled))
            sizes.append(estimator.size_head(pooled))
    return torch.stack(rotations), torch.stack(translations), torch.stack(sizes)


def test_pose_estimator_shapes_and_rotation():
    torch.manual_seed(8)
    estimator = PoseSizeEstimator()
    assert sum(p.numel() for p in estimator.parameters()) == 2_043_276  # spec 6.4: 2.04 M
    keypoints = 0.1 * torch.randn(2, NUM_KPTS, 3)
    rotation, translation, size = estimator(keypoints, torch.rand(2, NUM_KPTS, 3) - 0.5, torch.randn(2, NUM_KPTS, 256))
    assert rotation.shape == (2, 3, 3) and translation.shape == (2, 3) and size.shape == (2, 3)
    eye = torch.eye(3).expand(2, 3, 3)
    torch.testing.assert_close(rotation.transpose(1, 2) @ rotation, eye, atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.linalg.det(rotation), torch.ones(2), atol=1e-5, rtol=0)


def test_pose_estimator_parity_with_loop_twin():
    from mempose.model.ops.rotation import ortho6d_to_rotation_numpy

    torch.manual_seed(9)
    estimator = PoseSizeEstimator(d_model=24, hidden=40, embed=16).eval()
    keypoints, kpt_nocs, kpt_feats = torch.randn(3, 20, 3), torch.rand(3, 20, 3) - 0.5, torch.randn(3, 20, 24)
    with torch.no_grad():
        rotation, translation, size = estimator(keypoints, kpt_nocs, kpt_feats)
    rot6d, ref_t, ref_s = _pose_loop_twin(estimator, keypoints, kpt_nocs, kpt_feats)
    np.testing.assert_allclose(rotation.numpy(), ortho6d_to_rotation_numpy(rot6d.numpy()), atol=1e-5)
    torch.testing.assert_close(translation, ref_t, atol=1e-5, rtol=0)
    torch.testing.assert_close(size, ref_s, atol=1e-5, rtol=0)


def test_pose_estimator_does_not_detach_its_inputs():
    torch.manual_seed(10)
    estimator = PoseSizeEstimator(d_model=24, hidden=40, embed=16)
    keypoints = torch.randn(2, 20, 3, requires_grad=True)
    kpt_nocs = torch.randn(2, 20, 3, requires_grad=True)
    kpt_feats = torch.randn(2, 20, 24, requires_grad=True)
    rotation, translation, size = estimator(keypoints, kpt_nocs, kpt_feats)
    (rotation.sum() + translation.sum() + size.sum()).backward()
    for tensor in (keypoints, kpt_nocs, kpt_feats):
        assert tensor.grad is not None and tensor.grad.abs().sum() > 0


def test_pose_estimator_onnx():
    torch.manual_seed(11)
    estimator = PoseSizeEstimator()
    make = lambda b: (0.1 * torch.randn(b, NUM_KPTS, 3), torch.rand(b, NUM_KPTS, 3) - 0.5, torch.randn(b, NUM_KPTS, 256))
    _check_onnx(
        estimator, make(2), make(3), ["keypoints", "kpt_nocs", "kpt_feats"], ["rotation", "translation", "size"]
    )


# ----------------------------------------------------------------------------- reconstructor


def test_reconstructor_shapes_and_loop_twin():
    torch.manual_seed(12)
    recon_head = Reconstructor()
    assert sum(p.numel() for p in recon_head.parameters()) == 713_886  # spec 6.4: 0.71 M
    keypoints, kpt_feats = 0.1 * torch.randn(2, NUM_KPTS, 3), torch.randn(2, NUM_KPTS, 256)
    with torch.no_grad():
        recon, recon_delta = recon_head(keypoints, kpt_feats)
        assert recon.shape == (2, 960, 3) and recon_delta.shape == (2, 960, 3)

        feats = recon_head.feat_mlp(kpt_feats)
        pos = recon_head.pos_enc(keypoints)
    num_pts = recon_head.pts_per_kpt
    for b in range(2):
        global_feat = sum(pos[b, m] + feats[b, m] for m in range(NUM_KPTS)) / NUM_KPTS
        with torch.no_grad():
            decoded = recon_head.shape_decoder(torch.cat((global_feat.expand(NUM_KPTS, -1), feats[b]), dim=-1))
        for m in (0, 17, NUM_KPTS - 1):
            for j in range(num_pts):
                offset = decoded[m, 3 * j : 3 * j + 3]
                torch.testing.assert_close(recon_delta[b, m * num_pts + j], offset, atol=1e-5, rtol=0)
                torch.testing.assert_close(recon[b, m * num_pts + j], keypoints[b, m] + offset, atol=1e-5, rtol=0)
    torch.testing.assert_close(recon - recon_delta, keypoints.repeat_interleave(num_pts, dim=1))


def test_reconstructor_small_preset_and_gradients():
    torch.manual_seed(13)
    recon_head = Reconstructor(d_model=16, pts_per_kpt=4, hidden=32, pos_widths=(8, 12))
    keypoints = torch.randn(2, 5, 3, requires_grad=True)
    recon, recon_delta = recon_head(keypoints, torch.randn(2, 5, 16))
    assert recon.shape == (2, 20, 3) and recon_delta.shape == (2, 20, 3)
    recon.sum().backward()
    assert keypoints.grad is not None and torch.isfinite(keypoints.grad).all()


def test_reconstructor_onnx():
    torch.manual_seed(14)
    recon_head = Reconstructor()
    make = lambda b: (0.1 * torch.randn(b, NUM_KPTS, 3), torch.randn(b, NUM_KPTS, 256))
    _check_onnx(recon_head, make(2), make(3), ["keypoints", "kpt_feats"], ["recon", "recon_delta"])
