"""mempose-run's frame loop: the frames of ``--images`` (:class:`FrameSource`) posed one by one with a
:class:`~mempose.runtime.predictor.Predictor` (:class:`Runner`), every output written as each frame ends.

A frame's objects go to ``Predictor.predict`` with ``seed=(run seed, crc32(frame name))``, so a frame's
poses do not depend on the frames before it and equal what ``Predictor.predict`` gives for that frame
with that seed. The crop box of an object is its label's box in the NOCS layout (as the NOCS tools
crop) and the mask's tight box otherwise.

Layouts (``--layout``): ``nocs``, ``simple`` and the benchmark test sets of
:mod:`mempose.data.benchmark_layouts` (``housecat6d``, ``wild6d``). A benchmark layout's files are
numbered by its own category set, so a model runs on it only when its set holds the layout's classes
that can appear with the same class ids (:func:`check_layout_categories`); its ``results_*.pkl`` then
score under ``mempose-eval --protocol`` of the layout (``BENCHMARKS[layout].protocol``).
"""
from __future__ import annotations

import contextlib
import dataclasses
import os
import pickle
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from mempose.atomic import atomic_write_bytes
from mempose.categories import NOCS, CategorySet
from mempose.cli_common import UsageError
from mempose.conventions import Intrinsics
from mempose.data.benchmark_layouts import (
    BENCHMARKS,
    detect_benchmark_layout,
    find_benchmark_frames,
    read_benchmark_frame,
)
from mempose.data.detections import (
    MAX_DETECTION_FILE_BYTES,
    DetectionError,
    read_category_names,
)
from mempose.data.frames import (
    MAX_IMAGE_PIXELS,
    Frame,
    FrameError,
    check_simple_layout,
    find_nocs_frames,
    find_simple_frames,
    read_nocs_frame,
    read_simple_frame,
)
from mempose.data.pose_labels import label_similarity_transforms
from mempose.data.segmentation import find_segmentation_results
from mempose.runtime.outputs import (
    POSES_FILE,
    LineTally,
    MemoryCheckpoint,
    results_path,
    strict_json,
    vis_path,
)
from mempose.runtime.predictor import STAGES, InstanceMask, Predictor
from mempose.runtime.prefetch import ReadAhead
from mempose.runtime.session import PoseSession

DETECTIONS_SUFFIX = ".json"  # DIR/<frame name>.json (mempose.data.detections)
#: ``--layout`` values besides ``auto``: the two layouts of mempose's own and the benchmark test sets.
LAYOUTS: tuple[str, ...] = ("nocs", "simple", *BENCHMARKS)


# ------------------------------------------------------------------------------------------ frames
@dataclass
class FrameSource:
    """The frames of one ``--images`` folder and what applies to all of them."""

    root: Path
    layout: str
    names: list[str]
    segmentation: dict[str, Path] = field(default_factory=dict)
    intrinsics: Intrinsics | None = None
    max_pixels: int = MAX_IMAGE_PIXELS
    depth_scale: float | None = None  # None: camera.json's, else 0.001
    detections: Path | None = None  # folder of <frame>.json COCO-results files
    category_names: dict[int, str] | None = None  # the detections' categories.json
    # the model's category set (Runner sets it): detections are matched to its names (ignoring case),
    # NOCS-layout class ids are read by its ids (a benchmark layout's by its own set, BENCHMARKS[layout])
    category_set: CategorySet = NOCS
    # benchmark layouts: the classes the frames can hold (check_layout_categories); empty otherwise
    layout_classes: tuple[str, ...] = ()

    def detections_file(self, name: str) -> Path | None:
        return None if self.detections is None else self.detections / f"{name}{DETECTIONS_SUFFIX}"

    def read(self, name: str) -> Frame:
        if self.layout in BENCHMARKS:  # its own intrinsics and labels (open_source refused the flags it lacks)
            return read_benchmark_frame(self.layout, self.root, name, max_pixels=self.max_pixels,
                                        depth_scale=self.depth_scale)
        common = {"intrinsics": self.intrinsics, "max_pixels": self.max_pixels, "depth_scale": self.depth_scale,
                  "detections": self.detections_file(name), "category_names": self.category_names,
                  "categories": self.category_set.names}
        if self.layout == "simple":
            return read_simple_frame(self.root, name, **common)
        # NOCS-set models keep the reader's NOCS numbering (and its messages) exactly
        by_set = {} if self.category_set == NOCS else {"category_set": self.category_set}
        return read_nocs_frame(self.root, name, segmentation=self.segmentation.get(name), **common, **by_set)

    def relative(self, path: Path) -> str:
        """A file's path relative to ``--images`` (absolute when it lies elsewhere, e.g. --detections)."""
        try:
            return Path(path).resolve().relative_to(self.root.resolve()).as_posix()
        except ValueError:
            return str(Path(path).resolve())


