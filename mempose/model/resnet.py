"""ResNet-18 at output stride 8 and the PSP head on top of it (AG-Pose's ``ModifiedResnet``).

AG-Pose spec section 2.2. The image branch of the ``resnet18`` preset turns a normalised RGB crop
into a dense 128-channel map at full crop resolution, from which the per-point features are picked
at the ``choose`` pixels (that gather is not part of this file).

Conventions:

* Images are ``(B, 3, H, W)`` float, RGB, ImageNet-normalised (the data pipeline does that), H = W =
  224 in the project. Feature maps are channels-first ``(B, C, h, w)``: these are image maps that go
  straight into a pixel gather / grid sample, not token sequences.
* ``row·W + col`` flattening (row-major) is what the gather uses on the ``(B, C, 224, 224)`` output.

Output stride 8, and why the spec infers it: the head upsamples x2 three times and the gather
indexes a 224x224 map, so the trunk must deliver 224 / 8 = 28x28. ResNet-18 normally reaches
stride 32 (7x7); here layer3 and layer4 keep stride 1, and to keep their receptive field growing
the way the ImageNet weights expect, every 3x3 conv of layer3 is dilated by 2 and every 3x3 conv of
layer4 by 4 (padding = dilation so the grid stays 28x28). This is the PSPNet convention (all 3x3
convs of the stage dilated, the first block included). Other codebases in the lineage differ, and
the ``strides`` / ``dilations`` arguments reproduce each of them:

* torchvision ``replace_stride_with_dilation=[False, True, True]`` dilates the first block of a
  stage with the previous stage's rate (layer3.0: 1, layer4.0: 2); not representable exactly here.
* DenseFusion ``lib/extractors.py`` leaves the first block of layer3/layer4 undilated (and has no BN).
* The PVN3D / FFB6D / IST-Net ``model/resnet.py`` (the file AG-Pose imports is most likely a copy of
  it; it is not in the public index) passes ``dilation`` but never uses it, so layer3/layer4 run at
  stride 1 *without* dilation: ``dilations=(1, 1, 1, 1)``.

Dilation does not change any parameter shape, so every variant loads the same ImageNet weights.

Parameter names of :class:`ResNet18` are the torchvision ImageNet layout (``conv1.weight``,
``bn1.*``, ``layer1.0.conv1.weight``, ``layer2.0.downsample.0.weight``, ``layer2.0.downsample.1.*``,
..., ``fc.weight``, ``fc.bias``): 122 state-dict entries with the classifier, 120 without.

Name map of :class:`PSPResNet18` to AG-Pose's ``ModifiedResnet.model`` (``Modified_PSPNet``):
``trunk`` = feats, ``pyramid.stage_convs.{i}`` = psp.stages.{i}.1, ``pyramid.bottleneck`` =
psp.bottleneck, ``up_stages.{i}.conv/bn/act`` = up_{i+1}.conv.1/2/3, ``final_conv/final_bn/
final_act`` = final.0/1/2.
"""

from __future__ import annotations

import math
import os
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from mempose.errors import MemPoseError
from mempose.model.checkpoint import load_error_reason

__all__ = [
    "BasicBlock",
    "ResNet18",
    "PyramidPooling",
    "PSPUpsample",
    "PSPResNet18",
    "ResNetLoadError",
    "ResNetLoadResult",
    "adaptive_avg_pool_matrix",
    "load_resnet18_imagenet",
    "make_synthetic_resnet18_state_dict",
]

# ResNet-18: two BasicBlocks per stage.
RESNET18_BLOCKS: tuple[int, int, int, int] = (2, 2, 2, 2)
IMAGENET_NUM_CLASSES = 1000


def _conv3x3(in_channels: int, out_channels: int, stride: int = 1, dilation: int = 1) -> nn.Conv2d:
    # padding = dilation keeps "same" size at stride 1 for a dilated 3x3 kernel.
    return nn.Conv2d(
        in_channels, out_channels, kernel_size=3, stride=stride, padding=dilation, dilation=dilation,
        bias=False,
    )


