"""load_manifest validates a real exported model directory's manifest field by field; PoseSession
compares the graphs' inputs and outputs with it; unverified and unfinished exports are refused.

Every refusal is a ManifestError naming the manifest (or file) and the field, never another exception
type, and changes nothing on disk.
"""
from __future__ import annotations

import copy
import json
import math
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from fsguard import assert_unchanged, snapshot
from onnx import TensorProto, helper, save

from mempose.runtime.manifest import (
    MANIFEST_NAME,
    MAX_MANIFEST_BYTES,
    ManifestError,
    load_manifest,
    validate_manifest_data,
    write_manifest,
)
from mempose.runtime.session import PoseSession


@pytest.fixture
def model_dir(tiny_model_dir, tmp_path) -> Path:
    """A private copy of the shared exported directory (hard links: every write below replaces a file)."""
    target = tmp_path / "model"
    shutil.copytree(tiny_model_dir, target, copy_function=os.link)
    return target


def read(model_dir: Path) -> dict[str, Any]:
    return json.loads((model_dir / MANIFEST_NAME).read_text())


def rewrite(model_dir: Path, data: dict[str, Any]) -> None:
    """Write the tampered manifest with write_manifest (fresh hashes of the listed files)."""
    write_manifest(model_dir, {**data, "files": list(data["files"])})


def write_raw(model_dir: Path, data: Any) -> None:
    """Write a manifest as it is (for tampered ``files`` entries, which write_manifest would fill in)."""
    path = model_dir / MANIFEST_NAME
    path.unlink()
    path.write_text(json.dumps(data, indent=2))


def refused(model_dir: Path, pattern: str, **kwargs) -> str:
    """load_manifest raises ManifestError matching ``pattern``, one line, and leaves the disk as it was."""
    before = snapshot(model_dir.parent)
    with pytest.raises(ManifestError, match=pattern) as caught:
        load_manifest(model_dir, **kwargs)
    assert_unchanged(before, model_dir.parent)
    message = str(caught.value)
    assert "\n" not in message
    return message


def setter(path: str | tuple, value: Any) -> Callable[[dict], None]:
    """A tampering that sets the field at ``path`` (dots; [i] for list entries) to ``value``."""
    def tamper(data: dict) -> None:
        *parents, last = _steps(path)
        node = data
        for step in parents:
            node = node[step]
        node[last] = copy.deepcopy(value)
    return tamper


def deleter(path: str | tuple) -> Callable[[dict], None]:
    def tamper(data: dict) -> None:
        *parents, last = _steps(path)
        node = data
        for step in parents:
            node = node[step]
        del node[last]
    return tamper


def _steps(path: str | tuple) -> list[str | int]:
    """``"a.b[2].c"`` -> ["a", "b", 2, "c"]; a tuple is the steps already (keys with dots: file names)."""
    if isinstance(path, tuple):
        return list(path)
    steps: list[str | int] = []
    for part in path.split("."):
        name, *indices = part.replace("]", "").split("[")
        steps.append(name)
        steps.extend(int(i) for i in indices)
    return steps


def both(*tampers: Callable[[dict], None]) -> Callable[[dict], None]:
    def tamper(data: dict) -> None:
        for each in tampers:
            each(data)
    return tamper


ENCODER_RGB = ["batch", 3, 224, 224]

