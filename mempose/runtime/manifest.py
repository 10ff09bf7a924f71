"""``manifest.json`` of an exported model directory: schema, building, hashing and validation (no torch,
no onnx).

A model directory holds ``encoder.onnx``, ``memory_read.onnx``, ``pose_head.onnx``, ``memory_bank.npz``
and ``manifest.json``. The manifest records the format version, the export's ``status``, the network
config, the category names, the preprocessing constants, each graph's input/output names, dtypes and
shapes (``"batch"`` marks the dynamic axis), the opset, the versions used to export, the sha256 and
size of every file and the verification result. The category set is the config's ``category_set``
(:mod:`mempose.categories`; a manifest without one, as every export before category sets, is the
``nocs`` set), checked like the rest: a valid set whose names are ``categories``. The optional ``int8``
section (``mempose-export --int8``) names int8 variants of some graphs (``encoder.int8.onnx``), hashed
in ``files`` like every other file. The optional ``pose_solver`` (``mempose-export --pose-solver``,
:mod:`mempose.geometry.pose_solver`) says how poses come out of the pose head; without it, the paper's
``regression``.

:func:`load_manifest` checks all of it before anything is run, so a directory that does not match its
manifest fails with the file and the reason instead of producing wrong poses:

* the schema (:data:`MANIFEST_SCHEMA`, small declarative checks below): types, ranges and every file
  name a plain name inside the directory; then the rules between fields (:data:`CONSISTENCY_RULES`:
  preprocessing and memory agree with the config, the graphs' inputs are what the runtime feeds);
  any violation is one :class:`ManifestError` line naming the manifest and the field;
* ``status``: ``"complete"`` is the only status a finished export leaves; ``"staging"`` (an export
  still working on the directory, or one that did not finish) is refused unless ``allow_staging``
  (only the exporter's own checks pass it). A manifest without ``status`` was not written by a
  finished export of this mempose and is refused too: model directories are regenerated from their
  checkpoints with ``mempose-export``, so older directories are not read (no compatibility path);
* ``verification``: null (``--no-verify``) or ``passed: false`` is refused unless ``allow_unverified``
  (``mempose-run --allow-unverified``);
* the files: each listed file exists inside the directory (a symlink must resolve inside it), with
  the recorded size and sha256.

Unknown top-level keys are ignored (nothing reads them); inside the sections they are refused.

:func:`build_manifest` is the writing side of the same schema: the exporter hands it plain values
(config dict, graph specs, the memory section, versions) and gets the staged manifest, whose
sections come from the small builders :func:`preprocessing_section` and :func:`memory_section`.
"""
from __future__ import annotations

import datetime
import hashlib
import json
import math
import os
import re
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mempose import conventions
from mempose.atomic import atomic_write_bytes
from mempose.categories import CategorySet, CategorySetError, category_set_of_config
from mempose.conventions import (
    DEFAULT_MAX_DEPTH,
    DEFAULT_MIN_VALID_POINTS,
    DEFAULT_POSE_SOLVER,
    MEMORY_MODES,
    MEMORY_STRATEGIES,
    POSE_SOLVERS,
    RGB_MEAN,
    RGB_STD,
    UMEYAMA_MAX_RESIDUAL,
)
from mempose.errors import MemPoseError

MANIFEST_NAME = "manifest.json"
MANIFEST_FORMAT = "mempose-model"
MANIFEST_VERSION = 1
GRAPH_NAMES = ("encoder", "memory_read", "pose_head")
BANK_NAME = "memory_bank.npz"
STATUS_STAGING = "staging"  # written first by the exporter, while it still works on the directory
STATUS_COMPLETE = "complete"  # written last, when the export finished
STATUSES = (STATUS_STAGING, STATUS_COMPLETE)
UNVERIFIED_FLAG = "--allow-unverified"  # mempose-run's flag that runs an unverified directory anyway
MAX_MANIFEST_BYTES = 16 << 20  # an export's manifest: ~8 KB (~30 KB with --int8 accuracy); never read a huge one

# numpy dtype name in the manifest -> onnxruntime's NodeArg.type of the same tensor element type
ORT_TENSOR_TYPES = {"float32": "tensor(float)", "int64": "tensor(int64)"}
BATCH_AXIS = "batch"  # the manifest's name of the dynamic axis