class BasicBlock(nn.Module):
    """ResNet basic block: two 3x3 conv+BN with an identity (or 1x1 conv+BN) shortcut.

    Args:
        in_channels: C_in.
        out_channels: C_out.
        stride: stride of the first 3x3 conv and of the shortcut projection.
        dilation: dilation of both 3x3 convs.

    Shapes: (B, C_in, H, W) -> (B, C_out, H', W') with H' = ceil(H / stride).

    Submodule names follow torchvision (``conv1``, ``bn1``, ``conv2``, ``bn2``, ``downsample.0/1``).
    """

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1, dilation: int = 1) -> None:
        super().__init__()
        self.conv1 = _conv3x3(in_channels, out_channels, stride=stride, dilation=dilation)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.conv2 = _conv3x3(out_channels, out_channels, dilation=dilation)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.downsample: nn.Sequential | None = None
        if stride != 1 or in_channels != out_channels:
            # The 1x1 projection is never dilated (a 1x1 kernel has no taps to spread).
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, kernel_size=1, stride=stride, bias=False),
                nn.BatchNorm2d(out_channels),
            )

    def forward(self, x: Tensor) -> Tensor:
        shortcut = x if self.downsample is None else self.downsample(x)
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return F.relu(out + shortcut)


class ResNet18(nn.Module):
    """ResNet-18 (BasicBlock, [2, 2, 2, 2]), output stride 8 by dilation by default.

    Args:
        num_classes: width of the ImageNet classifier ``fc`` (1000 gives the full torchvision key
            layout); ``None`` builds no classifier (the trunk used by :class:`PSPResNet18`).
        channels: widths of layer1..layer4 (ResNet-18: 64, 128, 256, 512). ``conv1`` outputs
            ``channels[0]``. Other widths cannot load ImageNet weights.
        strides: stride of layer1..layer4. torchvision ResNet-18 is (1, 2, 2, 2).
        dilations: dilation of every 3x3 conv in layer1..layer4. torchvision is (1, 1, 1, 1).

    The stem is conv 7x7/2 + BN + ReLU + max-pool 3x3/2, i.e. stride 4 before layer1; the output
    stride is ``4 * prod(strides)`` = 8 by default, so a 224x224 image gives a 28x28 layer4 map.
    """

    def __init__(
        self,
        num_classes: int | None = IMAGENET_NUM_CLASSES,
        channels: Sequence[int] = (64, 128, 256, 512),
        strides: Sequence[int] = (1, 2, 1, 1),
        dilations: Sequence[int] = (1, 1, 2, 4),
    ) -> None:
        super().__init__()
        if not (len(channels) == len(strides) == len(dilations) == 4):
            raise ValueError("channels, strides and dilations need one entry per layer (4)")
        self.channels = tuple(int(c) for c in channels)
        self.strides = tuple(int(s) for s in strides)
        self.dilations = tuple(int(d) for d in dilations)
        self.output_stride = 4 * math.prod(self.strides)

        self.conv1 = nn.Conv2d(3, self.channels[0], kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(self.channels[0])
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        in_channels = self.channels[0]
        for layer_idx in range(4):
            blocks = []
            for block_idx in range(RESNET18_BLOCKS[layer_idx]):
                stride = self.strides[layer_idx] if block_idx == 0 else 1
                width = self.channels[layer_idx]
                blocks.append(BasicBlock(in_channels, width, stride, self.dilations[layer_idx]))
                in_channels = width
            self.add_module(f"layer{layer_idx + 1}", nn.Sequential(*blocks))
        self.fc: nn.Linear | None = None
        if num_classes is not None:
            self.fc = nn.Linear(self.channels[3], num_classes)
        self._init_weights()

    @property
    def out_channels(self) -> int:
        """Width of the layer4 map (512 for ResNet-18)."""
        return self.channels[3]

    def _init_weights(self) -> None:
        # torchvision's initialisation, used when no ImageNet weights are loaded.
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(module, nn.BatchNorm2d):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)

    def forward(self, images: Tensor) -> Tensor:
        """Layer4 feature map.

        Args:
            images: (B, 3, H, W).

        Returns:
            (B, channels[3], ceil(H / os), ceil(W / os)) with os = ``output_stride``; (B, 512, 28, 28)
            for a 224x224 input at the defaults.
        """
        x = self.maxpool(F.relu(self.bn1(self.conv1(images))))
        x = self.layer1(x)
        x = self.layer2(x)
        x = self.layer3(x)
        return self.layer4(x)

    def classify(self, images: Tensor) -> Tensor:
        """ImageNet logits (B, num_classes): global average pool of the layer4 map, then ``fc``."""
        if self.fc is None:
            raise RuntimeError("this ResNet18 was built with num_classes=None (no classifier)")
        return self.fc(self.forward(images).mean(dim=(2, 3)))