# (id, tampering, what the message must say: the field and its rule)
TAMPERINGS = [
    ("graphs-a-list", setter("graphs", ["encoder.onnx"]), r"graphs must be an object \(got a list\)"),
    ("graph-missing", deleter("graphs.pose_head"), r"graphs\.pose_head is missing"),
    ("graph-unknown", setter("graphs.decoder", {"file": "x.onnx", "inputs": [], "outputs": []}),
     r"graphs has unknown fields \['decoder'\]"),
    ("inputs-missing", deleter("graphs.encoder.inputs"), r"graphs\.encoder\.inputs is missing"),
    ("inputs-empty", setter("graphs.memory_read.inputs", []), r"graphs\.memory_read\.inputs must not be empty"),
    ("shape-a-string", setter("graphs.encoder.inputs[1].shape", "batch,1024,3"),
     r"graphs\.encoder\.inputs\[1\]\.shape must be a list \(got a string"),
    ("dim-negative", setter("graphs.encoder.inputs[1].shape[1]", -1),
     r"graphs\.encoder\.inputs\[1\]\.shape\[1\] must be an integer >= 0 or 'batch'"),
    ("dim-float", setter("graphs.pose_head.outputs[0].shape[1]", 3.0),
     r"graphs\.pose_head\.outputs\[0\]\.shape\[1\] must be an integer >= 0"),
    ("shape-without-batch", setter("graphs.pose_head.outputs[1].shape", [4, 3]),
     r"graphs\.pose_head\.outputs\[1\]\.shape must start with the 'batch' axis"),
    ("shape-empty", setter("graphs.pose_head.inputs[2].shape", []),
     r"graphs\.pose_head\.inputs\[2\]\.shape must not be empty"),
    ("dtype-unknown", setter("graphs.encoder.inputs[0].dtype", "float64"),
     r"graphs\.encoder\.inputs\[0\]\.dtype must be one of \['float32', 'int64'\]"),
    ("tensor-name-empty", setter("graphs.pose_head.inputs[2].name", ""),
     r"graphs\.pose_head\.inputs\[2\]\.name must be a non-empty string"),
    ("tensor-name-repeated", setter("graphs.pose_head.outputs[1].name", "rotation"),
     r"graphs\.pose_head\.outputs must not repeat a tensor name"),
    ("tensor-extra-field", setter("graphs.encoder.outputs[0].layout", "NCHW"),
     r"graphs\.encoder\.outputs\[0\] has unknown fields \['layout'\]"),
    ("graph-file-absolute", setter("graphs.encoder.file", "/tmp/encoder.onnx"),
     r"graphs\.encoder\.file must be a plain file name inside the model directory"),
    ("graph-file-parent", setter("graphs.encoder.file", "../encoder.onnx"),
     r"graphs\.encoder\.file must be a plain file name inside the model directory"),
    ("graph-file-subdir", setter("graphs.pose_head.file", "sub/pose_head.onnx"),
     r"graphs\.pose_head\.file must be a plain file name"),
    ("encoder-input-renamed", setter("graphs.encoder.inputs[0].name", "image"),
     r"graphs\.encoder\.inputs must be rgb \(batch, 3, S, S\) float32"),
    ("encoder-input-dtype", setter("graphs.encoder.inputs[2].dtype", "float32"),
     r"graphs\.encoder\.inputs must be rgb"),
    ("encoder-input-size", setter("graphs.encoder.inputs[0].shape", ["batch", 3, 112, 112]),
     r"graphs\.encoder\.inputs must be rgb"),
    ("encoder-output-missing", deleter("graphs.encoder.outputs[2]"), r"graphs\.encoder\.outputs must be"),
    ("memory-rows-length", setter("graphs.memory_read.inputs[1].shape", ["batch", 48, 64]),
     r"graphs\.memory_read\.inputs must be global_feats and memory_rows \(batch, memory\.length, memory\.dim\)"),
    ("pose-outputs-reordered",
     both(setter("graphs.pose_head.outputs[0].name", "translation"), setter("graphs.pose_head.outputs[1].name",
                                                                          "rotation")),
     r"graphs\.pose_head\.outputs must be \['rotation', 'translation', 'size', 'kpt_nocs'\] in this order"),
    ("files-a-list", setter("files", ["encoder.onnx"]), r"files must be an object"),
    ("files-empty", setter("files", {}), r"files must not be empty"),
    ("file-no-sha256", deleter(("files", "encoder.onnx", "sha256")), r'files\["encoder\.onnx"\]\.sha256 is missing'),
    ("file-sha256-short", setter(("files", "encoder.onnx", "sha256"), "abc"),
     r'files\["encoder\.onnx"\]\.sha256 must be a sha256 digest'),
    ("file-bytes-string", setter(("files", "pose_head.onnx", "bytes"), "1525410"),
     r'files\["pose_head\.onnx"\]\.bytes must be an integer \(got a string "1525410"\)'),
    ("file-bytes-negative", setter(("files", "pose_head.onnx", "bytes"), -1),
     r'files\["pose_head\.onnx"\]\.bytes must be >= 0'),
    ("file-entry-a-string", setter(("files", "memory_read.onnx"), "deadbeef"),
     r'files\["memory_read\.onnx"\] must be an object'),
    ("num-points-string", setter("preprocessing.num_points", "1024"),
     r"preprocessing\.num_points must be an integer \(got a string \"1024\"\)"),
    ("num-points-negative", setter("preprocessing.num_points", -1024), r"preprocessing\.num_points must be >= 1"),
    ("num-points-boolean", setter("preprocessing.num_points", True),
     r"preprocessing\.num_points must be an integer \(got a boolean true\)"),
    ("num-points-not-config", setter("preprocessing.num_points", 2048),
     r"preprocessing\.num_points must equal config\.num_points"),
    ("image-size-zero", setter("preprocessing.image_size", 0), r"preprocessing\.image_size must be >= 1"),
    ("image-size-not-config", setter("preprocessing.image_size", 112),
     r"preprocessing\.image_size must equal config\.image_size"),
    ("fps-level-zero", setter("preprocessing.fps_npoints[3]", 0), r"preprocessing\.fps_npoints\[3\] must be >= 1"),
    ("fps-levels-empty", setter("preprocessing.fps_npoints", []), r"preprocessing\.fps_npoints must not be empty"),
    ("fps-levels-not-config", setter("preprocessing.fps_npoints", [512, 256, 128, 32]),
     r"preprocessing\.fps_npoints must equal config\.sa_npoints"),
    ("fps-levels-increasing", both(setter("preprocessing.fps_npoints", [512, 256, 256, 64]),
                                   setter("config.sa_npoints", [512, 256, 256, 64])),
     r"preprocessing\.fps_npoints must be decreasing and below num_points"),
    ("fps-level-above-num-points", both(setter("preprocessing.fps_npoints", [2048, 256, 128, 64]),
                                        setter("config.sa_npoints", [2048, 256, 128, 64])),
     r"preprocessing\.fps_npoints must be decreasing and below num_points"),
    ("rgb-mean-two", setter("preprocessing.rgb_mean", [0.5, 0.5]), r"preprocessing\.rgb_mean must have 3 entries"),
    ("rgb-mean-nan", setter("preprocessing.rgb_mean[0]", math.nan),
     r"preprocessing\.rgb_mean\[0\] must be a finite number \(got a number NaN\)"),
    ("rgb-mean-string", setter("preprocessing.rgb_mean[2]", "0.4"), r"preprocessing\.rgb_mean\[2\] must be a number"),
    ("rgb-std-zero", setter("preprocessing.rgb_std[1]", 0.0), r"preprocessing\.rgb_std\[1\] must be > 0"),
    ("rgb-std-negative", setter("preprocessing.rgb_std[0]", -0.2), r"preprocessing\.rgb_std\[0\] must be > 0"),
    ("rgb-std-infinite", setter("preprocessing.rgb_std[2]", math.inf),
     r"preprocessing\.rgb_std\[2\] must be a finite number"),
    ("min-valid-points-zero", setter("preprocessing.min_valid_points", 0),
     r"preprocessing\.min_valid_points must be >= 1"),
    ("min-valid-points-above-n", setter("preprocessing.min_valid_points", 4096),
     r"preprocessing\.min_valid_points must be <= num_points"),
    ("intrinsics-fx-negative", setter("preprocessing.default_intrinsics.fx", -591.0),
     r"preprocessing\.default_intrinsics\.fx must be > 0"),
    ("intrinsics-missing-cy", deleter("preprocessing.camera_intrinsics.cy"),
     r"preprocessing\.camera_intrinsics\.cy is missing"),
    ("crop-rule-unknown", setter("preprocessing.crop_rule", "center_crop"),
     r"preprocessing\.crop_rule must be one of \['agpose_square_bbox'\]"),
    ("preprocessing-missing", deleter("preprocessing"), r"preprocessing is missing"),
    ("categories-a-string", setter("categories", "mug"), r"categories must be a list \(got a string \"mug\"\)"),
    ("categories-empty", setter("categories", []), r"categories must not be empty"),
    ("categories-repeated", setter("categories[1]", "bottle"), r"categories must not repeat an entry"),
    ("category-empty", setter("categories[0]", ""), r"categories\[0\] must be a non-empty string"),
    ("category-a-number", setter("categories[5]", 6), r"categories\[5\] must be a non-empty string"),
    ("categories-not-config", setter("categories", ["mug", "bowl", "camera", "can", "laptop", "bottle"]),
     r"categories must equal config\.categories"),
    ("memory-length-negative", setter("memory.length", -1), r"memory\.length must be >= 0"),
    ("memory-length-not-config", setter("memory.length", 48), r"memory\.length must equal config\.memory_length"),
    ("memory-disabled-with-config-memory", setter("memory.enabled", False),
     r"memory\.enabled must be true exactly when config\.memory_length > 0"),
    ("memory-enabled-a-string", setter("memory.enabled", "yes"), r"memory\.enabled must be true or false"),
    ("memory-dim-negative", setter("memory.dim", -64), r"memory\.dim must be >= 0"),
    ("memory-dim-not-config", setter("memory.dim", 32),
     r"memory\.dim must equal config\.point_channels \+ config\.image_channels"),
    ("memory-file-null", setter("memory.file", None), r"memory\.file must name the bank file exactly when"),
    ("memory-file-parent", setter("memory.file", "../memory_bank.npz"),
     r"memory\.file must be a plain file name inside the model directory"),
    ("memory-strategy-unknown", setter("memory.strategy", "random"), r"memory\.strategy must be one of"),
    ("memory-strategy-not-config", setter("memory.strategy", "fifo"),
     r"memory\.strategy must equal config\.memory_strategy"),
    ("memory-mode-unknown", setter("memory.default_mode", "learn"), r"memory\.default_mode must be one of"),
    ("memory-topk-zero", setter("memory.topk", 0), r"memory\.topk must be >= 1"),
    ("memory-missing", deleter("memory"), r"memory is missing"),
    ("config-memory-length-string", setter("config.memory_length", "96"), r"config\.memory_length must be an integer"),
    ("config-a-list", setter("config", []), r"config must be an object"),
    ("status-unknown", setter("status", "done"), r"status must be one of \['staging', 'complete'\]"),
    ("opset-string", setter("opset", "17"), r"opset must be an integer"),
    ("versions-not-strings", setter("versions.torch", 2.1), r'versions\["torch"\] must be a non-empty string'),
    ("image-features-a-number", setter("encoder_image_features", 5),
     r"encoder_image_features must be a non-empty string"),
    ("created-at-missing", deleter("created_at"), r"created_at is missing"),
    ("verification-passed-a-string", setter("verification.passed", "yes"),
     r"verification\.passed must be true or false"),
    ("verification-tolerance-negative", setter("verification.tolerance", -1.0),
     r"verification\.tolerance must be >= 0"),
    ("verification-diff-nan", setter("verification.max_abs_diff.frozen/rotation", math.nan),
     r'verification\.max_abs_diff\["frozen/rotation"\] must be a finite number'),
    ("verification-passed-above-tolerance", setter("verification.max_abs_diff.frozen/rotation", 0.5),
     r"verification\.passed is true, but a max_abs_diff is above the tolerance or not finite"),
    ("verification-passed-infinite", setter("verification.max_abs_diff.update/memory_fill", math.inf),
     r"verification\.passed is true, but a max_abs_diff is above the tolerance or not finite"),
    ("verification-a-list", setter("verification", [True]), r"verification must be an object"),
    ("int8-graphs-a-list", setter("int8", {"graphs": ["encoder.int8.onnx"], "options": {}, "accuracy": None,
                                           "passed": None}), r"int8\.graphs must be an object"),
    ("int8-graph-unknown", setter("int8", {"graphs": {"decoder": "decoder.int8.onnx"}, "options": {},
                                           "accuracy": None, "passed": None}),
     r"int8\.graphs key must be one of \['encoder', 'memory_read', 'pose_head'\]"),
    ("int8-graph-file-absolute", setter("int8", {"graphs": {"encoder": "/tmp/encoder.int8.onnx"}, "options": {},
                                                 "accuracy": None, "passed": None}),
     r'int8\.graphs\["encoder"\] must be a plain file name inside the model directory'),
    ("int8-a-string", setter("int8", "yes"), r"int8 must be an object"),
    ("pose-solver-unknown", setter("pose_solver.name", "ransac"),
     r"pose_solver\.name must be one of \['regression', 'umeyama'\]"),
    ("pose-solver-a-string", setter("pose_solver", "umeyama"), r"pose_solver must be an object"),
    ("pose-solver-residual-negative", setter("pose_solver", {"name": "umeyama", "max_residual": -0.05}),
     r"pose_solver\.max_residual must be >= 0"),
    ("pose-solver-residual-for-regression", setter("pose_solver.max_residual", 0.05),
     r"pose_solver\.max_residual must be a number for umeyama and null for regression"),
    ("pose-solver-umeyama-without-residual", setter("pose_solver.name", "umeyama"),
     r"pose_solver\.max_residual must be a number for umeyama and null for regression"),
]


