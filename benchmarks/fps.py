"""Speed of torch eager vs the ONNX pipeline on the same inputs, measured in one process.

    python benchmarks/fps.py [--preset vits14|resnet18|tiny] [--checkpoint CKPT] [--objects K]
                             [--frames F] [--threads T] [--int8] [--openvino] [--json OUT [--overwrite]]

Prints a markdown table and writes JSON. What every number includes:

* **Inputs.** Synthetic test frames rendered by ``mempose.data.synth`` (seed 100, held-out split),
  read back from PNG files. Their objects are preprocessed once (crop, hole filling, point sampling)
  and packed into batches of exactly K objects: the per-object contenders all see the same K-object
  batches. Random weights (no ``--checkpoint``) come with a full random memory bank, so the memory
  read really runs.
* ``torch_ms_per_object``: ``MemPose.forward`` in eval mode (frozen memory), the reference, on a
  K-object batch, including its torch FPS chain, divided by K. ``torch.set_num_threads(T)``.
* ``onnx_fp32_ms_per_object`` / ``onnx_int8_ms_per_object`` / ``openvino_fp32_ms_per_object`` /
  ``openvino_bf16_ms_per_object``: ``PoseSession.predict`` on the same batch (NumPy FPS chain,
  encoder graph, memory, read graph, pose-head graph), divided by K. int8 is null unless ``--int8``
  (the export's ``--int8`` graphs); OpenVINO is null unless ``--openvino`` and it is installed;
  its bf16 contender compiles the encoder's image backbone in bfloat16 (AMX / AVX512-BF16; f32
  elsewhere) and the rest of the encoder, memory read and pose head in f32.
* ``accuracy_vs_fp32``: for every contender that is not fp32, pose differences against the
  onnxruntime fp32 session on ``--accuracy-objects`` rendered test objects (``compare_sessions``,
  the export's int8 check): rotation (deg), translation and size (cm), and the fraction within 1 deg
  and 0.5 cm. ``encoder_gflops_effective``: the fp32 FLOP count over each contender's encoder time.
* Contenders alternate batch by batch after 2 warm-up batches, with a 50 ms pause between calls:
  onnxruntime's pool threads spin for a moment after a run and would otherwise slow whatever runs
  next. Medians over F batches; ``*_spread_ms`` gives min and max.
* ``ms_per_frame`` and ``stages_ms``: whole frames through ``mempose-run``'s own code path
  (``Runner.process``: read the PNGs, preprocess every object, FPS, encoder, memory update, memory
  read, pose head, postprocess = poses, results pickle and poses.jsonl line written and fsynced),
  fp32, frozen memory; ``objects_per_frame`` says how many objects those frames hold.
  ``ms_per_frame_int8`` / ``stages_ms_int8``: the same frames with the int8 session (``--int8``).
  ``outside_graphs_share``: per precision, the median over frames of (preprocess, which includes
  reading the files, + sampling + postprocess, which includes writing) / the whole frame.
  ``stages_ms_update`` is the same with the updating memory (update before read);
  ``memory_share_update`` = (memory update + read) / whole frame in that mode.
* ``encoder_gflop_per_object``: MatMul/Gemm/Conv FLOPs of ``encoder.onnx`` counted from one real run
  (``benchmarks/flops.py``); ``encoder_gflops_achieved`` = counted FLOPs of a K-object batch /
  median encoder-stage time of that batch; ``gemm_gflops_ceiling`` = the best of a 2048^3 fp32
  matmul in torch, NumPy and onnxruntime (constant B), measured in this run with T threads;
  ``encoder_fraction_of_ceiling`` is their ratio.
* ``encoder_branches``: an onnxruntime profile (``SessionOptions.enable_profiling``) of each
  onnxruntime contender's encoder graph on the first K-object batch, after one warm-up run: the
  kernel time of its nodes summed by branch, a node's branch being the top-level module scope of
  its exported name (``/point_branch/sa_layers.0/...``): ``image_branch`` = image, ``point_branch`` =
  point, ``keypoint_detector`` = keypoints, ``aggregation`` = aggregation (GAFA); everything else
  (memory-entry MLP, centring, nodes onnxruntime inserts, such as layout reorders) is "other".
  ms per run (median over the profiled runs), share of the summed kernel time and the op types
  that take most of each branch. Profiling adds a little overhead per node; the shares are what
  count.
* ``per_frame_stages``: the per-frame work outside the graphs, old and new functions on the same
  frames (results checked identical): hole filling of the whole frame (``prepare_depth``) against
  only the column strips the objects' crops depend on (``prepare_depth_regions``), and the FPS chain
  of a frame's object clouds cloud by cloud level by level (``fps_index_chain_by_level`` per cloud),
  as one stack level by level, and as one stack in one pass (``fps_index_chain``, the runtime's).
  Medians over the frames, each timed once.
* ``first_pose_s``: a fresh ``python`` process: interpreter start, ``import`` of the runtime,
  manifest and hash check, session creation, one preprocessed object and its pose, timed from
  spawn until the child reports the pose (onnxruntime fp32, the default);
  ``first_pose_s_openvino_bf16`` the same with ``--openvino``'s bf16 sessions.
"""
from __future__ import annotations

