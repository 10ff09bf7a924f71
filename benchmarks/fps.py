"""Speed of torch eager vs the ONNX pipeline on the same inputs, measured in one process.

    python benchmarks/fps.py [--preset vits14|resnet18|tiny] [--checkpoint CKPT] [--objects K]
                             [--frames F] [--threads T] [--json OUT]

What each number includes (all on already-preprocessed inputs: crop, points and chosen pixels are
made once up front, so image decoding and hole filling are *not* included; see mempose-run's summary
for whole-frame FPS):

* random weights (no ``--checkpoint``) come with a full random memory bank, so the read runs.
* ``torch_ms_per_object``: ``MemPose.forward`` in eval mode (frozen memory) on a batch of K objects,
  including its in-torch FPS chain, divided by K.
* ``onnx_fp32_ms_per_object``: ``PoseSession.predict`` (NumPy FPS chain, encoder, memory, read, pose
  head) on the same K objects, divided by K. ``onnx_int8_ms_per_object`` is null: int8 export is not
  built yet.
* ``ms_per_frame``: the ONNX pipeline for one frame of K objects.
* ``stages_ms``: median per stage of the ONNX pipeline for one frame.
* ``gemm_gflops_ceiling``: a large fp32 matmul in NumPy measured in this run (the machine's ceiling).
* ``first_pose_s``: a fresh Python process starting, importing the runtime, opening the sessions and
  returning the first pose.

Not measured yet (issue 6): counted FLOPs per object and the encoder's achieved GFLOP/s, int8, and
OpenVINO.

Contenders alternate frame by frame after warm-up, so machine noise hits both; compare ratios.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from mempose.export.exporter import export_model, random_valid_inputs
from mempose.model.config import PRESETS, get_preset
from mempose.model.network import MemPose
from mempose.runtime.session import PoseSession


def gemm_gflops(size: int = 2048, repeats: int = 5) -> float:
    a = np.random.default_rng(0).standard_normal((size, size), dtype=np.float32)
    b = np.random.default_rng(1).standard_normal((size, size), dtype=np.float32)
    a @ b
    best = min(_timed(lambda: a @ b) for _ in range(repeats))
    return 2 * size**3 / best / 1e9


def _timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def first_pose_seconds(model_dir: Path, threads: int | None) -> float:
    code = (
        "import numpy as np\n"
        "from mempose.runtime.session import PoseSession\n"
        f"s=PoseSession({str(model_dir)!r}, threads={threads!r})\n"
        "n=s.num_points; z=s.image_size\n"
        "rng=np.random.default_rng(0)\n"
        "pts=(rng.normal(size=(1,n,3))*0.05+[0,0,0.7]).astype(np.float32)\n"
        "s.predict(rng.normal(size=(1,3,z,z)).astype(np.float32), pts, rng.integers(0,z*z,(1,n)), np.array([0]))\n"
    )
    start = time.perf_counter()
    subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return time.perf_counter() - start  # interpreter start, imports, sessions, first pose


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="tiny", choices=sorted(PRESETS))
    parser.add_argument("--checkpoint", default=None, help="use this checkpoint instead of random weights")
    parser.add_argument("--objects", type=int, default=4, help="objects per frame (K)")
    parser.add_argument("--frames", type=int, default=10, help="timed frames per contender")
    parser.add_argument("--threads", type=int, default=None, help="torch and onnxruntime threads")
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    work = Path(tempfile.mkdtemp(prefix="mempose_fps_"))
    if args.checkpoint:
        checkpoint = Path(args.checkpoint)
    else:
        torch.manual_seed(0)
        checkpoint = work / f"{args.preset}.pt"
        fresh = MemPose(get_preset(args.preset))
        if fresh.memory is not None:  # a warm bank, so that the memory read really runs
            with torch.no_grad():
                fresh.memory.bank.normal_()
                fresh.memory.fill.fill_(fresh.memory.length)
        fresh.save_checkpoint(checkpoint)
    report = export_model(checkpoint, work / "model", verify=False, log=lambda _: None)
    model = MemPose.from_checkpoint(checkpoint).eval()
    session = PoseSession(report.out_dir, threads=args.threads)

    rng = np.random.default_rng(0)
    frames = [random_valid_inputs(model, args.objects, rng) for _ in range(args.frames + 2)]
    torch_times, onnx_times, stages = [], [], []
    for i, inputs in enumerate(frames):
        tensors = [torch.from_numpy(inputs[k]) for k in ("rgb", "points", "choose_idx", "category")]
        start = time.perf_counter()
        with torch.no_grad():
            model(*tensors)
        t_torch = time.perf_counter() - start
        start = time.perf_counter()
        got = session.predict(inputs["rgb"], inputs["points"], inputs["choose_idx"], inputs["category"])
        t_onnx = time.perf_counter() - start
        if i >= 2:  # warm-up frames are not counted
            torch_times.append(t_torch)
            onnx_times.append(t_onnx)
            stages.append(got.timing_ms)

    k = args.objects
    result = {
        "preset": model.config.preset,
        "settings": {"objects": k, "frames": args.frames, "threads": args.threads or "default",
                     "checkpoint": str(args.checkpoint) if args.checkpoint else "random weights"},
        "torch_ms_per_object": float(np.median(torch_times)) * 1e3 / k,
        "onnx_fp32_ms_per_object": float(np.median(onnx_times)) * 1e3 / k,
        "onnx_int8_ms_per_object": None,
        "ms_per_frame": float(np.median(onnx_times)) * 1e3,
        "ms_per_frame_spread": [float(np.min(onnx_times)) * 1e3, float(np.max(onnx_times)) * 1e3],
        "stages_ms": {s: float(np.median([st[s] for st in stages])) for s in stages[0]},
        "gemm_gflops_ceiling": gemm_gflops(),
        "first_pose_s": first_pose_seconds(report.out_dir, args.threads),
    }
    result["onnx_speedup_vs_torch"] = result["torch_ms_per_object"] / result["onnx_fp32_ms_per_object"]
    print("| preset | K | torch ms/object | ONNX fp32 ms/object | speed-up | ms/frame | first pose s | GEMM GFLOP/s |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    print(f"| {result['preset']} | {k} | {result['torch_ms_per_object']:.1f} | {result['onnx_fp32_ms_per_object']:.1f} "
          f"| {result['onnx_speedup_vs_torch']:.2f}x | {result['ms_per_frame']:.1f} | {result['first_pose_s']:.2f} "
          f"| {result['gemm_gflops_ceiling']:.0f} |")
    print("stages (median ms per frame): " + ", ".join(f"{s} {v:.1f}" for s, v in result["stages_ms"].items()))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