def adaptive_avg_pool_matrix(in_size: int, out_size: int) -> Tensor:
    """Averaging matrix of 1-D adaptive average pooling, PyTorch's bin convention.

    Bin i covers input indices [floor(i·in/out), ceil((i+1)·in/out)); bins may overlap when
    ``in_size`` is not a multiple of ``out_size``.

    Returns:
        (out_size, in_size) float32; row i holds 1/len(bin i) on bin i and 0 elsewhere, so
        ``P_h @ X @ P_w.T`` equals ``F.adaptive_avg_pool2d(X, (out_h, out_w))`` for X (..., in_h, in_w).
    """
    if in_size < 1 or out_size < 1:
        raise ValueError("sizes must be positive")
    bin_idx = torch.arange(out_size, dtype=torch.int64)
    starts = (bin_idx * in_size) // out_size
    ends = ((bin_idx + 1) * in_size + out_size - 1) // out_size  # ceil division
    positions = torch.arange(in_size, dtype=torch.int64)
    inside = (positions[None, :] >= starts[:, None]) & (positions[None, :] < ends[:, None])
    return inside.to(torch.float32) / (ends - starts).to(torch.float32)[:, None]


class PyramidPooling(nn.Module):
    """PSP pyramid pooling module.

    For each pool size s: adaptive average pool to s x s, 1x1 conv C_in -> C_in without bias,
    bilinear upsample back to h x w (align_corners=False, as ``F.upsample``'s default in AG-Pose).
    The upsampled maps are concatenated with the input in that order (pool sizes ascending, input
    last), giving C_in · (len(pool_sizes) + 1) channels (5 · 512 = 2560), then a 1x1 conv with bias
    to ``out_channels`` and ReLU.

    Args:
        in_channels: C_in (512).
        out_channels: C_out (1024).
        pool_sizes: pyramid bin counts per side ((1, 2, 3, 6)).
        grid_size: the side h = w of the input map the module will see (28 for a 224 crop). The
            pooling is done with precomputed averaging matrices for this size, because the ONNX
            exporter cannot express ``adaptive_avg_pool2d`` when h is not a multiple of s (28 / 3,
            28 / 6). Any other input size falls back to ``F.adaptive_avg_pool2d`` (same numbers,
            exportable only when h and w are multiples of every pool size). ``None``: always fall back.
            When tracing (ONNX export) with ``grid_size`` set, the input must be grid_size x grid_size.

    Shapes: (B, C_in, h, w) -> (B, C_out, h, w).
    """

    def __init__(
        self,
        in_channels: int = 512,
        out_channels: int = 1024,
        pool_sizes: Sequence[int] = (1, 2, 3, 6),
        grid_size: int | None = 28,
    ) -> None:
        super().__init__()
        self.pool_sizes = tuple(int(s) for s in pool_sizes)
        self.grid_size = grid_size
        self.stage_convs = nn.ModuleList(
            nn.Conv2d(in_channels, in_channels, kernel_size=1, bias=False) for _ in self.pool_sizes
        )
        self.bottleneck = nn.Conv2d(in_channels * (len(self.pool_sizes) + 1), out_channels, kernel_size=1)
        for stage_idx, pool_size in enumerate(self.pool_sizes):
            matrix = torch.zeros(0) if grid_size is None else adaptive_avg_pool_matrix(grid_size, pool_size)
            # Derived from the sizes, so not part of the state dict.
            self.register_buffer(f"pool_matrix_{stage_idx}", matrix, persistent=False)

    def _pool(self, feats: Tensor, stage_idx: int) -> Tensor:
        pool_size = self.pool_sizes[stage_idx]
        grid = self.grid_size
        # While tracing for export the shape is static and must be the grid size; skipping the
        # comparison there keeps traced shape values out of Python control flow.
        if grid is not None and (torch.jit.is_tracing() or tuple(feats.shape[-2:]) == (grid, grid)):
            matrix = getattr(self, f"pool_matrix_{stage_idx}").to(feats.dtype)  # (s, h)
            return matrix @ feats @ matrix.transpose(0, 1)  # (B, C, s, s)
        return F.adaptive_avg_pool2d(feats, pool_size)

    def forward(self, feats: Tensor) -> Tensor:
        """(B, C_in, h, w) -> (B, C_out, h, w)."""
        height, width = feats.shape[-2:]
        priors = []
        for stage_idx, stage_conv in enumerate(self.stage_convs):
            pooled = stage_conv(self._pool(feats, stage_idx))
            priors.append(F.interpolate(pooled, size=(height, width), mode="bilinear", align_corners=False))
        priors.append(feats)
        return F.relu(self.bottleneck(torch.cat(priors, dim=1)))