import argparse
import json
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch
from flops import count_graph_flops  # benchmarks/flops.py, beside this script

from mempose.data.preprocess import (
    InstanceError,
    instance_inputs,
    prepare_depth,
    prepare_depth_regions,
    square_crop_box,
)
from mempose.eval.parity import compare_sessions, rendered_test_batches
from mempose.export.exporter import export_model
from mempose.geometry.fps import fps_index_chain, fps_index_chain_by_level
from mempose.model.config import PRESETS, get_preset
from mempose.model.network import MemPose
from mempose.runtime.ort_env import configure_global_pool, open_session
from mempose.runtime.runner import Runner, open_source
from mempose.runtime.session import PoseSession

CONTENDERS = {"onnx_fp32": "onnxruntime fp32", "onnx_int8": "onnxruntime int8",
              "openvino_fp32": "OpenVINO fp32", "openvino_bf16": "OpenVINO bf16 backbone"}
PAUSE_S = 0.05  # lets onnxruntime's spinning pool threads go idle before the next contender
UNVERIFIED = {"allow_unverified": True}  # the benchmark exports with verify=False: speed, not accuracy
# Encoder branches by the top-level module scope of the exported node names (MemPose's attributes).
ENCODER_BRANCHES = {"image_branch": "image", "point_branch": "point", "keypoint_detector": "keypoints",
                    "aggregation": "aggregation"}
OTHER_BRANCH = "other"
ENCODER_GRAPHS = {"onnx_fp32": "encoder.onnx", "onnx_int8": "encoder.int8.onnx"}
# The per-frame work outside the graphs (Runner stages: preprocess includes reading the files,
# postprocess writing the outputs)
OUTSIDE_GRAPH_STAGES = ("preprocess", "sampling", "postprocess")


def _timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def gemm_ceilings(threads: int, size: int = 2048, repeats: int = 5) -> dict[str, float]:
    """fp32 GFLOP/s of one size^3 matmul (best of ``repeats``) in torch, NumPy and onnxruntime."""
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(0)
    a = rng.standard_normal((size, size), dtype=np.float32)
    b = rng.standard_normal((size, size), dtype=np.float32)
    flop = 2 * size**3
    out = {}
    ta, tb = torch.from_numpy(a), torch.from_numpy(b)
    ta @ tb
    out["torch"] = flop / min(_timed(lambda: ta @ tb) for _ in range(repeats)) / 1e9
    a @ b
    out["numpy"] = flop / min(_timed(lambda: a @ b) for _ in range(repeats)) / 1e9
    node = helper.make_node("MatMul", ["a", "b"], ["c"])
    graph = helper.make_graph([node], "gemm", [helper.make_tensor_value_info("a", TensorProto.FLOAT, [size, size])],
                              [helper.make_tensor_value_info("c", TensorProto.FLOAT, [size, size])],
                              initializer=[numpy_helper.from_array(b, "b")])
    session = open_session(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString(),
                           threads)
    session.run(None, {"a": a})
    time.sleep(PAUSE_S)
    out["onnxruntime"] = flop / min(_timed(lambda: session.run(None, {"a": a})) for _ in range(repeats)) / 1e9
    return out


