"""Parameters per module and per preset, and the memory bank's size (measured on our modules).

    python benchmarks/params.py [--preset P ...] [--json OUT]

Trainable / frozen / total parameters of every top-level module of MemPose, for each preset, plus the
memory buffer's size in entries and bytes. Buffers (BatchNorm statistics, the memory bank) are not
parameters and are not counted as such. The paper's Table "Detailed comparison" figures are shown
beside ours for reference; they are the paper's numbers, not measured here.
"""
from __future__ import annotations

import argparse
import json
import sys

import torch

from mempose.model.config import PRESETS, get_preset
from mempose.model.network import MemPose

# The paper's Table "Detailed comparison" (REAL275): parameters as printed there (M), not measured.
PAPER_PARAMS_M = {"AG-Pose DINOv2": 223, "MemPose DINOv2": 225, "AG-Pose ResNet18": 220, "MemPose ResNet18": 222}


def count(module: torch.nn.Module) -> dict[str, int]:
    trainable = sum(p.numel() for p in module.parameters() if p.requires_grad)
    frozen = sum(p.numel() for p in module.parameters() if not p.requires_grad)
    return {"trainable": trainable, "frozen": frozen, "total": trainable + frozen}


def preset_report(name: str) -> dict:
    torch.manual_seed(0)
    model = MemPose(get_preset(name))
    modules = {child_name: count(child) for child_name, child in model.named_children()}
    report: dict = {"preset": name, "modules": modules, "total": count(model)}
    mem = model.memory
    if mem is not None:
        report["memory_bank"] = {
            "categories": mem.num_categories,
            "length": mem.length,
            "entry_dim": mem.entry_dim,
            "entries": mem.num_categories * mem.length,
            "bytes": mem.bank.numel() * mem.bank.element_size()
            + mem.fill.numel() * mem.fill.element_size()
            + mem.fifo_ptr.numel() * mem.fifo_ptr.element_size(),
        }
    return report


def fmt(n: int) -> str:
    return f"{n / 1e6:.3f} M" if n >= 1e5 else f"{n:,}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", action="append", choices=sorted(PRESETS), help="default: all presets")
    parser.add_argument("--json", default=None, help="also write the numbers as JSON")
    args = parser.parse_args(argv)
    reports = [preset_report(name) for name in (args.preset or list(PRESETS))]
    for rep in reports:
        print(f"\n## preset `{rep['preset']}`\n")
        print("| module | trainable | frozen | total |\n|---|---:|---:|---:|")
        for mod, c in rep["modules"].items():
            print(f"| {mod} | {fmt(c['trainable'])} | {fmt(c['frozen'])} | {fmt(c['total'])} |")
        t = rep["total"]
        print(f"| **all** | **{fmt(t['trainable'])}** | **{fmt(t['frozen'])}** | **{fmt(t['total'])}** |")
        if "memory_bank" in rep:
            mb = rep["memory_bank"]
            print(f"\nmemory bank: {mb['categories']} categories x {mb['length']} entries x {mb['entry_dim']} "
                  f"= {mb['entries']} entries, {mb['bytes']:,} bytes (buffers, not parameters)")
    print("\nFor reference, the paper's Table 'Detailed comparison' (its numbers, not measured here): "
          + ", ".join(f"{k} {v} M" for k, v in PAPER_PARAMS_M.items()))
    if args.json:
        with open(args.json, "w") as handle:
            json.dump({"presets": reports, "paper_params_M": PAPER_PARAMS_M}, handle, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