def open_source(images: str, layout: str, segmentation: str | None, intrinsics: Intrinsics | None,
                max_pixels: int = MAX_IMAGE_PIXELS, *, depth_scale: float | None = None,
                detections: str | None = None) -> FrameSource:
    """The frames of ``images`` with every file that applies to all of them checked (UsageError).

    ``layout`` ``auto``: a benchmark layout when :func:`~mempose.data.benchmark_layouts.detect_benchmark_layout`
    finds one, else simple when ``color/`` and ``depth/`` exist, else nocs.
    """
    root = Path(images)
    if not root.is_dir():
        raise UsageError(f"{root}: image folder not found")
    if layout == "auto":
        layout = (detect_benchmark_layout(root)
                  or ("simple" if (root / "color").is_dir() and (root / "depth").is_dir() else "nocs"))
    if segmentation and detections:
        raise UsageError("--segmentation and --detections are mutually exclusive: give one source of masks")
    if layout in BENCHMARKS:
        return open_benchmark_source(root, layout, segmentation, intrinsics, max_pixels, depth_scale=depth_scale,
                                     detections=detections)
    try:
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
        if layout == "simple":
            if intrinsics is None and not (root / "camera.json").is_file():
                raise UsageError(f"{root / 'camera.json'}: missing; the simple layout needs the colour camera's "
                                 f"intrinsics: write camera.json (fx, fy, cx, cy, depth_scale) or pass "
                                 f"--intrinsics fx,fy,cx,cy or --camera FILE")
            check_simple_layout(root, intrinsics)  # camera.json and labels.json apply to every frame
        seg: dict[str, Path] = {}
        if seg_results is not None:
            # Each frame's results pickle (matched on trailing path components).
            seg = {name: Path(path) for name in names if (path := seg_results.get(name)) is not None}
    except FrameError as exc:  # e.g. --layout simple on a NOCS folder, a segmentation pickle that is no dict
        raise UsageError(str(exc)) from None
    detections_dir, category_names = (check_detections(Path(detections), names) if detections else (None, None))
    return FrameSource(root, layout, names, seg, intrinsics, max_pixels, depth_scale, detections_dir, category_names)


def open_benchmark_source(root: Path, layout: str, segmentation: str | None, intrinsics: Intrinsics | None,
                          max_pixels: int, *, depth_scale: float | None, detections: str | None) -> FrameSource:
    """A benchmark layout's frames (:mod:`mempose.data.benchmark_layouts`). Its masks, labels and intrinsics
    are its own files, so ``--segmentation``, ``--detections`` and ``--intrinsics`` / ``--camera`` are refused;
    ``depth_scale`` None = the datasets' millimetres."""
    for flag, given in (("--segmentation", segmentation), ("--detections", detections),
                        ("--intrinsics / --camera", intrinsics is not None)):
        if given:
            raise UsageError(f"{flag} does not apply to the {layout} layout: its masks, labels and intrinsics "
                             f"are its own files")
    try:
        names = find_benchmark_frames(layout, root)
    except FrameError as exc:  # e.g. --layout wild6d on a folder without its class folders
        raise UsageError(str(exc)) from None
    if not names:
        raise UsageError(f"{root}: no frames found in the {layout} layout (see docs/data_formats.md)")
    benchmark = BENCHMARKS[layout]
    if layout == "wild6d":  # a frame's class is its stem's first folder
        present = {name.split("/", 1)[0] for name in names}
        classes = tuple(c for c in benchmark.category_set.names if c in present)
    else:  # any of the set's classes may be in a label file (read only frame by frame)
        classes = benchmark.category_set.names
    return FrameSource(root, layout, names, max_pixels=max_pixels, depth_scale=depth_scale,
                       layout_classes=classes)