# The manifest's JSON form of the NOCS cameras (mempose.conventions); RGB_MEAN / RGB_STD are re-exported.
REAL275_INTRINSICS = conventions.REAL275_INTRINSICS.to_dict()
CAMERA_INTRINSICS = conventions.CAMERA25_INTRINSICS.to_dict()

# The preprocessing the graphs were exported for, as the manifest describes it (preprocessing_section).
CROP_RULE = "agpose_square_bbox"
CROP_RULE_DOC = ("side = (floor(max(h, w) / 40) + 1) * 40 capped at 440, centred on the bbox centre and shifted "
                 "inside the image, resized to image_size (bilinear)")
RGB_ORDER = "RGB, /255, then (x - mean) / std"
DEPTH_UNIT = "millimetre (uint16)"
DEFAULT_MEMORY_MODE = "frozen"  # the memory mode mempose-run uses unless told otherwise

# What the runtime reads from the graphs by name (PoseSession unpacks pose_head's outputs in order).
ENCODER_OUTPUTS = ("global_feats", "keypoints", "centroid")  # plus mem_entry with memory
MEMORY_READ_OUTPUTS = ("aug_feats",)
POSE_HEAD_OUTPUTS = ("rotation", "translation", "size", "kpt_nocs")


class ManifestError(ValueError, MemPoseError):
    """The model directory does not match its manifest (or has none)."""


def sha256_of(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(chunk), b""):
            digest.update(block)
    return digest.hexdigest()


# --- the schema: each check is a function (value, where) that raises _Invalid ------------------------

class _Invalid(Exception):
    """One schema violation; ``where`` is the field's path, e.g. ``graphs.encoder.inputs[1].shape``."""

    def __init__(self, where: str, problem: str) -> None:
        super().__init__(f"{where} {problem}")


Check = Callable[[Any, str], None]


def _got(value: Any) -> str:
    kind = {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "a list",
            dict: "an object", type(None): "null"}.get(type(value), type(value).__name__)
    shown = json.dumps(value) if not isinstance(value, (dict, list)) else ""
    shown = shown if len(shown) <= 40 else shown[:37] + "..."
    return f"(got {kind}{' ' + shown if shown else ''})"


