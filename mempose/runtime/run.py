"""``mempose-run``: poses for every object of every RGB-D frame in a folder, on the CPU, without torch.

    mempose-run --images DIR --model MODEL_DIR [--out OUT] [--update-memory] [--save-memory PATH]
                [--vis] [--intrinsics fx,fy,cx,cy | --camera FILE] [--threads N] [--strict]
                [--segmentation SEG_DIR] [--layout auto|nocs|simple] [--overwrite | --resume]
                [--backend onnxruntime|openvino] [--precision fp32|int8|bf16] [--seed S]
                [--max-batch N] [--max-pixels N] [--allow-unverified]

What mempose-run writes in OUT (and the only files it ever deletes there; anything else in OUT is the
user's and is left alone):

* ``poses.jsonl``: one line per frame, written whole and fsynced as each frame finishes (strict JSON:
  a non-finite pose is that object's error, never a ``NaN`` token);
* ``results/results_<k>.pkl`` in the NOCS evaluation format, ``vis/<frame>.png`` with ``--vis``;
* ``summary.json`` (written last; ``interrupted: true`` after SIGINT / SIGTERM), ``error.log`` (the
  traceback of an unexpected failure);
* ``.resume/settings.json`` (the settings of the run, checked by ``--resume``) and, with updating
  memory, ``.resume/memory_state.npz`` (the bank and its noise generator after the last complete line,
  written atomically after each line);
* ``.mempose-run.lock``: an exclusive ``flock`` held for the whole run (pid and start time inside), so
  that a second run into the same OUT is refused instead of interleaving lines.

An OUT holding outputs of an earlier run is refused unless ``--overwrite`` (clears exactly the files
above, ``summary.json`` first) or ``--resume`` (continues an interrupted or killed run with the same
settings: complete lines are kept, a truncated last line is dropped and its frame redone, so the final
outputs equal an uninterrupted run's). A frame or object that fails is recorded with the file and the
reason and the run goes on (``--strict`` stops at the first failure). Exit status: 0 all frames
succeeded, 1 some failed (or an unexpected error, traceback in OUT/error.log), 2 usage error or a model
directory that fails its manifest check (one line, before any work), 130 SIGINT, 143 SIGTERM. The
model's own memory bank is never written; ``--save-memory`` writes the (updated) bank atomically
elsewhere.
"""
from __future__ import annotations

import argparse
import contextlib
import datetime
import fcntl
import hashlib
import json
import os
import pickle
import re
import signal
import sys
import tempfile
import threading
import time
import traceback
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from mempose.atomic import atomic_write, atomic_write_bytes
from mempose.data.frames import (
    MAX_IMAGE_PIXELS,
    SMALL_FILE_MAX_BYTES,
    Frame,
    FrameError,
    check_simple_layout,
    find_nocs_frames,
    find_segmentation_results,
    find_simple_frames,
    read_nocs_frame,
    read_simple_frame,
)
from mempose.data.preprocess import InstanceError, Intrinsics, instance_inputs, prepare_depth
from mempose.memory_bank import MemoryBank
from mempose.memory_bank.bank import bank_checksum
from mempose.runtime.manifest import MANIFEST_NAME, ManifestError, sha256_of
from mempose.runtime.session import (BACKENDS, DEFAULT_MAX_BATCH, PRECISIONS, PoseSession,
                                     check_precision_backend)

STAGES = ("preprocess", "fps", "encoder", "memory_update", "memory_read", "pose_head", "postprocess")

# The files mempose-run writes in OUT (see the module docstring).
POSES_FILE = "poses.jsonl"
SUMMARY_FILE = "summary.json"
ERROR_LOG_FILE = "error.log"
RESULTS_DIR = "results"
VIS_DIR = "vis"
RESUME_DIR = ".resume"
SETTINGS_FILE = f"{RESUME_DIR}/settings.json"
MEMORY_STATE_FILE = f"{RESUME_DIR}/memory_state.npz"
LOCK_FILE = ".mempose-run.lock"
# Single files, in the order --overwrite deletes them: summary.json first, so that a clear that is
# killed half-way never leaves a summary of the earlier run beside fewer lines.
SINGLE_OUTPUTS = (SUMMARY_FILE, SETTINGS_FILE, MEMORY_STATE_FILE, POSES_FILE, ERROR_LOG_FILE)
RESULTS_NAME = re.compile(r"results_(\d{6,})\.pkl")
BANK_ARCHIVE_MEMBERS = {"bank.npy", "fill.npy", "fifo_ptr.npy", "metadata.npy"}  # MemoryBank.save's npz
MAX_LINE_BYTES = 256 << 20  # a longer "line" of poses.jsonl is not one mempose-run wrote (memory bound)
NPY_HEADER_MAX_BYTES = 4096  # above an array's data in a .npy member (128 bytes in practice)
LOCK_INFO_BYTES = 4096
LOCK_ATTEMPTS = 10  # x LOCK_RETRY_S: rides over another run's brief read-only probe of the lock
LOCK_RETRY_S = 0.05
SIGNAL_EXIT_CODES = {signal.SIGINT: 130, signal.SIGTERM: 143}  # 128 + signal number, as a shell reports it


