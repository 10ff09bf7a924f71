"""mempose-export --int8: signed per-channel int8 encoder, hashed in the manifest, checked against fp32.

The model is the tiny preset with the DINOv2 ViT-S/14 image branch at 112 px (random weights, a full
random bank): int8 applies to DINOv2's MatMuls. The shipped tiny model's image branch is a CNN, so
its int8 graph changes only the memory-entry MLP, which frozen-memory poses do not use.
"""
from __future__ import annotations

import contextlib
import io
import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from test_run import read_jsonl

from mempose.data.synth import main as synth_main
from mempose.eval.parity import rendered_test_batches, rotation_angle_deg_chord
from mempose.export.cli import main as export_main
from mempose.export.quantize import quantize_model_dir
from mempose.model.config import get_preset
from mempose.model.network import MemPose
from mempose.runtime.cli import main as run_main
from mempose.runtime.manifest import MANIFEST_NAME, ManifestError, load_manifest, sha256_of, write_manifest
from mempose.runtime.session import PoseSession

CHECK_OBJECTS = 10


@pytest.fixture(scope="module")
def vit_checkpoint(tmp_path_factory) -> Path:
    """tiny with DINOv2 ViT-S/14 at 112 px, random weights and a full random memory bank."""
    torch.manual_seed(0)
    model = MemPose(get_preset("tiny").replace(image_backbone="dinov2_vits14", image_size=112))
    with torch.no_grad():
        model.memory.bank.normal_()
        model.memory.fill.fill_(model.memory.length)
    path = tmp_path_factory.mktemp("vit") / "vit_tiny.pt"
    model.save_checkpoint(path)
    return path


@pytest.fixture(scope="module")
def int8_dir(tmp_path_factory, vit_checkpoint) -> tuple[Path, str]:
    """That model exported (verified, so that mempose-run takes it) with --int8 through the CLI, and its log."""
    out = tmp_path_factory.mktemp("int8") / "tiny"
    log = io.StringIO()
    with contextlib.redirect_stdout(log):
        code = export_main([str(vit_checkpoint), "-o", str(out), "--int8", "--int8-objects", str(CHECK_OBJECTS)])
    assert code == 0, log.getvalue()
    return out, log.getvalue()


def fp32_only_copy(int8_dir: Path, target: Path) -> Path:
    """The directory as a plain fp32 export would leave it: no int8 files, no "int8" key."""
    shutil.copytree(int8_dir, target)
    data = json.loads((target / MANIFEST_NAME).read_text())
    for name in data.pop("int8")["graphs"].values():
        (target / name).unlink()
        del data["files"][name]
    write_manifest(target, {**data, "files": list(data["files"])})
    return target


def angle_deg(rot_a: np.ndarray, rot_b: np.ndarray) -> np.ndarray:
    """Angle of the relative rotation A^T B from its sine (skew part) and cosine (trace): atan2 is
    precise at small angles, where arccos of float32 matrices' traces is off by ~0.03 deg."""
    rel = np.einsum("bji,bjk->bik", rot_a.astype(np.float64), rot_b.astype(np.float64))
    sine = np.linalg.norm(np.stack([rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0],
                                    rel[:, 1, 0] - rel[:, 0, 1]], axis=1), axis=1) / 2
    cosine = (np.trace(rel, axis1=1, axis2=2) - 1) / 2
    return np.degrees(np.arctan2(sine, cosine))


def test_rotation_angle_is_precise_for_small_and_large_angles():
    base, _ = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))
    base *= np.sign(np.linalg.det(base))
    for degrees in (0.001, 0.02, 1.0, 90.0, 179.0):
        t = np.radians(degrees)
        turn = np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1]])
        assert rotation_angle_deg_chord(base, base @ turn) == pytest.approx(degrees, rel=1e-6)
    assert rotation_angle_deg_chord(base, base) == 0.0


def test_int8_files_are_hashed_and_the_check_is_logged(int8_dir):
    out, log = int8_dir
    manifest = load_manifest(out)
    int8 = manifest.int8
    assert int8["graphs"] == {"encoder": "encoder.int8.onnx"}
    assert int8["passed"] is True and int8["accuracy"]["passed"] is True
    assert int8["options"]["weight_type"] == "QInt8" and int8["options"]["per_channel"] is True
    info = manifest.data["files"]["encoder.int8.onnx"]
    assert info["sha256"] == sha256_of(out / "encoder.int8.onnx")
    assert info["bytes"] == (out / "encoder.int8.onnx").stat().st_size
    assert manifest.graph("encoder").file == "encoder.onnx"  # the fp32 graphs are untouched
    assert "int8 vs fp32 on 10 objects" in log and "rotation (deg)" in log and "passed" in log
    # a replaced int8 file fails the manifest check like any other file
    broken = out.parent / "broken"
    shutil.copytree(out, broken)
    with open(broken / "encoder.int8.onnx", "r+b") as handle:
        handle.seek(1000)
        handle.write(b"\x00\x01\x02\x03")
    with pytest.raises(ManifestError, match="encoder.int8.onnx: sha256"):
        load_manifest(broken)