def branch_of(node_name: str) -> str:
    """Encoder branch of an exported node name: its first scope ``/point_branch/...``, else other.
    onnxruntime names a node it fused from exported ones ``fused /aggregation/...``: its scope counts."""
    node_name = node_name.removeprefix("fused ")
    scope = node_name.split("/")[1] if node_name.startswith("/") else ""
    return ENCODER_BRANCHES.get(scope, OTHER_BRANCH)


def benchmark_checkpoint(preset: str, checkpoint: str | None, work: Path) -> Path:
    """``checkpoint``, or (None) a fresh ``preset`` model with seed-0 random weights saved under ``work``."""
    if checkpoint:
        return Path(checkpoint)
    torch.manual_seed(0)
    path = work / f"{preset}.pt"
    fresh = MemPose(get_preset(preset))
    if fresh.memory is not None:  # a warm bank, so that the memory read really runs
        with torch.no_grad():
            fresh.memory.bank.normal_()
            fresh.memory.fill.fill_(fresh.memory.length)
    fresh.save_checkpoint(path)
    return path


def encoder_feeds(batch: dict[str, np.ndarray], npoints: tuple[int, ...]) -> dict[str, np.ndarray]:
    """The encoder graph's inputs for a batch: its rgb, points and choose_idx plus their FPS chain."""
    feeds = {key: batch[key] for key in ("rgb", "points", "choose_idx")}
    for level, idx in enumerate(fps_index_chain(batch["points"], npoints)):
        feeds[f"fps_idx{level}"] = idx
    return feeds


def encoder_branch_profile(graph: Path, batch: dict[str, np.ndarray], npoints: tuple[int, ...], threads: int,
                           runs: int) -> dict:
    """Kernel time of one encoder graph by branch, from an onnxruntime profile of ``runs`` runs (after
    one warm-up run): ms per run (median), share of the summed node time, top op types per branch."""
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.log_severity_level = 3
    options.enable_profiling = True
    options.profile_file_prefix = str(Path(tempfile.mkdtemp(prefix="mempose_profile_")) / "encoder")
    session = open_session(graph, threads, options)
    feeds = encoder_feeds(batch, npoints)
    for _ in range(runs + 1):
        session.run(None, feeds)
        time.sleep(PAUSE_S)
    profile = Path(session.end_profiling())
    events = json.loads(profile.read_text())
    profile.unlink()
    windows = sorted((e["ts"], e["ts"] + e["dur"]) for e in events if e.get("cat") == "Session"
                     and e.get("name") == "model_run")[1:]  # the first run is the warm-up
    per_run = [{branch: 0.0 for branch in [*ENCODER_BRANCHES.values(), OTHER_BRANCH]} for _ in windows]
    by_op: dict[str, dict[str, float]] = {}
    for event in events:
        name = event.get("name", "")
        if event.get("cat") != "Node" or not name.endswith("_kernel_time"):
            continue
        run = next((i for i, (start, stop) in enumerate(windows) if start <= event["ts"] < stop), None)
        if run is None:
            continue
        branch = branch_of(name)
        per_run[run][branch] += event["dur"] / 1e3
        ops = by_op.setdefault(branch, {})
        op = event.get("args", {}).get("op_name", "?")
        ops[op] = ops.get(op, 0.0) + event["dur"] / 1e3 / len(windows)
    ms = {branch: float(np.median([r[branch] for r in per_run])) for branch in per_run[0]}
    total = sum(ms.values())
    return {"runs": len(windows), "ms_per_run": ms, "total_kernel_ms": total,
            "share": {branch: (v / total if total else None) for branch, v in ms.items()},
            "top_ops_ms": {branch: dict(sorted(ops.items(), key=lambda x: -x[1])[:4]) for branch, ops in by_op.items()}}