def _child(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def integer(minimum: int | None = None) -> Check:
    def check(value: Any, where: str) -> None:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _Invalid(where, f"must be an integer {_got(value)}")
        if minimum is not None and value < minimum:
            raise _Invalid(where, f"must be >= {minimum} {_got(value)}")
    return check


def number(minimum: float | None = None, positive: bool = False, infinite_ok: bool = False) -> Check:
    """A JSON number, finite (``infinite_ok``: +-inf allowed, never NaN), optionally >= / > a bound."""
    def check(value: Any, where: str) -> None:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _Invalid(where, f"must be a number {_got(value)}")
        if isinstance(value, int) and abs(value) > sys.float_info.max:  # math on it would overflow
            raise _Invalid(where, f"must be a number within the float range {_got(value)}")
        if math.isnan(value) or (math.isinf(value) and not infinite_ok):
            raise _Invalid(where, f"must be a finite number {_got(value)}")
        if minimum is not None and value < minimum:
            raise _Invalid(where, f"must be >= {minimum:g} {_got(value)}")
        if positive and value <= 0:
            raise _Invalid(where, f"must be > 0 {_got(value)}")
    return check


def text(choices: tuple[str, ...] | None = None) -> Check:
    """A non-empty string, one of ``choices`` when given."""
    def check(value: Any, where: str) -> None:
        if not isinstance(value, str) or not value:
            raise _Invalid(where, f"must be a non-empty string {_got(value)}")
        if choices is not None and value not in choices:
            raise _Invalid(where, f"must be one of {list(choices)} {_got(value)}")
    return check


def boolean() -> Check:
    def check(value: Any, where: str) -> None:
        if not isinstance(value, bool):
            raise _Invalid(where, f"must be true or false {_got(value)}")
    return check


def nullable(inner: Check) -> Check:
    def check(value: Any, where: str) -> None:
        if value is not None:
            inner(value, where)
    return check


def anything() -> Check:
    return lambda value, where: None


def list_of(item: Check, length: int | None = None, nonempty: bool = False, unique: bool = False) -> Check:
    def check(value: Any, where: str) -> None:
        if not isinstance(value, list):
            raise _Invalid(where, f"must be a list {_got(value)}")
        if length is not None and len(value) != length:
            raise _Invalid(where, f"must have {length} entries (got {len(value)})")
        if nonempty and not value:
            raise _Invalid(where, "must not be empty")
        for index, entry in enumerate(value):
            item(entry, f"{where}[{index}]")
        if unique and len({json.dumps(v, sort_keys=True) for v in value}) != len(value):
            raise _Invalid(where, "must not repeat an entry")
    return check


def mapping(values: Check, keys: Check | None = None, nonempty: bool = False) -> Check:
    """An object with free keys (each checked by ``keys``), every value checked by ``values``."""
    def check(value: Any, where: str) -> None:
        if not isinstance(value, dict):
            raise _Invalid(where, f"must be an object {_got(value)}")
        if nonempty and not value:
            raise _Invalid(where, "must not be empty")
        for key, entry in value.items():
            if keys is not None:
                keys(key, f"{where} key")
            values(entry, f'{where}["{key}"]')
    return check


def record(fields: dict[str, Check], optional: dict[str, Check] | None = None, extra: bool = False) -> Check:
    """An object with the named ``fields`` (all required), ``optional`` ones and, with ``extra``,
    any other key (ignored)."""
    optional = optional or {}

    def check(value: Any, where: str) -> None:
        if not isinstance(value, dict):
            raise _Invalid(where or "the manifest", f"must be an object {_got(value)}")
        for key, field_check in fields.items():
            if key not in value:
                raise _Invalid(_child(where, key), "is missing")
            field_check(value[key], _child(where, key))
        for key, field_check in optional.items():
            if key in value:
                field_check(value[key], _child(where, key))
        unknown = sorted(set(value) - set(fields) - set(optional))
        if unknown and not extra:
            raise _Invalid(where or "the manifest", f"has unknown fields {unknown}")
    return check


def file_name() -> Check:
    """A plain file name inside the model directory: no separator, no ``..``, not absolute."""
    def check(value: Any, where: str) -> None:
        text()(value, where)
        if "/" in value or "\\" in value or "\0" in value or value in (".", "..") or os.path.isabs(value):
            raise _Invalid(where, f"must be a plain file name inside the model directory {_got(value)}")
    return check


def sha256_hex() -> Check:
    def check(value: Any, where: str) -> None:
        if not isinstance(value, str) or not re.fullmatch(r"[0-9a-f]{64}", value):
            raise _Invalid(where, f"must be a sha256 digest (64 lowercase hex digits) {_got(value)}")
    return check


def dimension() -> Check:
    """A tensor axis: a static size >= 0 (0: the empty memory of a model without memory) or "batch"."""
    def check(value: Any, where: str) -> None:
        if value != BATCH_AXIS and (isinstance(value, bool) or not isinstance(value, int) or value < 0):
            raise _Invalid(where, f"must be an integer >= 0 or {BATCH_AXIS!r} {_got(value)}")
    return check


def batched_shape() -> Check:
    """A tensor shape: its axes, the first the dynamic batch axis (every graph runs any batch size)."""
    axes = list_of(dimension(), nonempty=True)

    def check(value: Any, where: str) -> None:
        axes(value, where)
        if value[0] != BATCH_AXIS:
            raise _Invalid(where, f"must start with the {BATCH_AXIS!r} axis {_got(value)}")
    return check


def tensor_list() -> Check:
    """Tensor specs of one side of a graph: non-empty, names unique."""
    item = record({"name": text(), "dtype": text(tuple(ORT_TENSOR_TYPES)), "shape": batched_shape()})
    each = list_of(item, nonempty=True)

    def check(value: Any, where: str) -> None:
        each(value, where)
        names = [spec["name"] for spec in value]
        if len(set(names)) != len(names):
            raise _Invalid(where, f"must not repeat a tensor name (got {names})")
    return check


# as mempose.conventions.Intrinsics requires: positive focal lengths, a finite principal point
_INTRINSICS = record({"fx": number(positive=True), "fy": number(positive=True), "cx": number(), "cy": number()})
_GRAPH = record({"file": file_name(), "inputs": tensor_list(), "outputs": tensor_list()})

MANIFEST_SCHEMA: Check = record(
    {
        "format": text((MANIFEST_FORMAT,)),
        "format_version": integer(),
        "status": text(STATUSES),
        "created_at": text(),
        "source_checkpoint": text(),
        # the config fields the manifest is checked against; the rest is the network's business
        "config": record({"categories": list_of(text(), nonempty=True, unique=True), "image_size": integer(1),
                          "num_points": integer(1), "sa_npoints": list_of(integer(1), nonempty=True),
                          "memory_length": integer(0), "memory_strategy": text(MEMORY_STRATEGIES),
                          "point_channels": integer(1), "image_channels": integer(1)}, extra=True),
        "categories": list_of(text(), nonempty=True, unique=True),
        "preprocessing": record({
            "image_size": integer(1),
            "num_points": integer(1),
            "rgb_mean": list_of(number(), length=3),
            "rgb_std": list_of(number(positive=True), length=3),
            "rgb_order": text(),
            "crop_rule": text((CROP_RULE,)),
            "crop_rule_doc": text(),
            "depth_unit": text(),
            "default_intrinsics": _INTRINSICS,
            "camera_intrinsics": _INTRINSICS,
            "fps_npoints": list_of(integer(1), nonempty=True),
            "min_valid_points": integer(1),
            "max_depth": number(positive=True),
        }),
        "graphs": record({name: _GRAPH for name in GRAPH_NAMES}),
        "encoder_image_features": nullable(text()),
        "memory": record({
            "file": nullable(file_name()),
            "enabled": boolean(),
            "length": integer(0),
            "dim": integer(0),
            "strategy": nullable(text(MEMORY_STRATEGIES)),
            "gumbel_scale": nullable(number(minimum=0)),
            "topk": nullable(integer(1)),
            "default_mode": text(MEMORY_MODES),
        }),
        "opset": integer(1),
        "versions": mapping(text()),
        "files": mapping(record({"sha256": sha256_hex(), "bytes": integer(0)}), keys=file_name(), nonempty=True),
        "verification": nullable(record({"passed": boolean(), "tolerance": number(minimum=0),
                                         # inf: the bank's fill differed (see exporter.verify_export)
                                         "max_abs_diff": mapping(number(minimum=0, infinite_ok=True),
                                                                 nonempty=True)},
                                        # batches told apart from an error (mempose.export.verify)
                                        optional={"rechecked_with_onnx_keypoints": list_of(text())})),
    },
    optional={"int8": record({"graphs": mapping(file_name(), keys=text(GRAPH_NAMES), nonempty=True),
                              "options": mapping(anything()), "accuracy": nullable(mapping(anything())),
                              "passed": nullable(boolean())}),
              # mempose.geometry.pose_solver; absent (exports before it): the paper's regression
              "pose_solver": record({"name": text(POSE_SOLVERS), "max_residual": nullable(number(minimum=0))})},
    extra=True,
)


# --- rules between fields (run after the schema, so every field has its type) -----------------------

def _encoder_feeds(data: dict[str, Any]) -> list[dict[str, Any]]:
    """The encoder inputs PoseSession feeds, from the preprocessing constants."""
    prep = data["preprocessing"]
    size, points = prep["image_size"], prep["num_points"]
    return [{"name": "rgb", "dtype": "float32", "shape": [BATCH_AXIS, 3, size, size]},
            {"name": "points", "dtype": "float32", "shape": [BATCH_AXIS, points, 3]},
            {"name": "choose_idx", "dtype": "int64", "shape": [BATCH_AXIS, points]},
            *({"name": f"fps_idx{level}", "dtype": "int64", "shape": [BATCH_AXIS, count]}
              for level, count in enumerate(prep["fps_npoints"]))]


def _names(tensors: list[dict[str, Any]]) -> list[str]:
    return [t["name"] for t in tensors]


def _verified_within_tolerance(verification: dict[str, Any] | None) -> bool:
    if verification is None or not verification["passed"]:
        return True
    return all(math.isfinite(v) and v <= verification["tolerance"] for v in verification["max_abs_diff"].values())


# (field, rule that holds, what the field must be)
CONSISTENCY_RULES: tuple[tuple[str, Callable[[dict[str, Any]], bool], str], ...] = (
    ("categories", lambda d: d["categories"] == d["config"]["categories"], "must equal config.categories"),
    ("preprocessing.image_size", lambda d: d["preprocessing"]["image_size"] == d["config"]["image_size"],
     "must equal config.image_size"),
    ("preprocessing.num_points", lambda d: d["preprocessing"]["num_points"] == d["config"]["num_points"],
     "must equal config.num_points"),
    ("preprocessing.fps_npoints", lambda d: d["preprocessing"]["fps_npoints"] == d["config"]["sa_npoints"],
     "must equal config.sa_npoints"),
    ("preprocessing.fps_npoints",
     lambda d: all(a > b for a, b in zip([d["preprocessing"]["num_points"], *d["preprocessing"]["fps_npoints"]],
                                         d["preprocessing"]["fps_npoints"])),
     "must be decreasing and below num_points"),
    ("preprocessing.min_valid_points",
     lambda d: d["preprocessing"]["min_valid_points"] <= d["preprocessing"]["num_points"], "must be <= num_points"),
    ("memory.enabled", lambda d: d["memory"]["enabled"] == (d["config"]["memory_length"] > 0),
     "must be true exactly when config.memory_length > 0 (the network was trained with memory)"),
    ("memory.length",
     lambda d: d["memory"]["length"] == (d["config"]["memory_length"] if d["memory"]["enabled"] else 0),
     "must equal config.memory_length (0 without memory)"),
    ("memory.dim",
     lambda d: d["memory"]["dim"] == d["config"]["point_channels"] + d["config"]["image_channels"],
     "must equal config.point_channels + config.image_channels"),
    ("pose_solver.max_residual",
     lambda d: "pose_solver" not in d
     or (d["pose_solver"]["max_residual"] is None) == (d["pose_solver"]["name"] == "regression"),
     "must be a number for umeyama and null for regression"),
    ("memory.file", lambda d: (d["memory"]["file"] is not None) == d["memory"]["enabled"],
     "must name the bank file exactly when memory is enabled"),
    ("memory.strategy",
     lambda d: d["memory"]["strategy"] == (d["config"]["memory_strategy"] if d["memory"]["enabled"] else None),
     "must equal config.memory_strategy (null without memory)"),
    ("graphs.encoder.inputs", lambda d: d["graphs"]["encoder"]["inputs"] == _encoder_feeds(d),
     "must be rgb (batch, 3, S, S) float32, points (batch, N, 3) float32, choose_idx (batch, N) int64 and "
     "fps_idx0.. (batch, fps_npoints[i]) int64 for the preprocessing's S, N and FPS levels"),
    ("graphs.encoder.outputs",
     lambda d: set(_names(d["graphs"]["encoder"]["outputs"])) ==
     {*ENCODER_OUTPUTS, *(["mem_entry"] if d["memory"]["enabled"] else [])},
     f"must be {list(ENCODER_OUTPUTS)} (and mem_entry with memory)"),
    ("graphs.memory_read.inputs",
     lambda d: _names(d["graphs"]["memory_read"]["inputs"]) == ["global_feats", "memory_rows"]
     and d["graphs"]["memory_read"]["inputs"][1]["shape"] == [BATCH_AXIS, d["memory"]["length"], d["memory"]["dim"]],
     "must be global_feats and memory_rows (batch, memory.length, memory.dim)"),
    ("graphs.memory_read.outputs", lambda d: _names(d["graphs"]["memory_read"]["outputs"]) == list(MEMORY_READ_OUTPUTS),
     f"must be {list(MEMORY_READ_OUTPUTS)}"),
    ("graphs.pose_head.inputs",
     lambda d: _names(d["graphs"]["pose_head"]["inputs"]) == ["aug_feats", "keypoints", "category", "centroid"],
     "must be ['aug_feats', 'keypoints', 'category', 'centroid']"),
    ("graphs.pose_head.outputs", lambda d: _names(d["graphs"]["pose_head"]["outputs"]) == list(POSE_HEAD_OUTPUTS),
     f"must be {list(POSE_HEAD_OUTPUTS)} in this order"),
    ("verification.passed", lambda d: _verified_within_tolerance(d["verification"]),
     "is true, but a max_abs_diff is above the tolerance or not finite"),
)


@dataclass(frozen=True)
class TensorSpec:
    name: str
    dtype: str  # numpy dtype name: float32, int64
    shape: tuple[int | str, ...]  # "batch" for the dynamic axis

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "dtype": self.dtype, "shape": list(self.shape)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TensorSpec:
        return cls(str(data["name"]), str(data["dtype"]), tuple(data["shape"]))


@dataclass(frozen=True)
class GraphSpec:
    file: str
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]

    def to_dict(self) -> dict[str, Any]:
        return {"file": self.file, "inputs": [t.to_dict() for t in self.inputs],
                "outputs": [t.to_dict() for t in self.outputs]}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> GraphSpec:
        return cls(str(data["file"]), tuple(TensorSpec.from_dict(t) for t in data["inputs"]),
                   tuple(TensorSpec.from_dict(t) for t in data["outputs"]))


