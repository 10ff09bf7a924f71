"""DINOv2 ViT-S/14 image encoder, re-implemented to load the official ``dinov2_vits14`` weights.

This is AG-Pose's frozen RGB backbone (agpose_spec.md section 2.1). The module reproduces the
official ``facebookresearch/dinov2`` model as described in dinov2_compat.md: the same parameter
names and shapes (175 tensors, 22,056,576 parameters), so ``dinov2_vits14_pretrain.pth`` loads with
``strict=True``, and the same numbers to float32 rounding.

Conventions
-----------
* Input images: (B, 3, H, W) float, RGB, already ImageNet-normalised by the caller (the model does no
  mean/std normalisation). H and W must be multiples of the patch size (14).
* Tokens are channels-last: (B, T, C) with C = ``embed_dim`` (384). Token 0 is the class token;
  tokens 1..P are the patches of the (H/14) x (W/14) grid in row-major order, i.e. token
  ``1 + row * (W/14) + col``. There are no register tokens.
* The learned position embedding ``pos_embed`` (1, 1 + 37*37, C) belongs to the nominal 518x518 input.
  For any other input its 37x37 grid part is resized bicubically (Keys kernel a=-0.75,
  align_corners=False, no antialias, in float32) **by scale factor** (g + 0.1) / 37 per axis, where g
  is the target grid length; rows follow H, columns follow W. At 518x518 (37x37 grid, square input)
  the embedding is used as stored, without resampling (the official shortcut).
* For a fixed deployment size, :meth:`DinoVisionTransformer.bake_pos_embed` precomputes that
  resized embedding once into a non-persistent buffer, so the traced/ONNX graph contains a constant
  add instead of a ``Resize`` node. The baked copy is recomputed whenever ``load_state_dict`` runs.
"""
from __future__ import annotations

import os
from collections.abc import Mapping

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mempose.errors import MemPoseError
from mempose.model.checkpoint import load_error_reason

__all__ = [
    "DINOV2_VITS14_NUM_PARAMS",
    "DINOV2_VITS14_NUM_TENSORS",
    "Attention",
    "Block",
    "DinoV2LoadError",
    "DinoVisionTransformer",
    "LayerScale",
    "Mlp",
    "PatchEmbed",
    "load_dinov2_vits14",
    "make_synthetic_dinov2_state_dict",
]

DINOV2_VITS14_NUM_TENSORS = 175
DINOV2_VITS14_NUM_PARAMS = 22_056_576


class DinoV2LoadError(ValueError, MemPoseError):
    """A DINOv2 checkpoint file is missing, unreadable, or does not match the model layout."""


class PatchEmbed(nn.Module):
    """Non-overlapping patch embedding: (B, in_chans, H, W) -> (B, (H/p)*(W/p), embed_dim).

    A Conv2d with kernel = stride = ``patch_size`` (with bias); the output grid is flattened in
    row-major order (token index = row * (W/p) + col). No normalisation follows.
    """

    def __init__(self, patch_size: int = 14, in_chans: int = 3, embed_dim: int = 384) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, images: Tensor) -> Tensor:
        patch_map = self.proj(images)  # (B, C, H/p, W/p)
        return patch_map.flatten(2).transpose(1, 2)


class LayerScale(nn.Module):
    """Per-channel scale ``gamma`` (C,) applied to a residual branch output (B, T, C)."""

    def __init__(self, dim: int = 384, init_values: float = 1.0) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_values)))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    """Token MLP (B, T, C) -> (B, T, C): fc1 (C -> hidden), exact erf GELU, fc2 (hidden -> C)."""

    def __init__(self, dim: int = 384, hidden_dim: int = 1536, bias: bool = True) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden_dim, bias=bias)
        # Exact GELU (approximate="none"): the tanh variant is a measurable 5e-4 off the official model.
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_dim, dim, bias=bias)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Attention(nn.Module):
    """Multi-head self-attention over tokens (B, T, C) -> (B, T, C), no mask, no bias on logits.

    The ``qkv`` output channels are split as (3, num_heads, head_dim): channels [0, C) are the
    queries, [C, 2C) the keys, [2C, 3C) the values, and within each third head h owns channels
    [h*head_dim, (h+1)*head_dim). Logits are scaled by head_dim ** -0.5.
    """

    def __init__(
        self, dim: int = 384, num_heads: int = 6, qkv_bias: bool = True, proj_bias: bool = True
    ) -> None:
        super().__init__()
        if dim % num_heads != 0:
            raise ValueError(f"dim={dim} is not divisible by num_heads={num_heads}")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.scale = self.head_dim**-0.5
        self.qkv = nn.Linear(dim, 3 * dim, bias=qkv_bias)
        self.proj = nn.Linear(dim, dim, bias=proj_bias)

    def forward(self, x: Tensor) -> Tensor:
        batch, num_tokens, dim = x.shape
        qkv = self.qkv(x).reshape(batch, num_tokens, 3, self.num_heads, self.head_dim)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # each (B, heads, T, head_dim)
        # Explicit softmax attention (the original release's formulation): exports to plain
        # MatMul/Softmax and agrees with the fused kernel to ~2e-6.
        attn = torch.matmul(q * self.scale, k.transpose(-2, -1)).softmax(dim=-1)
        out = torch.matmul(attn, v).transpose(1, 2).reshape(batch, num_tokens, dim)
        return self.proj(out)