@pytest.mark.parametrize("tamper, pattern", [case[1:] for case in TAMPERINGS], ids=[case[0] for case in TAMPERINGS])
def test_each_tampered_field_is_refused_naming_it(model_dir, tamper, pattern):
    data = read(model_dir)
    files = copy.deepcopy(data["files"])
    tamper(data)
    if data.get("files") == files:
        rewrite(model_dir, data)  # hashes stay valid: only the tampered field is wrong
    else:
        write_raw(model_dir, data)  # the files section itself is what was tampered
    message = refused(model_dir, pattern)
    assert message.startswith(f"{model_dir / MANIFEST_NAME}: ")


def test_the_exported_manifest_loads_and_each_tampering_starts_from_it(model_dir):
    manifest = load_manifest(model_dir)
    assert manifest.status == "complete" and manifest.verification["passed"] is True
    assert set(manifest.data["files"]) == {"encoder.onnx", "memory_read.onnx", "pose_head.onnx", "memory_bank.npz"}
    data = read(model_dir)
    for name, tamper, _ in TAMPERINGS:  # every tampering changes the manifest (none is a no-op)
        tampered = copy.deepcopy(data)
        tamper(tampered)
        assert json.dumps(tampered, sort_keys=True) != json.dumps(data, sort_keys=True), name