def test_int8_encoder_has_integer_matmuls_with_signed_weights(int8_dir):
    out, _ = int8_dir
    fp32 = onnx.load(str(out / "encoder.onnx"))
    int8 = onnx.load(str(out / "encoder.int8.onnx"))
    ops = [n.op_type for n in int8.graph.node]
    assert ops.count("MatMulInteger") > 10 and ops.count("DynamicQuantizeLinear") > 0
    assert [n for n in int8.graph.node if n.op_type == "MatMulInteger" and n.name.startswith("/image_branch/")]
    weights = {t.name: t for t in int8.graph.initializer}
    for node in int8.graph.node:
        if node.op_type in ("MatMulInteger", "ConvInteger"):
            assert weights[node.input[1]].data_type == onnx.TensorProto.INT8, node.name
            assert len(onnx.numpy_helper.to_array(weights[node.input[3]]).shape) == 1  # per-channel zero points
    assert not [t.name for t in int8.graph.initializer if t.data_type == onnx.TensorProto.UINT8]
    assert [i.name for i in int8.graph.input] == [i.name for i in fp32.graph.input]
    assert [o.name for o in int8.graph.output] == [o.name for o in fp32.graph.output]
    # The MatMuls and Gemms of the point branch, keypoint detector and aggregation stay fp32 (FP32_SCOPES):
    # no integer op in those scopes, and every fp32 product is still there (a Gemm may have become a
    # MatMul named after it plus an Add: the quantizer rewrites Gemms so), and the manifest names them.
    for scope in ("/point_branch/", "/keypoint_detector/", "/aggregation/"):
        before = {n.name for n in fp32.graph.node if n.op_type in ("MatMul", "Gemm") and n.name.startswith(scope)}
        after = {n.name.removesuffix("_MatMul") for n in int8.graph.node
                 if n.op_type in ("MatMul", "Gemm") and n.name.startswith(scope)}
        assert before and after == before, scope
        assert not [n.name for n in int8.graph.node if n.op_type == "MatMulInteger" and scope in n.name], scope
    assert load_manifest(out).int8["options"]["fp32_scopes"] == ["/point_branch/", "/keypoint_detector/",
                                                                 "/aggregation/"]


def test_int8_session_is_close_to_fp32_and_the_manifest_numbers_are_real(int8_dir):
    out, _ = int8_dir
    accuracy = load_manifest(out).int8["accuracy"]
    fp32 = PoseSession(out)
    int8 = PoseSession(out, precision="int8")
    assert int8.graph_files == {"encoder": "encoder.int8.onnx", "memory_read": "memory_read.onnx",
                                "pose_head": "pose_head.onnx"}
    assert fp32.graph_files["encoder"] == "encoder.onnx"
    angles, shifts = [], []
    for batch in rendered_test_batches(CHECK_OBJECTS, fp32.num_points, fp32.image_size, fp32.categories):
        args = (batch["rgb"], batch["points"], batch["choose_idx"], batch["category"])
        ref, got = fp32.predict(*args), int8.predict(*args)
        assert not np.array_equal(ref.rotation, got.rotation)  # the int8 graph really ran
        angles.append(angle_deg(ref.rotation, got.rotation))
        shifts.append(np.linalg.norm(ref.translation - got.translation, axis=1) * 100)
    angles, shifts = np.concatenate(angles), np.concatenate(shifts)
    assert accuracy["objects"] == len(angles) == CHECK_OBJECTS
    assert abs(np.median(angles) - accuracy["rotation_deg"]["median"]) < 1e-3
    assert abs(shifts.max() - accuracy["translation_cm"]["max"]) < 1e-3
    assert np.mean((angles <= 1.0) & (shifts <= 0.5)) == pytest.approx(accuracy["fraction_within"])
    assert angles.max() < 1.0 and shifts.max() < 0.5


def test_int8_on_an_fp32_only_dir_is_a_clear_error(int8_dir, tmp_path):
    plain = fp32_only_copy(int8_dir[0], tmp_path / "plain")
    assert load_manifest(plain).int8 is None
    PoseSession(plain)  # a directory without the int8 key still loads
    with pytest.raises(ManifestError, match=r"plain: this model directory has no int8 graphs; re-export it "
                                            r"with mempose-export --int8"):
        PoseSession(plain, precision="int8")
    with pytest.raises(ValueError, match="precision"):
        PoseSession(plain, precision="fp16")
    frames = tmp_path / "frames"
    frames.mkdir()
    assert run_main(["--images", str(frames), "--model", str(plain), "--precision", "int8", "--out",
                     str(tmp_path / "o"), "--no-progress"]) == 2