class Block(nn.Module):
    """Pre-norm transformer block on (B, T, C) with LayerScale on both residual branches.

    x <- x + ls1(attn(norm1(x))); x <- x + ls2(mlp(norm2(x))).
    """

    def __init__(
        self,
        dim: int = 384,
        num_heads: int = 6,
        mlp_ratio: float = 4.0,
        qkv_bias: bool = True,
        proj_bias: bool = True,
        ffn_bias: bool = True,
        layer_norm_eps: float = 1e-6,
        init_values: float = 1.0,
    ) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=layer_norm_eps)
        self.attn = Attention(dim, num_heads, qkv_bias=qkv_bias, proj_bias=proj_bias)
        self.ls1 = LayerScale(dim, init_values)
        self.norm2 = nn.LayerNorm(dim, eps=layer_norm_eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), bias=ffn_bias)
        self.ls2 = LayerScale(dim, init_values)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


def _rebake_after_load(module: nn.Module, incompatible_keys: object) -> None:
    # load_state_dict post-hook: a baked embedding computed from the old pos_embed would silently
    # keep the old weights alive, so recompute it from the freshly loaded one.
    if isinstance(module, DinoVisionTransformer) and module.baked_image_size is not None:
        module.bake_pos_embed(*module.baked_image_size)


class DinoVisionTransformer(nn.Module):
    """DINOv2 ViT (defaults: ViT-S/14 as in the ``dinov2_vits14`` hub model).

    Args:
        img_size: nominal square input size the position embedding was learned for (518 -> 37x37).
        patch_size: patch side in pixels (14).
        in_chans: input image channels (3).
        embed_dim: token width C (384).
        depth: number of transformer blocks (12).
        num_heads: attention heads (6, of 64 channels each).
        mlp_ratio: MLP hidden width / C (4.0 -> 1536).
        qkv_bias, proj_bias, ffn_bias: biases of qkv, attention projection and MLP linears (all on).
        layer_norm_eps: epsilon of every LayerNorm (1e-6; the PyTorch default 1e-5 is wrong here).
        init_values: initial LayerScale gamma for random init (the checkpoint holds the real ones).
        interpolate_offset: the 0.1 added to the target grid length when computing the bicubic scale
            factor; 0 switches to resizing by output size.

    Parameters (state-dict order): ``cls_token`` (1, 1, C), ``pos_embed`` (1, 1 + G*G, C) with
    G = img_size // patch_size, ``mask_token`` (1, C) (training-only, kept for strict loading),
    ``patch_embed.proj.*``, ``blocks.<i>.*`` and ``norm.*``. There are no buffers in the state dict.

    Use :func:`load_dinov2_vits14` to build the frozen backbone; the class itself is an ordinary
    trainable module with random init.
    """

    def __init__(
        self,
        img_size: int = 518,
        patch_size: int = 14,
        in_chans: int = 3,
        embed_dim: int = 384,
        depth: int = 12,
        num_heads: int = 6,
        mlp_ratio: float = 4.0,
        qkv_bias: bool = True,
        proj_bias: bool = True,
        ffn_bias: bool = True,
        layer_norm_eps: float = 1e-6,
        init_values: float = 1.0,
        interpolate_offset: float = 0.1,
    ) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.in_chans = in_chans
        self.embed_dim = embed_dim
        self.num_pos_grid = img_size // patch_size  # G: side of the learned position grid (37)
        self.interpolate_offset = interpolate_offset
        self.init_values = init_values

        self.patch_embed = PatchEmbed(patch_size, in_chans, embed_dim)
        # Registration order of the root parameters fixes the state-dict order of the official model.
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + self.num_pos_grid**2, embed_dim))
        self.mask_token = nn.Parameter(torch.zeros(1, embed_dim))
        self.blocks = nn.ModuleList(
            Block(
                embed_dim,
                num_heads,
                mlp_ratio,
                qkv_bias=qkv_bias,
                proj_bias=proj_bias,
                ffn_bias=ffn_bias,
                layer_norm_eps=layer_norm_eps,
                init_values=init_values,
            )
            for _ in range(depth)
        )
        self.norm = nn.LayerNorm(embed_dim, eps=layer_norm_eps)

        # Derived from pos_embed, so it must never be saved: persistent=False.
        self.register_buffer("baked_pos_embed", None, persistent=False)
        self._baked_image_size: tuple[int, int] | None = None
        self.register_load_state_dict_post_hook(_rebake_after_load)
        self.reset_parameters()

    # ------------------------------------------------------------------ init
    def reset_parameters(self) -> None:
        """Random init as in the official code: N(0, 0.02) position embedding and linear weights
        (the official trunc-normal cuts at +-2, i.e. 100 std, so it is a plain normal), zero
        biases, N(0, 1e-6) class token, zero mask token, LayerScale at ``init_values``; the patch
        conv keeps PyTorch's default init."""
        if self.pos_embed.is_meta:  # layout-only instance: nothing to fill, skip the slow meta path
            return
        nn.init.normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        nn.init.zeros_(self.mask_token)
        self.patch_embed.proj.reset_parameters()
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.normal_(module.weight, std=0.02)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
            elif isinstance(module, nn.LayerNorm):
                module.reset_parameters()
            elif isinstance(module, LayerScale):
                nn.init.constant_(module.gamma, self.init_values)
        if self.baked_image_size is not None:
            self.bake_pos_embed(*self.baked_image_size)

    # ------------------------------------------------------ position embedding
    def _check_image_size(self, height: int, width: int) -> tuple[int, int]:
        if height % self.patch_size != 0 or width % self.patch_size != 0:
            raise ValueError(
                f"input size {height}x{width} is not a multiple of the patch size {self.patch_size}"
            )
        return height // self.patch_size, width // self.patch_size

    def interpolate_pos_embed(self, grid_h: int, grid_w: int) -> Tensor:
        """Position embedding for a (grid_h, grid_w) patch grid: (1, 1 + grid_h*grid_w, C) float32.

        Row 0 is the class-token embedding (unchanged); the rest is the stored G x G grid resized
        bicubically by scale factors ((grid_h + 0.1) / G, (grid_w + 0.1) / G), flattened row-major.
        A square G x G grid returns the stored embedding without resampling.
        """
        pos_embed = self.pos_embed.float()  # the resize always runs in float32
        grid = self.num_pos_grid
        if grid_h == grid and grid_w == grid:
            return pos_embed
        dim = pos_embed.shape[-1]
        cls_pos = pos_embed[:, :1]
        grid_pos = pos_embed[:, 1:].reshape(1, grid, grid, dim).permute(0, 3, 1, 2)
        if self.interpolate_offset:
            # Scale factors, not sizes: PyTorch then maps output d to (d + 0.5) * G / (g + 0.1) - 0.5.
            scale = (
                (grid_h + self.interpolate_offset) / grid,
                (grid_w + self.interpolate_offset) / grid,
            )
            grid_pos = F.interpolate(
                grid_pos, scale_factor=scale, mode="bicubic", align_corners=False, antialias=False
            )
        else:
            grid_pos = F.interpolate(
                grid_pos, size=(grid_h, grid_w), mode="bicubic", align_corners=False, antialias=False
            )
        if tuple(grid_pos.shape[-2:]) != (grid_h, grid_w):
            raise RuntimeError(
                f"position-embedding resize gave {tuple(grid_pos.shape[-2:])}, "
                f"expected {(grid_h, grid_w)}"
            )
        grid_pos = grid_pos.permute(0, 2, 3, 1).reshape(1, grid_h * grid_w, dim)
        return torch.cat((cls_pos, grid_pos), dim=1)

    @property
    def baked_image_size(self) -> tuple[int, int] | None:
        """(height, width) in pixels the baked position embedding is for, or None."""
        return self._baked_image_size

    @torch.no_grad()
    def bake_pos_embed(self, height: int, width: int) -> None:
        """Precompute the position embedding for (height, width) pixel inputs.

        Stores ``baked_pos_embed`` (1, 1 + (height/14)*(width/14), C), a non-persistent buffer that
        forward uses whenever the input has exactly this size (no Resize in a traced graph). It is
        recomputed by ``load_state_dict``; after changing ``pos_embed`` by other means call this
        again or :meth:`clear_baked_pos_embed`. The baked copy is a constant: ``pos_embed`` gets no
        gradient through it, so do not bake while fine-tuning the backbone.
        """
        grid_h, grid_w = self._check_image_size(height, width)
        self.baked_pos_embed = self.interpolate_pos_embed(grid_h, grid_w).detach().clone()
        self._baked_image_size = (int(height), int(width))

    def clear_baked_pos_embed(self) -> None:
        """Drop the baked embedding: every input size is interpolated in forward again."""
        self.baked_pos_embed = None
        self._baked_image_size = None

    def _pos_embed_for(self, height: int, width: int, dtype: torch.dtype) -> Tensor:
        if self._baked_image_size == (height, width) and self.baked_pos_embed is not None:
            return self.baked_pos_embed.to(dtype)
        grid_h, grid_w = self._check_image_size(height, width)
        return self.interpolate_pos_embed(grid_h, grid_w).to(dtype)

    # ----------------------------------------------------------------- forward
    def prepare_tokens(self, images: Tensor, masks: Tensor | None = None) -> Tensor:
        """Patch tokens + class token + position embedding: (B, 3, H, W) -> (B, 1 + P, C).

        ``masks`` (B, P) bool, optional (training only): patch tokens where it is True are replaced
        by ``mask_token`` before the class token and position embedding are added.
        """
        if images.dim() != 4 or images.shape[1] != self.in_chans:
            raise ValueError(
                f"expected images of shape (B, {self.in_chans}, H, W), got {tuple(images.shape)}"
            )
        height, width = int(images.shape[-2]), int(images.shape[-1])
        self._check_image_size(height, width)
        tokens = self.patch_embed(images)  # (B, P, C)
        if masks is not None:
            tokens = torch.where(masks.unsqueeze(-1), self.mask_token.to(tokens.dtype), tokens)
        cls_tokens = self.cls_token.to(tokens.dtype).expand(tokens.shape[0], -1, -1)
        tokens = torch.cat((cls_tokens, tokens), dim=1)
        return tokens + self._pos_embed_for(height, width, tokens.dtype)

    def forward_features(self, images: Tensor, masks: Tensor | None = None) -> dict[str, Tensor | None]:
        """Run the encoder on (B, 3, H, W) images.

        Returns a dict with
            ``x_norm_clstoken`` (B, C): final-normed class token;
            ``x_norm_regtokens`` (B, 0, C): register tokens (none in this model);
            ``x_norm_patchtokens`` (B, P, C): final-normed patch tokens, P = (H/14) * (W/14);
            ``x_prenorm`` (B, 1 + P, C): last block output before the final norm (AG-Pose uses
            ``x_prenorm[:, 1:]``);
            ``masks``: the ``masks`` argument (None by default).
        """
        tokens = self.prepare_tokens(images, masks)
        for block in self.blocks:
            tokens = block(tokens)
        normed = self.norm(tokens)
        return {
            "x_norm_clstoken": normed[:, 0],
            "x_norm_regtokens": normed[:, 1:1],
            "x_norm_patchtokens": normed[:, 1:],
            "x_prenorm": tokens,
            "masks": masks,
        }

    def forward(self, images: Tensor) -> Tensor:
        """(B, 3, H, W) -> (B, C): the final-normed class token (the head is an identity)."""
        return self.forward_features(images)["x_norm_clstoken"]