@dataclass(frozen=True)
class Manifest:
    """A validated manifest; ``directory`` is where its files live."""

    directory: Path
    data: dict[str, Any]

    @property
    def config(self) -> dict[str, Any]:
        return self.data["config"]

    @property
    def categories(self) -> list[str]:
        return list(self.data["categories"])

    @property
    def category_set(self) -> CategorySet:
        """The model's category set (validated by :func:`load_manifest`); ``nocs`` when the config has none."""
        return category_set_of_config(self.config, source=str(self.directory / MANIFEST_NAME))

    @property
    def preprocessing(self) -> dict[str, Any]:
        return self.data["preprocessing"]

    @property
    def memory(self) -> dict[str, Any]:
        return self.data["memory"]

    @property
    def status(self) -> str:
        return self.data["status"]

    @property
    def verification(self) -> dict[str, Any] | None:
        """``{"passed", "tolerance", "max_abs_diff"}`` of the export's check against torch; None: not run."""
        return self.data["verification"]

    @property
    def int8(self) -> dict[str, Any] | None:
        """The optional ``int8`` section (``mempose-export --int8``): graph name -> file, options, accuracy."""
        return self.data.get("int8")

    @property
    def pose_solver(self) -> dict[str, Any]:
        """``{"name", "max_residual"}``: how poses come out of the pose head (:mod:`mempose.geometry.pose_solver`;
        ``mempose-export --pose-solver``); a manifest without the field: the paper's ``regression``."""
        return self.data.get("pose_solver", pose_solver_section(DEFAULT_POSE_SOLVER))

    def graph(self, name: str) -> GraphSpec:
        return GraphSpec.from_dict(self.data["graphs"][name])

    def path(self, file_name: str) -> Path:
        return self.directory / file_name