class UsageError(ValueError):
    """Bad command-line input (exit status 2)."""


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived (a KeyboardInterrupt, so the per-frame handlers let it through)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum

    @property
    def exit_code(self) -> int:
        return SIGNAL_EXIT_CODES[self.signum]


class StopSignals:
    """SIGINT and SIGTERM raise :class:`Interrupted` while active, or are only remembered while ``deferred``
    (the final writes). Main thread only; the previous handlers come back on exit."""

    def __init__(self) -> None:
        self.deferred = False
        self.pending: int | None = None
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, _frame: Any) -> None:
        if self.deferred:
            self.pending = self.pending or signum
            return
        raise Interrupted(signum)

    def __enter__(self) -> "StopSignals":
        if threading.current_thread() is threading.main_thread():
            for signum in SIGNAL_EXIT_CODES:
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *_exc: Any) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)

    @contextlib.contextmanager
    def held(self) -> Iterator[None]:
        """Defer the signals inside (a frame's line and its memory checkpoint go together), raise after."""
        outer = self.deferred
        self.deferred = True
        try:
            yield
        finally:
            self.deferred = outer
            if not outer and self.pending is not None:
                signum, self.pending = self.pending, None
                raise Interrupted(signum)


class OneLineParser(argparse.ArgumentParser):
    """argparse whose errors are a UsageError (one line on stderr, exit 2) instead of usage text."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise UsageError(message)


# ------------------------------------------------------------------------------------ checking input
def parse_intrinsics(text: str) -> Intrinsics:
    try:
        fx, fy, cx, cy = (float(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"--intrinsics must be fx,fy,cx,cy (four numbers), got {text!r}") from None
    try:
        return Intrinsics(fx, fy, cx, cy)
    except ValueError as exc:  # non-finite values, focal lengths <= 0
        raise UsageError(f"--intrinsics {text}: {exc}") from None


def read_small_json(path: Path) -> Any:
    """A small JSON file (camera, settings) without NaN / Infinity; ValueError above SMALL_FILE_MAX_BYTES."""
    size = path.stat().st_size
    if size > SMALL_FILE_MAX_BYTES:
        raise ValueError(f"{size} bytes, above the {SMALL_FILE_MAX_BYTES} such a file may have")
    return json.loads(path.read_text(), parse_constant=_reject_constant)


def read_camera_file(path: str) -> Intrinsics:
    try:
        data = read_small_json(Path(path))
        return Intrinsics(float(data["fx"]), float(data["fy"]), float(data["cx"]), float(data["cy"]))
    except FileNotFoundError:
        raise UsageError(f"{path}: camera file not found") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise UsageError(f"{path}: camera file must be JSON with finite fx, fy, cx, cy, positive focal lengths "
                         f"({exc})") from None


def check_numbers(args: argparse.Namespace) -> None:
    """The numeric flags argparse only types: ranges are checked here, before anything is read."""
    if args.seed < 0:
        raise UsageError(f"--seed must be a non-negative integer, got {args.seed}")
    for flag, value in (("--threads", args.threads), ("--max-batch", args.max_batch),
                        ("--max-pixels", args.max_pixels)):
        if value is not None and value < 1:
            raise UsageError(f"{flag} must be at least 1, got {value}")


def is_bank_archive(path: Path) -> bool:
    """Whether ``path`` is an npz written by MemoryBank.save (only its zip directory is read)."""
    try:
        with zipfile.ZipFile(path) as archive:
            return BANK_ARCHIVE_MEMBERS <= set(archive.namelist())
    except (OSError, zipfile.BadZipFile):
        return False


def check_save_memory_target(path: str, out_dir: Path, replace_allowed: bool) -> None:
    """``--save-memory PATH``: a file in an existing folder, never a file mempose did not write."""
    target = Path(path)
    if target.is_dir():
        raise UsageError(f"--save-memory {path}: is a folder; give a file path such as {target / 'bank.npz'}")
    if not target.parent.is_dir():
        raise UsageError(f"--save-memory {path}: folder {target.parent} does not exist")
    if target.resolve() in {(out_dir / name).resolve() for name in SINGLE_OUTPUTS}:
        raise UsageError(f"--save-memory {path}: is one of mempose-run's own outputs in {out_dir}")
    if target.exists() or target.is_symlink():
        if not replace_allowed:
            raise UsageError(f"--save-memory {path}: exists; pass --overwrite to replace a bank written earlier")
        if target.is_symlink() or not target.is_file() or not is_bank_archive(target):
            raise UsageError(f"--save-memory {path}: exists and is not a memory bank file; refusing to replace it")


def check_model_memory(session: PoseSession, save_memory: str | None) -> None:
    if not save_memory:
        return
    if session.bank is None:
        raise UsageError("--save-memory: this model has no memory")
    model_bank = (session.model_dir / session.manifest.memory["file"]).resolve()
    if Path(save_memory).resolve() == model_bank:
        raise UsageError("--save-memory must not overwrite the model's own memory_bank.npz")


def verification_status(session: PoseSession) -> str:
    """The export's check against torch, as recorded in the manifest: passed, failed or not verified."""
    record = session.manifest.data.get("verification")
    if not isinstance(record, dict):
        return "not verified"
    return "passed" if record.get("passed") is True else "failed"