def per_frame_stages(data_dir: Path, frames: int, num_points: int, image_size: int,
                     npoints: tuple[int, ...]) -> dict:
    """Per-frame work outside the graphs, old vs new functions on the same frames (checked identical)."""
    source = open_source(str(data_dir), "auto", None, None)
    rng = np.random.default_rng(0)
    times: dict[str, list[float]] = {"fill_whole_frame": [], "fill_crop_strips": [], "fps_per_cloud_by_level": [],
                                     "fps_stack_by_level": [], "fps_stack_one_pass": []}
    objects = []
    for name in source.names[:frames]:
        frame = source.read(name)
        full = prepare_depth(frame.depth_m)
        crops = []
        for inst in frame.instances:
            try:
                crops.append(square_crop_box(inst.bbox, frame.depth_m.shape))
            except InstanceError:
                continue
        times["fill_whole_frame"].append(_timed(lambda: prepare_depth(frame.depth_m)))
        holder = {}
        times["fill_crop_strips"].append(_timed(lambda: holder.update(strips=prepare_depth_regions(frame.depth_m,
                                                                                                    crops))))
        for y1, x1, y2, x2 in crops:
            if not np.array_equal(holder["strips"][y1:y2, x1:x2], full[y1:y2, x1:x2]):
                raise RuntimeError(f"{name}: the crop strips' fill differs from the whole frame's in {crops}")
        clouds = []
        for inst in frame.instances:
            try:
                clouds.append(instance_inputs(frame.rgb, full, frame.mask_of(inst), inst.bbox, frame.intrinsics,
                                              num_points=num_points, image_size=image_size, rng=rng,
                                              fill_holes=False)["points"])
            except InstanceError:
                continue
        if not clouds:
            continue
        objects.append(len(clouds))
        stack = np.stack(clouds)
        chains = {}
        times["fps_per_cloud_by_level"].append(_timed(lambda: chains.update(
            per_cloud=[fps_index_chain_by_level(cloud, npoints) for cloud in clouds])))
        times["fps_stack_by_level"].append(_timed(lambda: chains.update(by_level=fps_index_chain_by_level(stack,
                                                                                                           npoints))))
        times["fps_stack_one_pass"].append(_timed(lambda: chains.update(one_pass=fps_index_chain(stack, npoints))))
        for level in range(len(npoints)):
            per_cloud = np.stack([chain[level] for chain in chains["per_cloud"]])
            if not (np.array_equal(chains["one_pass"][level], per_cloud)
                    and np.array_equal(chains["by_level"][level], per_cloud)):
                raise RuntimeError(f"{name}: FPS chains differ at level {level}")
    return {"frames": len(times["fill_whole_frame"]), "objects_per_frame": float(np.mean(objects)) if objects else 0.0,
            "identical": True,  # every frame was checked above; a difference raises
            "ms": {stage: median_ms(v) if v else None for stage, v in times.items()},
            "spread_ms": {stage: [min(v) * 1e3, max(v) * 1e3] if v else None for stage, v in times.items()}}


def first_pose_seconds(model_dir: Path, threads: int | None, sample: dict[str, np.ndarray], **session_kwargs) -> float:
    """Spawn -> first pose of a fresh process (imports, manifest + hashes, sessions, one predict)."""
    arrays = Path(tempfile.mkdtemp(prefix="mempose_first_")) / "object.npz"
    np.savez(arrays, **sample)
    code = (
        "import numpy as np, sys\n"
        "from mempose.runtime.session import PoseSession\n"
        f"s = PoseSession({str(model_dir)!r}, threads={threads!r}, **{ {**UNVERIFIED, **session_kwargs}!r})\n"
        f"d = np.load({str(arrays)!r})\n"
        "s.predict(d['rgb'], d['points'], d['choose_idx'], d['category'])\n"
        "print('pose', flush=True)\n"
    )
    start = time.perf_counter()
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = child.stdout.readline()
    elapsed = time.perf_counter() - start
    _, err = child.communicate()
    if line.strip() != "pose":
        raise RuntimeError(f"first-pose child failed: {err}")
    return elapsed


def synthetic_objects(data_dir: Path, frames: int, num_points: int, image_size: int,
                      categories: list[str]) -> list[dict[str, np.ndarray]]:
    """Preprocessed objects (one dict each) from rendered test frames, read back from disk."""
    source = open_source(str(data_dir), "auto", None, None)
    rng = np.random.default_rng(0)
    objects = []
    for name in source.names[:frames]:
        frame = source.read(name)
        depth = prepare_depth(frame.depth_m)
        for inst in frame.instances:
            try:
                prepared = instance_inputs(frame.rgb, depth, frame.mask_of(inst), inst.bbox, frame.intrinsics,
                                           num_points=num_points, image_size=image_size, rng=rng, fill_holes=False)
            except ValueError:
                continue  # too few valid pixels: mempose-run reports and skips such objects too
            objects.append({"rgb": prepared["rgb"], "points": prepared["points"],
                            "choose_idx": prepared["choose_idx"],
                            "category": np.int64(categories.index(inst.category))})
    return objects


