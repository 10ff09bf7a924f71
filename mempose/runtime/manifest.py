"""``manifest.json`` of an exported model directory: schema, hashing and validation (no torch, no onnx).

A model directory holds ``encoder.onnx``, ``memory_read.onnx``, ``pose_head.onnx``, ``memory_bank.npz``
and ``manifest.json``. The manifest records the format version, the network config, the category names,
the preprocessing constants, each graph's input/output names, dtypes and shapes (``"batch"`` marks the
dynamic axis), the opset, the versions used to export, and the sha256 and size of every file.
:func:`load_manifest` checks all of it before anything is run, so a directory whose files do not match
its manifest fails with the file and the reason instead of producing wrong poses. The optional
``int8`` section (``mempose-export --int8``) names int8 variants of some graphs (``encoder.int8.onnx``),
hashed in ``files`` like every other file; directories without it load as before.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mempose.atomic import atomic_write_bytes

MANIFEST_NAME = "manifest.json"
MANIFEST_FORMAT = "mempose-model"
MANIFEST_VERSION = 1
GRAPH_NAMES = ("encoder", "memory_read", "pose_head")
BANK_NAME = "memory_bank.npz"

# ImageNet normalisation of the RGB crop (AG-Pose, DINOv2).
RGB_MEAN = (0.485, 0.456, 0.406)
RGB_STD = (0.229, 0.224, 0.225)
# REAL275 intrinsics (fx, fy, cx, cy) for 640x480 frames; CAMERA25 in CAMERA_INTRINSICS.
REAL275_INTRINSICS = {"fx": 591.0125, "fy": 590.16775, "cx": 322.525, "cy": 244.11084}
CAMERA_INTRINSICS = {"fx": 577.5, "fy": 577.5, "cx": 319.5, "cy": 239.5}


class ManifestError(ValueError):
    """The model directory does not match its manifest (or has none)."""


def sha256_of(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(chunk), b""):
            digest.update(block)
    return digest.hexdigest()


@dataclass(frozen=True)
class TensorSpec:
    name: str
    dtype: str  # numpy dtype name: float32, int64
    shape: tuple[int | str, ...]  # "batch" for the dynamic axis

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "dtype": self.dtype, "shape": list(self.shape)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "TensorSpec":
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
    def from_dict(cls, data: dict[str, Any]) -> "GraphSpec":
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
    def preprocessing(self) -> dict[str, Any]:
        return self.data["preprocessing"]

    @property
    def memory(self) -> dict[str, Any]:
        return self.data["memory"]

    @property
    def int8(self) -> dict[str, Any] | None:
        """The optional ``int8`` section (``mempose-export --int8``): graph name -> file, options, accuracy."""
        return self.data.get("int8")

    def graph(self, name: str) -> GraphSpec:
        return GraphSpec.from_dict(self.data["graphs"][name])

    def path(self, file_name: str) -> Path:
        return self.directory / file_name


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


def load_manifest(directory: str | os.PathLike, check_hashes: bool = True) -> Manifest:
    """Read and validate ``DIR/manifest.json``; raises :class:`ManifestError` naming file and reason."""
    directory = Path(directory)
    path = directory / MANIFEST_NAME
    if not directory.is_dir():
        raise ManifestError(f"{directory}: model directory not found")
    if not path.is_file():
        raise ManifestError(f"{path}: no manifest.json in the model directory (was it made by mempose-export?)")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ManifestError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(data, dict) or data.get("format") != MANIFEST_FORMAT:
        raise ManifestError(f"{path}: not a mempose model manifest (format tag {MANIFEST_FORMAT!r} missing)")
    if data.get("format_version") != MANIFEST_VERSION:
        raise ManifestError(f"{path}: manifest format version {data.get('format_version')!r} is not supported "
                            f"(this mempose reads version {MANIFEST_VERSION})")
    for key in ("config", "categories", "preprocessing", "graphs", "memory", "files"):
        if key not in data:
            raise ManifestError(f"{path}: manifest lacks {key!r}")
    for name in GRAPH_NAMES:
        if name not in data["graphs"]:
            raise ManifestError(f"{path}: manifest lists no {name!r} graph")
    needed = [data["graphs"][g]["file"] for g in GRAPH_NAMES]
    if data["memory"].get("enabled"):
        needed.append(data["memory"]["file"])
    int8 = data.get("int8")  # optional: only directories exported with --int8 have it
    if int8 is not None:
        if not isinstance(int8, dict) or not isinstance(int8.get("graphs"), dict):
            raise ManifestError(f"{path}: manifest's 'int8' section has no 'graphs' mapping")
        unknown = sorted(set(int8["graphs"]) - set(GRAPH_NAMES))
        if unknown:
            raise ManifestError(f"{path}: manifest's 'int8' section lists unknown graphs {unknown}")
        needed.extend(int8["graphs"].values())
    for name in needed:
        if name not in data["files"]:
            raise ManifestError(f"{path}: manifest has no hash for {name}")
    for name, info in data["files"].items():
        target = directory / name
        if not target.is_file():
            raise ManifestError(f"{target}: file listed in the manifest is missing")
        size = target.stat().st_size
        if size != info.get("bytes"):
            raise ManifestError(f"{target}: size {size} bytes does not match the manifest's {info.get('bytes')} "
                                f"(truncated or replaced file)")
        if check_hashes and sha256_of(target) != info.get("sha256"):
            raise ManifestError(f"{target}: sha256 does not match the manifest (corrupted or replaced file)")
    return Manifest(directory, data)