def test_the_pose_solver_is_the_manifests_and_regression_without_one(model_dir):
    assert load_manifest(model_dir).pose_solver == {"name": "regression", "max_residual": None}
    data = read(model_dir)
    data["pose_solver"] = {"name": "umeyama", "max_residual": 0.08}
    rewrite(model_dir, data)
    assert load_manifest(model_dir).pose_solver == {"name": "umeyama", "max_residual": 0.08}
    del data["pose_solver"]  # an export from before the field
    rewrite(model_dir, data)
    assert load_manifest(model_dir).pose_solver == {"name": "regression", "max_residual": None}


JUNK_VALUES = (None, True, -1, 0, 2.5, 10**400, math.nan, -math.inf, "", "x", [], [1], {}, {"a": 1})


def _leaf_paths(node: Any, prefix: tuple = ()) -> list[tuple]:
    if isinstance(node, dict):
        return [prefix, *(p for key, value in node.items() for p in _leaf_paths(value, (*prefix, key)))]
    if isinstance(node, list):
        return [prefix, *(p for index, value in enumerate(node) for p in _leaf_paths(value, (*prefix, index)))]
    return [prefix]


def test_any_junk_value_anywhere_is_a_manifest_error_never_a_traceback(model_dir):
    """Every field of the exported manifest (objects, lists and leaves), replaced by each junk value:
    validation raises ManifestError or accepts, nothing else escapes; and every field outside the
    config's unchecked network sizes refuses some of the junk."""
    data = read(model_dir)
    path = model_dir / MANIFEST_NAME
    never_refused = []
    for field in _leaf_paths(data)[1:]:
        refusals = 0
        for junk in JUNK_VALUES:
            tampered = copy.deepcopy(data)
            node = tampered
            for step in field[:-1]:
                node = node[step]
            node[field[-1]] = copy.deepcopy(junk)
            try:
                validate_manifest_data(tampered, path)
            except ManifestError as exc:
                refusals += 1
                assert str(exc).startswith(f"{path}: ") and "\n" not in str(exc)
        if not refusals:
            never_refused.append(field)
    assert never_refused and all(field[0] == "config" for field in never_refused), never_refused[:5]
    checked = {"categories", "image_size", "num_points", "sa_npoints", "memory_length", "memory_strategy",
               "point_channels", "image_channels"}
    assert not [field for field in never_refused if field[1] in checked]


