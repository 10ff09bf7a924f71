"""``mempose-run``: poses for every object of every RGB-D frame in a folder, on the CPU, without torch.

    mempose-run --images DIR --model MODEL_DIR [--out OUT] [--update-memory] [--save-memory PATH]
                [--vis] [--intrinsics fx,fy,cx,cy | --camera FILE] [--threads N] [--strict]
                [--segmentation SEG_DIR] [--layout auto|nocs|simple] [--overwrite]
                [--backend onnxruntime|openvino] [--precision fp32|int8|bf16]

Outputs in OUT: ``poses.jsonl`` (one line per frame, appended and flushed as each frame finishes),
``results/results_<k>.pkl`` in the NOCS evaluation format, ``vis/`` with ``--vis``, ``summary.json``.
A frame or object that fails is recorded with the file and the reason and the run goes on (``--strict``
stops at the first failure). Exit status: 0 all frames succeeded, 1 some failed, 2 usage error or a
model directory that fails its manifest check. The model's own memory bank is never written;
``--save-memory`` writes the (updated) bank atomically elsewhere.
"""
from __future__ import annotations

import argparse
import json
import os
import pickle
import sys
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mempose.atomic import atomic_write_bytes
from mempose.data.frames import (
    Frame,
    FrameError,
    find_nocs_frames,
    find_segmentation_results,
    find_simple_frames,
    read_nocs_frame,
    read_simple_frame,
)
from mempose.data.preprocess import InstanceError, Intrinsics, instance_inputs, prepare_depth
from mempose.runtime.manifest import ManifestError
from mempose.runtime.session import BACKENDS, PRECISIONS, PoseSession, check_precision_backend

STAGES = ("preprocess", "fps", "encoder", "memory_update", "memory_read", "pose_head", "postprocess")


class UsageError(ValueError):
    """Bad command-line input (exit status 2)."""