def pose_matrix(rotation: np.ndarray, translation: np.ndarray, size: np.ndarray) -> np.ndarray:
    """NOCS-convention sRT: upper 3x3 = R * |size|, last column t (metres)."""
    matrix = np.eye(4)
    matrix[:3, :3] = rotation * float(np.linalg.norm(size))
    matrix[:3, 3] = translation
    return matrix


def strict_json(value: Any, **kwargs: Any) -> str:
    """JSON without NaN / Infinity tokens (a non-finite value is a bug: ValueError, never written)."""
    return json.dumps(value, allow_nan=False, **kwargs)


def _reject_constant(token: str) -> None:
    raise ValueError(f"non-standard JSON constant {token}")


# ------------------------------------------------------------------------------------------ frames
@dataclass
class FrameSource:
    root: Path
    layout: str
    names: list[str]
    segmentation: dict[str, Path] = field(default_factory=dict)
    intrinsics: Intrinsics | None = None
    max_pixels: int = MAX_IMAGE_PIXELS

    def read(self, name: str) -> Frame:
        if self.layout == "simple":
            return read_simple_frame(self.root, name, intrinsics=self.intrinsics, max_pixels=self.max_pixels)
        return read_nocs_frame(self.root, name, segmentation=self.segmentation.get(name),
                               intrinsics=self.intrinsics, max_pixels=self.max_pixels)


def open_source(images: str, layout: str, segmentation: str | None, intrinsics: Intrinsics | None,
                max_pixels: int = MAX_IMAGE_PIXELS) -> FrameSource:
    """The frames of ``images`` with every file that applies to all of them checked (UsageError)."""
    root = Path(images)
    if not root.is_dir():
        raise UsageError(f"{root}: image folder not found")
    if layout == "auto":
        layout = "simple" if (root / "color").is_dir() and (root / "depth").is_dir() else "nocs"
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
            check_simple_layout(root, intrinsics)  # camera.json and labels.json apply to every frame
        seg: dict[str, Path] = {}
        if seg_results is not None:
            # Each frame's results pickle (matched on trailing path components).
            seg = {name: Path(path) for name in names if (path := seg_results.get(name)) is not None}
    except FrameError as exc:  # e.g. --layout simple on a NOCS folder, a segmentation pickle that is no dict
        raise UsageError(str(exc)) from None
    return FrameSource(root, layout, names, seg, intrinsics, max_pixels)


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


def results_path(out_dir: Path, index: int) -> Path:
    return out_dir / RESULTS_DIR / f"results_{index:06d}.pkl"


def vis_path(out_dir: Path, name: str) -> Path:
    return out_dir / VIS_DIR / (name.replace("/", "__") + ".png")


# ------------------------------------------------------------------------------- memory checkpoint
class MemoryCheckpoint:
    """``OUT/.resume/memory_state.npz``: the updating bank and its noise generator after N complete lines.

    Written atomically after every line (updating memory only), so a killed run resumes with exactly the
    memory the next frame would have seen. ``committed`` keeps the last written state: an interrupt in
    the middle of a frame saves that (``--save-memory``), not a bank holding half a frame's updates.
    """

    def __init__(self, out_dir: Path, session: PoseSession) -> None:
        self.path = out_dir / MEMORY_STATE_FILE
        self.session = session
        self.committed: MemoryBank | None = None

    def commit(self, lines: int) -> None:
        bank = self.session.bank
        state = bank.state()
        meta = strict_json({"lines": lines, "rng": self.session.rng.bit_generator.state,
                            "sha256": bank_checksum(state["bank"], state["fill"], state["fifo_ptr"])})
        atomic_write(self.path, lambda handle: np.savez(handle, metadata=np.array(meta), **state))
        self.committed = bank_like(bank, state)

    @staticmethod
    def read_lines(path: Path) -> int:
        """The line count a checkpoint belongs to (UsageError when it cannot be read)."""
        return int(read_memory_state(path, {"metadata": SMALL_FILE_MAX_BYTES})[1]["lines"])

    def restore(self) -> int:
        """Put the checkpoint's bank and generator into the session; returns its line count."""
        bank = self.session.bank
        state = bank.state()
        limits = {key: array.nbytes + NPY_HEADER_MAX_BYTES for key, array in state.items()}
        arrays, meta = read_memory_state(self.path, {**limits, "metadata": SMALL_FILE_MAX_BYTES})
        if arrays["bank"].shape != bank.shape or arrays["fill"].shape != (bank.num_categories,):
            raise UsageError(f"--resume: {self.path}: bank {arrays['bank'].shape} does not fit the model's {bank.shape}")
        if bank_checksum(arrays["bank"], arrays["fill"], arrays["fifo_ptr"]) != meta.get("sha256"):
            raise UsageError(f"--resume: {self.path}: checksum mismatch; cannot continue exactly (use --overwrite)")
        try:
            restored = bank_like(bank, arrays)
            self.session.rng.bit_generator.state = meta["rng"]
        except (KeyError, TypeError, ValueError) as exc:
            raise UsageError(f"--resume: {self.path}: unusable memory state ({exc}); use --overwrite") from None
        self.session.bank = restored
        self.committed = bank_like(restored, restored.state())
        return int(meta["lines"])


