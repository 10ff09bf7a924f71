"""runtime.manifest.build_manifest (issue 12): the exporter's manifest is built in manifest.py, beside the
schema, from plain values; it is the manifest the exporter built itself before, key for key."""
from __future__ import annotations

import datetime
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import onnx
import pytest
import torch

import mempose
from mempose.conventions import DEFAULT_MAX_DEPTH, DEFAULT_MIN_VALID_POINTS
from mempose.export.exporter import model_manifest
from mempose.export.graphs import graph_specs
from mempose.export.tracing import image_feature_tensor
from mempose.model.config import get_preset
from mempose.model.network import MemPose
from mempose.runtime.manifest import (
    CAMERA_INTRINSICS,
    MANIFEST_NAME,
    REAL275_INTRINSICS,
    RGB_MEAN,
    RGB_STD,
    load_manifest,
)

GRAPH_FILES = {"encoder": "encoder.onnx", "memory_read": "memory_read.onnx", "pose_head": "pose_head.onnx"}


def pre_issue_12_manifest(model: MemPose, files: dict[str, str], checkpoint: Path, opset: int,
                          image_features: str | None) -> dict:
    """exporter.manifest_data as it was before issue 12 (commit ad2d16a), kept verbatim as the reference."""
    cfg = model.config
    specs = graph_specs(model)
    mem = model.memory
    return {
        "format": "mempose-model",
        "format_version": 1,
        "status": "staging",
        "created_at": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "source_checkpoint": checkpoint.name,
        "config": cfg.to_dict(),
        "categories": list(cfg.categories),
        "preprocessing": {
            "image_size": cfg.image_size,
            "num_points": cfg.num_points,
            "rgb_mean": list(RGB_MEAN),
            "rgb_std": list(RGB_STD),
            "rgb_order": "RGB, /255, then (x - mean) / std",
            "crop_rule": "agpose_square_bbox",
            "crop_rule_doc": "side = (floor(max(h, w) / 40) + 1) * 40 capped at 440, centred on the bbox "
                             "centre and shifted inside the image, resized to image_size (bilinear)",
            "depth_unit": "millimetre (uint16)",
            "default_intrinsics": dict(REAL275_INTRINSICS),
            "camera_intrinsics": dict(CAMERA_INTRINSICS),
            "fps_npoints": list(cfg.sa_npoints),
            "min_valid_points": DEFAULT_MIN_VALID_POINTS,
            "max_depth": DEFAULT_MAX_DEPTH,
        },
        "graphs": {
            name: {"file": files[name], "inputs": [t.to_dict() for t in specs[name][0]],
                   "outputs": [t.to_dict() for t in specs[name][1]]}
            for name in ("encoder", "memory_read", "pose_head")
        },
        "encoder_image_features": image_features,
        "memory": {
            "file": "memory_bank.npz" if mem is not None else None,
            "enabled": mem is not None,
            "length": mem.length if mem is not None else 0,
            "dim": mem.entry_dim if mem is not None else cfg.feat_dim,
            "strategy": mem.strategy if mem is not None else None,
            "gumbel_scale": mem.gumbel_scale if mem is not None else None,
            "topk": mem.topk if mem is not None else None,
            "default_mode": "frozen",
        },
        "opset": opset,
        "versions": {"torch": str(torch.__version__), "onnx": onnx.__version__, "mempose": mempose.__version__},
        "files": [*files.values(), *(["memory_bank.npz"] if mem is not None else [])],
        "verification": None,
        # added later (mempose.geometry.pose_solver): the default, the paper's
        "pose_solver": {"name": "regression", "max_residual": None},
    }


def test_the_pose_solver_goes_into_the_manifest_and_an_unknown_one_is_refused_first(tmp_path):
    from mempose.export.exporter import export_model

    torch.manual_seed(3)
    model = MemPose(get_preset("tiny").replace(memory_length=0)).eval()
    built = model_manifest(model, GRAPH_FILES, tmp_path / "base.pt", 17, pose_solver="umeyama")
    assert built["pose_solver"] == {"name": "umeyama", "max_residual": 0.05}
    with pytest.raises(ValueError, match="pose solver must be one of regression, umeyama"):
        export_model(tmp_path / "missing.pt", tmp_path / "out", pose_solver="ransac")
    assert sorted(tmp_path.iterdir()) == []  # refused before the checkpoint or the output was looked at


