"""mempose-run: poses for every object of every RGB-D frame in a folder, on the CPU, without torch.

    mempose-run --images DIR --model MODEL_DIR [--out OUT] [--update-memory] [--memory BANK]
                [--save-memory PATH] [--vis] [--intrinsics fx,fy,cx,cy | --camera FILE]
                [--depth-scale M] [--max-depth M] [--segmentation SEG_DIR | --detections DET_DIR]
                [--layout auto|nocs|simple|housecat6d|wild6d]
                [--overwrite | --resume] [--threads N] [--strict] [--no-prefetch]
                [--backend onnxruntime|openvino] [--precision fp32|int8|bf16] [--seed S]
                [--max-batch N] [--max-pixels N] [--allow-unverified]
                [--pose-solver regression|umeyama]

This module is the command line: it checks every input that can be checked before the model loads
(usage errors: exit 2, one line), builds a :class:`~mempose.runtime.predictor.Predictor` with the
command's settings, and runs the frames through :class:`~mempose.runtime.runner.Runner` into OUT,
whose files, lock, ``--overwrite`` and ``--resume`` are :mod:`mempose.runtime.outputs`'.

A frame or object that fails is recorded with the file and the reason and the run goes on
(``--strict`` stops at the first failure). Exit status: 0 all frames succeeded, 1 some failed (or an
unexpected error, traceback in OUT/error.log), 2 usage error or a model directory that fails its
manifest check (one line, before any work), 130 SIGINT, 143 SIGTERM. The model's own memory bank is
never written; ``--save-memory`` writes the (updated) bank atomically elsewhere and ``--memory`` starts
a later run from such a file.
"""
from __future__ import annotations

import argparse
import contextlib
import hashlib
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mempose.atomic import atomic_write_bytes
from mempose.cli_common import (
    OneLineParser,
    UsageError,
    add_output_flags,
    add_version,
    progress_enabled,
    threads_arg,
    usage_error,
)
from mempose.conventions import DEFAULT_DEPTH_SCALE, DEFAULT_MAX_DEPTH, POSE_SOLVERS
from mempose.data.frames import MAX_IMAGE_PIXELS, FrameError, read_camera_file
from mempose.data.preprocess import Intrinsics
from mempose.runtime.manifest import MANIFEST_NAME, ManifestError, sha256_of
from mempose.runtime.outputs import (
    MEMORY_STATE_FILE,
    SETTINGS_FILE,
    SUMMARY_FILE,
    MemoryCheckpoint,
    OutLock,
    check_save_memory_target,
    clear_outputs,
    log_internal_error,
    plan_output,
    prepare_resume,
    strict_json,
)
from mempose.runtime.predictor import Predictor
from mempose.runtime.runner import LAYOUTS, FrameSource, Runner, check_layout_categories, open_source
from mempose.runtime.session import (
    BACKENDS,
    DEFAULT_MAX_BATCH,
    PRECISIONS,
    check_precision_backend,
)

__all__ = ["UsageError", "build_parser", "cli", "main"]

PROG = "mempose-run"
SIGNAL_EXIT_CODES = {signal.SIGINT: 130, signal.SIGTERM: 143}  # 128 + signal number, as a shell reports it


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

    def __enter__(self) -> StopSignals:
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


def read_camera_option(path: str) -> tuple[Intrinsics, float | None]:
    """``--camera FILE``: its intrinsics and depth_scale (None when the file gives none)."""
    if not Path(path).is_file():
        raise UsageError(f"--camera {path}: camera file not found")
    try:
        intrinsics, depth_scale = read_camera_file(path)
    except (FrameError, OSError) as exc:
        raise UsageError(f"--camera {exc}") from None
    assert intrinsics is not None
    return intrinsics, depth_scale


