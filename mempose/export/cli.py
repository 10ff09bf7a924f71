"""``mempose-export ckpt.pt [-o DIR] [--overwrite] [--opset N] [--no-verify]``
``[--int8 [--int8-force] [--int8-objects K]]``.

Exit status: 0 exported (and verified), 1 verification failed (the directory is written, its manifest
says so) or the int8 graphs failed their accuracy check (the fp32 directory is written without them),
2 usage error, an output path that is not ours to replace (checked before anything is read), or an
unreadable or refused checkpoint. Ctrl-C exits 130 and SIGTERM 143, after removing the staging folder
(an existing model directory stays as it was unless the new one was already in place).
"""
from __future__ import annotations

import argparse
import sys

from mempose.model.checkpoint import CheckpointError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mempose-export",
        description="Export a MemPose checkpoint to three ONNX graphs, a NumPy memory bank and a manifest.",
    )
    parser.add_argument("checkpoint", help="ckpt.pt written by mempose-init or mempose-train")
    parser.add_argument("-o", "--out", default=None,
                        help="model directory (default: next to the checkpoint, named after it); a new path, "
                             "an empty folder or, with --overwrite, an earlier model directory")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing mempose model directory at --out (nothing else is ever replaced)")
    parser.add_argument("--opset", type=int, default=17, help="ONNX opset (default 17)")
    parser.add_argument("--no-verify", action="store_true", help="skip the onnxruntime-vs-torch check")
    parser.add_argument("--verify-frames", type=int, default=3, help="frames per memory mode in the check")
    parser.add_argument("--int8", action="store_true",
                        help="also write dynamic int8 graphs (encoder.int8.onnx), checked against fp32")
    parser.add_argument("--int8-force", action="store_true",
                        help="keep the int8 graphs even when they fail the accuracy check (implies --int8)")
    parser.add_argument("--int8-objects", type=int, default=64,
                        help="rendered objects in the int8 accuracy check (default 64)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    for flag, value in (("--int8-objects", args.int8_objects), ("--verify-frames", args.verify_frames)):
        if value < 1:
            print(f"mempose-export: {flag} must be at least 1, not {value}", file=sys.stderr)
            return 2
    from mempose.export.exporter import ExportError, OutputDirRefused, export_model

    try:
        export_model(args.checkpoint, args.out, opset=args.opset, verify=not args.no_verify,
                     verify_frames=args.verify_frames, int8=args.int8, int8_force=args.int8_force,
                     int8_objects=args.int8_objects, overwrite=args.overwrite)
    except (CheckpointError, OutputDirRefused) as exc:
        print(f"mempose-export: {exc}", file=sys.stderr)
        return 2
    except ExportError as exc:
        print(f"mempose-export: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # the exporter has removed its staging folder by now
        print("mempose-export: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