# ------------------------------------------------------------------- weights
def _expected_shapes(model: nn.Module) -> dict[str, tuple[int, ...]]:
    return {name: tuple(t.shape) for name, t in model.state_dict().items()}


def make_synthetic_dinov2_state_dict(seed: int = 0, **model_kwargs) -> dict[str, Tensor]:
    """Deterministic stand-in weights in the official layout (float32, CPU).

    With no ``model_kwargs`` the keys and shapes are those of ``dinov2_vits14_pretrain.pth``; other
    :class:`DinoVisionTransformer` arguments (e.g. ``depth=2``) give the matching smaller layout.
    Values, drawn in state-dict order from a ``torch.Generator`` seeded with ``seed``:
    LayerNorm weights 1 + 0.02*N(0,1), LayerScale gammas 0.1 + 0.01*N(0,1), everything else
    (linear/conv weights and biases, tokens, position embedding, LayerNorm biases) 0.02*N(0,1).
    """
    with torch.device("meta"):
        layout = DinoVisionTransformer(**model_kwargs)
    layer_norm_weights = {
        f"{name}.weight" for name, m in layout.named_modules() if isinstance(m, nn.LayerNorm)
    }
    gammas = {f"{name}.gamma" for name, m in layout.named_modules() if isinstance(m, LayerScale)}
    generator = torch.Generator(device="cpu").manual_seed(seed)
    state_dict: dict[str, Tensor] = {}
    for name, shape in _expected_shapes(layout).items():
        noise = torch.randn(shape, generator=generator, dtype=torch.float32)
        if name in layer_norm_weights:
            state_dict[name] = 1.0 + 0.02 * noise
        elif name in gammas:
            state_dict[name] = 0.1 + 0.01 * noise
        else:
            state_dict[name] = 0.02 * noise
    return state_dict