def bank_like(bank: MemoryBank, state: dict[str, np.ndarray]) -> MemoryBank:
    """A bank with ``bank``'s settings and the buffers ``state``."""
    return MemoryBank(state["bank"], state["fill"], state["fifo_ptr"], strategy=bank.strategy,
                      gumbel_scale=bank.gumbel_scale, topk=bank.topk, categories=bank.categories, mode=bank.mode)


def read_memory_state(path: Path, limits: dict[str, int]) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The members named in ``limits`` of a checkpoint (``metadata`` always among them) and its metadata.

    Each member's size is checked from the zip directory before it is read (at most its limit in
    bytes), so a damaged or foreign file cannot make the resume read more than a bank's worth.
    """
    try:
        with zipfile.ZipFile(path) as archive:
            sizes = {info.filename: info.file_size for info in archive.infolist()}
        for key, limit in limits.items():
            size = sizes.get(f"{key}.npy")
            if size is None or size > limit:
                raise ValueError(f"member {key}.npy is {'missing' if size is None else f'{size} bytes'}, "
                                 f"a checkpoint's has at most {limit}")
        with np.load(path, allow_pickle=False) as archive:
            arrays = {key: archive[key] for key in limits}
        meta = json.loads(str(arrays.pop("metadata")[()]), parse_constant=_reject_constant)
        if not isinstance(meta, dict) or not isinstance(meta.get("lines"), int) or meta["lines"] < 0:
            raise ValueError("metadata has no line count")
    except FileNotFoundError:
        raise UsageError(f"--resume: {path} is missing: the updating memory cannot be continued exactly "
                         f"(use --overwrite)") from None
    except Exception as exc:  # numpy / zipfile raise many types for a damaged archive
        raise UsageError(f"--resume: {path}: unreadable memory state ({type(exc).__name__}: {exc}); "
                         f"use --overwrite") from None
    return arrays, meta


# ------------------------------------------------------------------------------------------ runner
@dataclass
class LineTally:
    """What the summary needs of one ``poses.jsonl`` line (kept small: a resume holds one per frame)."""

    status: str
    objects: int
    objects_failed: int
    timing_ms: dict[str, float]

    @classmethod
    def of(cls, record: dict[str, Any]) -> "LineTally":
        objects = record["objects"]
        return cls(str(record["status"]), len(objects), sum(o["status"] != "ok" for o in objects),
                   {stage: float(record["timing_ms"].get(stage, 0.0)) for stage in STAGES})


class Runner:
    """Processes frames one by one and writes every output as soon as a frame is done.

    ``append``: continue an existing ``poses.jsonl`` (``--resume``). ``checkpoint``: the updating
    memory's checkpoint, committed after each line. ``signals``: SIGINT / SIGTERM wait while a line and
    its checkpoint are written.
    """

    def __init__(self, session: PoseSession, source: FrameSource, out_dir: Path, vis: bool, seed: int = 0,
                 append: bool = False, checkpoint: MemoryCheckpoint | None = None,
                 signals: StopSignals | None = None) -> None:
        self.session = session
        self.source = source
        self.out_dir = out_dir
        self.vis = vis
        self.seed = seed
        self.checkpoint = checkpoint
        self.signals = signals
        self.poses_file = open(out_dir / POSES_FILE, "a" if append else "w")
        self.timings: dict[str, list[float]] = {s: [] for s in STAGES}
        self.frame_seconds: list[float] = []
        self.timed_statuses: list[str] = []  # status of each frame in frame_seconds
        self.counts = {"frames": 0, "frames_failed": 0, "objects": 0, "objects_failed": 0}

    def close(self) -> None:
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
        if line.status == "ok":
            for stage in STAGES:
                self.timings[stage].append(line.timing_ms.get(stage, 0.0))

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
                score = float(inst.score)
                obj = {"instance_id": int(inst.instance_id), "category": inst.category,
                       "score": score if np.isfinite(score) else None,
                       "bbox": [int(v) for v in inst.bbox], "status": "ok", "error": None}
                objects.append(obj)
                try:
                    if not np.isfinite(score):
                        raise InstanceError(f"non-finite score {score} in the segmentation results")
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
                    srt = pose_matrix(rot, trans, size)
                    bad = [key for key, value in (("R", rot), ("t", trans), ("size", size), ("sRT", srt))
                           if not np.isfinite(value).all()]
                    if bad:  # e.g. a memory bank of huge values: an error, never NaN reported as a pose
                        obj.update(status="error", error=f"non-finite pose ({', '.join(bad)} not finite)")
                        continue
                    obj.update(R=rot.tolist(), t=trans.tolist(), size=size.tolist(), sRT=srt.tolist())
            else:
                post = time.perf_counter()
            record["objects"] = objects
            failed = [o for o in objects if o["status"] != "ok"]
            if failed and len(failed) == len(objects):
                record.update(status="error", error=f"no object could be processed: {failed[0]['error']}")
            elif not objects:
                record.update(status="error", error="no object instances in this frame")
            atomic_write_bytes(results_path(self.out_dir, index),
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
        self.timed_statuses.append(record["status"])
        self.count(LineTally.of(record))
        with self.signals.held() if self.signals is not None else contextlib.nullcontext():
            self.write_line(record)
            if self.checkpoint is not None:
                self.checkpoint.commit(index + 1)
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
            "fps_definition": "successful frames / summed per-frame wall time (read, preprocess, all graphs, "
                              "memory, postprocess, writing outputs), after session creation",
        }


# ------------------------------------------------------------------------------------ OUT handling
def run_settings(args: argparse.Namespace, source: FrameSource) -> dict[str, Any]:
    """What makes two runs the same run (``--resume`` refuses to continue under other settings)."""
    model = Path(args.model).resolve()
    manifest = model / MANIFEST_NAME
    return {
        "model": str(model),
        "manifest_sha256": sha256_of(manifest) if manifest.is_file() else None,
        "images": str(source.root.resolve()),
        "layout": source.layout,
        "frames": {"count": len(source.names),
                   "sha256": hashlib.sha256("\n".join(source.names).encode()).hexdigest()},
        "segmentation": str(Path(args.segmentation).resolve()) if args.segmentation else None,
        "intrinsics": source.intrinsics.to_dict() if source.intrinsics is not None else None,
        "seed": args.seed,
        "memory_mode": "update" if args.update_memory else "frozen",
        "precision": args.precision,
        "backend": args.backend,
        "vis": bool(args.vis),
        "max_pixels": args.max_pixels,
    }


def lock_holder(out_dir: Path) -> str | None:
    """Who holds OUT's lock, as a phrase, or None when nobody does (only reads)."""
    try:
        fd = os.open(out_dir / LOCK_FILE, os.O_RDONLY | os.O_NOFOLLOW)
    except OSError:
        return None  # no lock file (or not one of ours): nobody holds it
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return describe_lock_owner(fd)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def describe_lock_owner(fd: int) -> str:
    try:
        owner = json.loads(os.pread(fd, LOCK_INFO_BYTES, 0))
        return f"mempose-run pid {int(owner['pid'])} (started {owner['started']})"
    except (OSError, ValueError, KeyError, TypeError):
        return "another mempose-run (its pid is not written yet)"