def check_layout_categories(source: FrameSource, category_set: CategorySet) -> None:
    """A benchmark layout's frames need a model whose set holds the layout's classes that can appear, each
    with the class id the layout's set gives it (so the results score under the layout's protocol):
    HouseCat6D a ``housecat6d``-set model, Wild6D (NOCS classes) a ``nocs`` one. UsageError naming both sets."""
    if source.layout not in BENCHMARKS:
        return
    layout_set = BENCHMARKS[source.layout].category_set
    missing = [c for c in source.layout_classes
               if c not in category_set.names or category_set.class_id(c) != layout_set.class_id(c)]
    if missing:
        raise UsageError(f"{source.root}: the {source.layout} layout's classes {missing} (numbered by the "
                         f"category set {layout_set.label}) are not classes of the model's category set "
                         f"{category_set.label} with the same class ids; run a model of the set "
                         f"{layout_set.label} (mempose-train --categories {layout_set.name})")


def check_detections(folder: Path, names: list[str]) -> tuple[Path, dict[int, str] | None]:
    """``--detections DIR``: what can be checked without reading the frames' files (UsageError).

    The folder, its ``categories.json``, that some frame has a file and that no frame's file is a folder
    or larger than a detections file may be (a frame without a file is that frame's error).
    """
    if not folder.is_dir():
        raise UsageError(f"--detections {folder}: folder not found")
    try:
        category_names = read_category_names(folder)
    except DetectionError as exc:
        raise UsageError(str(exc)) from None
    found = 0
    for name in names:
        path = folder / f"{name}{DETECTIONS_SUFFIX}"
        if not (path.exists() or path.is_symlink()):
            continue
        if not path.is_file():
            raise UsageError(f"{path}: is not a file; --detections expects one JSON file per frame")
        size = path.stat().st_size
        if size > MAX_DETECTION_FILE_BYTES:
            raise UsageError(f"{path}: {size} bytes, above the {MAX_DETECTION_FILE_BYTES} a detections file may have")
        found += 1
    if not found:
        raise UsageError(f"--detections {folder}: no file for any of the {len(names)} frames (expected "
                         f"{folder / (names[0] + DETECTIONS_SUFFIX)}, one <frame>.json per frame)")
    return folder, category_names


def results_record(frame: Frame, objects: list[dict], category_set: CategorySet = NOCS) -> dict[str, Any]:
    """The NOCS evaluation dict of one frame: predictions of the objects that succeeded, with the class ids
    of the model's ``category_set`` by name (``nocs``: the NOCS ids); a category outside the set cannot
    be scored there and is left out. The ground truth's class ids are the frame's own."""
    ok = [o for o in objects if o["status"] == "ok" and o["category"] in category_set.names]
    record: dict[str, Any] = {"image_path": frame.path}
    gt = frame.gt
    if gt is not None:
        rts = label_similarity_transforms(gt)
        record.update(
            gt_class_ids=np.asarray(gt["class_ids"], dtype=np.int32),
            gt_bboxes=np.asarray(gt["bboxes"], dtype=np.int32).reshape(-1, 4),
            gt_RTs=rts,
            gt_scales=np.asarray(gt["sizes"], dtype=np.float64).reshape(-1, 3),
            gt_handle_visibility=np.asarray(gt.get("handle_visibility", np.ones(len(rts))), dtype=np.int32),
        )
    sizes = np.array([o["size"] for o in ok], dtype=np.float64).reshape(-1, 3)
    record.update(
        pred_class_ids=np.array([category_set.class_id(o["category"]) for o in ok], dtype=np.int32),
        pred_bboxes=np.array([o["bbox"] for o in ok], dtype=np.int32).reshape(-1, 4),
        pred_scores=np.array([o["score"] for o in ok], dtype=np.float32),
        pred_RTs=np.array([o["sRT"] for o in ok], dtype=np.float32).reshape(-1, 4, 4),
        pred_scales=(sizes / np.linalg.norm(sizes, axis=1, keepdims=True).clip(1e-12)).astype(np.float32),
    )
    return record


# ------------------------------------------------------------------------------------------ runner
class SignalGuard(Protocol):
    def held(self) -> contextlib.AbstractContextManager[None]: ...