def parse_intrinsics(text: str) -> Intrinsics:
    try:
        fx, fy, cx, cy = (float(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"--intrinsics must be fx,fy,cx,cy (four numbers), got {text!r}") from None
    return Intrinsics(fx, fy, cx, cy)


def read_camera_file(path: str) -> Intrinsics:
    try:
        data = json.loads(Path(path).read_text())
        return Intrinsics(float(data["fx"]), float(data["fy"]), float(data["cx"]), float(data["cy"]))
    except FileNotFoundError:
        raise UsageError(f"{path}: camera file not found") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise UsageError(f"{path}: camera file must be JSON with fx, fy, cx, cy ({exc})") from None


def pose_matrix(rotation: np.ndarray, translation: np.ndarray, size: np.ndarray) -> np.ndarray:
    """NOCS-convention sRT: upper 3x3 = R * |size|, last column t (metres)."""
    matrix = np.eye(4)
    matrix[:3, :3] = rotation * float(np.linalg.norm(size))
    matrix[:3, 3] = translation
    return matrix


@dataclass
class FrameSource:
    root: Path
    layout: str
    names: list[str]
    segmentation: dict[str, Path] = field(default_factory=dict)
    intrinsics: Intrinsics | None = None

    def read(self, name: str) -> Frame:
        if self.layout == "simple":
            return read_simple_frame(self.root, name, intrinsics=self.intrinsics)
        return read_nocs_frame(self.root, name, segmentation=self.segmentation.get(name),
                               intrinsics=self.intrinsics)


def open_source(images: str, layout: str, segmentation: str | None, intrinsics: Intrinsics | None) -> FrameSource:
    root = Path(images)
    if not root.is_dir():
        raise UsageError(f"{root}: image folder not found")
    if layout == "auto":
        layout = "simple" if (root / "color").is_dir() and (root / "depth").is_dir() else "nocs"
    seg_results = None
    if segmentation:
        if layout != "nocs":
            raise UsageError("--segmentation applies to the NOCS layout")
        if not Path(segmentation).is_dir():
            raise UsageError(f"{segmentation}: segmentation folder not found")
        seg_results = find_segmentation_results(segmentation)
        if not seg_results:
            raise UsageError(f"{segmentation}: no results_*.pkl segmentation files found")
    if layout == "simple":
        names = find_simple_frames(root)
    else:
        names = find_nocs_frames(root, segmentation=seg_results)
    if not names:
        raise UsageError(f"{root}: no frames found in the {layout} layout (see docs/data_formats.md)")
    seg: dict[str, Path] = {}
    if seg_results is not None:
        # Map each frame to its results pickle (matched on trailing path components).
        seg = {name: Path(path) for name, path in find_segmentation_results(segmentation, stems=names).items()}
    return FrameSource(root, layout, names, seg, intrinsics)


def results_record(frame: Frame, objects: list[dict], categories: list[str]) -> dict[str, Any]:
    """The NOCS evaluation dict of one frame (predictions of the objects that succeeded)."""
    ok = [o for o in objects if o["status"] == "ok"]
    record: dict[str, Any] = {"image_path": frame.path}
    gt = frame.gt
    if gt is not None:
        rotations = np.asarray(gt["rotations"], dtype=np.float64)
        scales = np.asarray(gt["scales"], dtype=np.float64).reshape(-1)
        rts = np.tile(np.eye(4), (len(scales), 1, 1))
        rts[:, :3, :3] = rotations * scales[:, None, None]
        rts[:, :3, 3] = np.asarray(gt["translations"], dtype=np.float64)
        record.update(
            gt_class_ids=np.asarray(gt["class_ids"], dtype=np.int32),
            gt_bboxes=np.asarray(gt["bboxes"], dtype=np.int32).reshape(-1, 4),
            gt_RTs=rts,
            gt_scales=np.asarray(gt["sizes"], dtype=np.float64).reshape(-1, 3),
            gt_handle_visibility=np.asarray(gt.get("handle_visibility", np.ones(len(scales))), dtype=np.int32),
        )
    sizes = np.array([o["size"] for o in ok], dtype=np.float64).reshape(-1, 3)
    record.update(
        pred_class_ids=np.array([categories.index(o["category"]) + 1 for o in ok], dtype=np.int32),
        pred_bboxes=np.array([o["bbox"] for o in ok], dtype=np.int32).reshape(-1, 4),
        pred_scores=np.array([o["score"] for o in ok], dtype=np.float32),
        pred_RTs=np.array([o["sRT"] for o in ok], dtype=np.float32).reshape(-1, 4, 4),
        pred_scales=(sizes / np.linalg.norm(sizes, axis=1, keepdims=True).clip(1e-12)).astype(np.float32),
    )
    return record


class Runner:
    """Processes frames one by one and writes every output as soon as a frame is done."""

    def __init__(self, session: PoseSession, source: FrameSource, out_dir: Path, vis: bool, seed: int = 0) -> None:
        self.session = session
        self.source = source
        self.out_dir = out_dir
        self.vis = vis
        self.seed = seed
        self.poses_file = open(out_dir / "poses.jsonl", "w")
        self.timings: dict[str, list[float]] = {s: [] for s in STAGES}
        self.frame_seconds: list[float] = []
        self.counts = {"frames": 0, "frames_failed": 0, "objects": 0, "objects_failed": 0}

    def close(self) -> None:
        self.poses_file.close()

    def write_line(self, record: dict[str, Any]) -> None:
        # One write of a complete line, then flush + fsync: an interrupt never leaves half a line.
        self.poses_file.write(json.dumps(record) + "\n")
        self.poses_file.flush()
        os.fsync(self.poses_file.fileno())

    def process(self, index: int, name: str) -> dict[str, Any]:
        start = time.perf_counter()
        timing = {s: 0.0 for s in STAGES}
        record: dict[str, Any] = {"frame": name, "status": "ok", "error": None, "timing_ms": timing, "objects": []}
        try:
            frame = self.source.read(name)
            intr = frame.intrinsics
            depth = prepare_depth(frame.depth_m)  # hole filling once per frame, shared by its objects
            rng = np.random.default_rng((self.seed, zlib.crc32(name.encode())))
            objects, inputs = [], []
            for inst in frame.instances:
                obj = {"instance_id": int(inst.instance_id), "category": inst.category, "score": float(inst.score),
                       "bbox": [int(v) for v in inst.bbox], "status": "ok", "error": None}
                objects.append(obj)
                try:
                    if inst.category not in self.session.categories:
                        raise InstanceError(f"unknown category {inst.category!r} in the frame's labels; the "
                                            f"model knows {self.session.categories}")
                    prepared = instance_inputs(frame.rgb, depth, frame.mask_of(inst), inst.bbox, intr,
                                               num_points=self.session.num_points,
                                               image_size=self.session.image_size, rng=rng, fill_holes=False)
                    inputs.append((obj, prepared))
                except InstanceError as exc:
                    obj.update(status="error", error=str(exc))
            timing["preprocess"] = (time.perf_counter() - start) * 1e3
            if inputs:
                batch = self.session.predict(
                    np.stack([p["rgb"] for _, p in inputs]), np.stack([p["points"] for _, p in inputs]),
                    np.stack([p["choose_idx"] for _, p in inputs]),
                    np.array([self.session.category_index(o["category"]) for o, _ in inputs]),
                )
                for stage, ms in batch.timing_ms.items():
                    timing[stage] = ms
                post = time.perf_counter()
                for k, (obj, _) in enumerate(inputs):
                    rot, trans, size = batch.rotation[k], batch.translation[k], batch.size[k]
                    obj.update(R=rot.tolist(), t=trans.tolist(), size=size.tolist(),
                               sRT=pose_matrix(rot, trans, size).tolist())
            else:
                post = time.perf_counter()
            record["objects"] = objects
            failed = [o for o in objects if o["status"] != "ok"]
            if failed and len(failed) == len(objects):
                record.update(status="error", error=f"no object could be processed: {failed[0]['error']}")
            elif not objects:
                record.update(status="error", error="no object instances in this frame")
            atomic_write_bytes(self.out_dir / "results" / f"results_{index:06d}.pkl",
                         pickle.dumps(results_record(frame, objects, self.session.categories)))
            if self.vis:
                self.draw(frame, objects, name)
            timing["postprocess"] = (time.perf_counter() - post) * 1e3
        except (FrameError, InstanceError, OSError, ValueError) as exc:
            record.update(status="error", error=str(exc))
        except Exception as exc:  # e.g. an onnxruntime failure: record it and go on with the next frame
            record.update(status="error", error=f"{name}: {type(exc).__name__}: {exc}")
        record["timing_ms"] = {k: round(v, 3) for k, v in timing.items()}
        self.frame_seconds.append(time.perf_counter() - start)
        self.counts["frames"] += 1
        self.counts["frames_failed"] += record["status"] != "ok"
        self.counts["objects"] += len(record["objects"])
        self.counts["objects_failed"] += sum(o["status"] != "ok" for o in record["objects"])
        if record["status"] == "ok":
            for stage, ms in timing.items():
                self.timings[stage].append(ms)
        self.write_line(record)
        return record

    def draw(self, frame: Frame, objects: list[dict], name: str) -> None:
        import cv2

        from mempose.runtime.visualize import CATEGORY_COLOURS, draw_pose

        image = np.ascontiguousarray(frame.rgb[:, :, ::-1])
        intr = frame.intrinsics
        for obj in objects:
            if obj["status"] != "ok":
                continue
            colour = CATEGORY_COLOURS[self.session.categories.index(obj["category"]) % len(CATEGORY_COLOURS)]
            draw_pose(image, np.array(obj["R"]), np.array(obj["t"]), np.array(obj["size"]),
                      (intr.fx, intr.fy, intr.cx, intr.cy), colour, obj["category"])
        target = self.out_dir / "vis" / (name.replace("/", "__") + ".png")
        ok, encoded = cv2.imencode(".png", image)
        if ok:
            atomic_write_bytes(target, encoded.tobytes())

    def summary(self, seconds: float) -> dict[str, Any]:
        ok_frames = self.counts["frames"] - self.counts["frames_failed"]
        return {
            **self.counts,
            "seconds": round(seconds, 3),
            "fps": round(ok_frames / sum(self.frame_seconds), 3) if self.frame_seconds and ok_frames else 0.0,
            "median_ms": {s: round(float(np.median(v)), 3) if v else None for s, v in self.timings.items()},
            "fps_definition": "successful frames / summed per-frame wall time (read, preprocess, all graphs, "
                              "memory, postprocess, writing outputs), after session creation",
        }


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mempose-run", description=__doc__.splitlines()[0])
    parser.add_argument("--images", required=True, help="frame folder (NOCS layout or the simple layout)")
    parser.add_argument("--model", required=True, help="model directory written by mempose-export")
    parser.add_argument("--out", default="mempose_out", help="output folder (default: mempose_out)")
    parser.add_argument("--update-memory", action="store_true", help="update the memory before each read")
    parser.add_argument("--save-memory", default=None, help="write the bank here at the end (atomically)")
    parser.add_argument("--vis", action="store_true", help="draw boxes and axes into OUT/vis/")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--intrinsics", default=None, help="fx,fy,cx,cy (default: the dataset's / REAL275)")
    group.add_argument("--camera", default=None, help="JSON file with fx, fy, cx, cy")
    parser.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    parser.add_argument("--backend", choices=BACKENDS, default="onnxruntime",
                        help="graph runtime (openvino needs the mempose[openvino] extra)")
    parser.add_argument("--precision", choices=PRECISIONS, default="fp32",
                        help="int8: the model's int8 graphs (mempose-export --int8) where it has them; "
                             "bf16: the image backbone in bfloat16 (--backend openvino, a CPU with AMX or "
                             "AVX512-BF16)")
    parser.add_argument("--strict", action="store_true", help="stop at the first failed frame")
    parser.add_argument("--segmentation", default=None, help="folder of results_*.pkl test-time masks")
    parser.add_argument("--layout", choices=("auto", "nocs", "simple"), default="auto")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing OUT/poses.jsonl")
    parser.add_argument("--seed", type=int, default=0, help="seed of point sampling and memory noise")
    parser.add_argument("--no-progress", action="store_true")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        intrinsics = None
        if args.intrinsics:
            intrinsics = parse_intrinsics(args.intrinsics)
        elif args.camera:
            intrinsics = read_camera_file(args.camera)
        source = open_source(args.images, args.layout, args.segmentation, intrinsics)
        out_dir = Path(args.out)
        if (out_dir / "poses.jsonl").exists() and not args.overwrite:
            raise UsageError(f"{out_dir / 'poses.jsonl'} exists; pass --overwrite or choose another --out")
        try:  # before the manifest's hash check: a usage error needs no file read
            check_precision_backend(args.precision, args.backend)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        session = PoseSession(args.model, memory_mode="update" if args.update_memory else "frozen",
                              threads=args.threads, seed=args.seed, backend=args.backend,
                              precision=args.precision)
        if args.save_memory:
            model_bank = (Path(args.model) / session.manifest.memory["file"]).resolve() if session.bank else None
            if session.bank is None:
                raise UsageError("--save-memory: this model has no memory")
            if Path(args.save_memory).resolve() == model_bank:
                raise UsageError("--save-memory must not overwrite the model's own memory_bank.npz")
    except (UsageError, ManifestError, ImportError) as exc:  # ImportError: --backend openvino not installed
        print(f"mempose-run: {exc}", file=sys.stderr)
        return 2
    out_dir.mkdir(parents=True, exist_ok=True)
    runner = Runner(session, source, out_dir, vis=args.vis, seed=args.seed)
    progress = None
    if not args.no_progress:
        from tqdm import tqdm

        progress = tqdm(total=len(source.names), desc="frames", unit="frame", dynamic_ncols=True, file=sys.stderr)
    start = time.perf_counter()
    interrupted = False
    try:
        for index, name in enumerate(source.names):
            record = runner.process(index, name)
            if progress is not None:
                progress.update(1)
            if record["status"] != "ok":
                print(f"mempose-run: {name}: {record['error']}", file=sys.stderr)
                if args.strict:
                    break
    except KeyboardInterrupt:
        interrupted = True
        print("mempose-run: interrupted; outputs so far are complete", file=sys.stderr)
    finally:
        runner.close()
        if progress is not None:
            progress.close()
    if args.save_memory and session.bank is not None:
        session.bank.save(args.save_memory)
    summary = runner.summary(time.perf_counter() - start)
    summary.update(interrupted=interrupted, model=str(args.model), memory_mode=session.memory_mode,
                   precision=session.precision)
    atomic_write_bytes(out_dir / "summary.json", json.dumps(summary, indent=2).encode())
    print(f"frames {summary['frames']} (failed {summary['frames_failed']}), objects {summary['objects']} "
          f"(failed {summary['objects_failed']}), {summary['fps']:.2f} FPS")
    print("median ms per stage: " + ", ".join(f"{k} {v:.1f}" for k, v in summary["median_ms"].items() if v is not None))
    if interrupted:
        return 130
    return 0 if summary["frames_failed"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
