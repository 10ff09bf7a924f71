"""``ckpt.pt`` -> model directory: three ONNX graphs, the NumPy memory bank and the manifest, verified.

:func:`export_model` runs the steps in order, each its own module's job: the output directory is
checked and a staging directory made beside it (:mod:`mempose.export.staging`), the seams are traced
and checked (:mod:`mempose.export.tracing`), the memory buffers written as ``memory_bank.npz``
(:func:`export_bank`) and ``manifest.json`` with the sha256 of every file
(:func:`~mempose.runtime.manifest.build_manifest` of the model's values), then the directory is verified
against torch (:mod:`mempose.export.verify`) and optionally quantized (:mod:`mempose.export.quantize`).
While the export works, the staged ``manifest.json`` says ``"status": "staging"`` (``load_manifest``
refuses it); after verification and int8 it is written once more with ``"status": "complete"``, and
only then is the model swapped in. A failure, Ctrl-C or SIGTERM (:class:`InterruptGuard`: SIGTERM
raises ``SystemExit(143)`` during the export) removes the staging directory and puts a half-swapped
old model back.
"""
from __future__ import annotations

import contextlib
import json
import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch

import mempose
from mempose.conventions import DEFAULT_POSE_SOLVER
from mempose.eval.parity import DEFAULT_TEST_OBJECTS
from mempose.export.errors import ExportError, OutputDirRefused
from mempose.export.graphs import graph_specs, random_valid_inputs
from mempose.export.quantize import Int8Report, quantize_model_dir, refusal_message
from mempose.export.staging import (
    STAGED_MODEL,
    check_output_dir,
    discard_staging_dir,
    make_staging_dir,
    remove_stale_staging,
    swap_in,
)
from mempose.export.tracing import DEFAULT_OPSET, export_graphs, image_feature_tensor
from mempose.export.verify import VERIFY_TOLERANCE, verify_export
from mempose.geometry.pose_solver import check_pose_solver
from mempose.memory_bank import MemoryBank
from mempose.model.network import MemPose
from mempose.runtime.manifest import (
    BANK_NAME,
    GRAPH_NAMES,
    MANIFEST_NAME,
    STATUS_COMPLETE,
    GraphSpec,
    build_manifest,
    memory_section,
    write_manifest,
)

# the export's API (random_valid_inputs lives in graphs; benchmarks/params.py takes it from here)
__all__ = ["DEFAULT_OPSET", "ExportError", "ExportReport", "OutputDirRefused", "default_out_dir", "export_bank",
           "export_model", "model_manifest", "random_valid_inputs"]


@dataclass
class ExportReport:
    out_dir: Path
    seconds: float
    file_bytes: dict[str, int]
    max_diffs: dict[str, float] = field(default_factory=dict)
    verified: bool | None = None  # None: verification skipped
    int8: Int8Report | None = None  # None: no --int8


def default_out_dir(checkpoint: str | os.PathLike) -> Path:
    """Next to the checkpoint, named after it: ``runs/tiny.pt`` -> ``runs/tiny``."""
    path = Path(checkpoint)
    return path.with_name(path.stem)


def export_bank(model: MemPose, path: Path) -> MemoryBank:
    """The checkpoint's memory buffers as ``memory_bank.npz`` (the model must have memory)."""
    mem = model.memory
    bank = MemoryBank(
        bank=mem.bank.detach().cpu().numpy().astype(np.float32),
        fill=mem.fill.detach().cpu().numpy().astype(np.int64),
        fifo_ptr=mem.fifo_ptr.detach().cpu().numpy().astype(np.int64),
        strategy=mem.strategy,
        gumbel_scale=mem.gumbel_scale,
        topk=mem.topk,
        categories=list(model.config.categories),
    )
    bank.save(path)
    return bank


def model_manifest(model: MemPose, files: dict[str, str], checkpoint: Path, opset: int,
                   image_features: str | None = None, pose_solver: str = DEFAULT_POSE_SOLVER) -> dict:
    """The staged manifest of ``model`` exported to ``files`` (graph name -> file name):
    :func:`~mempose.runtime.manifest.build_manifest` of the model's plain values."""
    cfg = model.config
    specs = graph_specs(model)
    mem = model.memory
    memory = (memory_section(mem.entry_dim, mem.length, mem.strategy, mem.gumbel_scale, mem.topk)
              if mem is not None else memory_section(cfg.feat_dim))
    return build_manifest(
        cfg.to_dict(),
        {name: GraphSpec(files[name], *specs[name]) for name in GRAPH_NAMES},
        memory,
        source_checkpoint=checkpoint.name,
        opset=opset,
        versions={"torch": str(torch.__version__), "onnx": onnx.__version__, "mempose": mempose.__version__},
        image_features=image_features,
        pose_solver=pose_solver,
    )


def write_final_manifest(model_dir: Path) -> dict:
    """The one write of the complete manifest (after verification and int8), hashes checked again."""
    data = json.loads((model_dir / MANIFEST_NAME).read_text())
    data["files"] = list(data["files"])
    data["status"] = STATUS_COMPLETE
    write_manifest(model_dir, data)
    return data