# --- building a manifest: the exporter's side of the schema above (plain values, no torch) ----------

def preprocessing_section(image_size: int, num_points: int, fps_npoints: Sequence[int]) -> dict[str, Any]:
    """The ``preprocessing`` section: the network's input sizes and FPS levels, and the fixed constants."""
    return {
        "image_size": image_size,
        "num_points": num_points,
        "rgb_mean": list(RGB_MEAN),
        "rgb_std": list(RGB_STD),
        "rgb_order": RGB_ORDER,
        "crop_rule": CROP_RULE,
        "crop_rule_doc": CROP_RULE_DOC,
        "depth_unit": DEPTH_UNIT,
        "default_intrinsics": dict(REAL275_INTRINSICS),
        "camera_intrinsics": dict(CAMERA_INTRINSICS),
        "fps_npoints": list(fps_npoints),
        "min_valid_points": DEFAULT_MIN_VALID_POINTS,
        "max_depth": DEFAULT_MAX_DEPTH,  # metres: the hole filling's limit, farther depth is dropped
    }


def memory_section(dim: int, length: int = 0, strategy: str | None = None, gumbel_scale: float | None = None,
                   topk: int | None = None) -> dict[str, Any]:
    """The ``memory`` section: a bank of ``length`` rows of ``dim`` features in :data:`BANK_NAME`, read
    with ``strategy``; ``length`` 0 is a model without memory (``dim``: its feature size, that of the
    identity read; no bank file, strategy, gumbel scale or top-k)."""
    enabled = length > 0
    return {
        "file": BANK_NAME if enabled else None,
        "enabled": enabled,
        "length": length,
        "dim": dim,
        "strategy": strategy if enabled else None,
        "gumbel_scale": gumbel_scale if enabled else None,
        "topk": topk if enabled else None,
        "default_mode": DEFAULT_MEMORY_MODE,
    }