class PSPUpsample(nn.Module):
    """One decoder stage: bilinear upsample (align_corners=True), 3x3 conv (with bias), BN, PReLU.

    Args:
        in_channels: C_in.
        out_channels: C_out.

    Shapes: (B, C_in, h, w) -> (B, C_out, 2h, 2w), or (B, C_out, S, S) when ``forward`` gets
    ``out_size=S``.
    """

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size=3, padding=1)
        self.bn = nn.BatchNorm2d(out_channels)
        self.act = nn.PReLU()

    def forward(self, x: Tensor, out_size: int | None = None) -> Tensor:
        if out_size is None:
            x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=True)
        else:
            x = F.interpolate(x, size=(out_size, out_size), mode="bilinear", align_corners=True)
        return self.act(self.bn(self.conv(x)))


class PSPResNet18(nn.Module):
    """AG-Pose's ``ModifiedResnet``: ResNet-18 (output stride 8) + PSP pyramid + upsampling decoder.

    Order (spec 2.2, AG-Pose ``Modified_PSPNet.forward``): trunk -> pyramid (512 -> 2560 -> 1024,
    ReLU) -> Dropout2d(0.3) -> up 1024->256 -> Dropout2d(0.15) -> up 256->64 -> Dropout2d(0.15) ->
    up 64->64 -> 1x1 conv 64->128 (with bias) -> BN -> PReLU. No dropout after the last up stage.
    Everything is trainable. The trunk starts from torchvision's initialisation; load ImageNet
    weights with :func:`load_resnet18_imagenet` (nothing is downloaded).

    Args:
        out_channels: C of the output map (C2 = 128).
        image_size: side of the square input crop (224); sets the trunk grid (image_size / 8 = 28)
            for which the pyramid's pooling matrices are precomputed.
        out_size: side of the output map. ``None``: trunk grid · 2^len(up_channels) (224 at the
            defaults). Otherwise the last up stage resizes to exactly ``out_size``.
        trunk_channels: ResNet-18 stage widths (64, 128, 256, 512); only the defaults load ImageNet.
        trunk_strides: see :class:`ResNet18` ((1, 2, 1, 1)).
        trunk_dilations: see :class:`ResNet18` ((1, 1, 2, 4)).
        pool_sizes: pyramid bins ((1, 2, 3, 6)).
        psp_channels: pyramid output width (1024).
        up_channels: output width of each x2 up stage ((256, 64, 64)).
        pyramid_dropout: Dropout2d after the pyramid (0.3).
        up_dropout: Dropout2d after every up stage but the last (0.15).

    Shapes: images (B, 3, H, W) -> features (B, out_channels, out_h, out_w); (B, 128, 224, 224)
    for a 224x224 crop at the defaults. 17.40 M parameters (11.18 M in the trunk) and 22.8 G
    multiply-adds (about 46 GFLOP) per 224 crop: 9.2 G in the dilated trunk, 2.1 G in the pyramid
    and 7.4 G in the first up stage alone (3x3, 1024->256 at 56x56).
    """

    def __init__(
        self,
        out_channels: int = 128,
        image_size: int = 224,
        out_size: int | None = None,
        trunk_channels: Sequence[int] = (64, 128, 256, 512),
        trunk_strides: Sequence[int] = (1, 2, 1, 1),
        trunk_dilations: Sequence[int] = (1, 1, 2, 4),
        pool_sizes: Sequence[int] = (1, 2, 3, 6),
        psp_channels: int = 1024,
        up_channels: Sequence[int] = (256, 64, 64),
        pyramid_dropout: float = 0.3,
        up_dropout: float = 0.15,
    ) -> None:
        super().__init__()
        if len(up_channels) < 1:
            raise ValueError("PSPResNet18 needs at least one up stage")
        self.image_size = int(image_size)
        self.out_size = out_size
        self.out_channels = int(out_channels)
        self.trunk = ResNet18(
            num_classes=None, channels=trunk_channels, strides=trunk_strides, dilations=trunk_dilations
        )
        self.grid_size = _trunk_grid_size(self.image_size, self.trunk.strides)
        self.pyramid = PyramidPooling(
            self.trunk.out_channels, psp_channels, pool_sizes, grid_size=self.grid_size
        )
        self.pyramid_dropout = nn.Dropout2d(p=pyramid_dropout)
        widths = [psp_channels, *up_channels]
        self.up_stages = nn.ModuleList(PSPUpsample(widths[i], widths[i + 1]) for i in range(len(up_channels)))
        self.up_dropout = nn.Dropout2d(p=up_dropout)
        self.final_conv = nn.Conv2d(widths[-1], out_channels, kernel_size=1)
        self.final_bn = nn.BatchNorm2d(out_channels)
        self.final_act = nn.PReLU()

    @property
    def output_size(self) -> int:
        """Side of the output map for an ``image_size`` input (224 at the defaults)."""
        if self.out_size is not None:
            return int(self.out_size)
        return self.grid_size * 2 ** len(self.up_stages)

    def forward(self, images: Tensor) -> Tensor:
        """Dense image features.

        Args:
            images: (B, 3, H, W) ImageNet-normalised RGB, H = W = ``image_size``.

        Returns:
            (B, out_channels, S, S) with S = ``output_size``. Other input sizes give the trunk grid
            of that size times 2^len(up_channels), or ``out_size`` when set.
        """
        x = self.pyramid(self.trunk(images))
        x = self.pyramid_dropout(x)
        last = len(self.up_stages) - 1
        for stage_idx, up_stage in enumerate(self.up_stages):
            x = up_stage(x, self.out_size if stage_idx == last else None)
            if stage_idx != last:
                x = self.up_dropout(x)
        return self.final_act(self.final_bn(self.final_conv(x)))


