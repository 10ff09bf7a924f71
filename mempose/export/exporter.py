"""``ckpt.pt`` -> model directory: three ONNX graphs, the NumPy memory bank and the manifest, verified.

The export traces the three seams of :class:`MemPose` with the legacy (TorchScript) exporter, checks
every graph with ``onnx.checker`` and for custom ops, writes the memory buffers as ``memory_bank.npz``,
writes ``manifest.json`` with the sha256 of every file, and then verifies the exported directory: the
onnxruntime pipeline (:class:`mempose.runtime.session.PoseSession`, the same code ``mempose-run`` uses)
against torch ``forward`` on random valid inputs, in frozen and in updating memory mode, frame after
frame, including the memory state.

The output directory is never anything but ours (:func:`check_output_dir`, before the checkpoint is
read): a new path, an empty directory, or with ``overwrite`` a mempose model directory that holds only
its own files. The model is built in ``.<name>.mempose-staging-XXXXXXXX/model`` beside the target; that
hidden staging directory also holds a marker (``staging.json``: tool, target name, pid, host). While the
export works, the staged ``manifest.json`` says ``"status": "staging"`` (``load_manifest`` refuses it);
after verification and int8 it is written once more with ``"status": "complete"``, and only then is the
model swapped in: the old directory is renamed to ``staging/previous``, the staged one to the target,
and the staging directory (with the old model) is removed after that. A failure, Ctrl-C or SIGTERM
(:class:`InterruptGuard`: SIGTERM raises ``SystemExit(143)`` during the export) removes the staging
directory and puts a half-swapped old model back. What a SIGKILL leaves is hidden, has no complete manifest, and is removed
by the next export to the same target (only directories with this prefix and our marker, written by a
process that no longer runs).
"""
from __future__ import annotations

import contextlib
import copy
import json
import os
import shutil
import signal
import socket
import tempfile
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch

import mempose
from mempose.atomic import fsync_directory
from mempose.conventions import MEMORY_MODES
from mempose.errors import MemPoseError
from mempose.eval.parity import DEFAULT_TEST_OBJECTS
from mempose.export.graphs import EncoderGraph, MemoryReadGraph, PoseHeadGraph, graph_specs
from mempose.export.quantize import EXPORT_CHECK, Int8Report, quantize_model_dir, refusal_message
from mempose.geometry.fps import fps_index_chain
from mempose.memory_bank import MemoryBank
from mempose.model.network import MemPose
from mempose.runtime.manifest import (
    BANK_NAME,
    GRAPH_NAMES,
    MANIFEST_FORMAT,
    MANIFEST_NAME,
    MAX_MANIFEST_BYTES,
    POSE_HEAD_OUTPUTS,
    STATUS_COMPLETE,
    GraphSpec,
    build_manifest,
    memory_section,
    write_manifest,
)
from mempose.runtime.session import PoseSession

DEFAULT_OPSET = 17
VERIFY_TOLERANCE = 1e-4
STANDARD_DOMAINS = ("", "ai.onnx")

# The staging directory beside the target (module doc): .<name>.mempose-staging-XXXXXXXX/
STAGING_INFIX = ".mempose-staging-"
STAGING_MARKER = "staging.json"
STAGED_MODEL = "model"  # the new model directory, inside the staging directory
PREVIOUS_MODEL = "previous"  # the replaced model, kept here until the new one is in place
MARKER_TOOL = "mempose-export"
MAX_MARKER_BYTES = 4096
FOREIGN_NAMES_SHOWN = 3


class ExportError(RuntimeError, MemPoseError):
    """The export could not produce a valid model directory."""


class OutputDirRefused(ExportError):
    """The output path is not ours to (re)place; raised before any work (``mempose-export`` exits 2)."""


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