def _format_keys(keys: list[str], limit: int = 5) -> str:
    shown = ", ".join(repr(k) for k in keys[:limit])
    return shown + (f", ... ({len(keys)} in all)" if len(keys) > limit else "")


def _check_state_dict(path: str, state_dict: Mapping, expected: dict[str, tuple[int, ...]]) -> None:
    problems = []
    missing = [k for k in expected if k not in state_dict]
    unexpected = [k for k in state_dict if k not in expected]
    mismatched = [
        f"{k!r}: file {tuple(state_dict[k].shape)} vs model {expected[k]}"
        for k in expected
        if k in state_dict
        and isinstance(state_dict[k], Tensor)
        and tuple(state_dict[k].shape) != expected[k]
    ]
    not_tensors = [k for k in state_dict if not isinstance(state_dict[k], Tensor)]
    if missing:
        problems.append(f"missing keys: {_format_keys(missing)}")
    if unexpected:
        problems.append(f"unexpected keys: {_format_keys([str(k) for k in unexpected])}")
    if mismatched:
        problems.append(f"shape mismatches: {_format_keys(mismatched, 3)}".replace('"', ""))
    if not_tensors:
        problems.append(f"values that are not tensors: {_format_keys([str(k) for k in not_tensors])}")
    if problems:
        hint = ""
        wrappers = [k for k in ("model", "teacher", "student", "state_dict") if k in state_dict]
        if wrappers:
            hint = f" (the file looks wrapped: the weights may be under {wrappers[0]!r})"
        raise DinoV2LoadError(
            f"{path} is not a dinov2_vits14 state dict{hint}: " + "; ".join(problems)
        )


