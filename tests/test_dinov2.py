"""DINOv2 ViT-S/14: layout, loading, numerics against a NumPy reference, baking and ONNX export.

The reference below is written from dinov2_compat.md alone (float64 NumPy, explicit per-head
softmax attention, explicit LayerNorm, erf GELU, a Keys-kernel bicubic resize with the scale-factor
coordinate mapping); it shares no code with mempose.model.dinov2.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from onnx_helpers import export_onnx
from torch import nn

from mempose.model.dinov2 import (
    DINOV2_VITS14_NUM_PARAMS,
    DINOV2_VITS14_NUM_TENSORS,
    DinoV2LoadError,
    DinoVisionTransformer,
    load_dinov2_vits14,
    make_synthetic_dinov2_state_dict,
)
from mempose.runtime.ort_env import open_session

TOL = 1e-4  # dinov2_compat.md section 4: honest float32 differences stay below ~6e-6


def _official_layout() -> list[tuple[str, tuple[int, ...]]]:
    """dinov2_compat.md section 2, written out: (name, shape) in state-dict order."""
    layout = [
        ("cls_token", (1, 1, 384)),
        ("pos_embed", (1, 1370, 384)),
        ("mask_token", (1, 384)),
        ("patch_embed.proj.weight", (384, 3, 14, 14)),
        ("patch_embed.proj.bias", (384,)),
    ]
    for i in range(12):
        p = f"blocks.{i}."
        layout += [
            (p + "norm1.weight", (384,)),
            (p + "norm1.bias", (384,)),
            (p + "attn.qkv.weight", (1152, 384)),
            (p + "attn.qkv.bias", (1152,)),
            (p + "attn.proj.weight", (384, 384)),
            (p + "attn.proj.bias", (384,)),
            (p + "ls1.gamma", (384,)),
            (p + "norm2.weight", (384,)),
            (p + "norm2.bias", (384,)),
            (p + "mlp.fc1.weight", (1536, 384)),
            (p + "mlp.fc1.bias", (1536,)),
            (p + "mlp.fc2.weight", (384, 1536)),
            (p + "mlp.fc2.bias", (384,)),
            (p + "ls2.gamma", (384,)),
        ]
    layout += [("norm.weight", (384,)), ("norm.bias", (384,))]
    return layout


# ------------------------------------------------------------------ NumPy reference
_ERF_P = 0.3275911  # Abramowitz & Stegun 7.1.26, |error| < 1.5e-7
_ERF_COEFFS = (0.254829592, -0.284496736, 1.421413741, -1.453152027, 1.061405429)


def np_erf(x: np.ndarray) -> np.ndarray:
    ax = np.abs(x)
    t = 1.0 / (1.0 + _ERF_P * ax)
    a1, a2, a3, a4, a5 = _ERF_COEFFS
    poly = t * (a1 + t * (a2 + t * (a3 + t * (a4 + t * a5))))
    return np.sign(x) * (1.0 - poly * np.exp(-ax * ax))


def keys_weight(dist: float, a: float = -0.75) -> float:
    dist = abs(dist)
    if dist <= 1.0:
        return (a + 2.0) * dist**3 - (a + 3.0) * dist**2 + 1.0
    if dist < 2.0:
        return a * dist**3 - 5.0 * a * dist**2 + 8.0 * a * dist - 4.0 * a
    return 0.0


def cubic_resize_matrix(src_len: int, dst_len: int, src_per_dst: float) -> np.ndarray:
    """(dst_len, src_len) matrix: output d reads x = (d + 0.5) * src_per_dst - 0.5, 4 clamped taps."""
    mat = np.zeros((dst_len, src_len))
    for d in range(dst_len):
        x = (d + 0.5) * src_per_dst - 0.5
        base = math.floor(x)
        frac = x - base
        for k in (-1, 0, 1, 2):
            mat[d, min(max(base + k, 0), src_len - 1)] += keys_weight(frac - k)
    return mat


def ref_pos_embed(pos: np.ndarray, grid_h: int, grid_w: int, by_size: bool = False) -> np.ndarray:
    """(1, 1 + G*G, C) -> (1, 1 + grid_h*grid_w, C), separable bicubic, rows follow grid_h."""
    side = int(round(math.sqrt(pos.shape[1] - 1)))
    grid = pos[0, 1:].reshape(side, side, -1)
    if by_size:
        rows_per, cols_per = side / grid_h, side / grid_w
    else:
        rows_per, cols_per = side / (grid_h + 0.1), side / (grid_w + 0.1)
    out = np.einsum("ri,ijc->rjc", cubic_resize_matrix(side, grid_h, rows_per), grid)
    out = np.einsum("sj,rjc->rsc", cubic_resize_matrix(side, grid_w, cols_per), out)
    return np.concatenate([pos[:, :1], out.reshape(1, grid_h * grid_w, -1)], axis=1)


def ref_layer_norm(x: np.ndarray, weight: np.ndarray, bias: np.ndarray, eps: float) -> np.ndarray:
    mean = x.mean(-1, keepdims=True)
    var = ((x - mean) ** 2).mean(-1, keepdims=True)
    return (x - mean) / np.sqrt(var + eps) * weight + bias


def ref_gelu(x: np.ndarray, kind: str) -> np.ndarray:
    if kind == "erf":
        return 0.5 * x * (1.0 + np_erf(x / math.sqrt(2.0)))
    return 0.5 * x * (1.0 + np.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x**3)))


def ref_forward(
    state_dict: dict,
    images: torch.Tensor,
    gelu: str = "erf",
    resize_by_size: bool = False,
    eps: float = 1e-6,
    swap_hw: bool = False,
    use_shortcut: bool = True,
    num_heads: int = 6,
    patch: int = 14,
) -> tuple[np.ndarray, np.ndarray]:
    """Returns (prenorm tokens, normed tokens), each (B, 1 + P, C) float64. The keyword switches
    reproduce known mistakes so that the tests can show they would be caught."""
    sd = {k: v.detach().double().numpy() for k, v in state_dict.items()}
    img = images.double().numpy()
    batch, _, height, width = img.shape
    grid_h, grid_w = height // patch, width // patch
    dim = sd["cls_token"].shape[-1]
    head_dim = dim // num_heads
    # Patch embedding as a matmul over (c, kh, kw)-flattened patches, grid row-major.
    patches = img.reshape(batch, 3, grid_h, patch, grid_w, patch).transpose(0, 2, 4, 1, 3, 5)
    patches = patches.reshape(batch, grid_h * grid_w, 3 * patch * patch)
    tokens = patches @ sd["patch_embed.proj.weight"].reshape(dim, -1).T + sd["patch_embed.proj.bias"]
    x = np.concatenate([np.broadcast_to(sd["cls_token"], (batch, 1, dim)), tokens], axis=1)
    side = int(round(math.sqrt(sd["pos_embed"].shape[1] - 1)))
    if use_shortcut and grid_h == side and grid_w == side:
        pos = sd["pos_embed"]
    elif swap_hw:  # a (grid_w, grid_h) grid added to (grid_h, grid_w) tokens
        pos = ref_pos_embed(sd["pos_embed"], grid_w, grid_h, resize_by_size)
    else:
        pos = ref_pos_embed(sd["pos_embed"], grid_h, grid_w, resize_by_size)
    x = x + pos
    depth = len({k.split(".")[1] for k in sd if k.startswith("blocks.")})
    for i in range(depth):
        w = {k[len(f"blocks.{i}.") :]: v for k, v in sd.items() if k.startswith(f"blocks.{i}.")}
        h = ref_layer_norm(x, w["norm1.weight"], w["norm1.bias"], eps)
        qkv = h @ w["attn.qkv.weight"].T + w["attn.qkv.bias"]
        heads_out = np.zeros_like(h)
        for head in range(num_heads):
            lo, hi = head * head_dim, (head + 1) * head_dim
            q, k, v = qkv[..., lo:hi], qkv[..., dim + lo : dim + hi], qkv[..., 2 * dim + lo : 2 * dim + hi]
            logits = q @ k.transpose(0, 2, 1) / math.sqrt(head_dim)
            logits = np.exp(logits - logits.max(-1, keepdims=True))
            heads_out[..., lo:hi] = (logits / logits.sum(-1, keepdims=True)) @ v
        x = x + w["ls1.gamma"] * (heads_out @ w["attn.proj.weight"].T + w["attn.proj.bias"])
        h = ref_layer_norm(x, w["norm2.weight"], w["norm2.bias"], eps)
        hidden = ref_gelu(h @ w["mlp.fc1.weight"].T + w["mlp.fc1.bias"], gelu)
        x = x + w["ls2.gamma"] * (hidden @ w["mlp.fc2.weight"].T + w["mlp.fc2.bias"])
    return x, ref_layer_norm(x, sd["norm.weight"], sd["norm.bias"], eps)


# ------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def synthetic_sd() -> dict:
    return make_synthetic_dinov2_state_dict(seed=0)


@pytest.fixture(scope="module")
def model(synthetic_sd) -> DinoVisionTransformer:
    net = DinoVisionTransformer()
    net.load_state_dict(synthetic_sd)
    return net.eval()


def _images(batch: int, height: int, width: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(batch, 3, height, width, generator=gen)


def _torch_tokens(net: nn.Module, images: torch.Tensor) -> tuple[np.ndarray, np.ndarray, dict]:
    with torch.no_grad():
        out = net.forward_features(images)
    normed = torch.cat([out["x_norm_clstoken"][:, None], out["x_norm_patchtokens"]], dim=1)
    return out["x_prenorm"].double().numpy(), normed.double().numpy(), out


@pytest.fixture(scope="module")
def run_224(model):
    images = _images(1, 224, 224)
    prenorm, normed, out = _torch_tokens(model, images)
    return images, prenorm, normed, out


@pytest.fixture(scope="module")
def small_sd() -> dict:
    return make_synthetic_dinov2_state_dict(seed=3, depth=2)


@pytest.fixture(scope="module")
def small_model(small_sd) -> DinoVisionTransformer:
    # Two blocks: every block runs the same code, and the 12-block arithmetic is checked at 224.
    net = DinoVisionTransformer(depth=2)
    net.load_state_dict(small_sd)
    return net.eval()


@pytest.fixture(scope="module")
def run_224x308(small_model):
    images = _images(1, 224, 308, seed=1)
    prenorm, normed, out = _torch_tokens(small_model, images)
    return images, prenorm, normed, out


@pytest.fixture(scope="module")
def run_small_224(small_model):
    images = _images(1, 224, 224, seed=4)
    return images, *_torch_tokens(small_model, images)


# ------------------------------------------------------------------ layout
def test_state_dict_layout_matches_official():
    with torch.device("meta"):
        net = DinoVisionTransformer()
    got = [(k, tuple(v.shape)) for k, v in net.state_dict().items()]
    assert got == _official_layout()
    assert len(got) == DINOV2_VITS14_NUM_TENSORS == 175
    assert sum(p.numel() for p in net.parameters()) == DINOV2_VITS14_NUM_PARAMS == 22_056_576
    assert len(list(net.buffers())) == 0


def test_synthetic_state_dict_is_deterministic_and_scaled(synthetic_sd):
    assert [(k, tuple(v.shape)) for k, v in synthetic_sd.items()] == _official_layout()
    again = make_synthetic_dinov2_state_dict(seed=0, depth=1)
    other = make_synthetic_dinov2_state_dict(seed=1, depth=1)
    # Same seed, same stream: a depth-1 layout is a prefix of the full one up to blocks.0.
    for key in ("cls_token", "pos_embed", "patch_embed.proj.weight", "blocks.0.mlp.fc2.weight"):
        assert torch.equal(synthetic_sd[key], again[key])
    assert all(torch.equal(again[k], make_synthetic_dinov2_state_dict(seed=0, depth=1)[k]) for k in again)
    assert not torch.equal(again["blocks.0.attn.qkv.weight"], other["blocks.0.attn.qkv.weight"])
    assert abs(synthetic_sd["blocks.3.mlp.fc1.weight"].std().item() - 0.02) < 1e-3
    assert abs(synthetic_sd["blocks.3.norm2.weight"].mean().item() - 1.0) < 1e-2
    assert abs(synthetic_sd["blocks.3.ls1.gamma"].mean().item() - 0.1) < 1e-2
    assert abs(synthetic_sd["norm.bias"].mean().item()) < 1e-2
    small = make_synthetic_dinov2_state_dict(seed=0, depth=2)
    assert len(small) == 5 + 2 * 14 + 2


# ------------------------------------------------------------------ loading
def test_load_real_file_strict_and_frozen(tmp_path, synthetic_sd):
    path = tmp_path / "dinov2_vits14_pretrain.pth"
    torch.save(synthetic_sd, path)
    net = load_dinov2_vits14(path)
    assert not net.training
    assert all(not p.requires_grad for p in net.parameters())
    loaded = net.state_dict()
    assert all(torch.equal(loaded[k], synthetic_sd[k]) for k in synthetic_sd)


def test_load_without_path_is_random_frozen_eval():
    torch.manual_seed(0)
    net = load_dinov2_vits14()
    assert not net.training and all(not p.requires_grad for p in net.parameters())
    assert [(k, tuple(v.shape)) for k, v in net.state_dict().items()] == _official_layout()
    std = net.blocks[0].attn.qkv.weight.std().item()
    assert 0.015 < std < 0.025
    assert torch.all(net.blocks[0].ls1.gamma == 1.0)


def _save(tmp_path, name, obj):
    path = tmp_path / name
    torch.save(obj, path)
    return path


def test_load_errors_name_file_and_problem(tmp_path, synthetic_sd):
    missing = dict(synthetic_sd)
    del missing["blocks.5.attn.qkv.bias"]
    path = _save(tmp_path, "missing.pth", missing)
    with pytest.raises(DinoV2LoadError, match="missing keys") as err:
        load_dinov2_vits14(path)
    assert "missing.pth" in str(err.value) and "blocks.5.attn.qkv.bias" in str(err.value)

    extra = dict(synthetic_sd, **{"register_tokens": torch.zeros(1, 4, 384)})
    path = _save(tmp_path, "extra.pth", extra)
    with pytest.raises(DinoV2LoadError, match="unexpected keys") as err:
        load_dinov2_vits14(path)
    assert "extra.pth" in str(err.value) and "register_tokens" in str(err.value)

    wrong = dict(synthetic_sd, **{"pos_embed": torch.zeros(1, 257, 384)})
    path = _save(tmp_path, "wrong_shape.pth", wrong)
    with pytest.raises(DinoV2LoadError, match="shape mismatches") as err:
        load_dinov2_vits14(path)
    msg = str(err.value)
    assert "wrong_shape.pth" in msg and "pos_embed" in msg and "(1, 257, 384)" in msg and "(1, 1370, 384)" in msg

    path = _save(tmp_path, "wrapped.pth", {"teacher": synthetic_sd})
    with pytest.raises(DinoV2LoadError, match="'teacher'"):
        load_dinov2_vits14(path)

    path = _save(tmp_path, "a_list.pth", [torch.zeros(3)])
    with pytest.raises(DinoV2LoadError, match="expected a dict") as err:
        load_dinov2_vits14(path)
    assert "a_list.pth" in str(err.value) and "list" in str(err.value)

    corrupt = tmp_path / "corrupt.pth"
    corrupt.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(DinoV2LoadError, match="not a readable torch checkpoint") as err:
        load_dinov2_vits14(corrupt)
    assert "corrupt.pth" in str(err.value)

    with pytest.raises(DinoV2LoadError, match="no such file") as err:
        load_dinov2_vits14(str(tmp_path / "absent.pth"))
    assert "absent.pth" in str(err.value)
    assert issubclass(DinoV2LoadError, ValueError)


# ------------------------------------------------------------------ reference sanity
def test_reference_building_blocks():
    xs = np.linspace(-6.0, 6.0, 1201)
    assert np.max(np.abs(np_erf(xs) - np.array([math.erf(v) for v in xs]))) < 2e-7
    # Keys weights sum to one, so a constant grid resizes to the same constant.
    mat = cubic_resize_matrix(37, 16, 37 / 16.1)
    np.testing.assert_allclose(mat.sum(1), 1.0, atol=1e-12)
    # With a = -0.5 (Keys' third-order choice) the four taps reproduce a ramp exactly; a = -0.75
    # (PyTorch's) does not, which is why the two must not be mixed up.
    for frac in (0.1, 0.37, 0.8):
        taps = [(k, keys_weight(frac - k, a=-0.5)) for k in (-1, 0, 1, 2)]
        assert abs(sum(w * k for k, w in taps) - frac) < 1e-12
    assert abs(sum(keys_weight(0.37 - k) * k for k in (-1, 0, 1, 2)) - 0.37) > 1e-3
    # Hand values of the a = -0.75 kernel: W(0) = 1, W(1) = 0, W(0.5) = 0.59375, W(1.5) = -0.09375.
    assert [keys_weight(d) for d in (0.0, 1.0, 0.5, 1.5, 2.0)] == [1.0, 0.0, 0.59375, -0.09375, 0.0]


@pytest.mark.parametrize("grid_hw", [(16, 16), (16, 22), (5, 9), (40, 37)])
def test_pos_embed_resize_matches_numpy_keys_kernel(model, grid_hw):
    got = model.interpolate_pos_embed(*grid_hw).detach().double().numpy()
    want = ref_pos_embed(model.pos_embed.detach().double().numpy(), *grid_hw)
    assert got.shape == (1, 1 + grid_hw[0] * grid_hw[1], 384)
    np.testing.assert_allclose(got, want, atol=1e-6, rtol=0)
    wrong = ref_pos_embed(model.pos_embed.detach().double().numpy(), *grid_hw, by_size=True)
    assert np.abs(got - wrong).max() > 1e-3


def test_pos_embed_shortcut_at_37x37(model):
    assert torch.equal(model.interpolate_pos_embed(37, 37), model.pos_embed)
    resampled = ref_pos_embed(model.pos_embed.detach().double().numpy(), 37, 37)
    assert np.abs(resampled - model.pos_embed.detach().numpy()).max() > 1e-3


# ------------------------------------------------------------------ forward parity
def test_forward_parity_224(model, synthetic_sd, run_224):
    images, prenorm, normed, out = run_224
    ref_prenorm, ref_normed = ref_forward(synthetic_sd, images)
    assert out["x_norm_clstoken"].shape == (1, 384)
    assert out["x_norm_regtokens"].shape == (1, 0, 384)
    assert out["x_norm_patchtokens"].shape == (1, 256, 384)
    assert out["x_prenorm"].shape == (1, 257, 384)
    assert out["masks"] is None
    np.testing.assert_allclose(prenorm, ref_prenorm, atol=TOL, rtol=0)
    np.testing.assert_allclose(normed, ref_normed, atol=TOL, rtol=0)
    with torch.no_grad():
        assert torch.equal(model(images), out["x_norm_clstoken"])


def test_forward_parity_non_square_224x308(small_sd, run_224x308):
    images, prenorm, normed, out = run_224x308
    assert out["x_norm_patchtokens"].shape == (1, 16 * 22, 384)
    ref_prenorm, ref_normed = ref_forward(small_sd, images)
    np.testing.assert_allclose(prenorm, ref_prenorm, atol=TOL, rtol=0)
    np.testing.assert_allclose(normed, ref_normed, atol=TOL, rtol=0)
    # An H/W swap of the position grid would be caught.
    _, swapped = ref_forward(small_sd, images, swap_hw=True)
    assert np.abs(normed - swapped).max() > 1e-2


def test_forward_parity_518_shortcut(small_sd, small_model):
    images = _images(1, 518, 518, seed=2)
    prenorm, normed, _ = _torch_tokens(small_model, images)
    assert prenorm.shape == (1, 1370, 384)
    ref_prenorm, ref_normed = ref_forward(small_sd, images)
    np.testing.assert_allclose(prenorm, ref_prenorm, atol=TOL, rtol=0)
    np.testing.assert_allclose(normed, ref_normed, atol=TOL, rtol=0)
    # (That resampling 37x37 -> 37x37 instead would be caught is checked on the embedding itself.)


def test_reference_detects_tanh_gelu(synthetic_sd, run_224):
    # The smallest mistake needs all 12 blocks to build up past the tolerance (~5e-4).
    images, _, normed, _ = run_224
    _, wrong = ref_forward(synthetic_sd, images, gelu="tanh")
    assert np.abs(normed - wrong).max() > 2 * TOL


@pytest.mark.parametrize("mistake", [{"resize_by_size": True}, {"eps": 1e-5}])
def test_reference_detects_known_mistakes(small_sd, run_small_224, mistake):
    images, prenorm, normed, _ = run_small_224
    ref_prenorm, ref_normed = ref_forward(small_sd, images)
    np.testing.assert_allclose(normed, ref_normed, atol=TOL, rtol=0)
    _, wrong = ref_forward(small_sd, images, **mistake)
    assert np.abs(normed - wrong).max() > 1e-3


def test_float64_model_matches_reference_tightly():
    sd = make_synthetic_dinov2_state_dict(seed=4, depth=1)
    net = DinoVisionTransformer(depth=1)
    net.load_state_dict(sd)
    net = net.double().eval()
    images = _images(1, 112, 140, seed=5).double()
    with torch.no_grad():
        out = net.forward_features(images)
    assert out["x_prenorm"].dtype == torch.float64
    ref_prenorm, _ = ref_forward(sd, images)
    # The position resize runs in float32 even here, so agreement is ~1e-7, not 1e-12.
    np.testing.assert_allclose(out["x_prenorm"].numpy(), ref_prenorm, atol=1e-6, rtol=0)


def test_input_checks(model):
    with pytest.raises(ValueError, match="multiple of the patch size"):
        model(torch.zeros(1, 3, 225, 224))
    with pytest.raises(ValueError, match="B, 3, H, W"):
        model(torch.zeros(1, 1, 224, 224))


def test_masks_replace_patch_tokens_with_mask_token():
    net = DinoVisionTransformer(depth=1)
    net.load_state_dict(make_synthetic_dinov2_state_dict(seed=6, depth=1))
    images = _images(2, 28, 42)
    masks = torch.zeros(2, 6, dtype=torch.bool)
    masks[0, 1] = masks[1, 5] = True
    with torch.no_grad():
        plain = net.prepare_tokens(images)
        masked = net.prepare_tokens(images, masks)
        pos = net.interpolate_pos_embed(2, 3)
    torch.testing.assert_close(masked[0, 2], net.mask_token[0] + pos[0, 2], atol=1e-6, rtol=0)
    torch.testing.assert_close(masked[1, 6], net.mask_token[0] + pos[0, 6], atol=1e-6, rtol=0)
    keep = torch.ones(2, 7, dtype=torch.bool)
    keep[0, 2] = keep[1, 6] = False
    assert torch.equal(masked[keep], plain[keep])
    assert net.forward_features(images, masks)["masks"] is masks


# ------------------------------------------------------------------ baking
def _small_model(seed: int, depth: int = 2) -> DinoVisionTransformer:
    net = DinoVisionTransformer(depth=depth)
    net.load_state_dict(make_synthetic_dinov2_state_dict(seed=seed, depth=depth))
    return net.eval()


def test_baked_equals_unbaked():
    net = _small_model(seed=12)
    images = _images(2, 224, 224, seed=13)
    other_size = _images(1, 224, 308, seed=14)
    unbaked, _, _ = _torch_tokens(net, images)
    unbaked_other, _, _ = _torch_tokens(net, other_size)
    net.bake_pos_embed(224, 224)
    assert net.baked_image_size == (224, 224)
    assert net.baked_pos_embed.shape == (1, 257, 384)
    assert "baked_pos_embed" not in net.state_dict() and len(net.state_dict()) == 5 + 2 * 14 + 2
    baked, _, _ = _torch_tokens(net, images)
    np.testing.assert_allclose(baked, unbaked, atol=1e-6, rtol=0)
    # Other sizes still interpolate while a 224 embedding is baked.
    np.testing.assert_allclose(_torch_tokens(net, other_size)[0], unbaked_other, atol=1e-6, rtol=0)
    net.clear_baked_pos_embed()
    assert net.baked_image_size is None and net.baked_pos_embed is None
    with pytest.raises(ValueError):
        net.bake_pos_embed(224, 230)


def test_baked_embedding_follows_load_state_dict():
    sd_a = make_synthetic_dinov2_state_dict(seed=10, depth=1)
    sd_b = make_synthetic_dinov2_state_dict(seed=11, depth=1)
    net = DinoVisionTransformer(depth=1)
    net.load_state_dict(sd_a)
    net.bake_pos_embed(224, 224)
    stale = net.baked_pos_embed.clone()
    net.load_state_dict(sd_b)
    fresh = DinoVisionTransformer(depth=1)
    fresh.load_state_dict(sd_b)
    assert not torch.allclose(net.baked_pos_embed, stale)
    assert torch.equal(net.baked_pos_embed, fresh.interpolate_pos_embed(16, 16))
    images = _images(1, 224, 224, seed=7)
    with torch.no_grad():
        torch.testing.assert_close(net(images), fresh.eval()(images), atol=1e-6, rtol=0)
    # Loading through a parent module re-bakes too.
    parent = nn.ModuleDict({"backbone": net})
    parent.load_state_dict({f"backbone.{k}": v for k, v in sd_a.items()})
    again = DinoVisionTransformer(depth=1)
    again.load_state_dict(sd_a)
    assert torch.equal(net.baked_pos_embed, again.interpolate_pos_embed(16, 16))


# ------------------------------------------------------------------ ONNX
class _PrenormTokens(nn.Module):
    def __init__(self, backbone: DinoVisionTransformer) -> None:
        super().__init__()
        self.backbone = backbone

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.backbone.forward_features(images)["x_prenorm"]


def _export(module: nn.Module, example: torch.Tensor) -> bytes:
    return export_onnx(module, (example,), ["images"], ["tokens"])


def test_onnx_export_baked_224_has_no_resize():
    import onnx
    
    # Two blocks: the graph of every block is the same, so depth does not change what is checked.
    net = _small_model(seed=15)
    net.bake_pos_embed(224, 224)
    wrapper = _PrenormTokens(net).eval()
    blob = _export(wrapper, _images(1, 224, 224))
    ops = {node.op_type for node in onnx.load_from_string(blob).graph.node}
    assert "Resize" not in ops
    session = open_session(blob)
    for batch in (1, 2):
        images = _images(batch, 224, 224, seed=20 + batch)
        (got,) = session.run(None, {"images": images.numpy()})
        with torch.no_grad():
            want = wrapper(images).numpy()
        assert got.shape == (batch, 257, 384)
        np.testing.assert_allclose(got, want, atol=TOL, rtol=0)


def test_onnx_export_unbaked_uses_resize_and_matches():
    import onnx
    
    net = DinoVisionTransformer(depth=1)
    net.load_state_dict(make_synthetic_dinov2_state_dict(seed=8, depth=1))
    wrapper = _PrenormTokens(net.eval()).eval()
    blob = _export(wrapper, _images(1, 224, 224))
    assert "Resize" in {node.op_type for node in onnx.load_from_string(blob).graph.node}
    session = open_session(blob)
    images = _images(2, 224, 224, seed=9)
    (got,) = session.run(None, {"images": images.numpy()})
    with torch.no_grad():
        np.testing.assert_allclose(got, wrapper(images).numpy(), atol=TOL, rtol=0)