def check_numbers(args: argparse.Namespace) -> None:
    """The numeric flags argparse only types: ranges are checked here, before anything is read."""
    if args.seed < 0:
        raise UsageError(f"--seed must be a non-negative integer, got {args.seed}")
    for flag, value in (("--max-batch", args.max_batch), ("--max-pixels", args.max_pixels)):
        if value is not None and value < 1:
            raise UsageError(f"{flag} must be at least 1, got {value}")
    for flag, value in (("--depth-scale", args.depth_scale), ("--max-depth", args.max_depth)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise UsageError(f"{flag} must be a positive number of metres, got {value}")


def check_memory_file(path: str | None) -> None:
    """``--memory PATH`` before the model: a file (its contents are checked against the model later)."""
    if path is not None and not Path(path).is_file():
        raise UsageError(f"--memory {path}: memory bank file not found")


def check_model_memory(predictor: Predictor, save_memory: str | None) -> None:
    if not save_memory:
        return
    session = predictor.session
    if session.bank is None:
        raise UsageError("--save-memory: this model has no memory")
    model_bank = (session.model_dir / session.manifest.memory["file"]).resolve()
    if Path(save_memory).resolve() == model_bank:
        raise UsageError("--save-memory must not overwrite the model's own memory_bank.npz")


def verification_status(predictor: Predictor) -> str:
    """The export's check against torch, as recorded in the manifest: passed, failed or not verified."""
    record = predictor.manifest.data.get("verification")
    if not isinstance(record, dict):
        return "not verified"
    return "passed" if record.get("passed") is True else "failed"


def run_settings(args: argparse.Namespace, source: FrameSource) -> dict[str, Any]:
    """What makes two runs the same run (``--resume`` refuses to continue under other settings)."""
    model = Path(args.model).resolve()
    manifest = model / MANIFEST_NAME
    memory = Path(args.memory).resolve() if args.memory else None
    return {
        "model": str(model),
        "manifest_sha256": sha256_of(manifest) if manifest.is_file() else None,
        "images": str(source.root.resolve()),
        "layout": source.layout,
        "frames": {"count": len(source.names),
                   "sha256": hashlib.sha256(os.fsencode("\n".join(source.names))).hexdigest()},
        "segmentation": str(Path(args.segmentation).resolve()) if args.segmentation else None,
        "detections": str(source.detections.resolve()) if source.detections is not None else None,
        "intrinsics": source.intrinsics.to_dict() if source.intrinsics is not None else None,
        "depth_scale": source.depth_scale,
        "max_depth": args.max_depth,
        "memory": {"path": str(memory), "sha256": sha256_of(memory)} if memory is not None else None,
        "seed": args.seed,
        "memory_mode": "update" if args.update_memory else "frozen",
        "precision": args.precision,
        "backend": args.backend,
        "pose_solver": args.pose_solver,  # None: the manifest's (its hash is above)
        "vis": bool(args.vis),
        "max_pixels": args.max_pixels,
    }


# -------------------------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog=PROG,
                           description="Poses for every object of every RGB-D frame in a folder, on the CPU, "
                                       "with a model directory written by mempose-export.")
    parser.add_argument("--images", required=True,
                        help="frame folder: the NOCS layout (<stem>_color.png, _depth.png, _mask.png, _label.pkl), "
                             "the simple layout (color/, depth/, masks/, camera.json, labels.json), or a "
                             "HouseCat6D or Wild6D test set (docs/data_formats.md)")
    parser.add_argument("--model", required=True, help="model directory written by mempose-export")
    parser.add_argument("--out", default="mempose_out", help="output folder")
    parser.add_argument("--update-memory", action="store_true",
                        help="update the memory bank with each frame's objects before reading it (default: "
                             "frozen, the paper's protocol)")
    parser.add_argument("--memory", default=None,
                        help="start from this bank file (written by --save-memory) instead of the model's own; "
                             "its checksum, shape, strategy and categories are checked against the model")
    parser.add_argument("--save-memory", default=None,
                        help="write the bank to this file at the end (atomically; never the model's own)")
    parser.add_argument("--vis", action="store_true", help="draw boxes and axes into OUT/vis/ (with labels: the ground truth too, white)")
    camera = parser.add_mutually_exclusive_group()
    camera.add_argument("--intrinsics", default=None,
                        help="fx,fy,cx,cy of the colour camera in pixels (default: camera.json; NOCS layout: "
                             "the dataset's, else REAL275's)")
    camera.add_argument("--camera", default=None,
                        help="JSON file with the colour camera's fx, fy, cx, cy (and optionally depth_scale)")
    parser.add_argument("--depth-scale", type=float, default=None,
                        help=f"metres per unit of uint16 depth (default: the --camera file's or camera.json's "
                             f"depth_scale, else {DEFAULT_DEPTH_SCALE}, millimetres)")
    parser.add_argument("--max-depth", type=float, default=None,
                        help=f"depth limit of the hole filling in metres; farther depth is ignored (default: "
                             f"the model manifest's, AG-Pose's {DEFAULT_MAX_DEPTH:g})")
    parser.add_argument("--threads", type=threads_arg, default=None,
                        help="onnxruntime intra-op threads, at least 1 (default: one per physical core)")
    parser.add_argument("--backend", choices=BACKENDS, default="onnxruntime",
                        help="graph runtime (openvino needs the mempose[openvino] extra); choices: %(choices)s")
    parser.add_argument("--precision", choices=PRECISIONS, default="fp32",
                        help="int8: the model's int8 graphs (mempose-export --int8) where it has them; "
                             "bf16: the image backbone in bfloat16 (--backend openvino, a CPU with AMX or "
                             "AVX512-BF16); choices: %(choices)s")
    parser.add_argument("--pose-solver", choices=POSE_SOLVERS, default=None,
                        help="how R and t come out of the pose head: regression (the paper's) or umeyama (the "
                             "similarity fit of its keypoint NOCS to the keypoints); default: the model "
                             "manifest's (mempose-export --pose-solver)")
    parser.add_argument("--strict", action="store_true", help="stop at the first failed frame")
    parser.add_argument("--no-prefetch", action="store_true",
                        help="read each frame only once the previous one is done (default: the next frame's "
                             "files are read and decoded in a background thread while a frame is posed, "
                             "one frame ahead; the outputs are the same)")
    masks = parser.add_mutually_exclusive_group()
    masks.add_argument("--segmentation", default=None,
                       help="folder of NOCS results_*.pkl test-time masks (NOCS layout)")
    masks.add_argument("--detections", default=None,
                       help="folder of per-frame COCO-results JSON files, DIR/<frame>.json (category name, "
                            "score, RLE or polygon segmentation), e.g. your own segmenter's output")
    parser.add_argument("--layout", choices=("auto", *LAYOUTS), default="auto",
                        help="frame folder layout (auto: housecat6d or wild6d when the folder is one of these "
                             "test sets, else simple when color/ and depth/ exist, else nocs); choices: "
                             "%(choices)s")
    existing = parser.add_mutually_exclusive_group()
    existing.add_argument("--overwrite", action="store_true",
                          help="delete the outputs of an earlier run in OUT first (only files mempose-run wrote)")
    existing.add_argument("--resume", action="store_true",
                          help="continue an interrupted or killed run in OUT (same settings)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of point sampling (with each frame's name) and of the memory noise (>= 0)")
    parser.add_argument("--max-batch", type=int, default=DEFAULT_MAX_BATCH,
                        help="most objects per graph run: bounds memory on crowded frames, same poses")
    parser.add_argument("--max-pixels", type=int, default=MAX_IMAGE_PIXELS,
                        help="refuse images of more pixels, from the file header before decoding (a frame error)")
    parser.add_argument("--allow-unverified", action="store_true",
                        help="run a model directory whose export was not verified against torch (or failed)")
    add_output_flags(parser)
    add_version(parser)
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
            return usage_error(PROG, str(exc))
        except Interrupted as exc:  # outside the frame loop (which handles its own)
            print(f"{PROG}: interrupted ({signal.Signals(exc.signum).name})", file=sys.stderr)
            return exc.exit_code
        except Exception as exc:
            log = log_internal_error(state.lock.out_dir if state.lock else None)
            first_line = (str(exc).splitlines() or [""])[0]
            print(f"{PROG}: internal error ({type(exc).__name__}: {first_line}); traceback in {log}",
                  file=sys.stderr)
            return 1
        finally:
            if state.lock is not None:
                state.lock.release()