def batches_of(objects: list[dict], size: int, count: int) -> list[dict[str, np.ndarray]]:
    """``count`` batches of exactly ``size`` objects, cycling through ``objects``."""
    out = []
    for b in range(count):
        picked = [objects[(b * size + k) % len(objects)] for k in range(size)]
        out.append({key: np.stack([o[key] for o in picked]) for key in picked[0]})
    return out


def whole_frames(session: PoseSession, data_dir: Path, out_dir: Path, repeats: int) -> tuple[list[float], dict, dict]:
    """Frames through mempose-run's Runner: (frame seconds, per-stage ms lists, counts)."""
    source = open_source(str(data_dir), "auto", None, None)
    out_dir.mkdir(parents=True, exist_ok=True)
    runner = Runner(session, source, out_dir, vis=False)
    try:
        names = source.names
        runner.process(0, names[0])  # warm-up, not counted
        runner.frame_seconds.clear()
        runner.timings = {s: [] for s in runner.timings}
        runner.counts = {k: 0 for k in runner.counts}
        for index in range(repeats):
            runner.process(index + 1, names[index % len(names)])
            time.sleep(PAUSE_S)
    finally:
        runner.close()
    return runner.frame_seconds, runner.timings, runner.counts


def median_ms(values: list[float]) -> float:
    return float(np.median(values)) * 1e3