class OutLock:
    """Exclusive ``flock`` on ``OUT/.mempose-run.lock`` for the whole run; the kernel drops it when the
    process dies, so a killed run leaves no stale lock. The file stays (deleting a lock file races)."""

    def __init__(self, out_dir: Path) -> None:
        out_dir.mkdir(parents=True, exist_ok=True)
        path = out_dir / LOCK_FILE
        try:
            self.fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        except OSError as exc:
            raise UsageError(f"{path}: cannot open the lock file ({exc.strerror})") from None
        for attempt in range(LOCK_ATTEMPTS):
            try:
                fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if attempt == LOCK_ATTEMPTS - 1:
                    owner = describe_lock_owner(self.fd)
                    os.close(self.fd)
                    raise UsageError(f"{out_dir} is in use by {owner}") from None
                time.sleep(LOCK_RETRY_S)
        started = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
        os.ftruncate(self.fd, 0)
        os.pwrite(self.fd, json.dumps({"pid": os.getpid(), "started": started}).encode(), 0)
        self.out_dir = out_dir

    def release(self) -> None:
        os.close(self.fd)


def _written_here(folder: str, name: str) -> bool:
    """Whether mempose-run writes a file called ``name`` in OUT's sub-folder ``folder`` ("" = OUT itself)."""
    if folder == RESULTS_DIR:
        return RESULTS_NAME.fullmatch(name) is not None
    if folder == VIS_DIR:
        return name.endswith(".png")
    return f"{folder}/{name}".lstrip("/") in SINGLE_OUTPUTS


def _atomic_temp_of(name: str) -> str | None:
    """The target of a temporary file of mempose.atomic (``.<target>.<random>.tmp``), else None."""
    if not (name.startswith(".") and name.endswith(".tmp")) or name.count(".") < 3:
        return None
    return name[1:-len(".tmp")].rsplit(".", 1)[0]


def tool_files(out_dir: Path) -> Iterator[Path]:
    """Every file mempose-run has written in OUT (temporary files a kill left included), summary.json first."""
    for name in SINGLE_OUTPUTS:
        path = out_dir / name
        if path.exists() or path.is_symlink():
            yield path
    for folder in ("", RESUME_DIR, RESULTS_DIR, VIS_DIR):
        directory = out_dir / folder
        if not directory.is_dir() or directory.is_symlink():
            continue
        with os.scandir(directory) as entries:
            for entry in entries:
                if not entry.is_file(follow_symlinks=False):
                    continue
                target = _atomic_temp_of(entry.name)
                if target is not None and _written_here(folder, target) or \
                        folder in (RESULTS_DIR, VIS_DIR) and _written_here(folder, entry.name):
                    yield Path(entry.path)


