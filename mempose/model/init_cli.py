"""``mempose-init``: write a fresh checkpoint (random weights, optionally pretrained backbones).

The starting point for training and what the speed and export tests use::

    mempose-init --preset vits14 --out ckpt.pt --dinov2 dinov2_vits14_pretrain.pth --seed 0
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import torch

from mempose.model.checkpoint import CheckpointError, check_replaceable
from mempose.model.config import PRESETS, get_preset
from mempose.model.network import MemPose


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mempose-init", description=__doc__.splitlines()[0])
    parser.add_argument("--preset", required=True, choices=sorted(PRESETS), help="network preset")
    parser.add_argument("--out", required=True, help="checkpoint path to write (atomically)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing checkpoint at --out")
    parser.add_argument("--dinov2", default=None, help="official dinov2_vits14_pretrain.pth (vits14 preset)")
    parser.add_argument("--resnet18", default=None, help="ImageNet ResNet-18 state dict (resnet18 preset)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random initialisation")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    config = get_preset(args.preset)
    if args.dinov2 and config.image_backbone != "dinov2_vits14":
        print(f"mempose-init: --dinov2 applies to the vits14 preset, not {args.preset}", file=sys.stderr)
        return 2
    if args.resnet18 and config.image_backbone != "resnet18":
        print(f"mempose-init: --resnet18 applies to the resnet18 preset, not {args.preset}", file=sys.stderr)
        return 2
    if os.path.lexists(args.out):
        try:
            if not args.overwrite:
                raise CheckpointError(f"{args.out}: exists; pass --overwrite to replace it")
            check_replaceable(args.out)
        except CheckpointError as exc:
            print(f"mempose-init: {exc}", file=sys.stderr)
            return 2
    torch.manual_seed(args.seed)
    try:
        model = MemPose(config, dinov2_weights=args.dinov2)
        if args.resnet18:
            model.image_branch.load_pretrained_resnet18(args.resnet18)
    except (ValueError, CheckpointError, OSError) as exc:
        print(f"mempose-init: {exc}", file=sys.stderr)
        return 2
    meta = {
        "created_by": "mempose-init",
        "created_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "seed": args.seed,
        "dinov2_weights": args.dinov2,
        "resnet18_weights": args.resnet18,
        "iterations": 0,
        "torch_version": str(torch.__version__),
    }
    model.save_checkpoint(args.out, train_meta=meta)
    n_params = sum(p.numel() for p in model.parameters())
    print(f"wrote {args.out}: preset {args.preset}, {n_params:,} parameters, seed {args.seed}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
