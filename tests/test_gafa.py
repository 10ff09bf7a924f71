"""Tests for mempose.model.gafa (GAFA, AG-Pose spec section 5)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn as nn
from onnx_helpers import export_and_open

from mempose.model.gafa import (
    COSINE_EPS,
    ChannelsLastBatchNorm1d,
    GAFABlock,
    GeometricAwareFeatureAggregation,
    _cosine_to_neighbours,
    _gather_rows,
    _knn_indices,
)


def _randomise_bn_stats(module: nn.Module, seed: int) -> None:
    """Give every BN non-trivial running stats and affine params (eval mode then matters)."""
    gen = torch.Generator().manual_seed(seed)
    for bn in module.modules():
        if isinstance(bn, nn.BatchNorm1d):
            c = bn.num_features
            bn.running_mean.copy_(0.3 * torch.randn(c, generator=gen))
            bn.running_var.copy_(0.5 + torch.rand(c, generator=gen))
            with torch.no_grad():
                bn.weight.copy_(1.0 + 0.2 * torch.randn(c, generator=gen))
                bn.bias.copy_(0.2 * torch.randn(c, generator=gen))


def _inputs(batch: int, num_kpts: int, num_points: int, d_model: int, seed: int):
    """Keypoints near the cloud (as the detector produces them), non-negative features."""
    gen = torch.Generator().manual_seed(seed)
    points = 0.05 * torch.randn(batch, num_points, 3, generator=gen)
    pick = torch.randint(0, num_points, (batch, num_kpts), generator=gen)
    keypoints = torch.gather(points, 1, pick.unsqueeze(-1).expand(-1, -1, 3))
    keypoints = keypoints + 0.005 * torch.randn(batch, num_kpts, 3, generator=gen)
    point_feats = torch.relu(torch.randn(batch, num_points, d_model, generator=gen))
    kpt_feats = torch.relu(torch.randn(batch, num_kpts, d_model, generator=gen))
    return kpt_feats, keypoints, point_feats, points


# ----------------------------------------------------------------------------- naive twins


def naive_knn(query_xyz: np.ndarray, points: np.ndarray, k: int) -> np.ndarray:
    """Plain-loop kNN: sort the Euclidean distances of every query, keep the first k."""
    batch, num_kpts, _ = query_xyz.shape
    out = np.zeros((batch, num_kpts, k), dtype=np.int64)
    for b in range(batch):
        for m in range(num_kpts):
            dists = [math.dist(query_xyz[b, m], points[b, n]) for n in range(points.shape[1])]
            out[b, m] = sorted(range(len(dists)), key=lambda n: dists[n])[:k]
    return out


def _apply_seq_to_vector(seq: nn.Sequential, vec: np.ndarray) -> np.ndarray:
    """Run an eval-mode Linear/ReLU/BN Sequential on one feature vector, float64."""
    x = vec.astype(np.float64)
    for layer in seq:
        if isinstance(layer, nn.Linear):
            x = layer.weight.detach().double().numpy() @ x + layer.bias.detach().double().numpy()
        elif isinstance(layer, nn.ReLU):
            x = np.maximum(x, 0.0)
        elif isinstance(layer, ChannelsLastBatchNorm1d):
            mean = layer.running_mean.double().numpy()
            var = layer.running_var.double().numpy()
            x = (x - mean) / np.sqrt(var + layer.eps) * layer.weight.detach().double().numpy() + layer.bias.detach().double().numpy()
        else:
            raise TypeError(type(layer))
    return x


def _cos(a: np.ndarray, b: np.ndarray) -> float:
    return float(a @ b) / (max(np.linalg.norm(a), COSINE_EPS) * max(np.linalg.norm(b), COSINE_EPS))


def naive_gafa_block(block: GAFABlock, kpt_feats, keypoints, point_feats, points) -> np.ndarray:
    """Vector-by-vector reference of one eval-mode GAFA block."""
    kpt_feats, keypoints, point_feats, points = (t.double().numpy() for t in (kpt_feats, keypoints, point_feats, points))
    batch, num_kpts, _ = kpt_feats.shape
    knn = naive_knn(keypoints, points, block.k)
    out = np.zeros_like(kpt_feats)
    for b in range(batch):
        local = []
        for m in range(num_kpts):
            query = _apply_seq_to_vector(block.query_mlp, kpt_feats[b, m])
            nbr_feats = []
            for n in knn[b, m]:
                pos = _apply_seq_to_vector(block.nbr_pos_mlp, keypoints[b, m] - points[b, n])
                nbr_feats.append(_apply_seq_to_vector(block.nbr_feat_mlp, np.concatenate([point_feats[b, n], pos])))
            logits = np.array([_cos(query, f) / block.tau for f in nbr_feats])
            weights = np.exp(logits - logits.max())
            weights /= weights.sum()
            pooled = sum(w * f for w, f in zip(weights, nbr_feats))
            local.append(np.maximum(pooled + kpt_feats[b, m], 0.0))
        global_feat = sum(local) / num_kpts
        for m in range(num_kpts):
            pos = _apply_seq_to_vector(block.kpt_abs_pos_mlp, keypoints[b, m])
            rel = sum(_apply_seq_to_vector(block.kpt_rel_pos_mlp, keypoints[b, m] - keypoints[b, j]) for j in range(num_kpts))
            pos = pos + rel / num_kpts
            fused = _apply_seq_to_vector(block.fuse_mlp, np.concatenate([local[m], global_feat, pos]))
            feat = np.maximum(fused + local[m], 0.0)
            out[b, m] = np.maximum(feat + _apply_seq_to_vector(block.out_mlp, feat), 0.0)
    return out


# ----------------------------------------------------------------------------- kNN / gather


def test_knn_hand_made_cloud():
    # Ten points on the x axis at 0..9, a small y wobble to rule out ties.
    xs = torch.arange(10, dtype=torch.float32)
    points = torch.stack([xs, 0.01 * (xs % 2), torch.zeros(10)], dim=-1).unsqueeze(0)  # (1, 10, 3)
    queries = torch.tensor([[[2.2, 0.0, 0.0], [7.9, 0.0, 0.0], [-5.0, 0.0, 0.0]]])
    idx = _knn_indices(queries, points, 3)
    assert idx.dtype == torch.int64
    assert idx[0].tolist() == [[2, 3, 1], [8, 7, 9], [0, 1, 2]]


def test_knn_parity_with_naive_twin():
    torch.manual_seed(0)
    queries = torch.randn(2, 7, 3)
    points = torch.randn(2, 50, 3)
    got = _knn_indices(queries, points, 6).numpy()
    np.testing.assert_array_equal(got, naive_knn(queries.numpy(), points.numpy(), 6))


def test_gather_rows_parity_with_loops():
    torch.manual_seed(1)
    values = torch.randn(2, 11, 4)
    idx = torch.randint(0, 11, (2, 3, 5))
    got = _gather_rows(values, idx)
    assert got.shape == (2, 3, 5, 4)
    for b in range(2):
        for m in range(3):
            for j in range(5):
                assert torch.equal(got[b, m, j], values[b, idx[b, m, j]])


def test_channels_last_bn_equals_conv1d_bn():
    torch.manual_seed(2)
    linear, conv = nn.Linear(6, 5), nn.Conv1d(6, 5, 1)
    with torch.no_grad():
        conv.weight.copy_(linear.weight.unsqueeze(-1))
        conv.bias.copy_(linear.bias)
    bn_cl, bn_ref = ChannelsLastBatchNorm1d(5), nn.BatchNorm1d(5)
    x = torch.randn(3, 9, 6)  # (B, M, C_in)
    for mode in ("train", "eval"):
        bn_cl.train(mode == "train")
        bn_ref.train(mode == "train")
        ours = bn_cl(linear(x))
        ref = bn_ref(conv(x.transpose(1, 2))).transpose(1, 2)
        torch.testing.assert_close(ours, ref, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(bn_cl.running_mean, bn_ref.running_mean)
    assert set(bn_cl.state_dict()) == set(bn_ref.state_dict())


# ----------------------------------------------------------------------------- block


@pytest.mark.parametrize("tau", [5.0, 0.05])
def test_block_matches_naive_reference(tau):
    torch.manual_seed(3)
    block = GAFABlock(d_model=8, k=3, tau=tau, pos_hidden=4).eval()
    _randomise_bn_stats(block, seed=3)
    inputs = _inputs(batch=2, num_kpts=5, num_points=12, d_model=8, seed=3)
    with torch.no_grad():
        got = block(*inputs)
    np.testing.assert_allclose(got.numpy(), naive_gafa_block(block, *inputs), atol=1e-5)


def test_block_layout_follows_spec():
    block = GAFABlock()
    assert block.k == 16 and block.tau == 5.0
    widths = lambda seq: [(l.in_features, l.out_features) for l in seq if isinstance(l, nn.Linear)]
    assert widths(block.query_mlp) == [(256, 256), (256, 256)]
    assert widths(block.nbr_pos_mlp) == [(3, 64), (64, 256), (256, 256)]
    assert widths(block.nbr_feat_mlp) == [(512, 256), (256, 256)]
    assert widths(block.kpt_rel_pos_mlp) == [(3, 64), (64, 256), (256, 256)]
    assert widths(block.kpt_abs_pos_mlp) == [(3, 64), (64, 256), (256, 256)]
    assert widths(block.fuse_mlp) == [(768, 256), (256, 256)]
    assert widths(block.out_mlp) == [(256, 256), (256, 256)]
    kinds = lambda seq: [type(l).__name__ for l in seq]
    assert kinds(block.query_mlp) == ["Linear", "ChannelsLastBatchNorm1d", "ReLU", "Linear"]
    assert kinds(block.fuse_mlp) == ["Linear", "ChannelsLastBatchNorm1d", "ReLU"] * 2
    gafa = GeometricAwareFeatureAggregation()
    assert [b.k for b in gafa.blocks] == [16, 32]
    # Spec section 6.4 counts ~1.95 M trainable parameters for GAFA.
    assert sum(p.numel() for p in gafa.parameters()) == 1_945_088


def test_block_shapes_and_permutation_invariance():
    torch.manual_seed(4)
    block = GAFABlock(d_model=16, k=4, pos_hidden=8).eval()
    _randomise_bn_stats(block, seed=4)
    kpt_feats, keypoints, point_feats, points = _inputs(2, 6, 30, 16, seed=4)
    perm = torch.randperm(30)
    with torch.no_grad():
        out = block(kpt_feats, keypoints, point_feats, points)
        out_perm = block(kpt_feats, keypoints, point_feats[:, perm], points[:, perm])
    assert out.shape == (2, 6, 16)
    torch.testing.assert_close(out_perm, out, atol=1e-6, rtol=1e-5)
    assert (out >= 0).all()  # the block ends in a ReLU


def test_gafa_chains_blocks_on_same_raw_point_feats():
    torch.manual_seed(5)
    gafa = GeometricAwareFeatureAggregation(d_model=16, ks=(3, 5), pos_hidden=8).eval()
    _randomise_bn_stats(gafa, seed=5)
    kpt_feats, keypoints, point_feats, points = _inputs(2, 6, 30, 16, seed=5)
    with torch.no_grad():
        out = gafa(kpt_feats, keypoints, point_feats, points)
        first = gafa.blocks[0](kpt_feats, keypoints, point_feats, points)
        manual = gafa.blocks[1](first, keypoints, point_feats, points)
    torch.testing.assert_close(out, manual)
    assert [b.k for b in gafa.blocks] == [3, 5]


def test_gradients_reach_every_parameter_and_keypoints():
    torch.manual_seed(6)
    gafa = GeometricAwareFeatureAggregation(d_model=16, ks=(3, 5), pos_hidden=8).train()
    kpt_feats, keypoints, point_feats, points = _inputs(2, 6, 30, 16, seed=6)
    for t in (kpt_feats, keypoints, point_feats):
        t.requires_grad_(True)
    out = gafa(kpt_feats, keypoints, point_feats, points)
    (out * torch.randn_like(out)).sum().backward()
    for name, param in gafa.named_parameters():
        assert param.grad is not None, name
        assert torch.isfinite(param.grad).all(), name
        assert param.grad.abs().sum() > 0, name
    # Nothing is detached inside: detaching the keypoints is the caller's job.
    for t in (kpt_feats, keypoints, point_feats):
        assert t.grad is not None and t.grad.abs().sum() > 0


# ----------------------------------------------------------------------------- ONNX


def _export_and_check(module: nn.Module, inputs) -> None:
    names = ["kpt_feats", "keypoints", "point_feats", "points"]
    session = export_and_open(module, tuple(inputs), names, ["out_feats"])
    for batch in (1, 2):
        sliced = [t[:batch] for t in inputs]
        with torch.no_grad():
            ref = module(*sliced).numpy()
        (got,) = session.run(None, {n: t.numpy() for n, t in zip(names, sliced)})
        assert got.shape == ref.shape == (batch, 96, 256)
        np.testing.assert_allclose(got, ref, atol=1e-4)


def test_gafa_block_onnx_parity():
    torch.manual_seed(7)
    block = GAFABlock().eval()
    _randomise_bn_stats(block, seed=7)
    _export_and_check(block, _inputs(2, 96, 1024, 256, seed=7))


def test_gafa_onnx_parity():
    torch.manual_seed(8)
    gafa = GeometricAwareFeatureAggregation().eval()
    _randomise_bn_stats(gafa, seed=8)
    _export_and_check(gafa, _inputs(2, 96, 1024, 256, seed=8))


# ----------------------------------------------------------------------------- cosine as a MatMul


def _cosine_normalised_copies(query: torch.Tensor, nbr_feats: torch.Tensor) -> torch.Tensor:
    """The form GAFA had: normalised copies of both sides, broadcast product, sum (the twin)."""
    return (
        torch.nn.functional.normalize(query, dim=-1, eps=COSINE_EPS).unsqueeze(2)
        * torch.nn.functional.normalize(nbr_feats, dim=-1, eps=COSINE_EPS)
    ).sum(-1)


@pytest.mark.parametrize("d_model", [64, 256])
def test_cosine_to_neighbours_equals_normalised_copies(d_model):
    """Values and gradients (both inputs) of the MatMul form equal the F.normalize form's, including
    an all-zero query and all-zero neighbours (the eps clamp) and a near-zero one."""
    gen = torch.Generator().manual_seed(d_model)
    query = torch.randn(2, 96, d_model, generator=gen)
    nbr_feats = torch.relu(torch.randn(2, 96, 32, d_model, generator=gen))
    query[0, 3] = 0.0
    nbr_feats[1, 5, :4] = 0.0
    nbr_feats[1, 6, 0] = 1e-10
    upstream = torch.randn(2, 96, 32, generator=gen)
    results = []
    for cosine in (_cosine_to_neighbours, _cosine_normalised_copies):
        q, n = query.clone().requires_grad_(True), nbr_feats.clone().requires_grad_(True)
        out = cosine(q, n)
        (out * upstream).sum().backward()
        results.append((out.detach(), q.grad, n.grad))
    (out, query_grad, nbr_grad), (twin_out, twin_query_grad, twin_nbr_grad) = results
    for got, expected in ((out, twin_out), (query_grad, twin_query_grad), (nbr_grad, twin_nbr_grad)):
        assert torch.isfinite(got).all()
    torch.testing.assert_close(out, twin_out, atol=1e-5, rtol=0)
    torch.testing.assert_close(nbr_grad, twin_nbr_grad, atol=1e-5, rtol=1e-5)
    # At the zero query the clamp makes the gradient 1 / eps larger (about 1e8): its row is compared
    # relative to its own scale, the other rows as usual.
    regular = torch.ones(2, 96, dtype=torch.bool)
    regular[0, 3] = False
    torch.testing.assert_close(query_grad[regular], twin_query_grad[regular], atol=1e-5, rtol=1e-5)
    zero_row = twin_query_grad[0, 3]
    torch.testing.assert_close(query_grad[0, 3], zero_row, atol=1e-5 * float(zero_row.abs().max()), rtol=0)
    assert float(out[0, 3].abs().max()) == 0.0  # zero query: cosine 0, as F.normalize gives


# ----------------------------------------------------------------------------- restructured forms


def _neighbour_feats_plain(block: GAFABlock, point_feats, knn_idx, nbr_offsets):
    """The plain form (the twin): ``nbr_feat_mlp(cat([gathered point feats, nbr_pos_mlp(offsets)]))``."""
    gathered = _gather_rows(point_feats, knn_idx)
    return block.nbr_feat_mlp(torch.cat([gathered, block.nbr_pos_mlp(nbr_offsets)], dim=-1))


@pytest.mark.parametrize("dtype, tol", [(torch.float64, 1e-10), (torch.float32, 1e-5)])
def test_neighbour_feats_equal_plain_form(dtype, tol):
    """Values and (float64) gradients of the Gemm form of the neighbour MLPs equal the plain form's."""
    torch.manual_seed(12)
    block = GAFABlock(d_model=64, k=16, pos_hidden=16).to(dtype)
    kpt_feats, keypoints, point_feats, points = (t.to(dtype) for t in _inputs(2, 96, 1024, 64, seed=12))
    knn_idx = _knn_indices(keypoints, points, block.k)
    nbr_offsets = keypoints.unsqueeze(2) - _gather_rows(points, knn_idx)
    results = []
    for form in (GAFABlock._neighbour_feats, _neighbour_feats_plain):
        feats = point_feats.clone().requires_grad_(True)
        out = form(block, feats, knn_idx, nbr_offsets)
        block.zero_grad()
        (out * torch.linspace(-1, 1, out.shape[-1], dtype=dtype)).sum().backward()
        results.append((out.detach(), feats.grad, [p.grad.clone() for p in block.parameters() if p.grad is not None]))
    (out, feat_grad, grads), (twin_out, twin_feat_grad, twin_grads) = results
    assert out.shape == (2, 96, 16, 64) and torch.isfinite(out).all()
    torch.testing.assert_close(out, twin_out, atol=tol, rtol=0)
    if dtype == torch.float64:
        torch.testing.assert_close(feat_grad, twin_feat_grad, atol=1e-10, rtol=0)
        assert len(grads) == len(twin_grads) > 0
        for got, expected in zip(grads, twin_grads):
            torch.testing.assert_close(got, expected, atol=1e-9, rtol=1e-10)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_one_search_serves_every_k(dtype):
    """GAFA searches once for its largest k: the first k of those are each block's own k nearest."""
    _, keypoints, _, points = (t.to(dtype) for t in _inputs(2, 96, 1024, 8, seed=13))
    nearest = _knn_indices(keypoints, points, 32)
    for k in (1, 16, 32):
        assert torch.equal(nearest[..., :k], _knn_indices(keypoints, points, k))