def test_failed_check_removes_the_int8_graphs_unless_forced(int8_dir, tmp_path):
    plain = fp32_only_copy(int8_dir[0], tmp_path / "plain")
    before = (plain / MANIFEST_NAME).read_text()
    report = quantize_model_dir(plain, objects=4, rotation_tol_deg=0.0, translation_tol_cm=0.0, log=lambda _: None)
    assert not report.passed and not report.kept and report.files == []
    assert report.accuracy["fraction_within"] < 0.95 and report.accuracy["objects"] == 4
    assert not list(plain.glob("*.int8.onnx"))
    assert (plain / MANIFEST_NAME).read_text() == before
    PoseSession(plain)

    forced = quantize_model_dir(plain, objects=4, rotation_tol_deg=0.0, translation_tol_cm=0.0, force=True,
                                log=lambda _: None)
    assert not forced.passed and forced.kept and forced.files == ["encoder.int8.onnx"]
    int8 = load_manifest(plain).int8
    assert int8["passed"] is False and int8["accuracy"]["criterion"]["rotation_deg"] == 0.0
    with pytest.warns(UserWarning, match="failed the export's accuracy check"):
        PoseSession(plain, precision="int8")


def test_other_fp32_scopes_quantize_those_branches_and_are_recorded(int8_dir, tmp_path):
    # benchmarks/int8_scopes.py measures the FP32_SCOPES choice with this argument: with no fp32 scope
    # the point branch's constant-weight MatMuls become integer ones, with one scope only that one stays.
    plain = fp32_only_copy(int8_dir[0], tmp_path / "plain")
    report = quantize_model_dir(plain, objects=4, force=True, log=lambda _: None, fp32_scopes=("/aggregation/",))
    assert report.kept and report.options["fp32_scopes"] == ["/aggregation/"]
    assert load_manifest(plain).int8["options"]["fp32_scopes"] == ["/aggregation/"]
    int8 = onnx.load(str(plain / "encoder.int8.onnx"))
    integer = [n.name for n in int8.graph.node if n.op_type == "MatMulInteger"]
    assert [n for n in integer if n.startswith("/point_branch/")]
    assert [n for n in integer if n.startswith("/keypoint_detector/")]
    assert not [n for n in integer if n.startswith("/aggregation/")]
    assert set(report.options["excluded_nodes"]["encoder"]) >= {
        n.name for n in onnx.load(str(plain / "encoder.onnx")).graph.node
        if n.op_type in ("MatMul", "Gemm") and n.name.startswith("/aggregation/")}


def test_mempose_run_with_int8_graphs(int8_dir, tmp_path):
    out, _ = int8_dir
    frames = tmp_path / "frames"
    assert synth_main(["--out", str(frames), "--frames", "2", "--seed", "11", "--split", "test",
                       "--no-progress"]) == 0
    poses = {}
    for precision in ("fp32", "int8"):
        run_out = tmp_path / precision
        assert run_main(["--images", str(frames), "--model", str(out), "--out", str(run_out), "--precision",
                         precision, "--no-progress"]) == 0
        assert json.loads((run_out / "summary.json").read_text())["precision"] == precision
        poses[precision] = {(r["frame"], o["instance_id"]): o for r in read_jsonl(run_out / "poses.jsonl")
                            for o in r["objects"]}
    assert poses["fp32"].keys() == poses["int8"].keys() and poses["fp32"]
    for key, ref in poses["fp32"].items():
        got = poses["int8"][key]
        angle = angle_deg(np.array([ref["R"]]), np.array([got["R"]]))[0]
        assert 0 < angle < 1.0
        assert np.linalg.norm(np.subtract(ref["t"], got["t"])) < 0.005


def test_a_model_with_nothing_int8_applies_to_gets_its_fp32_directory_and_exit_1(tmp_path, capsys):
    """The tiny preset without memory: a CNN image branch and every MatMul in an fp32 scope."""
    torch.manual_seed(1)
    checkpoint = tmp_path / "nomem.pt"
    MemPose(get_preset("tiny").replace(memory_length=0)).save_checkpoint(checkpoint)
    out = tmp_path / "model"
    code = export_main([str(checkpoint), "-o", str(out), "--int8", "--int8-objects", "2", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1, err
    assert "int8 graphs not written: encoder.onnx has no MatMul with a constant weight outside the fp32 scopes" \
        in err[0] and f"the fp32 model directory {out} is valid" in err[0]
    manifest = load_manifest(out)
    assert manifest.int8 is None and not list(out.glob("*.int8.onnx"))
    assert manifest.status == "complete" and manifest.verification["passed"] is True
    PoseSession(out)