def pose_solver_section(name: str) -> dict[str, Any]:
    """The manifest's ``pose_solver``: the solver's name and, for ``umeyama``, its residual limit
    (:data:`~mempose.conventions.UMEYAMA_MAX_RESIDUAL`; null for ``regression``)."""
    return {"name": name, "max_residual": UMEYAMA_MAX_RESIDUAL if name == "umeyama" else None}


def build_manifest(config: Mapping[str, Any], graphs: Mapping[str, GraphSpec], memory: dict[str, Any],
                   source_checkpoint: str, opset: int, versions: Mapping[str, str],
                   image_features: str | None = None, pose_solver: str = DEFAULT_POSE_SOLVER) -> dict[str, Any]:
    """The manifest of a staged export: ``status`` staging, no verification yet, ``files`` the list of
    the graphs' files and the bank (:func:`write_manifest` hashes them).

    Args:
        config: the network config (``MemPoseConfig.to_dict()``); the categories and the preprocessing
            sizes are taken from it, so they agree with it as :data:`CONSISTENCY_RULES` demand.
        graphs: graph name (:data:`GRAPH_NAMES`) -> its file and tensor specs.
        memory: :func:`memory_section`.
        source_checkpoint: the checkpoint's file name.
        versions: package name -> version of what exported it.
        image_features: the tensor where the encoder's image backbone ends (None: not found), for
            backends that run the backbone in another precision.
        pose_solver: :data:`~mempose.conventions.POSE_SOLVERS` (:mod:`mempose.geometry.pose_solver`).
    """
    return {
        "format": MANIFEST_FORMAT,
        "format_version": MANIFEST_VERSION,
        "status": STATUS_STAGING,  # STATUS_COMPLETE only in the exporter's one final write
        "created_at": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "source_checkpoint": source_checkpoint,
        "config": dict(config),
        "categories": list(config["categories"]),
        "preprocessing": preprocessing_section(config["image_size"], config["num_points"], config["sa_npoints"]),
        "graphs": {name: graphs[name].to_dict() for name in GRAPH_NAMES},
        "encoder_image_features": image_features,
        "memory": memory,
        "opset": opset,
        "versions": dict(versions),
        "files": [*(graphs[name].file for name in GRAPH_NAMES), *([memory["file"]] if memory["enabled"] else [])],
        "verification": None,
        "pose_solver": pose_solver_section(pose_solver),
    }