def _trunk_grid_size(image_size: int, strides: Sequence[int]) -> int:
    """Side of the layer4 map: conv1 (7x7/2, pad 3) and the max-pool (3x3/2, pad 1) map n ->
    ceil(n / 2), and a layer with stride s (3x3 with pad = dilation, 1x1 shortcut) maps n -> ceil(n / s)."""
    size = image_size
    for stride in (2, 2, *strides):
        size = (size + stride - 1) // stride
    return size


# ---------------------------------------------------------------------------------------------
# ImageNet weights


class ResNetLoadError(ValueError, MemPoseError):
    """A ResNet-18 weight file is missing, unreadable, or does not match the trunk."""


@dataclass(frozen=True)
class ResNetLoadResult:
    """What :func:`load_resnet18_imagenet` did.

    Attributes:
        loaded: trunk keys copied from the file.
        ignored: file keys skipped on purpose (the classifier ``fc.*``).
        filled: ``*.num_batches_tracked`` keys absent from the file (older torchvision files have
            none) and set to 0.
    """

    loaded: tuple[str, ...]
    ignored: tuple[str, ...]
    filled: tuple[str, ...]


_MODULE_PREFIX = "module."
_MAX_LISTED_KEYS = 5


def _list_keys(keys: Sequence[str]) -> str:
    shown = ", ".join(repr(k) for k in keys[:_MAX_LISTED_KEYS])
    more = f", ... ({len(keys)} in all)" if len(keys) > _MAX_LISTED_KEYS else ""
    return f"[{shown}{more}]"


def _unwrap_state_dict(payload: object, path: str) -> dict[str, Tensor]:
    # Training scripts often save {"state_dict": ...}; unwrap as long as that is all there is to do.
    while isinstance(payload, dict) and "state_dict" in payload and isinstance(payload["state_dict"], dict):
        payload = payload["state_dict"]
    if not isinstance(payload, dict):
        kind = type(payload).__name__
        raise ResNetLoadError(f"{path}: expected a state dict (a dict of tensors), got {kind}")
    non_tensors = [str(k) for k, v in payload.items() if not isinstance(v, Tensor)]
    if non_tensors:
        raise ResNetLoadError(f"{path}: entries that are not tensors: {_list_keys(non_tensors)}")
    # DataParallel / DDP checkpoints prefix every key with "module.".
    return {
        (k[len(_MODULE_PREFIX):] if k.startswith(_MODULE_PREFIX) else k): v for k, v in payload.items()
    }