def cli() -> int:
    """The ``mempose-run`` console script: onnxruntime's process-wide thread pool of ``--threads`` (this
    process is the command's own), then :func:`main`. Programs that embed mempose call ``main`` or use
    ``Predictor``, which open per-session pools."""
    from mempose.runtime.ort_env import configure_global_pool

    threads = OneLineParser(add_help=False)
    threads.add_argument("--threads", type=threads_arg, default=None)
    try:
        known, _ = threads.parse_known_args(sys.argv[1:])
    except UsageError:  # a bad --threads value: main's parser gives the one-line usage error
        return main()
    # None: onnxruntime's default size (one thread per physical core); one shared pool measured ~15 %
    # faster per object than three non-spinning per-session pools on 2 cores.
    configure_global_pool(known.threads)
    return main()


def run(argv: list[str] | None, state: RunState, signals: StopSignals) -> int:
    # 1. Everything that can be checked without the model: nothing is written before it all passed.
    args = build_parser().parse_args(argv)
    check_numbers(args)
    intrinsics, camera_depth_scale = None, None
    if args.intrinsics:
        intrinsics = parse_intrinsics(args.intrinsics)
    elif args.camera:
        intrinsics, camera_depth_scale = read_camera_option(args.camera)
    depth_scale = args.depth_scale if args.depth_scale is not None else camera_depth_scale
    try:  # before the manifest's hash check: a usage error needs no file read
        check_precision_backend(args.precision, args.backend)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    out_dir = Path(args.out)
    if args.save_memory:
        check_save_memory_target(args.save_memory, out_dir, replace_allowed=args.overwrite or args.resume)
    check_memory_file(args.memory)
    source = open_source(args.images, args.layout, args.segmentation, intrinsics, args.max_pixels,
                         depth_scale=depth_scale, detections=args.detections)
    settings = run_settings(args, source)
    plan_output(out_dir, settings, source.names, resume=args.resume, overwrite=args.overwrite)

    # 2. The model (its manifest and hashes) and the bank to start from.
    try:
        predictor = Predictor(args.model, memory=settings["memory_mode"], threads=args.threads, seed=args.seed,
                              backend=args.backend, precision=args.precision, max_batch=args.max_batch,
                              memory_bank=args.memory, max_depth=args.max_depth,
                              allow_unverified=args.allow_unverified, pose_solver=args.pose_solver)
    except (ManifestError, ImportError) as exc:  # ImportError: --backend openvino not installed
        raise UsageError(str(exc)) from None
    except ValueError as exc:  # e.g. --memory with a model that has no memory
        raise UsageError(f"--memory {args.memory}: {exc}" if args.memory else str(exc)) from None
    check_model_memory(predictor, args.save_memory)
    check_layout_categories(source, predictor.category_set)  # a benchmark layout's classes and ids
    session = predictor.session

    # 3. OUT, under its lock: the checks again (another run may have come and gone), then clear or resume.
    state.lock = OutLock(out_dir)
    resume = plan_output(out_dir, settings, source.names, resume=args.resume, overwrite=args.overwrite,
                         check_lock=False)
    updating = session.memory_mode == "update" and session.bank is not None
    checkpoint = MemoryCheckpoint(out_dir, session) if updating else None
    if resume is not None:
        if checkpoint is not None and resume.lines and checkpoint.restore() != resume.lines:
            raise UsageError(f"--resume: {out_dir / MEMORY_STATE_FILE} changed while starting; try again")
        prepare_resume(out_dir, resume, source.names)
    else:
        if args.overwrite:
            clear_outputs(out_dir, source.names)
        atomic_write_bytes(out_dir / SETTINGS_FILE, (strict_json(settings, indent=2) + "\n").encode())
    first = resume.lines if resume is not None else 0
    if checkpoint is not None:
        checkpoint.commit(first)
    runner = Runner(predictor, source, out_dir, vis=args.vis, seed=args.seed, append=resume is not None,
                    checkpoint=checkpoint, signals=signals)
    for tally in resume.tallies if resume is not None else []:
        runner.count(tally)

    # 4. The frames.
    progress = None
    if progress_enabled(args):  # a bar only on a terminal
        from tqdm import tqdm

        progress = tqdm(total=len(source.names), initial=first, desc="frames", unit="frame", dynamic_ncols=True,
                        file=sys.stderr)
    start = time.perf_counter()
    interrupted: Interrupted | None = None
    try:
        if not args.no_prefetch:
            runner.read_ahead(first)  # runner.close() below stops it (a frame read ahead is dropped)
        for index in range(first, len(source.names)):
            name = source.names[index]
            record = runner.process(index, name)
            if progress is not None:
                progress.update(1)
            if record["status"] != "ok":
                print(f"{PROG}: {name}: {record['error']}", file=sys.stderr)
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
        print(f"{PROG}: interrupted ({signal.Signals(interrupted.signum).name}) after "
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
            print(f"{PROG}: {save_memory_error}", file=sys.stderr)
    summary = runner.summary(time.perf_counter() - start)
    summary.update(interrupted=interrupted is not None, model=str(args.model), memory_mode=session.memory_mode,
                   precision=session.precision, pose_solver=predictor.pose_solver,
                   verification=verification_status(predictor),
                   allow_unverified=bool(args.allow_unverified), max_batch=args.max_batch,
                   max_depth=predictor.max_depth, memory=args.memory,
                   resumed_after_lines=first, saved_memory=None if save_memory_error else args.save_memory,
                   save_memory_error=save_memory_error, settings=vars(args))
    atomic_write_bytes(out_dir / SUMMARY_FILE, strict_json(summary, indent=2).encode())
    print(f"frames {summary['frames']} (failed {summary['frames_failed']}), objects {summary['objects']} "
          f"(failed {summary['objects_failed']}), {summary['fps']:.2f} FPS")
    if not args.quiet:
        print("median ms per stage: " + ", ".join(f"{k} {v:.1f}" for k, v in summary["median_ms"].items()
                                                if v is not None))
    if interrupted is not None:
        return interrupted.exit_code
    return 0 if summary["frames_failed"] == 0 and save_memory_error is None else 1


if __name__ == "__main__":
    raise SystemExit(cli())