def write_manifest(directory: str | os.PathLike, data: dict[str, Any]) -> Path:
    """Write ``manifest.json`` atomically after filling in sha256 and size of every listed file."""
    directory = Path(directory)
    files = {}
    for name in data["files"]:
        target = directory / name
        files[name] = {"sha256": sha256_of(target), "bytes": target.stat().st_size}
    data = {**data, "files": files}
    path = directory / MANIFEST_NAME
    atomic_write_bytes(path, (json.dumps(data, indent=2) + "\n").encode())
    return path


def validate_manifest_data(data: Any, path: str | os.PathLike) -> None:
    """Raise :class:`ManifestError` (``path: field problem``) unless ``data`` follows the schema and
    the rules between fields. ``path`` only names the manifest in the message."""
    if not isinstance(data, dict) or data.get("format") != MANIFEST_FORMAT:
        raise ManifestError(f"{path}: not a mempose model manifest (format tag {MANIFEST_FORMAT!r} missing)")
    if data.get("format_version") != MANIFEST_VERSION:
        raise ManifestError(f"{path}: manifest format version {data.get('format_version')!r} is not supported "
                            f"(this mempose reads version {MANIFEST_VERSION})")
    if "status" not in data:
        raise ManifestError(f"{path}: no 'status': not written by a finished export of this mempose (model "
                            f"directories are not upgraded; export the checkpoint again with mempose-export)")
    try:
        MANIFEST_SCHEMA(data, "")
        for where, holds, problem in CONSISTENCY_RULES:
            if not holds(data):
                raise _Invalid(where, problem)
    except _Invalid as exc:
        raise ManifestError(f"{path}: {exc}") from None
    try:
        category_set_of_config(data["config"], source="config")
    except CategorySetError as exc:
        raise ManifestError(f"{path}: {exc}") from None