def check_out_layout(out_dir: Path) -> None:
    """OUT and the names mempose-run writes must be what it would write: folders and regular files."""
    if out_dir.exists() and not out_dir.is_dir():
        raise UsageError(f"--out {out_dir}: exists and is not a folder")
    for name in (RESULTS_DIR, VIS_DIR, RESUME_DIR):
        path = out_dir / name
        if (path.exists() or path.is_symlink()) and (path.is_symlink() or not path.is_dir()):
            raise UsageError(f"{path}: exists and is not a folder; mempose-run writes its {name} there")
    for name in (*SINGLE_OUTPUTS, LOCK_FILE):
        path = out_dir / name
        if (path.exists() or path.is_symlink()) and (path.is_symlink() or not path.is_file()):
            raise UsageError(f"{path}: exists and is not a regular file; mempose-run did not write it, move it away")


@dataclass
class ResumePoint:
    """Where ``--resume`` continues: ``lines`` complete lines (``offset`` bytes) are kept."""

    lines: int
    offset: int
    tallies: list[LineTally]  # of the kept lines, for the summary


def scan_poses(path: Path, names: list[str]) -> tuple[list[int], list[LineTally]]:
    """Byte offsets after each complete line of ``poses.jsonl`` (0 first) and the lines' tallies.

    A last line without its newline is what a kill leaves: dropped (the frame is redone). Any other
    damage, or a line of another frame than the run's order says, refuses the resume.
    """
    offsets: list[int] = [0]
    tallies: list[LineTally] = []
    if not path.is_file():
        return offsets, tallies
    with open(path, "rb") as handle:
        while True:
            line = handle.readline(MAX_LINE_BYTES + 1)
            if not line:
                break
            if not line.endswith(b"\n"):
                if len(line) > MAX_LINE_BYTES:
                    raise UsageError(f"--resume: {path}: line {len(tallies) + 1} is longer than "
                                     f"{MAX_LINE_BYTES} bytes; not a poses.jsonl of mempose-run")
                break
            number = len(tallies) + 1
            try:
                record = json.loads(line, parse_constant=_reject_constant)
                frame, tally = record["frame"], LineTally.of(record)
            except (ValueError, KeyError, TypeError, AttributeError) as exc:
                raise UsageError(f"--resume: {path}: line {number} is not a complete frame record ({exc}); "
                                 f"use --overwrite") from None
            if number > len(names) or frame != names[number - 1]:
                expected = names[number - 1] if number <= len(names) else "no frame"
                raise UsageError(f"--resume: {path}: line {number} is frame {frame!r}, the run's frame "
                                 f"{number} is {expected!r}; use --overwrite")
            tallies.append(tally)
            offsets.append(offsets[-1] + len(line))
    return offsets, tallies


def plan_resume(out_dir: Path, settings: dict[str, Any], names: list[str]) -> ResumePoint:
    """Check that OUT holds a run with these settings and find where to continue (reads only)."""
    settings_path = out_dir / SETTINGS_FILE
    if not settings_path.is_file():
        raise UsageError(f"--resume: {settings_path} not found: {out_dir} holds no run of mempose-run to continue")
    try:
        recorded = read_small_json(settings_path)
        if not isinstance(recorded, dict):
            raise ValueError("not a JSON object")
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise UsageError(f"--resume: {settings_path}: unreadable ({exc}); use --overwrite") from None
    for key, value in settings.items():
        if recorded.get(key) != value:
            raise UsageError(f"--resume: setting {key!r} differs from the run in {out_dir} "
                             f"({recorded.get(key)!r} there, {value!r} now); use the same settings or --overwrite")
    offsets, tallies = scan_poses(out_dir / POSES_FILE, names)
    keep = len(tallies)
    if settings["memory_mode"] == "update" and keep:
        # The checkpoint follows its line; a kill between the two leaves it one line behind: redo that frame.
        checkpoint_lines = MemoryCheckpoint.read_lines(out_dir / MEMORY_STATE_FILE)
        if checkpoint_lines > keep:
            raise UsageError(f"--resume: {out_dir / MEMORY_STATE_FILE} belongs to {checkpoint_lines} lines but "
                             f"{POSES_FILE} has {keep}; use --overwrite")
        keep = checkpoint_lines
    return ResumePoint(keep, offsets[keep], tallies[:keep])


def plan_output(out_dir: Path, args: argparse.Namespace, settings: dict[str, Any], names: list[str],
                check_lock: bool = True) -> ResumePoint | None:
    """Refuse an OUT this run must not write (UsageError); the resume point with --resume. Reads only."""
    check_out_layout(out_dir)
    if check_lock:
        owner = lock_holder(out_dir)
        if owner:
            raise UsageError(f"{out_dir} is in use by {owner}")
    if args.resume:
        if not out_dir.is_dir():
            raise UsageError(f"--resume: {out_dir} not found: nothing to continue")
        return plan_resume(out_dir, settings, names)
    if not args.overwrite:
        earlier = next(tool_files(out_dir), None)
        if earlier is not None:
            raise UsageError(f"{out_dir} holds outputs of an earlier run ({earlier.relative_to(out_dir)}); pass "
                             f"--overwrite to replace them, --resume to continue, or choose another --out")
    return None