def test_block_matches_naive_reference_float64():
    """The whole block in float64 against the vector-by-vector twin, to float64 rounding."""
    torch.manual_seed(14)
    block = GAFABlock(d_model=8, k=3, pos_hidden=4).eval()
    _randomise_bn_stats(block, seed=14)
    block = block.double()
    inputs = [t.double() for t in _inputs(batch=2, num_kpts=5, num_points=12, d_model=8, seed=14)]
    with torch.no_grad():
        got = block(*inputs)
    np.testing.assert_allclose(got.numpy(), naive_gafa_block(block, *inputs), atol=1e-10, rtol=0)


def test_gafa_equals_blocks_with_own_search_float64():
    torch.manual_seed(15)
    gafa = GeometricAwareFeatureAggregation(d_model=16, ks=(3, 5), pos_hidden=8).eval()
    _randomise_bn_stats(gafa, seed=15)
    gafa = gafa.double()
    kpt_feats, keypoints, point_feats, points = (t.double() for t in _inputs(2, 6, 30, 16, seed=15))
    with torch.no_grad():
        out = gafa(kpt_feats, keypoints, point_feats, points)
        manual = kpt_feats
        for block in gafa.blocks:
            manual = block(manual, keypoints, point_feats, points)
    torch.testing.assert_close(out, manual, atol=1e-12, rtol=0)