def as_json_without(data: dict, *keys: str) -> str:
    """The JSON text the manifest is written as (key order included), without ``keys``."""
    return json.dumps({key: value for key, value in data.items() if key not in keys}, indent=2)


def test_the_exported_tiny_manifest_is_the_pre_issue_12_one_key_for_key(tiny_checkpoint, tiny_model_dir):
    model = MemPose.from_checkpoint(tiny_checkpoint).eval()
    features = image_feature_tensor(tiny_model_dir / "encoder.onnx")
    assert features is not None
    reference = pre_issue_12_manifest(model, GRAPH_FILES, tiny_checkpoint, 17, features)
    built = model_manifest(model, GRAPH_FILES, tiny_checkpoint, 17, image_features=features)
    assert as_json_without(built, "created_at") == as_json_without(reference, "created_at")
    datetime.datetime.fromisoformat(built["created_at"])
    # the exported directory: the same manifest, finished (status, verification and hashes filled in)
    written = json.loads((tiny_model_dir / MANIFEST_NAME).read_text())
    assert list(written) == list(reference)
    finished = ("created_at", "status", "verification", "files")
    assert as_json_without(written, *finished) == as_json_without(reference, *finished)
    assert list(written["files"]) == reference["files"] == [*GRAPH_FILES.values(), "memory_bank.npz"]
    assert written["status"] == "complete" and written["verification"]["passed"] is True


def test_a_model_without_memory_gets_the_pre_issue_12_manifest(tmp_path):
    torch.manual_seed(3)
    model = MemPose(get_preset("tiny").replace(memory_length=0)).eval()
    checkpoint = tmp_path / "base.pt"
    reference = pre_issue_12_manifest(model, GRAPH_FILES, checkpoint, 17, None)
    built = model_manifest(model, GRAPH_FILES, checkpoint, 17)
    assert as_json_without(built, "created_at") == as_json_without(reference, "created_at")
    assert built["memory"]["enabled"] is False and built["memory"]["file"] is None
    assert built["files"] == list(GRAPH_FILES.values())


BUILD_WITHOUT_TORCH = """
import json, sys
from pathlib import Path
sys.modules['torch'] = None  # any 'import torch' now raises ImportError
sys.modules['onnx'] = None
from mempose.runtime.manifest import GraphSpec, build_manifest, load_manifest, memory_section, write_manifest
model_dir = Path(sys.argv[1])
exported = json.loads((model_dir / 'manifest.json').read_text())
memory = exported['memory']
built = build_manifest(exported['config'],
                       {name: GraphSpec.from_dict(graph) for name, graph in exported['graphs'].items()},
                       memory_section(memory['dim'], memory['length'], memory['strategy'],
                                      memory['gumbel_scale'], memory['topk']),
                       source_checkpoint=exported['source_checkpoint'], opset=exported['opset'],
                       versions=exported['versions'], image_features=exported['encoder_image_features'])
write_manifest(model_dir, built)
manifest = load_manifest(model_dir, allow_staging=True, allow_unverified=True)
print(json.dumps({'status': manifest.status, 'data': manifest.data}))
"""


def test_build_manifest_runs_without_torch_and_its_manifest_loads(tiny_model_dir, tmp_path):
    """Rebuilt from the exported manifest's plain values in a process that cannot import torch or
    onnx, written with write_manifest: load_manifest accepts it (staging) and every field but the
    ones the export fills in later is the exported one."""
    model_dir = tmp_path / "model"
    shutil.copytree(tiny_model_dir, model_dir, copy_function=os.link)  # write_manifest replaces the file
    result = subprocess.run([sys.executable, "-c", BUILD_WITHOUT_TORCH, str(model_dir)], capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    rebuilt = json.loads(result.stdout)
    assert rebuilt["status"] == "staging" and rebuilt["data"]["verification"] is None
    exported = load_manifest(tiny_model_dir).data
    finished = ("created_at", "status", "verification")
    assert as_json_without(rebuilt["data"], *finished) == as_json_without(exported, *finished)
    assert json.loads((tiny_model_dir / MANIFEST_NAME).read_text())["status"] == "complete"  # untouched