def clear_outputs(out_dir: Path) -> None:
    """--overwrite: delete every file mempose-run wrote in OUT (summary.json first), nothing else."""
    for path in list(tool_files(out_dir)):
        path.unlink()


def prepare_resume(out_dir: Path, point: ResumePoint, names: list[str]) -> None:
    """Delete the old summary, cut ``poses.jsonl`` back to the kept lines, delete the redone frames' outputs."""
    with contextlib.suppress(FileNotFoundError):
        (out_dir / SUMMARY_FILE).unlink()  # first: it describes fewer lines than the finished run will have
    poses = out_dir / POSES_FILE
    if poses.is_file():
        os.truncate(poses, point.offset)
    redone = {vis_path(out_dir, name).name for name in names[point.lines:]}
    for path in list(tool_files(out_dir)):
        result = RESULTS_NAME.fullmatch(path.name) if path.parent.name == RESULTS_DIR else None
        if (_atomic_temp_of(path.name) is not None or result is not None and int(result.group(1)) >= point.lines
                or path.parent.name == VIS_DIR and path.name in redone):
            path.unlink()


def log_internal_error(out_dir: Path | None) -> Path:
    """Append the current exception's traceback to OUT/error.log (a temporary file when OUT is not ours)."""
    stamp = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    text = f"--- {stamp} mempose-run {' '.join(sys.argv[1:])}\n{traceback.format_exc()}"
    if out_dir is not None:
        path = out_dir / ERROR_LOG_FILE
        with open(path, "a") as handle:
            handle.write(text)
        return path
    fd, name = tempfile.mkstemp(prefix="mempose-run-error-", suffix=".log")
    with os.fdopen(fd, "w") as handle:
        handle.write(text)
    return Path(name)