def random_valid_inputs(model: MemPose, batch: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Object-like inputs: a ~10 cm cloud 0.5-1 m away, pixels inside the crop.

    As in real data, points are sampled with replacement from the object's pixels, so a repeated
    point repeats its pixel too (identical features; ties in the network's kNN are then harmless).
    """
    cfg = model.config
    n = cfg.num_points
    extent = rng.uniform(0.02, 0.08, size=(batch, 1, 3))
    centre = rng.uniform([-0.2, -0.2, 0.5], [0.2, 0.2, 1.0], size=(batch, 1, 3))
    unique_points = rng.normal(size=(batch, n // 2, 3)) * extent + centre
    unique_pixels = rng.integers(0, cfg.image_size**2, size=(batch, n // 2))
    pick = rng.integers(0, n // 2, size=(batch, n))
    return {
        "rgb": rng.normal(size=(batch, 3, cfg.image_size, cfg.image_size)).astype(np.float32),
        "points": np.take_along_axis(unique_points, pick[..., None], axis=1).astype(np.float32),
        "choose_idx": np.take_along_axis(unique_pixels, pick, axis=1).astype(np.int64),
        "category": rng.integers(0, cfg.num_categories, size=batch).astype(np.int64),
    }


def _export_graph(module: torch.nn.Module, args: tuple, path: Path, specs, opset: int) -> None:
    inputs, outputs = specs
    names_in = [t.name for t in inputs]
    names_out = [t.name for t in outputs]
    dynamic = {name: {0: "batch"} for name in names_in + names_out}
    # The legacy exporter restores the wrapper's train/eval flag on every submodule afterwards; a fresh
    # wrapper is in training mode and would switch the model (and its memory) to updating.
    module.eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the legacy exporter's deprecation and tracer notes
        torch.onnx.export(module, args, str(path), dynamo=False, opset_version=opset, input_names=names_in,
                          output_names=names_out, dynamic_axes=dynamic, do_constant_folding=True)
    graph = onnx.load(str(path))
    onnx.checker.check_model(graph, full_check=True)
    custom = sorted({node.op_type for node in graph.graph.node if node.domain not in STANDARD_DOMAINS})
    if custom:
        raise ExportError(f"{path.name}: custom ops in the graph: {custom}")
    got_in = [i.name for i in graph.graph.input]
    if got_in != names_in:
        raise ExportError(f"{path.name}: graph inputs {got_in} differ from the expected {names_in}")


def export_graphs(model: MemPose, out_dir: Path, opset: int = DEFAULT_OPSET) -> dict[str, str]:
    """Trace the three seams into ``out_dir``; returns graph name -> file name."""
    model = model.eval()
    specs = graph_specs(model)
    rng = np.random.default_rng(0)
    sample = random_valid_inputs(model, 2, rng)
    fps = [torch.from_numpy(c) for c in fps_index_chain(sample["points"], model.config.sa_npoints)]
    rgb, points = torch.from_numpy(sample["rgb"]), torch.from_numpy(sample["points"])
    choose, category = torch.from_numpy(sample["choose_idx"]), torch.from_numpy(sample["category"])
    with torch.no_grad():
        enc = model.encode(rgb, points, choose, fps_idx=fps)
    files = {"encoder": "encoder.onnx", "memory_read": "memory_read.onnx", "pose_head": "pose_head.onnx"}
    # Not under no_grad: eval-mode nn.MultiheadAttention would take its fused fast path, which has
    # no ONNX symbolic; with grad enabled it traces as ordinary matmuls and softmax.
    _export_graph(EncoderGraph(model), (rgb, points, choose, *fps), out_dir / files["encoder"],
                  specs["encoder"], opset)
    if model.memory is not None:
        rows = torch.randn(2, model.memory.length, model.memory.entry_dim)
        _export_graph(MemoryReadGraph(model), (enc.global_feats, rows), out_dir / files["memory_read"],
                      specs["memory_read"], opset)
    else:
        _write_identity_read(out_dir / files["memory_read"], specs["memory_read"], opset)
    _export_graph(PoseHeadGraph(model), (enc.global_feats, enc.keypoints, category, enc.centroid),
                  out_dir / files["pose_head"], specs["pose_head"], opset)
    return files


def _write_identity_read(path: Path, specs, opset: int) -> None:
    """Without memory (length 0) the read is the identity on F_global; kept so the layout is uniform."""
    from onnx import TensorProto, helper

    inputs, outputs = specs

    def value_info(spec):
        dims = [d if isinstance(d, int) else "batch" for d in spec.shape]
        return helper.make_tensor_value_info(spec.name, TensorProto.FLOAT, dims)

    node = helper.make_node("Identity", ["global_feats"], ["aug_feats"])
    graph = helper.make_graph([node], "memory_read_identity", [value_info(s) for s in inputs],
                              [value_info(s) for s in outputs])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)])
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, str(path))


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


def image_feature_tensor(encoder_path: Path, image_input: str = "rgb") -> str | None:
    """Name of the one tensor through which the image-only part of ``encoder.onnx`` feeds the rest.

    "Image-only" nodes compute data from ``image_input`` (and constants) alone: the backbone, up to
    the feature map or patch tokens that the pixel sampling reads together with ``choose_idx``.
    Shape computations do not count as data. A backend may run that part in another precision than
    the geometry after it (OpenVINO bf16: :func:`mempose.runtime.openvino_backend.open_openvino_split_graph`).
    None when there is not exactly one such tensor.
    """
    graph = onnx.load(str(encoder_path), load_external_data=False).graph
    # (initializers listed as inputs, as older exporters do, are weights: constants here)
    graph_inputs = {value.name for value in graph.input} - {init.name for init in graph.initializer}
    depends: dict[str, frozenset[str]] = {name: frozenset([name]) for name in graph_inputs}  # tensor -> inputs
    image_data: set[str] = {image_input}  # tensors carrying image data (not just its shape)
    consumers: dict[str, list] = {}
    for node in graph.node:  # ONNX nodes are topologically sorted
        deps = frozenset().union(*(depends.get(name, frozenset()) for name in node.input if name))
        carries = node.op_type != "Shape" and any(name in image_data for name in node.input)
        for out in node.output:
            depends[out] = deps
            if carries:
                image_data.add(out)
        for name in node.input:
            consumers.setdefault(name, []).append(deps)
    crossing = {name for name in image_data - {image_input} if depends[name] == {image_input}
                and any(deps != {image_input} for deps in consumers.get(name, []))}
    return crossing.pop() if len(crossing) == 1 else None


def model_manifest(model: MemPose, files: dict[str, str], checkpoint: Path, opset: int,
                   image_features: str | None = None) -> dict:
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
    )


def verify_export(model: MemPose, out_dir: Path, frames: int = 3, batch: int = 2, seed: int = 0,
                  log: Callable[[str], None] = print) -> dict[str, float]:
    """Largest |onnxruntime - torch| per output (and for the bank), frozen and updating memory.

    Runs ``frames`` batches of random valid inputs through both pipelines with the same memory noise.
    """
    diffs: dict[str, float] = {}
    for mode in MEMORY_MODES:
        torch_model = copy.deepcopy(model).eval()
        torch_model.set_inference_memory(mode)
        session = PoseSession(out_dir, memory_mode=mode, **EXPORT_CHECK)
        rng = np.random.default_rng(seed)
        for _ in range(frames):
            inputs = random_valid_inputs(model, batch, rng)
            noise = None
            if torch_model.memory is not None:
                noise = rng.random((batch, torch_model.memory.length), dtype=np.float32)
            fps = fps_index_chain(inputs["points"], model.config.sa_npoints)
            with torch.no_grad():
                ref = torch_model(*(torch.from_numpy(inputs[k]) for k in ("rgb", "points", "choose_idx", "category")),
                                  fps_idx=[torch.from_numpy(f) for f in fps],
                                  noise=None if noise is None else torch.from_numpy(noise))
            got = session.predict(inputs["rgb"], inputs["points"], inputs["choose_idx"], inputs["category"],
                                  fps_idx=fps, noise=noise)
            for key in POSE_HEAD_OUTPUTS:
                diff = float(np.abs(getattr(got, key) - ref[key].numpy()).max())
                diffs[f"{mode}/{key}"] = max(diffs.get(f"{mode}/{key}", 0.0), diff)
            if torch_model.memory is not None:
                state = session.bank.state()
                bank_diff = float(np.abs(state["bank"] - torch_model.memory.bank.numpy()).max())
                diffs[f"{mode}/memory_bank"] = max(diffs.get(f"{mode}/memory_bank", 0.0), bank_diff)
                if not np.array_equal(state["fill"], torch_model.memory.fill.numpy()):
                    diffs[f"{mode}/memory_fill"] = float("inf")
    if model.memory is not None:  # the read graph on warm random rows (an empty bank would skip it)
        session = PoseSession(out_dir, **EXPORT_CHECK)
        rng = np.random.default_rng(seed + 1)
        glob = rng.normal(size=(batch, model.config.num_keypoints, model.config.feat_dim)).astype(np.float32)
        rows = rng.normal(size=(batch, model.memory.length, model.memory.entry_dim)).astype(np.float32)
        (got,) = session.sessions["memory_read"].run(None, {"global_feats": glob, "memory_rows": rows})
        with torch.no_grad():
            ref = model.read_memory(torch.from_numpy(glob), torch.from_numpy(rows)).numpy()
        diffs["memory_read/aug_feats"] = float(np.abs(got - ref).max())
    for key, value in diffs.items():
        log(f"  max |onnx - torch| {key:28s} {value:.3e}")
    return diffs


def staging_prefix(target: Path) -> str:
    return f".{target.name}{STAGING_INFIX}"


def model_dir_files(directory: Path) -> set[str] | None:
    """The files a mempose model directory's manifest lists (manifest included); None: not a model dir."""
    path = directory / MANIFEST_NAME
    if path.is_symlink() or not path.is_file() or path.stat().st_size > MAX_MANIFEST_BYTES:
        return None
    try:
        data = json.loads(path.read_bytes())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("format") != MANIFEST_FORMAT:
        return None
    listed = data.get("files")
    if not isinstance(listed, (dict, list)) or not all(isinstance(name, str) for name in listed):
        return None
    return {*listed, MANIFEST_NAME}


def check_output_dir(checkpoint: Path, target: Path, overwrite: bool) -> Path:
    """The resolved output directory, or :class:`OutputDirRefused` when it is not ours to (re)place.

    Usable: a path that does not exist, an empty directory, or (only with ``overwrite``) a mempose model
    directory that holds nothing but its manifest and the files it lists. Refused: a symbolic link, a
    file, the checkpoint's own directory or one above it (``-o .``), any other non-empty directory, and
    a place where no directory can be made.
    """
    if target.is_symlink():
        raise OutputDirRefused(f"{target}: is a symbolic link; give the model directory itself")
    resolved = target.resolve()
    real_checkpoint = checkpoint.resolve()
    # (a missing checkpoint is reported by read_checkpoint, which runs next)
    if checkpoint.exists() and (resolved == real_checkpoint or resolved in real_checkpoint.parents):
        raise OutputDirRefused(f"{target}: the checkpoint {checkpoint} lies there; choose an output directory "
                               f"that does not contain it")
    if not resolved.exists():
        existing = next(parent for parent in resolved.parents if parent.exists())
        if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
            raise OutputDirRefused(f"{target}: cannot create a directory there ({existing} is not a writable "
                                   f"directory)")
        return resolved
    if not resolved.is_dir():
        raise OutputDirRefused(f"{target}: exists and is not a directory; choose another output directory")
    if not os.access(resolved.parent, os.W_OK | os.X_OK):
        raise OutputDirRefused(f"{target}: its folder {resolved.parent} is not writable")
    with os.scandir(resolved) as entries:
        if next(entries, None) is None:
            return resolved  # an empty directory may be used
    listed = model_dir_files(resolved)
    if listed is None:
        raise OutputDirRefused(f"{target}: is a non-empty directory and not a mempose model directory; choose "
                               f"another output directory")
    if not overwrite:
        raise OutputDirRefused(f"{target}: a mempose model directory exists there; pass --overwrite to replace it")
    foreign: list[str] = []
    with os.scandir(resolved) as entries:
        for entry in entries:
            if entry.name not in listed or not entry.is_file(follow_symlinks=False):
                foreign.append(entry.name)
                if len(foreign) > FOREIGN_NAMES_SHOWN:
                    break
    if foreign:
        more = ", ..." if len(foreign) > FOREIGN_NAMES_SHOWN else ""
        shown = ", ".join(sorted(foreign)[:FOREIGN_NAMES_SHOWN]) + more
        raise OutputDirRefused(f"{target}: the model directory also holds what mempose-export did not write "
                               f"({shown}); move it away first")
    return resolved


def make_staging_dir(target: Path) -> Path:
    """A new hidden staging directory beside ``target`` with its marker and an empty ``model/``."""
    staging = Path(tempfile.mkdtemp(prefix=staging_prefix(target), dir=target.parent))
    try:
        marker = {"tool": MARKER_TOOL, "target": target.name, "pid": os.getpid(), "host": socket.gethostname()}
        (staging / STAGING_MARKER).write_text(json.dumps(marker) + "\n")
        (staging / STAGED_MODEL).mkdir()  # umask applies: a normal folder once moved (mkdtemp's is private)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return staging


def discard_staging_dir(staging: Path, target: Path) -> None:
    """Remove a staging directory; a swap that stopped half-way first gets the previous model back."""
    previous = staging / PREVIOUS_MODEL
    if os.path.lexists(previous) and os.path.lexists(staging / STAGED_MODEL):
        # the old model was moved aside but the new one not in: the old one exists only here
        if os.path.lexists(target):
            raise ExportError(f"{staging}: holds the previous model ({previous}) and {target} exists; move one "
                              f"of them by hand")
        os.rename(previous, target)
    shutil.rmtree(staging)


def _left_by_stopped_export(staging: Path, target: Path) -> bool:
    """Whether ``staging`` holds our marker for ``target`` from a process no longer running on this host."""
    marker = staging / STAGING_MARKER
    try:
        if marker.is_symlink() or not marker.is_file() or marker.stat().st_size > MAX_MARKER_BYTES:
            return False
        data = json.loads(marker.read_bytes())
    except (OSError, ValueError):
        return False
    if not isinstance(data, dict) or data.get("tool") != MARKER_TOOL or data.get("target") != target.name:
        return False
    pid = data.get("pid")
    if data.get("host") != socket.gethostname() or not isinstance(pid, int) or pid <= 0:
        return False  # another machine's (shared folder) or not ours: leave it
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False  # someone else's running process
    return False  # still running: a concurrent export


def remove_stale_staging(target: Path, log: Callable[[str], None] = print) -> None:
    """Remove the staging directories that interrupted exports to ``target`` left (SIGKILL, power loss)."""
    prefix = staging_prefix(target)
    with os.scandir(target.parent) as entries:
        stale = [Path(entry.path) for entry in entries
                 if entry.name.startswith(prefix) and entry.is_dir(follow_symlinks=False)
                 and _left_by_stopped_export(Path(entry.path), target)]
    for staging in stale:
        try:
            discard_staging_dir(staging, target)
        except (OSError, ExportError) as exc:
            log(f"left {staging} in place: {exc}")
        else:
            log(f"removed {staging}, left by an interrupted export")


def write_final_manifest(model_dir: Path) -> dict:
    """The one write of the complete manifest (after verification and int8), hashes checked again."""
    data = json.loads((model_dir / MANIFEST_NAME).read_text())
    data["files"] = list(data["files"])
    data["status"] = STATUS_COMPLETE
    write_manifest(model_dir, data)
    return data


def swap_in(staging: Path, target: Path) -> None:
    """Move the staged model to ``target``; an existing one goes to ``staging/previous`` first."""
    if target.exists():
        os.rename(target, staging / PREVIOUS_MODEL)
    os.rename(staging / STAGED_MODEL, target)  # on failure discard_staging_dir puts the old one back
    fsync_directory(target.parent)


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
) -> ExportReport:
    """Export ``checkpoint`` to ``out_dir`` (default :func:`default_out_dir`) and verify it.

    Raises :class:`OutputDirRefused` before reading the checkpoint when ``out_dir`` is not ours to
    (re)place (:func:`check_output_dir`; an existing model directory needs ``overwrite``).
    Raises :class:`ExportError` when a graph is invalid or, with ``verify``, when any difference
    exceeds 1e-4; the directory is still written then (its manifest records the failed check).
    With ``int8`` (or ``int8_force``) int8 graphs are added and checked against fp32 on
    ``int8_objects`` rendered objects (:mod:`mempose.export.quantize`); when they fail the check the
    fp32 directory is written without them and :class:`ExportError` is raised, unless ``int8_force``.
    """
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
                                  image_features=image_feature_tensor(staged / files["encoder"]))
            write_manifest(staged, data)
            diffs: dict[str, float] = {}
            verified = None
            if verify:
                interrupts.check()
                log("verifying onnxruntime + NumPy bank against torch (frozen and updating memory):")
                diffs = verify_export(model, staged, frames=verify_frames, log=log)
                verified = all(v <= VERIFY_TOLERANCE for v in diffs.values())
                data["verification"] = {"passed": verified, "tolerance": VERIFY_TOLERANCE, "max_abs_diff": diffs}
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
        if not int8_report.kept:
            raise ExportError(refusal_message(target, int8_report.accuracy))
        log(f"WARNING: the int8 graphs failed the accuracy check and were kept (--int8-force); {target}'s "
            f"manifest records int8 passed: false")
    return report