def load_dinov2_vits14(path: str | os.PathLike | None = None) -> DinoVisionTransformer:
    """Build the frozen DINOv2 ViT-S/14 backbone.

    Args:
        path: the official ``dinov2_vits14_pretrain.pth`` (a flat dict of tensor name -> tensor). It
            is read with ``torch.load(map_location="cpu", weights_only=True)`` and loaded strictly.
            None gives random weights (std 0.02, as the official init; see ``reset_parameters``).

    Returns:
        A :class:`DinoVisionTransformer` on CPU, in eval mode, with every parameter
        ``requires_grad=False`` (AG-Pose keeps the backbone frozen). The model has no dropout or
        batch norm, so a parent's ``.train()`` call does not change its outputs.

    Raises:
        DinoV2LoadError: the file is missing, is not a torch pickle, is not a dict, or its keys or
            shapes differ from the official layout; the message names the file and the problems.
    """
    if path is None:
        model = DinoVisionTransformer()
    else:
        path_str = os.fspath(path)
        if not os.path.isfile(path_str):
            raise DinoV2LoadError(f"{path_str}: no such file (expected dinov2_vits14_pretrain.pth)")
        try:
            state_dict = torch.load(path_str, map_location="cpu", weights_only=True)
        except Exception as err:  # torch raises several types for corrupt, foreign or hostile files
            raise DinoV2LoadError(f"{path_str}: {load_error_reason(err)}") from err
        if not isinstance(state_dict, Mapping):
            raise DinoV2LoadError(
                f"{path_str}: expected a dict of tensors, the file holds a {type(state_dict).__name__}"
            )
        with torch.device("meta"):
            model = DinoVisionTransformer()
        _check_state_dict(path_str, state_dict, _expected_shapes(model))
        # Allocate without the random init: the strict load below overwrites every tensor.
        model = model.to_empty(device="cpu")
        model.load_state_dict(state_dict, strict=True)
    model.requires_grad_(False)
    return model.eval()
