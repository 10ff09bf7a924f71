"""The training run behind ``mempose-train`` (flags: :mod:`mempose.train.cli`): Adam + cyclic learning
rate on NOCS-layout data, exact resume, optional DDP.

What makes resume exact (bit-for-bit on the same machine and thread count):

* the batch order is a pure function of (seed, epoch): a permutation from
  ``np.random.default_rng((seed, epoch))``, split into batches (incomplete last batch dropped);
* every sample's randomness is a pure function of (seed, epoch, index) (the dataset's contract);
* the in-network augmentation and the memory noise come from two ``torch.Generator`` s whose states
  are saved; so are the global torch RNG (dropout), the optimizer, the scheduler and the iteration;
* the memory buffers are part of the model state dict.

Before any work :func:`check_settings` refuses (``mempose-train`` exits 2 with one line) settings that
cannot train (non-positive counts, missing ``--data`` folders) and an existing ``--out`` that would be
replaced without being asked: it needs ``--resume`` (continue it) or ``--overwrite`` (train from the
start over it; only a MemPose checkpoint is replaced). ``--resume`` needs a mempose-train checkpoint
(optimizer, scheduler and RNG state) of the same network config (preset, memory length, category set
(``--categories``; a checkpoint from before category sets is the ``nocs`` set), ...; the
``--init`` checkpoint's with ``--init``) and the same ``RESUME_SETTINGS`` (batch, seed, learning rates,
cycles: the saved scheduler and batch order would silently override or break the new ones); ``--iters``
may grow. ``--resume`` without an existing ``--out`` starts from the beginning.

Loss weights (``--loss-weight NAME=VALUE``, :attr:`TrainSettings.loss_weights`) are training settings,
not part of the network: they override the preset's (or the ``--init`` / resumed checkpoint's) weights
by name, are saved in the checkpoint's config, and a ``--resume`` without the flag keeps the saved ones.
A resumed run that changes them (a later cycle with another loss balance) goes on from its iteration
with the new weights and writes a history record ``{"iter": N, "loss_weights": {...}}``, so the log
says where the balance changed.

The hidden-handle label rule (``--symmetric-hidden-handle``, :attr:`TrainSettings.symmetric_hidden_handle`;
:class:`mempose.train.dataset.NocsTrainDataset`) is a training setting of the same kind: off by default
(AG-Pose's labels), saved in the checkpoint's settings, kept by a ``--resume`` without the flag, and when
a resume turns it on it applies from that iteration with the record ``{"iter": N,
"symmetric_hidden_handle": true}``. Once on, a run keeps it (there is no flag to turn it off).

Instance weights (``--instance-weight CLASS=W``, :attr:`TrainSettings.instance_weights`; which instance
of a frame an item is, :meth:`mempose.train.dataset.NocsTrainDataset.instance_order`) are one too: none
by default (uniform, AG-Pose), saved in the checkpoint's settings, kept by a ``--resume`` without the
flag; a resume that gives other weights applies them from its iteration with the record ``{"iter": N,
"instance_weights": {...}}``.

Multi-GPU: run under ``torchrun``; rank r takes the r-th slice of every global batch, gradients are
averaged by DDP, and the memory entries of all ranks are gathered (in rank order) before the update,
which every rank applies with the same noise, so the banks stay identical on every rank.
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor

from mempose.atomic import atomic_write_bytes
from mempose.categories import CategorySet, CategorySetError, get_category_set
from mempose.errors import MemPoseError
from mempose.geometry.fps import fps_index_chain
from mempose.model.checkpoint import CheckpointError, atomic_torch_save, check_replaceable, read_checkpoint
from mempose.model.config import MemPoseConfig, get_preset
from mempose.model.losses import LOSS_TERMS, MemPoseLoss
from mempose.model.network import MemPose, random_point_augmentation

TARGET_KEYS = ("rotation", "translation", "size", "points", "point_mask")
POSITIVE_SETTINGS = ("iters", "batch", "save_every", "log_every", "cycles", "val_every")
# what a checkpoint needs for --resume (written by save() below)
RESUME_STATE = ("optimizer", "scheduler", "aug_generator", "memory_generator", "torch_rng", "history")
# settings a resumed run must share with the checkpoint's run
RESUME_SETTINGS = ("batch", "seed", "base_lr", "max_lr", "cycles", "schedule_iters")
MAX_LOG_LINE_BYTES = 1 << 16  # one history record is ~200 bytes


@dataclass
class TrainSettings:
    data: list[str]
    out: str
    preset: str = "tiny"
    init: str | None = None  # start from this checkpoint (e.g. mempose-init with DINOv2 weights)
    iters: int = 1000
    schedule_iters: int | None = None  # the cyclic schedule's length (None: iters); may exceed iters
    batch: int = 16  # global batch (split over ranks)
    base_lr: float = 2e-5
    max_lr: float = 5e-4
    cycles: int = 3  # triangular2 cycles over the run (AG-Pose: 3 over 120k iterations)
    seed: int = 0
    save_every: int = 200
    log_every: int = 10
    workers: int = 0
    resume: bool = False
    overwrite: bool = False  # train from the start over an existing ``out`` (a MemPose checkpoint)
    memory_length: int | None = None  # override of the preset (0 = the no-memory baseline)
    categories: str | None = None  # category set: built-in name or JSON file (None: nocs / the --init's)
    device: str = "auto"
    threads: int | None = None
    progress: bool = True
    quiet: bool = False  # no status lines (resuming, nothing to do)
    log: str | None = None  # JSON-lines history, one flushed line per record (kept across --resume)
    val_data: list[str] = field(default_factory=list)  # held-out roots for the learning curve
    val_every: int = 100  # held-out metrics every this many iterations (a multiple of log_every)
    depth_cache_mb: int = 2048  # hole-filled depth kept in memory (bounded; 0 = none)
    loss_weights: dict[str, float] = field(default_factory=dict)  # overrides by term (module doc)
    symmetric_hidden_handle: bool = False  # hidden-handle mugs get yaw-free labels (module doc)
    instance_weights: dict[str, float] = field(default_factory=dict)  # class -> weight of its instances (module doc)
    extra_meta: dict[str, Any] = field(default_factory=dict)


def _dist_info() -> tuple[int, int]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def gather_entries(category: Tensor, entries: Tensor) -> tuple[Tensor, Tensor]:
    """All ranks' (category, entry) in rank order; the local slice keeps its autograd graph."""
    rank, world = _dist_info()
    cats = [torch.empty_like(category) for _ in range(world)]
    ents = [torch.empty_like(entries) for _ in range(world)]
    dist.all_gather(cats, category.contiguous())
    dist.all_gather(ents, entries.detach().contiguous())
    ents[rank] = entries
    return torch.cat(cats), torch.cat(ents)