def test_a_manifest_that_is_not_an_object_or_too_large_is_refused(model_dir):
    write_raw(model_dir, ["format", "mempose-model"])
    refused(model_dir, "not a mempose model manifest")
    path = model_dir / MANIFEST_NAME
    path.unlink()
    with open(path, "w") as handle:  # a JSON document larger than any manifest: refused unread
        handle.write('{"format": "mempose-model", "pad": "')
        handle.write("x" * (MAX_MANIFEST_BYTES + 1))
        handle.write('"}')
    refused(model_dir, "larger than any manifest")


def test_files_outside_the_model_directory_are_refused(model_dir):
    outside = model_dir.parent / "outside.onnx"
    shutil.copyfile(model_dir / "pose_head.onnx", outside)
    data = read(model_dir)
    for name in ("../outside.onnx", str(outside)):
        # listed (and so hashed and size-checked) like a model file
        rewrite(model_dir, {**data, "files": [*data["files"], name]})
        refused(model_dir, r"files key must be a plain file name inside the model directory")
        # and loaded as a graph
        graphs = {**data["graphs"], "pose_head": {**data["graphs"]["pose_head"], "file": name}}
        rewrite(model_dir, {**data, "graphs": graphs, "files": [*data["files"], name]})
        refused(model_dir, r"graphs\.pose_head\.file must be a plain file name inside the model directory")


