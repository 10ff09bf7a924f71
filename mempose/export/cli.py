"""``mempose-export ckpt.pt [-o DIR] [--overwrite] [--opset N] [--no-verify]``
``[--int8 [--int8-force] [--int8-objects K]] [--pose-solver regression|umeyama] [--quiet]``.

``--pose-solver`` is recorded in the manifest: how the runtime turns the pose head's outputs into
poses (:mod:`mempose.geometry.pose_solver`; default: the paper's regression).

Exit status: 0 exported (and verified), 1 verification failed (the directory is written, its manifest
says so), the int8 graphs failed their accuracy check or the model has no layer int8 applies to (the
fp32 directory is written without them),
2 usage error, an output path that is not ours to replace (checked before anything is read), or an
unreadable or refused checkpoint. Ctrl-C exits 130 and SIGTERM 143, after removing the staging folder
(an existing model directory stays as it was unless the new one was already in place).
"""
from __future__ import annotations

import argparse
import sys

from mempose.cli_common import OneLineParser, UsageError, add_output_flags, add_version, positive_int, run_cli
from mempose.conventions import DEFAULT_POSE_SOLVER, POSE_SOLVERS
from mempose.eval.parity import DEFAULT_TEST_OBJECTS
from mempose.export.exporter import DEFAULT_OPSET
from mempose.model.checkpoint import CheckpointError

PROG = "mempose-export"
INTERRUPTED_EXIT_CODE = 130


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog=PROG,
        description="Export a MemPose checkpoint to three ONNX graphs, a NumPy memory bank and a manifest.",
    )
    parser.add_argument("checkpoint", help="ckpt.pt written by mempose-init or mempose-train")
    parser.add_argument("-o", "--out", default=None,
                        help="model directory: a new path, an empty folder or, with --overwrite, an earlier "
                             "model directory (when not given: next to the checkpoint, named after it)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing mempose model directory at --out (nothing else is ever replaced)")
    parser.add_argument("--opset", type=positive_int, default=DEFAULT_OPSET, help="ONNX opset")
    parser.add_argument("--no-verify", action="store_true", help="skip the onnxruntime-vs-torch check")
    parser.add_argument("--verify-frames", type=positive_int, default=3,
                        help="frames per memory mode in the onnxruntime-vs-torch check")
    parser.add_argument("--int8", action="store_true",
                        help="also write dynamic int8 graphs (encoder.int8.onnx), checked against fp32")
    parser.add_argument("--int8-force", action="store_true",
                        help="keep the int8 graphs even when they fail the accuracy check (implies --int8)")
    parser.add_argument("--int8-objects", type=positive_int, default=DEFAULT_TEST_OBJECTS,
                        help="rendered objects in the int8 accuracy check")
    parser.add_argument("--pose-solver", choices=POSE_SOLVERS, default=DEFAULT_POSE_SOLVER,
                        help="how the runtime gets R and t from the pose head, recorded in the manifest: "
                             "regression = the head's regressed pose (the paper's); umeyama = the similarity fit "
                             "of the head's keypoint NOCS to the keypoints, size regressed (default: regression)")
    add_output_flags(parser, progress=False)  # no bar; --quiet silences the per-file log lines
    add_version(parser)
    return parser


def result_line(report) -> str:
    """The one line that remains with --quiet: where the model went and how far it was checked."""
    checked = {None: "not verified (--no-verify)", True: "verified against torch"}[report.verified]
    if report.int8 is not None:
        checked += ", int8 graphs kept" + ("" if report.int8.passed else " although they failed their check")
    return f"wrote {report.out_dir}: {checked}, {report.seconds:.1f} s"


def _main(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)
    from mempose.eval.parity import ParityError
    from mempose.export.exporter import ExportError, OutputDirRefused, export_model

    log = (lambda _line: None) if args.quiet else print
    try:
        report = export_model(args.checkpoint, args.out, opset=args.opset, verify=not args.no_verify,
                              verify_frames=args.verify_frames, int8=args.int8, int8_force=args.int8_force,
                              int8_objects=args.int8_objects, overwrite=args.overwrite, log=log,
                              pose_solver=args.pose_solver)
    except (CheckpointError, OutputDirRefused) as exc:
        raise UsageError(str(exc)) from None
    except ExportError as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)  # not a usage error: the directory was written
        return 1
    except ParityError as exc:  # the int8 check could not run; the staging folder is gone, nothing swapped in
        print(f"{PROG}: int8 check failed to run: {exc}; nothing was written", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # the exporter has removed its staging folder by now
        print(f"{PROG}: interrupted", file=sys.stderr)
        return INTERRUPTED_EXIT_CODE
    print(result_line(report))
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_cli(PROG, lambda: _main(argv))


if __name__ == "__main__":
    raise SystemExit(main())