def load_manifest(directory: str | os.PathLike, check_hashes: bool = True, allow_unverified: bool = False,
                  allow_staging: bool = False) -> Manifest:
    """Read and validate ``DIR/manifest.json``; raises :class:`ManifestError` naming file and reason.

    Args:
        check_hashes: compare every file's sha256 with the manifest (sizes are always compared).
        allow_unverified: accept a directory whose export was not verified against torch
            (``verification`` null: ``--no-verify``) or failed that check (``passed: false``).
        allow_staging: accept ``status: "staging"``, a directory the exporter is still working on;
            only the exporter's own checks (verification, int8 check) pass it.
    """
    directory = Path(directory)
    path = directory / MANIFEST_NAME
    if not directory.is_dir():
        raise ManifestError(f"{directory}: model directory not found")
    if not path.is_file():
        raise ManifestError(f"{path}: no manifest.json in the model directory (was it made by mempose-export?)")
    root = directory.resolve()
    if not _resolves_inside(path, root):
        raise ManifestError(f"{path}: a symlink that resolves outside the model directory")
    if path.stat().st_size > MAX_MANIFEST_BYTES:
        raise ManifestError(f"{path}: {path.stat().st_size} bytes, larger than any manifest "
                            f"({MAX_MANIFEST_BYTES} bytes at most)")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise ManifestError(f"{path}: not valid JSON ({exc})") from exc
    validate_manifest_data(data, path)
    if data["status"] == STATUS_STAGING and not allow_staging:
        raise ManifestError(f"{path}: status 'staging': an export that did not finish (interrupted, or still "
                            f"running); export the checkpoint again")
    if not allow_unverified:
        _check_verified(data["verification"], path)
    needed = [data["graphs"][g]["file"] for g in GRAPH_NAMES]
    if data["memory"]["enabled"]:
        needed.append(data["memory"]["file"])
    needed.extend((data.get("int8") or {}).get("graphs", {}).values())  # only directories exported with --int8
    for name in needed:
        if name not in data["files"]:
            raise ManifestError(f"{path}: manifest has no hash for {name}")
    for name, info in data["files"].items():
        target = directory / name
        if not _resolves_inside(target, root):
            raise ManifestError(f"{target}: a symlink that resolves outside the model directory")
        if not target.is_file():
            raise ManifestError(f"{target}: file listed in the manifest is missing")
        size = target.stat().st_size
        if size != info["bytes"]:
            raise ManifestError(f"{target}: size {size} bytes does not match the manifest's {info['bytes']} "
                                f"(truncated or replaced file)")
        if check_hashes and sha256_of(target) != info["sha256"]:
            raise ManifestError(f"{target}: sha256 does not match the manifest (corrupted or replaced file)")
    return Manifest(directory, data)


def _resolves_inside(path: Path, root: Path) -> bool:
    """Whether ``path`` (following symlinks) lies inside ``root`` (already resolved)."""
    try:
        return path.resolve().is_relative_to(root)
    except (OSError, RuntimeError):  # a symlink loop (RuntimeError before Python 3.13)
        return False


def _check_verified(verification: dict[str, Any] | None, path: Path) -> None:
    if verification is None:
        raise ManifestError(f"{path}: this export was not verified against torch (mempose-export --no-verify); "
                            f"pass {UNVERIFIED_FLAG} to run it anyway")
    if not verification["passed"]:
        diffs = verification["max_abs_diff"]
        worst = max(diffs, key=lambda key: diffs[key])
        raise ManifestError(f"{path}: this export failed its verification against torch ({worst} differs by "
                            f"{diffs[worst]:.3e} > {verification['tolerance']:g}); pass {UNVERIFIED_FLAG} to run "
                            f"it anyway")