def test_a_symlink_that_leaves_the_model_directory_is_refused(model_dir):
    outside = model_dir.parent / "pose_head_elsewhere.onnx"
    shutil.copyfile(model_dir / "pose_head.onnx", outside)
    (model_dir / "pose_head.onnx").unlink()
    (model_dir / "pose_head.onnx").symlink_to(outside)  # same bytes: size and sha256 match
    refused(model_dir, r"pose_head\.onnx: a symlink that resolves outside the model directory")
    (model_dir / "pose_head.onnx").unlink()
    (model_dir / "pose_head.onnx").symlink_to(Path("..") / model_dir.name / "real_pose_head.onnx")
    shutil.copyfile(outside, model_dir / "real_pose_head.onnx")
    load_manifest(model_dir)  # a symlink to a file inside the directory is fine
    # the manifest itself through a symlink to a file outside
    manifest_copy = model_dir.parent / "manifest_elsewhere.json"
    shutil.copyfile(model_dir / MANIFEST_NAME, manifest_copy)
    (model_dir / MANIFEST_NAME).unlink()
    (model_dir / MANIFEST_NAME).symlink_to(manifest_copy)
    refused(model_dir, r"manifest\.json: a symlink that resolves outside the model directory")


def test_a_symlink_loop_is_refused(model_dir):
    (model_dir / "memory_read.onnx").unlink()
    (model_dir / "memory_read.onnx").symlink_to("memory_read.onnx")
    refused(model_dir, r"memory_read\.onnx: a symlink that resolves outside the model directory")


# --- verification and status -------------------------------------------------------------------------

def test_unverified_export_is_refused_unless_allowed(model_dir):
    data = read(model_dir)
    rewrite(model_dir, {**data, "verification": None})  # as mempose-export --no-verify writes it
    message = refused(model_dir, r"not verified against torch \(mempose-export --no-verify\)")
    assert "pass --allow-unverified" in message
    assert load_manifest(model_dir, allow_unverified=True).verification is None
    before = snapshot(model_dir.parent)
    with pytest.raises(ManifestError, match="--allow-unverified"):
        PoseSession(model_dir)
    assert_unchanged(before, model_dir.parent)
    assert PoseSession(model_dir, allow_unverified=True).manifest.verification is None


def test_failed_verification_is_refused_unless_allowed(model_dir):
    data = read(model_dir)
    diffs = {**data["verification"]["max_abs_diff"], "update/translation": 3.5e-3}
    rewrite(model_dir, {**data, "verification": {**data["verification"], "passed": False, "max_abs_diff": diffs}})
    message = refused(model_dir, r"failed its verification against torch \(update/translation differs by "
                                 r"3\.500e-03 > 0\.0001\)")
    assert "pass --allow-unverified" in message
    with pytest.raises(ManifestError, match="failed its verification"):
        PoseSession(model_dir)
    assert PoseSession(model_dir, allow_unverified=True).manifest.verification["passed"] is False


def test_staging_is_refused_even_when_unverified_is_allowed(model_dir):
    data = read(model_dir)
    rewrite(model_dir, {**data, "status": "staging"})
    for allow_unverified in (False, True):
        refused(model_dir, r"status 'staging': an export that did not finish", allow_unverified=allow_unverified)
    with pytest.raises(ManifestError, match="an export that did not finish"):
        PoseSession(model_dir, allow_unverified=True)
    assert load_manifest(model_dir, allow_staging=True).status == "staging"
    PoseSession(model_dir, allow_staging=True)
    # staging and unverified (what the exporter's own checks open): both allowances needed
    rewrite(model_dir, {**data, "status": "staging", "verification": None})
    refused(model_dir, "not verified", allow_staging=True)
    PoseSession(model_dir, allow_staging=True, allow_unverified=True)


