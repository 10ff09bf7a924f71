"""Tests for mempose.model.keypoints (IAKD, AG-Pose spec section 4)."""

from __future__ import annotations

import inspect
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from onnx_helpers import export_and_open

from mempose.model.keypoints import (
    HEATMAP_EPS,
    AttnBlock,
    InstanceAdaptiveKeypointDetector,
    cosine_heatmap,
)

# A CPU-sized preset for the behavioural tests; ONNX tests use the AG-Pose sizes.
SMALL = dict(d_model=32, num_keypoints=8, num_blocks=2, num_heads=4, ffn_dim=48)


def _small_inputs(batch: int = 2, num_points: int = 64, d_model: int = 32, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    point_feats = torch.randn(batch, num_points, d_model, generator=gen)
    points = 0.05 * torch.randn(batch, num_points, 3, generator=gen)
    return point_feats, points


# ----------------------------------------------------------------------------- naive twins


def naive_cosine_heatmap(queries: np.ndarray, point_feats: np.ndarray, temperature: float, eps: float) -> np.ndarray:
    """Loop reference of cosine_heatmap in float64."""
    batch, num_kpts, _ = queries.shape
    num_points = point_feats.shape[1]
    out = np.zeros((batch, num_kpts, num_points))
    for b in range(batch):
        for m in range(num_kpts):
            q = queries[b, m].astype(np.float64)
            logits = np.zeros(num_points)
            for n in range(num_points):
                f = point_feats[b, n].astype(np.float64)
                logits[n] = float(q @ f) / (math.sqrt(q @ q) * math.sqrt(f @ f) + eps) / temperature
            logits -= logits.max()
            weights = np.exp(logits)
            out[b, m] = weights / weights.sum()
    return out


def _layer_norm(x: np.ndarray, norm: torch.nn.LayerNorm) -> np.ndarray:
    mean = x.mean(-1, keepdims=True)
    var = ((x - mean) ** 2).mean(-1, keepdims=True)
    return (x - mean) / np.sqrt(var + norm.eps) * norm.weight.detach().double().numpy() + norm.bias.detach().double().numpy()


def _naive_mha(query: np.ndarray, key_value: np.ndarray, mha: torch.nn.MultiheadAttention) -> np.ndarray:
    """Per-head loop multi-head attention for one sample: query (M, C), key_value (N, C)."""
    c = query.shape[-1]
    heads = mha.num_heads
    head_dim = c // heads
    w_in = mha.in_proj_weight.detach().double().numpy()
    b_in = mha.in_proj_bias.detach().double().numpy()
    q = query @ w_in[:c].T + b_in[:c]
    k = key_value @ w_in[c : 2 * c].T + b_in[c : 2 * c]
    v = key_value @ w_in[2 * c :].T + b_in[2 * c :]
    head_outs = []
    for h in range(heads):
        sl = slice(h * head_dim, (h + 1) * head_dim)
        scores = q[:, sl] @ k[:, sl].T / math.sqrt(head_dim)
        scores -= scores.max(-1, keepdims=True)
        attn = np.exp(scores)
        attn /= attn.sum(-1, keepdims=True)
        head_outs.append(attn @ v[:, sl])
    concat = np.concatenate(head_outs, axis=-1)
    return concat @ mha.out_proj.weight.detach().double().numpy().T + mha.out_proj.bias.detach().double().numpy()


def naive_attn_block(block: AttnBlock, queries: np.ndarray, point_feats: np.ndarray) -> np.ndarray:
    """Pre-LN cross-attn -> self-attn -> FFN, one sample at a time, float64."""
    lin1, lin2 = block.ffn[0], block.ffn[3]
    outs = []
    for b in range(queries.shape[0]):
        q = queries[b].astype(np.float64)
        f = point_feats[b].astype(np.float64)
        q = q + _naive_mha(_layer_norm(q, block.norm1), f, block.cross_attn)
        normed = _layer_norm(q, block.norm2)
        q = q + _naive_mha(normed, normed, block.self_attn)
        hidden = np.maximum(_layer_norm(q, block.norm3) @ lin1.weight.detach().double().numpy().T + lin1.bias.detach().double().numpy(), 0.0)
        q = q + hidden @ lin2.weight.detach().double().numpy().T + lin2.bias.detach().double().numpy()
        outs.append(q)
    return np.stack(outs)


# ----------------------------------------------------------------------------- heatmap


def test_cosine_heatmap_parity_with_naive_twin():
    torch.manual_seed(1)
    queries = torch.randn(2, 5, 16)
    point_feats = torch.randn(2, 33, 16)
    heatmap = cosine_heatmap(queries, point_feats, temperature=0.1)
    expected = naive_cosine_heatmap(queries.numpy(), point_feats.numpy(), 0.1, HEATMAP_EPS)
    np.testing.assert_allclose(heatmap.numpy(), expected, atol=1e-6)
    np.testing.assert_allclose(heatmap.sum(-1).numpy(), 1.0, atol=1e-6)
    assert (heatmap >= 0).all()


def test_cosine_heatmap_hand_made_case():
    # Query e0; point 2 equals the query, point 0 is a scaled copy (same cosine),
    # point 1 is orthogonal and point 3 is opposite.
    queries = torch.tensor([[[1.0, 0.0, 0.0]]])
    point_feats = torch.tensor([[[3.0, 0.0, 0.0], [0.0, 2.0, 0.0], [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]]])
    heatmap = cosine_heatmap(queries, point_feats, temperature=0.1)[0, 0]
    assert int(heatmap.argmax()) in (0, 2)
    assert torch.isclose(heatmap[0], heatmap[2], atol=1e-6)
    # Manual formula: cosines (1, 0, 1, -1), logits cos / 0.1.
    logits = torch.tensor([10.0, 0.0, 10.0, -10.0])
    np.testing.assert_allclose(heatmap.numpy(), torch.softmax(logits, 0).numpy(), rtol=1e-5, atol=1e-7)


def test_cosine_heatmap_temperature_scaling():
    queries = torch.tensor([[[1.0, 1.0]]])
    point_feats = torch.tensor([[[1.0, 0.0], [1.0, 1.0], [0.0, -1.0]]])
    cos = np.array([1 / math.sqrt(2), 1.0, -1 / math.sqrt(2)])
    for temperature in (0.1, 1.0, 5.0):
        expected = np.exp(cos / temperature) / np.exp(cos / temperature).sum()
        got = cosine_heatmap(queries, point_feats, temperature=temperature)[0, 0].numpy()
        np.testing.assert_allclose(got, expected, rtol=1e-5)
    # Lower temperature sharpens the distribution.
    sharp = cosine_heatmap(queries, point_feats, temperature=0.1)[0, 0]
    soft = cosine_heatmap(queries, point_feats, temperature=1.0)[0, 0]
    assert sharp.max() > soft.max()


def test_cosine_heatmap_eps_is_added_not_clamped():
    # A zero point feature gives cosine 0 / (0 + eps) = 0, not NaN.
    queries = torch.tensor([[[1.0, 0.0]]])
    point_feats = torch.tensor([[[0.0, 0.0], [1.0, 0.0]]])
    heatmap = cosine_heatmap(queries, point_feats, temperature=0.1)
    assert torch.isfinite(heatmap).all()
    expected = torch.softmax(torch.tensor([0.0, 1.0 / (1.0 + HEATMAP_EPS) / 0.1]), 0)
    np.testing.assert_allclose(heatmap[0, 0].numpy(), expected.numpy(), rtol=1e-6)
    # Tiny norms: |q||f| = 1e-8, so an added eps gives cos = 1e-8 / 1.1e-7 = 1/11,
    # whereas a clamp at eps would give 0.1.
    tiny = 1e-4
    queries = torch.tensor([[[tiny, 0.0]]])
    point_feats = torch.tensor([[[tiny, 0.0], [0.0, 1.0]]])  # cosines (1/11, 0)
    heatmap = cosine_heatmap(queries, point_feats, temperature=0.1)[0, 0]
    cos_added = tiny * tiny / (tiny * tiny + HEATMAP_EPS)
    expected = torch.softmax(torch.tensor([cos_added / 0.1, 0.0]), 0)
    np.testing.assert_allclose(heatmap.numpy(), expected.numpy(), rtol=1e-4)


# ----------------------------------------------------------------------------- AttnBlock


def test_attn_block_matches_naive_reference():
    torch.manual_seed(2)
    block = AttnBlock(d_model=16, num_heads=4, ffn_dim=24).eval()
    # Non-trivial LayerNorm affine so that the LN placement is actually tested.
    for norm in (block.norm1, block.norm2, block.norm3):
        torch.nn.init.normal_(norm.weight, 1.0, 0.3)
        torch.nn.init.normal_(norm.bias, 0.0, 0.3)
    queries = torch.randn(2, 6, 16)
    point_feats = 3.0 * torch.randn(2, 20, 16) + 1.0  # un-normalised: keys must not get LN
    with torch.no_grad():
        out = block(queries, point_feats)
    expected = naive_attn_block(block, queries.numpy(), point_feats.numpy())
    np.testing.assert_allclose(out.numpy(), expected, atol=1e-5)
    assert out.shape == queries.shape


# ----------------------------------------------------------------------------- detector


def test_detector_shapes_and_heatmap_rows():
    torch.manual_seed(3)
    model = InstanceAdaptiveKeypointDetector(**SMALL).eval()
    point_feats, points = _small_inputs()
    keypoints, kpt_feats, heatmap = model(point_feats, points)
    assert keypoints.shape == (2, 8, 3)
    assert kpt_feats.shape == (2, 8, 32)
    assert heatmap.shape == (2, 8, 64)
    np.testing.assert_allclose(heatmap.sum(-1).detach().numpy(), 1.0, atol=1e-6)
    assert (heatmap >= 0).all()


def test_detector_keypoints_are_heatmap_weighted_means():
    torch.manual_seed(4)
    model = InstanceAdaptiveKeypointDetector(**SMALL).eval()
    point_feats, points = _small_inputs(seed=4)
    with torch.no_grad():
        keypoints, kpt_feats, heatmap = model(point_feats, points)
    h = heatmap.double().numpy()
    p = points.double().numpy()
    f = point_feats.double().numpy()
    exp_kpts = np.zeros((2, 8, 3))
    exp_feats = np.zeros((2, 8, 32))
    for b in range(2):
        for m in range(8):
            for n in range(64):
                exp_kpts[b, m] += h[b, m, n] * p[b, n]
                exp_feats[b, m] += h[b, m, n] * f[b, n]
    np.testing.assert_allclose(keypoints.numpy(), exp_kpts, atol=1e-6)
    np.testing.assert_allclose(kpt_feats.numpy(), exp_feats, atol=1e-5)


def test_detector_keypoints_inside_convex_hull():
    torch.manual_seed(5)
    model = InstanceAdaptiveKeypointDetector(**SMALL).eval()
    point_feats, points = _small_inputs(seed=5)
    with torch.no_grad():
        keypoints, _, _ = model(point_feats, points)
    # Support-function test: for every direction u, u.k <= max_n u.p_n and >= min_n u.p_n.
    directions = torch.nn.functional.normalize(torch.randn(200, 3), dim=-1)
    kpt_proj = keypoints @ directions.T  # (B, M, D)
    pts_proj = points @ directions.T  # (B, N, D)
    assert (kpt_proj <= pts_proj.max(dim=1, keepdim=True).values + 1e-6).all()
    assert (kpt_proj >= pts_proj.min(dim=1, keepdim=True).values - 1e-6).all()


def test_detector_queries_shared_by_categories():
    model = InstanceAdaptiveKeypointDetector(**SMALL)
    # One (M, C) parameter, no category input anywhere.
    assert tuple(model.kpt_queries.shape) == (8, 32)
    assert list(inspect.signature(model.forward).parameters) == ["point_feats", "points"]
    # xavier_normal: std = sqrt(2 / (fan_in + fan_out)) on a (96, 256) matrix.
    torch.manual_seed(6)
    full = InstanceAdaptiveKeypointDetector()
    std = full.kpt_queries.detach().std().item()
    assert abs(std - math.sqrt(2.0 / (96 + 256))) < 0.01
    # Spec section 6.4 counts ~2.66 M trainable parameters for the IAKD.
    assert sum(p.numel() for p in full.parameters()) == 2_662_400
    # Every sample starts from the same queries: a batch equals its samples run alone.
    model.eval()
    point_feats, points = _small_inputs(batch=3, seed=6)
    with torch.no_grad():
        batched = model(point_feats, points)
        for b in range(3):
            alone = model(point_feats[b : b + 1], points[b : b + 1])
            for got, ref in zip(batched, alone):
                np.testing.assert_allclose(got[b : b + 1].numpy(), ref.numpy(), atol=1e-6)


def test_detector_permutation_invariance():
    torch.manual_seed(7)
    model = InstanceAdaptiveKeypointDetector(**SMALL).eval()
    point_feats, points = _small_inputs(seed=7)
    perm = torch.randperm(points.shape[1])
    with torch.no_grad():
        kpts, feats, heat = model(point_feats, points)
        kpts_p, feats_p, heat_p = model(point_feats[:, perm], points[:, perm])
    np.testing.assert_allclose(kpts_p.numpy(), kpts.numpy(), atol=1e-6)
    np.testing.assert_allclose(feats_p.numpy(), feats.numpy(), atol=1e-5)
    np.testing.assert_allclose(heat_p.numpy(), heat[:, :, perm].numpy(), atol=1e-6)


def test_detector_gradients_reach_every_parameter():
    torch.manual_seed(8)
    model = InstanceAdaptiveKeypointDetector(**SMALL).train()
    point_feats, points = _small_inputs(seed=8)
    point_feats.requires_grad_(True)
    keypoints, kpt_feats, heatmap = model(point_feats, points)
    target = torch.randn_like(kpt_feats)
    loss = keypoints.square().sum() + (kpt_feats * target).sum() + heatmap.square().sum()
    loss.backward()
    for name, param in model.named_parameters():
        assert param.grad is not None, name
        assert torch.isfinite(param.grad).all(), name
        assert param.grad.abs().sum() > 0, name
    assert point_feats.grad is not None and point_feats.grad.abs().sum() > 0


# ----------------------------------------------------------------------------- ONNX


def _realistic_point_feats(batch: int, num_points: int, d_model: int, gen: torch.Generator) -> torch.Tensor:
    # Post-ReLU-like, correlated features so that the heatmap is far from uniform.
    base = torch.randn(batch, 1, d_model, generator=gen)
    return torch.relu(base + torch.randn(batch, num_points, d_model, generator=gen))


def test_attn_block_onnx_parity():
    torch.manual_seed(9)
    block = AttnBlock().eval()
    gen = torch.Generator().manual_seed(9)
    queries = torch.randn(2, 96, 256, generator=gen)
    point_feats = _realistic_point_feats(2, 1024, 256, gen)
    session = export_and_open(block, (queries, point_feats), ["queries", "point_feats"], ["refined"])
    for batch in (1, 2):
        with torch.no_grad():
            ref = block(queries[:batch], point_feats[:batch]).numpy()
        (got,) = session.run(None, {"queries": queries[:batch].numpy(), "point_feats": point_feats[:batch].numpy()})
        assert got.shape == ref.shape
        np.testing.assert_allclose(got, ref, atol=1e-4)


def test_detector_onnx_parity():
    torch.manual_seed(10)
    model = InstanceAdaptiveKeypointDetector().eval()
    gen = torch.Generator().manual_seed(10)
    point_feats = _realistic_point_feats(2, 1024, 256, gen)
    points = 0.05 * torch.randn(2, 1024, 3, generator=gen)
    outputs = ["keypoints", "kpt_feats", "heatmap"]
    session = export_and_open(model, (point_feats, points), ["point_feats", "points"], outputs)
    for batch in (1, 2):
        with torch.no_grad():
            refs = model(point_feats[:batch], points[:batch])
        gots = session.run(None, {"point_feats": point_feats[:batch].numpy(), "points": points[:batch].numpy()})
        for name, got, ref in zip(outputs, gots, refs):
            assert got.shape == tuple(ref.shape), name
            np.testing.assert_allclose(got, ref.numpy(), atol=1e-4, err_msg=name)


# ----------------------------------------------------------------------------- restructured forms


def _cosine_heatmap_outer_norms(queries, point_feats, temperature, eps):
    """The form cosine_heatmap had (the twin): outer product of the norms, + eps, two divisions."""
    query_norm = torch.linalg.vector_norm(queries, dim=-1, keepdim=True)
    point_norm = torch.linalg.vector_norm(point_feats, dim=-1, keepdim=True)
    dots = torch.matmul(queries, point_feats.transpose(1, 2))
    cosine = dots / (torch.matmul(query_norm, point_norm.transpose(1, 2)) + eps)
    return torch.softmax(cosine / temperature, dim=-1)


@pytest.mark.parametrize("dtype, tol", [(torch.float64, 1e-10), (torch.float32, 1e-5)])
def test_cosine_heatmap_equals_outer_norm_form(dtype, tol):
    """Values and (float64) gradients; with a zero point feature and a zero query (eps only)."""
    gen = torch.Generator().manual_seed(11)
    queries = torch.randn(2, 96, 64, generator=gen, dtype=dtype)
    point_feats = _realistic_point_feats(2, 1024, 64, gen).to(dtype)
    point_feats[0, 7] = 0.0
    queries[1, 3] = 0.0
    results = []
    for form in (cosine_heatmap, _cosine_heatmap_outer_norms):
        q, f = queries.clone().requires_grad_(True), point_feats.clone().requires_grad_(True)
        out = form(q, f, 0.1, HEATMAP_EPS)
        (out * torch.linspace(-1, 1, out.shape[-1], dtype=dtype)).sum().backward()
        results.append((out.detach(), q.grad, f.grad))
    (out, q_grad, f_grad), (twin_out, twin_q_grad, twin_f_grad) = results
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out, twin_out, atol=tol, rtol=0)
    if dtype == torch.float64:
        torch.testing.assert_close(q_grad, twin_q_grad, atol=1e-10, rtol=1e-10)
        torch.testing.assert_close(f_grad, twin_f_grad, atol=1e-10, rtol=1e-10)


