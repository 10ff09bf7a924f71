"""Which encoder branches int8 may cover: accuracy against fp32 and speed, one variant per choice.

    python benchmarks/int8_scopes.py [--preset vits14|tiny|resnet18 | --checkpoint CKPT] [--objects 4]
                                     [--pose-solver regression|umeyama] [--accuracy-objects 64] [--runs 10]
                                     [--threads 2] [--json OUT [--overwrite]]

The export keeps the MatMuls of the point branch, the keypoint detector and the aggregation (GAFA)
in fp32 (``mempose.export.quantize.FP32_SCOPES``). This script measures that choice. It exports the
model once (random weights with a full random bank, as ``fps.py``, or ``--checkpoint``; with
``--pose-solver``, as ``mempose-export --pose-solver``: the shipped tiny.pt is exported with umeyama), then writes
one copy of the model directory per variant, each quantized by the export's own
``quantize_model_dir`` with other fp32 scopes (``force``, so that a variant that fails the check is
kept and measured):

* ``shipped``: the three point-side scopes fp32 (the export's default);
* ``point_int8`` / ``keypoints_int8`` / ``aggregation_int8``: that one scope quantized as well;
* ``all_int8``: no fp32 scope (every MatMul with a constant weight quantized).

Per variant: **accuracy** = the export's int8 check (``compare_sessions``: fp32 and int8 sessions,
frozen memory, on ``--accuracy-objects`` rendered test objects; fraction within 1 deg and 0.5 cm,
rotation median / p95 / max, translation max). A model with random weights says little here: the
trained checkpoint is the real test. **Speed** = the encoder graph alone on one K-object batch of
rendered objects, ``session.run`` wall time, the variants (and fp32) alternating run by run after
two warm-up runs, 50 ms pauses, median over ``--runs``; and the kernel time by branch from an
onnxruntime profile (``fps.encoder_branch_profile``: image, point, keypoints, aggregation, other;
the profile inflates every node a little, the shares are what count). ``point_side_share`` =
(point + keypoints + aggregation) / all kernel time.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from fps import (  # beside this script
    PAUSE_S,
    batches_of,
    benchmark_checkpoint,
    encoder_branch_profile,
    encoder_feeds,
    synthetic_objects,
)

from mempose.conventions import DEFAULT_POSE_SOLVER, POSE_SOLVERS
from mempose.export.exporter import export_model
from mempose.export.quantize import FP32_SCOPES, quantize_model_dir
from mempose.model.config import PRESETS
from mempose.model.network import MemPose
from mempose.runtime.ort_env import configure_global_pool, open_session

POINT_SIDE = {"point_int8": "/point_branch/", "keypoints_int8": "/keypoint_detector/",
              "aggregation_int8": "/aggregation/"}
VARIANTS: dict[str, tuple[str, ...]] = {
    "shipped": FP32_SCOPES,
    **{name: tuple(s for s in FP32_SCOPES if s != scope) for name, scope in POINT_SIDE.items()},
    "all_int8": (),
}
POINT_SIDE_BRANCHES = ("point", "keypoints", "aggregation")


def alternating_encoder_ms(graphs: dict[str, Path], feeds: dict[str, np.ndarray], threads: int,
                           runs: int) -> dict[str, dict[str, float]]:
    """Wall ms of ``session.run`` per graph, the graphs alternating run by run: median, min, max."""
    sessions = {name: open_session(path, threads) for name, path in graphs.items()}
    times: dict[str, list[float]] = {name: [] for name in sessions}
    for i in range(runs + 2):
        for name, session in sessions.items():
            start = time.perf_counter()
            session.run(None, feeds)
            if i >= 2:
                times[name].append((time.perf_counter() - start) * 1e3)
            time.sleep(PAUSE_S)
    return {name: {"median": float(np.median(t)), "min": float(np.min(t)), "max": float(np.max(t))}
            for name, t in times.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="vits14", choices=sorted(PRESETS))
    parser.add_argument("--checkpoint", default=None, help="use this checkpoint instead of random weights")
    parser.add_argument("--objects", type=int, default=4, help="objects per timed batch (K)")
    parser.add_argument("--pose-solver", choices=POSE_SOLVERS, default=DEFAULT_POSE_SOLVER,
                        help="the exported pose solver, as mempose-export's")
    parser.add_argument("--accuracy-objects", type=int, default=64, help="rendered objects of the int8 check")
    parser.add_argument("--runs", type=int, default=10, help="timed encoder runs per variant")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", default=None, help="write the numbers here")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --json file")
    args = parser.parse_args(argv)
    if args.json and Path(args.json).exists() and not args.overwrite:  # before any work
        print(f"int8_scopes.py: --json {args.json} exists; pass --overwrite to replace it", file=sys.stderr)
        return 2
    if min(args.objects, args.accuracy_objects, args.runs, args.threads) < 1:
        print("int8_scopes.py: --objects, --accuracy-objects, --runs and --threads must be >= 1", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    configure_global_pool(args.threads)

    work = Path(tempfile.mkdtemp(prefix="mempose_int8_scopes_"))
    try:
        checkpoint = benchmark_checkpoint(args.preset, args.checkpoint, work)
        fp32_dir = export_model(checkpoint, work / "fp32", verify=False, log=lambda _: None,
                                pose_solver=args.pose_solver).out_dir
        cfg = MemPose.from_checkpoint(checkpoint).config

        from mempose.data.synth import generate

        generate(work / "data", frames=6, seed=100, split="test")
        objects = synthetic_objects(work / "data", 6, cfg.num_points, cfg.image_size, list(cfg.categories))
        batch = batches_of(objects, args.objects, 1)[0]
        npoints = tuple(cfg.sa_npoints)

        results: dict[str, dict] = {}
        graphs = {"fp32": fp32_dir / "encoder.onnx"}
        for name, scopes in VARIANTS.items():
            variant_dir = work / name
            shutil.copytree(fp32_dir, variant_dir)
            report = quantize_model_dir(variant_dir, objects=args.accuracy_objects, force=True,
                                        threads=args.threads, log=lambda _: None, fp32_scopes=scopes)
            accuracy = report.accuracy
            results[name] = {"fp32_scopes": list(scopes), "quantized": report.kept,
                             "nothing_to_quantize": report.nothing}
            if not report.kept:
                continue
            results[name]["accuracy"] = {key: accuracy[key] for key in
                                         ("objects", "fraction_within", "passed", "rotation_deg", "translation_cm")}
            graphs[name] = variant_dir / "encoder.int8.onnx"

        feeds = encoder_feeds(batch, npoints)
        wall = alternating_encoder_ms(graphs, feeds, args.threads, args.runs)
        for name, path in graphs.items():
            profile = encoder_branch_profile(path, batch, npoints, args.threads, min(args.runs, 6))
            side = sum(profile["ms_per_run"][b] for b in POINT_SIDE_BRANCHES)
            results.setdefault(name, {}).update(
                encoder_ms=wall[name], branch_kernel_ms=profile["ms_per_run"],
                point_side_share=side / profile["total_kernel_ms"] if profile["total_kernel_ms"] else None)
    finally:
        shutil.rmtree(work, ignore_errors=True)

    print(f"{args.checkpoint or args.preset + ' (random weights)'}, {args.pose_solver} pose solver, "
          f"{args.objects} objects per run, "
          f"{args.threads} threads, accuracy on {args.accuracy_objects} objects")
    print("| variant | within 1 deg / 0.5 cm | rotation median / p95 / max (deg) | translation max (cm) | "
          "encoder ms (median, min-max) | vs shipped | image / point / keypoints / aggregation / other "
          "kernel ms | point-side share |")
    print("|---|---:|---|---:|---:|---:|---|---:|")
    shipped_ms = results["shipped"]["encoder_ms"]["median"] if "encoder_ms" in results.get("shipped", {}) else None
    for name, r in results.items():
        if "encoder_ms" not in r:
            print(f"| {name} | nothing to quantize | | | | | | |")
            continue
        acc = r.get("accuracy")
        within = f"{100 * acc['fraction_within']:.1f} %" if acc else "(reference)"
        rot = (f"{acc['rotation_deg']['median']:.3f} / {acc['rotation_deg']['p95']:.3f} / "
               f"{acc['rotation_deg']['max']:.3f}") if acc else ""
        shift = f"{acc['translation_cm']['max']:.3f}" if acc else ""
        ms = r["encoder_ms"]
        ratio = f"{ms['median'] / shipped_ms:.2f}" if shipped_ms else ""
        kernel = " / ".join(f"{r['branch_kernel_ms'][b]:.1f}" for b in ("image", *POINT_SIDE_BRANCHES, "other"))
        print(f"| {name} | {within} | {rot} | {shift} | {ms['median']:.1f} ({ms['min']:.1f}-{ms['max']:.1f}) | "
              f"{ratio} | {kernel} | {100 * r['point_side_share']:.1f} % |")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "variants": results}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