def epoch_batches(num_items: int, batch: int, seed: int, epoch: int) -> list[np.ndarray]:
    """The global batches of one epoch: a seeded permutation cut into full batches."""
    order = np.random.default_rng((seed, epoch)).permutation(num_items)
    count = num_items // batch
    return [order[i * batch:(i + 1) * batch] for i in range(count)]


def batch_stream(dataset, batch: int, seed: int, start_iter: int, rank: int, world: int) -> Iterator[tuple[int, int, np.ndarray]]:
    """(iteration, epoch, this rank's item indices) from ``start_iter`` on, forever."""
    per_epoch = len(dataset) // batch
    if per_epoch == 0:
        raise ValueError(f"{len(dataset)} training frames are fewer than one batch of {batch}")
    iteration = start_iter
    while True:
        epoch, offset = divmod(iteration, per_epoch)
        batches = epoch_batches(len(dataset), batch, seed, epoch)
        for global_batch in batches[offset:]:
            yield iteration, epoch, np.array_split(global_batch, world)[rank]
            iteration += 1


def collate(items: list[dict]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key in items[0]:
        values = [item[key] for item in items]
        out[key] = torch.stack(values) if isinstance(values[0], Tensor) else values
    return out


def make_scheduler(optimizer: torch.optim.Optimizer, settings: TrainSettings) -> torch.optim.lr_scheduler.CyclicLR:
    # The cycles are laid over schedule_iters, so a run can stop (and be reproduced) part-way through a
    # longer schedule, e.g. at the end of its first cycle.
    step_up = max(1, (settings.schedule_iters or settings.iters) // (2 * settings.cycles))
    return torch.optim.lr_scheduler.CyclicLR(
        optimizer, base_lr=settings.base_lr, max_lr=settings.max_lr, step_size_up=step_up,
        mode="triangular2", cycle_momentum=False,
    )


class TrainUsageError(ValueError, MemPoseError):
    """Settings refused before any work (``mempose-train`` exits 2 with this one line)."""


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def check_settings(settings: TrainSettings) -> dict[str, Any] | None:
    """Refuse what cannot work or would replace a file unasked (module doc); before any work.

    Returns the checkpoint to resume from (``resume`` over an existing ``out``), else None. Raises
    :class:`TrainUsageError` or :class:`CheckpointError` (an unreadable or refused checkpoint).
    """
    for name in POSITIVE_SETTINGS:
        value = getattr(settings, name)
        if not isinstance(value, int) or value < 1:
            raise TrainUsageError(f"{flag(name)} must be a positive integer, not {value!r}")
    if settings.schedule_iters is not None and (not isinstance(settings.schedule_iters, int)
                                                or settings.schedule_iters < 1):
        raise TrainUsageError(f"--schedule-iters must be a positive integer, not {settings.schedule_iters!r}")
    if settings.threads is not None and settings.threads < 1:
        raise TrainUsageError(f"--threads must be at least 1, not {settings.threads}")
    for name in ("base_lr", "max_lr"):
        value = getattr(settings, name)
        if not math.isfinite(value) or value <= 0:
            raise TrainUsageError(f"{flag(name)} must be a positive number, not {value!r}")
    if settings.depth_cache_mb < 0:
        raise TrainUsageError(f"--depth-cache-mb must be 0 or more, not {settings.depth_cache_mb}")
    if settings.memory_length is not None and settings.memory_length < 0:
        raise TrainUsageError(f"--memory-length must be 0 or more, not {settings.memory_length}")
    for name, value in settings.loss_weights.items():
        if name not in LOSS_TERMS:
            raise TrainUsageError(f"--loss-weight {name}: not a loss term; choose from {', '.join(LOSS_TERMS)}")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
            raise TrainUsageError(f"--loss-weight {name}={value!r}: a weight must be a finite number of 0 or more")
    if not settings.data:
        raise TrainUsageError("no --data folder given")
    for folder in settings.data:
        if not Path(folder).is_dir():
            raise TrainUsageError(f"{folder}: --data folder not found")
    if settings.val_data and settings.val_every % settings.log_every:
        raise TrainUsageError(f"--val-every {settings.val_every} must be a multiple of --log-every "
                              f"{settings.log_every} (its metrics join that iteration's log line)")
    for folder in settings.val_data:
        if not Path(folder).is_dir():
            raise TrainUsageError(f"{folder}: --val-data folder not found")
    if settings.log:
        check_log_path(settings.log, settings)
    if settings.resume and settings.overwrite:
        raise TrainUsageError("--resume continues --out and --overwrite trains over it from the start: give one")
    if settings.init:
        init_config = checkpoint_config(read_checkpoint(settings.init), settings.init)
    else:
        try:
            init_config = get_preset(settings.preset)
        except ValueError as exc:
            raise TrainUsageError(str(exc)) from None
    if settings.memory_length is not None and settings.memory_length != init_config.memory_length:
        if settings.init:
            raise TrainUsageError("--memory-length cannot change the memory of an --init checkpoint")
        init_config = init_config.replace(memory_length=settings.memory_length)
    category_set = settings_category_set(settings)
    if category_set is not None and category_set != init_config.category_set:
        if settings.init:
            raise TrainUsageError(f"--categories {settings.categories}: the --init checkpoint was built for the "
                                  f"category set {init_config.category_set.label} (its memory and NOCS head are "
                                  f"sized for it), not {category_set.label}")
        init_config = init_config.replace(category_set=category_set)
    for name, value in settings.instance_weights.items():
        if name not in init_config.category_set.names:
            raise TrainUsageError(f"--instance-weight {name}: not a class of the category set "
                                  f"{init_config.category_set.label} ({', '.join(init_config.category_set.names)})")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise TrainUsageError(f"--instance-weight {name}={value!r}: a weight must be a finite number above 0")
    out = Path(settings.out)
    if not os.path.lexists(out):
        return None  # also with --resume: a fresh start
    if settings.overwrite:
        check_replaceable(out)
        return None
    if not settings.resume:
        raise TrainUsageError(f"{out}: exists; pass --resume to continue it or --overwrite to train from the "
                              f"start over it")
    if out.is_symlink() or not out.is_file():
        raise TrainUsageError(f"{out}: exists and is not a checkpoint file")
    payload = read_checkpoint(out)
    check_resumable(payload, out, init_config, settings)
    return payload


def settings_category_set(settings: TrainSettings) -> CategorySet | None:
    """The set ``--categories`` names (a built-in or a JSON file), None when not given;
    :class:`TrainUsageError` naming the file and the reason."""
    if settings.categories is None:
        return None
    try:
        return get_category_set(settings.categories)
    except CategorySetError as exc:
        raise TrainUsageError(f"--categories {exc}") from None


def checkpoint_config(payload: dict[str, Any], path: str | os.PathLike) -> MemPoseConfig:
    try:
        return MemPoseConfig.from_dict(payload["config"])
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: invalid config in checkpoint: {exc}") from None


def check_resumable(payload: dict[str, Any], path: Path, config: MemPoseConfig, settings: TrainSettings) -> None:
    """Raise :class:`TrainUsageError` unless ``settings`` can continue the run saved in ``payload``."""
    extra = payload.get("extra")
    missing = [key for key in RESUME_STATE if not isinstance(extra, dict) or key not in extra]
    if missing:
        raise TrainUsageError(f"{path}: --resume needs the optimizer and RNG state of a mempose-train checkpoint "
                              f"and this one has no {missing[0]!r}; start from it with --init instead")
    meta = payload.get("train_meta")
    if not isinstance(meta, dict) or not isinstance(meta.get("iterations"), int):
        raise TrainUsageError(f"{path}: --resume needs the iteration count of a mempose-train checkpoint")
    saved = checkpoint_config(payload, path)
    saved_config = saved.to_dict()
    wanted = config.replace(loss_weights=saved.loss_weights).to_dict()  # training settings, not the network
    if saved_config != wanted:
        differing = sorted(key for key in wanted if saved_config.get(key) != wanted[key])
        key = "preset" if "preset" in differing else differing[0]
        if key != "preset" and "category_set" in differing:  # (categories, its names, differ with it)
            saved_set = checkpoint_config(payload, path).category_set
            raise TrainUsageError(f"{path}: was trained for the category set {saved_set.label} but this run "
                                  f"builds {config.category_set.label}; --resume needs the same network (pass "
                                  f"the same --categories)")
        raise TrainUsageError(f"{path}: was trained with {key} {saved_config.get(key)!r} but this run builds "
                              f"{wanted[key]!r}; --resume needs the same network")
    saved = saved_settings(payload)
    for name in RESUME_SETTINGS:
        if name == "schedule_iters":
            # Compared by the saved run's effective length (no --schedule-iters means its --iters), so a
            # run started with --iters 4000 continues with --schedule-iters 4000. Without the flag the
            # saved scheduler goes on with its own cycles, which is how --iters may grow.
            if settings.schedule_iters is None or "iters" not in saved:
                continue
            saved_value = saved.get("schedule_iters") or saved["iters"]
            value = settings.schedule_iters
        elif name in saved:
            saved_value, value = saved[name], getattr(settings, name)
        else:
            continue
        if saved_value != value:
            raise TrainUsageError(f"{path}: was trained with {flag(name)} {saved_value} but this run asks for "
                                  f"{value}; --resume needs the same value")


def saved_settings(payload: dict[str, Any]) -> dict[str, Any]:
    """The settings a mempose-train checkpoint was saved with (``train_meta["settings"]``), {} if unreadable."""
    meta = payload.get("train_meta")
    try:
        saved = json.loads(meta.get("settings", "{}")) if isinstance(meta, dict) else {}
    except (TypeError, ValueError):
        return {}
    return saved if isinstance(saved, dict) else {}


def check_log_path(log: str, settings: TrainSettings) -> None:
    """``--log`` is rewritten at the start (with the resumed checkpoint's history) and then grows by one
    flushed line per record: an existing one needs ``--resume`` or ``--overwrite``, and must look like
    our JSON-lines history."""
    path = Path(log)
    if path.resolve() == Path(settings.out).resolve():
        raise TrainUsageError(f"{log}: --log and --out are the same file")
    if not os.path.lexists(path):
        return
    if not (settings.resume or settings.overwrite):
        raise TrainUsageError(f"{log}: exists; pass --resume (it then gets the whole history) or --overwrite")
    if path.is_symlink() or not path.is_file():
        raise TrainUsageError(f"{log}: exists and is not a file; choose another --log")
    with open(path, "rb") as handle:
        first = handle.readline(MAX_LOG_LINE_BYTES)
    try:
        record = json.loads(first) if first.strip() else {"iter": 0}
    except ValueError:
        record = None
    if not isinstance(record, dict) or "iter" not in record:
        raise TrainUsageError(f"{log}: is not a mempose-train loss log, so it is not replaced; choose another --log")


def apply_loss_weights(model: MemPose, base: dict[str, float], overrides: dict[str, float]) -> dict[str, float]:
    """Give ``model.config`` the weights ``base`` with ``overrides`` by name (the saved config then carries
    them); returns them."""
    weights = {**base, **{name: float(value) for name, value in overrides.items()}}
    model.config = model.config.replace(loss_weights=weights)
    return weights


def build_model(settings: TrainSettings) -> MemPose:
    if settings.init:
        model = MemPose.from_checkpoint(settings.init)
        if settings.memory_length is not None and settings.memory_length != model.config.memory_length:
            raise ValueError("--memory-length cannot change the memory of an --init checkpoint")
        return model
    config = get_preset(settings.preset)
    if settings.memory_length is not None:
        config = config.replace(memory_length=settings.memory_length)
    category_set = settings_category_set(settings)
    if category_set is not None:
        config = config.replace(category_set=category_set)
    torch.manual_seed(settings.seed)
    return MemPose(config)


def train(settings: TrainSettings, dataset=None) -> dict[str, Any]:
    """Run (or resume) training; returns a summary. ``dataset`` defaults to NocsTrainDataset(settings.data)."""
    rank, world = _dist_info()
    resume_payload = check_settings(settings)
    if settings.threads:
        torch.set_num_threads(settings.threads)
    device = torch.device("cuda" if settings.device == "auto" and torch.cuda.is_available() else
                          ("cpu" if settings.device == "auto" else settings.device))
    if device.type == "cuda" and world > 1:
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", rank)))
        torch.cuda.set_device(device)
    if settings.batch % world:
        raise ValueError(f"global batch {settings.batch} is not divisible by {world} ranks")
    saved_rule = resume_payload is not None and saved_settings(resume_payload).get("symmetric_hidden_handle") is True
    rule_turned_on = resume_payload is not None and settings.symmetric_hidden_handle and not saved_rule
    settings = replace(settings, symmetric_hidden_handle=settings.symmetric_hidden_handle or saved_rule)
    saved_instance_weights = (saved_settings(resume_payload).get("instance_weights") or {}
                              if resume_payload is not None else {})
    instance_weights = {k: float(v) for k, v in (settings.instance_weights or saved_instance_weights).items()}
    instance_weights_changed = resume_payload is not None and instance_weights != saved_instance_weights
    settings = replace(settings, instance_weights=instance_weights)
    if getattr(dataset, "symmetric_hidden_handle", settings.symmetric_hidden_handle) != settings.symmetric_hidden_handle:
        raise TrainUsageError(f"the dataset's symmetric_hidden_handle is {dataset.symmetric_hidden_handle}, the "
                              f"run's {settings.symmetric_hidden_handle}")
    if getattr(dataset, "instance_weights", settings.instance_weights) != settings.instance_weights:
        raise TrainUsageError(f"the dataset's instance_weights are {dataset.instance_weights}, the run's "
                              f"{settings.instance_weights}")
    model = build_model(settings).to(device)
    if dataset is None:
        from mempose.train.dataset import NocsTrainDataset

        dataset = NocsTrainDataset(settings.data, seed=settings.seed, categories=model.config.category_set,
                                   depth_cache_bytes=settings.depth_cache_mb << 20,
                                   symmetric_hidden_handle=settings.symmetric_hidden_handle,
                                   instance_weights=settings.instance_weights)
    model.train()
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=settings.base_lr, weight_decay=0.0)
    scheduler = make_scheduler(optimizer, settings)
    start_weights = dict(model.config.loss_weights)  # the preset's or the --init checkpoint's
    aug_gen = torch.Generator().manual_seed(settings.seed * 1000 + 1)
    mem_gen = torch.Generator().manual_seed(settings.seed * 1000 + 2)  # same on every rank
    history: list[dict[str, float | None]] = []
    running: dict[str, float] = {}
    start_iter = 0
    out_path = Path(settings.out)

    if resume_payload is not None:
        payload = resume_payload
        model.load_state_dict(payload["state_dict"])
        extra = payload["extra"]
        optimizer.load_state_dict(extra["optimizer"])
        scheduler.load_state_dict(extra["scheduler"])
        aug_gen.set_state(extra["aug_generator"])
        mem_gen.set_state(extra["memory_generator"])
        torch.set_rng_state(extra["torch_rng"])
        if device.type == "cuda" and "cuda_rng" in extra:
            torch.cuda.set_rng_state(extra["cuda_rng"], device)
        history = json.loads(extra["history"])
        running = json.loads(extra.get("running", "{}"))  # a log window the save cut in two
        start_iter = int(payload["train_meta"]["iterations"])
        start_weights = checkpoint_config(payload, out_path).loss_weights
        if rank == 0:
            if not settings.quiet:
                print(f"resuming {out_path} at iteration {start_iter}")
    weights = apply_loss_weights(model, start_weights, settings.loss_weights)
    criterion = MemPoseLoss(**weights)

    net: torch.nn.Module = model
    if world > 1:
        model.memory.entry_gatherer = gather_entries if model.memory is not None else None
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device] if device.type == "cuda" else None)

    def save(iteration: int) -> None:
        if rank != 0:
            return
        extra = {
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "aug_generator": aug_gen.get_state(),
            "memory_generator": mem_gen.get_state(),
            "torch_rng": torch.get_rng_state(),
            "history": json.dumps(history),
            "running": json.dumps(running),
        }
        if device.type == "cuda":
            extra["cuda_rng"] = torch.cuda.get_rng_state(device)
        meta = {
            "iterations": iteration,
            "settings": json.dumps({k: v for k, v in asdict(settings).items() if k != "extra_meta"}),
            "world_size": world,
            "torch_version": str(torch.__version__),
            "last_loss": next((r for r in reversed(history) if "total" in r), None),
            **settings.extra_meta,
        }
        atomic_torch_save(model.checkpoint_dict(train_meta=meta, extra=extra), out_path)

    log_file = None
    heldout = None
    if rank == 0 and start_iter < settings.iters:
        if settings.log:
            # The checkpoint's history, then one line per record: lines a killed run wrote after its last
            # save are dropped here and written again, identical, by the resumed run.
            atomic_write_bytes(settings.log, "".join(json.dumps(r) + "\n" for r in history).encode())
            log_file = open(settings.log, "a", encoding="utf-8")  # noqa: SIM115 (closed below)
        if settings.val_data:
            from mempose.train.validate import heldout_metrics, load_heldout, predict_heldout_poses

            # the set itself (NocsTrainDataset reads it), so a user set's frames are read with its ids
            heldout = load_heldout(settings.val_data, model.config.category_set, model.config.num_points,
                                   model.config.image_size)

    def add_record(record: dict[str, float | None]) -> None:
        history.append(record)
        if log_file is not None:
            log_file.write(json.dumps(record) + "\n")
            log_file.flush()
            os.fsync(log_file.fileno())

    def validate(done: int) -> dict[str, float | None]:
        if heldout is None or (done % settings.val_every and done != settings.iters):
            return {}
        poses = predict_heldout_poses(model, heldout, device, solvers=("regression", "umeyama"))
        return {**heldout_metrics(poses["regression"], heldout),
                **heldout_metrics(poses["umeyama"], heldout, prefix="val_umeyama_")}

    if start_iter < settings.iters and weights != start_weights:
        if rank == 0 and not settings.quiet:
            print(f"loss weights from iteration {start_iter} on: " + ", ".join(
                f"{name} {start_weights.get(name)} -> {value}" for name, value in weights.items()
                if start_weights.get(name) != value))
        add_record({"iter": start_iter, "loss_weights": weights})
    if start_iter < settings.iters and rule_turned_on:
        if rank == 0 and not settings.quiet:
            print(f"hidden-handle labels yaw-free from iteration {start_iter} on")
        add_record({"iter": start_iter, "symmetric_hidden_handle": True})
    if start_iter < settings.iters and instance_weights_changed:
        if rank == 0 and not settings.quiet:
            print(f"instance weights from iteration {start_iter} on: "
                  + (", ".join(f"{k} {v}" for k, v in settings.instance_weights.items()) or "none"))
        add_record({"iter": start_iter, "instance_weights": settings.instance_weights})
    if start_iter == 0 and heldout is not None:
        add_record({"iter": 0, **validate(0)})
    progress = None
    if settings.progress and rank == 0 and start_iter < settings.iters:
        from tqdm import tqdm

        progress = tqdm(total=settings.iters, initial=start_iter, desc="train", dynamic_ncols=True, file=sys.stderr)
    t_start = time.perf_counter()
    last_epoch = -1
    for iteration, epoch, indices in batch_stream(dataset, settings.batch, settings.seed, start_iter, rank, world):
        if iteration >= settings.iters:
            break
        if epoch != last_epoch and hasattr(dataset, "set_epoch"):
            dataset.set_epoch(epoch)
            last_epoch = epoch
        batch = collate([dataset[int(i)] for i in indices])
        tensors = {k: v.to(device) for k, v in batch.items() if isinstance(v, Tensor)}
        aug = random_point_augmentation(len(indices), generator=aug_gen)
        aug = type(aug)(*(t.to(device) for t in aug))
        # FPS on the CPU with open3d (canonical chain, ~2 ms per cloud) instead of the torch loop.
        fps = [torch.from_numpy(level).to(device) for level in
               fps_index_chain(batch["points"].numpy(), model.config.sa_npoints, backend="open3d")]
        out = net(tensors["rgb"], tensors["points"], tensors["choose_idx"], tensors["category"],
                  fps_idx=fps, point_aug=aug, generator=mem_gen)
        total, terms = criterion(out, {k: tensors[k] for k in TARGET_KEYS if k in tensors})
        if not torch.isfinite(total):
            raise FloatingPointError(f"non-finite loss at iteration {iteration}: "
                                     f"{ {k: float(v) for k, v in terms.items()} }")
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        optimizer.step()
        scheduler.step()
        for key, value in {"total": total, **terms}.items():
            running[key] = running.get(key, 0.0) + float(value.detach())
        done = iteration + 1
        if done % settings.log_every == 0 or done == settings.iters:
            steps = settings.log_every if done % settings.log_every == 0 else done % settings.log_every
            record = {"iter": done, "lr": optimizer.param_groups[0]["lr"],
                      **{k: v / steps for k, v in running.items()}}
            running = {}
            if rank == 0:
                record.update(validate(done))
            add_record(record)
            if progress is not None:
                progress.set_postfix({k: f"{record[k]:.3g}" for k in ("total", "pose", "nocs", "rec") if k in record})
        if progress is not None:
            progress.update(1)
        if done % settings.save_every == 0 or done == settings.iters:
            save(done)
    if progress is not None:
        progress.close()
    if log_file is not None:
        log_file.close()
    seconds = time.perf_counter() - t_start
    if start_iter >= settings.iters and rank == 0:
        if not settings.quiet:
            print(f"{out_path} already holds {start_iter} >= {settings.iters} iterations; nothing to do")
    return {"iterations": settings.iters, "seconds": seconds, "history": history, "rank": rank, "world": world,
            "model": model}


if __name__ == "__main__":  # python -m mempose.train.trainer, as before the CLI moved
    from mempose.train.cli import main

    raise SystemExit(main())