# -------------------------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="mempose-run", description=__doc__.splitlines()[0])
    parser.add_argument("--images", required=True, help="frame folder (NOCS layout or the simple layout)")
    parser.add_argument("--model", required=True, help="model directory written by mempose-export")
    parser.add_argument("--out", default="mempose_out", help="output folder (default: mempose_out)")
    parser.add_argument("--update-memory", action="store_true", help="update the memory before each read")
    parser.add_argument("--save-memory", default=None, help="write the bank to this file at the end (atomically)")
    parser.add_argument("--vis", action="store_true", help="draw boxes and axes into OUT/vis/")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--intrinsics", default=None, help="fx,fy,cx,cy (default: the dataset's / REAL275)")
    group.add_argument("--camera", default=None, help="JSON file with fx, fy, cx, cy")
    parser.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads (at least 1)")
    parser.add_argument("--backend", choices=BACKENDS, default="onnxruntime",
                        help="graph runtime (openvino needs the mempose[openvino] extra)")
    parser.add_argument("--precision", choices=PRECISIONS, default="fp32",
                        help="int8: the model's int8 graphs (mempose-export --int8) where it has them; "
                             "bf16: the image backbone in bfloat16 (--backend openvino, a CPU with AMX or "
                             "AVX512-BF16)")
    parser.add_argument("--strict", action="store_true", help="stop at the first failed frame")
    parser.add_argument("--segmentation", default=None, help="folder of results_*.pkl test-time masks")
    parser.add_argument("--layout", choices=("auto", "nocs", "simple"), default="auto")
    existing = parser.add_mutually_exclusive_group()
    existing.add_argument("--overwrite", action="store_true",
                          help="delete the outputs of an earlier run in OUT first (only files mempose-run wrote)")
    existing.add_argument("--resume", action="store_true",
                          help="continue an interrupted or killed run in OUT (same settings)")
    parser.add_argument("--seed", type=int, default=0, help="seed of point sampling and memory noise (>= 0)")
    parser.add_argument("--max-batch", type=int, default=DEFAULT_MAX_BATCH,
                        help=f"most objects per encoder run: bounds memory on crowded frames, same poses "
                             f"(default {DEFAULT_MAX_BATCH})")
    parser.add_argument("--max-pixels", type=int, default=MAX_IMAGE_PIXELS,
                        help=f"refuse images of more pixels, from the file header before decoding (a frame "
                             f"error; default {MAX_IMAGE_PIXELS})")
    parser.add_argument("--allow-unverified", action="store_true",
                        help="run a model directory whose export was not verified against torch (or failed)")
    parser.add_argument("--no-progress", action="store_true")
    return parser


@dataclass
class RunState:
    """What main's last-resort handler needs: the OUT this process holds the lock of."""

    lock: OutLock | None = None


def main(argv: list[str] | None = None) -> int:
    state = RunState()
    with StopSignals() as signals:
        try:
            return run(argv, state, signals)
        except UsageError as exc:
            print(f"mempose-run: {exc}", file=sys.stderr)
            return 2
        except Interrupted as exc:  # outside the frame loop (which handles its own)
            print(f"mempose-run: interrupted ({signal.Signals(exc.signum).name})", file=sys.stderr)
            return exc.exit_code
        except Exception as exc:
            log = log_internal_error(state.lock.out_dir if state.lock else None)
            first_line = (str(exc).splitlines() or [""])[0]
            print(f"mempose-run: internal error ({type(exc).__name__}: {first_line}); traceback in {log}",
                  file=sys.stderr)
            return 1
        finally:
            if state.lock is not None:
                state.lock.release()


def run(argv: list[str] | None, state: RunState, signals: StopSignals) -> int:
    # 1. Everything that can be checked without the model: nothing is written before it all passed.
    args = build_parser().parse_args(argv)
    check_numbers(args)
    intrinsics = None
    if args.intrinsics:
        intrinsics = parse_intrinsics(args.intrinsics)
    elif args.camera:
        intrinsics = read_camera_file(args.camera)
    try:  # before the manifest's hash check: a usage error needs no file read
        check_precision_backend(args.precision, args.backend)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    out_dir = Path(args.out)
    if args.save_memory:
        check_save_memory_target(args.save_memory, out_dir, replace_allowed=args.overwrite or args.resume)
    source = open_source(args.images, args.layout, args.segmentation, intrinsics, args.max_pixels)
    settings = run_settings(args, source)
    plan_output(out_dir, args, settings, source.names)

    # 2. The model (its manifest and hashes).
    try:
        session = PoseSession(args.model, memory_mode=settings["memory_mode"], threads=args.threads,
                              seed=args.seed, backend=args.backend, precision=args.precision,
                              allow_unverified=args.allow_unverified, max_batch=args.max_batch)
    except (ManifestError, ImportError) as exc:  # ImportError: --backend openvino not installed
        raise UsageError(str(exc)) from None
    check_model_memory(session, args.save_memory)

    # 3. OUT, under its lock: the checks again (another run may have come and gone), then clear or resume.
    state.lock = OutLock(out_dir)
    resume = plan_output(out_dir, args, settings, source.names, check_lock=False)
    checkpoint = MemoryCheckpoint(out_dir, session) if session.memory_mode == "update" and session.bank is not None else None
    if resume is not None:
        if checkpoint is not None and resume.lines and checkpoint.restore() != resume.lines:
            raise UsageError(f"--resume: {out_dir / MEMORY_STATE_FILE} changed while starting; try again")
        prepare_resume(out_dir, resume, source.names)
    else:
        if args.overwrite:
            clear_outputs(out_dir)
        atomic_write_bytes(out_dir / SETTINGS_FILE, (strict_json(settings, indent=2) + "\n").encode())
    first = resume.lines if resume is not None else 0
    if checkpoint is not None:
        checkpoint.commit(first)
    runner = Runner(session, source, out_dir, vis=args.vis, seed=args.seed, append=resume is not None,
                    checkpoint=checkpoint, signals=signals)
    for tally in resume.tallies if resume is not None else []:
        runner.count(tally)

    # 4. The frames.
    progress = None
    if not args.no_progress:
        from tqdm import tqdm

        progress = tqdm(total=len(source.names), initial=first, desc="frames", unit="frame", dynamic_ncols=True,
                        file=sys.stderr)
    start = time.perf_counter()
    interrupted: Interrupted | None = None
    try:
        for index in range(first, len(source.names)):
            name = source.names[index]
            record = runner.process(index, name)
            if progress is not None:
                progress.update(1)
            if record["status"] != "ok":
                print(f"mempose-run: {name}: {record['error']}", file=sys.stderr)
                if args.strict:
                    break
    except Interrupted as exc:
        interrupted = exc
    finally:
        signals.deferred = True  # the final writes below are not cut short
        runner.close()
        if progress is not None:
            progress.close()
    if interrupted is not None:
        print(f"mempose-run: interrupted ({signal.Signals(interrupted.signum).name}) after "
              f"{runner.counts['frames']} frames; the outputs so far are complete, continue with --resume",
              file=sys.stderr)

    # 5. The bank (as of the last complete line) and the summary.
    save_memory_error = None
    if args.save_memory:
        bank = checkpoint.committed if checkpoint is not None else session.bank
        try:
            bank.save(args.save_memory)
        except OSError as exc:  # e.g. the disk filled up: say so, and still write the summary
            save_memory_error = f"--save-memory {args.save_memory}: {exc.strerror or exc}"
            print(f"mempose-run: {save_memory_error}", file=sys.stderr)
    summary = runner.summary(time.perf_counter() - start)
    summary.update(interrupted=interrupted is not None, model=str(args.model), memory_mode=session.memory_mode,
                   precision=session.precision, verification=verification_status(session),
                   allow_unverified=bool(args.allow_unverified), max_batch=args.max_batch,
                   resumed_after_lines=first, saved_memory=None if save_memory_error else args.save_memory,
                   save_memory_error=save_memory_error)
    atomic_write_bytes(out_dir / SUMMARY_FILE, strict_json(summary, indent=2).encode())
    print(f"frames {summary['frames']} (failed {summary['frames_failed']}), objects {summary['objects']} "
          f"(failed {summary['objects_failed']}), {summary['fps']:.2f} FPS")
    print("median ms per stage: " + ", ".join(f"{k} {v:.1f}" for k, v in summary["median_ms"].items() if v is not None))
    if interrupted is not None:
        return interrupted.exit_code
    return 0 if summary["frames_failed"] == 0 and save_memory_error is None else 1


if __name__ == "__main__":
    raise SystemExit(main())