class Runner:
    """Processes frames one by one and writes every output as soon as a frame is done.

    ``append``: continue an existing ``poses.jsonl`` (``--resume``). ``checkpoint``: the updating
    memory's checkpoint, committed after each line. ``signals``: SIGINT / SIGTERM wait while a line and
    its checkpoint are written.

    Timing per frame (``timing_ms``, the stages of :data:`~mempose.runtime.predictor.STAGES`):
    ``preprocess`` includes getting the frame, ``postprocess`` writing its outputs. Getting the frame is
    reading its files, or after :meth:`read_ahead` the time this thread waited for the background read
    (what the frame cost the loop: the rest of its read overlapped the frame before).
    """

    def __init__(self, predictor: Predictor | PoseSession, source: FrameSource, out_dir: Path, vis: bool,
                 seed: int = 0, append: bool = False, checkpoint: MemoryCheckpoint | None = None,
                 signals: SignalGuard | None = None) -> None:
        # A bare session (benchmarks open their own) is wrapped: the poses are the Predictor's either way.
        self.predictor = predictor if isinstance(predictor, Predictor) else Predictor.from_session(predictor, seed)
        self.source = dataclasses.replace(source, category_set=self.predictor.category_set)
        self.out_dir = out_dir
        self.vis = vis
        self.seed = seed
        self.checkpoint = checkpoint
        self.signals = signals
        self.poses_file = open(out_dir / POSES_FILE, "a" if append else "w")
        self.reader: ReadAhead[Frame] | None = None  # read_ahead's background reads
        self.timings: dict[str, list[float]] = {s: [] for s in STAGES}
        self.frame_seconds: list[float] = []
        self.timed_statuses: list[str] = []  # status of each frame in frame_seconds
        self.counts = {"frames": 0, "frames_failed": 0, "objects": 0, "objects_failed": 0, "warnings": 0}

    def read_ahead(self, first: int) -> None:
        """From now on :meth:`process` takes the frames ``source.names[first:]``, in order, from a background
        thread that reads the next one while a frame is posed (:class:`~mempose.runtime.prefetch.ReadAhead`)."""
        self.reader = ReadAhead(self.source.read, self.source.names[first:])

    def read_frame(self, name: str) -> Frame:
        """The frame ``name``: read here, or the read-ahead's next (its read's exception raised here)."""
        if self.reader is None:
            return self.source.read(name)
        _, frame = next(self.reader)
        if isinstance(frame, BaseException):
            try:
                raise frame
            finally:
                del frame  # else the exception's traceback holds this local and so itself (a cycle)
        return frame

    def close(self) -> None:
        if self.reader is not None:
            self.reader.close()
        self.poses_file.close()

    def write_line(self, record: dict[str, Any]) -> None:
        # One write of a complete line, then flush + fsync: an interrupt never leaves half a line.
        self.poses_file.write(strict_json(record) + "\n")
        self.poses_file.flush()
        os.fsync(self.poses_file.fileno())

    def count(self, line: LineTally) -> None:
        """Add a frame's line to the counts and per-stage timings of the summary."""
        self.counts["frames"] += 1
        self.counts["frames_failed"] += line.status != "ok"
        self.counts["objects"] += line.objects
        self.counts["objects_failed"] += line.objects_failed
        self.counts["warnings"] += line.warnings
        if line.status == "ok":
            for stage in STAGES:
                self.timings[stage].append(line.timing_ms.get(stage, 0.0))

    def frame_seed(self, name: str) -> tuple[int, int]:
        """The sampling seed of a frame: (run seed, crc32 of its name), the Predictor's documented rule."""
        return self.seed, zlib.crc32(os.fsencode(name))  # the name as the file system has it (non-UTF-8 names too)

    def process(self, index: int, name: str) -> dict[str, Any]:
        if self.reader is not None and self.reader.next_name != name:  # a caller's bug, not a frame's error
            raise RuntimeError(f"{name!r} asked for, but {self.reader.next_name!r} is read ahead: frames out of order")
        start = time.perf_counter()
        timing = {s: 0.0 for s in STAGES}
        record: dict[str, Any] = {"frame": name, "status": "ok", "error": None, "files": {}, "intrinsics": None,
                                  "depth_scale": None, "warnings": [], "timing_ms": timing, "objects": []}
        try:
            frame = self.read_frame(name)
            record.update(files={role: self.source.relative(path) for role, path in frame.files.items()},
                          intrinsics=frame.intrinsics.to_dict(), depth_scale=frame.depth_scale,
                          warnings=list(frame.warnings))
            read_ms = (time.perf_counter() - start) * 1e3
            objects, wanted, items = [], [], []
            for inst in frame.instances:
                score = float(inst.score)
                empty = inst.bbox[2] <= inst.bbox[0] or inst.bbox[3] <= inst.bbox[1]
                obj = {"instance_id": int(inst.instance_id), "category": inst.category,
                       "score": score if np.isfinite(score) else None,
                       "bbox": None if empty else [int(v) for v in inst.bbox], "status": "ok", "error": None}
                objects.append(obj)
                if not np.isfinite(score):
                    obj.update(status="error", error=f"non-finite score {score} in the segmentation results")
                    continue
                wanted.append(obj)
                items.append(InstanceMask(frame.mask_of(inst), inst.category, score, int(inst.instance_id),
                                          None if empty else inst.bbox))
            poses = self.predictor.predict(frame.rgb, frame.depth_m, frame.intrinsics, items,
                                           seed=self.frame_seed(name))
            if poses:
                timing.update(poses[0].timing_ms)
            timing["preprocess"] += read_ms
            post = time.perf_counter()
            for obj, pose in zip(wanted, poses):
                obj["bbox"] = None if pose.bbox is None else list(pose.bbox)  # the box the crop was made from
                if not pose.ok:
                    obj.update(status="error", error=pose.error)
                elif not (np.isfinite(pose.T).all() and np.isfinite(pose.sRT).all()):
                    obj.update(status="error", error="non-finite pose (T or sRT not finite)")
                else:
                    obj.update(R=pose.R.tolist(), t=pose.t.tolist(), size=pose.size.tolist(), T=pose.T.tolist(),
                               sRT=pose.sRT.tolist(), pose_from=pose.pose_from)
            record["objects"] = objects
            failed = [o for o in objects if o["status"] != "ok"]
            if failed and len(failed) == len(objects):  # a frame of no objects is ok with zero objects
                record.update(status="error", error=f"no object could be processed: {failed[0]['error']}")
            record_of_frame = results_record(frame, objects, self.predictor.category_set)
            atomic_write_bytes(results_path(self.out_dir, index), pickle.dumps(record_of_frame))
            if self.vis:
                self.draw(frame, objects, name)
            timing["postprocess"] += (time.perf_counter() - post) * 1e3
        except (FrameError, OSError, ValueError) as exc:
            record.update(status="error", error=str(exc))
        except Exception as exc:  # e.g. an onnxruntime failure: record it and go on with the next frame
            record.update(status="error", error=f"{name}: {type(exc).__name__}: {exc}")
        record["timing_ms"] = {k: round(v, 3) for k, v in timing.items()}
        self.frame_seconds.append(time.perf_counter() - start)
        self.timed_statuses.append(record["status"])
        self.count(LineTally.of(record))
        with self.signals.held() if self.signals is not None else contextlib.nullcontext():
            self.write_line(record)
            if self.checkpoint is not None:
                self.checkpoint.commit(index + 1)
        return record

    def draw(self, frame: Frame, objects: list[dict], name: str) -> None:
        import cv2

        from mempose.runtime.visualize import CATEGORY_COLOURS, draw_ground_truth, draw_pose

        image = np.ascontiguousarray(frame.rgb[:, :, ::-1])
        intr = frame.intrinsics
        if frame.gt is not None:  # under the predictions, so that both stay visible
            draw_ground_truth(image, frame.gt, (intr.fx, intr.fy, intr.cx, intr.cy))
        categories = self.predictor.categories
        for obj in objects:
            if obj["status"] != "ok":
                continue
            colour = CATEGORY_COLOURS[categories.index(obj["category"]) % len(CATEGORY_COLOURS)]
            draw_pose(image, np.array(obj["R"]), np.array(obj["t"]), np.array(obj["size"]),
                      (intr.fx, intr.fy, intr.cx, intr.cy), colour, obj["category"])
        ok, encoded = cv2.imencode(".png", image)
        if ok:
            atomic_write_bytes(vis_path(self.out_dir, name), encoded.tobytes())

    def summary(self, seconds: float) -> dict[str, Any]:
        # FPS of the frames this process ran (a resumed run's earlier frames have no wall time here).
        timed_ok = sum(r == "ok" for r in self.timed_statuses)
        frame_seconds = sum(self.frame_seconds)
        return {
            **self.counts,
            "seconds": round(seconds, 3),
            "fps": round(timed_ok / frame_seconds, 3) if timed_ok and frame_seconds else 0.0,
            "median_ms": {s: round(float(np.median(v)), 3) if v else None for s, v in self.timings.items()},
            "fps_definition": "successful frames / summed per-frame wall time (read, or the wait for the frame "
                              "read ahead in the background, preprocess, all graphs, memory, postprocess, "
                              "writing outputs), after session creation",
        }