def _cross_attend_split_kv(block: AttnBlock, normed, point_feats_t):
    """The form AttnBlock._cross_attend had (the twin): one (B, 2C, N) key/value product with both
    biases, a Split, the 1 / sqrt(d) scale on the scores, the value bias on every value."""
    mha = block.cross_attn
    batch, num_queries, width = normed.shape
    heads = mha.num_heads
    head_dim = width // heads
    weight, bias = mha.in_proj_weight, mha.in_proj_bias
    query = F.linear(normed, weight[:width], bias[:width])
    query = query.reshape(batch, num_queries, heads, head_dim).transpose(1, 2)
    key_value_t = torch.matmul(weight[width:], point_feats_t) + bias[width:].unsqueeze(-1)
    key_t, value_t = key_value_t.reshape(batch, 2, heads, head_dim, -1).unbind(1)
    scores = torch.matmul(query, key_t) * head_dim**-0.5
    attn = F.dropout(torch.softmax(scores, dim=-1), p=mha.dropout, training=block.training)
    mixed = torch.matmul(attn, value_t.transpose(-1, -2))
    return mha.out_proj(mixed.transpose(1, 2).reshape(batch, num_queries, width))


@pytest.mark.parametrize("dtype, tol", [(torch.float64, 1e-10), (torch.float32, 1e-5)])
@pytest.mark.parametrize("d_model, dropout", [(64, 0.0), (256, 0.0), (64, 0.3)])
def test_cross_attend_equals_split_kv_form(dtype, tol, d_model, dropout):
    """Random in-projection biases (the key bias is left out, the value bias moved after the
    attention), in eval mode and in training with attention dropout (same RNG state, same mask);
    float64 also compares the gradients of every parameter and of both inputs. The eval form is also
    ``nn.MultiheadAttention`` itself."""
    torch.manual_seed(d_model)
    block = AttnBlock(d_model=d_model, num_heads=4, ffn_dim=d_model, dropout=dropout).to(dtype)
    block.train(dropout > 0)
    with torch.no_grad():
        block.cross_attn.in_proj_bias.normal_(0.0, 0.5)
    gen = torch.Generator().manual_seed(d_model)
    normed = torch.randn(2, 96, d_model, generator=gen, dtype=dtype)
    point_feats = _realistic_point_feats(2, 1024, d_model, gen).to(dtype)
    results = []
    for form in (AttnBlock._cross_attend, _cross_attend_split_kv):
        torch.manual_seed(99)  # the same dropout mask for both forms
        q, f = normed.clone().requires_grad_(True), point_feats.clone().requires_grad_(True)
        block.zero_grad()
        out = form(block, q, f.transpose(1, 2))
        (out * torch.linspace(-1, 1, d_model, dtype=dtype)).sum().backward()
        results.append((out.detach(), q.grad, f.grad, {n: p.grad.clone() for n, p in block.named_parameters()
                                                       if p.grad is not None}))
    (out, q_grad, f_grad, grads), (twin_out, twin_q_grad, twin_f_grad, twin_grads) = results
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out, twin_out, atol=tol, rtol=0)
    if not block.training:
        with torch.no_grad():
            reference, _ = block.cross_attn(normed, point_feats, point_feats, need_weights=False)
        torch.testing.assert_close(out, reference, atol=tol, rtol=0)
    if dtype == torch.float64:
        torch.testing.assert_close(q_grad, twin_q_grad, atol=1e-10, rtol=1e-10)
        torch.testing.assert_close(f_grad, twin_f_grad, atol=1e-10, rtol=1e-10)
        assert set(grads) == set(twin_grads) == {"cross_attn.in_proj_weight", "cross_attn.in_proj_bias",
                                                 "cross_attn.out_proj.weight", "cross_attn.out_proj.bias"}
        width = d_model
        for name in grads:
            got, expected = grads[name], twin_grads[name]
            if name == "cross_attn.in_proj_bias":
                # The key bias has no effect on the output: its gradient is 0 here, rounding noise there.
                assert float(got[width:2 * width].abs().max()) == 0.0
                assert float(expected[width:2 * width].abs().max()) < 1e-10
                got, expected = got[[*range(width), *range(2 * width, 3 * width)]], expected[
                    [*range(width), *range(2 * width, 3 * width)]]
            torch.testing.assert_close(got, expected, atol=1e-9, rtol=1e-9, msg=name)