def outside_graphs_share(frame_seconds: list[float], stage_ms: dict[str, list[float]]) -> float:
    """Median over frames of (reading + preprocessing + sampling + writing) / the whole frame."""
    if any(len(stage_ms[s]) != len(frame_seconds) for s in OUTSIDE_GRAPH_STAGES):
        raise RuntimeError("a benchmark frame failed (its stages were not timed)")
    outside = np.sum([stage_ms[s] for s in OUTSIDE_GRAPH_STAGES], axis=0)
    return float(np.median(outside / (np.asarray(frame_seconds) * 1e3)))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="tiny", choices=sorted(PRESETS))
    parser.add_argument("--checkpoint", default=None, help="use this checkpoint instead of random weights")
    parser.add_argument("--objects", type=int, default=4, help="objects per batch (K)")
    parser.add_argument("--frames", type=int, default=10, help="timed batches / frames per contender")
    parser.add_argument("--threads", type=int, default=2, help="torch and onnxruntime threads")
    parser.add_argument("--int8", action="store_true", help="also export and time the int8 graphs")
    parser.add_argument("--openvino", action="store_true", help="also time the OpenVINO backend")
    parser.add_argument("--accuracy-objects", type=int, default=32,
                        help="rendered objects on which int8 / bf16 poses are compared with fp32 (0: skip)")
    parser.add_argument("--json", default=None, help="write the numbers here (benchmarks/targets.py reads them)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --json file")
    args = parser.parse_args(argv)
    if args.json and Path(args.json).exists() and not args.overwrite:  # before any work
        print(f"fps.py: --json {args.json} exists; pass --overwrite to replace it", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    configure_global_pool(args.threads)  # before the export's own checks open sessions

    work = Path(tempfile.mkdtemp(prefix="mempose_fps_"))
    checkpoint = benchmark_checkpoint(args.preset, args.checkpoint, work)
    export_kwargs = {"int8": True} if args.int8 else {}
    report = export_model(checkpoint, work / "model", verify=False, log=lambda _: None, **export_kwargs)
    model = MemPose.from_checkpoint(checkpoint).eval()
    cfg = model.config

    from mempose.data.synth import generate

    data_dir = work / "data"
    generate(data_dir, frames=max(6, args.frames), seed=100, split="test")
    objects = synthetic_objects(data_dir, max(6, args.frames), cfg.num_points, cfg.image_size, list(cfg.categories))
    batches = batches_of(objects, args.objects, args.frames + 2)

    sessions: dict[str, PoseSession] = {"onnx_fp32": PoseSession(report.out_dir, threads=args.threads, **UNVERIFIED)}
    if args.int8:
        sessions["onnx_int8"] = PoseSession(report.out_dir, threads=args.threads, precision="int8", **UNVERIFIED)
    if args.openvino:
        try:
            sessions["openvino_fp32"] = PoseSession(report.out_dir, threads=args.threads, backend="openvino",
                                                    **UNVERIFIED)
            sessions["openvino_bf16"] = PoseSession(report.out_dir, threads=args.threads, backend="openvino",
                                                    precision="bf16", **UNVERIFIED)
        except ImportError as exc:
            print(f"OpenVINO not measured: {exc}")

    times: dict[str, list[float]] = {"torch": [], **{name: [] for name in sessions}}
    stages: dict[str, list[dict]] = {name: [] for name in sessions}
    for i, batch in enumerate(batches):
        tensors = [torch.from_numpy(batch[k]) for k in ("rgb", "points", "choose_idx", "category")]
        with torch.no_grad():
            elapsed = _timed(lambda: model(*tensors))
        if i >= 2:
            times["torch"].append(elapsed)
        time.sleep(PAUSE_S)
        for name, session in sessions.items():
            holder = {}
            elapsed = _timed(lambda: holder.update(pose=session.predict(batch["rgb"], batch["points"],
                                                                        batch["choose_idx"], batch["category"])))
            if i >= 2:
                times[name].append(elapsed)
                stages[name].append(holder["pose"].timing_ms)
            time.sleep(PAUSE_S)

    k = args.objects
    fp32 = sessions["onnx_fp32"]
    frame_s, frame_stages, counts = whole_frames(fp32, data_dir, work / "run", args.frames)
    int8_frames = (whole_frames(sessions["onnx_int8"], data_dir, work / "run_int8", args.frames)
                   if "onnx_int8" in sessions else None)
    update_session = PoseSession(report.out_dir, threads=args.threads, memory_mode="update", **UNVERIFIED)
    frame_s_upd, frame_stages_upd, _ = whole_frames(update_session, data_dir, work / "run_update", args.frames)

    feeds = encoder_feeds({key: batches[0][key][:1] for key in ("rgb", "points", "choose_idx")},
                          tuple(cfg.sa_npoints))
    flops = count_graph_flops(report.out_dir / "encoder.onnx", feeds)
    encoder_ms = float(np.median([st["encoder"] for st in stages["onnx_fp32"]]))
    ceilings = gemm_ceilings(args.threads)
    profile_runs = max(3, min(args.frames, 10))
    branches = {name: encoder_branch_profile(report.out_dir / graph, batches[0], tuple(cfg.sa_npoints), args.threads,
                                             profile_runs)
                for name, graph in ENCODER_GRAPHS.items() if name in sessions}
    frame_stages_new = per_frame_stages(data_dir, max(6, args.frames), cfg.num_points, cfg.image_size,
                                        tuple(cfg.sa_npoints))
    sample = {key: batches[0][key][:1] for key in ("rgb", "points", "choose_idx", "category")}

    def per_object(name: str) -> float | None:
        return median_ms(times[name]) / k if times.get(name) else None

    def spread(name: str) -> list[float] | None:
        return [min(times[name]) * 1e3 / k, max(times[name]) * 1e3 / k] if times.get(name) else None

    total_upd = median_ms(frame_s_upd)
    result = {
        "preset": cfg.preset,
        "settings": {"objects_per_batch": k, "batches": args.frames, "threads": args.threads,
                     "checkpoint": str(args.checkpoint) if args.checkpoint else "random weights, full random bank",
                     "inputs": "synthetic test frames (mempose.data.synth, seed 100), read from PNG",
                     "torch": torch.__version__, "machine": platform.processor() or platform.machine()},
        "torch_ms_per_object": per_object("torch"),
        "onnx_fp32_ms_per_object": per_object("onnx_fp32"),
        "onnx_int8_ms_per_object": per_object("onnx_int8"),
        "openvino_fp32_ms_per_object": per_object("openvino_fp32"),
        "openvino_bf16_ms_per_object": per_object("openvino_bf16"),
        "spread_ms_per_object": {name: spread(name) for name in times if times[name]},
        "ms_per_frame": median_ms(frame_s),
        "frames_per_second": 1.0 / float(np.median(frame_s)),
        "objects_per_frame": counts["objects"] / max(1, counts["frames"]),
        "stages_ms": {s: float(np.median(v)) for s, v in frame_stages.items() if v},
        "stages_ms_update": {s: float(np.median(v)) for s, v in frame_stages_upd.items() if v},
        "ms_per_frame_int8": median_ms(int8_frames[0]) if int8_frames else None,
        "stages_ms_int8": ({s: float(np.median(v)) for s, v in int8_frames[1].items() if v}
                           if int8_frames else None),
        "outside_graphs_stages": list(OUTSIDE_GRAPH_STAGES),
        "outside_graphs_share": {name: outside_graphs_share(*frames[:2])
                                 for name, frames in (("onnx_fp32", (frame_s, frame_stages)),
                                                      ("onnx_int8", int8_frames)) if frames},
        "memory_share_update": (float(np.median(frame_stages_upd["memory_update"]))
                                + float(np.median(frame_stages_upd["memory_read"]))) / total_upd,
        "batch_stages_ms": {name: {s: float(np.median([st[s] for st in stage_list])) for s in stage_list[0]}
                            for name, stage_list in stages.items() if stage_list},
        "encoder_gflop_per_object": flops.gflop,
        "encoder_gflop_by_module": {m: v / 1e9 for m, v in sorted(flops.by_module.items(), key=lambda x: -x[1])},
        "encoder_gflops_achieved": flops.gflop * k / (encoder_ms / 1e3),
        "gemm_gflops_by_library": ceilings,
        "gemm_gflops_ceiling": max(ceilings.values()),
        "first_pose_s": first_pose_seconds(report.out_dir, args.threads, sample),
        "first_pose_s_openvino_bf16": (first_pose_seconds(report.out_dir, args.threads, sample, backend="openvino",
                                                          precision="bf16") if "openvino_bf16" in sessions else None),
    }
    result["encoder_branches"] = branches
    result["per_frame_stages"] = frame_stages_new
    result["encoder_fraction_of_ceiling"] = result["encoder_gflops_achieved"] / result["gemm_gflops_ceiling"]
    result["encoder_gflops_effective"] = {name: flops.gflop * k / (float(np.median([st["encoder"] for st in sl])) / 1e3)
                                          for name, sl in stages.items() if sl}
    result["accuracy_vs_fp32"] = {}
    if args.accuracy_objects > 0 and len(sessions) > 1:
        rendered = list(rendered_test_batches(args.accuracy_objects, fp32.num_points, fp32.image_size,
                                              fp32.categories))  # once for every contender
        for name, session in sessions.items():
            if name != "onnx_fp32":
                record = compare_sessions(fp32, session, objects=args.accuracy_objects, batches=rendered)
                record.pop("per_object")
                result["accuracy_vs_fp32"][name] = record
    for name in CONTENDERS:
        value = result[f"{name}_ms_per_object"]
        result[f"{name}_speedup_vs_torch"] = result["torch_ms_per_object"] / value if value else None

    def cell(value, fmt="{:.1f}"):
        return "-" if value is None else fmt.format(value)

    print(f"\n### {cfg.preset}, K = {k} objects per batch, {args.threads} threads, {args.frames} batches\n")
    print("| contender | ms / object (median) | min-max | vs torch eager |")
    print("|---|---:|---:|---:|")
    print(f"| torch eager fp32 (reference) | {cell(result['torch_ms_per_object'])} | "
          f"{cell(spread('torch')[0])}-{cell(spread('torch')[1])} | 1.00x |")
    for name, label in CONTENDERS.items():
        if result[f"{name}_ms_per_object"] is not None:
            lo, hi = spread(name)
            print(f"| {label} | {cell(result[f'{name}_ms_per_object'])} | {cell(lo)}-{cell(hi)} | "
                  f"{cell(result[f'{name}_speedup_vs_torch'], '{:.2f}x')} |")
    print(f"\nwhole frame (mempose-run path, fp32, frozen): {result['ms_per_frame']:.1f} ms = "
          f"{result['frames_per_second']:.2f} FPS at {result['objects_per_frame']:.2f} objects/frame")
    print("stages (median ms per frame): " + ", ".join(f"{s} {v:.1f}" for s, v in result["stages_ms"].items()))
    if int8_frames:
        print(f"whole frame, int8: {result['ms_per_frame_int8']:.1f} ms; stages: "
              + ", ".join(f"{s} {v:.1f}" for s, v in result["stages_ms_int8"].items()))
    print("work outside the graphs (" + " + ".join(OUTSIDE_GRAPH_STAGES) + ") per frame: "
          + ", ".join(f"{CONTENDERS[n]} {100 * v:.1f} %" for n, v in result["outside_graphs_share"].items()))
    print(f"updating memory: update + read = {100 * result['memory_share_update']:.2f} % of the frame")
    print(f"encoder: {result['encoder_gflop_per_object']:.2f} GFLOP/object counted, "
          f"{result['encoder_gflops_achieved']:.0f} GFLOP/s achieved = "
          f"{100 * result['encoder_fraction_of_ceiling']:.0f} % of the measured fp32 GEMM ceiling "
          f"{result['gemm_gflops_ceiling']:.0f} GFLOP/s ("
          + ", ".join(f"{lib} {v:.0f}" for lib, v in ceilings.items()) + ")")
    effective = ", ".join(f"{CONTENDERS[n]} {v:.0f}" for n, v in result["encoder_gflops_effective"].items())
    print(f"encoder, effective GFLOP/s (fp32 FLOP count / encoder time): {effective}")
    if branches:
        names = list(branches)
        print(f"\n| encoder branch (onnxruntime profile, K = {k}) | "
              + " | ".join(f"{CONTENDERS[n]} ms / run | share" for n in names) + " | top ops (" + CONTENDERS[names[-1]]
              + ", ms / run) |")
        print("|---|" + "---:|---:|" * len(names) + "---|")
        for branch in [*ENCODER_BRANCHES.values(), OTHER_BRANCH]:
            cells = " | ".join(f"{branches[n]['ms_per_run'][branch]:.1f} | {100 * (branches[n]['share'][branch] or 0):.0f} %"
                               for n in names)
            ops = ", ".join(f"{op} {v:.1f}" for op, v in branches[names[-1]]["top_ops_ms"].get(branch, {}).items())
            print(f"| {branch} | {cells} | {ops} |")
        print("| all nodes | " + " | ".join(f"{branches[n]['total_kernel_ms']:.1f} | 100 %" for n in names) + " | |")
    stage_ms = frame_stages_new["ms"]
    print(f"\n| per-frame stage ({frame_stages_new['frames']} frames, {frame_stages_new['objects_per_frame']:.1f} "
          "objects each; results identical) | current | new | new / current |")
    print("|---|---:|---:|---:|")
    for label, old, new in (("hole filling: whole frame -> the crops' column strips", "fill_whole_frame",
                             "fill_crop_strips"),
                            ("FPS chain: per cloud, level by level -> stack, one pass", "fps_per_cloud_by_level",
                             "fps_stack_one_pass"),
                            ("FPS chain: stack, level by level -> stack, one pass", "fps_stack_by_level",
                             "fps_stack_one_pass")):
        if stage_ms[old] is not None and stage_ms[new] is not None:
            print(f"| {label} | {stage_ms[old]:.1f} ms | {stage_ms[new]:.1f} ms | {stage_ms[new] / stage_ms[old]:.2f} |")
    print(f"\nprocess start to first pose: {result['first_pose_s']:.2f} s (onnxruntime fp32)"
          + (f", {result['first_pose_s_openvino_bf16']:.2f} s (OpenVINO bf16 backbone)"
             if result["first_pose_s_openvino_bf16"] else ""))
    if result["accuracy_vs_fp32"]:
        print("\n| poses vs onnxruntime fp32 | objects | rotation deg median / max | translation cm median / max "
              "| within 1 deg and 0.5 cm |")
        print("|---|---:|---:|---:|---:|")
        for name, acc in result["accuracy_vs_fp32"].items():
            rot, trans = acc["rotation_deg"], acc["translation_cm"]
            print(f"| {CONTENDERS[name]} | {acc['objects']} | {rot['median']:.3f} / {rot['max']:.3f} | "
                  f"{trans['median']:.4f} / {trans['max']:.4f} | {100 * acc['fraction_within']:.1f} % |")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    shutil.rmtree(work)  # this run's own mkdtemp folder: the export, the frames, the profiles
    return 0


if __name__ == "__main__":
    sys.exit(main())
