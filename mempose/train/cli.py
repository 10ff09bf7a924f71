"""``mempose-train``: the command line over :func:`mempose.train.trainer.train`.

Every flag's default is :class:`~mempose.train.trainer.TrainSettings`' (one place); a refused setting
(:class:`~mempose.train.trainer.TrainUsageError`, a refused checkpoint) is one line and exit 2 before any
work. Under ``torchrun`` (``WORLD_SIZE`` > 1) the process group is set up here and torn down at the end.
"""
from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable

import torch
import torch.distributed as dist

from mempose.cli_common import (
    OneLineParser,
    UsageError,
    add_output_flags,
    add_version,
    progress_enabled,
    run_cli,
    threads_arg,
)
from mempose.model.config import PRESETS
from mempose.train.trainer import TrainSettings, train

PROG = "mempose-train"


def name_value_arg(form: str, example: str) -> Callable[[str], tuple[str, float]]:
    """The parser of a ``NAME=NUMBER`` flag (``--loss-weight``, ``--instance-weight``); names and ranges
    are checked by the trainer, which knows the loss terms and the category set."""
    def parse(text: str) -> tuple[str, float]:
        name, sep, value = text.partition("=")
        try:
            if not sep:
                raise ValueError
            return name.strip(), float(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: expected {form}, e.g. {example}") from None
    return parse


loss_weight_arg = name_value_arg("NAME=VALUE", "nocs=6")
instance_weight_arg = name_value_arg("CLASS=WEIGHT", "mug=3")


def build_parser() -> argparse.ArgumentParser:
    """mempose-train's flags; their defaults are :class:`TrainSettings`' (one place)."""
    defaults = TrainSettings(data=[], out="")
    parser = OneLineParser(prog=PROG, description="Train MemPose on NOCS-layout data (Adam, cyclic learning "
                                                  "rate, exact resume, optional DDP under torchrun).")
    parser.add_argument("--preset", default=defaults.preset, choices=sorted(PRESETS),
                        help="network preset (ignored with --init)")
    parser.add_argument("--init", default=None, help="start from this checkpoint (mempose-init output)")
    parser.add_argument("--data", action="append", required=True, help="training root (repeatable): a NOCS-layout folder, or a HouseCat6D dataset or scene folder")
    parser.add_argument("--iters", type=int, required=True, help="train up to this iteration")
    parser.add_argument("--batch", type=int, default=defaults.batch, help="global batch size (split over ranks)")
    parser.add_argument("--out", required=True, help="checkpoint to write (atomically, periodically)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run saved in --out (same network, batch, seed, learning rates, "
                             "cycles and schedule length; --iters may grow); when --out does not exist yet, start "
                             "from the beginning")
    parser.add_argument("--overwrite", action="store_true",
                        help="train from the start over an existing --out (only a MemPose checkpoint) and --log")
    parser.add_argument("--seed", type=int, default=defaults.seed, help="seed of batch order and augmentation")
    parser.add_argument("--save-every", type=int, default=defaults.save_every,
                        help="write the checkpoint every this many iterations (and at the end)")
    parser.add_argument("--log-every", type=int, default=defaults.log_every,
                        help="average the losses into one history record every this many iterations")
    parser.add_argument("--base-lr", type=float, default=defaults.base_lr, help="lowest cyclic learning rate")
    parser.add_argument("--max-lr", type=float, default=defaults.max_lr, help="highest cyclic learning rate")
    parser.add_argument("--schedule-iters", type=int, default=None,
                        help="lay the learning-rate cycles over this many iterations instead of --iters (to "
                             "stop part-way through a longer schedule, e.g. at the end of its first cycle)")
    parser.add_argument("--cycles", type=int, default=defaults.cycles,
                        help="triangular2 learning-rate cycles over the run")
    parser.add_argument("--loss-weight", type=loss_weight_arg, action="append", default=[], metavar="NAME=VALUE",
                        help="override one loss weight (repeatable; pose, div, ocd, rec, nocs, delta); saved in "
                             "the checkpoint, kept by --resume; with --resume a changed weight applies from the "
                             "checkpoint's iteration on and is recorded in the history")
    parser.add_argument("--symmetric-hidden-handle", action="store_true",
                        help="label a mug whose handle is hidden (handle_visibility 0) yaw-free, as a bottle "
                             "(the evaluation scores it so; AG-Pose keeps its labelled yaw); saved in the "
                             "checkpoint, kept by --resume; with --resume it applies from the checkpoint's "
                             "iteration on and is recorded in the history")
    parser.add_argument("--instance-weight", type=instance_weight_arg, action="append", default=[],
                        metavar="CLASS=WEIGHT",
                        help="pick a frame's instances of this class WEIGHT times as often as others (each item "
                             "is one instance of its frame, uniform by default; repeatable); saved in the "
                             "checkpoint, kept by --resume; with --resume other weights apply from the "
                             "checkpoint's iteration on and are recorded in the history")
    parser.add_argument("--memory-length", type=int, default=None,
                        help="override the preset's memory length L (0 = the no-memory baseline)")
    parser.add_argument("--categories", default=None, metavar="NAME|FILE",
                        help="category set the network is built for: a built-in name (nocs, housecat6d) or a "
                             "JSON file (docs in mempose.categories); default: nocs, or the --init checkpoint's")
    parser.add_argument("--device", default=defaults.device,
                        help="torch device: auto (CUDA when available, else CPU), cpu, cuda or cuda:N")
    parser.add_argument("--threads", type=threads_arg, default=None,
                        help="torch intra-op threads (when not given: torch's own choice)")
    parser.add_argument("--log", default=None,
                        help="also write the history as JSON lines here, one flushed line per record (an "
                             "existing one needs --resume, which keeps its history, or --overwrite)")
    parser.add_argument("--val-data", action="append", default=[],
                        help="held-out root, NOCS or HouseCat6D layout (repeatable): pose metrics on its ground-truth "
                             "masks join the log every --val-every iterations")
    parser.add_argument("--val-every", type=int, default=defaults.val_every,
                        help="iterations between held-out metrics (a multiple of --log-every)")
    parser.add_argument("--depth-cache-mb", type=int, default=defaults.depth_cache_mb,
                        help="memory for the hole-filled depth of frames, filled once (0 = fill every time)")
    add_output_flags(parser)
    add_version(parser)
    return parser


def _main(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo")
    settings = TrainSettings(
        data=args.data, out=args.out, preset=args.preset, init=args.init, iters=args.iters, batch=args.batch,
        base_lr=args.base_lr, max_lr=args.max_lr, cycles=args.cycles, schedule_iters=args.schedule_iters, seed=args.seed,
        save_every=args.save_every, log_every=args.log_every, resume=args.resume, overwrite=args.overwrite,
        memory_length=args.memory_length, categories=args.categories, device=args.device, threads=args.threads,
        progress=progress_enabled(args), quiet=args.quiet, log=args.log, val_data=args.val_data,
        val_every=args.val_every, depth_cache_mb=args.depth_cache_mb, loss_weights=dict(args.loss_weight),
        symmetric_hidden_handle=args.symmetric_hidden_handle, instance_weights=dict(args.instance_weight),
        extra_meta={"command": " ".join(sys.argv)},
    )
    try:
        summary = train(settings)
    except (ValueError, FileNotFoundError) as exc:  # TrainUsageError and CheckpointError among them
        raise UsageError(str(exc)) from None
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    if summary["rank"] == 0:
        losses = [r for r in summary["history"] if "total" in r]
        last = losses[-1] if losses else {}
        print(f"trained to iteration {summary['iterations']} in {summary['seconds']:.0f} s; last losses "
              + ", ".join(f"{k} {v:.4f}" for k, v in last.items() if k != "iter" and not k.startswith("val_")))
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_cli(PROG, lambda: _main(argv))


if __name__ == "__main__":
    raise SystemExit(main())