def test_a_manifest_without_status_is_refused(model_dir):
    data = read(model_dir)
    del data["status"]
    rewrite(model_dir, data)
    for kwargs in ({}, {"allow_staging": True, "allow_unverified": True}):
        refused(model_dir, r"no 'status': not written by a finished export", **kwargs)


# --- graph inputs and outputs against the ONNX files ---------------------------------------------------

IO_MISMATCHES = [
    ("dtype", setter("graphs.pose_head.inputs[2].dtype", "float32"),
     r"pose_head\.onnx: graph 'pose_head' input 'category': dtype tensor\(int64\) in the graph, float32 "
     r"\(tensor\(float\)\) in the manifest"),
    ("rank", setter("graphs.pose_head.outputs[1].shape", ["batch", 3, 1]),
     r"graph 'pose_head' output 'translation': rank 2 \['dynamic', 3\] in the graph, 3 \['batch', 3, 1\] "
     r"in the manifest"),
    ("static-dim", setter("graphs.pose_head.outputs[0].shape", ["batch", 3, 4]),
     r"graph 'pose_head' output 'rotation': shape \['dynamic', 3, 3\] in the graph, \['batch', 3, 4\]"),
    ("batch-on-a-static-axis", setter("graphs.encoder.outputs[3].shape", ["batch", "batch"]),
     r"graph 'encoder' output 'centroid': shape \['dynamic', 3\] in the graph, \['batch', 'batch'\]"),
]


@pytest.mark.parametrize("backend", ["onnxruntime", "openvino"])
@pytest.mark.parametrize("tamper, pattern", [case[1:] for case in IO_MISMATCHES],
                         ids=[case[0] for case in IO_MISMATCHES])
def test_graph_io_that_differs_from_the_manifest_is_refused(model_dir, backend, tamper, pattern):
    if backend == "openvino":
        pytest.importorskip("openvino")
    data = read(model_dir)
    tamper(data)
    rewrite(model_dir, data)
    load_manifest(model_dir)  # the manifest is valid in itself; only the graph disagrees
    before = snapshot(model_dir.parent)
    with pytest.raises(ManifestError, match=pattern):
        PoseSession(model_dir, backend=backend)
    assert_unchanged(before, model_dir.parent)


def _replace_memory_read(model_dir: Path, rows_type: int, output: str) -> None:
    """memory_read.onnx swapped for an identity graph (memory_rows of ``rows_type``), then rehashed."""
    graph = helper.make_graph(
        [helper.make_node("Identity", ["global_feats"], [output])], "replaced_read",
        [helper.make_tensor_value_info("global_feats", TensorProto.FLOAT, ["batch", 96, 64]),
         helper.make_tensor_value_info("memory_rows", rows_type, ["batch", 96, 64])],
        [helper.make_tensor_value_info(output, TensorProto.FLOAT, ["batch", 96, 64])])
    (model_dir / "memory_read.onnx").unlink()
    save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(model_dir / "memory_read.onnx"))
    rewrite(model_dir, read(model_dir))
    load_manifest(model_dir)  # the manifest and the files agree


def test_a_replaced_graph_with_other_dtypes_or_names_is_refused_though_its_hash_matches(model_dir):
    _replace_memory_read(model_dir, TensorProto.DOUBLE, "aug_feats")
    with pytest.raises(ManifestError, match=r"memory_read\.onnx: graph 'memory_read' input 'memory_rows': dtype "
                                            r"tensor\(double\) in the graph, float32"):
        PoseSession(model_dir)
    _replace_memory_read(model_dir, TensorProto.FLOAT, "features")
    with pytest.raises(ManifestError, match=r"memory_read\.onnx: graph inputs/outputs \['global_feats', "
                                            r"'memory_rows'\] -> \['features'\] do not match the manifest's"):
        PoseSession(model_dir)
    _replace_memory_read(model_dir, TensorProto.FLOAT, "aug_feats")
    PoseSession(model_dir)  # the same names and types: accepted (what it computes is verification's job)