class InterruptGuard:
    """SIGINT and SIGTERM during the export: raise, so that the staging directory is removed.

    SIGINT raises ``KeyboardInterrupt``, SIGTERM ``SystemExit(143)``. Each is also remembered:
    :meth:`check` (called between the export's steps) raises it again when a library swallowed the
    first exception (torch's C++ exporter calls back into Python and may drop it), and inside
    :meth:`held` signals only wait, raising once the block is done (steps that must not stop
    half-way). Main thread only (where Python runs handlers); a signal the caller ignores stays
    ignored; the previous handlers come back on exit.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.received: int | None = None
        self.holding = False
        self.previous: dict[int, Any] = {}

    def __enter__(self) -> InterruptGuard:
        if threading.current_thread() is threading.main_thread():
            for signum in self.SIGNALS:
                if signal.getsignal(signum) is not signal.SIG_IGN:
                    self.previous[signum] = signal.signal(signum, self._received)
        return self

    def __exit__(self, *exc_info) -> None:
        for signum, handler in self.previous.items():
            signal.signal(signum, handler if handler is not None else signal.SIG_DFL)

    def _received(self, signum: int, _frame) -> None:
        if self.received is None:
            self.received = signum
        if not self.holding:
            self.check()

    def check(self) -> None:
        if self.received == signal.SIGINT:
            raise KeyboardInterrupt
        if self.received is not None:
            raise SystemExit(128 + self.received)

    @contextlib.contextmanager
    def held(self):
        self.holding = True
        try:
            yield
        finally:
            self.holding = False
        self.check()


def export_model(
    checkpoint: str | os.PathLike,
    out_dir: str | os.PathLike | None = None,
    opset: int = DEFAULT_OPSET,
    verify: bool = True,
    verify_frames: int = 3,
    log: Callable[[str], None] = print,
    int8: bool = False,
    int8_force: bool = False,
    int8_objects: int = DEFAULT_TEST_OBJECTS,
    overwrite: bool = False,
    pose_solver: str = DEFAULT_POSE_SOLVER,
) -> ExportReport:
    """Export ``checkpoint`` to ``out_dir`` (default :func:`default_out_dir`) and verify it.

    Raises :class:`OutputDirRefused` before reading the checkpoint when ``out_dir`` is not ours to
    (re)place (:func:`check_output_dir`; an existing model directory needs ``overwrite``).
    Raises :class:`ExportError` when a graph is invalid or, with ``verify``, when any difference
    exceeds 1e-4; the directory is still written then (its manifest records the failed check).
    With ``int8`` (or ``int8_force``) int8 graphs are added and checked against fp32 on
    ``int8_objects`` rendered objects (:mod:`mempose.export.quantize`); when they fail the check the
    fp32 directory is written without them and :class:`ExportError` is raised, unless ``int8_force``.
    ``pose_solver`` (:mod:`mempose.geometry.pose_solver`) is recorded in the manifest: how the runtime
    turns the pose head's outputs into poses (the verification compares the graphs' outputs).
    """
    check_pose_solver(pose_solver)  # a usage error, before anything is read
    start = time.perf_counter()
    checkpoint = Path(checkpoint)
    requested = Path(out_dir) if out_dir is not None else default_out_dir(checkpoint)
    target = check_output_dir(checkpoint, requested, overwrite)
    model = MemPose.from_checkpoint(checkpoint)
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_staging(target, log)
    staging = None
    with InterruptGuard() as interrupts:
        try:
            with interrupts.held():  # a signal now would leave a staging directory nobody removes
                staging = make_staging_dir(target)
            staged = staging / STAGED_MODEL
            log(f"exporting {checkpoint} (preset {model.config.preset}) to {target}")
            files = export_graphs(model, staged, opset)
            interrupts.check()
            if model.memory is not None:
                export_bank(model, staged / BANK_NAME)
            data = model_manifest(model, files, checkpoint, opset,
                                  image_features=image_feature_tensor(staged / files["encoder"]),
                                  pose_solver=pose_solver)
            write_manifest(staged, data)
            diffs: dict[str, float] = {}
            verified = None
            if verify:
                interrupts.check()
                log("verifying onnxruntime + NumPy bank against torch (frozen and updating memory):")
                rechecked: list[str] = []
                diffs = verify_export(model, staged, frames=verify_frames, log=log, rechecked=rechecked)
                verified = all(v <= VERIFY_TOLERANCE for v in diffs.values())
                data["verification"] = {"passed": verified, "tolerance": VERIFY_TOLERANCE, "max_abs_diff": diffs,
                                        "rechecked_with_onnx_keypoints": rechecked}
                write_manifest(staged, data)
            int8_report = None
            if (int8 or int8_force) and verified is False:
                log("int8: skipped, the fp32 graphs failed their verification")
            elif int8 or int8_force:
                interrupts.check()
                log("quantizing to int8 (dynamic, QInt8 per-channel weights) and checking it against fp32:")
                int8_report = quantize_model_dir(staged, objects=int8_objects, force=int8_force, log=log)
            interrupts.check()
            data = write_final_manifest(staged)
            check_output_dir(checkpoint, requested, overwrite)  # again: the folder may have changed meanwhile
            with interrupts.held():
                swap_in(staging, target)
        finally:
            if staging is not None:
                discard_staging_dir(staging, target)
    sizes = {name: (target / name).stat().st_size for name in [*data["files"], MANIFEST_NAME]}
    report = ExportReport(target, time.perf_counter() - start, sizes, diffs, verified, int8_report)
    for name, size in sizes.items():
        log(f"  {name:18s} {size / 1e6:9.3f} MB")
    log(f"export took {report.seconds:.1f} s")
    if verified is False:
        worst = max(diffs, key=diffs.get)
        raise ExportError(f"verification failed: {worst} differs by {diffs[worst]:.3e} > {VERIFY_TOLERANCE:g} "
                          f"(the model directory {target} was written; its manifest records the failure)")
    if int8_report is not None and not int8_report.passed:
        if int8_report.nothing is not None:
            raise ExportError(f"int8 graphs not written: {int8_report.nothing}; the fp32 model directory "
                              f"{target} is valid")
        if not int8_report.kept:
            raise ExportError(refusal_message(target, int8_report.accuracy))
        log(f"WARNING: the int8 graphs failed the accuracy check and were kept (--int8-force); {target}'s "
            f"manifest records int8 passed: false")
    return report