def load_resnet18_imagenet(module_or_trunk: nn.Module, path: str | os.PathLike) -> ResNetLoadResult:
    """Copy a user-supplied ImageNet ResNet-18 state dict into a trunk, in place.

    Args:
        module_or_trunk: a :class:`PSPResNet18` (its ``trunk`` is loaded) or a :class:`ResNet18`.
        path: a ``torch.save`` file holding the torchvision-layout state dict, either plain, wrapped
            as ``{"state_dict": ...}``, and/or with every key prefixed by ``"module."``.

    Every trunk parameter and BN buffer must be present with the right shape, and no other key may
    be present, except: ``fc.*`` is ignored (the classifier is never loaded, even into a
    :class:`ResNet18` that has one), and missing ``*.num_batches_tracked`` are set to 0.
    The file is read on CPU (``weights_only=True``); values are cast to the trunk's dtype/device.

    Returns:
        :class:`ResNetLoadResult`.

    Raises:
        ResNetLoadError: file missing or unreadable, content not a tensor dict, or missing /
            unexpected / mis-shaped keys (the message names the file and the first offending keys).
        TypeError: ``module_or_trunk`` is neither a PSPResNet18 nor a ResNet18.
    """
    if isinstance(module_or_trunk, PSPResNet18):
        trunk = module_or_trunk.trunk
    elif isinstance(module_or_trunk, ResNet18):
        trunk = module_or_trunk
    else:
        raise TypeError(f"expected a PSPResNet18 or ResNet18, got {type(module_or_trunk).__name__}")
    path_str = os.fspath(path)
    if not os.path.isfile(path_str):
        raise ResNetLoadError(f"{path_str}: ResNet-18 weight file not found")
    try:
        payload = torch.load(path_str, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated zips, foreign or hostile pickles and plain garbage raise different types
        raise ResNetLoadError(f"{path_str}: {load_error_reason(exc)}") from exc
    source = _unwrap_state_dict(payload, path_str)

    # The classifier is never loaded: a trunk that has one keeps its current fc values.
    target = OrderedDict((k, v) for k, v in trunk.state_dict().items() if not k.startswith("fc."))
    ignored = sorted(k for k in source if k.startswith("fc."))
    missing = [k for k in target if k not in source and not k.endswith("num_batches_tracked")]
    unexpected = sorted(k for k in source if k not in target and not k.startswith("fc."))
    misshaped = [
        f"{k!r} file {tuple(source[k].shape)} vs trunk {tuple(target[k].shape)}"
        for k in target
        if k in source and source[k].shape != target[k].shape
    ]
    problems = []
    if missing:
        problems.append(f"missing keys {_list_keys(missing)}")
    if unexpected:
        problems.append(f"unexpected keys {_list_keys(unexpected)}")
    if misshaped:
        shown = "; ".join(misshaped[:_MAX_LISTED_KEYS])
        more = f"; ... ({len(misshaped)} in all)" if len(misshaped) > _MAX_LISTED_KEYS else ""
        problems.append(f"mis-shaped keys [{shown}{more}]")
    if problems:
        raise ResNetLoadError(f"{path_str}: does not match the ResNet-18 trunk: " + "; ".join(problems))

    filled = tuple(k for k in target if k not in source)
    new_state = OrderedDict((k, source[k] if k in source else torch.zeros_like(target[k])) for k in target)
    if trunk.fc is not None:
        new_state.update((f"fc.{k}", v) for k, v in trunk.fc.state_dict().items())
    trunk.load_state_dict(new_state, strict=True)
    loaded = tuple(k for k in target if k in source)
    return ResNetLoadResult(loaded=loaded, ignored=tuple(ignored), filled=filled)


def make_synthetic_resnet18_state_dict(seed: int = 0) -> OrderedDict[str, Tensor]:
    """A random state dict in the torchvision ImageNet ResNet-18 layout (122 entries, with ``fc``).

    Conv/linear weights ~ N(0, 1/fan_in), BN weight ~ U(0.5, 1.5), BN bias and running mean ~
    N(0, 0.1), running var ~ U(0.5, 1.5) (positive), ``num_batches_tracked`` a random 0-dim int64. The same
    seed always gives the same tensors. For tests; nothing here is pretrained.
    """
    generator = torch.Generator().manual_seed(seed)
    template = ResNet18(num_classes=IMAGENET_NUM_CLASSES).state_dict()
    state: OrderedDict[str, Tensor] = OrderedDict()
    for key, value in template.items():
        shape = value.shape
        if key.endswith("num_batches_tracked"):
            state[key] = torch.randint(0, 1000, (), generator=generator, dtype=torch.int64)
        elif key.endswith("running_var") or (key.endswith("weight") and value.dim() == 1):
            state[key] = 0.5 + torch.rand(shape, generator=generator)
        elif key.endswith("running_mean") or key.endswith("bias"):
            state[key] = 0.1 * torch.randn(shape, generator=generator)
        else:  # conv / linear weight
            fan_in = math.prod(shape[1:])
            state[key] = torch.randn(shape, generator=generator) / math.sqrt(fan_in)
    return state
